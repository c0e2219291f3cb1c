// Optimiser steps on flat parameter buffers, one invocation per element (PyTorch's rules, see
// src/cpu/optim.rs):
// - sgd_step: g = clamp(grad, -clip, clip) (when clipping), g += wd p, buf = m buf + g,
//   p -= lr buf.
// - adam_step: g = grad + wd p, m = b1 m + (1 - b1) g, v = b2 v + (1 - b2) g^2,
//   p -= step_size m / (sqrt(v) / bc2_sqrt + eps), with the bias corrections of step t computed
//   on the host in f64: step_size = lr / (1 - b1^t), bc2_sqrt = sqrt(1 - b2^t).

struct Sgd {
    n: u32,
    // bit 0: clip the raw gradient at +-clip
    flags: u32,
    lr: f32,
    momentum: f32,
    weight_decay: f32,
    clip: f32,
    _pad0: u32,
    _pad1: u32,
}

struct Adam {
    n: u32,
    _pad0: u32,
    step_size: f32,
    bc2_sqrt: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
}

const WG: u32 = 256u;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@group(0) @binding(0) var<uniform> sgd: Sgd;
@group(0) @binding(1) var<storage, read> sgrad: array<f32>;
@group(0) @binding(2) var<storage, read_write> sparam: array<f32>;
@group(0) @binding(3) var<storage, read_write> sbuf: array<f32>;

// One invocation: one parameter's SGD step with momentum.
@compute @workgroup_size(WG)
fn sgd_step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= sgd.n {
        return;
    }
    var g = sgrad[i];
    if (sgd.flags & 1u) != 0u {
        g = clamp(g, -sgd.clip, sgd.clip);
    }
    let p = sparam[i];
    g += sgd.weight_decay * p;
    let b = sgd.momentum * sbuf[i] + g;
    sbuf[i] = b;
    sparam[i] = p - sgd.lr * b;
}

@group(0) @binding(0) var<uniform> adam: Adam;
@group(0) @binding(1) var<storage, read> agrad: array<f32>;
@group(0) @binding(2) var<storage, read_write> aparam: array<f32>;
@group(0) @binding(3) var<storage, read_write> am: array<f32>;
@group(0) @binding(4) var<storage, read_write> av: array<f32>;

// One invocation: one parameter's Adam step with L2 decay added to the gradient.
@compute @workgroup_size(WG)
fn adam_step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= adam.n {
        return;
    }
    let p = aparam[i];
    let g = agrad[i] + adam.weight_decay * p;
    let m = adam.beta1 * am[i] + (1.0 - adam.beta1) * g;
    let v = adam.beta2 * av[i] + (1.0 - adam.beta2) * g * g;
    am[i] = m;
    av[i] = v;
    aparam[i] = p - adam.step_size * m / (sqrt(v) / adam.bc2_sqrt + adam.eps);
}
