// The operand loads of the subgroup matrix product on llvmpipe, isolated (main.rs beside it;
// BENCHMARKS.md, "Matrix products"). Every entry point is the 32 x 32 subgroup tile of
// shaders/matmul_subgroup.wgsl (32 rows x 4 columns a lane, rows of A shared by subgroupBroadcast,
// k in steps of 4) on dense operands, m and n multiples of 32, k of 8, subgroups of 8, and
// differs only in how A and B reach the registers:
// - mm_storage: vec4 storage loads, A [m, k], B [k, n]: the production kernel's loop for TA = TB
//   = 0, without its clamps for ragged edges, batches, bias and beta (which the host's check
//   and the timings show cost nothing measurable at these shapes);
// - mm_l1: the same loads with the k index wrapped into the first 16, so each lane reads the
//   same 64 bytes of its rows again and again (what the loads cost when the data is near);
// - mm_uniform: mm_l1's pattern from uniform buffers, which llvmpipe gathers without a branch
//   per lane (64 KiB at most there, so not a product);
// - mm_texture: textureLoad from rgba32float textures (A [m, k / 4], B [k, n / 4] texels);
// - mm_storage_bt: B stored [n, k], read as vec4<f32> along k;
// - mm_u64_bt (matmul_loads_int64.wgsl, appended where the adapter has 64-bit integers): the
//   same read as vec4<u64>, so each lane-load brings twice the data;
// - mm_noload: the operands loaded once before the loop and rotated in registers every step,
//   so nothing is loop-invariant (the arithmetic and accumulator spills alone; not a product).
struct P { m: u32, k: u32, n: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> c4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(4) var ta: texture_2d<f32>;
@group(0) @binding(5) var tb: texture_2d<f32>;

// accumulate() is not here: source.rs beside this file puts the production kernel's own, from
// shaders/matmul_subgroup.wgsl, in front of this file, so the tiles do exactly its arithmetic.

fn store(row0: u32, c0: u32, acc: ptr<function, array<vec4<f32>, 32>>) {
    for (var i = 0u; i < 32u; i++) {
        c4[((row0 + i) * p.n + c0) / 4u] = (*acc)[i];
    }
}

// Where one lane works: its tile's first row and its first column of C, the 4 rows of A it
// loads (and broadcasts to the other lanes) and its 4 columns. Tiles run along n first.
struct Tile {
    row0: u32,
    c0: u32,
    rows: vec4<u32>,
    cols: vec4<u32>,
}

fn tile(wg: u32, lane: u32) -> Tile {
    let col_tiles = p.n / 32u;
    let row0 = (wg / col_tiles) * 32u;
    let c0 = (wg % col_tiles) * 32u + lane * 4u;
    let q = vec4<u32>(0u, 1u, 2u, 3u);
    return Tile(row0, c0, vec4<u32>(row0 + lane * 4u) + q, vec4<u32>(c0) + q);
}

@compute @workgroup_size(8)
fn mm_storage(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let lda4 = p.k / 4u;
    let ldb4 = p.n / 4u;
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 4u; s++) {
        let sa = t.rows * lda4 + vec4<u32>(s);
        let a = mat4x4<f32>(a4[sa.x], a4[sa.y], a4[sa.z], a4[sa.w]);
        let sb = (vec4<u32>(s * 4u) + vec4<u32>(0u, 1u, 2u, 3u)) * ldb4 + vec4<u32>(t.c0 / 4u);
        let b = mat4x4<f32>(b4[sb.x], b4[sb.y], b4[sb.z], b4[sb.w]);
        accumulate(&acc, a, b);
    }
    store(t.row0, t.c0, &acc);
}

@compute @workgroup_size(8)
fn mm_texture(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let r = i32(t.rows.x);
    let cx = i32(t.c0 / 4u);
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 4u; s++) {
        let x = i32(s);
        let a = mat4x4<f32>(
            textureLoad(ta, vec2<i32>(x, r), 0),
            textureLoad(ta, vec2<i32>(x, r + 1), 0),
            textureLoad(ta, vec2<i32>(x, r + 2), 0),
            textureLoad(ta, vec2<i32>(x, r + 3), 0),
        );
        let y = i32(s * 4u);
        let b = mat4x4<f32>(
            textureLoad(tb, vec2<i32>(cx, y), 0),
            textureLoad(tb, vec2<i32>(cx, y + 1), 0),
            textureLoad(tb, vec2<i32>(cx, y + 2), 0),
            textureLoad(tb, vec2<i32>(cx, y + 3), 0),
        );
        accumulate(&acc, a, b);
    }
    store(t.row0, t.c0, &acc);
}

@compute @workgroup_size(8)
fn mm_noload(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let lda4 = p.k / 4u;
    let ldb4 = p.n / 4u;
    var acc: array<vec4<f32>, 32>;
    let sa = t.rows * lda4;
    var a = mat4x4<f32>(a4[sa.x], a4[sa.y], a4[sa.z], a4[sa.w]);
    let sb = vec4<u32>(0u, 1u, 2u, 3u) * ldb4 + vec4<u32>(t.c0 / 4u);
    var b = mat4x4<f32>(b4[sb.x], b4[sb.y], b4[sb.z], b4[sb.w]);
    for (var s = 0u; s < p.k / 4u; s++) {
        accumulate(&acc, a, b);
        a = mat4x4<f32>(a[1].yzwx, a[2].yzwx, a[3].yzwx, a[0].yzwx);
        b = mat4x4<f32>(b[1].wxyz, b[2].wxyz, b[3].wxyz, b[0].wxyz);
    }
    store(t.row0, t.c0, &acc);
}

// B^T stored [n, k] (viewed as b4: vec4 along k), A [m, k].
@compute @workgroup_size(8)
fn mm_storage_bt(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let ld4 = p.k / 4u;
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 4u; s++) {
        let sa = t.rows * ld4 + vec4<u32>(s);
        let a = mat4x4<f32>(a4[sa.x], a4[sa.y], a4[sa.z], a4[sa.w]);
        let sb = t.cols * ld4 + vec4<u32>(s);
        let b = transpose(mat4x4<f32>(b4[sb.x], b4[sb.y], b4[sb.z], b4[sb.w]));
        accumulate(&acc, a, b);
    }
    store(t.row0, t.c0, &acc);
}

// mm_storage with the k index wrapped into the first 16: each lane rereads 64 bytes of each row.
@compute @workgroup_size(8)
fn mm_l1(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let lda4 = p.k / 4u;
    let ldb4 = p.n / 4u;
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 4u; s++) {
        let w = s & 3u;
        let sa = t.rows * lda4 + vec4<u32>(w);
        let a = mat4x4<f32>(a4[sa.x], a4[sa.y], a4[sa.z], a4[sa.w]);
        let sb = (vec4<u32>(w * 4u) + vec4<u32>(0u, 1u, 2u, 3u)) * ldb4 + vec4<u32>(t.c0 / 4u);
        let b = mat4x4<f32>(b4[sb.x], b4[sb.y], b4[sb.z], b4[sb.w]);
        accumulate(&acc, a, b);
    }
    store(t.row0, t.c0, &acc);
}

// Uniform buffers of lavapipe's largest size, 64 KiB: the first 16,384 floats of A and of B,
// read as 16 k values of 1024 rows and 16 rows of 1024 columns (only the access pattern matters).
@group(0) @binding(8) var<uniform> au: array<vec4<f32>, 4096>;
@group(0) @binding(9) var<uniform> bu: array<vec4<f32>, 4096>;

// mm_l1's pattern with both operands from uniform buffers, whose loads llvmpipe gathers without
// a branch per lane (rows and columns wrapped at 1024; not a product).
@compute @workgroup_size(8)
fn mm_uniform(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 4u; s++) {
        let w = s & 3u;
        let sa = (t.rows & vec4<u32>(1023u)) * 4u + vec4<u32>(w);
        let a = mat4x4<f32>(au[sa.x], au[sa.y], au[sa.z], au[sa.w]);
        let sb = (vec4<u32>(w * 4u) + vec4<u32>(0u, 1u, 2u, 3u)) * 256u + vec4<u32>((t.c0 / 4u) & 255u);
        let b = mat4x4<f32>(bu[sb.x], bu[sb.y], bu[sb.z], bu[sb.w]);
        accumulate(&acc, a, b);
    }
    store(t.row0, t.c0, &acc);
}
