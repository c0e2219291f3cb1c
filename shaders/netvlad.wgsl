// NetVLAD (AEGIS: no gating, no batch norm), the parts that are not matrix products (those go
// through ops::matmul): the soft-assignment softmax over clusters, the residual to the centres
// with intra (per cluster) L2 normalisation, the global normalisation of the feature-major flat
// vector, the 65536 -> 256 reduction as a split-k matrix-vector product with a fixed-order sum,
// the final normalisation, and the backward of each. F.normalize semantics: v / max(|v|, eps).
//
// Bindings: writable first (a kernel that writes one buffer binds it to both writable slots),
// then the read-only inputs in0.. in the order each kernel's comment gives.
//
// Batches: the kernels past the soft assignment work on B clouds at once (u3 = B), cloud b's
// [D, K] residuals, norms, flat vector and descriptor stored one after the other; each cloud's
// values are computed exactly as for a cloud alone. The per-segment steps (the aggregation over
// a cloud's tokens and the backward's products with them) are in netvlad_segments.wgsl.

struct Params {
    // rows and columns of the matrix a kernel walks (or the vector length in u0)
    u0: u32,
    u1: u32,
    // fc2: chunks per output; column_dots: 1 when in0 is per cloud, 0 when shared
    u2: u32,
    // clouds B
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

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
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

// One invocation per (cloud b, cluster column k) of out0 = x^T a ([B, D = u0, K = u1]), with
// in0 = mass (sum_n a[n, k], [B, K]) and in1 = centres C [D, K]: v = x^T a - mass C, then
// v / max(|v|, eps) in place; out1[b 2K + k] = |v| and out1[b 2K + K + k] =
// |v / max(|v|, eps)|^2 (for the global norm).
@compute @workgroup_size(WG)
fn residual_columns(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let rows = params.u0;
    let cols = params.u1;
    if t >= cols * params.u3 {
        return;
    }
    let b = t / cols;
    let k = t % cols;
    let base = b * rows * cols;
    let mass = in0[t];
    var sq = 0.0;
    for (var d = 0u; d < rows; d++) {
        let i = d * cols + k;
        let v = out0[base + i] - mass * in1[i];
        out0[base + i] = v;
        sq += v * v;
    }
    let norm = sqrt(sq);
    let inv = 1.0 / max(norm, params.eps);
    for (var d = 0u; d < rows; d++) {
        out0[base + d * cols + k] *= inv;
    }
    out1[b * 2u * cols + k] = norm;
    out1[b * 2u * cols + cols + k] = sq * inv * inv;
}

// |flat| of cloud b from its squared column norms in norms[b 2K + K ..) (K = u1), summed in a
// fixed order.
fn flat_norm(b: u32, k_count: u32) -> f32 {
    var s = 0.0;
    let base = b * 2u * k_count + k_count;
    for (var k = 0u; k < k_count; k++) {
        s += in1[base + k];
    }
    return sqrt(s);
}

// One invocation per element of the flat vectors (u0 = D K elements each, u1 = K, u3 clouds):
// with in0 = the intra-normalised [B, D, K] and in1 = the norms, out0 = in0 / max(|in0|, eps)
// per cloud. Row-major [D, K] is already the feature-major flat order d K + k.
@compute @workgroup_size(WG)
fn flatten_normalize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.u0 * params.u3 {
        return;
    }
    out0[i] = in0[i] / max(flat_norm(i / params.u0, params.u1), params.eps);
}

// One invocation per (cloud b, output o, chunk c) of g_b = W flat_b, W = in1 [O = u0, L = u1],
// flat = in0 [B, L], u2 chunks of CHUNK: out0[(b O + o) u2 + c] = sum over the chunk of
// W[o, j] flat_b[j].
@compute @workgroup_size(WG)
fn fc2_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let len = params.u1;
    let chunks = params.u2;
    if t >= params.u0 * chunks * params.u3 {
        return;
    }
    let bo = t / chunks;
    let b = bo / params.u0;
    let o = bo % params.u0;
    let start = (t % chunks) * CHUNK;
    let end = min(start + CHUNK, len);
    let row = o * len;
    let flat = b * len;
    var acc = 0.0;
    for (var j = start; j < end; j++) {
        acc += in1[row + j] * in0[flat + j];
    }
    out0[t] = acc;
}

// One invocation per (cloud b, output o) (u0 outputs, u2 chunks, u3 clouds): out0[b O + o] =
// bias in1[o] + the partial sums in0[(b O + o) u2 ..] in chunk order (deterministic).
@compute @workgroup_size(WG)
fn fc2_finish(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let chunks = params.u2;
    if t >= params.u0 * params.u3 {
        return;
    }
    var acc = in1[t % params.u0];
    for (var c = 0u; c < chunks; c++) {
        acc += in0[t * chunks + c];
    }
    out0[t] = acc;
}

// |in0| over the u0 elements from base.
fn vector_norm(base: u32, len: u32) -> f32 {
    var s = 0.0;
    for (var j = 0u; j < len; j++) {
        s += in0[base + j] * in0[base + j];
    }
    return sqrt(s);
}

// One invocation per element of u3 vectors of u0: out0 = in0 / max(|in0|, eps), per vector.
@compute @workgroup_size(WG)
fn normalize_vector(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    let len = params.u0;
    if i >= len * params.u3 {
        return;
    }
    out0[i] = in0[i] / max(vector_norm(i - i % len, len), params.eps);
}

// One invocation per element of the backward of normalize_vector (u3 vectors of u0), with
// in0 = its input v and in1 = dL/dy: out0 = (dy - y (y . dy)) / |v|, or dy / eps where the
// norm was clamped.
@compute @workgroup_size(WG)
fn normalize_vector_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    let len = params.u0;
    if i >= len * params.u3 {
        return;
    }
    let base = i - i % len;
    let norm = vector_norm(base, len);
    if norm <= params.eps {
        out0[i] = in1[i] / params.eps;
        return;
    }
    var ydy = 0.0;
    for (var j = 0u; j < len; j++) {
        ydy += in0[base + j] * in1[base + j];
    }
    ydy /= norm;
    out0[i] = (in1[i] - in0[i] / norm * ydy) / norm;
}

// One invocation per (cloud b, column k) of [u0, u1] matrices: out0[b K + k] =
// sum_d in0[d, k] in1_b[d, k], in1 per cloud ([B, D, K]) and in0 per cloud too when u2 is 1,
// else shared.
@compute @workgroup_size(WG)
fn column_dots(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let cols = params.u1;
    if t >= cols * params.u3 {
        return;
    }
    let b = t / cols;
    let k = t % cols;
    let base1 = b * params.u0 * cols;
    let base0 = base1 * params.u2;
    var acc = 0.0;
    for (var d = 0u; d < params.u0; d++) {
        acc += in0[base0 + d * cols + k] * in1[base1 + d * cols + k];
    }
    out0[t] = acc;
}

// One invocation per (cloud b, cluster column k) ([B, D = u0, K = u1]) of the backward of the
// two normalisations, with in0 = intra-normalised V, in1 = dL/dflat, in2 = norms (per cloud
// |V_k| then the squared intra norms, 2K), in3 = column dots flat . dflat ([B, K]):
//   dintra = (dflat - flat (flat . dflat)) / |flat|     (global normalisation),
//   dV     = (dintra - intra (intra . dintra)) / |V_k|  (column k),
// each divided by eps instead where its norm was clamped; out0 = dV ([B, D, K]).
@compute @workgroup_size(WG)
fn normalize_columns_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let rows = params.u0;
    let cols = params.u1;
    if t >= cols * params.u3 {
        return;
    }
    let b = t / cols;
    let k = t % cols;
    let base = b * rows * cols;
    let nbase = b * 2u * cols;
    var fsq = 0.0;
    var gdot = 0.0;
    for (var c = 0u; c < cols; c++) {
        fsq += in2[nbase + cols + c];
        gdot += in3[b * cols + c];
    }
    let fnorm = sqrt(fsq);
    let clamped = fnorm <= params.eps;
    let fscale = 1.0 / max(fnorm, params.eps);
    // Pass 1: intra . dintra of this column.
    var ydy = 0.0;
    for (var d = 0u; d < rows; d++) {
        let i = base + d * cols + k;
        ydy += in0[i] * dintra(in1[i], in0[i] * fscale, gdot, fnorm, clamped);
    }
    let norm = in2[nbase + k];
    for (var d = 0u; d < rows; d++) {
        let i = base + d * cols + k;
        let g = dintra(in1[i], in0[i] * fscale, gdot, fnorm, clamped);
        var dv = g / params.eps;
        if norm > params.eps {
            dv = (g - in0[i] * ydy) / norm;
        }
        out0[i] = dv;
    }
}

fn dintra(dflat: f32, flat: f32, gdot: f32, fnorm: f32, clamped: bool) -> f32 {
    if clamped {
        return dflat / params.eps;
    }
    return (dflat - flat * gdot) / fnorm;
}
