//! NetVLAD as AEGIS uses it (no gating, no batch norm), forward and backward (f64 reference;
//! KEYS.md 3.4).
//!
//! For one cloud `x` (`[N, D]`) and `K` clusters:
//! 1. `a = softmax_k(x FC1^T + b1)`, `[N, K]`;
//! 2. `V[d, k] = sum_n a[n, k] x[n, d] - (sum_n a[n, k]) C[d, k]` (`C` is `cluster_centers`,
//!    `[D, K]`);
//! 3. each column `k` is L2-normalised over `d` as `v / max(|v|, 1e-12)` (`F.normalize`);
//! 4. flatten feature-major, `flat[d K + k] = V[d, k]`, then L2-normalise the whole vector;
//! 5. `g = flat FC2^T + b2` (`FC2` stored `[O, D K]`), then L2-normalise: the descriptor.

// Index loops mirror the formulas the kernels implement.
#![allow(clippy::needless_range_loop)]

use super::linear::{linear_bwd, linear_fwd, matmul_acc, MatDims, Trans};

/// The `eps` of `F.normalize`: norms below it are clamped to it.
pub const L2_EPS: f64 = 1e-12;

/// Weights of the NetVLAD layer (PyTorch names `vlad_layer.*`).
#[derive(Clone, Debug, PartialEq)]
pub struct NetVladWeights {
    /// Feature width `D`.
    pub dim: usize,
    /// Number of clusters `K`.
    pub clusters: usize,
    /// Descriptor width `O`.
    pub out_dim: usize,
    /// `cluster_centers`, `[D, K]`.
    pub cluster_centers: Vec<f64>,
    /// `FC_1.weight`, `[K, D]`.
    pub fc1_weight: Vec<f64>,
    /// `FC_1.bias`, `[K]`.
    pub fc1_bias: Vec<f64>,
    /// `FC_2.weight`, `[O, D K]`.
    pub fc2_weight: Vec<f64>,
    /// `FC_2.bias`, `[O]`.
    pub fc2_bias: Vec<f64>,
}

impl NetVladWeights {
    /// All-zero weights (also the shape of the gradients).
    pub fn zeros(dim: usize, clusters: usize, out_dim: usize) -> Self {
        NetVladWeights {
            dim,
            clusters,
            out_dim,
            cluster_centers: vec![0.0; dim * clusters],
            fc1_weight: vec![0.0; clusters * dim],
            fc1_bias: vec![0.0; clusters],
            fc2_weight: vec![0.0; out_dim * dim * clusters],
            fc2_bias: vec![0.0; out_dim],
        }
    }

    /// The tensors with their PyTorch names (relative to `vlad_layer`), in state_dict order.
    pub fn tensors_mut(&mut self) -> Vec<(&'static str, &mut Vec<f64>)> {
        vec![
            ("cluster_centers", &mut self.cluster_centers),
            ("FC_1.weight", &mut self.fc1_weight),
            ("FC_1.bias", &mut self.fc1_bias),
            ("FC_2.weight", &mut self.fc2_weight),
            ("FC_2.bias", &mut self.fc2_bias),
        ]
    }
}

/// `v / max(|v|, 1e-12)`; returns the result and the unclamped norm.
pub fn l2_normalize_fwd(v: &[f64]) -> (Vec<f64>, f64) {
    let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
    let inv = 1.0 / norm.max(L2_EPS);
    (v.iter().map(|a| a * inv).collect(), norm)
}

/// Backward of [`l2_normalize_fwd`] from its output `y`, the norm and `dy`:
/// `(dy - y (y . dy)) / |v|`, or `dy / eps` where the norm was clamped.
pub fn l2_normalize_bwd(y: &[f64], norm: f64, dy: &[f64]) -> Vec<f64> {
    if norm <= L2_EPS {
        return dy.iter().map(|g| g / L2_EPS).collect();
    }
    let ydy: f64 = y.iter().zip(dy).map(|(a, b)| a * b).sum();
    y.iter()
        .zip(dy)
        .map(|(a, g)| (g - a * ydy) / norm)
        .collect()
}

/// What the NetVLAD backward needs from its forward.
#[derive(Clone, Debug, PartialEq)]
pub struct NetVladCache {
    /// Soft assignment `a`, `[N, K]`.
    pub assign: Vec<f64>,
    /// Intra-normalised residuals `V / |V_k|`, `[D, K]` (also the flat vector before step 4).
    pub intra: Vec<f64>,
    /// Column norms `|V_k|`, `[K]`.
    pub col_norms: Vec<f64>,
    /// Globally normalised flat vector, `[D K]`.
    pub flat: Vec<f64>,
    /// Norm of `intra` as a flat vector.
    pub flat_norm: f64,
    /// The descriptor before its final normalisation, `[O]`.
    pub pre: Vec<f64>,
    /// Norm of `pre`.
    pub pre_norm: f64,
}

/// NetVLAD forward: the `[O]` descriptor of the `[n, D]` features `x`.
pub fn netvlad_fwd(w: &NetVladWeights, x: &[f64], n: usize) -> (Vec<f64>, NetVladCache) {
    let (d, k) = (w.dim, w.clusters);
    assert_eq!(x.len(), n * d, "netvlad: x must be [{n}, {d}]");
    let mut assign = linear_fwd(x, n, &w.fc1_weight, Some(&w.fc1_bias), d, k);
    assign.chunks_exact_mut(k).for_each(softmax_in_place);
    // V = x^T a - C diag(sum_n a).
    let mut v = vec![0.0; d * k];
    matmul_acc(
        &mut v,
        x,
        Trans::Yes,
        &assign,
        Trans::No,
        MatDims::new(d, n, k),
    );
    let mass = column_sums(&assign, k);
    for dd in 0..d {
        for kk in 0..k {
            v[dd * k + kk] -= mass[kk] * w.cluster_centers[dd * k + kk];
        }
    }
    let (intra, col_norms) = normalize_columns(&v, d, k);
    let (flat, flat_norm) = l2_normalize_fwd(&intra);
    let pre = linear_fwd(&flat, 1, &w.fc2_weight, Some(&w.fc2_bias), d * k, w.out_dim);
    let (y, pre_norm) = l2_normalize_fwd(&pre);
    let cache = NetVladCache {
        assign,
        intra,
        col_norms,
        flat,
        flat_norm,
        pre,
        pre_norm,
    };
    (y, cache)
}

fn softmax_in_place(row: &mut [f64]) {
    let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let mut sum = 0.0;
    for r in row.iter_mut() {
        *r = (*r - max).exp();
        sum += *r;
    }
    row.iter_mut().for_each(|r| *r /= sum);
}

fn column_sums(m: &[f64], cols: usize) -> Vec<f64> {
    let mut s = vec![0.0; cols];
    for row in m.chunks_exact(cols) {
        for (acc, v) in s.iter_mut().zip(row) {
            *acc += v;
        }
    }
    s
}

/// Each column of the `[rows, cols]` matrix divided by `max(|column|, eps)`.
fn normalize_columns(v: &[f64], rows: usize, cols: usize) -> (Vec<f64>, Vec<f64>) {
    let mut norms = vec![0.0; cols];
    for r in 0..rows {
        for c in 0..cols {
            norms[c] += v[r * cols + c] * v[r * cols + c];
        }
    }
    norms.iter_mut().for_each(|s| *s = s.sqrt());
    let mut out = v.to_vec();
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] /= norms[c].max(L2_EPS);
        }
    }
    (out, norms)
}

/// NetVLAD backward: returns `dL/dx` and the weight gradients.
pub fn netvlad_bwd(
    w: &NetVladWeights,
    x: &[f64],
    n: usize,
    cache: &NetVladCache,
    dy: &[f64],
) -> (Vec<f64>, NetVladWeights) {
    let (d, k, o) = (w.dim, w.clusters, w.out_dim);
    let (y, _) = l2_normalize_fwd(&cache.pre);
    let dpre = l2_normalize_bwd(&y, cache.pre_norm, dy);
    let fc2 = linear_bwd(&cache.flat, 1, &w.fc2_weight, d * k, o, &dpre);
    let dintra = l2_normalize_bwd(&cache.flat, cache.flat_norm, &fc2.dx);
    let dv = normalize_columns_bwd(&cache.intra, &cache.col_norms, &dintra, d, k);
    // V[d,k] = sum_n a[n,k] (x[n,d] - C[d,k]).
    let mass = column_sums(&cache.assign, k);
    let mut dcenters = vec![0.0; d * k];
    for i in 0..d * k {
        dcenters[i] = -mass[i % k] * dv[i];
    }
    // dx[n,d] = sum_k a[n,k] dV[d,k]; da[n,k] = sum_d x[n,d] dV[d,k] - sum_d C[d,k] dV[d,k].
    let dx_v = super::linear::matmul(
        &cache.assign,
        Trans::No,
        &dv,
        Trans::Yes,
        MatDims::new(n, k, d),
    );
    let mut da = super::linear::matmul(x, Trans::No, &dv, Trans::No, MatDims::new(n, d, k));
    let mut cdv = vec![0.0; k];
    for i in 0..d * k {
        cdv[i % k] += w.cluster_centers[i] * dv[i];
    }
    let mut dlogits = vec![0.0; n * k];
    for r in 0..n {
        let (ar, dar) = (
            &cache.assign[r * k..(r + 1) * k],
            &mut da[r * k..(r + 1) * k],
        );
        dar.iter_mut().zip(&cdv).for_each(|(g, c)| *g -= c);
        let dot: f64 = ar.iter().zip(dar.iter()).map(|(a, g)| a * g).sum();
        for kk in 0..k {
            dlogits[r * k + kk] = ar[kk] * (dar[kk] - dot);
        }
    }
    let fc1 = linear_bwd(x, n, &w.fc1_weight, d, k, &dlogits);
    let dx: Vec<f64> = fc1.dx.iter().zip(&dx_v).map(|(a, b)| a + b).collect();
    let grads = NetVladWeights {
        dim: d,
        clusters: k,
        out_dim: o,
        cluster_centers: dcenters,
        fc1_weight: fc1.dw,
        fc1_bias: fc1.db,
        fc2_weight: fc2.dw,
        fc2_bias: fc2.db,
    };
    (dx, grads)
}

/// Backward of [`normalize_columns`], column by column as [`l2_normalize_bwd`].
fn normalize_columns_bwd(
    y: &[f64],
    norms: &[f64],
    dy: &[f64],
    rows: usize,
    cols: usize,
) -> Vec<f64> {
    let mut ydy = vec![0.0; cols];
    for i in 0..rows * cols {
        ydy[i % cols] += y[i] * dy[i];
    }
    let mut dv = vec![0.0; rows * cols];
    for i in 0..rows * cols {
        let c = i % cols;
        dv[i] = if norms[c] <= L2_EPS {
            dy[i] / L2_EPS
        } else {
            (dy[i] - y[i] * ydy[c]) / norms[c]
        };
    }
    dv
}
