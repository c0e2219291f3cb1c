// NetVLAD's steps that need to know each token's cloud when several clouds are stacked
// (segments): the cluster masses per cloud, the assignment's backward with its cloud's
// sum_d C dV, and the centres' gradient summed over the clouds. Each cloud's values are summed
// in token order exactly as for a cloud alone, so a cloud's descriptor does not depend on its
// batch-mates. The per-cloud products with the tokens (x^T a, x dV, a dV^T) are matrix products
// on views (ops::matmul); the rest of NetVLAD is netvlad.wgsl.
//
// a is the soft assignment [N, K] (N = all clouds' tokens), dV [B, D, K]. The u32 binding seg
// holds the clouds' first rows ([B + 1]) for masses and the cloud of every row ([N]) for
// assign_bwd.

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

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;
@group(0) @binding(2) var<storage, read_write> out1: array<f32>;
@group(0) @binding(3) var<storage, read> in0: array<f32>;
@group(0) @binding(4) var<storage, read> in1: array<f32>;
@group(0) @binding(5) var<storage, read> seg: array<u32>;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// One invocation per (cloud b, cluster k) of the masses out1 = sum_n a_b[n, k] ([B, K];
// in1 = a), summed in token order.
@compute @workgroup_size(WG)
fn masses(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let m = linear_id(gid, nwg);
    let k = params.k;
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

// One invocation per token n of cloud b, with out0 = x_n dV_b ([N, K], from the host's
// per-cloud products): da = that - cdv_b (in1 = cdv = sum_d C dV per cloud, [B, K]), then the
// softmax backward a_n (da - a_n . da) in place (in0 = a).
@compute @workgroup_size(WG)
fn assign_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_id(gid, nwg);
    if n >= params.n {
        return;
    }
    let k = params.k;
    let base = n * k;
    let cdv = seg[n] * k;
    var dot = 0.0;
    for (var c = 0u; c < k; c++) {
        dot += in0[base + c] * (out0[base + c] - in1[cdv + c]);
    }
    for (var c = 0u; c < k; c++) {
        out0[base + c] = in0[base + c] * (out0[base + c] - in1[cdv + c] - dot);
    }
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
