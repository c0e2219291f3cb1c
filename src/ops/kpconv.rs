//! KPConv on the device (`shaders/kpconv.wgsl`), forward and backward, rigid and deformable, with
//! the deformed kernel points and the deformation regularisers. The reference is
//! [`crate::cpu::kpconv`] (and [`crate::cpu::loss`] for the regularisers); the conventions are
//! the same: points are flat `x y z` f32, features row-major `[N, C]`, the neighbour matrix
//! `[nq, stride]` u32 with entries `>= ns` meaning the shadow, weights `[K, Cin, Cout]`
//! right-multiplied, K = [`KERNEL_POINTS`].
//!
//! The op is split in two so the heavy part is a matrix product:
//! 1. [`weighted_features`]: `F[q, k, c] = sum_j h(q, j, k) x[n(q, j), c]`, `[nq, K * cin]`,
//!    with the influence `h` computed on the fly (never an `[N, H, K, Cin]` tensor);
//! 2. `y = F W` with [`matmul`] (`W` `[K, Cin, Cout]` row-major is the `[K * Cin, Cout]` matrix).
//!
//! The backward pass is `dF = dY W^T` and `dW = F^T dY` (matmuls), then one gather per query
//! ([`kpconv_backward`]): `G[q, j, c] = sum_k h(q, j, k) dF[q, k, c]` per neighbour slot and,
//! for per-query kernel points, `dL/dkp[q, k]`; finally `dx[s] = sum of G over the slots that
//! name s`, gathered over the inverted neighbour list ([`crate::ops::neighbors::invert`]):
//! deterministic, no atomics. `G` is `[nq * stride, cin]`; past one storage binding it is built
//! in channel chunks.
//!
//! Deformable KPConv (KEYS.md 5.4) chains: a rigid offset KPConv with `3K` outputs, then
//! [`deform_kernel_points`] (`kp~ = kernel_points + sigma (offsets + offset_bias)`), then a
//! KPConv with [`KernelPoints::PerQuery`]. Its backward runs the other way: [`kpconv_backward`]
//! gives `dL/dkp~` (plus the regularisers' [`fitting_loss_backward`] and
//! [`repulsion_loss`] gradients, accumulated into the same tensor), then
//! [`deform_kernel_points_backward`] gives the offset conv's `dy` and the bias gradient.

use bytemuck::{Pod, Zeroable};

use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::ops::elementwise;
use crate::ops::matmul::{self, matmul, MatmulSpec, Trans};
use crate::ops::neighbors::Inverted;
use crate::{Error, Result};

/// Kernel points per KPConv; the kernels are specialised to the paper's 15.
pub const KERNEL_POINTS: usize = 15;

/// Channels per invocation of the weighted-features kernel (`CB` in the shader).
const FEATURE_BLOCK: usize = 8;
/// Channels per invocation of the backward kernels (`CBB` in the shader).
const BACKWARD_BLOCK: usize = 4;

/// Kernel point positions (metres, relative to the query) used by one KPConv call.
#[derive(Clone, Copy, Debug)]
pub enum KernelPoints<'a> {
    /// One set shared by every query (rigid KPConv): f32 `[K * 3]`.
    Shared(&'a Tensor),
    /// One set per query (deformable KPConv's `kp~`): f32 `[nq * K * 3]`.
    PerQuery(&'a Tensor),
}

impl<'a> KernelPoints<'a> {
    fn tensor(&self) -> &'a Tensor {
        match *self {
            KernelPoints::Shared(t) | KernelPoints::PerQuery(t) => t,
        }
    }

    fn is_per_query(&self) -> bool {
        matches!(self, KernelPoints::PerQuery(_))
    }
}

/// The geometry of one KPConv call. The point and index tensors may be longer than needed
/// (device pyramids allocate a capacity); only the first `nq` / `ns` points and `nq * stride`
/// indices are read.
#[derive(Clone, Copy, Debug)]
pub struct KpGeometry<'a> {
    /// Query points, f32 `[>= nq * 3]`.
    pub queries: &'a Tensor,
    /// Support points, f32 `[>= ns * 3]`.
    pub supports: &'a Tensor,
    /// Neighbour matrix, u32 `[>= nq * stride]`; entries `>= ns` are the shadow.
    pub neighbors: &'a Tensor,
    /// Number of queries.
    pub nq: usize,
    /// Number of supports (also the first shadow index).
    pub ns: usize,
    /// Row width of the neighbour matrix.
    pub stride: usize,
    /// Influence extent sigma (metres).
    pub sigma: f32,
    /// Kernel points.
    pub kernel: KernelPoints<'a>,
}

impl KpGeometry<'_> {
    /// Checks types and sizes; every launcher calls it.
    pub fn check(&self) -> Result<()> {
        need(self.queries, DType::F32, self.nq * 3, "queries", false)?;
        need(self.supports, DType::F32, self.ns * 3, "supports", false)?;
        need(
            self.neighbors,
            DType::U32,
            self.nq * self.stride,
            "neighbors",
            false,
        )?;
        let kp = match self.kernel {
            KernelPoints::Shared(_) => KERNEL_POINTS * 3,
            KernelPoints::PerQuery(_) => self.nq * KERNEL_POINTS * 3,
        };
        need(self.kernel.tensor(), DType::F32, kp, "kernel points", true)?;
        if self.sigma.is_nan() || self.sigma <= 0.0 {
            return Err(Error::Invalid(format!(
                "kpconv: sigma must be positive, got {}",
                self.sigma
            )));
        }
        Ok(())
    }
}

/// Checks a tensor's element type and length (`exact`: equal, else at least `n`).
fn need(t: &Tensor, dtype: DType, n: usize, what: &str, exact: bool) -> Result<()> {
    let ok = t.dtype() == dtype && if exact { t.len() == n } else { t.len() >= n };
    if ok {
        return Ok(());
    }
    let rel = if exact { "exactly" } else { "at least" };
    Err(Error::Invalid(format!(
        "kpconv: {what} must hold {rel} {n} {dtype:?} elements, got {:?} {:?}",
        t.shape(),
        t.dtype()
    )))
}

/// The shader's uniform block (`Params` in `shaders/kpconv.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
struct Params {
    nq: u32,
    ns: u32,
    stride: u32,
    cin: u32,
    per_query: u32,
    blocks: u32,
    accumulate: u32,
    outputs: u32,
    sigma: f32,
    scale: f32,
    rho: f32,
    /// Always 1.0 (see `dist2` in the shader: it keeps a GPU compiler from fusing the squared
    /// distances' products into their sums).
    one: f32,
    c_base: u32,
    c_span: u32,
    all_blocks: u32,
    _pad1: u32,
}

impl Default for Params {
    fn default() -> Params {
        Params {
            one: 1.0,
            ..Zeroable::zeroed()
        }
    }
}

impl Params {
    fn of(geo: &KpGeometry<'_>, cin: usize) -> Params {
        Params {
            nq: geo.nq as u32,
            ns: geo.ns as u32,
            stride: geo.stride as u32,
            cin: cin as u32,
            per_query: u32::from(geo.kernel.is_per_query()),
            sigma: geo.sigma,
            ..Params::default()
        }
    }
}

/// Bit of `Params::outputs`: write the per-slot feature gradients G.
const OUT_G: u32 = 1;
/// Bit of `Params::outputs`: write kernel point gradients.
const OUT_KERNEL: u32 = 2;

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const fn kernel(entry: &'static str, bindings: &'static [Access]) -> Kernel {
    Kernel {
        shader: Shader::Kpconv,
        entry,
        bindings,
        workgroup: 64,
    }
}

const FEATURES: Kernel = kernel("kp_features", &[U, R, R, R, R, R, W]);
const BACKWARD_ROWS: Kernel = kernel("kp_backward_rows", &[U, R, R, R, R, R, R, W, W]);
const DX_GATHER: Kernel = kernel("kp_dx_gather", &[U, R, R, R, W]);
const KERNEL_REDUCE: Kernel = kernel("kp_kernel_reduce", &[U, R, W]);
const DEFORM: Kernel = kernel("kp_deform", &[U, R, R, R, W]);
const MIN_D2: Kernel = kernel("kp_min_d2", &[U, R, R, R, R, W, W]);
const FITTING_GRAD: Kernel = kernel("kp_fitting_grad", &[U, R, R, R, R, R, W]);
const REPULSION: Kernel = kernel("kp_repulsion", &[U, R, W, W]);

fn invocations(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Invalid(format!("kpconv: {what} needs {n} invocations")))
}

/// Record `F[q, k, c] = sum_j h(q, j, k) x[n(q, j), c]` into `f` (f32 `[nq * K * cin]`) from
/// support features `x` (f32 `[>= ns * cin]`, no shadow row).
pub fn weighted_features(
    r: &mut Recorder<'_>,
    geo: &KpGeometry<'_>,
    x: &Tensor,
    cin: usize,
    f: &Tensor,
) -> Result<()> {
    geo.check()?;
    need(x, DType::F32, geo.ns * cin, "x", false)?;
    need(f, DType::F32, geo.nq * KERNEL_POINTS * cin, "F", true)?;
    if geo.nq == 0 || cin == 0 {
        return Ok(());
    }
    let blocks = cin.div_ceil(FEATURE_BLOCK);
    let p = Params {
        blocks: blocks as u32,
        ..Params::of(geo, cin)
    };
    r.dispatch(
        &FEATURES,
        &[],
        &p,
        &[
            geo.queries.bind(),
            geo.supports.bind(),
            geo.neighbors.bind(),
            geo.kernel.tensor().bind(),
            x.bind(),
            f.bind(),
        ],
        invocations(geo.nq * blocks, "weighted features")?,
    )
}

/// Record the KPConv forward `y = F W` (`y` f32 `[nq * cout]`, `w` f32 `[K * cin * cout]`).
/// `f`, if given (f32 `[nq * K * cin]`), receives the weighted features for
/// [`kpconv_backward`]; otherwise they are a temporary.
#[allow(clippy::too_many_arguments)]
pub fn kpconv_forward(
    r: &mut Recorder<'_>,
    geo: &KpGeometry<'_>,
    x: &Tensor,
    cin: usize,
    w: &Tensor,
    cout: usize,
    y: &Tensor,
    f: Option<&Tensor>,
) -> Result<()> {
    let kc = KERNEL_POINTS * cin;
    need(w, DType::F32, kc * cout, "W", true)?;
    need(y, DType::F32, geo.nq * cout, "y", true)?;
    let temp;
    let f = match f {
        Some(f) => f,
        None => {
            temp = r.gpu().empty(&[geo.nq * kc], DType::F32)?;
            &temp
        }
    };
    weighted_features(r, geo, x, cin, f)?;
    matmul(
        r,
        &f.reshape(&[geo.nq, kc])?,
        &w.reshape(&[kc, cout])?,
        &y.reshape(&[geo.nq, cout])?,
        MatmulSpec::default(),
    )
}

/// Where [`kpconv_backward`] writes its gradients; `None` skips one.
#[derive(Clone, Copy, Debug, Default)]
pub struct KpConvGrads<'a> {
    /// `dL/dx`, f32 `[ns * cin]`; needs the inverted neighbour list.
    pub dx: Option<&'a Tensor>,
    /// `dL/dW`, f32 `[K * cin * cout]`.
    pub dw: Option<&'a Tensor>,
    /// `dL/dkp~`, f32 `[nq * K * 3]`; only with [`KernelPoints::PerQuery`].
    pub dkernel: Option<&'a Tensor>,
    /// Add to the existing gradients instead of overwriting them.
    pub accumulate: bool,
}

/// The forward pass's tensors that [`kpconv_backward`] reads.
#[derive(Clone, Copy, Debug)]
pub struct KpConvSaved<'a> {
    /// Support features, f32 `[>= ns * cin]`.
    pub x: &'a Tensor,
    /// Input channels.
    pub cin: usize,
    /// Weights, f32 `[K * cin * cout]`.
    pub w: &'a Tensor,
    /// Output channels.
    pub cout: usize,
    /// The weighted features of the forward pass, f32 `[nq * K * cin]` (needed for `dW`).
    pub f: &'a Tensor,
}

/// Record the KPConv backward from `dy` (f32 `[nq * cout]`). `inverted` must be
/// `invert(neighbors, nq, stride, ns)` of the same matrix; it is needed only for `dx`.
pub fn kpconv_backward(
    r: &mut Recorder<'_>,
    geo: &KpGeometry<'_>,
    saved: &KpConvSaved<'_>,
    dy: &Tensor,
    inverted: Option<&Inverted>,
    grads: &KpConvGrads<'_>,
) -> Result<()> {
    let limit = r.gpu().caps().max_storage_binding;
    backward_with_limit(r, geo, saved, dy, inverted, grads, limit)
}

/// [`kpconv_backward`] with `G` chunked to fit `binding_limit` bytes (tests force chunks).
fn backward_with_limit(
    r: &mut Recorder<'_>,
    geo: &KpGeometry<'_>,
    saved: &KpConvSaved<'_>,
    dy: &Tensor,
    inverted: Option<&Inverted>,
    grads: &KpConvGrads<'_>,
    binding_limit: u64,
) -> Result<()> {
    geo.check()?;
    let (nq, cin, cout) = (geo.nq, saved.cin, saved.cout);
    let kc = KERNEL_POINTS * cin;
    need(saved.x, DType::F32, geo.ns * cin, "x", false)?;
    need(saved.w, DType::F32, kc * cout, "W", true)?;
    need(saved.f, DType::F32, nq * kc, "F", true)?;
    need(dy, DType::F32, nq * cout, "dy", true)?;
    let beta = if grads.accumulate { 1.0 } else { 0.0 };
    let dy2 = dy.reshape(&[nq, cout])?;
    if let Some(dw) = grads.dw {
        need(dw, DType::F32, kc * cout, "dW", true)?;
        let spec = MatmulSpec {
            ta: Trans::Yes,
            beta,
            ..MatmulSpec::default()
        };
        matmul(
            r,
            &saved.f.reshape(&[nq, kc])?,
            &dy2,
            &dw.reshape(&[kc, cout])?,
            spec,
        )?;
    }
    if grads.dx.is_none() && grads.dkernel.is_none() {
        return Ok(());
    }
    if grads.dkernel.is_some() && !geo.kernel.is_per_query() {
        return Err(Error::Invalid(
            "kpconv_backward: dkernel needs per-query kernel points (shared ones are fixed)".into(),
        ));
    }
    let df = r.gpu().empty(&[nq, kc], DType::F32)?;
    let spec = MatmulSpec {
        tb: Trans::Yes,
        ..MatmulSpec::default()
    };
    matmul(r, &dy2, &saved.w.reshape(&[kc, cout])?, &df, spec)?;
    let rows = BackwardRows {
        geo,
        x: saved.x,
        cin,
        df: &df,
        accumulate: grads.accumulate,
        binding_limit,
    };
    rows.record(r, grads.dx.map(|dx| (dx, inverted)), grads.dkernel)
}

/// The per-query gather of the backward pass and what follows it.
struct BackwardRows<'a> {
    geo: &'a KpGeometry<'a>,
    x: &'a Tensor,
    cin: usize,
    df: &'a Tensor,
    accumulate: bool,
    /// Largest `G` chunk in bytes (one storage binding).
    binding_limit: u64,
}

impl BackwardRows<'_> {
    fn record(
        &self,
        r: &mut Recorder<'_>,
        dx: Option<(&Tensor, Option<&Inverted>)>,
        dkernel: Option<&Tensor>,
    ) -> Result<()> {
        let geo = self.geo;
        let all_blocks = self.cin.div_ceil(BACKWARD_BLOCK);
        let partial = match dkernel {
            Some(dk) => {
                need(dk, DType::F32, geo.nq * KERNEL_POINTS * 3, "dkernel", true)?;
                let n = geo.nq * all_blocks * KERNEL_POINTS * 3;
                Some(r.gpu().empty(&[n.max(1)], DType::F32)?)
            }
            None => None,
        };
        let base = Params {
            all_blocks: all_blocks as u32,
            accumulate: u32::from(self.accumulate),
            ..Params::of(geo, self.cin)
        };
        match dx {
            Some((dx, inverted)) => {
                let inverted = inverted.ok_or_else(|| {
                    Error::Invalid("kpconv_backward: dx needs the inverted neighbour list".into())
                })?;
                need(dx, DType::F32, geo.ns * self.cin, "dx", true)?;
                let span = self.channel_span()?;
                for c_base in (0..self.cin).step_by(span) {
                    let p = Params {
                        c_base: c_base as u32,
                        c_span: span as u32,
                        ..base
                    };
                    // Fresh and zero-filled: the rows kernel leaves out-of-reach slots alone.
                    let g = r
                        .gpu()
                        .zeros(&[(geo.nq * geo.stride * span).max(1)], DType::F32)?;
                    // Each chunk also writes the kernel point partials of its own blocks.
                    self.rows(r, &p, Some(&g), partial.as_ref())?;
                    gather_dx(r, &p, inverted, &g, dx)?;
                }
            }
            None => {
                let span = all_blocks * BACKWARD_BLOCK;
                let p = Params {
                    c_span: span as u32,
                    ..base
                };
                self.rows(r, &p, None, partial.as_ref())?;
            }
        }
        if let (Some(dk), Some(partial)) = (dkernel, partial.as_ref()) {
            r.dispatch(
                &KERNEL_REDUCE,
                &[],
                &base,
                &[partial.bind(), dk.bind()],
                invocations(geo.nq * KERNEL_POINTS * 3, "kernel point gradients")?,
            )?;
        }
        Ok(())
    }

    /// Channels per backward chunk: all of them when `G` fits one storage binding, else the
    /// most whole blocks that do.
    fn channel_span(&self) -> Result<usize> {
        let slots = (self.geo.nq * self.geo.stride).max(1) as u64;
        let limit = self.binding_limit;
        let fit = (limit / (slots * 4)) as usize / BACKWARD_BLOCK * BACKWARD_BLOCK;
        if fit == 0 {
            return Err(Error::TooLarge {
                what: format!("KPConv backward rows ({slots} neighbour slots)"),
                bytes: slots * 4 * BACKWARD_BLOCK as u64,
                limit,
                remedy: "use fewer points per batch or lower neighbour limits".into(),
            });
        }
        Ok(fit.min(self.cin.div_ceil(BACKWARD_BLOCK) * BACKWARD_BLOCK))
    }

    fn rows(
        &self,
        r: &mut Recorder<'_>,
        p: &Params,
        g: Option<&Tensor>,
        partial: Option<&Tensor>,
    ) -> Result<()> {
        let blocks = (p.c_span as usize)
            .min(self.cin - p.c_base as usize)
            .div_ceil(BACKWARD_BLOCK);
        let p = Params {
            blocks: blocks as u32,
            outputs: if g.is_some() { OUT_G } else { 0 }
                | if partial.is_some() { OUT_KERNEL } else { 0 },
            ..*p
        };
        // Unused outputs still need a buffer in their slot (never written: the flags say so);
        // a read-write slot must not alias another binding, hence fresh ones.
        let dummy = r.gpu().empty(&[1], DType::F32)?;
        let dummy2 = r.gpu().empty(&[1], DType::F32)?;
        let geo = self.geo;
        r.dispatch(
            &BACKWARD_ROWS,
            &[],
            &p,
            &[
                geo.queries.bind(),
                geo.supports.bind(),
                geo.neighbors.bind(),
                geo.kernel.tensor().bind(),
                self.x.bind(),
                self.df.bind(),
                g.unwrap_or(&dummy).bind(),
                partial.unwrap_or(&dummy2).bind(),
            ],
            invocations(geo.nq * blocks, "backward rows")?,
        )
    }
}

fn gather_dx(
    r: &mut Recorder<'_>,
    p: &Params,
    inverted: &Inverted,
    g: &Tensor,
    dx: &Tensor,
) -> Result<()> {
    let ns = p.ns as usize;
    if ns == 0 {
        return Ok(());
    }
    need(
        &inverted.start,
        DType::U32,
        ns + 1,
        "inverted starts",
        false,
    )?;
    let blocks = (p.c_span as usize)
        .min(p.cin as usize - p.c_base as usize)
        .div_ceil(BACKWARD_BLOCK);
    let p = Params {
        blocks: blocks as u32,
        ..*p
    };
    r.dispatch(
        &DX_GATHER,
        &[],
        &p,
        &[
            inverted.entries.bind(),
            inverted.start.bind(),
            g.bind(),
            dx.bind(),
        ],
        invocations(ns * blocks, "dx gather")?,
    )
}

/// Record the deformed kernel points `out[q, k] = kernel_points[k] + sigma (offsets[q, 3k + c]
/// + offset_bias[3k + c])`: `offsets` f32 `[nq * 3K]` (the offset KPConv's output),
/// `offset_bias` f32 `[3K]`, `kernel_points` f32 `[K * 3]`, `out` f32 `[nq * K * 3]`.
pub fn deform_kernel_points(
    r: &mut Recorder<'_>,
    offsets: &Tensor,
    offset_bias: &Tensor,
    kernel_points: &Tensor,
    nq: usize,
    sigma: f32,
    out: &Tensor,
) -> Result<()> {
    let n = nq * KERNEL_POINTS * 3;
    need(offsets, DType::F32, n, "offsets", true)?;
    need(
        offset_bias,
        DType::F32,
        KERNEL_POINTS * 3,
        "offset_bias",
        true,
    )?;
    need(
        kernel_points,
        DType::F32,
        KERNEL_POINTS * 3,
        "kernel points",
        true,
    )?;
    need(out, DType::F32, n, "deformed kernel points", true)?;
    if nq == 0 {
        return Ok(());
    }
    let p = Params {
        nq: nq as u32,
        sigma,
        ..Params::default()
    };
    r.dispatch(
        &DEFORM,
        &[],
        &p,
        &[
            offsets.bind(),
            offset_bias.bind(),
            kernel_points.bind(),
            out.bind(),
        ],
        invocations(n, "deform")?,
    )
}

/// Record the backward of [`deform_kernel_points`] from `dkernel` (f32 `[nq * K * 3]`):
/// `d_offsets = sigma dkernel` (overwritten; it is the offset KPConv's `dy`) and
/// `d_bias (+)= sigma sum_q dkernel[q]` (f32 `[3K]`, added when `accumulate`).
pub fn deform_kernel_points_backward(
    r: &mut Recorder<'_>,
    dkernel: &Tensor,
    nq: usize,
    sigma: f32,
    d_offsets: &Tensor,
    d_bias: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let n = nq * KERNEL_POINTS * 3;
    need(dkernel, DType::F32, n, "dkernel", true)?;
    need(d_offsets, DType::F32, n, "d_offsets", true)?;
    need(d_bias, DType::F32, KERNEL_POINTS * 3, "d_bias", true)?;
    r.copy(dkernel, 0, d_offsets, 0, n)?;
    elementwise::affine(r, d_offsets, sigma, 0.0)?;
    let beta = if accumulate { 1.0 } else { 0.0 };
    matmul::column_sums(
        r,
        &d_offsets.reshape(&[nq, KERNEL_POINTS * 3])?,
        d_bias,
        beta,
    )
}

/// The nearest neighbour of every deformed kernel point, for the fitting regulariser.
#[derive(Clone, Debug)]
pub struct MinD2 {
    /// f32 `[nq * K]`: `min_j |d_qj - kp~[q, k]|^2` over the whole row, shadows included.
    pub d2: Tensor,
    /// u32 `[nq * K]`: the slot j attaining it (the first one on ties).
    pub argmin: Tensor,
}

/// Record [`MinD2`] of a geometry (normally with per-query kernel points; rows need
/// `stride > 0`).
pub fn min_d2(r: &mut Recorder<'_>, geo: &KpGeometry<'_>) -> Result<MinD2> {
    geo.check()?;
    if geo.stride == 0 {
        return Err(Error::Invalid("min_d2: empty neighbour rows".into()));
    }
    let n = geo.nq * KERNEL_POINTS;
    let out = MinD2 {
        d2: r.gpu().empty(&[n.max(1)], DType::F32)?,
        argmin: r.gpu().empty(&[n.max(1)], DType::U32)?,
    };
    if n == 0 {
        return Ok(out);
    }
    r.dispatch(
        &MIN_D2,
        &[],
        &Params::of(geo, 0),
        &[
            geo.queries.bind(),
            geo.supports.bind(),
            geo.neighbors.bind(),
            geo.kernel.tensor().bind(),
            out.d2.bind(),
            out.argmin.bind(),
        ],
        invocations(n, "min_d2")?,
    )?;
    Ok(out)
}

/// Record the mean of `values` (f32 `[n]`) times `scale` into `loss` (f32 `[1]`), in a fixed
/// order (deterministic).
fn scaled_mean(
    r: &mut Recorder<'_>,
    values: &Tensor,
    n: usize,
    scale: f64,
    loss: &Tensor,
) -> Result<()> {
    need(loss, DType::F32, 1, "loss", true)?;
    if n == 0 {
        r.zero(loss);
        return Ok(());
    }
    matmul::column_sums(r, &values.reshape(&[n, 1])?, loss, 0.0)?;
    elementwise::affine(r, loss, (scale / n as f64) as f32, 0.0)
}

/// Record the fitting loss of one deformable layer, `mean(min_d2) / sigma^2`, into `loss`
/// (f32 `[1]`, overwritten).
pub fn fitting_loss(
    r: &mut Recorder<'_>,
    min: &MinD2,
    nq: usize,
    sigma: f32,
    loss: &Tensor,
) -> Result<()> {
    let sigma = f64::from(sigma);
    scaled_mean(r, &min.d2, nq * KERNEL_POINTS, 1.0 / (sigma * sigma), loss)
}

/// Record `dkernel (+)= upstream * dL_fit/dkp~ = upstream * 2 (kp~ - d_j*) / (nq K sigma^2)`
/// (f32 `[nq * K * 3]`), with `upstream` the loss's weight (2 in `L_reg = 2 L_fit + L_rep`).
pub fn fitting_loss_backward(
    r: &mut Recorder<'_>,
    geo: &KpGeometry<'_>,
    min: &MinD2,
    upstream: f32,
    dkernel: &Tensor,
    accumulate: bool,
) -> Result<()> {
    geo.check()?;
    let n = geo.nq * KERNEL_POINTS;
    need(dkernel, DType::F32, n * 3, "dkernel", true)?;
    if n == 0 {
        return Ok(());
    }
    let sigma = f64::from(geo.sigma);
    let p = Params {
        scale: (f64::from(upstream) * 2.0 / (n as f64 * sigma * sigma)) as f32,
        accumulate: u32::from(accumulate),
        ..Params::of(geo, 0)
    };
    r.dispatch(
        &FITTING_GRAD,
        &[],
        &p,
        &[
            geo.queries.bind(),
            geo.supports.bind(),
            geo.neighbors.bind(),
            geo.kernel.tensor().bind(),
            min.argmin.bind(),
            dkernel.bind(),
        ],
        invocations(n, "fitting gradient")?,
    )
}

/// Where [`repulsion_loss`] adds its gradient.
#[derive(Clone, Copy, Debug)]
pub struct RepulsionGrad<'a> {
    /// f32 `[nq * K * 3]`.
    pub dkernel: &'a Tensor,
    /// The loss's weight (1 in `L_reg = 2 L_fit + L_rep`).
    pub upstream: f32,
    /// Add to `dkernel` instead of overwriting it.
    pub accumulate: bool,
}

/// Record the repulsion loss of one deformable layer from its deformed kernel points
/// (f32 `[nq * K * 3]`, metres), `sum_k (1/K) mean_q sum_{j != k} min(|u_qk - u_qj| - rho,
/// 0)^2` with `u = kp~ / sigma`, into `loss` (f32 `[1]`, overwritten), and optionally its
/// gradient with the partners detached, as the reference computes it (half the full
/// derivative; see [`crate::cpu::loss::repulsion_loss_bwd`]).
pub fn repulsion_loss(
    r: &mut Recorder<'_>,
    deformed: &Tensor,
    nq: usize,
    sigma: f32,
    rho: f32,
    loss: &Tensor,
    grad: Option<RepulsionGrad<'_>>,
) -> Result<()> {
    let n = nq * KERNEL_POINTS;
    need(deformed, DType::F32, n * 3, "deformed kernel points", true)?;
    if let Some(g) = grad {
        need(g.dkernel, DType::F32, n * 3, "dkernel", true)?;
    }
    if sigma.is_nan() || sigma <= 0.0 {
        return Err(Error::Invalid(format!(
            "repulsion: sigma must be positive, got {sigma}"
        )));
    }
    let rows = r.gpu().empty(&[n.max(1)], DType::F32)?;
    if n > 0 {
        let upstream = grad.map_or(0.0, |g| f64::from(g.upstream));
        let p = Params {
            nq: nq as u32,
            sigma,
            rho,
            scale: (upstream * 2.0 / (n as f64 * f64::from(sigma))) as f32,
            accumulate: u32::from(grad.is_some_and(|g| g.accumulate)),
            outputs: if grad.is_some() { OUT_KERNEL } else { 0 },
            ..Params::default()
        };
        let dummy = r.gpu().empty(&[1], DType::F32)?;
        let dk = grad.map_or(&dummy, |g| g.dkernel);
        r.dispatch(
            &REPULSION,
            &[],
            &p,
            &[deformed.bind(), rows.bind(), dk.bind()],
            invocations(n, "repulsion")?,
        )?;
    }
    // mean_q (1/K) sum_k row[q, k] = mean over all nq * K rows.
    scaled_mean(r, &rows, n, 1.0, loss)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::neighbors::invert;
    use crate::rng::Rng;
    use crate::Gpu;

    const K: usize = KERNEL_POINTS;

    fn upload(gpu: &Gpu, v: &[f32]) -> Tensor {
        gpu.upload(v, &[v.len()]).unwrap()
    }

    /// Backward with `G` forced into channel chunks (as past a storage binding) equals the
    /// one-chunk result bit for bit: same sums in the same order.
    #[test]
    fn chunked_backward_rows_match_one_chunk() {
        let gpu = Gpu::new().expect("the test suite needs a Vulkan adapter");
        let mut rng = Rng::new(5);
        let (nq, ns, stride, cin, cout) = (9usize, 20usize, 6usize, 37usize, 5usize);
        let mut pts = |n: usize| -> Vec<f32> { (0..3 * n).map(|_| 0.3 * rng.f32()).collect() };
        let (qs, ss) = (pts(nq), pts(ns));
        let kp: Vec<f32> = (0..nq * K * 3).map(|_| 0.1 * (rng.f32() - 0.5)).collect();
        let nb: Vec<u32> = (0..nq * stride)
            .map(|_| rng.below(ns + 2).min(ns) as u32)
            .collect();
        let x: Vec<f32> = (0..ns * cin).map(|_| rng.f32() - 0.5).collect();
        let w: Vec<f32> = (0..K * cin * cout).map(|_| rng.f32() - 0.5).collect();
        let dy: Vec<f32> = (0..nq * cout).map(|_| rng.f32() - 0.5).collect();
        let (tq, ts, tk, tx, tw, tdy) = (
            upload(&gpu, &qs),
            upload(&gpu, &ss),
            upload(&gpu, &kp),
            upload(&gpu, &x),
            upload(&gpu, &w),
            upload(&gpu, &dy),
        );
        let tn = gpu.upload(&nb, &[nb.len()]).unwrap();
        let geo = KpGeometry {
            queries: &tq,
            supports: &ts,
            neighbors: &tn,
            nq,
            ns,
            stride,
            sigma: 0.1,
            kernel: KernelPoints::PerQuery(&tk),
        };
        let f = gpu.zeros(&[nq * K * cin], DType::F32).unwrap();
        let y = gpu.zeros(&[nq * cout], DType::F32).unwrap();
        let mut outs = Vec::new();
        // 8 channels per chunk: five chunks, the last one partial.
        for limit in [u64::MAX, (nq * stride * 8 * 4) as u64] {
            let dx = gpu.zeros(&[ns * cin], DType::F32).unwrap();
            let dk = gpu.zeros(&[nq * K * 3], DType::F32).unwrap();
            let mut r = gpu.recorder("chunk test");
            kpconv_forward(&mut r, &geo, &tx, cin, &tw, cout, &y, Some(&f)).unwrap();
            let inv = invert(&mut r, &tn, nq, stride, ns).unwrap();
            let saved = KpConvSaved {
                x: &tx,
                cin,
                w: &tw,
                cout,
                f: &f,
            };
            let grads = KpConvGrads {
                dx: Some(&dx),
                dkernel: Some(&dk),
                ..KpConvGrads::default()
            };
            backward_with_limit(&mut r, &geo, &saved, &tdy, Some(&inv), &grads, limit).unwrap();
            r.submit().unwrap();
            outs.push((gpu.read::<f32>(&dx).unwrap(), gpu.read::<f32>(&dk).unwrap()));
        }
        assert!(outs[0].0.iter().any(|&v| v != 0.0), "dx is all zero");
        assert_eq!(outs[0], outs[1], "chunked G changes dx or dkernel");
    }
}
