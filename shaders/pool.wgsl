// Max-pooling over pool neighbours, nearest upsampling and strided copies (concatenation).
// Neighbour matrices are [rows * width] u32; an index >= ns (the number of supports) is the
// shadow: a ZERO feature row (KEYS.md 5.3), so a pooled row with a shadow is clipped at 0.
//
// - max_pool: one invocation per (output row, channel); the first column attaining the max wins
//   (strict >), and argmax = ns when the zero shadow row won.
// - max_pool_backward: one invocation per support row; it walks the inverted argmax list of its
//   support (flat positions q * C + c, ascending) and adds each dy to its channel. The row
//   belongs to one invocation, so the sums are deterministic without atomics.
// - upsample: one invocation per (fine row, channel): column 0 of the upsample matrix.
// - upsample_backward: one invocation per (coarse row, channel) over the inverted column 0.
// - copy_cols: one invocation per (row, column) of a strided 2-D block copy (u32 bits, so it
//   moves f32 features and u32 indices alike); with `acc` set it adds f32 values instead.

struct Params {
    rows: u32,
    cols: u32,
    width: u32,
    ns: u32,
    // copy_cols: source and destination row strides and column offsets
    src_stride: u32,
    src_off: u32,
    dst_stride: u32,
    dst_off: u32,
    // bit 0: accumulate into the output
    flags: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn accumulate() -> bool {
    return (params.flags & 1u) != 0u;
}

// ---- max_pool (rows = Nq, cols = C) -------------------------------------------------------

@group(0) @binding(1) var<storage, read> mx: array<f32>;
@group(0) @binding(2) var<storage, read> mpools: array<u32>;
@group(0) @binding(3) var<storage, read_write> my: array<f32>;
@group(0) @binding(4) var<storage, read_write> margmax: array<u32>;

// One invocation: the max of one channel over one pool row, and the support that gave it.
@compute @workgroup_size(WG)
fn max_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let c = params.cols;
    let q = i / c;
    let ch = i % c;
    var best = bitcast<f32>(0xff800000u);
    var arg = 0u;
    for (var j = 0u; j < params.width; j++) {
        let s = mpools[q * params.width + j];
        var v = 0.0;
        if s < params.ns {
            v = mx[s * c + ch];
        }
        if v > best {
            best = v;
            arg = min(s, params.ns);
        }
    }
    my[i] = best;
    margmax[i] = arg;
}

// ---- max_pool_backward / upsample_backward (rows = Ns, cols = C) --------------------------

@group(0) @binding(1) var<storage, read> bentries: array<u32>;
@group(0) @binding(2) var<storage, read> bstart: array<u32>;
@group(0) @binding(3) var<storage, read> bdy: array<f32>;
@group(0) @binding(4) var<storage, read_write> bdx: array<f32>;

// One invocation: dx[s, :] = the sum of dy over the outputs whose max came from support s.
@compute @workgroup_size(WG)
fn max_pool_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_id(gid, nwg);
    if s >= params.rows {
        return;
    }
    let c = params.cols;
    let row = s * c;
    if !accumulate() {
        for (var k = 0u; k < c; k++) {
            bdx[row + k] = 0.0;
        }
    }
    for (var e = bstart[s]; e < bstart[s + 1u]; e++) {
        let pos = bentries[e];
        bdx[row + pos % c] += bdy[pos];
    }
}

// One invocation: dx[s, c] = the sum of dy[i, c] over the fine rows i whose nearest coarse
// point is s (entries are fine row indices, ascending).
@compute @workgroup_size(WG)
fn upsample_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let c = params.cols;
    let s = i / c;
    let ch = i % c;
    var acc = 0.0;
    for (var e = bstart[s]; e < bstart[s + 1u]; e++) {
        acc += bdy[bentries[e] * c + ch];
    }
    if accumulate() {
        acc += bdx[i];
    }
    bdx[i] = acc;
}

// ---- upsample (rows = Nf, cols = C) -------------------------------------------------------

@group(0) @binding(1) var<storage, read> ux: array<f32>;
@group(0) @binding(2) var<storage, read> uidx: array<u32>;
@group(0) @binding(3) var<storage, read_write> uy: array<f32>;

// One invocation: y[i, c] = x[up[i, 0], c], or 0 for a shadow.
@compute @workgroup_size(WG)
fn upsample(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let c = params.cols;
    let s = uidx[(i / c) * params.width];
    var v = 0.0;
    if s < params.ns {
        v = ux[s * c + i % c];
    }
    uy[i] = v;
}

// ---- copy_cols (rows x cols block) --------------------------------------------------------

@group(0) @binding(1) var<storage, read> csrc: array<u32>;
@group(0) @binding(2) var<storage, read_write> cdst: array<u32>;

// One invocation: dst[row, dst_off + k] = src[row, src_off + k] (or += as f32).
@compute @workgroup_size(WG)
fn copy_cols(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let row = i / params.cols;
    let k = i % params.cols;
    let src_at = row * params.src_stride + params.src_off + k;
    let dst_at = row * params.dst_stride + params.dst_off + k;
    if accumulate() {
        cdst[dst_at] = bitcast<u32>(bitcast<f32>(cdst[dst_at]) + bitcast<f32>(csrc[src_at]));
    } else {
        cdst[dst_at] = csrc[src_at];
    }
}
