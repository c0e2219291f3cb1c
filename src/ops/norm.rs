//! Batch norm and layer norm on the device (`shaders/norm.wgsl`), forward and backward. The
//! CPU reference is [`crate::cpu::norm`]: batch norm normalises each channel over all `N` rows
//! (KPConv's `BatchNormBlock`), layer norm each row over its channels; eps `1e-5`.
//!
//! Statistics are fixed-order block sums (one invocation per block of [`SPAN`] rows and
//! channel, then one per channel over the blocks), never atomics, so every result is
//! bit-for-bit reproducible. The mean is summed first and the variance from the centred values
//! in a second pass, as the reference does. Stats tensors are `[2, C]` (batch norm) or
//! `[2, N]` (layer norm): the mean, then `1 / sqrt(var + eps)`.

use crate::cpu::norm::{BN_MOMENTUM, NORM_EPS};
use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

/// Rows summed by one invocation of the first reduction pass.
pub const SPAN: usize = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    span: u32,
    mode: u32,
    momentum: f32,
    eps: f32,
    flags: u32,
    _pad: u32,
}

/// `bn_partial` modes (see the shader).
#[derive(Clone, Copy)]
#[repr(u32)]
enum Partial {
    SumX = 0,
    SumSq = 1,
    GradChannel = 2,
    GradRow = 3,
}

/// `bn_finish` modes.
#[derive(Clone, Copy)]
#[repr(u32)]
enum Finish {
    Mean = 0,
    Var = 1,
    Eval = 2,
    Grad = 3,
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const PARTIAL: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "bn_partial",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
const FINISH: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "bn_finish",
    bindings: &[U, R, W, W, W],
    workgroup: 64,
};
const APPLY: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "bn_apply",
    bindings: &[U, R, R, R, R, W],
    workgroup: 64,
};
const BN_DX: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "bn_dx",
    bindings: &[U, R, R, R, R, R, W],
    workgroup: 64,
};
const LN_FORWARD: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "ln_forward",
    bindings: &[U, R, R, R, W, W],
    workgroup: 64,
};
const LN_DX: Kernel = Kernel {
    shader: Shader::Norm,
    entry: "ln_dx",
    bindings: &[U, R, R, R, R, W],
    workgroup: 64,
};

/// The tensors of one batch-norm layer (all `[C]` f32).
#[derive(Clone, Copy, Debug)]
pub struct BatchNorm<'a> {
    /// Scale (gamma).
    pub weight: &'a Tensor,
    /// Shift (beta).
    pub bias: &'a Tensor,
    /// Running mean, updated in place by a training forward.
    pub running_mean: &'a Tensor,
    /// Running (unbiased) variance, updated in place by a training forward.
    pub running_var: &'a Tensor,
}

/// Where a normalisation backward writes its gradients.
#[derive(Clone, Copy, Debug)]
pub struct NormGradients<'a> {
    /// `dL/dx`, the shape of `x`; `None` when the input needs no gradient.
    pub dx: Option<&'a Tensor>,
    /// `dL/dweight`, `[C]`.
    pub dweight: &'a Tensor,
    /// `dL/dbias`, `[C]`.
    pub dbias: &'a Tensor,
    /// Add to the existing `dweight` and `dbias` instead of overwriting them.
    pub accumulate: bool,
}

fn features(x: &Tensor, what: &str) -> Result<(usize, usize)> {
    match (x.shape(), x.dtype()) {
        (&[n, c], DType::F32) if c > 0 => Ok((n, c)),
        (s, d) => Err(Error::Invalid(format!(
            "{what}: features must be a 2-D f32 tensor [N, C] with C > 0, got {s:?} {d:?}"
        ))),
    }
}

fn expect_len(t: &Tensor, len: usize, what: &str) -> Result<()> {
    if t.len() != len || t.dtype() != DType::F32 {
        return Err(Error::Invalid(format!(
            "{what} is {:?} {:?}, expected {len} f32",
            t.shape(),
            t.dtype()
        )));
    }
    Ok(())
}

fn invocations(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Invalid(format!("{what}: {n} invocations are too many")))
}

fn params(rows: usize, cols: usize, mode: u32, flags: u32) -> Params {
    Params {
        rows: rows as u32,
        cols: cols as u32,
        span: SPAN as u32,
        mode,
        momentum: BN_MOMENTUM as f32,
        eps: NORM_EPS as f32,
        flags,
        _pad: 0,
    }
}

/// Block sums of mode `mode` over `x` (and `dy`, `stats`), returned as `[2 * blocks, cols]`.
fn partial(
    r: &mut Recorder<'_>,
    (rows, cols): (usize, usize),
    mode: Partial,
    x: &Tensor,
    dy: &Tensor,
    stats: &Tensor,
) -> Result<Tensor> {
    let blocks = rows.div_ceil(SPAN).max(1);
    let part = r.gpu().empty(&[2 * blocks, cols], DType::F32)?;
    let p = params(rows, cols, mode as u32, 0);
    let n = invocations(blocks * cols, "batch norm sums")?;
    r.dispatch(
        &PARTIAL,
        &[],
        &p,
        &[x.bind(), dy.bind(), stats.bind(), part.bind()],
        n,
    )?;
    Ok(part)
}

/// One `bn_finish` pass: `out` is the stats (or fresh sums), `a` and `b` the running mean and
/// variance (or `dweight` and `dbias`).
fn finish(
    r: &mut Recorder<'_>,
    (rows, cols): (usize, usize),
    (mode, flags): (Finish, u32),
    part: &Tensor,
    [out, a, b]: [&Tensor; 3],
) -> Result<()> {
    let p = params(rows, cols, mode as u32, flags);
    let n = invocations(cols, "batch norm finish")?;
    r.dispatch(
        &FINISH,
        &[],
        &p,
        &[part.bind(), out.bind(), a.bind(), b.bind()],
        n,
    )
}

fn check_layer(bn: &BatchNorm<'_>, c: usize) -> Result<()> {
    expect_len(bn.weight, c, "batch norm weight")?;
    expect_len(bn.bias, c, "batch norm bias")?;
    expect_len(bn.running_mean, c, "batch norm running_mean")?;
    expect_len(bn.running_var, c, "batch norm running_var")
}

fn apply(
    r: &mut Recorder<'_>,
    (rows, cols): (usize, usize),
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stats: &Tensor,
    y: &Tensor,
) -> Result<()> {
    expect_len(y, rows * cols, "batch norm output")?;
    let p = params(rows, cols, 0, 0);
    let n = invocations(rows * cols, "batch norm")?;
    r.dispatch(
        &APPLY,
        &[],
        &p,
        &[x.bind(), weight.bind(), bias.bind(), stats.bind(), y.bind()],
        n,
    )
}

/// Record a training-mode batch norm of `x` (`[N, C]`) into `y`: batch mean and biased
/// variance normalise, and the running statistics move by momentum 0.02 with the unbiased
/// variance. Returns the batch stats (`[2, C]`: mean, `1 / sqrt(var + eps)`) for the backward.
pub fn batch_norm_train_forward(
    r: &mut Recorder<'_>,
    bn: &BatchNorm<'_>,
    x: &Tensor,
    y: &Tensor,
) -> Result<Tensor> {
    let shape = features(x, "batch norm")?;
    check_layer(bn, shape.1)?;
    let stats = r.gpu().empty(&[2, shape.1], DType::F32)?;
    let (rm, rv) = (bn.running_mean, bn.running_var);
    let sums = partial(r, shape, Partial::SumX, x, x, &stats)?;
    finish(r, shape, (Finish::Mean, 0), &sums, [&stats, rm, rv])?;
    let squares = partial(r, shape, Partial::SumSq, x, x, &stats)?;
    finish(r, shape, (Finish::Var, 1), &squares, [&stats, rm, rv])?;
    apply(r, shape, x, bn.weight, bn.bias, &stats, y)?;
    Ok(stats)
}

/// The stats tensor `[2, C]` of the running statistics (inference mode).
fn eval_stats(r: &mut Recorder<'_>, bn: &BatchNorm<'_>, shape: (usize, usize)) -> Result<Tensor> {
    let stats = r.gpu().empty(&[2, shape.1], DType::F32)?;
    // The block-sum binding is unused in this mode; any read-only tensor fills the slot.
    let running = [&stats, bn.running_mean, bn.running_var];
    finish(r, shape, (Finish::Eval, 0), bn.weight, running)?;
    Ok(stats)
}

/// Record an inference-mode batch norm (running statistics) of `x` (`[N, C]`) into `y`.
pub fn batch_norm_eval_forward(
    r: &mut Recorder<'_>,
    bn: &BatchNorm<'_>,
    x: &Tensor,
    y: &Tensor,
) -> Result<()> {
    let shape = features(x, "batch norm")?;
    check_layer(bn, shape.1)?;
    let stats = eval_stats(r, bn, shape)?;
    apply(r, shape, x, bn.weight, bn.bias, &stats, y)
}

/// `dweight` and `dbias` from `sum dy` and `sum dy xhat`; returns the fresh sums
/// (`[2, C]`: `sum dy`, `sum dy xhat`) for the `dx` pass.
fn param_grads(
    r: &mut Recorder<'_>,
    (rows, cols): (usize, usize),
    mode: Partial,
    (x, dy, stats): (&Tensor, &Tensor, &Tensor),
    grads: &NormGradients<'_>,
) -> Result<Tensor> {
    expect_len(dy, rows * cols, "normalisation dy")?;
    expect_len(grads.dweight, cols, "normalisation dweight")?;
    expect_len(grads.dbias, cols, "normalisation dbias")?;
    let part = partial(r, (rows, cols), mode, x, dy, stats)?;
    let sums = r.gpu().empty(&[2, cols], DType::F32)?;
    let flags = u32::from(grads.accumulate);
    let (dw, db) = (grads.dweight, grads.dbias);
    finish(
        r,
        (rows, cols),
        (Finish::Grad, flags),
        &part,
        [&sums, dw, db],
    )?;
    Ok(sums)
}

fn bn_dx(
    r: &mut Recorder<'_>,
    (rows, cols): (usize, usize),
    (x, dy, weight, stats, sums): (&Tensor, &Tensor, &Tensor, &Tensor, &Tensor),
    dx: &Tensor,
) -> Result<()> {
    expect_len(dx, rows * cols, "batch norm dx")?;
    let p = params(rows, cols, 0, 0);
    let n = invocations(rows * cols, "batch norm dx")?;
    r.dispatch(
        &BN_DX,
        &[],
        &p,
        &[
            x.bind(),
            dy.bind(),
            weight.bind(),
            stats.bind(),
            sums.bind(),
            dx.bind(),
        ],
        n,
    )
}

/// Record the training-mode batch norm backward (through the batch statistics): `stats` is
/// what [`batch_norm_train_forward`] returned for this `x`.
pub fn batch_norm_train_backward(
    r: &mut Recorder<'_>,
    x: &Tensor,
    dy: &Tensor,
    weight: &Tensor,
    stats: &Tensor,
    grads: &NormGradients<'_>,
) -> Result<()> {
    let shape = features(x, "batch norm backward")?;
    expect_len(weight, shape.1, "batch norm weight")?;
    expect_len(stats, 2 * shape.1, "batch norm stats")?;
    let tensors = (x, dy, stats);
    let sums = param_grads(r, shape, Partial::GradChannel, tensors, grads)?;
    match grads.dx {
        Some(dx) => bn_dx(r, shape, (x, dy, weight, stats, &sums), dx),
        None => Ok(()),
    }
}

/// Record a layer norm of each row of `x` (`[N, C]`) into `y`; returns the per-row stats
/// (`[2, N]`: mean, `1 / sqrt(var + eps)`) for the backward.
pub fn layer_norm_forward(
    r: &mut Recorder<'_>,
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    y: &Tensor,
) -> Result<Tensor> {
    let (rows, cols) = features(x, "layer norm")?;
    expect_len(weight, cols, "layer norm weight")?;
    expect_len(bias, cols, "layer norm bias")?;
    expect_len(y, rows * cols, "layer norm output")?;
    let stats = r.gpu().empty(&[2, rows], DType::F32)?;
    let p = params(rows, cols, 0, 0);
    let n = invocations(rows, "layer norm")?;
    r.dispatch(
        &LN_FORWARD,
        &[],
        &p,
        &[x.bind(), weight.bind(), bias.bind(), stats.bind(), y.bind()],
        n,
    )?;
    Ok(stats)
}

/// Record the layer norm backward; `stats` is what [`layer_norm_forward`] returned for `x`.
pub fn layer_norm_backward(
    r: &mut Recorder<'_>,
    x: &Tensor,
    dy: &Tensor,
    weight: &Tensor,
    stats: &Tensor,
    grads: &NormGradients<'_>,
) -> Result<()> {
    let (rows, cols) = features(x, "layer norm backward")?;
    expect_len(weight, cols, "layer norm weight")?;
    expect_len(stats, 2 * rows, "layer norm stats")?;
    param_grads(r, (rows, cols), Partial::GradRow, (x, dy, stats), grads)?;
    let Some(dx) = grads.dx else {
        return Ok(());
    };
    expect_len(dx, rows * cols, "layer norm dx")?;
    let p = params(rows, cols, 0, 0);
    let n = invocations(rows, "layer norm dx")?;
    r.dispatch(
        &LN_DX,
        &[],
        &p,
        &[x.bind(), dy.bind(), weight.bind(), stats.bind(), dx.bind()],
        n,
    )
}
