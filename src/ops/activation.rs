//! Pointwise activations, dropout and residual adds on the device (`shaders/activation.wgsl`).
//! The CPU reference is [`crate::cpu::activation`].
//!
//! - LeakyReLU (slope 0.1 in KPFCNN) and ReLU share one kernel (ReLU is slope 0). Their
//!   backward takes either the forward input or its output: for a slope `>= 0` both have the
//!   same sign, so in-place forwards lose nothing.
//! - Dropout draws its mask from a counter-based hash of `(seed, element index)`
//!   ([`dropout_scale`] is the host twin): no RNG state is stored, the mask is reproducible, and
//!   the backward pass is the same call on `dy` with the same seed. Inference simply skips it.
//! - Element-wise tensors larger than one storage binding are processed in chunks.

use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

/// LeakyReLU slope of every KPFCNN block.
pub const LEAKY_SLOPE: f32 = crate::cpu::activation::LEAKY_SLOPE as f32;

/// Dropout probability of the attention head in training.
pub const DROPOUT_P: f32 = crate::cpu::activation::DROPOUT_P as f32;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    op: u32,
    base: u32,
    seed: u32,
    slope: f32,
    p: f32,
    scale: f32,
    _pad: u32,
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const UNARY: Kernel = Kernel {
    shader: Shader::Activation,
    entry: "unary",
    bindings: &[U, R, W],
    workgroup: 256,
};
const UNARY_INPLACE: Kernel = Kernel {
    shader: Shader::Activation,
    entry: "unary_inplace",
    bindings: &[U, W],
    workgroup: 256,
};
const BINARY: Kernel = Kernel {
    shader: Shader::Activation,
    entry: "binary",
    bindings: &[U, R, R, W],
    workgroup: 256,
};
const BINARY_INPLACE: Kernel = Kernel {
    shader: Shader::Activation,
    entry: "binary_inplace",
    bindings: &[U, R, W],
    workgroup: 256,
};

/// `unary` / `unary_inplace` operations.
const LEAKY: u32 = 0;
const DROPOUT: u32 = 1;
/// `binary` / `binary_inplace` operations.
const ADD: u32 = 0;
const ACT_BACKWARD: u32 = 1;

/// Run `kernel` over equally long f32 tensors, chunk by chunk; `params.base` is each chunk's
/// first element (the dropout counter).
fn pointwise(
    r: &mut Recorder<'_>,
    kernel: &Kernel,
    mut params: Params,
    tensors: &[&Tensor],
) -> Result<()> {
    let n = tensors[0].len();
    for t in tensors {
        if t.len() != n || t.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "{}: tensors must be f32 of equal size, got {:?} {:?} and {:?}",
                kernel.entry,
                tensors[0].shape(),
                t.dtype(),
                t.shape()
            )));
        }
    }
    for c in r.gpu().chunks(n, 1, 4)? {
        params.n = c.len as u32;
        params.base = c.start as u32;
        let binds: Vec<_> = tensors
            .iter()
            .map(|t| t.bind_range(c.start, c.len))
            .collect();
        r.dispatch(kernel, &[], &params, &binds, c.len as u32)?;
    }
    Ok(())
}

fn leaky_params(slope: f32) -> Params {
    Params {
        op: LEAKY,
        slope,
        ..Params::default()
    }
}

/// Record `y = max(x, slope x)` (LeakyReLU for `0 <= slope <= 1`; ReLU is slope 0).
pub fn leaky_relu(r: &mut Recorder<'_>, x: &Tensor, y: &Tensor, slope: f32) -> Result<()> {
    pointwise(r, &UNARY, leaky_params(slope), &[x, y])
}

/// Record LeakyReLU in place: `y = max(y, slope y)`.
pub fn leaky_relu_inplace(r: &mut Recorder<'_>, y: &Tensor, slope: f32) -> Result<()> {
    pointwise(r, &UNARY_INPLACE, leaky_params(slope), &[y])
}

/// Record `y = max(x, 0)`.
pub fn relu(r: &mut Recorder<'_>, x: &Tensor, y: &Tensor) -> Result<()> {
    leaky_relu(r, x, y, 0.0)
}

/// Record ReLU in place.
pub fn relu_inplace(r: &mut Recorder<'_>, y: &Tensor) -> Result<()> {
    leaky_relu_inplace(r, y, 0.0)
}

fn backward_params(slope: f32) -> Params {
    Params {
        op: ACT_BACKWARD,
        slope,
        ..Params::default()
    }
}

/// Record the (Leaky)ReLU backward `dx = dy` where `a > 0`, else `slope dy`; `a` is the
/// forward input or output (same sign), ReLU is slope 0.
pub fn activation_backward(
    r: &mut Recorder<'_>,
    a: &Tensor,
    dy: &Tensor,
    dx: &Tensor,
    slope: f32,
) -> Result<()> {
    pointwise(r, &BINARY, backward_params(slope), &[a, dy, dx])
}

/// Record the (Leaky)ReLU backward in place on the gradient: `g *= (a > 0 ? 1 : slope)`.
pub fn activation_backward_inplace(
    r: &mut Recorder<'_>,
    a: &Tensor,
    g: &Tensor,
    slope: f32,
) -> Result<()> {
    pointwise(r, &BINARY_INPLACE, backward_params(slope), &[a, g])
}

/// Record the residual sum `z = a + b`.
pub fn add(r: &mut Recorder<'_>, a: &Tensor, b: &Tensor, z: &Tensor) -> Result<()> {
    let p = Params {
        op: ADD,
        ..Params::default()
    };
    pointwise(r, &BINARY, p, &[a, b, z])
}

/// Record `z += a` (residuals, gradient accumulation).
pub fn add_inplace(r: &mut Recorder<'_>, a: &Tensor, z: &Tensor) -> Result<()> {
    let p = Params {
        op: ADD,
        ..Params::default()
    };
    pointwise(r, &BINARY_INPLACE, p, &[a, z])
}

/// One dropout draw: the seed of the mask and the drop probability.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dropout {
    /// Seed of the counter-based mask; draw a fresh one per use and step.
    pub seed: u32,
    /// Drop probability in `[0, 1]`.
    pub p: f32,
}

/// The kept elements' scale `1 / (1 - p)` (0 for `p == 1`, as PyTorch returns zeros).
fn keep_scale(p: f32) -> f32 {
    if p < 1.0 {
        1.0 / (1.0 - p)
    } else {
        0.0
    }
}

fn lowbias32(v: u32) -> u32 {
    let mut x = v;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The dropout scale of element `index` under `d` exactly as the kernel computes it: `0`
/// (dropped) or `1 / (1 - p)`. A 24-bit uniform from the hash of `(seed, index)` is compared
/// with `p`.
pub fn dropout_scale(d: Dropout, index: u32) -> f32 {
    let h = lowbias32(lowbias32(d.seed) ^ index);
    let u = (h >> 8) as f32 * (1.0 / 16_777_216.0);
    if u < d.p {
        0.0
    } else {
        keep_scale(d.p)
    }
}

fn dropout_params(d: Dropout) -> Result<Params> {
    if !(0.0..=1.0).contains(&d.p) {
        return Err(Error::Invalid(format!(
            "dropout probability {} not in [0, 1]",
            d.p
        )));
    }
    Ok(Params {
        op: DROPOUT,
        seed: d.seed,
        p: d.p,
        scale: keep_scale(d.p),
        ..Params::default()
    })
}

/// Record training-mode dropout `y = x * mask(seed)`. The backward pass is the same call on
/// `dy` (into `dx`) with the same [`Dropout`].
pub fn dropout(r: &mut Recorder<'_>, x: &Tensor, y: &Tensor, d: Dropout) -> Result<()> {
    pointwise(r, &UNARY, dropout_params(d)?, &[x, y])
}

/// Record dropout in place (`y *= mask(seed)`); also its own backward on the gradient.
pub fn dropout_inplace(r: &mut Recorder<'_>, y: &Tensor, d: Dropout) -> Result<()> {
    pointwise(r, &UNARY_INPLACE, dropout_params(d)?, &[y])
}
