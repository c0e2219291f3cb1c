//! Optimiser steps on flat parameter slices, matching PyTorch (f64 reference).
//!
//! - Stage 1, `torch.optim.SGD(momentum, weight_decay)` after
//!   `torch.nn.utils.clip_grad_value_(clip)`: per element `g = clamp(grad, -clip, clip)`,
//!   `g += wd p`, `buf = m buf + g` (PyTorch sets `buf = g` on the first step, which equals this
//!   with a zero-initialised buffer since dampening is 0), `p -= lr buf`.
//! - Stage 2, `torch.optim.Adam(weight_decay)`: L2 decay added to the gradient (not AdamW),
//!   `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`, and with the 1-based step `t`,
//!   `p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.

/// Settings of one SGD parameter group.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SgdConfig {
    /// Learning rate.
    pub lr: f64,
    /// Momentum factor (0.98 in stage 1).
    pub momentum: f64,
    /// L2 weight decay added to the gradient (1e-3 in stage 1).
    pub weight_decay: f64,
    /// Gradient value clipping bound applied to the raw gradient (100 in stage 1); `None` = off.
    pub clip: Option<f64>,
}

/// One SGD step over a parameter slice; `momentum_buf` starts at zero.
///
/// # Panics
/// If the slices differ in length.
pub fn sgd_step(param: &mut [f64], grad: &[f64], momentum_buf: &mut [f64], cfg: &SgdConfig) {
    assert!(
        param.len() == grad.len() && grad.len() == momentum_buf.len(),
        "sgd_step: param, grad and buffer lengths differ"
    );
    for ((p, &g0), buf) in param.iter_mut().zip(grad).zip(momentum_buf.iter_mut()) {
        let g = match cfg.clip {
            Some(c) => g0.clamp(-c, c),
            None => g0,
        };
        let g = g + cfg.weight_decay * *p;
        *buf = cfg.momentum * *buf + g;
        *p -= cfg.lr * *buf;
    }
}

/// Settings of one Adam parameter group.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// L2 weight decay added to the gradient.
    pub weight_decay: f64,
}

impl AdamConfig {
    /// PyTorch's defaults (betas 0.9 / 0.999, eps 1e-8) with the given rate and decay.
    pub fn new(lr: f64, weight_decay: f64) -> Self {
        AdamConfig {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        }
    }
}

/// One Adam step; `step` is the 1-based count of steps taken INCLUDING this one; `m` and `v`
/// start at zero.
///
/// # Panics
/// If `step == 0` or the slices differ in length.
pub fn adam_step(
    param: &mut [f64],
    grad: &[f64],
    m: &mut [f64],
    v: &mut [f64],
    step: u64,
    cfg: &AdamConfig,
) {
    assert!(step > 0, "adam_step: steps are counted from 1");
    assert!(
        param.len() == grad.len() && grad.len() == m.len() && m.len() == v.len(),
        "adam_step: param, grad and state lengths differ"
    );
    let t = step.min(i32::MAX as u64) as i32;
    let bc1 = 1.0 - cfg.beta1.powi(t);
    let bc2_sqrt = (1.0 - cfg.beta2.powi(t)).sqrt();
    let step_size = cfg.lr / bc1;
    for (((p, &g0), mi), vi) in param
        .iter_mut()
        .zip(grad)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
    {
        let g = g0 + cfg.weight_decay * *p;
        *mi = cfg.beta1 * *mi + (1.0 - cfg.beta1) * g;
        *vi = cfg.beta2 * *vi + (1.0 - cfg.beta2) * g * g;
        let denom = vi.sqrt() / bc2_sqrt + cfg.eps;
        *p -= step_size * *mi / denom;
    }
}
