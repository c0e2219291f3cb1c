// Radius neighbours, the part both search kernels share (the shader table puts this file in
// front of neighbors.wgsl and of neighbors_subgroup.wgsl): the parameters and bindings, the
// row of cells as one range of sorted supports, and one query's row under construction.
//
// Results: for each query point, the support points of the same cloud with |s - q| < r
// (strict), sorted nearest first (ties by index), truncated to `limit`, padded with the shadow
// index (= number of support points). The supports are first binned into cells of side r with
// voxel.wgsl's kernels and sorted by (cloud, cell key); `cells_*` are the resulting runs.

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
    // Subgroup kernel only: 1 when the queries are the supports, taken in their cell order.
    self_query: u32,
    // 1.0, unknown to the compiler: see dist2
    one: f32,
}

@group(0) @binding(0) var<uniform> p: Params;

// |d|^2 as the CPU reference sums it, (x^2 + y^2) + z^2 with every step rounded, so that rows
// are the reference's exactly on any device. A GPU compiler may fuse a product into the addition
// that consumes it (naga marks no arithmetic NoContraction; llvmpipe never fuses), which would
// move a distance by an ulp and flip a near-tie or a d < r boundary. Here the products feeding
// the sums are the squares times p.one (1.0, a uniform): fused, x * 1 + y rounds exactly as
// x + y. The subgroup kernel, which runs on llvmpipe only, skips the extra product.
fn dist2(d: vec3<f32>) -> f32 {
    let s = (d * d) * p.one;
    return s.x + s.y + s.z;
}
@group(0) @binding(1) var<storage, read> q_count: array<u32>;
@group(0) @binding(2) var<storage, read> q_points: array<f32>;
@group(0) @binding(3) var<storage, read> q_cloud: array<u32>;
@group(0) @binding(4) var<storage, read> s_count: array<u32>;
// The supports' cell grid per cloud (voxel.wgsl grid_setup layout, 8 words per cloud).
@group(0) @binding(5) var<storage, read> s_grid: array<u32>;
// Runs of equal (cloud, cell) among the sorted supports: first sorted position, cell key.
@group(0) @binding(6) var<storage, read> cells_start: array<u32>;
@group(0) @binding(7) var<storage, read> cells_lo: array<u32>;
// Per sorted support (cell order): the bits of its x, y, z and its index, so that a candidate
// is one load (llvmpipe loads storage lane by lane: the load count is the cost).
@group(0) @binding(8) var<storage, read> s_sorted: array<vec4<u32>>;
// Per cloud: its first run, one past its last, and one past its last sorted point (runs are
// grouped by cloud).
@group(0) @binding(9) var<storage, read> cloud_runs: array<u32>;
@group(0) @binding(10) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(11) var<storage, read_write> out_dist: array<f32>;
// Per query: neighbours within r before truncation.
@group(0) @binding(12) var<storage, read_write> out_count: array<u32>;
// Per cloud and cell key (table_stride keys per cloud): the first sorted support whose cell key
// is >= it.
@group(0) @binding(13) var<storage, read> cell_first: array<u32>;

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

// The sorted support positions [a, b) of the cells first..last of one row of a cloud's grid
// (consecutive keys, so consecutive runs and points): from the dense table when there is one
// (two loads), else by a binary search over the cloud's runs [run_a, run_b) and a walk over
// the runs of the row (at most 64 cells: a subgroup cluster's row).
fn row_range(c: u32, first: u32, last: u32, run_a: u32, run_b: u32, points_end: u32) -> vec2<u32> {
    let stride = p.table_stride;
    if stride > 0u {
        let base = c * (stride + 1u);
        return vec2<u32>(cell_first[base + min(first, stride)], cell_first[base + min(last + 1u, stride)]);
    }
    let run0 = lower_bound(run_a, run_b, first);
    var run = run0;
    for (var step = 0u; step < 64u && run < run_b; step++) {
        if cells_lo[run] > last {
            break;
        }
        run += 1u;
    }
    let a = select(points_end, cells_start[run0], run0 < run_b);
    let b = select(points_end, cells_start[run], run < run_b);
    return vec2<u32>(a, b);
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
// Neighbours kept from pass 1; a query with more visits its candidates a second time. 256
// covers the coarse levels (about 200 neighbours within 6 dl): their second walk cost more
// than the larger private array (BENCHMARKS.md).
const UNSORTED: u32 = 256u;

// One query's row under construction. Row modes by limit: 0 counts only; 1 keeps the nearest
// (best_d, best_i); up to SMALL_ROW a plain insertion sort (d, i); up to PRIVATE_ROW distance
// buckets (hist, bstart, un_*, then d, i); wider rows sort in out_dist/out_index. The portable
// kernel takes limits 0 and 1 without a Row (search_nearest): WGSL zeroes it, 3 KiB a query.
struct Row {
    d: array<f32, PRIVATE_ROW>,
    i: array<u32, PRIVATE_ROW>,
    // Bucketed rows: per bucket its neighbour count (pass 1), then its fill; its first slot;
    // the first UNSORTED neighbours as found.
    hist: array<u32, BUCKETS>,
    bstart: array<u32, BUCKETS>,
    un_d: array<f32, UNSORTED>,
    un_i: array<u32, UNSORTED>,
    found: u32,
    kept: u32,
    best_d: f32,
    best_i: u32,
}

// The bucket of a squared distance d2 < r^2: monotone in d2, so bucket order is distance order
// and equal distances share a bucket.
fn bucket_of(d2: f32, scale: f32) -> u32 {
    return min(u32(d2 * scale), BUCKETS - 1u);
}

// Insert (d2, s) into bucket b's slice [bstart[b], bstart[b] + its size) of the row, kept
// sorted by (distance, index) and cut at `limit`; hist[b] counts the slice's entries so far.
fn place(st: ptr<function, Row>, limit: u32, b: u32, d2: f32, s: u32) {
    let start = (*st).bstart[b];
    if start >= limit {
        return;
    }
    let filled = (*st).hist[b];
    var pos = start + filled;
    if pos >= limit {
        // The slice reaches the limit and is full: replace its worst entry, if worse than this.
        let wd = (*st).d[limit - 1u];
        if d2 > wd || (d2 == wd && s > (*st).i[limit - 1u]) {
            return;
        }
        pos = limit - 1u;
    } else {
        (*st).hist[b] = filled + 1u;
    }
    shift_in(st, start, pos, d2, s);
}

// Place (d2, s) at `first` of the private row, shifting larger entries (by distance, then index)
// up one slot, no lower than `start`: the insertion step both private-row inserts share.
fn shift_in(st: ptr<function, Row>, start: u32, first: u32, d2: f32, s: u32) {
    var pos = first;
    for (var k = 0u; k < PRIVATE_ROW && pos > start; k++) {
        let pd = (*st).d[pos - 1u];
        let pi = (*st).i[pos - 1u];
        if pd < d2 || (pd == d2 && pi < s) {
            break;
        }
        (*st).d[pos] = pd;
        (*st).i[pos] = pi;
        pos -= 1u;
    }
    (*st).d[pos] = d2;
    (*st).i[pos] = s;
}

// Insert (d2, s) into a narrow private row kept sorted by (distance, index), cut at `limit`.
fn insert_private(st: ptr<function, Row>, limit: u32, d2: f32, s: u32) {
    let kept = (*st).kept;
    if kept == limit {
        let wd = (*st).d[kept - 1u];
        if d2 > wd || (d2 == wd && s > (*st).i[kept - 1u]) {
            return;
        }
    }
    shift_in(st, 0u, min(kept, limit - 1u), d2, s);
    (*st).kept = min(kept + 1u, limit);
}

// The same for rows wider than PRIVATE_ROW, sorted in place in out_dist/out_index from `base`.
fn insert_global(st: ptr<function, Row>, base: u32, limit: u32, d2: f32, s: u32) {
    let kept = (*st).kept;
    if kept == limit {
        let wd = out_dist[base + kept - 1u];
        let wi = out_index[base + kept - 1u];
        if d2 > wd || (d2 == wd && s > wi) {
            return;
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
    (*st).kept = min(kept + 1u, limit);
}

// One neighbour (d2 < r^2) of the query. Visit 0 counts it and fills the row (bucketed rows:
// counts its bucket and keeps it unsorted); visit 1 (bucketed rows with more than UNSORTED
// neighbours only) places it into its bucket's slice.
fn accept(st: ptr<function, Row>, visit: u32, base: u32, scale: f32, d2: f32, s: u32) {
    let limit = p.limit;
    if visit == 1u {
        place(st, limit, bucket_of(d2, scale), d2, s);
        return;
    }
    (*st).found += 1u;
    let found = (*st).found;
    if limit == 0u {
        return;
    }
    if limit > SMALL_ROW && limit <= PRIVATE_ROW {
        (*st).hist[bucket_of(d2, scale)] += 1u;
        if found <= UNSORTED {
            (*st).un_d[found - 1u] = d2;
            (*st).un_i[found - 1u] = s;
        }
    } else if limit == 1u {
        // The nearest support (upsampling): two registers, no row.
        if (*st).kept == 0u || d2 < (*st).best_d || (d2 == (*st).best_d && s < (*st).best_i) {
            (*st).best_d = d2;
            (*st).best_i = s;
            (*st).kept = 1u;
        }
    } else if limit <= PRIVATE_ROW {
        insert_private(st, limit, d2, s);
    } else {
        insert_global(st, base, limit, d2, s);
    }
}

// After visit 0 of a bucketed row: each bucket's first slot (exclusive prefix sum; hist
// becomes the fill count), and the kept neighbours placed. Returns whether the query had more
// than UNSORTED neighbours and needs visit 1.
fn close_buckets(st: ptr<function, Row>, scale: f32) -> bool {
    var total = 0u;
    for (var b = 0u; b < BUCKETS; b++) {
        (*st).bstart[b] = total;
        total += (*st).hist[b];
        (*st).hist[b] = 0u;
    }
    (*st).kept = min((*st).found, p.limit);
    if (*st).found > UNSORTED {
        return true;
    }
    for (var j = 0u; j < (*st).found; j++) {
        let d2 = (*st).un_d[j];
        place(st, p.limit, bucket_of(d2, scale), d2, (*st).un_i[j]);
    }
    return false;
}

// Write a finished row (private rows; wider rows are already in place) and its count.
fn write_row(st: ptr<function, Row>, i: u32, base: u32, shadow: u32) {
    if p.limit == 1u {
        out_index[base] = select(shadow, (*st).best_i, (*st).kept > 0u);
    } else if p.limit <= PRIVATE_ROW {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = select(shadow, (*st).i[min(j, PRIVATE_ROW - 1u)], j < (*st).kept);
        }
    }
    out_count[i] = (*st).found;
}
