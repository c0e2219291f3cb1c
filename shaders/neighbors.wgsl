// Radius neighbours between stacked clouds: for each query point, the support points of the
// same cloud with |s - q| < r (strict), sorted nearest first (ties by index), truncated to
// `limit`, padded with the shadow index (= number of support points).
//
// The supports are first binned into cells of side r with voxel.wgsl's kernels and sorted by
// (cloud, cell key); `cells_*` are the resulting runs. One invocation per query visits the 27
// cells around it, finding each row of three by one binary search, so the work is O(neighbours), not O(N).

const WG: u32 = 64u;
const SHADOW_DIST: f32 = 3.0e38;
// Rows up to this width are kept in private memory while searching, written out once.
const PRIVATE_ROW: u32 = 64u;

struct Params {
    q_cap: u32,
    // Row width of the output matrix (0: count only).
    limit: u32,
    radius2: f32,
    inv_r: f32,
    // This dispatch handles queries [q_base, q_base + q_len); out_index and out_dist are bound
    // from row q_base on, so matrices larger than one binding are written in chunks.
    q_base: u32,
    q_len: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q_count: array<u32>;
@group(0) @binding(2) var<storage, read> q_points: array<f32>;
@group(0) @binding(3) var<storage, read> q_cloud: array<u32>;
@group(0) @binding(4) var<storage, read> s_count: array<u32>;
@group(0) @binding(5) var<storage, read> s_points: array<f32>;
// The supports' cell grid per cloud (voxel.wgsl grid_setup layout, 8 words per cloud).
@group(0) @binding(6) var<storage, read> s_grid: array<u32>;
// Support indices sorted by (cloud, cell); runs of equal cells: start, key lo, key hi; count.
@group(0) @binding(7) var<storage, read> s_order: array<u32>;
@group(0) @binding(8) var<storage, read> cells_start: array<u32>;
@group(0) @binding(9) var<storage, read> cells_lo: array<u32>;
// Support coordinates in sorted (cell) order, so candidates need no index load.
@group(0) @binding(10) var<storage, read> s_sorted: array<f32>;
// Per cloud: its first run, one past its last, and one past its last sorted point (runs are
// grouped by cloud).
@group(0) @binding(11) var<storage, read> cloud_runs: array<u32>;
@group(0) @binding(12) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(13) var<storage, read_write> out_dist: array<f32>;
// Per query: neighbours within r before truncation.
@group(0) @binding(14) var<storage, read_write> out_count: array<u32>;

// First run in [a, b) whose cell key is >= key (the runs of one cloud, sorted by key).
fn lower_bound(a0: u32, b0: u32, key: u32) -> u32 {
    var a = a0;
    var b = b0;
    for (var step = 0u; step < 33u && a < b; step++) {
        let m = (a + b) / 2u;
        if cells_lo[m] < key {
            a = m + 1u;
        } else {
            b = m;
        }
    }
    return a;
}

// One invocation per query point.
@compute @workgroup_size(WG)
fn radius_query(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let local = gid.x + gid.y * nwg.x * WG;
    let i = p.q_base + local;
    if local >= p.q_len || i >= min(q_count[0], p.q_cap) {
        return;
    }
    let shadow = s_count[0];
    let base = local * p.limit;
    let private_row = p.limit <= PRIVATE_ROW;
    var row_d: array<f32, PRIVATE_ROW>;
    var row_i: array<u32, PRIVATE_ROW>;
    if !private_row {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = shadow;
            out_dist[base + j] = SHADOW_DIST;
        }
    }
    let c = q_cloud[i];
    let g = 8u * c;
    let q = vec3<f32>(q_points[3u * i], q_points[3u * i + 1u], q_points[3u * i + 2u]);
    let nx = i32(s_grid[g + 3u]);
    let ny = i32(s_grid[g + 4u]);
    let nz = i32(s_grid[g + 5u]);
    let origin = vec3<f32>(bitcast<f32>(s_grid[g]), bitcast<f32>(s_grid[g + 1u]), bitcast<f32>(s_grid[g + 2u]));
    let cell = vec3<i32>(floor((q - origin) * p.inv_r));
    var found = 0u;
    var kept = 0u;
    let run_a = cloud_runs[3u * c];
    let run_b = cloud_runs[3u * c + 1u];
    let points_end = cloud_runs[3u * c + 2u];
    // An empty support cloud has a zero grid: nothing to visit.
    if nx > 0 {
        for (var dz = -1; dz <= 1; dz++) {
            for (var dy = -1; dy <= 1; dy++) {
                let vy = cell.y + dy;
                let vz = cell.z + dz;
                if vy < 0 || vz < 0 || vy >= ny || vz >= nz {
                    continue;
                }
                // The three cells x-1..x+1 of this row have consecutive keys: one binary search
                // finds the first, the runs that follow are the others.
                let x0 = max(cell.x - 1, 0);
                let x1 = min(cell.x + 1, nx - 1);
                if x0 > x1 {
                    continue;
                }
                let row = u32(nx) * (u32(vy) + u32(ny) * u32(vz));
                let first = row + u32(x0);
                let last = row + u32(x1);
                var run = lower_bound(run_a, run_b, first);
                for (var step = 0u; step < 3u && run < run_b; step++) {
                    if cells_lo[run] > last {
                        break;
                    }
                    let start = cells_start[run];
                    let end = select(points_end, cells_start[run + 1u], run + 1u < run_b);
                    run += 1u;
                    for (var t = start; t < end; t++) {
                        let d = vec3<f32>(s_sorted[3u * t], s_sorted[3u * t + 1u], s_sorted[3u * t + 2u]) - q;
                        let d2 = d.x * d.x + d.y * d.y + d.z * d.z;
                        if d2 >= p.radius2 {
                            continue;
                        }
                        let s = s_order[t];
                        found += 1u;
                        if p.limit == 0u {
                            continue;
                        }
                        // Insert (d2, s) into the row kept sorted by (distance, index).
                        if private_row {
                            if kept == p.limit {
                                let wd = row_d[kept - 1u];
                                if d2 > wd || (d2 == wd && s > row_i[kept - 1u]) {
                                    continue;
                                }
                            }
                            var pos = min(kept, p.limit - 1u);
                            for (var k = 0u; k < PRIVATE_ROW && pos > 0u; k++) {
                                let pd = row_d[pos - 1u];
                                let pi = row_i[pos - 1u];
                                if pd < d2 || (pd == d2 && pi < s) {
                                    break;
                                }
                                row_d[pos] = pd;
                                row_i[pos] = pi;
                                pos -= 1u;
                            }
                            row_d[pos] = d2;
                            row_i[pos] = s;
                            kept = min(kept + 1u, p.limit);
                            continue;
                        }
                        if kept == p.limit {
                            let wd = out_dist[base + kept - 1u];
                            let wi = out_index[base + kept - 1u];
                            if d2 > wd || (d2 == wd && s > wi) {
                                continue;
                            }
                        }
                        var pos = min(kept, p.limit - 1u);
                        for (var k = 0u; k < p.limit && pos > 0u; k++) {
                            let pd = out_dist[base + pos - 1u];
                            let pi = out_index[base + pos - 1u];
                            if pd < d2 || (pd == d2 && pi < s) {
                                break;
                            }
                            out_dist[base + pos] = pd;
                            out_index[base + pos] = pi;
                            pos -= 1u;
                        }
                        out_dist[base + pos] = d2;
                        out_index[base + pos] = s;
                        kept = min(kept + 1u, p.limit);
                    }
                }
            }
        }
    }
    if private_row {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = select(shadow, row_i[min(j, PRIVATE_ROW - 1u)], j < kept);
        }
    }
    out_count[i] = found;
}

// Inverted neighbour lists, for deterministic scatter-style backward passes: the flat positions
// q * stride + j of a neighbour matrix, grouped by the support they name.

struct InvertParams {
    // Entries in the matrix (rows * stride) and the number of supports (the shadow index).
    n: u32,
    supports: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> ip: InvertParams;
@group(0) @binding(1) var<storage, read> inv_index: array<u32>;
@group(0) @binding(2) var<storage, read_write> inv_lo: array<u32>;
@group(0) @binding(3) var<storage, read_write> inv_hi: array<u32>;
@group(0) @binding(4) var<storage, read_write> inv_val: array<u32>;

// One invocation per matrix entry: sort key = its support (shadows clamp to `supports`, so they
// sort last), value = its flat position.
@compute @workgroup_size(WG)
fn invert_keys(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= ip.n {
        return;
    }
    inv_lo[i] = min(inv_index[i], ip.supports);
    inv_hi[i] = 0u;
    inv_val[i] = i;
}

@group(0) @binding(0) var<uniform> sp2: InvertParams;
@group(0) @binding(1) var<storage, read> st_keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> st_start: array<u32>;

// One invocation per boundary i in [0, n]: every support s with key[i-1] < s <= key[i] starts
// at i (key[-1] = -1, key[n] = supports), so each of start[0..=supports] is written once.
@compute @workgroup_size(WG)
fn invert_starts(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i > sp2.n {
        return;
    }
    var first = 0u;
    if i > 0u {
        first = st_keys[i - 1u] + 1u;
    }
    var last = sp2.supports;
    if i < sp2.n {
        last = st_keys[i];
    }
    for (var s = first; s <= last && s <= sp2.supports; s++) {
        st_start[s] = i;
    }
}

struct PrepParams {
    n: u32,
    clouds: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> pp: PrepParams;
@group(0) @binding(1) var<storage, read> pr_count: array<u32>;
@group(0) @binding(2) var<storage, read> pr_order: array<u32>;
@group(0) @binding(3) var<storage, read> pr_points: array<f32>;
@group(0) @binding(4) var<storage, read_write> pr_sorted: array<f32>;

// One invocation per sorted support: its coordinates copied into cell order.
@compute @workgroup_size(WG)
fn sort_points(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * WG;
    if t >= min(pr_count[0], pp.n) {
        return;
    }
    let s = pr_order[t];
    pr_sorted[3u * t] = pr_points[3u * s];
    pr_sorted[3u * t + 1u] = pr_points[3u * s + 1u];
    pr_sorted[3u * t + 2u] = pr_points[3u * s + 2u];
}

@group(0) @binding(0) var<uniform> cp: PrepParams;
@group(0) @binding(1) var<storage, read> cr_runs: array<u32>;
@group(0) @binding(2) var<storage, read> cr_cloud: array<u32>;
@group(0) @binding(3) var<storage, read> cr_start: array<u32>;
@group(0) @binding(4) var<storage, read> cr_count: array<u32>;
// Must start zeroed: a cloud with no run keeps the empty range [0, 0).
@group(0) @binding(5) var<storage, read_write> cr_out: array<u32>;

// One invocation per run: the first and last run of each cloud record its ranges.
@compute @workgroup_size(WG)
fn cloud_run_ranges(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = gid.x + gid.y * nwg.x * WG;
    let runs = cr_runs[0];
    if v >= runs || v >= cp.n {
        return;
    }
    let c = cr_cloud[v];
    if v == 0u || cr_cloud[v - 1u] != c {
        cr_out[3u * c] = v;
    }
    if v + 1u == runs || cr_cloud[v + 1u] != c {
        cr_out[3u * c + 1u] = v + 1u;
        cr_out[3u * c + 2u] = select(cr_count[0], cr_start[v + 1u], v + 1u < runs);
    }
}
