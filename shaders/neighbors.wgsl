// Radius neighbours, the portable kernel (after neighbors_common.wgsl): one invocation per
// query visits the 27 cells around it as 9 rows of three consecutive cells, each one
// contiguous range of sorted supports, found by two loads from a dense per-cloud cell table
// when the host bounded the grid (cell_table), else by one binary search over the runs; the
// work is O(neighbours), not O(N). nearest_query is the nearest-only search of upsampling,
// which skips the cells that cannot hold a nearer support. Also the helpers of the search (supports in cell order,
// the cell table, per-cloud run ranges) and the inversion of neighbour matrices.

// One query of the portable search: its index, its cloud, its point, its cloud's grid size,
// its position in cell units from the grid's origin and its cell, and its cloud's runs (first
// run, end run, end point).
struct Query {
    i: u32,
    c: u32,
    q: vec3<f32>,
    n: vec3<i32>,
    u: vec3<f32>,
    cell: vec3<i32>,
    runs: vec3<u32>,
}

fn query_of(i: u32) -> Query {
    var k: Query;
    k.i = i;
    k.c = q_cloud[i];
    let g = 8u * k.c;
    k.q = vec3<f32>(q_points[3u * i], q_points[3u * i + 1u], q_points[3u * i + 2u]);
    k.n = vec3<i32>(i32(s_grid[g + 3u]), i32(s_grid[g + 4u]), i32(s_grid[g + 5u]));
    let origin = vec3<f32>(bitcast<f32>(s_grid[g]), bitcast<f32>(s_grid[g + 1u]), bitcast<f32>(s_grid[g + 2u]));
    // The same expression as the binning's (voxel.wgsl), so the query's cell is the one its
    // own point would have.
    k.u = (k.q - origin) * p.inv_r;
    k.cell = vec3<i32>(floor(k.u));
    k.runs = vec3<u32>(cloud_runs[3u * k.c], cloud_runs[3u * k.c + 1u], cloud_runs[3u * k.c + 2u]);
    return k;
}

// The sorted supports of row (dy, dz) of the query's 3x3x3 block of cells: the three cells
// x-1..x+1 have consecutive keys, so they are one range (empty outside the grid).
fn block_row(k: Query, dy: i32, dz: i32) -> vec2<u32> {
    return row_cells(k, dy, dz, k.cell.x - 1, k.cell.x + 1);
}

// The sorted supports of the cells xa..xb (clamped to the grid) of row (dy, dz) of the
// query's block: one range (empty outside the grid).
fn row_cells(k: Query, dy: i32, dz: i32, xa: i32, xb: i32) -> vec2<u32> {
    let vy = k.cell.y + dy;
    let vz = k.cell.z + dz;
    let x0 = max(xa, 0);
    let x1 = min(xb, k.n.x - 1);
    if vy < 0 || vz < 0 || vy >= k.n.y || vz >= k.n.z || x0 > x1 {
        return vec2<u32>(0u, 0u);
    }
    let row = u32(k.n.x) * (u32(vy) + u32(k.n.y) * u32(vz));
    return row_range(k.c, row + u32(x0), row + u32(x1), k.runs.x, k.runs.y, k.runs.z);
}

// Rows of at most one (counts; the nearest support, for upsampling): registers only. The
// private row of the wider searches is not declared here, because zeroing it (3 KiB per
// invocation) costs llvmpipe about as much as this whole search's row work.
fn search_nearest(k: Query, base: u32, shadow: u32) {
    var found = 0u;
    var best_d = 0.0;
    var best_i = shadow;
    for (var dz = -1; dz <= 1 && k.n.x > 0; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            let range = block_row(k, dy, dz);
            for (var t = range.x; t < range.y; t++) {
                let cand = s_sorted[t];
                let d = bitcast<vec3<f32>>(cand.xyz) - k.q;
                let d2 = dist2(d);
                if d2 < p.radius2 {
                    if found == 0u || d2 < best_d || (d2 == best_d && cand.w < best_i) {
                        best_d = d2;
                        best_i = cand.w;
                    }
                    found += 1u;
                }
            }
        }
    }
    if p.limit == 1u {
        out_index[base] = best_i;
    }
    out_count[k.i] = found;
}

// Rows of two or more: the private row (see Row), or rows wider than PRIVATE_ROW sorted in
// place in out_dist/out_index.
fn search_rows(k: Query, base: u32, shadow: u32) {
    let bucketed = p.limit > SMALL_ROW && p.limit <= PRIVATE_ROW;
    let scale = f32(BUCKETS) / p.radius2;
    var st: Row;
    if p.limit > PRIVATE_ROW {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = shadow;
            out_dist[base + j] = SHADOW_DIST;
        }
    }
    // Visit 0 counts (and fills unbucketed rows); visit 1 (bucketed rows with more than
    // UNSORTED neighbours only) takes the same candidates again and places them.
    var visits = select(0u, 1u, k.n.x > 0);
    for (var visit = 0u; visit < visits; visit++) {
        for (var dz = -1; dz <= 1; dz++) {
            for (var dy = -1; dy <= 1; dy++) {
                let range = block_row(k, dy, dz);
                for (var t = range.x; t < range.y; t++) {
                    let cand = s_sorted[t];
                    let d = bitcast<vec3<f32>>(cand.xyz) - k.q;
                    let d2 = dist2(d);
                    if d2 < p.radius2 {
                        accept(&st, visit, base, scale, d2, cand.w);
                    }
                }
            }
        }
        if visit == 0u && bucketed && close_buckets(&st, scale) {
            visits = 2u;
        }
    }
    write_row(&st, k.i, base, shadow);
}

// The nearest support found so far: squared distance and index.
struct Best {
    d: f32,
    i: u32,
}

// The nearest of `b` and the sorted supports [range.x, range.y) (ties by index).
fn nearer(range: vec2<u32>, q: vec3<f32>, b: Best) -> Best {
    var best = b;
    for (var t = range.x; t < range.y; t++) {
        let cand = s_sorted[t];
        let d = bitcast<vec3<f32>>(cand.xyz) - q;
        let d2 = dist2(d);
        if d2 < best.d || (d2 == best.d && cand.w < best.i) {
            best = Best(d2, cand.w);
        }
    }
    return best;
}

// A cell is skipped only when its box is farther than the best distance by more than
// rounding: the query's position in the cell loses NEAR_SLACK cells (plus a share of its
// distance from the origin, in cells) towards each face, and squared distances compare with a
// relative margin. Exactness only needs the bound to be a lower bound; its slack costs
// nothing measurable.
const NEAR_SLACK: f32 = 1.0e-3;
const NEAR_REL: f32 = 1.0e-5;

// Squared gap from the query to the cells at offset o (-1, 0, 1) on one axis.
fn axis_gap2(lo2: f32, hi2: f32, o: i32) -> f32 {
    return select(select(0.0, hi2, o > 0), lo2, o < 0);
}

// Nearest-only search (upsampling): the nearest support with d2 < r^2 (ties by index) or the
// shadow, and a count of 1 or 0. Counting every support within r (search_nearest) walks all
// 27 cells; here the query's own row of three cells comes first (one range), and any other
// row, or outer x cell of it, whose box is farther than the best support so far is never
// walked: at levels 0-1 a cell is 2.5 coarse grid steps, so most queries walk one or two rows.
// (The own cell alone first, then its x neighbours when needed, was slower on llvmpipe: the
// eight lanes of a SIMD group pay for every range any of them walks; BENCHMARKS.md.) The
// radius may be below the grid's cell side (1 / inv_r): the 27 cells still hold every support
// within r.
fn search_nearest_only(k: Query, base: u32, shadow: u32) {
    var best = Best(p.radius2, 0u);
    if k.n.x > 0 {
        let side = 1.0 / p.inv_r;
        let f = k.u - floor(k.u);
        let far = max(abs(k.u.x), max(abs(k.u.y), abs(k.u.z)));
        let slack = NEAR_SLACK + NEAR_REL * far;
        let lo = max(f - slack, vec3<f32>(0.0)) * side;
        let hi = max(1.0 - f - slack, vec3<f32>(0.0)) * side;
        let lo2 = lo * lo;
        let hi2 = hi * hi;
        best = nearer(block_row(k, 0, 0), k.q, best);
        for (var dz = -1; dz <= 1; dz++) {
            for (var dy = -1; dy <= 1; dy++) {
                let gyz = axis_gap2(lo2.y, hi2.y, dy) + axis_gap2(lo2.z, hi2.z, dz);
                let reach = best.d * (1.0 + NEAR_REL);
                if (dy == 0 && dz == 0) || gyz > reach {
                    continue;
                }
                let xa = k.cell.x - select(0, 1, gyz + lo2.x <= reach);
                let xb = k.cell.x + select(0, 1, gyz + hi2.x <= reach);
                best = nearer(row_cells(k, dy, dz, xa, xb), k.q, best);
            }
        }
    }
    let found = best.d < p.radius2;
    out_index[base] = select(shadow, best.i, found);
    out_count[k.i] = select(0u, 1u, found);
}

// One invocation per query point: the nearest-only search (rows of one, counts 0 or 1).
@compute @workgroup_size(WG)
fn nearest_query(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let local = gid.x + gid.y * nwg.x * WG;
    let i = p.q_base + local;
    if local >= p.q_len || i >= min(q_count[0], p.q_cap) {
        return;
    }
    search_nearest_only(query_of(i), local, s_count[0]);
}

// One invocation per query point.
@compute @workgroup_size(WG)
fn radius_query(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let local = gid.x + gid.y * nwg.x * WG;
    let i = p.q_base + local;
    if local >= p.q_len || i >= min(q_count[0], p.q_cap) {
        return;
    }
    let k = query_of(i);
    if p.limit <= 1u {
        search_nearest(k, local * p.limit, s_count[0]);
    } else {
        search_rows(k, local * p.limit, s_count[0]);
    }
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

struct TableParams {
    cap: u32,
    // Cell keys per cloud (the table has stride + 1 entries per cloud).
    stride: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> tp: TableParams;
@group(0) @binding(1) var<storage, read> ct_runs: array<u32>;
@group(0) @binding(2) var<storage, read> ct_cloud: array<u32>;
@group(0) @binding(3) var<storage, read> ct_key: array<u32>;
@group(0) @binding(4) var<storage, read> ct_start: array<u32>;
@group(0) @binding(5) var<storage, read> ct_count: array<u32>;
@group(0) @binding(6) var<storage, read_write> ct_table: array<u32>;

// One invocation per run v: the keys k of its cloud with key[v-1] < k <= key[v] get v's first
// sorted position (the first support whose cell key is >= k); the cloud's last run also fills
// the keys past it, up to and including the stride, with the cloud's end. Every entry of a
// non-empty cloud is written exactly once; keys are below the stride unless the grid check
// fails (clamped, so a failing grid stays in bounds).
@compute @workgroup_size(WG)
fn cell_table(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = gid.x + gid.y * nwg.x * WG;
    let runs = ct_runs[0];
    if v >= runs || v >= tp.cap {
        return;
    }
    let c = ct_cloud[v];
    let base = c * (tp.stride + 1u);
    let key = min(ct_key[v], tp.stride - 1u);
    var first = 0u;
    if v > 0u && ct_cloud[v - 1u] == c {
        first = min(ct_key[v - 1u], tp.stride - 1u) + 1u;
    }
    let start = ct_start[v];
    for (var k = first; k <= key; k++) {
        ct_table[base + k] = start;
    }
    if v + 1u == runs || ct_cloud[v + 1u] != c {
        let end = select(ct_count[0], ct_start[v + 1u], v + 1u < runs);
        for (var k = key + 1u; k <= tp.stride; k++) {
            ct_table[base + k] = end;
        }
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
@group(0) @binding(4) var<storage, read_write> pr_sorted: array<vec4<u32>>;

// One invocation per sorted support: its coordinates (bits) and index, in cell order.
@compute @workgroup_size(WG)
fn sort_points(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * WG;
    if t >= min(pr_count[0], pp.n) {
        return;
    }
    let s = pr_order[t];
    let xyz = vec3<f32>(pr_points[3u * s], pr_points[3u * s + 1u], pr_points[3u * s + 2u]);
    pr_sorted[t] = vec4<u32>(bitcast<vec3<u32>>(xyz), s);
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
