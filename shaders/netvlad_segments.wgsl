// NetVLAD's steps that walk a cloud's own tokens when several clouds are stacked (segments):
// the aggregation of the residuals and cluster masses per cloud, and in the backward the
// products of every token with its own cloud's dV, and the centres' gradient summed over the
// clouds. Each cloud's values are summed in token order exactly as for a cloud alone, so a
// cloud's descriptor does not depend on its batch-mates. The rest of NetVLAD is netvlad.wgsl.
//
// x is [N, D] (N = all clouds' tokens), a the soft assignment [N, K], dV [B, D, K]. The u32
// binding seg holds the clouds' first rows ([B + 1]) for aggregate and the cloud of every row
// ([N]) for the row kernels.

struct Params {
    // tokens N, width D, clusters K, clouds B
    n: u32,
    d: u32,
    k: u32,
    b: u32,
    // result + beta * old (beta = 0 never reads the old value)
    beta: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u;
// Widest K the row kernel holds in registers (the host checks).
const MAX_K: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;
@group(0) @binding(2) var<storage, read_write> out1: array<f32>;
@group(0) @binding(3) var<storage, read> in0: array<f32>;
@group(0) @binding(4) var<storage, read> in1: array<f32>;
@group(0) @binding(5) var<storage, read> seg: array<u32>;
@group(0) @binding(6) var<storage, read> in2: array<f32>;
@group(0) @binding(7) var<storage, read> in3: array<f32>;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// One invocation per (cloud b, d, k) of out0 = x_b^T a_b ([B, D, K]; in0 = x, in1 = a), then one
// per (b, k) of the masses out1 = sum_n a_b[n, k] ([B, K]), each summed in token order.
@compute @workgroup_size(WG)
fn aggregate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let d = params.d;
    let k = params.k;
    let per = d * k;
    if t < per * params.b {
        let b = t / per;
        let dd = (t % per) / k;
        let kk = t % k;
        var acc = 0.0;
        for (var n = seg[b]; n < seg[b + 1u]; n++) {
            acc += in0[n * d + dd] * in1[n * k + kk];
        }
        out0[t] = acc;
        return;
    }
    let m = t - per * params.b;
    if m >= k * params.b {
        return;
    }
    let b = m / k;
    let kk = m % k;
    var acc = 0.0;
    for (var n = seg[b]; n < seg[b + 1u]; n++) {
        acc += in1[n * k + kk];
    }
    out1[m] = acc;
}

// One invocation per token n of cloud b: da = x_n dV_b - cdv_b (in0 = x, in1 = dV, in3 = cdv
// = sum_d C dV per cloud, [B, K]), then the softmax backward a_n (da - a_n . da) into
// out0 = dlogits [N, K] (in2 = a).
@compute @workgroup_size(WG)
fn assign_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_id(gid, nwg);
    if n >= params.n {
        return;
    }
    let d = params.d;
    let k = params.k;
    let b = seg[n];
    var da: array<f32, MAX_K>;
    var dot = 0.0;
    for (var c = 0u; c < k; c++) {
        var acc = 0.0;
        for (var j = 0u; j < d; j++) {
            acc += in0[n * d + j] * in1[(b * d + j) * k + c];
        }
        da[c] = acc - in3[b * k + c];
        dot += in2[n * k + c] * da[c];
    }
    for (var c = 0u; c < k; c++) {
        out0[n * k + c] = in2[n * k + c] * (da[c] - dot);
    }
}

// One invocation per (token n, channel j): out0[n, j] = sum_k a[n, k] dV_b[j, k] (+ beta old),
// in0 = a, in1 = dV, b the token's cloud: the residual path's dx.
@compute @workgroup_size(WG)
fn residual_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let d = params.d;
    let k = params.k;
    if t >= params.n * d {
        return;
    }
    let n = t / d;
    let j = t % d;
    let b = seg[n];
    var acc = 0.0;
    for (var c = 0u; c < k; c++) {
        acc += in0[n * k + c] * in1[(b * d + j) * k + c];
    }
    if params.beta != 0.0 {
        acc += params.beta * out1[t];
    }
    out0[t] = acc;
}

// One invocation per (d, k) of the centres' gradient: out0 = -sum_b mass_b[k] dV_b[d, k]
// (+ beta old), in0 = mass [B, K], in1 = dV, summed in cloud order.
@compute @workgroup_size(WG)
fn centres_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let d = params.d;
    let k = params.k;
    if t >= d * k {
        return;
    }
    let kk = t % k;
    var acc = 0.0;
    for (var b = 0u; b < params.b; b++) {
        acc += -in0[b * k + kk] * in1[b * d * k + t];
    }
    if params.beta != 0.0 {
        acc += params.beta * out1[t];
    }
    out0[t] = acc;
}
