//! Optimiser steps on the device (`shaders/optim.wgsl`): one dispatch per parameter tensor
//! (more only past one storage binding), on flat f32 buffers. The rules and their settings are
//! those of the CPU reference [`crate::cpu::optim`]: SGD with momentum, L2 decay added to the
//! value-clipped raw gradient (stage 1), and Adam with L2 decay added to the gradient, not AdamW
//! (stage 2). State buffers (momentum, `m`, `v`) start as zeros (`Gpu::zeros`).

pub use crate::cpu::optim::{AdamConfig, SgdConfig};
use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SgdParams {
    n: u32,
    flags: u32,
    lr: f32,
    momentum: f32,
    weight_decay: f32,
    clip: f32,
    _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamParams {
    n: u32,
    _pad: u32,
    step_size: f32,
    bc2_sqrt: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const SGD: Kernel = Kernel {
    shader: Shader::Optim,
    entry: "sgd_step",
    bindings: &[U, R, W, W],
    workgroup: 256,
};
const ADAM: Kernel = Kernel {
    shader: Shader::Optim,
    entry: "adam_step",
    bindings: &[U, R, W, W, W],
    workgroup: 256,
};

fn same_size(param: &Tensor, others: &[&Tensor]) -> Result<()> {
    for t in std::iter::once(param).chain(others.iter().copied()) {
        if t.len() != param.len() || t.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "optimiser: parameter {:?} and state {:?} {:?} must be f32 of equal size",
                param.shape(),
                t.shape(),
                t.dtype()
            )));
        }
    }
    Ok(())
}

/// Record one SGD step of `param` from `grad`, updating `momentum_buf` (all the same size).
pub fn sgd_step(
    r: &mut Recorder<'_>,
    param: &Tensor,
    grad: &Tensor,
    momentum_buf: &Tensor,
    cfg: &SgdConfig,
) -> Result<()> {
    same_size(param, &[grad, momentum_buf])?;
    for c in r.gpu().chunks(param.len(), 1, 4)? {
        let p = SgdParams {
            n: c.len as u32,
            flags: u32::from(cfg.clip.is_some()),
            lr: cfg.lr as f32,
            momentum: cfg.momentum as f32,
            weight_decay: cfg.weight_decay as f32,
            clip: cfg.clip.unwrap_or(0.0) as f32,
            _pad: [0; 2],
        };
        let binds = [grad, param, momentum_buf].map(|t| t.bind_range(c.start, c.len));
        r.dispatch(&SGD, &[], &p, &binds, c.len as u32)?;
    }
    Ok(())
}

/// Record one Adam step of `param` from `grad`, updating the moments `m` and `v`; `step` is
/// the 1-based count of steps INCLUDING this one (the bias corrections use it).
pub fn adam_step(
    r: &mut Recorder<'_>,
    param: &Tensor,
    grad: &Tensor,
    (m, v): (&Tensor, &Tensor),
    step: u64,
    cfg: &AdamConfig,
) -> Result<()> {
    if step == 0 {
        return Err(Error::Invalid("adam_step: steps are counted from 1".into()));
    }
    same_size(param, &[grad, m, v])?;
    // The bias corrections in f64 on the host, as the reference computes them.
    let t = step.min(i32::MAX as u64) as i32;
    let step_size = cfg.lr / (1.0 - cfg.beta1.powi(t));
    let bc2_sqrt = (1.0 - cfg.beta2.powi(t)).sqrt();
    for c in r.gpu().chunks(param.len(), 1, 4)? {
        let p = AdamParams {
            n: c.len as u32,
            _pad: 0,
            step_size: step_size as f32,
            bc2_sqrt: bc2_sqrt as f32,
            beta1: cfg.beta1 as f32,
            beta2: cfg.beta2 as f32,
            eps: cfg.eps as f32,
            weight_decay: cfg.weight_decay as f32,
        };
        let binds = [grad, param, m, v].map(|t| t.bind_range(c.start, c.len));
        r.dispatch(&ADAM, &[], &p, &binds, c.len as u32)?;
    }
    Ok(())
}
