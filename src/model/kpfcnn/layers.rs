//! The small layers every block is made of, forward and backward: KPFCNN's "unary" (a
//! bias-free Linear, BatchNorm, optional LeakyReLU), a BatchNorm on its own, and a Linear with
//! bias (the segmentation head).
//!
//! Backward passes ADD into their gradients: parameter gradients are zeroed once per step
//! ([`crate::model::DeviceParams::zero_grads`]) and activation gradients start as fresh zero
//! tensors, so a tensor used twice (a skip connection, an input feeding both branches of a
//! resnet block) just receives two contributions.

use crate::gpu::{DType, Recorder, Tensor};
use crate::model::DeviceParams;
use crate::ops::activation::{activation_backward, leaky_relu_inplace, LEAKY_SLOPE};
use crate::ops::matmul::{linear_backward, linear_forward, LinearGradients};
use crate::ops::norm::{
    batch_norm_eval_forward, batch_norm_train_backward, batch_norm_train_forward, BatchNorm,
    NormGradients,
};
use crate::{Error, Result};

/// Inference (BatchNorm on running statistics) or training (batch statistics, running
/// statistics updated, activations kept for the backward pass, regularisers computed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Training mode.
    Train,
    /// Inference mode.
    Eval,
}

/// One normalised stage's saved tensors: the pre-BN input, the batch statistics (training
/// only) and the output (after the LeakyReLU when there is one).
#[derive(Clone, Debug)]
pub struct Normed {
    /// BN input `[n, c]`.
    pub pre: Tensor,
    /// Batch statistics `[2, c]` (training mode).
    pub stats: Option<Tensor>,
    /// Output `[n, c]`.
    pub y: Tensor,
}

/// A fresh f32 tensor `[rows, cols]` (unspecified contents).
pub fn empty(r: &Recorder<'_>, rows: usize, cols: usize) -> Result<Tensor> {
    r.gpu().empty(&[rows, cols], DType::F32)
}

/// A fresh zero f32 tensor `[rows, cols]` (a gradient that receives contributions).
pub fn zeros(r: &Recorder<'_>, rows: usize, cols: usize) -> Result<Tensor> {
    r.gpu().zeros(&[rows, cols], DType::F32)
}

/// `t` seen as `[rows, cols]`.
pub fn mat(t: &Tensor, rows: usize, cols: usize) -> Result<Tensor> {
    t.reshape(&[rows, cols])
}

/// The tensors of `BatchNormBlock` `prefix` (keys `<prefix>.batch_norm.*`).
pub fn batch_norm<'a>(p: &'a DeviceParams, prefix: &str) -> Result<BatchNorm<'a>> {
    Ok(BatchNorm {
        weight: p.get(&format!("{prefix}.batch_norm.weight"))?,
        bias: p.get(&format!("{prefix}.batch_norm.bias"))?,
        running_mean: p.get(&format!("{prefix}.batch_norm.running_mean"))?,
        running_var: p.get(&format!("{prefix}.batch_norm.running_var"))?,
    })
}

/// Record BN (`prefix`) of `pre` (`[n, c]`), then LeakyReLU when `act`.
pub fn norm_forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    pre: Tensor,
    mode: Mode,
    act: bool,
) -> Result<Normed> {
    let (n, c) = (pre.shape()[0], pre.shape()[1]);
    let bn = batch_norm(p, prefix)?;
    let y = empty(r, n, c)?;
    let stats = match mode {
        Mode::Train => Some(batch_norm_train_forward(r, &bn, &pre, &y)?),
        Mode::Eval => {
            batch_norm_eval_forward(r, &bn, &pre, &y)?;
            None
        }
    };
    if act {
        leaky_relu_inplace(r, &y, LEAKY_SLOPE)?;
    }
    Ok(Normed { pre, stats, y })
}

/// Record the backward of [`norm_forward`] from `dy` (the output's gradient); returns the
/// gradient of `pre` (a fresh tensor) and adds to the BN parameters' gradients.
pub fn norm_backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    saved: &Normed,
    act: bool,
    dy: &Tensor,
) -> Result<Tensor> {
    let stats = saved.stats.as_ref().ok_or_else(|| {
        Error::Invalid("backward through a batch norm run in inference mode".into())
    })?;
    let (n, c) = (saved.pre.shape()[0], saved.pre.shape()[1]);
    let g = if act {
        let g = empty(r, n, c)?;
        activation_backward(r, &saved.y, dy, &g, LEAKY_SLOPE)?;
        g
    } else {
        dy.clone()
    };
    let dpre = empty(r, n, c)?;
    let weight = p.get(&format!("{prefix}.batch_norm.weight"))?;
    let grads = NormGradients {
        dx: Some(&dpre),
        dweight: p.grad(&format!("{prefix}.batch_norm.weight"))?,
        dbias: p.grad(&format!("{prefix}.batch_norm.bias"))?,
        accumulate: true,
    };
    batch_norm_train_backward(r, &saved.pre, &g, weight, stats, &grads)?;
    Ok(dpre)
}

/// Record KPFCNN's `UnaryBlock` `prefix`: `x W^T` (no bias) -> BN -> LeakyReLU when `act`.
/// `x` is `[n, cin]`; the weight `<prefix>.mlp.weight` is `[cout, cin]`.
pub fn unary_forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    x: &Tensor,
    cout: usize,
    mode: Mode,
    act: bool,
) -> Result<Normed> {
    let (n, cin) = (x.shape()[0], x.shape()[1]);
    let w = mat(p.get(&format!("{prefix}.mlp.weight"))?, cout, cin)?;
    let lin = empty(r, n, cout)?;
    linear_forward(r, x, &w, None, &lin)?;
    norm_forward(r, p, &format!("{prefix}.batch_norm"), lin, mode, act)
}

/// Record the backward of [`unary_forward`]: adds to the weight and BN gradients and, when
/// `dx` is given, to the input's gradient (`[n, cin]`).
#[allow(clippy::too_many_arguments)]
pub fn unary_backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    x: &Tensor,
    saved: &Normed,
    act: bool,
    dy: &Tensor,
    dx: Option<&Tensor>,
) -> Result<()> {
    let (n, cin) = (x.shape()[0], x.shape()[1]);
    let cout = saved.pre.shape()[1];
    let dlin = norm_backward(r, p, &format!("{prefix}.batch_norm"), saved, act, dy)?;
    let name = format!("{prefix}.mlp.weight");
    let w = mat(p.get(&name)?, cout, cin)?;
    let dw = mat(p.grad(&name)?, cout, cin)?;
    let dx = dx.map(|t| mat(t, n, cin)).transpose()?;
    let grads = LinearGradients {
        dx: dx.as_ref(),
        dw: &dw,
        db: None,
        accumulate: true,
    };
    linear_backward(r, x, &w, &dlin, &grads)
}

/// A BN-free unary (`<prefix>.mlp.weight` and `<prefix>.batch_norm.bias`): the head's layers.
/// Saved: its output `y` (after the LeakyReLU when there is one).
pub fn linear_bias_forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    x: &Tensor,
    cout: usize,
    act: bool,
) -> Result<Tensor> {
    let (n, cin) = (x.shape()[0], x.shape()[1]);
    let w = mat(p.get(&format!("{prefix}.mlp.weight"))?, cout, cin)?;
    let b = p.get(&format!("{prefix}.batch_norm.bias"))?;
    let y = empty(r, n, cout)?;
    linear_forward(r, x, &w, Some(b), &y)?;
    if act {
        leaky_relu_inplace(r, &y, LEAKY_SLOPE)?;
    }
    Ok(y)
}

/// Record the backward of [`linear_bias_forward`] (output `y`, input `x`); adds to the
/// parameter gradients and to `dx` (`[n, cin]`).
#[allow(clippy::too_many_arguments)]
pub fn linear_bias_backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    prefix: &str,
    x: &Tensor,
    y: &Tensor,
    act: bool,
    dy: &Tensor,
    dx: &Tensor,
) -> Result<()> {
    let (n, cin) = (x.shape()[0], x.shape()[1]);
    let cout = y.shape()[1];
    let g = if act {
        let g = empty(r, n, cout)?;
        activation_backward(r, y, dy, &g, LEAKY_SLOPE)?;
        g
    } else {
        dy.clone()
    };
    let wname = format!("{prefix}.mlp.weight");
    let bname = format!("{prefix}.batch_norm.bias");
    let w = mat(p.get(&wname)?, cout, cin)?;
    let dw = mat(p.grad(&wname)?, cout, cin)?;
    let grads = LinearGradients {
        dx: Some(dx),
        dw: &dw,
        db: Some(p.grad(&bname)?),
        accumulate: true,
    };
    linear_backward(r, x, &w, &g, &grads)
}
