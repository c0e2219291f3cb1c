// Radius neighbours for CPU adapters with subgroups of 8 (lavapipe), after
// neighbors_common.wgsl: the same search and the same results as neighbors.wgsl's
// radius_query (strict d < r, nearest first, ties by index, truncated to `limit`,
// shadow-padded), with candidates shared across the 8 lanes of a subgroup. On llvmpipe every
// storage load costs one lane at a time even when all lanes read the same address, so lanes
// that are neighbouring queries walk the union of their cells together: each lane loads a
// DIFFERENT candidate (coordinates and index, one vec4) and subgroupBroadcast hands it to all
// eight, which test it against their own query. Self searches (queries are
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

const LANES: u32 = 8u;
// Lanes join the lowest pending lane's cluster when their cell is within this many cells of
// its cell on every axis (and in its cloud): clusters walk the union of their members' cells.
const WIN_X: i32 = 5;
const WIN_Y: i32 = 3;
const WIN_Z: i32 = 3;
// An x cell no lane is near: marks a missing candidate (past the end of a row's range).
const NO_CELL: i32 = -1000000;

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
                let cand = s_sorted[tc];
                let sx = bitcast<f32>(cand.x);
                let cand_cell = i32(min(u32(max(floor((sx - k.origin_x) * p.inv_r), 0.0)), u32(k.n.x) - 1u));
                let mine = vec4<f32>(sx, bitcast<f32>(cand.y), bitcast<f32>(cand.z), bitcast<f32>(select(NO_CELL, cand_cell, ok)));
                let s = cand.w;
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
        let me = s_sorted[pc];
        i = me.w;
        q = bitcast<vec3<f32>>(me.xyz);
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
            again = close_buckets(&st, scale);
        }
        if subgroupAny(again) {
            walk(&st, k, 1u, again, lane, q, cell, base, scale);
        }
        pending = pending && !member;
    }
    if !live {
        return;
    }
    write_row(&st, i, base, shadow);
}
