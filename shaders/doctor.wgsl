// Self-tests for `aegis doctor` and the test suite.
//
// known_values: one invocation computes out[i] = 2 * x[i] + i for one element.
// loop_count:   one invocation runs a data-dependent loop of `n` trips and records how many
//               trips it made and a checksum, so a driver that cuts loops short is caught.

struct Params {
    n: u32,
    seed: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn known_values(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if i >= params.n {
        return;
    }
    out[i] = 2.0 * x[i] + f32(i);
}

@group(0) @binding(0) var<uniform> loop_params: Params;
@group(0) @binding(1) var<storage, read_write> loop_out: array<u32>;

@compute @workgroup_size(1)
fn loop_count() {
    var trips = 0u;
    var acc = loop_params.seed;
    for (var i = 0u; i < loop_params.n; i++) {
        // An LCG step the compiler cannot fold away; the host replays it.
        acc = acc * 1664525u + 1013904223u;
        trips += 1u;
    }
    loop_out[0] = trips;
    loop_out[1] = acc;
}
