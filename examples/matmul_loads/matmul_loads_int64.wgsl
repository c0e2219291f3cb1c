// mm_u64_bt of matmul_loads.wgsl, appended to it only where the adapter has 64-bit
// integers (wgpu's SHADER_INT64): B stored [n, k], both operands read as vec4<u64>, 8 floats a
// lane-load, each step of 8 along k two steps of the shared tile. The low half of a u64 is the
// earlier float (little-endian); as A and B are unpacked alike along k, a swapped order would
// permute k in both and leave the product unchanged, so the check cannot see the order.

@group(0) @binding(6) var<storage, read> a8: array<vec4<u64>>;
@group(0) @binding(7) var<storage, read> b8: array<vec4<u64>>;

fn lo4(x: vec4<u64>) -> vec4<f32> {
    return vec4<f32>(
        bitcast<f32>(u32(x.x & 0xFFFFFFFFlu)), bitcast<f32>(u32(x.x >> 32u)),
        bitcast<f32>(u32(x.y & 0xFFFFFFFFlu)), bitcast<f32>(u32(x.y >> 32u)),
    );
}
fn hi4(x: vec4<u64>) -> vec4<f32> {
    return vec4<f32>(
        bitcast<f32>(u32(x.z & 0xFFFFFFFFlu)), bitcast<f32>(u32(x.z >> 32u)),
        bitcast<f32>(u32(x.w & 0xFFFFFFFFlu)), bitcast<f32>(u32(x.w >> 32u)),
    );
}

@compute @workgroup_size(8)
fn mm_u64_bt(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let t = tile(wg.x, lane);
    let ld8 = p.k / 8u;
    var acc: array<vec4<f32>, 32>;
    for (var s = 0u; s < p.k / 8u; s++) {
        let sa = t.rows * ld8 + vec4<u32>(s);
        let x0 = a8[sa.x];
        let x1 = a8[sa.y];
        let x2 = a8[sa.z];
        let x3 = a8[sa.w];
        let sb = t.cols * ld8 + vec4<u32>(s);
        let y0 = b8[sb.x];
        let y1 = b8[sb.y];
        let y2 = b8[sb.z];
        let y3 = b8[sb.w];
        accumulate(&acc, mat4x4<f32>(lo4(x0), lo4(x1), lo4(x2), lo4(x3)),
            transpose(mat4x4<f32>(lo4(y0), lo4(y1), lo4(y2), lo4(y3))));
        accumulate(&acc, mat4x4<f32>(hi4(x0), hi4(x1), hi4(x2), hi4(x3)),
            transpose(mat4x4<f32>(hi4(y0), hi4(y1), hi4(y2), hi4(y3))));
    }
    store(t.row0, t.c0, &acc);
}
