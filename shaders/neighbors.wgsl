// Radius neighbours between stacked clouds: for each query point, the support points of the
// same cloud with |s - q| < r (strict), sorted nearest first (ties by index), truncated to
// `limit`, padded with the shadow index (= number of support points).
//
// The supports are first binned into cells of side r with voxel.wgsl's kernels and sorted by
// (cloud, cell key); `cells_*` are the resulting runs. One invocation per query visits the 27
// cells around it, finding each row of three by one binary search, so the work is O(neighbours), not O(N).

const WG: u32 = 64u;
const SHADOW_DIST: f32 = 3.0e38;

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
@group(0) @binding(10) var<storage, read> cells_hi: array<u32>;
@group(0) @binding(11) var<storage, read> cells_count: array<u32>;
@group(0) @binding(12) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(13) var<storage, read_write> out_dist: array<f32>;
// Per query: neighbours within r before truncation.
@group(0) @binding(14) var<storage, read_write> out_count: array<u32>;

// First run whose key is >= (hi, lo); runs are sorted by (hi, lo).
fn lower_bound(hi: u32, lo: u32) -> u32 {
    var a = 0u;
    var b = cells_count[0];
    for (var step = 0u; step < 33u && a < b; step++) {
        let m = (a + b) / 2u;
        let mh = cells_hi[m];
        if mh < hi || (mh == hi && cells_lo[m] < lo) {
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
    for (var j = 0u; j < p.limit; j++) {
        out_index[base + j] = shadow;
        out_dist[base + j] = SHADOW_DIST;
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
                let runs = cells_count[0];
                var run = lower_bound(c, first);
                for (var step = 0u; step < 3u && run < runs; step++) {
                    if cells_hi[run] != c || cells_lo[run] > last {
                        break;
                    }
                    let start = cells_start[run];
                    let end = select(s_count[0], cells_start[run + 1u], run + 1u < runs);
                    run += 1u;
                    for (var t = start; t < end; t++) {
                        let s = s_order[t];
                        let d = vec3<f32>(s_points[3u * s], s_points[3u * s + 1u], s_points[3u * s + 2u]) - q;
                        let d2 = d.x * d.x + d.y * d.y + d.z * d.z;
                        if d2 >= p.radius2 {
                            continue;
                        }
                        found += 1u;
                        if p.limit == 0u {
                            continue;
                        }
                        // Insert (d2, s) into the row kept sorted by (distance, index).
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
