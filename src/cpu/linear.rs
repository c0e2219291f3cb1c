//! Matrix products and `nn.Linear`, forward and backward (f64 reference).
//!
//! Conventions (binding for the whole crate):
//! - every matrix is row-major; features are `[N, C]`;
//! - a Linear weight is stored `[out, in]` as in PyTorch and the layer computes `y = x W^T + b`;
//!   KPFCNN's "unary" is this without bias (its additive term comes from the batch norm);
//! - the generic product `C[m, n] (+)= op(A)[m, k] op(B)[k, n]` is what the GPU matmul kernel
//!   computes; [`Trans::Yes`] means the operand is stored transposed (`A` as `[k, m]`, `B` as
//!   `[n, k]`), which is how every backward pass uses it.

// Index loops mirror the formulas the kernels implement; iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

/// Whether a matrix operand is used as stored or transposed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trans {
    /// Used as stored.
    No,
    /// Used transposed: `A` is stored `[k, m]`, `B` is stored `[n, k]`.
    Yes,
}

/// Shape of a product `C[m, n] = op(A)[m, k] op(B)[k, n]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MatDims {
    /// Rows of `C`.
    pub m: usize,
    /// The contracted dimension.
    pub k: usize,
    /// Columns of `C`.
    pub n: usize,
}

impl MatDims {
    /// `[m, k] x [k, n]`.
    pub fn new(m: usize, k: usize, n: usize) -> Self {
        MatDims { m, k, n }
    }
}

/// `C += op(A) op(B)`, accumulating into `c` (`[m, n]`).
///
/// # Panics
/// If a slice length does not match `dims`.
pub fn matmul_acc(c: &mut [f64], a: &[f64], ta: Trans, b: &[f64], tb: Trans, dims: MatDims) {
    let MatDims { m, k, n } = dims;
    assert_eq!(
        a.len(),
        m * k,
        "matmul: A has {} entries, expected {m}x{k}",
        a.len()
    );
    assert_eq!(
        b.len(),
        k * n,
        "matmul: B has {} entries, expected {k}x{n}",
        b.len()
    );
    assert_eq!(
        c.len(),
        m * n,
        "matmul: C has {} entries, expected {m}x{n}",
        c.len()
    );
    match (ta, tb) {
        (Trans::No, Trans::No) => {
            for i in 0..m {
                let crow = &mut c[i * n..(i + 1) * n];
                for p in 0..k {
                    let aip = a[i * k + p];
                    let brow = &b[p * n..(p + 1) * n];
                    for j in 0..n {
                        crow[j] += aip * brow[j];
                    }
                }
            }
        }
        (Trans::No, Trans::Yes) => {
            for i in 0..m {
                let arow = &a[i * k..(i + 1) * k];
                for j in 0..n {
                    let brow = &b[j * k..(j + 1) * k];
                    let mut s = 0.0;
                    for p in 0..k {
                        s += arow[p] * brow[p];
                    }
                    c[i * n + j] += s;
                }
            }
        }
        (Trans::Yes, Trans::No) => {
            for p in 0..k {
                let arow = &a[p * m..(p + 1) * m];
                let brow = &b[p * n..(p + 1) * n];
                for i in 0..m {
                    let api = arow[i];
                    let crow = &mut c[i * n..(i + 1) * n];
                    for j in 0..n {
                        crow[j] += api * brow[j];
                    }
                }
            }
        }
        (Trans::Yes, Trans::Yes) => {
            for i in 0..m {
                for j in 0..n {
                    let brow = &b[j * k..(j + 1) * k];
                    let mut s = 0.0;
                    for p in 0..k {
                        s += a[p * m + i] * brow[p];
                    }
                    c[i * n + j] += s;
                }
            }
        }
    }
}

/// `op(A) op(B)` as a new `[m, n]` matrix.
pub fn matmul(a: &[f64], ta: Trans, b: &[f64], tb: Trans, dims: MatDims) -> Vec<f64> {
    let mut c = vec![0.0; dims.m * dims.n];
    matmul_acc(&mut c, a, ta, b, tb, dims);
    c
}

/// `nn.Linear` forward: `y[n, out] = x[n, in] W^T + b`, with `W` stored `[out, in]`.
///
/// # Panics
/// If a slice length does not match the given sizes.
pub fn linear_fwd(
    x: &[f64],
    n: usize,
    w: &[f64],
    b: Option<&[f64]>,
    c_in: usize,
    c_out: usize,
) -> Vec<f64> {
    let mut y = vec![0.0; n * c_out];
    if let Some(b) = b {
        assert_eq!(
            b.len(),
            c_out,
            "linear: bias has {} entries, expected {c_out}",
            b.len()
        );
        for row in y.chunks_exact_mut(c_out) {
            row.copy_from_slice(b);
        }
    }
    matmul_acc(
        &mut y,
        x,
        Trans::No,
        w,
        Trans::Yes,
        MatDims::new(n, c_in, c_out),
    );
    y
}

/// Gradients of `nn.Linear`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGrads {
    /// `dL/dx`, `[n, in]`.
    pub dx: Vec<f64>,
    /// `dL/dW`, `[out, in]`.
    pub dw: Vec<f64>,
    /// `dL/db`, `[out]` (column sums of `dy`; ignore it for a bias-free layer).
    pub db: Vec<f64>,
}

/// `nn.Linear` backward: `dx = dy W`, `dW = dy^T x`, `db = sum_rows dy`.
pub fn linear_bwd(
    x: &[f64],
    n: usize,
    w: &[f64],
    c_in: usize,
    c_out: usize,
    dy: &[f64],
) -> LinearGrads {
    let dx = matmul(dy, Trans::No, w, Trans::No, MatDims::new(n, c_out, c_in));
    let dw = matmul(dy, Trans::Yes, x, Trans::No, MatDims::new(c_out, n, c_in));
    let mut db = vec![0.0; c_out];
    for row in dy.chunks_exact(c_out) {
        for (acc, v) in db.iter_mut().zip(row) {
            *acc += v;
        }
    }
    LinearGrads { dx, dw, db }
}
