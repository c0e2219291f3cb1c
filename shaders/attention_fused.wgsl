// Multi-head self-attention for narrow heads (head width HD <= 16) on CPU adapters with 8-lane
// subgroups (lavapipe): the whole softmax(Q K^T scale) m V of every head in ONE dispatch, and
// its backward in two, instead of a chain of slicing copies, score matrix products and row
// softmaxes per head and query block. Nothing of size tokens x tokens is ever stored.
//
// Layout: the packed projection P = [Q | K | V] is [N, 3d] (qkv), the head outputs O and their
// gradient dO are [N, d], the logsumexp and D_i = rowsum(dO_i O_i) are [heads, N]. Workgroup y
// is the head, so all lanes of a subgroup work on one head; each invocation owns one query row
// (forward, dQ) or one key row (dK, dV).
//
// Segments: the N rows are several clouds stacked, and a row attends only to the rows of its
// own segment. Workgroup x is entry x of the host's table `segs` (4 u32 each: the segment's
// first row, its length, the entry's first row within it, the segment's index), so a workgroup
// never straddles two segments and every row walks its own segment's keys from its first one,
// exactly as a lone cloud does: a cloud's result does not depend on its batch-mates. Rows and
// keys are numbered within their segment for the dropout hash, whose seed is the call's seed
// xor (segment index x 0x9e3779b9), so a segment-0 mask is a lone cloud's.
//
// Why it is fast on llvmpipe (SPEC.md section 9): a storage load costs one lane and one
// component at a time, even when all lanes read the same address. So the rows every lane needs
// are loaded 8 at a time, one DIFFERENT row per lane, and travel to the other lanes by
// subgroupShuffle with a loop-constant lane; no workgroup memory, no barriers.
//
// The forward keeps an online softmax per row (the running max m and sum l, rescaled once per
// chunk of 8 keys). The backward recomputes the weights from the stored logsumexp
// (FlashAttention-style): p = exp(s - lse_i), dS = scale p (mask dA' - D_i) with
// dA' = dO_i . V_j; then dQ_i = sum_j dS_ij K_j, dK_j = sum_i dS_ij Q_i, dV_j = sum_i p m dO_i,
// each sum taken in ascending order by one invocation (deterministic, no atomics).
//
// Dropout uses the same counter hash of (seed, head, i, j) as attention.wgsl, so both kernels
// and the host mask (ops::attention::AttnDropout) agree bit for bit on which weights drop.

struct Params {
    // tokens N (all segments)
    n: u32,
    // model width d = heads * HD
    d: u32,
    // dropout: keep when hash >> 8 >= threshold (0 disables), kept weights times keep_scale
    threshold: u32,
    seed: u32,
    // 1 / sqrt(HD)
    scale: f32,
    keep_scale: f32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u;
// The subgroup width the host guarantees (llvmpipe at 256 bits).
const LANES: u32 = 8u;
// Register arrays are sized for the widest head this kernel accepts.
const MAX_HD: u32 = 16u;

// Head width, set by the host per pipeline (a constant, so the channel loops unroll).
override HD: u32 = 16u;

@group(0) @binding(0) var<uniform> params: Params;
// Forward: O. Backward: dP = [dQ | dK | dV], [N, 3d].
@group(0) @binding(1) var<storage, read_write> outp: array<f32>;
// Logsumexp [heads, N]: written by the forward, read by the backward.
@group(0) @binding(2) var<storage, read_write> lse: array<f32>;
@group(0) @binding(3) var<storage, read> qkv: array<f32>;
// The workgroup table: (first row, length, first row of the entry within it, index) per entry.
@group(0) @binding(4) var<storage, read> segs: array<u32>;
// Backward only: dO [N, d] and D [heads, N].
@group(0) @binding(5) var<storage, read> dheads: array<f32>;
@group(0) @binding(6) var<storage, read> delta: array<f32>;

// The segment workgroup x works in.
struct Seg {
    // first row (global)
    start: u32,
    // rows
    n: u32,
    // this invocation's row within the segment (may be >= n: a padding lane)
    i: u32,
    // hash seed of the segment
    seed: u32,
}

fn segment(x: u32, li: u32) -> Seg {
    let e = 4u * x;
    return Seg(segs[e], segs[e + 1u], segs[e + 2u] + li, params.seed ^ (segs[e + 3u] * 0x9e3779b9u));
}

// "lowbias32" integer mixer (Wellons), as in attention.wgsl.
fn mix32(v: u32) -> u32 {
    var x = v;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

// The part of the dropout hash that depends on (segment seed, head, query row) only.
fn row_key(seed: u32, h: u32, i: u32) -> u32 {
    return mix32(i ^ mix32(h ^ mix32(seed)));
}

// Dropout scale of weight (h, i, j) given row_key(h, i): 0 or keep_scale, 1 when off.
fn drop_at(key: u32, j: u32) -> f32 {
    if params.threshold == 0u {
        return 1.0;
    }
    return select(0.0, params.keep_scale, (mix32(j ^ key) >> 8u) >= params.threshold);
}

// Offset of head h's channels of part (0 Q, 1 K, 2 V) of token t in qkv.
fn at(t: u32, part: u32, h: u32) -> u32 {
    return t * 3u * params.d + part * params.d + h * HD;
}

// Head h's channels of part (0 Q, 1 K, 2 V) of token t, times `scale`.
fn head_row(t: u32, part: u32, h: u32, scale: f32) -> array<f32, MAX_HD> {
    var r: array<f32, MAX_HD>;
    for (var c = 0u; c < HD; c++) {
        r[c] = qkv[at(t, part, h) + c] * scale;
    }
    return r;
}

// Head h's channels of dO for token t.
fn dout_row(t: u32, h: u32) -> array<f32, MAX_HD> {
    var r: array<f32, MAX_HD>;
    for (var c = 0u; c < HD; c++) {
        r[c] = dheads[t * params.d + h * HD + c];
    }
    return r;
}

// O_i = sum_j softmax_j(scale Q_i . K_j) m_ij V_j for query row i of head wid.y, and lse.
@compute @workgroup_size(WG)
fn attend_fused(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let sg = segment(wid.x, li);
    let n = sg.n;
    let h = wid.y;
    let i = sg.i;
    // Rows past the end still load (a valid row) and shuffle with their subgroup.
    let row = min(i, n - 1u);
    let q = head_row(sg.start + row, 0u, h, params.scale);
    let key = row_key(sg.seed, h, row);
    var acc: array<f32, MAX_HD>;
    var m = -3.0e38;
    var l = 0.0;
    for (var j0 = 0u; j0 < n; j0 += LANES) {
        // This lane loads key row j0 + lane; the subgroup then has 8 keys.
        let mine = sg.start + min(j0 + lane, n - 1u);
        let k = head_row(mine, 1u, h, 1.0);
        let v = head_row(mine, 2u, h, 1.0);
        var s: array<f32, LANES>;
        var cm = m;
        for (var t = 0u; t < LANES; t++) {
            var dot = 0.0;
            for (var c = 0u; c < HD; c++) {
                dot += q[c] * subgroupShuffle(k[c], t);
            }
            s[t] = select(-3.0e38, dot, j0 + t < n);
            cm = max(cm, s[t]);
        }
        let corr = exp(m - cm);
        l *= corr;
        for (var c = 0u; c < HD; c++) {
            acc[c] *= corr;
        }
        for (var t = 0u; t < LANES; t++) {
            let p = exp(s[t] - cm);
            l += p;
            let w = p * drop_at(key, j0 + t);
            for (var c = 0u; c < HD; c++) {
                acc[c] += w * subgroupShuffle(v[c], t);
            }
        }
        m = cm;
    }
    if i < n {
        let g = sg.start + i;
        let inv = 1.0 / l;
        for (var c = 0u; c < HD; c++) {
            outp[g * params.d + h * HD + c] = acc[c] * inv;
        }
        lse[h * params.n + g] = m + log(l);
    }
}

// dQ_i = sum_j dS_ij K_j for query row i of head wid.y, into the Q columns of dP.
@compute @workgroup_size(WG)
fn attend_fused_dq(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let sg = segment(wid.x, li);
    let n = sg.n;
    let h = wid.y;
    let i = sg.i;
    let row = sg.start + min(i, n - 1u);
    let q = head_row(row, 0u, h, params.scale);
    let dout = dout_row(row, h);
    let lse_i = lse[h * params.n + row];
    let d_i = delta[h * params.n + row];
    let key = row_key(sg.seed, h, row - sg.start);
    var dq: array<f32, MAX_HD>;
    for (var j0 = 0u; j0 < n; j0 += LANES) {
        let mine = sg.start + min(j0 + lane, n - 1u);
        let k = head_row(mine, 1u, h, 1.0);
        let v = head_row(mine, 2u, h, 1.0);
        for (var t = 0u; t < LANES; t++) {
            var kt: array<f32, MAX_HD>;
            var s = 0.0;
            var da = 0.0;
            for (var c = 0u; c < HD; c++) {
                kt[c] = subgroupShuffle(k[c], t);
                s += q[c] * kt[c];
                da += dout[c] * subgroupShuffle(v[c], t);
            }
            let j = j0 + t;
            let p = exp(s - lse_i);
            let ds = select(0.0, params.scale * p * (drop_at(key, j) * da - d_i), j < n);
            for (var c = 0u; c < HD; c++) {
                dq[c] += ds * kt[c];
            }
        }
    }
    if i < n {
        for (var c = 0u; c < HD; c++) {
            outp[at(sg.start + i, 0u, h) + c] = dq[c];
        }
    }
}

// dK_j = sum_i dS_ij Q_i and dV_j = sum_i p_ij m_ij dO_i for key row j of head wid.y, into the
// K and V columns of dP.
@compute @workgroup_size(WG)
fn attend_fused_dkv(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let sg = segment(wid.x, li);
    let n = sg.n;
    let h = wid.y;
    let j = sg.i;
    let col = min(j, n - 1u);
    let k = head_row(sg.start + col, 1u, h, 1.0);
    let v = head_row(sg.start + col, 2u, h, 1.0);
    var dk: array<f32, MAX_HD>;
    var dv: array<f32, MAX_HD>;
    for (var i0 = 0u; i0 < n; i0 += LANES) {
        // This lane loads query row i0 + lane with its dO, lse, D and hash key.
        let local = min(i0 + lane, n - 1u);
        let mine = sg.start + local;
        let q = head_row(mine, 0u, h, 1.0);
        let dout = dout_row(mine, h);
        let lse_m = lse[h * params.n + mine];
        let d_m = delta[h * params.n + mine];
        let key_m = row_key(sg.seed, h, local);
        for (var t = 0u; t < LANES; t++) {
            var qt: array<f32, MAX_HD>;
            var ot: array<f32, MAX_HD>;
            var s = 0.0;
            var da = 0.0;
            for (var c = 0u; c < HD; c++) {
                qt[c] = subgroupShuffle(q[c], t);
                ot[c] = subgroupShuffle(dout[c], t);
                s += qt[c] * k[c];
                da += ot[c] * v[c];
            }
            let valid = i0 + t < n;
            let p = exp(s * params.scale - subgroupShuffle(lse_m, t));
            let mask = drop_at(subgroupShuffle(key_m, t), col);
            let ds = select(0.0, params.scale * p * (mask * da - subgroupShuffle(d_m, t)), valid);
            let pm = select(0.0, p * mask, valid);
            for (var c = 0u; c < HD; c++) {
                dk[c] += ds * qt[c];
                dv[c] += pm * ot[c];
            }
        }
    }
    if j < n {
        let g = sg.start + j;
        for (var c = 0u; c < HD; c++) {
            outp[at(g, 1u, h) + c] = dk[c];
            outp[at(g, 2u, h) + c] = dv[c];
        }
    }
}
