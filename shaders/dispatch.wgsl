// Indirect dispatch arguments from a count that lives on the device (Recorder::dispatch_counted):
// the workgroups that cover rows [base, base + len) of the count[0] rows that exist. A kernel over
// a device-counted set (a pyramid level, sized by its capacity on the host) then runs only the
// workgroups that hold rows. That matters on llvmpipe, which hands each worker thread one
// contiguous run of a dispatch's workgroups: a dispatch sized to the capacity put every real row
// on the first thread and left the others the empty tail.

struct Params {
    base: u32,
    len: u32,
    per_group: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> count: array<u32>;
@group(0) @binding(2) var<storage, read_write> args: array<u32>;

@compute @workgroup_size(1)
fn counted_groups() {
    let n = count[0];
    let rows = min(n - min(n, params.base), params.len);
    args[0] = (rows + params.per_group - 1u) / params.per_group;
    args[1] = 1u;
    args[2] = 1u;
}
