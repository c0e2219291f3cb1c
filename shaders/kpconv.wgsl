// KPConv (KEYS.md 3.2, 5.3-5.5): the gather-and-weight halves of the forward and backward passes,
// the deformed kernel points, and the deformation regularisers. The products with W are matrix
// products on the host side (ops::matmul), so this file only holds the parts that gather.
//
// Conventions (as src/cpu/kpconv.rs): points are flat f32 x y z; features are row-major [N, C];
// the neighbour matrix is [nq, stride] u32 and entries >= ns are the shadow (no neighbour, at
// SHADOW on every axis, zero features); K = 15 kernel points, shared [K, 3] or per query
// [nq, K, 3]; influence h = max(0, 1 - |s - q - kp| / sigma); weighted features
// F[q, k, c] = sum_j h(q, j, k) x[n(q, j), c] ([nq, K, cin], the left operand of y = F W).
//
// On llvmpipe every storage load costs one lane and one component, so each invocation keeps one
// query's kernel points and a block of channels in registers and pays the neighbour's geometry
// once for the whole block (SPEC.md section 9). No workgroup memory, no barriers, no atomics.
// Invocations of one query are adjacent, so a subgroup's lanes share a neighbour row and the
// shadow and out-of-reach skips are uniform. Grids past 65,535 workgroups arrive 2-D.

struct Params {
    nq: u32,
    ns: u32,
    stride: u32,
    cin: u32,
    // 1: kernel points are per query [nq, K, 3]; 0: shared [K, 3]
    per_query: u32,
    // channel blocks per row (ceil(cin / block width))
    blocks: u32,
    // 1: add to the output instead of overwriting it (the old value is not read otherwise)
    accumulate: u32,
    // bit 0: write G (features backward); bit 1: write kernel point gradients
    outputs: u32,
    sigma: f32,
    // a factor applied to a gradient (regularisers: upstream gradient and the mean's divisor)
    scale: f32,
    rho: f32,
    // 1.0, unknown to the compiler: see dist2
    one: f32,
    // backward channel chunk: channels c_base .. c_base + c_span, the width of a G row
    c_base: u32,
    c_span: u32,
    // channel blocks of the whole row (the kernel point partials' layout)
    all_blocks: u32,
    _pad1: u32,
}

const WG: u32 = 64u;
const K: u32 = 15u;
// Channels per invocation of kp_features (two vec4 accumulators per kernel point).
const CB: u32 = 8u;
// Channels per invocation of kp_backward_rows and kp_dx_gather.
const CBB: u32 = 4u;
const SHADOW: f32 = 1e6;
const BIG: f32 = 3.0e38;

@group(0) @binding(0) var<uniform> p: Params;

// |d|^2 as the CPU reference sums it, (x^2 + y^2) + z^2 with every step rounded. A GPU compiler
// may fuse a product into the addition that consumes it (naga marks no arithmetic
// NoContraction; llvmpipe never fuses, so lavapipe cannot show it), and dot() may be fused
// anyway; then a nearest kernel point could differ from the reference's on a near-tie. Here the
// products feeding the sums are the squares times p.one (1.0, a uniform): fused, x * 1 + y
// rounds exactly as x + y.
fn dist2(d: vec3<f32>) -> f32 {
    let s = (d * d) * p.one;
    return s.x + s.y + s.z;
}
@group(0) @binding(1) var<storage, read> queries: array<f32>;
@group(0) @binding(2) var<storage, read> supports: array<f32>;
@group(0) @binding(3) var<storage, read> neighbors: array<u32>;
@group(0) @binding(4) var<storage, read> kernel: array<f32>;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn query_point(q: u32) -> vec3<f32> {
    return vec3<f32>(queries[3u * q], queries[3u * q + 1u], queries[3u * q + 2u]);
}

fn support_point(s: u32) -> vec3<f32> {
    return vec3<f32>(supports[3u * s], supports[3u * s + 1u], supports[3u * s + 2u]);
}

// Relative position of slot j of query q, the shadow at SHADOW on every axis (min_d2's rule).
fn relative_with_shadow(q: u32, qp: vec3<f32>, j: u32) -> vec3<f32> {
    let s = neighbors[q * p.stride + j];
    if s >= p.ns {
        return vec3<f32>(SHADOW) - qp;
    }
    return support_point(s) - qp;
}

fn kernel_points(q: u32) -> array<vec3<f32>, K> {
    let base = select(0u, q * K * 3u, p.per_query == 1u);
    var kp: array<vec3<f32>, K>;
    for (var k = 0u; k < K; k++) {
        let i = base + 3u * k;
        kp[k] = vec3<f32>(kernel[i], kernel[i + 1u], kernel[i + 2u]);
    }
    return kp;
}

// ---- forward: weighted features -------------------------------------------------------------

@group(0) @binding(5) var<storage, read> x: array<f32>;
@group(0) @binding(6) var<storage, read_write> f_out: array<f32>;

// Four channels of support row s from channel c; indices past the row are clamped (those lanes
// are never written or are multiplied by zero).
fn x4(s: u32, c: u32) -> vec4<f32> {
    let base = s * p.cin;
    let last = p.cin - 1u;
    return vec4<f32>(
        x[base + min(c, last)],
        x[base + min(c + 1u, last)],
        x[base + min(c + 2u, last)],
        x[base + min(c + 3u, last)],
    );
}

// One invocation: F[q, 0..K, c0..c0+CB] for one query q and one block of CB channels.
@compute @workgroup_size(WG)
fn kp_features(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * p.blocks {
        return;
    }
    let q = id / p.blocks;
    let c0 = (id % p.blocks) * CB;
    let kp = kernel_points(q);
    let qp = query_point(q);
    let inv_sigma = 1.0 / p.sigma;
    var lo: array<vec4<f32>, K>;
    var hi: array<vec4<f32>, K>;
    for (var j = 0u; j < p.stride; j++) {
        let s = neighbors[q * p.stride + j];
        if s >= p.ns {
            continue;
        }
        let d = support_point(s) - qp;
        var h: array<f32, K>;
        var reach = 0.0;
        for (var k = 0u; k < K; k++) {
            h[k] = max(0.0, 1.0 - length(d - kp[k]) * inv_sigma);
            reach += h[k];
        }
        // Most neighbours of a wide (deformable) row lie beyond every kernel point's extent.
        if reach == 0.0 {
            continue;
        }
        let xa = x4(s, c0);
        let xb = x4(s, c0 + 4u);
        for (var k = 0u; k < K; k++) {
            lo[k] += h[k] * xa;
            hi[k] += h[k] * xb;
        }
    }
    for (var k = 0u; k < K; k++) {
        let row = (q * K + k) * p.cin;
        for (var i = 0u; i < 4u; i++) {
            if c0 + i < p.cin {
                f_out[row + c0 + i] = lo[k][i];
            }
            if c0 + 4u + i < p.cin {
                f_out[row + c0 + 4u + i] = hi[k][i];
            }
        }
    }
}

// ---- backward: per-slot feature gradients and kernel point gradients ------------------------

@group(0) @binding(6) var<storage, read> df: array<f32>;
@group(0) @binding(7) var<storage, read_write> g_out: array<f32>;
@group(0) @binding(8) var<storage, read_write> dkp_partial: array<f32>;

// One invocation: for one query q and channels c0..c0+CBB, with dF[q, k, c] held in registers,
// every slot j gets G[q, j, c] = sum_k h(q, j, k) dF[q, k, c] (gathered per support afterwards by
// kp_dx_gather; G must arrive zero-filled, slots out of every kernel point's reach are skipped), and for per-query kernel points the partial over these channels of
// dL/dkp[q, k] = sum_j (sum_c dF[q, k, c] x[n(q, j), c]) (d - kp) / (|d - kp| sigma) where h > 0.
@compute @workgroup_size(WG)
fn kp_backward_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * p.blocks {
        return;
    }
    let q = id / p.blocks;
    let block = id % p.blocks;
    let c0 = p.c_base + block * CBB;
    let c_end = min(p.cin, p.c_base + p.c_span);
    let kp = kernel_points(q);
    let qp = query_point(q);
    let inv_sigma = 1.0 / p.sigma;
    let want_g = (p.outputs & 1u) != 0u;
    let want_kp = (p.outputs & 2u) != 0u;
    var g: array<vec4<f32>, K>;
    for (var k = 0u; k < K; k++) {
        let row = (q * K + k) * p.cin;
        for (var i = 0u; i < 4u; i++) {
            // Channels past the chunk stay 0 so they add nothing to the kernel point dot products.
            if c0 + i < c_end {
                g[k][i] = df[row + c0 + i];
            }
        }
    }
    var acc: array<vec3<f32>, K>;
    for (var j = 0u; j < p.stride; j++) {
        let slot = q * p.stride + j;
        let s = neighbors[slot];
        if s >= p.ns {
            continue;
        }
        let d = support_point(s) - qp;
        var diff: array<vec3<f32>, K>;
        var r: array<f32, K>;
        var reach = 0.0;
        for (var k = 0u; k < K; k++) {
            diff[k] = d - kp[k];
            r[k] = length(diff[k]);
            reach += max(0.0, 1.0 - r[k] * inv_sigma);
        }
        // Beyond every kernel point (most slots of a wide deformable row): G stays 0, as the
        // host hands over a fresh zero-filled G, and there is no kernel point gradient. The
        // test is uniform across the lanes of one query.
        if reach == 0.0 {
            continue;
        }
        // Branch-free, so the loops unroll and the arrays stay in registers.
        if want_g {
            var gj = vec4<f32>(0.0);
            for (var k = 0u; k < K; k++) {
                gj += max(0.0, 1.0 - r[k] * inv_sigma) * g[k];
            }
            let base = slot * p.c_span + c0 - p.c_base;
            for (var i = 0u; i < 4u; i++) {
                if c0 + i < c_end {
                    g_out[base + i] = gj[i];
                }
            }
        }
        if want_kp {
            let xs = x4(s, c0);
            for (var k = 0u; k < K; k++) {
                let live = 1.0 - r[k] * inv_sigma > 0.0 && r[k] > 0.0;
                let coef = select(0.0, dot(g[k], xs) / (max(r[k], 1e-30) * p.sigma), live);
                acc[k] += coef * diff[k];
            }
        }
    }
    if want_kp {
        let base = (q * p.all_blocks + p.c_base / CBB + block) * K * 3u;
        for (var k = 0u; k < K; k++) {
            dkp_partial[base + 3u * k] = acc[k].x;
            dkp_partial[base + 3u * k + 1u] = acc[k].y;
            dkp_partial[base + 3u * k + 2u] = acc[k].z;
        }
    }
}

// ---- backward: gathers over the inverted neighbour list and block partials ------------------

@group(0) @binding(1) var<storage, read> inv_entries: array<u32>;
@group(0) @binding(2) var<storage, read> inv_start: array<u32>;
@group(0) @binding(3) var<storage, read> g_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;

// One invocation: dx[s, c0..c0+CBB] = sum over the slots (q, j) naming support s, in ascending
// slot order, of G[q, j, c] (G holds the chunk's channels c_base .. c_base + c_span).
// Deterministic: no atomics, a fixed order.
@compute @workgroup_size(WG)
fn kp_dx_gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.ns * p.blocks {
        return;
    }
    let s = id / p.blocks;
    let c0 = p.c_base + (id % p.blocks) * CBB;
    let c_end = min(p.cin, p.c_base + p.c_span);
    let first = c0 - p.c_base;
    let last = c_end - p.c_base - 1u;
    var acc = vec4<f32>(0.0);
    for (var e = inv_start[s]; e < inv_start[s + 1u]; e++) {
        let base = inv_entries[e] * p.c_span;
        acc += vec4<f32>(
            g_in[base + min(first, last)],
            g_in[base + min(first + 1u, last)],
            g_in[base + min(first + 2u, last)],
            g_in[base + min(first + 3u, last)],
        );
    }
    for (var i = 0u; i < 4u; i++) {
        let c = c0 + i;
        if c < c_end {
            let o = s * p.cin + c;
            dx[o] = select(acc[i], dx[o] + acc[i], p.accumulate == 1u);
        }
    }
}

@group(0) @binding(1) var<storage, read> partial: array<f32>;
@group(0) @binding(2) var<storage, read_write> dkernel: array<f32>;

// One invocation: dkernel[q, k, axis] = sum over the channel blocks, in order, of the partials of
// kp_backward_rows.
@compute @workgroup_size(WG)
fn kp_kernel_reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * K * 3u {
        return;
    }
    let q = id / (K * 3u);
    let rest = id % (K * 3u);
    var sum = 0.0;
    for (var b = 0u; b < p.all_blocks; b++) {
        sum += partial[(q * p.all_blocks + b) * K * 3u + rest];
    }
    dkernel[id] = select(sum, dkernel[id] + sum, p.accumulate == 1u);
}

// ---- deformable kernel points ----------------------------------------------------------------

@group(0) @binding(1) var<storage, read> offsets: array<f32>;
@group(0) @binding(2) var<storage, read> offset_bias: array<f32>;
@group(0) @binding(3) var<storage, read> rigid: array<f32>;
@group(0) @binding(4) var<storage, read_write> deformed: array<f32>;

// One invocation: one coordinate of kp~[q, k] = kernel_points[k] + sigma (offsets[q, 3k + axis]
// + offset_bias[3k + axis]); offsets [nq, 3K] share the flat layout of [nq, K, 3].
@compute @workgroup_size(WG)
fn kp_deform(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * K * 3u {
        return;
    }
    let i = id % (K * 3u);
    deformed[id] = rigid[i] + p.sigma * (offsets[id] + offset_bias[i]);
}

// ---- deformation regularisers (KEYS.md 5.5) --------------------------------------------------

@group(0) @binding(5) var<storage, read_write> min_d2_out: array<f32>;
@group(0) @binding(6) var<storage, read_write> argmin_out: array<u32>;

// One invocation: min over the whole row (shadows included) of |d_j - kp~[q, k]|^2, and the first
// slot attaining it.
@compute @workgroup_size(WG)
fn kp_min_d2(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * K {
        return;
    }
    let q = id / K;
    let k = id % K;
    let kp = kernel_points(q)[k];
    let qp = query_point(q);
    var best = BIG;
    var arg = 0u;
    for (var j = 0u; j < p.stride; j++) {
        let diff = relative_with_shadow(q, qp, j) - kp;
        let v = dist2(diff);
        if v < best {
            best = v;
            arg = j;
        }
    }
    min_d2_out[id] = best;
    argmin_out[id] = arg;
}

@group(0) @binding(5) var<storage, read> argmin_in: array<u32>;
@group(0) @binding(6) var<storage, read_write> dkernel_fit: array<f32>;

// One invocation: dkernel[q, k] (+)= scale * (kp~[q, k] - d_{j*}) with j* the nearest slot; the
// host folds 2 / (nq K sigma^2) and the upstream gradient into scale.
@compute @workgroup_size(WG)
fn kp_fitting_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * K {
        return;
    }
    let q = id / K;
    let kp = kernel_points(q)[id % K];
    let g = p.scale * (kp - relative_with_shadow(q, query_point(q), argmin_in[id]));
    for (var a = 0u; a < 3u; a++) {
        let o = 3u * id + a;
        dkernel_fit[o] = select(g[a], dkernel_fit[o] + g[a], p.accumulate == 1u);
    }
}

@group(0) @binding(1) var<storage, read> rep_kernel: array<f32>;
@group(0) @binding(2) var<storage, read_write> rep_rows: array<f32>;
@group(0) @binding(3) var<storage, read_write> dkernel_rep: array<f32>;

fn rep_point(q: u32, k: u32) -> vec3<f32> {
    let i = 3u * (q * K + k);
    return vec3<f32>(rep_kernel[i], rep_kernel[i + 1u], rep_kernel[i + 2u]) / p.sigma;
}

// One invocation: for point k of query q, u = kp~ / sigma, the row term
// sum_{j != k} min(|u_k - u_j| - rho, 0)^2 and, with the partners detached, dkernel[q, k] (+)=
// scale * sum_{j != k} min(r - rho, 0) (u_k - u_j) / r (the host folds 2 / (K nq sigma) and the
// upstream gradient into scale).
@compute @workgroup_size(WG)
fn kp_repulsion(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if id >= p.nq * K {
        return;
    }
    let q = id / K;
    let k = id % K;
    let u = rep_point(q, k);
    var loss = 0.0;
    var grad = vec3<f32>(0.0);
    for (var j = 0u; j < K; j++) {
        if j == k {
            continue;
        }
        let du = u - rep_point(q, j);
        let r = length(du);
        if r < p.rho {
            loss += (r - p.rho) * (r - p.rho);
            if r > 0.0 {
                grad += ((r - p.rho) / r) * du;
            }
        }
    }
    rep_rows[id] = loss;
    if (p.outputs & 2u) != 0u {
        let g = p.scale * grad;
        for (var a = 0u; a < 3u; a++) {
            let o = 3u * id + a;
            dkernel_rep[o] = select(g[a], dkernel_rep[o] + g[a], p.accumulate == 1u);
        }
    }
}
