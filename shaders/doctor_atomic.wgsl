// Self-test of float atomics (needs Features::SHADER_FLOAT32_ATOMIC): every invocation adds
// x[i] to one accumulator.

struct Params {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> acc: array<atomic<f32>>;

@compute @workgroup_size(WG)
fn atomic_sum(@builtin(global_invocation_id) gid: vec3<u32>) {
    if gid.x >= params.n {
        return;
    }
    atomicAdd(&acc[0], x[gid.x]);
}
