// Self-test of the subgroup builtins aegis uses (needs Features::SUBGROUP).
// One invocation writes: out[4i] = subgroupBroadcast(x, 0) of its subgroup, out[4i+1] = the
// subgroup sum of x, out[4i+2] = its lane index, out[4i+3] = the subgroup size.

struct Params {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn subgroup_check(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_size) size: u32,
) {
    let i = gid.x;
    // Every lane takes part in the subgroup ops; only in-range lanes write.
    let v = select(0.0, x[min(i, params.n - 1u)], i < params.n);
    let first = subgroupBroadcast(v, 0u);
    let sum = subgroupAdd(v);
    if i >= params.n {
        return;
    }
    out[4u * i] = first;
    out[4u * i + 1u] = sum;
    out[4u * i + 2u] = f32(lane);
    out[4u * i + 3u] = f32(size);
}
