// Portable matrix products (no optional feature): C[m, n] = op(A) op(B) (+ bias[n]) (+ beta * C).
// TA = 1 means A is stored [k, m]; TB = 1 means B is stored [n, k]; everything is row-major.
// Every operand is a strided view (row stride, first element), and one dispatch may compute a
// batch of equally shaped products at fixed distances (the attention heads); a dense product is
// the batch of one with strides k or m, n or k, and n.
//
// - matmul_tiled: the classic GPU kernel. A workgroup of 256 computes a 64 x 64 block of C
//   through workgroup-memory tiles of 64 x 16; one invocation computes 4 x 4 outputs strided
//   by 16 so neighbouring invocations touch neighbouring addresses.
// - matmul_register: for CPU adapters without subgroups (llvmpipe without the feature), where
//   workgroup memory and barriers are slow (SPEC.md section 9): one invocation computes a
//   16 x 4 register tile, k unrolled by 4, no workgroup memory.
// - column_sums: the bias gradient, sums of the rows of [rows, cols] in fixed row blocks, so the
//   result is deterministic (no float atomics).
//
// Params, TA/TB and the scalar operand bindings are in matmul_common.wgsl, put in front; the
// batch's products are workgroup z in matmul_tiled, and follow one another's tiles in
// matmul_register.

// First elements of product p in A, B and C.
fn bases(p: u32) -> vec3<u32> {
    return vec3<u32>(
        params.a_off + p * params.a_batch,
        params.b_off + p * params.b_batch,
        params.c_off + p * params.c_batch,
    );
}

// op(A)[row, kk] of the product at `base`, zero outside the matrix.
fn a_at(base: u32, row: u32, kk: u32) -> f32 {
    if row >= params.m || kk >= params.k {
        return 0.0;
    }
    if TA == 0u {
        return a[base + row * params.lda + kk];
    }
    return a[base + kk * params.lda + row];
}

// op(B)[kk, col] of the product at `base`, zero outside the matrix.
fn b_at(base: u32, kk: u32, col: u32) -> f32 {
    if kk >= params.k || col >= params.n {
        return 0.0;
    }
    if TB == 0u {
        return b[base + kk * params.ldb + col];
    }
    return b[base + col * params.ldb + kk];
}

// C[row, col] = v (+ bias) (+ beta * C) in the product at `base`, for an in-range element.
fn store(base: u32, row: u32, col: u32, v: f32) {
    let i = base + row * params.ldc + col;
    var y = v;
    if (params.flags & 1u) != 0u {
        y += bias[col];
    }
    if params.beta != 0.0 {
        y += params.beta * c[i];
    }
    c[i] = y;
}

// The four columns cols of one row, the in-range ones only.
fn put(base: u32, row: u32, cols: vec4<u32>, v: vec4<f32>) {
    if row >= params.m {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if cols[j] < params.n {
            store(base, row, cols[j], v[j]);
        }
    }
}

const TILE: u32 = 64u;
const TK: u32 = 16u;
const TILED_WG: u32 = 256u;

// Tiles of op(A) and op(B), stored k-major: as_[kk * TILE + row], bs[kk * TILE + col].
var<workgroup> as_: array<f32, 1024>;
var<workgroup> bs: array<f32, 1024>;

// One invocation: C[row0 + ty + 16 i, col0 + tx + 16 j] for i, j in 0..4, where the workgroup
// (wid.x, wid.y, wid.z) owns the 64 x 64 block at (64 wid.y, 64 wid.x) of product wid.z.
@compute @workgroup_size(TILED_WG)
fn matmul_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let row0 = wid.y * TILE;
    let col0 = wid.x * TILE;
    let base = bases(wid.z);
    let tx = t % 16u;
    let ty = t / 16u;
    var acc: array<vec4<f32>, 4>;
    let steps = (params.k + TK - 1u) / TK;
    for (var s = 0u; s < steps; s++) {
        let k0 = s * TK;
        // 1024 elements per tile, 4 per invocation; consecutive invocations read consecutive
        // addresses whichever way the operand is stored.
        for (var p = 0u; p < 4u; p++) {
            let e = t + p * TILED_WG;
            var ar = e / TK;
            var ak = e % TK;
            if TA != 0u {
                ar = e % TILE;
                ak = e / TILE;
            }
            as_[ak * TILE + ar] = a_at(base.x, row0 + ar, k0 + ak);
            var bc = e % TILE;
            var bk = e / TILE;
            if TB != 0u {
                bc = e / TK;
                bk = e % TK;
            }
            bs[bk * TILE + bc] = b_at(base.y, k0 + bk, col0 + bc);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let bv = vec4<f32>(
                bs[kk * TILE + tx],
                bs[kk * TILE + tx + 16u],
                bs[kk * TILE + tx + 32u],
                bs[kk * TILE + tx + 48u],
            );
            for (var i = 0u; i < 4u; i++) {
                acc[i] += as_[kk * TILE + ty + 16u * i] * bv;
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + ty + 16u * i;
        if row < params.m {
            for (var j = 0u; j < 4u; j++) {
                let col = col0 + tx + 16u * j;
                if col < params.n {
                    store(base.z, row, col, acc[i][j]);
                }
            }
        }
    }
}

const REG_WG: u32 = 64u;
const REG_ROWS: u32 = 16u;

// Rows r[0..4] of op(A) at the four k indices kq (unguarded) of the product at `base`:
// column i is row r[i].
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
    let s = vec4<u32>(base) + kq * params.lda;
    return transpose(mat4x4<f32>(
        vec4<f32>(a[s.x + r.x], a[s.x + r.y], a[s.x + r.z], a[s.x + r.w]),
        vec4<f32>(a[s.y + r.x], a[s.y + r.y], a[s.y + r.z], a[s.y + r.w]),
        vec4<f32>(a[s.z + r.x], a[s.z + r.y], a[s.z + r.z], a[s.z + r.w]),
        vec4<f32>(a[s.w + r.x], a[s.w + r.y], a[s.w + r.z], a[s.w + r.w]),
    ));
}

// Columns cols[0..4] of op(B) at the four k indices kq (unguarded) of the product at `base`:
// column q is row kq[q].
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
    let s = vec4<u32>(base) + cols * params.ldb;
    return transpose(mat4x4<f32>(
        vec4<f32>(b[s.x + kq.x], b[s.x + kq.y], b[s.x + kq.z], b[s.x + kq.w]),
        vec4<f32>(b[s.y + kq.x], b[s.y + kq.y], b[s.y + kq.z], b[s.y + kq.w]),
        vec4<f32>(b[s.z + kq.x], b[s.z + kq.y], b[s.z + kq.z], b[s.z + kq.w]),
        vec4<f32>(b[s.w + kq.x], b[s.w + kq.y], b[s.w + kq.z], b[s.w + kq.w]),
    ));
}

// acc[4 g + i] += row i of block g x B-block. Unrolled so acc stays in registers.
fn accumulate(
    acc: ptr<function, array<vec4<f32>, 16>>,
    a0: mat4x4<f32>,
    a1: mat4x4<f32>,
    a2: mat4x4<f32>,
    a3: mat4x4<f32>,
    b: mat4x4<f32>,
) {
    (*acc)[0] += b * a0[0];
    (*acc)[1] += b * a0[1];
    (*acc)[2] += b * a0[2];
    (*acc)[3] += b * a0[3];
    (*acc)[4] += b * a1[0];
    (*acc)[5] += b * a1[1];
    (*acc)[6] += b * a1[2];
    (*acc)[7] += b * a1[3];
    (*acc)[8] += b * a2[0];
    (*acc)[9] += b * a2[1];
    (*acc)[10] += b * a2[2];
    (*acc)[11] += b * a2[3];
    (*acc)[12] += b * a3[0];
    (*acc)[13] += b * a3[1];
    (*acc)[14] += b * a3[2];
    (*acc)[15] += b * a3[3];
}

// One invocation: C[row0 .. row0 + 16, col0 .. col0 + 4] of one product; invocations run along
// columns first, then rows, then the products of the batch.
@compute @workgroup_size(REG_WG)
fn matmul_register(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = gid.x + gid.y * nwg.x * REG_WG;
    let col_tiles = (params.n + 3u) / 4u;
    let tiles = col_tiles * ((params.m + REG_ROWS - 1u) / REG_ROWS);
    if g >= tiles * params.batch {
        return;
    }
    let base = bases(g / tiles);
    let tile = g % tiles;
    let row0 = (tile / col_tiles) * REG_ROWS;
    let cols = vec4<u32>((tile % col_tiles) * 4u) + vec4<u32>(0u, 1u, 2u, 3u);
    // Out-of-range rows and columns load the last valid one; put() drops their results.
    let last = vec4<u32>(params.m - 1u);
    let q = vec4<u32>(0u, 1u, 2u, 3u);
    let r0 = min(vec4<u32>(row0) + q, last);
    let r1 = min(vec4<u32>(row0 + 4u) + q, last);
    let r2 = min(vec4<u32>(row0 + 8u) + q, last);
    let r3 = min(vec4<u32>(row0 + 12u) + q, last);
    let cl = min(cols, vec4<u32>(params.n - 1u));

    var acc: array<vec4<f32>, 16>;
    let steps = params.k / 4u;
    for (var s = 0u; s < steps; s++) {
        let kq = vec4<u32>(s * 4u) + q;
        accumulate(&acc, fetch_a(base.x, r0, kq), fetch_a(base.x, r1, kq), fetch_a(base.x, r2, kq), fetch_a(base.x, r3, kq), fetch_b(base.y, cl, kq));
    }
    if params.k % 4u != 0u {
        // Last partial step: clamp the k indices and zero the B rows past k.
        let kq = vec4<u32>(steps * 4u) + q;
        let live = vec4<f32>(kq < vec4<u32>(params.k));
        var fb = fetch_b(base.y, cl, min(kq, vec4<u32>(params.k - 1u)));
        fb[0] *= live.x;
        fb[1] *= live.y;
        fb[2] *= live.z;
        fb[3] *= live.w;
        let kc = min(kq, vec4<u32>(params.k - 1u));
        accumulate(&acc, fetch_a(base.x, r0, kc), fetch_a(base.x, r1, kc), fetch_a(base.x, r2, kc), fetch_a(base.x, r3, kc), fb);
    }

    // A loop, not 16 unrolled calls: unrolled, llvmpipe's JIT took 10 s to compile this entry
    // point, the loop about 1 s, at the same speed (BENCHMARKS.md).
    for (var i = 0u; i < REG_ROWS; i++) {
        put(base.z, row0 + i, cols, acc[i]);
    }
}

struct SumParams {
    rows: u32,
    cols: u32,
    // rows per block: invocation (block, col) sums rows [block * span, (block + 1) * span)
    span: u32,
    _pad0: u32,
    // out = sum + beta * out when beta != 0
    beta: f32,
    _pad1: u32,
    _pad2: u32,
    _pad3: u32,
}

const SUM_WG: u32 = 64u;

@group(0) @binding(0) var<uniform> sums: SumParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

// One invocation: out[block * cols + col] = sum of x[row, col] over the rows of its block.
@compute @workgroup_size(SUM_WG)
fn column_sums(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = gid.x + gid.y * nwg.x * SUM_WG;
    // At least one block, so zero rows still write zeros (or beta * out).
    let blocks = max(1u, (sums.rows + sums.span - 1u) / sums.span);
    if g >= blocks * sums.cols {
        return;
    }
    let col = g % sums.cols;
    let block = g / sums.cols;
    let end = min(sums.rows, (block + 1u) * sums.span);
    var acc = 0.0;
    for (var row = block * sums.span; row < end; row++) {
        acc += x[row * sums.cols + col];
    }
    let i = block * sums.cols + col;
    if sums.beta != 0.0 {
        acc += sums.beta * out[i];
    }
    out[i] = acc;
}
