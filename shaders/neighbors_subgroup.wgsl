// Radius neighbours for CPU adapters with subgroups of 8 (lavapipe): the same search and the
// same results as neighbors.wgsl's radius_query (strict d < r, nearest first, ties by index,
// truncated to `limit`, shadow-padded), with candidates shared across the 8 lanes of a
// subgroup. On llvmpipe every storage load costs one lane at a time even when all lanes read
// the same address, so lanes that are neighbouring queries walk the union of their cells
// together: each lane loads a DIFFERENT candidate (coordinates and index) and subgroupBroadcast
// hands it to all eight, which test it against their own query. Self searches (queries are
// the supports) take the queries in the supports' cell order, so the lanes of a subgroup are
// queries of the same or adjacent cells. No workgroup memory, no barriers.
//
// Lanes whose query cells lie within a window of the lowest pending lane's form a cluster
// that walks the union of their 27-cell neighbourhoods (clusters of one subgroup in turn). A
// lane keeps exactly the candidates of its own 27 cells (the row of cells by the row's y/z,
// the x cell recomputed exactly as the binning did), so each row holds the same set as the
// portable search, and the row order (distance, index) is a total order: bit-identical rows.
//
// Inserting into a row indexes private memory per lane, which llvmpipe does lane by lane and
// which costs far more than the shared loads saved; since the 8 lanes run in lockstep, an
// insertion step is paid whenever ANY lane has a hit. So each lane first queues its hits of
// a chunk of eight candidates in registers (constant indices), and the subgroup then takes as
// many insertion steps as the busiest lane has hits, not one per candidate anybody hit.

const WG: u32 = 64u;
const LANES: u32 = 8u;
const SHADOW_DIST: f32 = 3.0e38;
const PRIVATE_ROW: u32 = 64u;
const SMALL_ROW: u32 = 8u;
const BUCKETS: u32 = 64u;
const UNSORTED: u32 = 64u;
// Lanes join the lowest pending lane's cluster when their cell is within this many cells of
// its cell on every axis (and in its cloud): clusters walk the union of their members' cells.
const WIN_X: i32 = 5;
const WIN_Y: i32 = 3;
const WIN_Z: i32 = 3;
// An x cell no lane is near: marks a missing candidate (past the end of a row's range).
const NO_CELL: i32 = -1000000;

struct Params {
    q_cap: u32,
    limit: u32,
    radius2: f32,
    inv_r: f32,
    q_base: u32,
    q_len: u32,
    table_stride: u32,
    // 1: the queries are the supports, taken in their cell order (s_order, s_sorted).
    self_query: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q_count: array<u32>;
@group(0) @binding(2) var<storage, read> q_points: array<f32>;
@group(0) @binding(3) var<storage, read> q_cloud: array<u32>;
@group(0) @binding(4) var<storage, read> s_count: array<u32>;
@group(0) @binding(5) var<storage, read> s_points: array<f32>;
@group(0) @binding(6) var<storage, read> s_grid: array<u32>;
@group(0) @binding(7) var<storage, read> s_order: array<u32>;
@group(0) @binding(8) var<storage, read> cells_start: array<u32>;
@group(0) @binding(9) var<storage, read> cells_lo: array<u32>;
@group(0) @binding(10) var<storage, read> s_sorted: array<f32>;
@group(0) @binding(11) var<storage, read> cloud_runs: array<u32>;
@group(0) @binding(12) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(13) var<storage, read_write> out_dist: array<f32>;
@group(0) @binding(14) var<storage, read_write> out_count: array<u32>;
@group(0) @binding(15) var<storage, read> cell_first: array<u32>;

// One lane's query and its row under construction (see radius_query in neighbors.wgsl for the
// row modes: count only, nearest only, plain insertion, distance buckets, global rows).
struct Row {
    d: array<f32, PRIVATE_ROW>,
    i: array<u32, PRIVATE_ROW>,
    hist: array<u32, BUCKETS>,
    bstart: array<u32, BUCKETS>,
    un_d: array<f32, UNSORTED>,
    un_i: array<u32, UNSORTED>,
    found: u32,
    kept: u32,
    best_d: f32,
    best_i: u32,
}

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

fn bucket_of(d2: f32, scale: f32) -> u32 {
    return min(u32(d2 * scale), BUCKETS - 1u);
}

// As neighbors.wgsl's place: (d2, s) into bucket b's slice of the row.
fn place(st: ptr<function, Row>, limit: u32, b: u32, d2: f32, s: u32) {
    let start = (*st).bstart[b];
    if start >= limit {
        return;
    }
    let filled = (*st).hist[b];
    var pos = start + filled;
    if pos >= limit {
        let wd = (*st).d[limit - 1u];
        if d2 > wd || (d2 == wd && s > (*st).i[limit - 1u]) {
            return;
        }
        pos = limit - 1u;
    } else {
        (*st).hist[b] = filled + 1u;
    }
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

fn insert_private(st: ptr<function, Row>, limit: u32, d2: f32, s: u32) {
    let kept = (*st).kept;
    if kept == limit {
        let wd = (*st).d[kept - 1u];
        if d2 > wd || (d2 == wd && s > (*st).i[kept - 1u]) {
            return;
        }
    }
    var pos = min(kept, limit - 1u);
    for (var k = 0u; k < PRIVATE_ROW && pos > 0u; k++) {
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
    (*st).kept = min(kept + 1u, limit);
}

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

// One neighbour (d2 < r^2) of this lane's query, in visit `visit` (see radius_query).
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

// The squared distance of a broadcast candidate (xyz, x cell in w as bits) to this lane's
// query when the lane wants it: its row is one of the query's (`want`), its x cell within one
// of the query's, and d2 < r^2 (the same f32 expression as the portable search); else
// SHADOW_DIST.
fn offer(want: bool, q: vec3<f32>, qx: i32, cand: vec4<f32>) -> f32 {
    let d = cand.xyz - q;
    let d2 = d.x * d.x + d.y * d.y + d.z * d.z;
    let near = want && abs(bitcast<i32>(cand.w) - qx) <= 1 && d2 < p.radius2;
    return select(SHADOW_DIST, d2, near);
}

// A lane's neighbours among one chunk of eight candidates, gathered with constant indices
// only (registers on llvmpipe): push shifts the queue up and puts a hit in front.
struct Queue {
    d: array<f32, LANES>,
    i: array<u32, LANES>,
    len: u32,
}

fn push(qu: ptr<function, Queue>, d2: f32, s: u32) {
    let hit = d2 < SHADOW_DIST;
    (*qu).d[7] = select((*qu).d[7], (*qu).d[6], hit);
    (*qu).i[7] = select((*qu).i[7], (*qu).i[6], hit);
    (*qu).d[6] = select((*qu).d[6], (*qu).d[5], hit);
    (*qu).i[6] = select((*qu).i[6], (*qu).i[5], hit);
    (*qu).d[5] = select((*qu).d[5], (*qu).d[4], hit);
    (*qu).i[5] = select((*qu).i[5], (*qu).i[4], hit);
    (*qu).d[4] = select((*qu).d[4], (*qu).d[3], hit);
    (*qu).i[4] = select((*qu).i[4], (*qu).i[3], hit);
    (*qu).d[3] = select((*qu).d[3], (*qu).d[2], hit);
    (*qu).i[3] = select((*qu).i[3], (*qu).i[2], hit);
    (*qu).d[2] = select((*qu).d[2], (*qu).d[1], hit);
    (*qu).i[2] = select((*qu).i[2], (*qu).i[1], hit);
    (*qu).d[1] = select((*qu).d[1], (*qu).d[0], hit);
    (*qu).i[1] = select((*qu).i[1], (*qu).i[0], hit);
    (*qu).d[0] = select((*qu).d[0], d2, hit);
    (*qu).i[0] = select((*qu).i[0], s, hit);
    (*qu).len += select(0u, 1u, hit);
}

// Drop the front of the queue (constant indices only).
fn pop(qu: ptr<function, Queue>) {
    (*qu).d[0] = (*qu).d[1];
    (*qu).i[0] = (*qu).i[1];
    (*qu).d[1] = (*qu).d[2];
    (*qu).i[1] = (*qu).i[2];
    (*qu).d[2] = (*qu).d[3];
    (*qu).i[2] = (*qu).i[3];
    (*qu).d[3] = (*qu).d[4];
    (*qu).i[3] = (*qu).i[4];
    (*qu).d[4] = (*qu).d[5];
    (*qu).i[4] = (*qu).i[5];
    (*qu).d[5] = (*qu).d[6];
    (*qu).i[5] = (*qu).i[6];
    (*qu).d[6] = (*qu).d[7];
    (*qu).i[6] = (*qu).i[7];
}

// The sorted support positions [a, b) of cells first..last of one row of cloud c's grid.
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

// The subgroup-uniform description of one cluster: its cloud's grid and the cells to walk.
struct Cluster {
    cloud: u32,
    n: vec3<i32>,
    origin_x: f32,
    lo: vec3<i32>,
    hi: vec3<i32>,
    run_a: u32,
    run_b: u32,
    points_end: u32,
}

// One walk over the cluster's rows: every lane loads one candidate of eight, all lanes test
// all eight. `member`: this lane belongs to the cluster; cell: its query's cell.
fn walk(st: ptr<function, Row>, k: Cluster, visit: u32, member: bool, lane: u32, q: vec3<f32>, cell: vec3<i32>, base: u32, scale: f32) {
    let x0 = max(k.lo.x - 1, 0);
    let x1 = min(k.hi.x + 1, k.n.x - 1);
    let sn = s_count[0];
    for (var vz = max(k.lo.z - 1, 0); vz <= min(k.hi.z + 1, k.n.z - 1); vz++) {
        for (var vy = max(k.lo.y - 1, 0); vy <= min(k.hi.y + 1, k.n.y - 1); vy++) {
            let want = member && abs(vy - cell.y) <= 1 && abs(vz - cell.z) <= 1;
            if x0 > x1 || !subgroupAny(want) {
                continue;
            }
            let row = u32(k.n.x) * (u32(vy) + u32(k.n.y) * u32(vz));
            let range = row_range(k.cloud, row + u32(x0), row + u32(x1), k.run_a, k.run_b, k.points_end);
            for (var t0 = range.x; t0 < range.y; t0 += LANES) {
                let t = t0 + lane;
                let ok = t < range.y;
                let tc = min(t, max(sn, 1u) - 1u);
                let sx = s_sorted[3u * tc];
                let cand_cell = i32(min(u32(max(floor((sx - k.origin_x) * p.inv_r), 0.0)), u32(k.n.x) - 1u));
                let mine = vec4<f32>(sx, s_sorted[3u * tc + 1u], s_sorted[3u * tc + 2u], bitcast<f32>(select(NO_CELL, cand_cell, ok)));
                let s = s_order[tc];
                var qu: Queue;
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 0u)), subgroupBroadcast(s, 0u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 1u)), subgroupBroadcast(s, 1u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 2u)), subgroupBroadcast(s, 2u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 3u)), subgroupBroadcast(s, 3u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 4u)), subgroupBroadcast(s, 4u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 5u)), subgroupBroadcast(s, 5u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 6u)), subgroupBroadcast(s, 6u));
                push(&qu, offer(want, q, cell.x, subgroupBroadcast(mine, 7u)), subgroupBroadcast(s, 7u));
                // Accept the hits one per step for all lanes at once: the steps are the most hits
                // any lane has in this chunk, not the candidates any lane hits.
                let steps = subgroupMax(qu.len);
                for (var e = 0u; e < steps; e++) {
                    if e < qu.len {
                        accept(st, visit, base, scale, qu.d[0], qu.i[0]);
                    }
                    pop(&qu);
                }
            }
        }
    }
}

// One invocation per query; the 8 lanes of a subgroup are consecutive queries (in the
// supports' cell order for self searches). Lanes past the end still take part in the walks.
@compute @workgroup_size(WG)
fn radius_query_subgroup(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let local = gid.x + gid.y * nwg.x * WG;
    let pos = p.q_base + local;
    let nq = min(q_count[0], p.q_cap);
    let live = local < p.q_len && pos < nq;
    let pc = min(pos, max(nq, 1u) - 1u);
    var i = pc;
    var q: vec3<f32>;
    if p.self_query == 1u {
        i = s_order[pc];
        q = vec3<f32>(s_sorted[3u * pc], s_sorted[3u * pc + 1u], s_sorted[3u * pc + 2u]);
    } else {
        q = vec3<f32>(q_points[3u * pc], q_points[3u * pc + 1u], q_points[3u * pc + 2u]);
    }
    let shadow = s_count[0];
    // Self searches write row i (a single chunk: q_base = 0); others row `local`.
    let row_at = select(local, i - p.q_base, p.self_query == 1u);
    let base = row_at * p.limit;
    let private_row = p.limit <= PRIVATE_ROW;
    let bucketed = private_row && p.limit > SMALL_ROW;
    let scale = f32(BUCKETS) / p.radius2;
    var st: Row;
    if live && !private_row {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = shadow;
            out_dist[base + j] = SHADOW_DIST;
        }
    }
    let c = q_cloud[i];
    let g = 8u * c;
    let n = vec3<i32>(i32(s_grid[g + 3u]), i32(s_grid[g + 4u]), i32(s_grid[g + 5u]));
    let origin = vec3<f32>(bitcast<f32>(s_grid[g]), bitcast<f32>(s_grid[g + 1u]), bitcast<f32>(s_grid[g + 2u]));
    let cell = vec3<i32>(floor((q - origin) * p.inv_r));
    let runs = vec3<u32>(cloud_runs[3u * c], cloud_runs[3u * c + 1u], cloud_runs[3u * c + 2u]);
    // A cloud without supports (empty grid) finds nothing.
    var pending = live && n.x > 0;
    for (var cluster_no = 0u; cluster_no < LANES; cluster_no++) {
        if !subgroupAny(pending) {
            break;
        }
        let leader = subgroupMin(select(LANES, lane, pending));
        let lc = subgroupShuffle(c, leader);
        let lcell = subgroupShuffle(cell, leader);
        let near = abs(cell - lcell);
        let member = pending && c == lc && near.x <= WIN_X && near.y <= WIN_Y && near.z <= WIN_Z;
        var k: Cluster;
        k.cloud = lc;
        k.n = subgroupShuffle(n, leader);
        k.origin_x = subgroupShuffle(origin.x, leader);
        let big = vec3<i32>(0x7fffffff);
        k.lo = subgroupMin(select(big, cell, vec3<bool>(member)));
        k.hi = subgroupMax(select(-big, cell, vec3<bool>(member)));
        let kr = subgroupShuffle(runs, leader);
        k.run_a = kr.x;
        k.run_b = kr.y;
        k.points_end = kr.z;
        walk(&st, k, 0u, member, lane, q, cell, base, scale);
        var again = false;
        if member && bucketed {
            var total = 0u;
            for (var b = 0u; b < BUCKETS; b++) {
                st.bstart[b] = total;
                total += st.hist[b];
                st.hist[b] = 0u;
            }
            st.kept = min(st.found, p.limit);
            if st.found > UNSORTED {
                again = true;
            } else {
                for (var j = 0u; j < st.found; j++) {
                    let d2 = st.un_d[j];
                    place(&st, p.limit, bucket_of(d2, scale), d2, st.un_i[j]);
                }
            }
        }
        if subgroupAny(again) {
            walk(&st, k, 1u, again, lane, q, cell, base, scale);
        }
        pending = pending && !member;
    }
    if !live {
        return;
    }
    if p.limit == 1u {
        out_index[base] = select(shadow, st.best_i, st.kept > 0u);
    } else if private_row {
        for (var j = 0u; j < p.limit; j++) {
            out_index[base + j] = select(shadow, st.i[min(j, PRIVATE_ROW - 1u)], j < st.kept);
        }
    }
    out_count[i] = st.found;
}
