// Radius neighbours between stacked clouds: for each query point, the support points of the
// same cloud with |s - q| < r (strict), sorted nearest first (ties by index), truncated to
// `limit`, padded with the shadow index (= number of support points).
//
// The supports are first binned into cells of side r with voxel.wgsl's kernels and sorted by
// (cloud, cell key); `cells_*` are the resulting runs. One invocation per query visits the 27
// cells around it as 9 rows of three consecutive cells, each one contiguous range of sorted
// supports, found by two loads from a dense per-cloud cell table when the host bounded the grid
// (cell_table), else by one binary search over the runs; the work is O(neighbours), not O(N).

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
    // Entries per cloud of cell_table (0: no table, binary search).
    table_stride: u32,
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
// Per cloud and cell key (table_stride keys per cloud): the first run whose key is >= it.
@group(0) @binding(15) var<storage, read> cell_first: array<u32>;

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

// Rows wider than this (and up to PRIVATE_ROW) are filled by distance buckets instead of one
// insertion sort: pass 1 counts the neighbours per bucket of d^2 (and keeps the first UNSORTED
// of them), a prefix sum gives each bucket its slice of the row, and each neighbour is then
// insertion-sorted only within its bucket's slice. On lavapipe every dynamically indexed
// private access is done lane by lane, so the long shifts of a plain insertion sort dominated
// the search; a bucket holds a few neighbours. Narrow rows keep the plain sort, and a row of
// one (upsampling: the nearest support) is two registers.
const SMALL_ROW: u32 = 8u;
const BUCKETS: u32 = 64u;
// Neighbours kept from pass 1; a query with more visits its candidates a second time.
const UNSORTED: u32 = 64u;

// The bucket of a squared distance d2 < r^2: monotone in d2, so bucket order is distance order
// and equal distances share a bucket.
fn bucket_of(d2: f32, scale: f32) -> u32 {
    return min(u32(d2 * scale), BUCKETS - 1u);
}

// Insert (d2, s) into bucket b's slice [start[b], start[b] + its size) of the row, kept sorted
// by (distance, index) and cut at `limit`; fill[b] counts the slice's entries so far.
fn place(
    rd: ptr<function, array<f32, PRIVATE_ROW>>,
    ri: ptr<function, array<u32, PRIVATE_ROW>>,
    start: ptr<function, array<u32, BUCKETS>>,
    fill: ptr<function, array<u32, BUCKETS>>,
    limit: u32,
    b: u32,
    d2: f32,
    s: u32,
) {
    let st = (*start)[b];
    if st >= limit {
        return;
    }
    let filled = (*fill)[b];
    var pos = st + filled;
    if pos >= limit {
        // The slice reaches the limit and is full: replace its worst entry, if worse than this.
        let wd = (*rd)[limit - 1u];
        if d2 > wd || (d2 == wd && s > (*ri)[limit - 1u]) {
            return;
        }
        pos = limit - 1u;
    } else {
        (*fill)[b] = filled + 1u;
    }
    for (var k = 0u; k < PRIVATE_ROW && pos > st; k++) {
        let pd = (*rd)[pos - 1u];
        let pi = (*ri)[pos - 1u];
        if pd < d2 || (pd == d2 && pi < s) {
            break;
        }
        (*rd)[pos] = pd;
        (*ri)[pos] = pi;
        pos -= 1u;
    }
    (*rd)[pos] = d2;
    (*ri)[pos] = s;
}

// The sorted support positions [a, b) of the cells first..last of one row of a cloud's grid
// (consecutive keys, so consecutive runs and points): from the dense table when there is one
// (two loads), else by a binary search over the cloud's runs [run_a, run_b).
fn row_range(c: u32, first: u32, last: u32, run_a: u32, run_b: u32, points_end: u32) -> vec2<u32> {
    let stride = p.table_stride;
    if stride > 0u {
        let base = c * (stride + 1u);
        return vec2<u32>(cell_first[base + min(first, stride)], cell_first[base + min(last + 1u, stride)]);
    }
    let run0 = lower_bound(run_a, run_b, first);
    var run = run0;
    for (var step = 0u; step < 3u && run < run_b; step++) {
        if cells_lo[run] > last {
            break;
        }
        run += 1u;
    }
    let a = select(points_end, cells_start[run0], run0 < run_b);
    let b = select(points_end, cells_start[run], run < run_b);
    return vec2<u32>(a, b);
}

// Insert (d2, s) into a row kept sorted by (distance, index) with `kept` entries, at most
// `limit` (the unbucketed rows: narrow private ones, and wide ones in out_dist/out_index).
fn insert_private(rd: ptr<function, array<f32, PRIVATE_ROW>>, ri: ptr<function, array<u32, PRIVATE_ROW>>, kept: u32, limit: u32, d2: f32, s: u32) -> u32 {
    if kept == limit {
        let wd = (*rd)[kept - 1u];
        if d2 > wd || (d2 == wd && s > (*ri)[kept - 1u]) {
            return kept;
        }
    }
    var pos = min(kept, limit - 1u);
    for (var k = 0u; k < PRIVATE_ROW && pos > 0u; k++) {
        let pd = (*rd)[pos - 1u];
        let pi = (*ri)[pos - 1u];
        if pd < d2 || (pd == d2 && pi < s) {
            break;
        }
        (*rd)[pos] = pd;
        (*ri)[pos] = pi;
        pos -= 1u;
    }
    (*rd)[pos] = d2;
    (*ri)[pos] = s;
    return min(kept + 1u, limit);
}

fn insert_global(base: u32, kept: u32, limit: u32, d2: f32, s: u32) -> u32 {
    if kept == limit {
        let wd = out_dist[base + kept - 1u];
        let wi = out_index[base + kept - 1u];
        if d2 > wd || (d2 == wd && s > wi) {
            return kept;
        }
    }
    var pos = min(kept, limit - 1u);
    for (var k = 0u; k < limit && pos > 0u; k++) {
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
    return min(kept + 1u, limit);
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
    let bucketed = private_row && p.limit > SMALL_ROW;
    let scale = f32(BUCKETS) / p.radius2;
    var row_d: array<f32, PRIVATE_ROW>;
    var row_i: array<u32, PRIVATE_ROW>;
    // Bucketed rows: per bucket its neighbour count (pass 1), then its fill; its first slot;
    // the first UNSORTED neighbours as found.
    var hist: array<u32, BUCKETS>;
    var bstart: array<u32, BUCKETS>;
    var un_d: array<f32, UNSORTED>;
    var un_i: array<u32, UNSORTED>;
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
    var best_d = 0.0;
    var best_i = 0u;
    let run_a = cloud_runs[3u * c];
    let run_b = cloud_runs[3u * c + 1u];
    let points_end = cloud_runs[3u * c + 2u];
    // Pass 1 counts (and fills unbucketed rows); pass 2 (bucketed rows with more than UNSORTED
    // neighbours only) visits the same candidates again in the same order and places them.
    var visits = select(0u, 1u, nx > 0);
    for (var visit = 0u; visit < visits; visit++) {
        for (var dz = -1; dz <= 1; dz++) {
            for (var dy = -1; dy <= 1; dy++) {
                let vy = cell.y + dy;
                let vz = cell.z + dz;
                // The three cells x-1..x+1 of a row have consecutive keys.
                let x0 = max(cell.x - 1, 0);
                let x1 = min(cell.x + 1, nx - 1);
                if vy < 0 || vz < 0 || vy >= ny || vz >= nz || x0 > x1 {
                    continue;
                }
                let row = u32(nx) * (u32(vy) + u32(ny) * u32(vz));
                let range = row_range(c, row + u32(x0), row + u32(x1), run_a, run_b, points_end);
                for (var t = range.x; t < range.y; t++) {
                    let d = vec3<f32>(s_sorted[3u * t], s_sorted[3u * t + 1u], s_sorted[3u * t + 2u]) - q;
                    let d2 = d.x * d.x + d.y * d.y + d.z * d.z;
                    if d2 >= p.radius2 {
                        continue;
                    }
                    if visit == 1u {
                        place(&row_d, &row_i, &bstart, &hist, p.limit, bucket_of(d2, scale), d2, s_order[t]);
                        continue;
                    }
                    found += 1u;
                    if p.limit == 0u {
                        continue;
                    }
                    let s = s_order[t];
                    if bucketed {
                        hist[bucket_of(d2, scale)] += 1u;
                        if found <= UNSORTED {
                            un_d[found - 1u] = d2;
                            un_i[found - 1u] = s;
                        }
                    } else if p.limit == 1u {
                        // The nearest support (upsampling): two registers, no row.
                        if kept == 0u || d2 < best_d || (d2 == best_d && s < best_i) {
                            best_d = d2;
                            best_i = s;
                            kept = 1u;
                        }
                    } else if private_row {
                        kept = insert_private(&row_d, &row_i, kept, p.limit, d2, s);
                    } else {
                        kept = insert_global(base, kept, p.limit, d2, s);
                    }
                }
            }
        }
        if visit == 0u && bucketed {
            // Each bucket's first slot (exclusive prefix sum); hist becomes the fill count.
            var total = 0u;
            for (var b = 0u; b < BUCKETS; b++) {
                bstart[b] = total;
                total += hist[b];
                hist[b] = 0u;
            }
            kept = min(found, p.limit);
            if found > UNSORTED {
                visits = 2u;
            } else {
                for (var j = 0u; j < found; j++) {
                    let d2 = un_d[j];
                    place(&row_d, &row_i, &bstart, &hist, p.limit, bucket_of(d2, scale), d2, un_i[j]);
                }
            }
        }
    }
    if p.limit == 1u {
        out_index[base] = select(shadow, best_i, kept > 0u);
    } else if private_row {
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
