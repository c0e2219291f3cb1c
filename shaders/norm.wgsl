// Batch norm (per channel over all rows of [rows, cols]) and layer norm (per row over its cols),
// forward and backward. Every statistic is a fixed-order block sum (no atomics), so results are
// bit-for-bit reproducible. Stats tensors hold two rows: mean, then 1 / sqrt(var + eps); they
// are [2, cols] for batch norm and [2, rows] for layer norm.
//
// - bn_partial: one invocation per (row block, channel) sums `span` rows in order into
//   part[(k * blocks + block) * cols + col], k = 0 (and k = 1 for the gradient modes).
// - bn_finish: one invocation per channel sums the blocks in order and finishes a statistic.
// - bn_apply, bn_dx: one invocation per element.
// - ln_forward, ln_dx: one invocation per row (widths up to a few thousand).

struct Params {
    rows: u32,
    cols: u32,
    // rows per block of bn_partial; bn_finish sums ceil(rows / span) blocks
    span: u32,
    mode: u32,
    momentum: f32,
    eps: f32,
    // bit 0: bn_finish VAR updates the running statistics; GRAD adds to dweight and dbias.
    flags: u32,
    _pad0: u32,
}

// bn_partial modes
const SUM_X: u32 = 0u;
const SUM_SQ: u32 = 1u;
const GRAD_CHANNEL: u32 = 2u;
const GRAD_ROW: u32 = 3u;
// bn_finish modes
const MEAN: u32 = 0u;
const VAR: u32 = 1u;
const EVAL: u32 = 2u;
const GRAD: u32 = 3u;

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn blocks() -> u32 {
    return max(1u, (params.rows + params.span - 1u) / params.span);
}

// ---- bn_partial --------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> px: array<f32>;
@group(0) @binding(2) var<storage, read> pdy: array<f32>;
@group(0) @binding(3) var<storage, read> pstats: array<f32>;
@group(0) @binding(4) var<storage, read_write> part: array<f32>;

// x normalised by channel (batch norm) or row (layer norm) statistics.
fn partial_xhat(row: u32, col: u32, v: f32) -> f32 {
    if params.mode == GRAD_ROW {
        return (v - pstats[row]) * pstats[params.rows + row];
    }
    return (v - pstats[col]) * pstats[params.cols + col];
}

// One invocation: the sums of one channel over one block of rows.
@compute @workgroup_size(WG)
fn bn_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = linear_id(gid, nwg);
    let nb = blocks();
    if g >= nb * params.cols {
        return;
    }
    let col = g % params.cols;
    let block = g / params.cols;
    let end = min(params.rows, (block + 1u) * params.span);
    var s0 = 0.0;
    var s1 = 0.0;
    for (var row = block * params.span; row < end; row++) {
        let i = row * params.cols + col;
        let v = px[i];
        switch params.mode {
            case SUM_X: {
                s0 += v;
            }
            case SUM_SQ: {
                let d = v - pstats[col];
                s0 += d * d;
            }
            default: {
                let gy = pdy[i];
                s0 += gy;
                s1 += gy * partial_xhat(row, col, v);
            }
        }
    }
    part[block * params.cols + col] = s0;
    if params.mode >= GRAD_CHANNEL {
        part[(nb + block) * params.cols + col] = s1;
    }
}

// ---- bn_finish ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> fpart: array<f32>;
// MEAN / VAR / EVAL: the stats [2, cols]; GRAD: the fresh sums [2, cols] (dbias, dweight)
@group(0) @binding(2) var<storage, read_write> fstats: array<f32>;
// running_mean / dweight
@group(0) @binding(3) var<storage, read_write> fa: array<f32>;
// running_var / dbias
@group(0) @binding(4) var<storage, read_write> fb: array<f32>;

fn block_sum(k: u32, col: u32) -> f32 {
    let nb = blocks();
    var s = 0.0;
    for (var b = 0u; b < nb; b++) {
        s += fpart[(k * nb + b) * params.cols + col];
    }
    return s;
}

// One invocation: one channel's statistic from the block sums.
@compute @workgroup_size(WG)
fn bn_finish(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let col = linear_id(gid, nwg);
    if col >= params.cols {
        return;
    }
    let c = params.cols;
    let inv_n = 1.0 / f32(max(params.rows, 1u));
    switch params.mode {
        case MEAN: {
            fstats[col] = block_sum(0u, col) * inv_n;
        }
        case VAR: {
            let var_b = block_sum(0u, col) * inv_n;
            fstats[c + col] = 1.0 / sqrt(var_b + params.eps);
            if (params.flags & 1u) != 0u {
                // PyTorch's running update uses the unbiased variance (biased for one row).
                let n = f32(params.rows);
                let unbias = select(1.0, n / (n - 1.0), params.rows > 1u);
                let m = params.momentum;
                fa[col] = (1.0 - m) * fa[col] + m * fstats[col];
                fb[col] = (1.0 - m) * fb[col] + m * var_b * unbias;
            }
        }
        case EVAL: {
            fstats[col] = fa[col];
            fstats[c + col] = 1.0 / sqrt(fb[col] + params.eps);
        }
        default: {
            let db = block_sum(0u, col);
            let dw = block_sum(1u, col);
            fstats[col] = db;
            fstats[c + col] = dw;
            if (params.flags & 1u) != 0u {
                fa[col] += dw;
                fb[col] += db;
            } else {
                fa[col] = dw;
                fb[col] = db;
            }
        }
    }
}

// ---- bn_apply ----------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> ax: array<f32>;
@group(0) @binding(2) var<storage, read> aweight: array<f32>;
@group(0) @binding(3) var<storage, read> abias: array<f32>;
@group(0) @binding(4) var<storage, read> astats: array<f32>;
@group(0) @binding(5) var<storage, read_write> ay: array<f32>;

// One invocation: y = (x - mean) inv_std weight + bias for one element.
@compute @workgroup_size(WG)
fn bn_apply(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let col = i % params.cols;
    ay[i] = (ax[i] - astats[col]) * astats[params.cols + col] * aweight[col] + abias[col];
}

// ---- bn_dx -------------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> dx_x: array<f32>;
@group(0) @binding(2) var<storage, read> dx_dy: array<f32>;
@group(0) @binding(3) var<storage, read> dx_weight: array<f32>;
@group(0) @binding(4) var<storage, read> dx_stats: array<f32>;
// the fresh sums of bn_finish GRAD: dbias, then dweight
@group(0) @binding(5) var<storage, read> dx_sums: array<f32>;
@group(0) @binding(6) var<storage, read_write> dx_out: array<f32>;

// One invocation: dx for one element through the batch statistics,
// inv_std w (dy - (sum dy + xhat sum dy xhat) / N).
@compute @workgroup_size(WG)
fn bn_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= params.rows * params.cols {
        return;
    }
    let c = params.cols;
    let col = i % c;
    let inv_std = dx_stats[c + col];
    let xhat = (dx_x[i] - dx_stats[col]) * inv_std;
    let inv_n = 1.0 / f32(max(params.rows, 1u));
    let g = dx_dy[i] - inv_n * (dx_sums[col] + xhat * dx_sums[c + col]);
    dx_out[i] = dx_weight[col] * inv_std * g;
}

// ---- ln_forward --------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> lx: array<f32>;
@group(0) @binding(2) var<storage, read> lweight: array<f32>;
@group(0) @binding(3) var<storage, read> lbias: array<f32>;
@group(0) @binding(4) var<storage, read_write> lstats: array<f32>;
@group(0) @binding(5) var<storage, read_write> ly: array<f32>;

// One invocation: one row's mean and biased variance (two passes), then the normalised row.
@compute @workgroup_size(WG)
fn ln_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = linear_id(gid, nwg);
    if row >= params.rows {
        return;
    }
    let c = params.cols;
    let base = row * c;
    var s = 0.0;
    for (var k = 0u; k < c; k++) {
        s += lx[base + k];
    }
    let mean = s / f32(c);
    var ss = 0.0;
    for (var k = 0u; k < c; k++) {
        let d = lx[base + k] - mean;
        ss += d * d;
    }
    let inv_std = 1.0 / sqrt(ss / f32(c) + params.eps);
    for (var k = 0u; k < c; k++) {
        ly[base + k] = (lx[base + k] - mean) * inv_std * lweight[k] + lbias[k];
    }
    lstats[row] = mean;
    lstats[params.rows + row] = inv_std;
}

// ---- ln_dx -------------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> ldx_x: array<f32>;
@group(0) @binding(2) var<storage, read> ldx_dy: array<f32>;
@group(0) @binding(3) var<storage, read> ldx_weight: array<f32>;
@group(0) @binding(4) var<storage, read> ldx_stats: array<f32>;
@group(0) @binding(5) var<storage, read_write> ldx_out: array<f32>;

// One invocation: one row of dx = inv_std (g - mean(g) - xhat mean(g xhat)), g = dy weight.
@compute @workgroup_size(WG)
fn ln_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = linear_id(gid, nwg);
    if row >= params.rows {
        return;
    }
    let c = params.cols;
    let base = row * c;
    let mean = ldx_stats[row];
    let inv_std = ldx_stats[params.rows + row];
    var sg = 0.0;
    var sgx = 0.0;
    for (var k = 0u; k < c; k++) {
        let g = ldx_dy[base + k] * ldx_weight[k];
        sg += g;
        sgx += g * (ldx_x[base + k] - mean) * inv_std;
    }
    let mg = sg / f32(c);
    let mgx = sgx / f32(c);
    for (var k = 0u; k < c; k++) {
        let xhat = (ldx_x[base + k] - mean) * inv_std;
        ldx_out[base + k] = inv_std * (ldx_dy[base + k] * ldx_weight[k] - mg - xhat * mgx);
    }
}
