//! NetVLAD as AEGIS uses it (no gating, no batch norm) on the GPU, forward and backward; the
//! reference is [`crate::cpu::netvlad`] (KEYS.md 3.4).
//!
//! For one cloud `x` (`[N, D]`) and `K` clusters: `a = softmax_k(x FC1^T + b1)`;
//! `V = x^T a - C diag(sum_n a)`; each column of `V` L2-normalised; the feature-major flat
//! vector (`flat[d K + k] = V[d, k]`, which is `V`'s row-major order) L2-normalised;
//! `g = flat FC2^T + b2`; the descriptor is `g / |g|` (every norm clamped below at `1e-12`).
//!
//! Several clouds stacked in `x` ([`netvlad_forward_segments`], one segment of rows per cloud)
//! give one descriptor each, each bit for bit what the cloud alone gives (where `D` and `K`
//! are multiples of 4, as in both presets, so every view takes the same matrix kernel): the
//! products with a cloud's tokens (`x^T a`, and in the backward `x dV`, `a dV^T`) are one
//! matrix product per cloud on views of the stacked tensors, the masses and the assignment's
//! backward know each token's cloud (`shaders/netvlad_segments.wgsl`), the rest runs per
//! cloud in one dispatch for all.
//!
//! The products shared by every token (`x FC1^T`, and in the backward `dlogits FC1`,
//! `dlogits^T x`) and the backward's `dpre FC2`, `dpre^T flat` go through
//! [`crate::ops::matmul`]. The forward's `FC2 flat` is a matrix-vector product over 65,536
//! inputs per cloud: `shaders/netvlad.wgsl` splits it into chunks summed in a fixed order, so
//! it runs wide and stays deterministic.

use bytemuck::{Pod, Zeroable};

use crate::cpu::netvlad::{self as reference, L2_EPS};
use crate::gpu::{Access, DType, Gpu, Kernel, Recorder, Shader, Tensor, W2R};
use crate::ops::matmul::{self, MatmulSpec, Trans, Variant, View};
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

const fn kernel_in(shader: Shader, entry: &'static str, bindings: &'static [Access]) -> Kernel {
    Kernel {
        shader,
        entry,
        bindings,
        workgroup: 64,
    }
}

const fn kernel(entry: &'static str, bindings: &'static [Access]) -> Kernel {
    kernel_in(Shader::NetVlad, entry, bindings)
}

// Every kernel binds two writable slots (one buffer twice when it writes one), then its inputs.
const SOFTMAX: Kernel = kernel("softmax_rows", W2R[0]);
const RESIDUAL: Kernel = kernel("residual_columns", W2R[2]);
const FLATTEN: Kernel = kernel("flatten_normalize", W2R[2]);
const FC2_PARTIAL: Kernel = kernel("fc2_partial", W2R[2]);
const FC2_FINISH: Kernel = kernel("fc2_finish", W2R[2]);
const NORMALIZE: Kernel = kernel("normalize_vector", W2R[1]);
const NORMALIZE_BWD: Kernel = kernel("normalize_vector_bwd", W2R[2]);
const COLUMN_DOTS: Kernel = kernel("column_dots", W2R[2]);
const COLUMNS_BWD: Kernel = kernel("normalize_columns_bwd", W2R[4]);

/// Uniform block of `shaders/netvlad_segments.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SegParams {
    n: u32,
    d: u32,
    k: u32,
    b: u32,
    beta: f32,
    _pad: [u32; 3],
}

const fn seg_kernel(entry: &'static str, bindings: &'static [Access]) -> Kernel {
    kernel_in(Shader::NetVladSegments, entry, bindings)
}

const MASSES: Kernel = seg_kernel("masses", W2R[3]);
const ASSIGN_BWD: Kernel = seg_kernel("assign_bwd", W2R[3]);
const CENTRES_GRAD: Kernel = seg_kernel("centres_grad", W2R[2]);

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

/// What [`netvlad_backward`] needs from [`netvlad_forward`] (`B` clouds; one for
/// [`netvlad_forward`]).
#[derive(Clone, Debug)]
pub struct NetVladCache {
    /// Soft assignment `a`, `[N, K]`.
    pub assign: Tensor,
    /// Cluster masses `sum_n a[n, k]` per cloud, `[B, K]`.
    pub mass: Tensor,
    /// Intra-normalised residuals `V_k / max(|V_k|, eps)` per cloud, `[B, D, K]`.
    pub intra: Tensor,
    /// Per cloud `|V_k|` in `[0, K)` and the squared norms of the intra-normalised columns in
    /// `[K, 2K)`, `[B, 2K]`.
    pub norms: Tensor,
    /// The globally normalised flat vectors, `[B, D K]`.
    pub flat: Tensor,
    /// The descriptors before their final normalisation, `[B, O]`.
    pub pre: Tensor,
    /// Rows of each cloud.
    pub segments: Vec<usize>,
    /// The cloud of every row (u32 `[N]`).
    rows: Tensor,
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

fn count(invocations: usize) -> Result<u32> {
    u32::try_from(invocations)
        .map_err(|_| Error::Invalid(format!("netvlad: {invocations} invocations")))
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
    r.dispatch(kernel, &[], p, &binds, count(invocations)?)
}

/// A kernel of `shaders/netvlad_segments.wgsl` over `(n, d, k, b)`; `binds` in its order.
fn run_seg(
    r: &mut Recorder<'_>,
    kernel: &Kernel,
    (n, d, k, b): (usize, usize, usize, usize),
    beta: f32,
    binds: &[&Tensor],
    invocations: usize,
) -> Result<()> {
    let p = SegParams {
        n: n as u32,
        d: d as u32,
        k: k as u32,
        b: b as u32,
        beta,
        _pad: [0; 3],
    };
    let binds: Vec<_> = binds.iter().map(|t| t.bind()).collect();
    r.dispatch(kernel, &[], &p, &binds, count(invocations)?)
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
    netvlad_forward_segments(r, w, x, &[n], y, variant)
}

/// [`netvlad_forward`] of several clouds stacked in `x`, `segments` their row counts (summing
/// to `N`): `y` (`B O` elements, `[B, O]`) gets one descriptor per cloud, each bit for bit the
/// one of that cloud alone.
pub fn netvlad_forward_segments(
    r: &mut Recorder<'_>,
    w: &NetVladWeights,
    x: &Tensor,
    segments: &[usize],
    y: &Tensor,
    variant: Option<Variant>,
) -> Result<NetVladCache> {
    let n = tokens(w, x)?;
    let b = segments.len();
    if segments.iter().sum::<usize>() != n || b == 0 {
        return Err(Error::Invalid(format!(
            "netvlad: segments {segments:?} do not split {n} rows"
        )));
    }
    // A cloud without tokens has no descriptor (the head refuses such clouds first).
    if segments.contains(&0) {
        return Err(Error::Invalid(format!(
            "netvlad: segments {segments:?}: a cloud of no tokens has no descriptor"
        )));
    }
    check_vector(y, b * w.out_dim, "y")?;
    let gpu = r.gpu();
    let (d, k, o) = (w.dim, w.clusters, w.out_dim);
    let mut offsets = Vec::with_capacity(b + 1);
    let mut rows = Vec::with_capacity(n);
    offsets.push(0u32);
    for (c, &len) in segments.iter().enumerate() {
        offsets.push(offsets[c] + len as u32);
        rows.extend(std::iter::repeat_n(c as u32, len));
    }
    let offsets = gpu.upload(&offsets, &[b + 1])?;
    // A binding is never empty: an empty x still binds one row id.
    let rows = if rows.is_empty() {
        gpu.zeros(&[1], DType::U32)?
    } else {
        gpu.upload(&rows, &[n])?
    };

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

    let intra = gpu.empty(&[b, d, k], DType::F32)?;
    let mut start = 0;
    for (c, &len) in segments.iter().enumerate() {
        // x_c^T a_c, [D, K]: the product sums over the cloud's tokens.
        let xs = View::strided(x, len, d, d, start * d);
        let a = View::strided(&assign, len, k, k, start * k);
        let out = View::strided(&intra, d, k, k, c * d * k);
        let tn = spec(Trans::Yes, Trans::No, None, 0.0, variant);
        matmul::matmul_batched(r, xs, a, out, 1, tn)?;
        start += len;
    }
    let mass = gpu.empty(&[b, k], DType::F32)?;
    run_seg(
        r,
        &MASSES,
        (n, d, k, b),
        0.0,
        &[&mass, &mass, x, &assign, &offsets],
        b * k,
    )?;
    let norms = gpu.empty(&[b, 2 * k], DType::F32)?;
    let p = params([d, k, 0, b], 0.0);
    run(
        r,
        &RESIDUAL,
        &p,
        [&intra, &norms],
        &[&mass, &w.cluster_centers],
        b * k,
    )?;
    let flat = gpu.empty(&[b, d * k], DType::F32)?;
    let p = params([d * k, k, 0, b], 0.0);
    run(
        r,
        &FLATTEN,
        &p,
        [&flat, &flat],
        &[&intra, &norms],
        b * d * k,
    )?;

    let pre = gpu.empty(&[b, o], DType::F32)?;
    let chunks = (d * k).div_ceil(FC2_CHUNK);
    let partial = gpu.empty(&[b, o, chunks], DType::F32)?;
    let p = params([o, d * k, chunks, b], 0.0);
    run(
        r,
        &FC2_PARTIAL,
        &p,
        [&partial, &partial],
        &[&flat, &w.fc2_weight],
        b * o * chunks,
    )?;
    run(
        r,
        &FC2_FINISH,
        &p,
        [&pre, &pre],
        &[&partial, &w.fc2_bias],
        b * o,
    )?;
    run(
        r,
        &NORMALIZE,
        &params([o, 0, 0, b], 0.0),
        [y, y],
        &[&pre],
        b * o,
    )?;
    Ok(NetVladCache {
        assign,
        mass,
        intra,
        norms,
        flat,
        pre,
        segments: segments.to_vec(),
        rows,
    })
}

/// Record the NetVLAD backward from `dy` (`B O` elements: one gradient per cloud of the
/// forward): `dL/dx` and every weight gradient, summed over the clouds. `x` and `cache` must
/// be the forward's; `variant` forces a matrix kernel.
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
    let b = cache.segments.len();
    check_vector(dy, b * w.out_dim, "dy")?;
    if cache.segments.iter().sum::<usize>() != n {
        return Err(Error::Invalid(format!(
            "netvlad: x has {n} rows, the forward {}",
            cache.segments.iter().sum::<usize>()
        )));
    }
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
    let dpre = gpu.empty(&[b, o], DType::F32)?;
    run(
        r,
        &NORMALIZE_BWD,
        &params([o, 0, 0, b], 0.0),
        [&dpre, &dpre],
        &[&cache.pre, dy],
        b * o,
    )?;
    matmul::column_sums(r, &dpre, &g.fc2_bias, beta)?;
    let dflat = gpu.empty(&[b, d * k], DType::F32)?;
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

    // The two normalisations, back to dV; dC = -sum_b mass_b dV_b.
    let dots = gpu.empty(&[b, k], DType::F32)?;
    let p = params([d, k, 1, b], 0.0);
    run(
        r,
        &COLUMN_DOTS,
        &p,
        [&dots, &dots],
        &[&cache.flat, &dflat],
        b * k,
    )?;
    let dv = gpu.empty(&[b, d, k], DType::F32)?;
    let p = params([d, k, 0, b], 0.0);
    let ins = [&cache.intra, &dflat, &cache.norms, &dots];
    run(r, &COLUMNS_BWD, &p, [&dv, &dv], &ins, b * k)?;
    let dc = &g.cluster_centers;
    run_seg(
        r,
        &CENTRES_GRAD,
        (n, d, k, b),
        beta,
        &[dc, dc, &cache.mass, &dv],
        d * k,
    )?;
    if n == 0 {
        return Ok(());
    }

    // V = x^T a - C diag(mass): dx = a dV^T + dlogits FC1, da = x dV - sum_d C dV.
    let cdv = gpu.empty(&[b, k], DType::F32)?;
    let p = params([d, k, 0, b], 0.0);
    run(
        r,
        &COLUMN_DOTS,
        &p,
        [&cdv, &cdv],
        &[&w.cluster_centers, &dv],
        b * k,
    )?;
    // Per cloud: dlogits_c = x_c dV_c and dx_c (+)= a_c dV_c^T.
    let dlogits = gpu.empty(&[n, k], DType::F32)?;
    let mut start = 0;
    for (c, &len) in cache.segments.iter().enumerate() {
        let dv_c = View::strided(&dv, d, k, k, c * d * k);
        let xs = View::strided(x, len, d, d, start * d);
        let out = View::strided(&dlogits, len, k, k, start * k);
        let nn = spec(Trans::No, Trans::No, None, 0.0, variant);
        matmul::matmul_batched(r, xs, dv_c, out, 1, nn)?;
        if let Some(dx) = grads.dx {
            let a = View::strided(&cache.assign, len, k, k, start * k);
            let out = View::strided(dx, len, d, d, start * d);
            let nt = spec(Trans::No, Trans::Yes, None, beta, variant);
            matmul::matmul_batched(r, a, dv_c, out, 1, nt)?;
        }
        start += len;
    }
    run_seg(
        r,
        &ASSIGN_BWD,
        (n, d, k, b),
        0.0,
        &[&dlogits, &dlogits, &cache.assign, &cdv, &cache.rows],
        n,
    )?;
    if let Some(dx) = grads.dx {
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
