// Grid subsampling (KPConv semantics) of stacked clouds, and the per-cloud grids that the
// radius search bins its support points into.
//
// Order of work for one subsampling: cloud_bounds -> grid_setup -> cell_keys -> radix sort of
// (cloud, voxel key) with the point index as value (scan.wgsl) -> run_heads -> scan ->
// run_starts -> voxel_reduce -> scan of the per-cloud lengths. Because the sort is stable,
// the points of a voxel are visited in ascending index order, so every sum has one defined
// order and results are bit-for-bit reproducible.
//
// Points are flat xyz triples (array<f32>, 3 per point). Counts that are only known on the
// device (points of a level) are read from a one-element `count` buffer; dispatches cover the
// counted rows (Recorder::dispatch_counted) or the capacity, and every kernel guards both.

const WG: u32 = 64u;
const CHUNK: u32 = 64u;
const EMPTY: u32 = 0xffffffffu;

struct Params {
    cap: u32,
    clouds: u32,
    // Grid side and its reciprocal (computed on the host, so CPU and GPU multiply by the same
    // f32 value).
    dl: f32,
    inv_dl: f32,
    has_color: u32,
    has_label: u32,
    // Most cells a cloud's grid may have: the host's bound, which sort key widths and output
    // buffers were sized for (0xffffffff: none).
    cell_limit: u32,
    // Rows of voxel_reduce's outputs (at most cap): a grid past its bound, which check_grids
    // rejects afterwards, has more voxels than that, and none is written past them.
    out_cap: u32,
}

// Floats mapped to u32 so that unsigned order is float order (for atomicMin/Max).
fn ordered(f: f32) -> u32 {
    let u = bitcast<u32>(f);
    return select(u | 0x80000000u, ~u, (u & 0x80000000u) != 0u);
}

fn unordered(u: u32) -> f32 {
    return bitcast<f32>(select(~u, u & 0x7fffffffu, (u & 0x80000000u) != 0u));
}

@group(0) @binding(0) var<uniform> bp: Params;
@group(0) @binding(1) var<storage, read> b_count: array<u32>;
@group(0) @binding(2) var<storage, read> b_points: array<f32>;
@group(0) @binding(3) var<storage, read> b_cloud: array<u32>;
// Per cloud: 3 ordered minima then 3 ordered maxima; must start at (EMPTY x3, 0 x3).
@group(0) @binding(4) var<storage, read_write> b_bounds: array<atomic<u32>>;

fn flush_bounds(c: u32, lo: vec3<f32>, hi: vec3<f32>) {
    for (var a = 0u; a < 3u; a++) {
        atomicMin(&b_bounds[6u * c + a], ordered(lo[a]));
        atomicMax(&b_bounds[6u * c + 3u + a], ordered(hi[a]));
    }
}

// One invocation: the bounding boxes of CHUNK consecutive points, merged per cloud into
// b_bounds with integer atomics (exact, order-free).
@compute @workgroup_size(WG)
fn cloud_bounds(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * WG;
    let n = min(b_count[0], bp.cap);
    let start = t * CHUNK;
    if start >= n {
        return;
    }
    let end = min(start + CHUNK, n);
    var c = b_cloud[start];
    var lo = vec3<f32>(b_points[3u * start], b_points[3u * start + 1u], b_points[3u * start + 2u]);
    var hi = lo;
    for (var i = start + 1u; i < end; i++) {
        let p = vec3<f32>(b_points[3u * i], b_points[3u * i + 1u], b_points[3u * i + 2u]);
        let ci = b_cloud[i];
        if ci != c {
            flush_bounds(c, lo, hi);
            c = ci;
            lo = p;
            hi = p;
        } else {
            lo = min(lo, p);
            hi = max(hi, p);
        }
    }
    flush_bounds(c, lo, hi);
}

@group(0) @binding(0) var<uniform> gp: Params;
@group(0) @binding(1) var<storage, read> g_bounds: array<u32>;
// Per cloud: origin xyz (f32 bits), extents nx ny nz, and a flag: 1 when the grid has more
// than 2^32 - 1 cells, 2 when it has more than the host's bound (both make check_grids fail).
@group(0) @binding(2) var<storage, read_write> g_grid: array<u32>;

// One invocation per cloud: grid origin floor(min / dl) * dl and extents.
@compute @workgroup_size(WG)
fn grid_setup(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if c >= gp.clouds {
        return;
    }
    let base = 8u * c;
    if g_bounds[6u * c] == EMPTY {
        for (var k = 0u; k < 8u; k++) {
            g_grid[base + k] = 0u;
        }
        return;
    }
    var cells = 1.0;
    for (var a = 0u; a < 3u; a++) {
        let lo = unordered(g_bounds[6u * c + a]);
        let hi = unordered(g_bounds[6u * c + 3u + a]);
        let origin = floor(lo * gp.inv_dl) * gp.dl;
        let extent = u32(max(floor((hi - origin) * gp.inv_dl), 0.0)) + 1u;
        g_grid[base + a] = bitcast<u32>(origin);
        g_grid[base + 3u + a] = extent;
        cells *= f32(extent);
    }
    var flag = select(0u, 1u, cells >= 4294967040.0);
    // Below 4e9 (f32) the exact u32 product cannot wrap.
    let bounded = gp.cell_limit != EMPTY;
    if flag == 0u && bounded && (cells > 4.0e9 || g_grid[base + 3u] * g_grid[base + 4u] * g_grid[base + 5u] > gp.cell_limit) {
        flag = 2u;
    }
    g_grid[base + 6u] = flag;
    g_grid[base + 7u] = 0u;
}

@group(0) @binding(0) var<uniform> kp: Params;
@group(0) @binding(1) var<storage, read> k_count: array<u32>;
@group(0) @binding(2) var<storage, read> k_points: array<f32>;
@group(0) @binding(3) var<storage, read> k_cloud: array<u32>;
@group(0) @binding(4) var<storage, read> k_grid: array<u32>;
@group(0) @binding(5) var<storage, read_write> k_lo: array<u32>;
@group(0) @binding(6) var<storage, read_write> k_hi: array<u32>;
@group(0) @binding(7) var<storage, read_write> k_val: array<u32>;

// One invocation per point: its sort key (cloud, ix + nx*iy + nx*ny*iz) and its index.
@compute @workgroup_size(WG)
fn cell_keys(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= min(k_count[0], kp.cap) {
        return;
    }
    let c = k_cloud[i];
    let p = vec3<f32>(k_points[3u * i], k_points[3u * i + 1u], k_points[3u * i + 2u]);
    let g = 8u * c;
    var v: vec3<u32>;
    for (var a = 0u; a < 3u; a++) {
        let origin = bitcast<f32>(k_grid[g + a]);
        let n = k_grid[g + 3u + a];
        // Clamped: f32 rounding of the origin can put the minimum a hair below it.
        v[a] = min(u32(max(floor((p[a] - origin) * kp.inv_dl), 0.0)), n - 1u);
    }
    let nx = k_grid[g + 3u];
    let ny = k_grid[g + 4u];
    k_lo[i] = v.x + nx * (v.y + ny * v.z);
    k_hi[i] = c;
    k_val[i] = i;
}

@group(0) @binding(0) var<uniform> hp: Params;
@group(0) @binding(1) var<storage, read> h_count: array<u32>;
@group(0) @binding(2) var<storage, read> h_lo: array<u32>;
@group(0) @binding(3) var<storage, read> h_hi: array<u32>;
@group(0) @binding(4) var<storage, read_write> h_flag: array<u32>;

// One invocation per sorted element (over the whole capacity): 1 where a run of equal keys
// starts, else 0 (0 past the count too, so the following scan counts runs).
@compute @workgroup_size(WG)
fn run_heads(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= hp.cap {
        return;
    }
    let n = h_count[0];
    var head = 0u;
    if i < n {
        head = select(0u, 1u, i == 0u || h_lo[i] != h_lo[i - 1u] || h_hi[i] != h_hi[i - 1u]);
    }
    h_flag[i] = head;
}

@group(0) @binding(0) var<uniform> rp: Params;
@group(0) @binding(1) var<storage, read> r_count: array<u32>;
// Exclusive scan of the head flags and its total (the number of runs).
@group(0) @binding(2) var<storage, read> r_scan: array<u32>;
@group(0) @binding(3) var<storage, read> r_total: array<u32>;
@group(0) @binding(4) var<storage, read> r_lo: array<u32>;
@group(0) @binding(5) var<storage, read> r_hi: array<u32>;
// Per run: first sorted position, and its key.
@group(0) @binding(6) var<storage, read_write> r_start: array<u32>;
@group(0) @binding(7) var<storage, read_write> r_key_lo: array<u32>;
@group(0) @binding(8) var<storage, read_write> r_key_hi: array<u32>;

// One invocation per sorted element: a run head records where its run starts.
@compute @workgroup_size(WG)
fn run_starts(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let n = min(r_count[0], rp.cap);
    if i >= n {
        return;
    }
    let here = r_scan[i];
    let next = select(r_total[0], r_scan[i + 1u], i + 1u < n);
    if next != here {
        r_start[here] = i;
        r_key_lo[here] = r_lo[i];
        r_key_hi[here] = r_hi[i];
    }
}

@group(0) @binding(0) var<uniform> vp: Params;
@group(0) @binding(1) var<storage, read> v_count: array<u32>;
@group(0) @binding(2) var<storage, read> v_runs: array<u32>;
@group(0) @binding(3) var<storage, read> v_start: array<u32>;
@group(0) @binding(4) var<storage, read> v_order: array<u32>;
@group(0) @binding(5) var<storage, read> v_cloud_of_run: array<u32>;
@group(0) @binding(6) var<storage, read> v_points: array<f32>;
@group(0) @binding(7) var<storage, read> v_colors: array<f32>;
@group(0) @binding(8) var<storage, read> v_labels: array<i32>;
@group(0) @binding(9) var<storage, read_write> o_points: array<f32>;
@group(0) @binding(10) var<storage, read_write> o_colors: array<f32>;
@group(0) @binding(11) var<storage, read_write> o_labels: array<i32>;
@group(0) @binding(12) var<storage, read_write> o_cloud: array<u32>;
@group(0) @binding(13) var<storage, read_write> o_lengths: array<atomic<u32>>;

const CANDIDATES: u32 = 16u;

// Majority label of a voxel's points (ties to the smallest label): up to CANDIDATES distinct
// labels are counted in registers; a voxel with more falls back to exact pairwise counting.
fn majority(start: u32, end: u32) -> i32 {
    var labels: array<i32, CANDIDATES>;
    var counts: array<u32, CANDIDATES>;
    var used = 0u;
    var overflow = false;
    for (var j = start; j < end; j++) {
        let l = v_labels[v_order[j]];
        var found = false;
        for (var k = 0u; k < used; k++) {
            if labels[k] == l {
                counts[k] += 1u;
                found = true;
                break;
            }
        }
        if !found {
            if used < CANDIDATES {
                labels[used] = l;
                counts[used] = 1u;
                used += 1u;
            } else {
                overflow = true;
            }
        }
    }
    var best = labels[0];
    var best_n = counts[0];
    if !overflow {
        for (var k = 1u; k < used; k++) {
            if counts[k] > best_n || (counts[k] == best_n && labels[k] < best) {
                best = labels[k];
                best_n = counts[k];
            }
        }
        return best;
    }
    best_n = 0u;
    for (var j = start; j < end; j++) {
        let l = v_labels[v_order[j]];
        var n = 0u;
        for (var k = start; k < end; k++) {
            n += select(0u, 1u, v_labels[v_order[k]] == l);
        }
        if n > best_n || (n == best_n && l < best) {
            best = l;
            best_n = n;
        }
    }
    return best;
}

// One invocation per voxel: barycentre, mean colour, majority label of its points, visited
// in ascending index order; sums are offsets from the first point, which keeps f32 error at
// the scale of the voxel, not of the coordinates.
@compute @workgroup_size(WG)
fn voxel_reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = gid.x + gid.y * nwg.x * WG;
    let runs = v_runs[0];
    if v >= runs || v >= vp.cap || v >= vp.out_cap {
        return;
    }
    let start = v_start[v];
    let end = select(v_count[0], v_start[v + 1u], v + 1u < runs);
    let first = v_order[start];
    let p0 = vec3<f32>(v_points[3u * first], v_points[3u * first + 1u], v_points[3u * first + 2u]);
    var sum = vec3<f32>(0.0);
    var csum = vec3<f32>(0.0);
    for (var j = start; j < end; j++) {
        let i = v_order[j];
        sum += vec3<f32>(v_points[3u * i], v_points[3u * i + 1u], v_points[3u * i + 2u]) - p0;
        if vp.has_color != 0u {
            csum += vec3<f32>(v_colors[3u * i], v_colors[3u * i + 1u], v_colors[3u * i + 2u]);
        }
    }
    let k = f32(end - start);
    let bary = p0 + sum / k;
    o_points[3u * v] = bary.x;
    o_points[3u * v + 1u] = bary.y;
    o_points[3u * v + 2u] = bary.z;
    if vp.has_color != 0u {
        let c = csum / k;
        o_colors[3u * v] = c.x;
        o_colors[3u * v + 1u] = c.y;
        o_colors[3u * v + 2u] = c.z;
    }
    if vp.has_label != 0u {
        o_labels[v] = majority(start, end);
    }
    let cloud = v_cloud_of_run[v];
    o_cloud[v] = cloud;
    atomicAdd(&o_lengths[cloud], 1u);
}
