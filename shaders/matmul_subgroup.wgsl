// Matrix product for CPU adapters with subgroups (lavapipe): C[m, n] = op(A) op(B) (+ bias[n])
// (+ beta * C). One invocation computes 32 rows x 4 columns of C; the LANES lanes of a subgroup
// (8 at llvmpipe's default 256 bits, 4 at 128 bits) share the same 32 rows and cover 4 x LANES
// adjacent columns. Per step of 4 along k every lane loads a DIFFERENT 32 / LANES rows of A (4 k
// values each: one 4x4 block with 8 lanes, two with 4) and one 4x4 block of B, then the rows of
// A travel to the other lanes by subgroupBroadcast: on llvmpipe each storage load costs one lane
// and one component at a time, so loading distinct data and broadcasting it is what makes this fast
// (SPEC.md section 9). No workgroup memory, no barriers.
//
// Three entry points: matmul_subgroup_vec4 reads both operands through array<vec4<f32>> views
// (8 vec4 loads a step instead of 32 scalar ones, each with its own index arithmetic and
// bounds clamp: about 1.27x faster at 1024^3, BENCHMARKS.md); matmul_subgroup_vec4_store also
// writes C (and reads bias and the old C) as vec4s, 32 stores per lane and tile instead of 128,
// which matters where k is short (a head's scores have k = 32: 64 vec4 loads against 128
// scalar stores per lane); matmul_subgroup reads scalars and takes any shape. The host picks a
// vec4 one only where its alignment conditions hold.
//
// The host picks this kernel only when the subgroup size is exactly LANES (4 or 8: llvmpipe at
// 128 or 256 bits), with a workgroup of LANES invocations, so that one tile is one subgroup.
// TA = 1 means A is stored [k, m]; TB = 1 means B is stored [n, k]. Every operand is a strided
// view (row stride, first element) and one dispatch may compute a batch of equally shaped
// products at fixed distances (the attention heads); dense products are the batch of one with
// strides k or m, n or k, and n. Grids past 65,535 workgroups arrive as 2-D and are linearised.
// Params, TA/TB and the scalar operand bindings are in matmul_common.wgsl, put in front;
// batch b's tile t is linear tile b * tiles + t.

// One subgroup, one tile per workgroup: llvmpipe gives each of its threads one contiguous run
// of a dispatch's workgroups, and a product of few tiles (a weight gradient of 8 tiles and a
// long k) was one workgroup of 64, one thread's work. With 8 a stage-1 epoch of the demo ran
// 1.2x faster; products of hundreds of tiles lost about 4% (BENCHMARKS.md).
// Lanes per subgroup the tiling assumes (4 or 8; the host sets it to the adapter's subgroup
// size), and the workgroup: one subgroup.
override LANES: u32 = 8u;
const ROWS: u32 = 32u;
// Rows of A a lane loads per step (4: one 4x4 block; 8: two).
override LANE_ROWS: u32 = ROWS / LANES;
// Columns of one subgroup tile (4 per lane).
override TILE_COLS: u32 = 4u * LANES;

// The same operands seen as vec4s, for matmul_subgroup_vec4 only (an entry point uses either
// these or the scalar views, never both at the same binding).
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;
// And C and the bias, for matmul_subgroup_vec4_store only.
@group(0) @binding(3) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> c4: array<vec4<f32>>;

// Rows r[0..4] of op(A) at the four k indices kq, from product base `base`: column i of the
// result is row r[i].
fn fetch_a(base: u32, r: vec4<u32>, kq: vec4<u32>) -> mat4x4<f32> {
    if TA == 0u {
        let s = vec4<u32>(base) + r * params.lda;
        return mat4x4<f32>(
            vec4<f32>(a[s.x + kq.x], a[s.x + kq.y], a[s.x + kq.z], a[s.x + kq.w]),
            vec4<f32>(a[s.y + kq.x], a[s.y + kq.y], a[s.y + kq.z], a[s.y + kq.w]),
            vec4<f32>(a[s.z + kq.x], a[s.z + kq.y], a[s.z + kq.z], a[s.z + kq.w]),
            vec4<f32>(a[s.w + kq.x], a[s.w + kq.y], a[s.w + kq.z], a[s.w + kq.w]),
        );
    }
    // Stored [k, m]: each load runs along m, then the 4x4 block is transposed in registers.
    let s = vec4<u32>(base) + kq * params.lda;
    return transpose(mat4x4<f32>(
        vec4<f32>(a[s.x + r.x], a[s.x + r.y], a[s.x + r.z], a[s.x + r.w]),
        vec4<f32>(a[s.y + r.x], a[s.y + r.y], a[s.y + r.z], a[s.y + r.w]),
        vec4<f32>(a[s.z + r.x], a[s.z + r.y], a[s.z + r.z], a[s.z + r.w]),
        vec4<f32>(a[s.w + r.x], a[s.w + r.y], a[s.w + r.z], a[s.w + r.w]),
    ));
}

// Columns cols[0..4] of op(B) at the four k indices kq, from product base `base`: column q of
// the result is row kq[q].
fn fetch_b(base: u32, cols: vec4<u32>, kq: vec4<u32>) -> mat4x4<f32> {
    if TB == 0u {
        let s = vec4<u32>(base) + kq * params.ldb;
        return mat4x4<f32>(
            vec4<f32>(b[s.x + cols.x], b[s.x + cols.y], b[s.x + cols.z], b[s.x + cols.w]),
            vec4<f32>(b[s.y + cols.x], b[s.y + cols.y], b[s.y + cols.z], b[s.y + cols.w]),
            vec4<f32>(b[s.z + cols.x], b[s.z + cols.y], b[s.z + cols.z], b[s.z + cols.w]),
            vec4<f32>(b[s.w + cols.x], b[s.w + cols.y], b[s.w + cols.z], b[s.w + cols.w]),
        );
    }
    // Stored [n, k]: each load runs along k, then the block is transposed in registers.
    let s = vec4<u32>(base) + cols * params.ldb;
    return transpose(mat4x4<f32>(
        vec4<f32>(b[s.x + kq.x], b[s.x + kq.y], b[s.x + kq.z], b[s.x + kq.w]),
        vec4<f32>(b[s.y + kq.x], b[s.y + kq.y], b[s.y + kq.z], b[s.y + kq.w]),
        vec4<f32>(b[s.z + kq.x], b[s.z + kq.y], b[s.z + kq.z], b[s.z + kq.w]),
        vec4<f32>(b[s.w + kq.x], b[s.w + kq.y], b[s.w + kq.z], b[s.w + kq.w]),
    ));
}

// fetch_a from the vec4 view, with base4 = base / 4: one vec4 load per row (TA = 0: the vec4
// at kq.x, a multiple of 4) or per k index (TA = 1: r0 is the first of the lane's 4 rows, a
// multiple of 4 clamped to the last whole vec4). See product4 for what the host checks.
fn fetch_a4(base4: u32, r: vec4<u32>, r0: u32, kq: vec4<u32>) -> mat4x4<f32> {
    if TA == 0u {
        let s = r * (params.lda / 4u) + vec4<u32>(base4 + kq.x / 4u);
        return mat4x4<f32>(a4[s.x], a4[s.y], a4[s.z], a4[s.w]);
    }
    let s = kq * (params.lda / 4u) + vec4<u32>(base4 + r0 / 4u);
    return transpose(mat4x4<f32>(a4[s.x], a4[s.y], a4[s.z], a4[s.w]));
}

// fetch_b from the vec4 view, with base4 = base / 4: one vec4 load per k index (TB = 0: c0 is
// the first of the lane's 4 columns, a multiple of 4 clamped to the last whole vec4) or per
// column (TB = 1: the vec4 at kq.x).
fn fetch_b4(base4: u32, cols: vec4<u32>, c0: u32, kq: vec4<u32>) -> mat4x4<f32> {
    if TB == 0u {
        let s = kq * (params.ldb / 4u) + vec4<u32>(base4 + c0 / 4u);
        return mat4x4<f32>(b4[s.x], b4[s.y], b4[s.z], b4[s.w]);
    }
    let s = cols * (params.ldb / 4u) + vec4<u32>(base4 + kq.x / 4u);
    return transpose(mat4x4<f32>(b4[s.x], b4[s.y], b4[s.z], b4[s.w]));
}

// C[row, cols] = v (+ bias) (+ beta * C) in the product at `base`, in-range elements only.
fn put(base: u32, row: u32, cols: vec4<u32>, v: vec4<f32>) {
    if row >= params.m {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        let col = cols[j];
        if col < params.n {
            let i = base + row * params.ldc + col;
            var y = v[j];
            if (params.flags & 1u) != 0u {
                y += bias[col];
            }
            if params.beta != 0.0 {
                y += params.beta * c[i];
            }
            c[i] = y;
        }
    }
}

// acc[4 s + i] += (row i of lane s) x B-block, for all 8 lanes s (LANES = 8). The lane index of
// a broadcast must be a constant, hence the unrolled list. `b * v` sums the four rows of the B-block
// weighted by the four k values of one row of A.
fn accumulate(acc: ptr<function, array<vec4<f32>, 32>>, a: mat4x4<f32>, b: mat4x4<f32>) {
    (*acc)[0] += b * subgroupBroadcast(a[0], 0u);
    (*acc)[1] += b * subgroupBroadcast(a[1], 0u);
    (*acc)[2] += b * subgroupBroadcast(a[2], 0u);
    (*acc)[3] += b * subgroupBroadcast(a[3], 0u);
    (*acc)[4] += b * subgroupBroadcast(a[0], 1u);
    (*acc)[5] += b * subgroupBroadcast(a[1], 1u);
    (*acc)[6] += b * subgroupBroadcast(a[2], 1u);
    (*acc)[7] += b * subgroupBroadcast(a[3], 1u);
    (*acc)[8] += b * subgroupBroadcast(a[0], 2u);
    (*acc)[9] += b * subgroupBroadcast(a[1], 2u);
    (*acc)[10] += b * subgroupBroadcast(a[2], 2u);
    (*acc)[11] += b * subgroupBroadcast(a[3], 2u);
    (*acc)[12] += b * subgroupBroadcast(a[0], 3u);
    (*acc)[13] += b * subgroupBroadcast(a[1], 3u);
    (*acc)[14] += b * subgroupBroadcast(a[2], 3u);
    (*acc)[15] += b * subgroupBroadcast(a[3], 3u);
    (*acc)[16] += b * subgroupBroadcast(a[0], 4u);
    (*acc)[17] += b * subgroupBroadcast(a[1], 4u);
    (*acc)[18] += b * subgroupBroadcast(a[2], 4u);
    (*acc)[19] += b * subgroupBroadcast(a[3], 4u);
    (*acc)[20] += b * subgroupBroadcast(a[0], 5u);
    (*acc)[21] += b * subgroupBroadcast(a[1], 5u);
    (*acc)[22] += b * subgroupBroadcast(a[2], 5u);
    (*acc)[23] += b * subgroupBroadcast(a[3], 5u);
    (*acc)[24] += b * subgroupBroadcast(a[0], 6u);
    (*acc)[25] += b * subgroupBroadcast(a[1], 6u);
    (*acc)[26] += b * subgroupBroadcast(a[2], 6u);
    (*acc)[27] += b * subgroupBroadcast(a[3], 6u);
    (*acc)[28] += b * subgroupBroadcast(a[0], 7u);
    (*acc)[29] += b * subgroupBroadcast(a[1], 7u);
    (*acc)[30] += b * subgroupBroadcast(a[2], 7u);
    (*acc)[31] += b * subgroupBroadcast(a[3], 7u);
}

// The same for LANES = 4: lane s holds rows 8 s .. 8 s + 7 as two blocks, lo (rows 8 s + i) and
// hi (rows 8 s + 4 + i).
fn accumulate_4(
    acc: ptr<function, array<vec4<f32>, 32>>,
    lo: mat4x4<f32>,
    hi: mat4x4<f32>,
    b: mat4x4<f32>,
) {
    (*acc)[0] += b * subgroupBroadcast(lo[0], 0u);
    (*acc)[1] += b * subgroupBroadcast(lo[1], 0u);
    (*acc)[2] += b * subgroupBroadcast(lo[2], 0u);
    (*acc)[3] += b * subgroupBroadcast(lo[3], 0u);
    (*acc)[4] += b * subgroupBroadcast(hi[0], 0u);
    (*acc)[5] += b * subgroupBroadcast(hi[1], 0u);
    (*acc)[6] += b * subgroupBroadcast(hi[2], 0u);
    (*acc)[7] += b * subgroupBroadcast(hi[3], 0u);
    (*acc)[8] += b * subgroupBroadcast(lo[0], 1u);
    (*acc)[9] += b * subgroupBroadcast(lo[1], 1u);
    (*acc)[10] += b * subgroupBroadcast(lo[2], 1u);
    (*acc)[11] += b * subgroupBroadcast(lo[3], 1u);
    (*acc)[12] += b * subgroupBroadcast(hi[0], 1u);
    (*acc)[13] += b * subgroupBroadcast(hi[1], 1u);
    (*acc)[14] += b * subgroupBroadcast(hi[2], 1u);
    (*acc)[15] += b * subgroupBroadcast(hi[3], 1u);
    (*acc)[16] += b * subgroupBroadcast(lo[0], 2u);
    (*acc)[17] += b * subgroupBroadcast(lo[1], 2u);
    (*acc)[18] += b * subgroupBroadcast(lo[2], 2u);
    (*acc)[19] += b * subgroupBroadcast(lo[3], 2u);
    (*acc)[20] += b * subgroupBroadcast(hi[0], 2u);
    (*acc)[21] += b * subgroupBroadcast(hi[1], 2u);
    (*acc)[22] += b * subgroupBroadcast(hi[2], 2u);
    (*acc)[23] += b * subgroupBroadcast(hi[3], 2u);
    (*acc)[24] += b * subgroupBroadcast(lo[0], 3u);
    (*acc)[25] += b * subgroupBroadcast(lo[1], 3u);
    (*acc)[26] += b * subgroupBroadcast(lo[2], 3u);
    (*acc)[27] += b * subgroupBroadcast(lo[3], 3u);
    (*acc)[28] += b * subgroupBroadcast(hi[0], 3u);
    (*acc)[29] += b * subgroupBroadcast(hi[1], 3u);
    (*acc)[30] += b * subgroupBroadcast(hi[2], 3u);
    (*acc)[31] += b * subgroupBroadcast(hi[3], 3u);
}

// The 32 rows of one tile, through put(). A loop, not 32 unrolled calls: unrolled, llvmpipe's
// JIT spent 13-18 s compiling each entry point (most of a first demo run's start), the loop
// about 1 s, at the same speed (BENCHMARKS.md).
fn store(base: u32, row0: u32, cols: vec4<u32>, acc: ptr<function, array<vec4<f32>, 32>>) {
    for (var i = 0u; i < 32u; i++) {
        put(base, row0 + i, cols, (*acc)[i]);
    }
}

// C[row, cols] = v (+ bias) (+ beta * C) as one vec4 in the product at `base`: the host
// guarantees the row stride, base and batch stride are multiples of 4, so a lane's 4 columns
// start on a vec4. Where n is not a multiple of 4, the lane whose vec4 crosses n writes the
// old values back past n (the row's padding, inside the binding, which no other product of a
// valid batch can own: the host checks it is bound; without a bias, as bias4 would be short).
fn put4(base: u32, row: u32, cols: vec4<u32>, v: vec4<f32>) {
    if row >= params.m || cols.x >= params.n {
        return;
    }
    let i = (base + row * params.ldc + cols.x) / 4u;
    var y = v;
    if (params.flags & 1u) != 0u {
        y += bias4[cols.x / 4u];
    }
    if cols.w < params.n {
        if params.beta != 0.0 {
            y += params.beta * c4[i];
        }
        c4[i] = y;
        return;
    }
    let old = c4[i];
    if params.beta != 0.0 {
        y += params.beta * old;
    }
    c4[i] = select(old, y, cols < vec4<u32>(params.n));
}

// The 32 rows of one tile, through put4(); a loop for the same reason as store().
fn store4(base: u32, row0: u32, cols: vec4<u32>, acc: ptr<function, array<vec4<f32>, 32>>) {
    for (var i = 0u; i < 32u; i++) {
        put4(base, row0 + i, cols, (*acc)[i]);
    }
}

// Where one lane works: its product's first elements in A, B and C, its tile's first row, its
// 4 columns of C, and whether the tile is real.
struct Place {
    a_base: u32,
    b_base: u32,
    c_base: u32,
    row0: u32,
    cols: vec4<u32>,
    live: bool,
}

fn place(gid: vec3<u32>, nwg: vec3<u32>, lane: u32) -> Place {
    let g = gid.x + gid.y * nwg.x * LANES;
    let col_tiles = (params.n + TILE_COLS - 1u) / TILE_COLS;
    let tiles = col_tiles * ((params.m + ROWS - 1u) / ROWS);
    // Spare subgroups of the last workgroup redo the last tile and write nothing: no early
    // return, so control flow stays uniform for the broadcasts.
    let t_all = min(g / LANES, tiles * params.batch - 1u);
    let p = t_all / tiles;
    let tile = t_all % tiles;
    let row0 = (tile / col_tiles) * ROWS;
    let cols = vec4<u32>((tile % col_tiles) * TILE_COLS + lane * 4u) + vec4<u32>(0u, 1u, 2u, 3u);
    return Place(
        params.a_off + p * params.a_batch,
        params.b_off + p * params.b_batch,
        params.c_off + p * params.c_batch,
        row0,
        cols,
        g / LANES < tiles * params.batch,
    );
}

@compute @workgroup_size(LANES)
fn matmul_subgroup(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let p = place(gid, nwg, lane);
    // Out-of-range rows and columns load the last valid one; put() drops their results. With
    // 4 lanes a lane's rows are two blocks of 4, `mine` and `mine_hi`.
    let q = vec4<u32>(0u, 1u, 2u, 3u);
    let last = vec4<u32>(params.m - 1u);
    let mine = min(vec4<u32>(p.row0 + lane * LANE_ROWS) + q, last);
    let mine_hi = min(vec4<u32>(p.row0 + lane * LANE_ROWS + 4u) + q, last);
    let cl = min(p.cols, vec4<u32>(params.n - 1u));

    var acc: array<vec4<f32>, 32>;
    let steps = params.k / 4u;
    for (var s = 0u; s < steps; s++) {
        let kq = vec4<u32>(s * 4u) + q;
        let fb = fetch_b(p.b_base, cl, kq);
        if LANES == 4u {
            accumulate_4(&acc, fetch_a(p.a_base, mine, kq), fetch_a(p.a_base, mine_hi, kq), fb);
        } else {
            accumulate(&acc, fetch_a(p.a_base, mine, kq), fb);
        }
    }
    if params.k % 4u != 0u {
        // Last partial step: clamp the k indices and zero the rows of A past k.
        let kq = vec4<u32>(steps * 4u) + q;
        let live = vec4<f32>(kq < vec4<u32>(params.k));
        let kc = min(kq, vec4<u32>(params.k - 1u));
        var fa = fetch_a(p.a_base, mine, kc);
        fa[0] *= live;
        fa[1] *= live;
        fa[2] *= live;
        fa[3] *= live;
        let fb = fetch_b(p.b_base, cl, kc);
        if LANES == 4u {
            var fh = fetch_a(p.a_base, mine_hi, kc);
            fh[0] *= live;
            fh[1] *= live;
            fh[2] *= live;
            fh[3] *= live;
            accumulate_4(&acc, fa, fh, fb);
        } else {
            accumulate(&acc, fa, fb);
        }
    }
    if p.live {
        store(p.c_base, p.row0, p.cols, &acc);
    }
}

// One lane's accumulators of matmul_subgroup's product, with vec4 loads: 4 times fewer load
// instructions. The host picks the entry points that call it only when both operands allow it
// (matmul.rs, Geometry::vec4): k > 0, offsets, row strides and batch strides that are multiples
// of 4, and for each operand either a contiguous length (k for A with TA = 0 and B with TB = 1,
// m for A with TA = 1, n for B with TB = 0) that is a multiple of 4 or a bound padding up to the
// next multiple of 4 after every row. Then every vec4 starts on a multiple of 4 and ends inside
// its row or its padding; a lane's 4 rows (4 columns) read as one vec4 along m (n) are clamped
// to the last whole vec4, and what they bring from past m (n) only reaches results that
// put() / put4() drop, while padding past k is zeroed before it is used.
fn product4(p: Place, lane: u32) -> array<vec4<f32>, 32> {
    let q = vec4<u32>(0u, 1u, 2u, 3u);
    let first = p.row0 + lane * LANE_ROWS;
    let last = vec4<u32>(params.m - 1u);
    let mine = min(vec4<u32>(first) + q, last);
    let mine_hi = min(vec4<u32>(first + 4u) + q, last);
    // The last whole vec4 of a row along m (n); past m (n) it reads the row's padding.
    let last4 = ((params.m + 3u) & ~3u) - 4u;
    let r0 = min(first, last4);
    let r0_hi = min(first + 4u, last4);
    let cl = min(p.cols, vec4<u32>(params.n - 1u));
    let c0 = min(p.cols.x, ((params.n + 3u) & ~3u) - 4u);
    let a4_base = p.a_base / 4u;
    let b4_base = p.b_base / 4u;

    var acc: array<vec4<f32>, 32>;
    let steps = params.k / 4u;
    for (var s = 0u; s < steps; s++) {
        let kq = vec4<u32>(s * 4u) + q;
        let fb = fetch_b4(b4_base, cl, c0, kq);
        if LANES == 4u {
            let hi = fetch_a4(a4_base, mine_hi, r0_hi, kq);
            accumulate_4(&acc, fetch_a4(a4_base, mine, r0, kq), hi, fb);
        } else {
            accumulate(&acc, fetch_a4(a4_base, mine, r0, kq), fb);
        }
    }
    if params.k % 4u != 0u {
        // Last partial step: clamped k indices where an operand is read across k (its rows are
        // k), the row's padding past k where it is read along k (kc.x / 4 is that vec4), and
        // both blocks zeroed past k by select, so padding garbage (even NaN) never enters.
        let kq = vec4<u32>(steps * 4u) + q;
        let live = kq < vec4<u32>(params.k);
        let kc = min(kq, vec4<u32>(params.k - 1u));
        var fa = fetch_a4(a4_base, mine, r0, kc);
        var fb = fetch_b4(b4_base, cl, c0, kc);
        let zero = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            fa[j] = select(zero, fa[j], live);
            fb[j] = select(zero, fb[j], live[j]);
        }
        if LANES == 4u {
            var fh = fetch_a4(a4_base, mine_hi, r0_hi, kc);
            for (var j = 0u; j < 4u; j++) {
                fh[j] = select(zero, fh[j], live);
            }
            accumulate_4(&acc, fa, fh, fb);
        } else {
            accumulate(&acc, fa, fb);
        }
    }
    return acc;
}

@compute @workgroup_size(LANES)
fn matmul_subgroup_vec4(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let p = place(gid, nwg, lane);
    var acc = product4(p, lane);
    if p.live {
        store(p.c_base, p.row0, p.cols, &acc);
    }
}

// matmul_subgroup_vec4 with vec4 stores (put4): the host also needs n, the row stride, first
// element and batch stride of C, and the bound lengths of C and the bias, in whole vec4s.
@compute @workgroup_size(LANES)
fn matmul_subgroup_vec4_store(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let p = place(gid, nwg, lane);
    var acc = product4(p, lane);
    if p.live {
        store4(p.c_base, p.row0, p.cols, &acc);
    }
}
