// Pointwise activations, dropout and residual adds.
//
// - unary / unary_inplace: one invocation per element, y = f(x) with f one of
//   LEAKY: LeakyReLU with `slope` (ReLU is slope 0);
//   DROPOUT: x * scale where the element is kept, 0 where dropped. The mask is a counter-based
//   hash of (seed, element index): reproducible, no stored RNG state, and the backward pass is
//   the same call on dy with the same seed. `base` is the index of element 0 of this chunk.
// - binary / binary_inplace: one invocation per element,
//   ADD: z = a + b (in place: z += a);
//   ACT_BACKWARD: z = b * f'(a) (in place: z *= f'(a)) with `a` the activation's input or output
//   (the two have the same sign for slope >= 0, so either serves).

struct Params {
    n: u32,
    op: u32,
    base: u32,
    seed: u32,
    slope: f32,
    // dropout: drop where the 24-bit uniform is below p
    p: f32,
    // dropout: the kept elements' scale 1 / (1 - p)
    scale: f32,
    _pad0: u32,
}

const LEAKY: u32 = 0u;
const DROPOUT: u32 = 1u;
const ADD: u32 = 0u;
const ACT_BACKWARD: u32 = 1u;

const WG: u32 = 256u;

@group(0) @binding(0) var<uniform> params: Params;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// Chris Wellons' lowbias32 integer hash.
fn lowbias32(v: u32) -> u32 {
    var x = v;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

// The dropout scale of element `i` (0 or `scale`); mirrored by ops::activation::dropout_scale.
fn dropout_scale(i: u32) -> f32 {
    let h = lowbias32(lowbias32(params.seed) ^ (params.base + i));
    let u = f32(h >> 8u) * (1.0 / 16777216.0);
    return select(params.scale, 0.0, u < params.p);
}

fn unary_op(v: f32, i: u32) -> f32 {
    if params.op == DROPOUT {
        return v * dropout_scale(i);
    }
    return select(params.slope * v, v, v > 0.0);
}

fn derivative(a: f32) -> f32 {
    return select(params.slope, 1.0, a > 0.0);
}

@group(0) @binding(1) var<storage, read> ux: array<f32>;
@group(0) @binding(2) var<storage, read_write> uy: array<f32>;

// One invocation: y[i] = f(x[i]).
@compute @workgroup_size(WG)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.n {
        return;
    }
    uy[i] = unary_op(ux[i], i);
}

@group(0) @binding(1) var<storage, read_write> iy: array<f32>;

// One invocation: y[i] = f(y[i]).
@compute @workgroup_size(WG)
fn unary_inplace(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.n {
        return;
    }
    iy[i] = unary_op(iy[i], i);
}

@group(0) @binding(1) var<storage, read> ba: array<f32>;
@group(0) @binding(2) var<storage, read> bb: array<f32>;
@group(0) @binding(3) var<storage, read_write> bz: array<f32>;

// One invocation: z[i] = a[i] + b[i], or b[i] f'(a[i]).
@compute @workgroup_size(WG)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.n {
        return;
    }
    if params.op == ACT_BACKWARD {
        bz[i] = bb[i] * derivative(ba[i]);
    } else {
        bz[i] = ba[i] + bb[i];
    }
}

@group(0) @binding(1) var<storage, read> ia: array<f32>;
@group(0) @binding(2) var<storage, read_write> iz: array<f32>;

// One invocation: z[i] += a[i], or z[i] *= f'(a[i]).
@compute @workgroup_size(WG)
fn binary_inplace(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.n {
        return;
    }
    if params.op == ACT_BACKWARD {
        iz[i] *= derivative(ia[i]);
    } else {
        iz[i] += ia[i];
    }
}
