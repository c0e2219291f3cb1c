// Element-wise utilities shared by every kernel family. One invocation handles one element;
// grids past 65,535 workgroups arrive as 2-D and are linearised.

struct Params {
    n: u32,
    _pad0: u32,
    a: f32,
    b: f32,
}

const WG: u32 = 256u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

// y[i] = a (poisoning with NaN, zeroing, constant init).
@compute @workgroup_size(WG)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= params.n {
        return;
    }
    y[i] = params.a;
}

// y[i] = a * y[i] + b.
@compute @workgroup_size(WG)
fn affine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= params.n {
        return;
    }
    y[i] = params.a * y[i] + params.b;
}

@group(0) @binding(0) var<uniform> axpy_params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> z: array<f32>;

// z[i] += a * x[i].
@compute @workgroup_size(WG)
fn axpy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= axpy_params.n {
        return;
    }
    z[i] += axpy_params.a * x[i];
}
