//! NetVLAD as AEGIS uses it (no gating, no batch norm) on the GPU, forward and backward; the
//! reference is [`crate::cpu::netvlad`] (KEYS.md 3.4).
//!
//! For one cloud `x` (`[N, D]`) and `K` clusters: `a = softmax_k(x FC1^T + b1)`;
//! `V = x^T a - C diag(sum_n a)`; each column of `V` L2-normalised; the feature-major flat
//! vector (`flat[d K + k] = V[d, k]`, which is `V`'s row-major order) L2-normalised;
//! `g = flat FC2^T + b2`; the descriptor is `g / |g|` (every norm clamped below at `1e-12`).
//!
//! The products with `x` (`x FC1^T`, `x^T a`, and in the backward `a dV^T`, `x dV`,
//! `dlogits FC1`, `dlogits^T x`) and the backward's `dpre FC2`, `dpre^T flat` go through
//! [`crate::ops::matmul`]. The forward's `FC2 flat` is a matrix-vector product over 65,536
//! inputs: `shaders/netvlad.wgsl` splits it into chunks summed in a fixed order, so it runs
//! wide and stays deterministic.

use bytemuck::{Pod, Zeroable};

use crate::cpu::netvlad::{self as reference, L2_EPS};
use crate::gpu::{Access, DType, Gpu, Kernel, Recorder, Shader, Tensor};
use crate::ops::elementwise;
use crate::ops::matmul::{self, MatmulSpec, Trans, Variant};
use crate::ops::{to_f32, to_f64};
use crate::{Error, Result};

/// Flat elements per partial sum of the FC2 product (`CHUNK` in the shader).
const FC2_CHUNK: usize = 1024;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    u: [u32; 4],
    beta: f32,
    eps: f32,
    _pad: [u32; 2],
}

const fn kernel(entry: &'static str, bindings: &'static [Access]) -> Kernel {
    Kernel {
        shader: Shader::NetVlad,
        entry,
        bindings,
        workgroup: 64,
    }
}

/// Every kernel binds two writable slots (one buffer twice when it writes one).
const W2: &[Access] = &[Access::Uniform, Access::ReadWrite, Access::ReadWrite];
const W2R1: &[Access] = &[
    Access::Uniform,
    Access::ReadWrite,
    Access::ReadWrite,
    Access::Read,
];
const W2R2: &[Access] = &[
    Access::Uniform,
    Access::ReadWrite,
    Access::ReadWrite,
    Access::Read,
    Access::Read,
];
const W2R5: &[Access] = &[
    Access::Uniform,
    Access::ReadWrite,
    Access::ReadWrite,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
];
const SOFTMAX: Kernel = kernel("softmax_rows", W2);
const RESIDUAL: Kernel = kernel("residual_columns", W2R2);
const FLATTEN: Kernel = kernel("flatten_normalize", W2R2);
const FC2_PARTIAL: Kernel = kernel("fc2_partial", W2R2);
const FC2_FINISH: Kernel = kernel("fc2_finish", W2R2);
const NORMALIZE: Kernel = kernel("normalize_vector", W2R1);
const NORMALIZE_BWD: Kernel = kernel("normalize_vector_bwd", W2R2);
const COLUMN_DOTS: Kernel = kernel("column_dots", W2R2);
const COLUMNS_BWD: Kernel = kernel("normalize_columns_bwd", W2R5);
const SOFTMAX_BWD: Kernel = kernel("softmax_rows_bwd", W2R2);

/// Weights of the NetVLAD layer on the device (PyTorch names `vlad_layer.*`, f32).
#[derive(Clone, Debug)]
pub struct NetVladWeights {
    /// Feature width `D`.
    pub dim: usize,
    /// Number of clusters `K`.
    pub clusters: usize,
    /// Descriptor width `O`.
    pub out_dim: usize,
    /// `cluster_centers`, `[D, K]`.
    pub cluster_centers: Tensor,
    /// `FC_1.weight`, `[K, D]`.
    pub fc1_weight: Tensor,
    /// `FC_1.bias`, `[K]`.
    pub fc1_bias: Tensor,
    /// `FC_2.weight`, `[O, D K]`.
    pub fc2_weight: Tensor,
    /// `FC_2.bias`, `[O]`.
    pub fc2_bias: Tensor,
}

impl NetVladWeights {
    fn shapes(&self) -> [(&Tensor, [usize; 2], &'static str); 5] {
        let (d, k, o) = (self.dim, self.clusters, self.out_dim);
        [
            (&self.cluster_centers, [d, k], "cluster_centers"),
            (&self.fc1_weight, [k, d], "FC_1.weight"),
            (&self.fc1_bias, [k, 1], "FC_1.bias"),
            (&self.fc2_weight, [o, d * k], "FC_2.weight"),
            (&self.fc2_bias, [o, 1], "FC_2.bias"),
        ]
    }

    /// Upload reference weights (rounded to f32).
    pub fn upload(gpu: &Gpu, w: &reference::NetVladWeights) -> Result<Self> {
        let (d, k, o) = (w.dim, w.clusters, w.out_dim);
        Ok(NetVladWeights {
            dim: d,
            clusters: k,
            out_dim: o,
            cluster_centers: gpu.upload(&to_f32(&w.cluster_centers), &[d, k])?,
            fc1_weight: gpu.upload(&to_f32(&w.fc1_weight), &[k, d])?,
            fc1_bias: gpu.upload(&to_f32(&w.fc1_bias), &[k])?,
            fc2_weight: gpu.upload(&to_f32(&w.fc2_weight), &[o, d * k])?,
            fc2_bias: gpu.upload(&to_f32(&w.fc2_bias), &[o])?,
        })
    }

    /// Zero-filled weights (also the shape of the gradients).
    pub fn zeros(gpu: &Gpu, dim: usize, clusters: usize, out_dim: usize) -> Result<Self> {
        let z = |shape: &[usize]| gpu.zeros(shape, DType::F32);
        Ok(NetVladWeights {
            dim,
            clusters,
            out_dim,
            cluster_centers: z(&[dim, clusters])?,
            fc1_weight: z(&[clusters, dim])?,
            fc1_bias: z(&[clusters])?,
            fc2_weight: z(&[out_dim, dim * clusters])?,
            fc2_bias: z(&[out_dim])?,
        })
    }

    /// Read back into the reference layout (f64).
    pub fn download(&self, gpu: &Gpu) -> Result<reference::NetVladWeights> {
        let read = |t: &Tensor| gpu.read::<f32>(t).map(|v| to_f64(&v));
        Ok(reference::NetVladWeights {
            dim: self.dim,
            clusters: self.clusters,
            out_dim: self.out_dim,
            cluster_centers: read(&self.cluster_centers)?,
            fc1_weight: read(&self.fc1_weight)?,
            fc1_bias: read(&self.fc1_bias)?,
            fc2_weight: read(&self.fc2_weight)?,
            fc2_bias: read(&self.fc2_bias)?,
        })
    }

    fn check(&self) -> Result<()> {
        for (t, [r, c], name) in self.shapes() {
            if t.len() != r * c || t.dtype() != DType::F32 {
                return Err(Error::Invalid(format!(
                    "netvlad: {name} is {:?} {:?}, expected {} f32",
                    t.shape(),
                    t.dtype(),
                    r * c
                )));
            }
        }
        if self.clusters == 0 || self.dim == 0 || self.out_dim == 0 {
            return Err(Error::Invalid("netvlad: empty layer".into()));
        }
        Ok(())
    }
}

/// What [`netvlad_backward`] needs from [`netvlad_forward`].
#[derive(Clone, Debug)]
pub struct NetVladCache {
    /// Soft assignment `a`, `[N, K]`.
    pub assign: Tensor,
    /// Cluster masses `sum_n a[n, k]`, `[K]`.
    pub mass: Tensor,
    /// Intra-normalised residuals `V_k / max(|V_k|, eps)`, `[D, K]`.
    pub intra: Tensor,
    /// `|V_k|` in `[0, K)`, the squared norms of the intra-normalised columns in `[K, 2K)`.
    pub norms: Tensor,
    /// The globally normalised flat vector, `[1, D K]`.
    pub flat: Tensor,
    /// The descriptor before its final normalisation, `[1, O]`.
    pub pre: Tensor,
}

/// Where [`netvlad_backward`] writes.
#[derive(Clone, Copy, Debug)]
pub struct NetVladGradients<'a> {
    /// `dL/dx`, `[N, D]`; `None` when the input needs no gradient.
    pub dx: Option<&'a Tensor>,
    /// Weight gradients, same shapes as the weights.
    pub weights: &'a NetVladWeights,
    /// Add to the existing values (of `dx` too) instead of overwriting them.
    pub accumulate: bool,
}

fn tokens(w: &NetVladWeights, x: &Tensor) -> Result<usize> {
    w.check()?;
    match x.shape() {
        &[n, c] if c == w.dim && x.dtype() == DType::F32 => Ok(n),
        s => Err(Error::Invalid(format!(
            "netvlad: x is {s:?} {:?}, expected [N, {}] f32",
            x.dtype(),
            w.dim
        ))),
    }
}

fn check_vector(t: &Tensor, len: usize, what: &str) -> Result<()> {
    if t.len() != len || t.dtype() != DType::F32 {
        return Err(Error::Invalid(format!(
            "netvlad: {what} is {:?} {:?}, expected {len} f32",
            t.shape(),
            t.dtype()
        )));
    }
    Ok(())
}

fn params(u: [usize; 4], beta: f32) -> Params {
    Params {
        u: u.map(|v| v as u32),
        beta,
        eps: L2_EPS as f32,
        _pad: [0; 2],
    }
}

fn run(
    r: &mut Recorder<'_>,
    kernel: &Kernel,
    p: &Params,
    outs: [&Tensor; 2],
    ins: &[&Tensor],
    invocations: usize,
) -> Result<()> {
    let mut binds = vec![outs[0].bind(), outs[1].bind()];
    binds.extend(ins.iter().map(|t| t.bind()));
    let count = u32::try_from(invocations)
        .map_err(|_| Error::Invalid(format!("netvlad: {invocations} invocations")))?;
    r.dispatch(kernel, &[], p, &binds, count)
}

fn spec(
    ta: Trans,
    tb: Trans,
    bias: Option<&Tensor>,
    beta: f32,
    v: Option<Variant>,
) -> MatmulSpec<'_> {
    MatmulSpec {
        ta,
        tb,
        bias,
        beta,
        variant: v,
    }
}

/// Record the NetVLAD forward of the `[N, D]` features `x` into the descriptor `y` (`O`
/// elements, any shape) and return what the backward needs. `variant` forces a matrix kernel.
pub fn netvlad_forward(
    r: &mut Recorder<'_>,
    w: &NetVladWeights,
    x: &Tensor,
    y: &Tensor,
    variant: Option<Variant>,
) -> Result<NetVladCache> {
    let n = tokens(w, x)?;
    check_vector(y, w.out_dim, "y")?;
    let gpu = r.gpu();
    let (d, k, o) = (w.dim, w.clusters, w.out_dim);
    let assign = gpu.empty(&[n, k], DType::F32)?;
    let nt = spec(Trans::No, Trans::Yes, Some(&w.fc1_bias), 0.0, variant);
    matmul::matmul(r, x, &w.fc1_weight, &assign, nt)?;
    run(
        r,
        &SOFTMAX,
        &params([n, k, 0, 0], 0.0),
        [&assign, &assign],
        &[],
        n,
    )?;

    let intra = gpu.empty(&[d, k], DType::F32)?;
    let tn = spec(Trans::Yes, Trans::No, None, 0.0, variant);
    matmul::matmul(r, x, &assign, &intra, tn)?;
    let mass = gpu.empty(&[k], DType::F32)?;
    matmul::column_sums(r, &assign, &mass, 0.0)?;
    let norms = gpu.empty(&[2 * k], DType::F32)?;
    let p = params([d, k, 0, 0], 0.0);
    run(
        r,
        &RESIDUAL,
        &p,
        [&intra, &norms],
        &[&mass, &w.cluster_centers],
        k,
    )?;
    let flat = gpu.empty(&[1, d * k], DType::F32)?;
    let p = params([d * k, k, 0, 0], 0.0);
    run(r, &FLATTEN, &p, [&flat, &flat], &[&intra, &norms], d * k)?;

    let pre = gpu.empty(&[1, o], DType::F32)?;
    let chunks = (d * k).div_ceil(FC2_CHUNK);
    let partial = gpu.empty(&[o, chunks], DType::F32)?;
    let p = params([o, d * k, chunks, 0], 0.0);
    run(
        r,
        &FC2_PARTIAL,
        &p,
        [&partial, &partial],
        &[&flat, &w.fc2_weight],
        o * chunks,
    )?;
    run(
        r,
        &FC2_FINISH,
        &p,
        [&pre, &pre],
        &[&partial, &w.fc2_bias],
        o,
    )?;
    run(
        r,
        &NORMALIZE,
        &params([o, 0, 0, 0], 0.0),
        [y, y],
        &[&pre],
        o,
    )?;
    Ok(NetVladCache {
        assign,
        mass,
        intra,
        norms,
        flat,
        pre,
    })
}

/// Record the NetVLAD backward from `dy` (`O` elements): `dL/dx` and every weight gradient.
/// `x` and `cache` must be the forward's; `variant` forces a matrix kernel.
pub fn netvlad_backward(
    r: &mut Recorder<'_>,
    w: &NetVladWeights,
    x: &Tensor,
    cache: &NetVladCache,
    dy: &Tensor,
    grads: &NetVladGradients<'_>,
    variant: Option<Variant>,
) -> Result<()> {
    let n = tokens(w, x)?;
    check_vector(dy, w.out_dim, "dy")?;
    let g = grads.weights;
    g.check()?;
    if (g.dim, g.clusters, g.out_dim) != (w.dim, w.clusters, w.out_dim) {
        return Err(Error::Invalid(
            "netvlad: gradient shapes differ from the weights".into(),
        ));
    }
    let gpu = r.gpu();
    let (d, k, o) = (w.dim, w.clusters, w.out_dim);
    let beta = if grads.accumulate { 1.0 } else { 0.0 };

    // Final normalisation and FC2.
    let dpre = gpu.empty(&[1, o], DType::F32)?;
    run(
        r,
        &NORMALIZE_BWD,
        &params([o, 0, 0, 0], 0.0),
        [&dpre, &dpre],
        &[&cache.pre, dy],
        o,
    )?;
    if grads.accumulate {
        elementwise::axpy(r, 1.0, &dpre, &g.fc2_bias)?;
    } else {
        r.copy(&dpre, 0, &g.fc2_bias, 0, o)?;
    }
    let dflat = gpu.empty(&[1, d * k], DType::F32)?;
    matmul::matmul(
        r,
        &dpre,
        &w.fc2_weight,
        &dflat,
        spec(Trans::No, Trans::No, None, 0.0, variant),
    )?;
    let fc2_weight = g.fc2_weight.reshape(&[o, d * k])?;
    let tn = spec(Trans::Yes, Trans::No, None, beta, variant);
    matmul::matmul(r, &dpre, &cache.flat, &fc2_weight, tn)?;

    // The two normalisations, back to dV; dC = -mass dV.
    let dots = gpu.empty(&[k], DType::F32)?;
    let p = params([d, k, 0, 0], 0.0);
    run(
        r,
        &COLUMN_DOTS,
        &p,
        [&dots, &dots],
        &[&cache.flat, &dflat],
        k,
    )?;
    let dv = gpu.empty(&[d, k], DType::F32)?;
    let p = params([d, k, 0, 0], beta);
    let ins = [&cache.intra, &dflat, &cache.norms, &dots, &cache.mass];
    run(r, &COLUMNS_BWD, &p, [&dv, &g.cluster_centers], &ins, k)?;

    // V = x^T a - C diag(mass): dx = a dV^T + dlogits FC1, da = x dV - sum_d C dV.
    let cdv = gpu.empty(&[k], DType::F32)?;
    let p = params([d, k, 0, 0], 0.0);
    run(
        r,
        &COLUMN_DOTS,
        &p,
        [&cdv, &cdv],
        &[&w.cluster_centers, &dv],
        k,
    )?;
    let dlogits = gpu.empty(&[n, k], DType::F32)?;
    matmul::matmul(
        r,
        x,
        &dv,
        &dlogits,
        spec(Trans::No, Trans::No, None, 0.0, variant),
    )?;
    let p = params([n, k, 0, 0], 0.0);
    run(
        r,
        &SOFTMAX_BWD,
        &p,
        [&dlogits, &dlogits],
        &[&cache.assign, &cdv],
        n,
    )?;
    if let Some(dx) = grads.dx {
        matmul::matmul(
            r,
            &cache.assign,
            &dv,
            dx,
            spec(Trans::No, Trans::Yes, None, beta, variant),
        )?;
        matmul::matmul(
            r,
            &dlogits,
            &w.fc1_weight,
            dx,
            spec(Trans::No, Trans::No, None, 1.0, variant),
        )?;
    }
    let fc1_weight = g.fc1_weight.reshape(&[k, d])?;
    matmul::matmul(
        r,
        &dlogits,
        x,
        &fc1_weight,
        spec(Trans::Yes, Trans::No, None, beta, variant),
    )?;
    matmul::column_sums(r, &dlogits, &g.fc1_bias, beta)
}
