// Multi-head self-attention, the parts that are not matrix products (those go through
// ops::matmul, batched over the heads on strided views of the packed projection): the row
// softmax of one block of queries with its logsumexp and the dropout mask, the backward's
// D_i = rowsum(dO_i * O_i), and the backward's element-wise step from recomputed scores to dS.
// The host walks over blocks of queries so that no tokens x tokens x heads matrix ever exists;
// a block's scores are [heads, rows, N], head after head.
//
// Dropout on the attention weights uses a counter-based hash of (seed, head, query i, key j),
// so the backward regenerates the forward's mask without storing it (the host has a bit-exact
// twin, ops::attention::AttnDropout::mask). Grids past 65,535 workgroups arrive 2-D.

struct Params {
    // softmax_rows / softmax_bwd: rows of the block, keys N, first query row0, heads, row
    // stride of the score block (N rounded up to whole vec4s)
    // delta_rows: tokens N, model width d, head width hd, heads
    u0: u32,
    u1: u32,
    u2: u32,
    u3: u32,
    u4: u32,
    u5: u32,
    // dropout: keep when hash >> 8 >= threshold (0 disables), kept weights times keep_scale
    threshold: u32,
    seed: u32,
    // 1 / sqrt(head width)
    scale: f32,
    keep_scale: f32,
    // softmax_rows / softmax_bwd: the logsumexp and D of (head h, segment row q) are at
    // h * lse_stride + lse_off + q (the segment's first row in the batch of N rows)
    lse_stride: u32,
    lse_off: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
// Writable bindings first, so kernels that write but read nothing declare only what they use;
// a kernel that writes one buffer binds it to both writable slots.
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
@group(0) @binding(3) var<storage, read> src: array<f32>;
@group(0) @binding(4) var<storage, read> aux: array<f32>;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// "lowbias32" integer mixer (Wellons): a cheap, well-distributed 32-bit hash.
fn mix32(v: u32) -> u32 {
    var x = v;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

// Dropout scale of attention weight (head h, query i, key j): 0 or keep_scale, 1 when off.
fn drop_scale(h: u32, i: u32, j: u32) -> f32 {
    if params.threshold == 0u {
        return 1.0;
    }
    let u = mix32(j ^ mix32(i ^ mix32(h ^ mix32(params.seed)))) >> 8u;
    return select(0.0, params.keep_scale, u >= params.threshold);
}

// One invocation turns one score row of the block (raw Q_i . K_j; row t = h * rows + i of the
// [heads * rows, N] block in dst, rows u4 apart, N the segment's keys) into attention weights
// times the dropout mask, and stores the row's logsumexp of the scaled scores at lse_at(h, q),
// q = row0 + i the query's row within its segment. Two passes: an online max and sum, then the
// write.
@compute @workgroup_size(WG)
fn softmax_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let rows = params.u0;
    let n = params.u1;
    if t >= rows * params.u3 {
        return;
    }
    let h = t / rows;
    let i = t % rows;
    let base = t * params.u4;
    var m = -3.0e38;
    var l = 0.0;
    for (var j = 0u; j < n; j++) {
        let s = dst[base + j] * params.scale;
        if s > m {
            l = l * exp(m - s) + 1.0;
            m = s;
        } else {
            l += exp(s - m);
        }
    }
    let q = params.u2 + i;
    let inv = 1.0 / l;
    for (var j = 0u; j < n; j++) {
        let p = exp(dst[base + j] * params.scale - m) * inv;
        dst[base + j] = p * drop_scale(h, q, j);
    }
    out[lse_at(h, q)] = m + log(l);
}

fn lse_at(h: u32, q: u32) -> u32 {
    return h * params.lse_stride + params.lse_off + q;
}

// One invocation per (token i, head h): dst[h * N + i] = sum_c dO[i, h hd + c] O[i, h hd + c],
// with dO in src and O in aux, both [N, d].
@compute @workgroup_size(WG)
fn delta_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let n = params.u0;
    let d = params.u1;
    let hd = params.u2;
    if t >= n * params.u3 {
        return;
    }
    let h = t / n;
    let i = t % n;
    let base = i * d + h * hd;
    var acc = 0.0;
    for (var c = 0u; c < hd; c++) {
        acc += src[base + c] * aux[base + c];
    }
    dst[t] = acc;
}

// One invocation per (head h, query row i) of a block, row t = h * rows + i: with the
// recomputed raw scores s in dst and dA' = dO_i . V_j in out, both [heads * rows, N] with rows
// u4 apart, logsumexp in src and D in aux (both at lse_at), for every key j:
//   p = exp(s scale - lse_i), m = dropout scale,
//   dst <- p m                       (the weights the forward applied, for dV = (P m)^T dO),
//   out <- scale p (m dA' - D_i)     (dS of the raw scores, for dQ = dS K and dK = dS^T Q).
// A row per invocation loads lse_i and D_i once and needs no index division per element.
@compute @workgroup_size(WG)
fn softmax_bwd(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let rows = params.u0;
    let n = params.u1;
    if t >= rows * params.u3 {
        return;
    }
    let h = t / rows;
    let q = params.u2 + t % rows;
    let lse = src[lse_at(h, q)];
    let delta = aux[lse_at(h, q)];
    let base = t * params.u4;
    for (var j = 0u; j < n; j++) {
        let p = exp(dst[base + j] * params.scale - lse);
        let m = drop_scale(h, q, j);
        dst[base + j] = p * m;
        out[base + j] = params.scale * p * (m * out[base + j] - delta);
    }
}
