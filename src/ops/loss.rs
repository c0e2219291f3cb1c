//! Softmax cross-entropy with ignored labels, optional class weights, and per-point predictions
//! on the device (`shaders/loss.wgsl`). The CPU reference is
//! [`crate::cpu::loss::weighted_cross_entropy`]: the loss is the mean over the points whose
//! label is `>= 0`, weighted by their class's weight as PyTorch's `CrossEntropyLoss(weight=w)`
//! (`sum w_y l / sum w_y`); with none it is 0 with a zero gradient.
//!
//! One pass over the logits writes each row's weighted loss and unscaled gradient; the per-row
//! losses and weights are summed in fixed-order blocks ([`matmul::column_sums`], no atomics)
//! and a last pass divides the gradient by the weight sum. Labels `>= C` are ignored on the device (the
//! reference panics on them; a kernel cannot).

use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::ops::matmul;
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    _pad: [u32; 2],
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const CE_ROWS: Kernel = Kernel {
    shader: Shader::Loss,
    entry: "ce_rows",
    bindings: &[U, R, R, W, W, R],
    workgroup: 64,
};
const CE_FINISH: Kernel = Kernel {
    shader: Shader::Loss,
    entry: "ce_finish",
    bindings: &[U, R, W, W],
    workgroup: 64,
};
const ARGMAX_ROWS: Kernel = Kernel {
    shader: Shader::Loss,
    entry: "argmax_rows",
    bindings: &[U, R, W],
    workgroup: 64,
};

fn logits_shape(t: &Tensor) -> Result<(usize, usize)> {
    match (t.shape(), t.dtype()) {
        (&[n, c], DType::F32) if c > 0 => Ok((n, c)),
        (s, d) => Err(Error::Invalid(format!(
            "logits must be a 2-D f32 tensor [N, C] with C > 0, got {s:?} {d:?}"
        ))),
    }
}

fn invocations(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Invalid(format!("{what}: {n} invocations are too many")))
}

/// Record the mean softmax cross-entropy of `logits` (`[N, C]`) against `labels` (`[N]` i32,
/// negative = ignored) and write its gradient with respect to the logits into `grad`
/// (`[N, C]`). Returns a `[2]` f32 tensor: the loss, then the number of labelled points.
pub fn cross_entropy(
    r: &mut Recorder<'_>,
    logits: &Tensor,
    labels: &Tensor,
    grad: &Tensor,
) -> Result<Tensor> {
    weighted_cross_entropy(r, logits, labels, None, grad)
}

/// [`cross_entropy`] with per-class weights `class_weights` (`[C]` f32, each `>= 0`; `None`:
/// all 1): the loss is `sum w_y l / sum w_y` over the labelled points and the returned tensor
/// holds the loss, then `sum w_y` (the labelled count with unit weights).
pub fn weighted_cross_entropy(
    r: &mut Recorder<'_>,
    logits: &Tensor,
    labels: &Tensor,
    class_weights: Option<&Tensor>,
    grad: &Tensor,
) -> Result<Tensor> {
    let (n, c) = logits_shape(logits)?;
    if let Some(w) = class_weights {
        if w.shape() != [c] || w.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "cross_entropy: class weights are {:?} {:?}, expected [{c}] f32",
                w.shape(),
                w.dtype()
            )));
        }
    }
    if labels.len() != n || labels.dtype() != DType::I32 {
        return Err(Error::Invalid(format!(
            "cross_entropy: labels are {:?} {:?}, expected {n} i32",
            labels.shape(),
            labels.dtype()
        )));
    }
    if grad.len() != n * c || grad.dtype() != DType::F32 {
        return Err(Error::Invalid(format!(
            "cross_entropy: grad is {:?}, expected {n} x {c} f32",
            grad.shape()
        )));
    }
    let gpu = r.gpu();
    let rowstat = gpu.empty(&[n, 2], DType::F32)?;
    let totals = gpu.empty(&[2], DType::F32)?;
    let loss = gpu.empty(&[2], DType::F32)?;
    let p = Params {
        rows: n as u32,
        cols: c as u32,
        _pad: [0; 2],
    };
    let ones;
    let weights = match class_weights {
        Some(w) => w,
        None => {
            ones = gpu.upload(&vec![1.0f32; c], &[c])?;
            &ones
        }
    };
    let binds = [
        logits.bind(),
        labels.bind(),
        grad.bind(),
        rowstat.bind(),
        weights.bind(),
    ];
    r.dispatch(&CE_ROWS, &[], &p, &binds, invocations(n, "cross_entropy")?)?;
    matmul::column_sums(r, &rowstat, &totals, 0.0)?;
    let binds = [totals.bind(), grad.bind(), loss.bind()];
    let all = invocations((n * c).max(1), "cross_entropy")?;
    r.dispatch(&CE_FINISH, &[], &p, &binds, all)?;
    Ok(loss)
}

/// Record the predicted class of each row of `logits` (`[N, C]`): the first column attaining
/// the row's maximum, as `[N]` u32 (for accuracy and mIoU).
pub fn predictions(r: &mut Recorder<'_>, logits: &Tensor) -> Result<Tensor> {
    let (n, c) = logits_shape(logits)?;
    let pred = r.gpu().empty(&[n], DType::U32)?;
    let p = Params {
        rows: n as u32,
        cols: c as u32,
        _pad: [0; 2],
    };
    let binds = [logits.bind(), pred.bind()];
    r.dispatch(
        &ARGMAX_ROWS,
        &[],
        &p,
        &binds,
        invocations(n, "predictions")?,
    )?;
    Ok(pred)
}
