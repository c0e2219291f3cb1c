// NetVLAD (AEGIS: no gating, no batch norm), the parts that are not matrix products (those go
// through ops::matmul): the soft-assignment softmax over clusters, the residual to the centres
// with intra (per cluster) L2 normalisation, the global normalisation of the feature-major flat
// vector, the 65536 -> 256 reduction as a split-k matrix-vector product with a fixed-order sum,
// the final normalisation, and the backward of each. F.normalize semantics: v / max(|v|, eps).
//
// Bindings: writable first (a kernel that writes one buffer binds it to both writable slots),
// then the read-only inputs in0.. in the order each kernel's comment gives.

struct Params {
    // rows and columns of the matrix a kernel walks (or the vector length in u0)
    u0: u32,
    u1: u32,
    // fc2: chunks per output
    u2: u32,
    u3: u32,
    // gradients: result + beta * old (beta = 0 never reads the old value)
    beta: f32,
    eps: f32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u;
// Elements of the flat vector summed by one fc2_partial invocation.
const CHUNK: u32 = 1024u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;
@group(0) @binding(2) var<storage, read_write> out1: array<f32>;
@group(0) @binding(3) var<storage, read> in0: array<f32>;
@group(0) @binding(4) var<storage, read> in1: array<f32>;
@group(0) @binding(5) var<storage, read> in2: array<f32>;
@group(0) @binding(6) var<storage, read> in3: array<f32>;
@group(0) @binding(7) var<storage, read> in4: array<f32>;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn with_beta(i: u32, v: f32) -> f32 {
    if params.beta != 0.0 {
        return v + params.beta * out1[i];
    }
    return v;
}

// One invocation per row of out0 ([u0, u1] logits): softmax over the row, in place.
@compute @workgroup_size(WG)
fn softmax_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg);
    let cols = params.u1;
    if r >= params.u0 {
        return;
    }
    let base = r * cols;
    var m = -3.0e38;
    for (var c = 0u; c < cols; c++) {
        m = max(m, out0[base + c]);
    }
    var sum = 0.0;
    for (var c = 0u; c < cols; c++) {
        let e = exp(out0[base + c] - m);
        out0[base + c] = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for (var c = 0u; c < cols; c++) {
        out0[base + c] *= inv;
    }
}

// One invocation per cluster column k of out0 = x^T a ([D = u0, K = u1]), with in0 = mass
// (sum_n a[n, k]) and in1 = centres C [D, K]: v = x^T a - mass C, then v / max(|v|, eps) in
// place; out1[k] = |v| and out1[K + k] = |v / max(|v|, eps)|^2 (for the global norm).
@compute @workgroup_size(WG)
fn residual_columns(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg);
    let rows = params.u0;
    let cols = params.u1;
    if k >= cols {
        return;
    }
    let mass = in0[k];
    var sq = 0.0;
    for (var d = 0u; d < rows; d++) {
        let i = d * cols + k;
        let v = out0[i] - mass * in1[i];
        out0[i] = v;
        sq += v * v;
    }
    let norm = sqrt(sq);
    let inv = 1.0 / max(norm, params.eps);
    for (var d = 0u; d < rows; d++) {
        out0[d * cols + k] *= inv;
    }
    out1[k] = norm;
    out1[cols + k] = sq * inv * inv;
}

// |flat| from the squared column norms in norms[K..2K) (K = u1), summed in a fixed order.
fn flat_norm(k_count: u32) -> f32 {
    var s = 0.0;
    for (var k = 0u; k < k_count; k++) {
        s += in1[k_count + k];
    }
    return sqrt(s);
}

// One invocation per element of the flat vector (u0 = D K elements, u1 = K): with in0 = the
// intra-normalised [D, K] and in1 = the norms, out0 = in0 / max(|in0|, eps). Row-major [D, K] is
// already the feature-major flat order d K + k.
@compute @workgroup_size(WG)
fn flatten_normalize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.u0 {
        return;
    }
    out0[i] = in0[i] / max(flat_norm(params.u1), params.eps);
}

// One invocation per (output o, chunk c) of g = W flat, W = in1 [O = u0, L = u1], flat = in0,
// u2 chunks of CHUNK: out0[o u2 + c] = sum over the chunk of W[o, j] flat[j].
@compute @workgroup_size(WG)
fn fc2_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let len = params.u1;
    let chunks = params.u2;
    if t >= params.u0 * chunks {
        return;
    }
    let o = t / chunks;
    let start = (t % chunks) * CHUNK;
    let end = min(start + CHUNK, len);
    let row = o * len;
    var acc = 0.0;
    for (var j = start; j < end; j++) {
        acc += in1[row + j] * in0[j];
    }
    out0[t] = acc;
}

// One invocation per output o (u0 outputs, u2 chunks): out0[o] = bias in1[o] + the partial sums
// in0[o u2 ..] in chunk order (deterministic).
@compute @workgroup_size(WG)
fn fc2_finish(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_id(gid, nwg);
    let chunks = params.u2;
    if o >= params.u0 {
        return;
    }
    var acc = in1[o];
    for (var c = 0u; c < chunks; c++) {
        acc += in0[o * chunks + c];
    }
    out0[o] = acc;
}

// |in0| over u0 elements.
fn vector_norm(len: u32) -> f32 {
    var s = 0.0;
    for (var j = 0u; j < len; j++) {
        s += in0[j] * in0[j];
    }
    return sqrt(s);
}

// One invocation per element (u0 of them): out0 = in0 / max(|in0|, eps).
@compute @workgroup_size(WG)
fn normalize_vector(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.u0 {
        return;
    }
    out0[i] = in0[i] / max(vector_norm(params.u0), params.eps);
}

// One invocation per element of the backward of normalize_vector, with in0 = its input v and
// in1 = dL/dy: out0 = (dy - y (y . dy)) / |v|, or dy / eps where the norm was clamped.
@compute @workgroup_size(WG)
fn normalize_vector_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    let len = params.u0;
    if i >= len {
        return;
    }
    let norm = vector_norm(len);
    if norm <= params.eps {
        out0[i] = in1[i] / params.eps;
        return;
    }
    var ydy = 0.0;
    for (var j = 0u; j < len; j++) {
        ydy += in0[j] * in1[j];
    }
    ydy /= norm;
    out0[i] = (in1[i] - in0[i] / norm * ydy) / norm;
}

// One invocation per column k of two [u0, u1] matrices: out0[k] = sum_d in0[d, k] in1[d, k].
@compute @workgroup_size(WG)
fn column_dots(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg);
    let cols = params.u1;
    if k >= cols {
        return;
    }
    var acc = 0.0;
    for (var d = 0u; d < params.u0; d++) {
        acc += in0[d * cols + k] * in1[d * cols + k];
    }
    out0[k] = acc;
}

// One invocation per cluster column k ([D = u0, K = u1]) of the backward of the two
// normalisations, with in0 = intra-normalised V, in1 = dL/dflat, in2 = norms (|V_k| in [0, K),
// squared intra norms in [K, 2K)), in3 = column dots flat . dflat, in4 = mass:
//   dintra = (dflat - flat (flat . dflat)) / |flat|     (global normalisation),
//   dV     = (dintra - intra (intra . dintra)) / |V_k|  (column k),
// each divided by eps instead where its norm was clamped; out0 = dV and
// out1 = dC = -mass dV (+ beta dC).
@compute @workgroup_size(WG)
fn normalize_columns_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg);
    let rows = params.u0;
    let cols = params.u1;
    if k >= cols {
        return;
    }
    var fsq = 0.0;
    var gdot = 0.0;
    for (var c = 0u; c < cols; c++) {
        fsq += in2[cols + c];
        gdot += in3[c];
    }
    let fnorm = sqrt(fsq);
    let clamped = fnorm <= params.eps;
    let fscale = 1.0 / max(fnorm, params.eps);
    // Pass 1: intra . dintra of this column.
    var ydy = 0.0;
    for (var d = 0u; d < rows; d++) {
        let i = d * cols + k;
        ydy += in0[i] * dintra(in1[i], in0[i] * fscale, gdot, fnorm, clamped);
    }
    let norm = in2[k];
    let mass = in4[k];
    for (var d = 0u; d < rows; d++) {
        let i = d * cols + k;
        let g = dintra(in1[i], in0[i] * fscale, gdot, fnorm, clamped);
        var dv = g / params.eps;
        if norm > params.eps {
            dv = (g - in0[i] * ydy) / norm;
        }
        out0[i] = dv;
        out1[i] = with_beta(i, -mass * dv);
    }
}

fn dintra(dflat: f32, flat: f32, gdot: f32, fnorm: f32, clamped: bool) -> f32 {
    if clamped {
        return dflat / params.eps;
    }
    return (dflat - flat * gdot) / fnorm;
}

// One invocation per row n of out0 = da ([N = u0, K = u1], x dV), with in0 = a and in1 =
// sum_d C dV per cluster: da -= that, then the softmax backward a (da - a . da), in place.
@compute @workgroup_size(WG)
fn softmax_rows_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg);
    let cols = params.u1;
    if r >= params.u0 {
        return;
    }
    let base = r * cols;
    var dot = 0.0;
    for (var c = 0u; c < cols; c++) {
        dot += in0[base + c] * (out0[base + c] - in1[c]);
    }
    for (var c = 0u; c < cols; c++) {
        out0[base + c] = in0[base + c] * (out0[base + c] - in1[c] - dot);
    }
}
