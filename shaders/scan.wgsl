// Exclusive prefix sums and a stable LSD radix sort of (64-bit key, u32 value) pairs, built
// for lavapipe: one invocation walks one block of 256 elements sequentially (no workgroup
// memory, no barriers), so every loop is bounded by 256 and results are deterministic.

// Workgroups of 8 invocations, one 256-bit SIMD group on llvmpipe: a workgroup covers 2,048
// elements, so a level of 20k points spreads over ten workgroups and both of llvmpipe's threads
// (64 made one to four workgroups a level, one thread's work). GPUs run these few invocations in
// one wave either way.
const WG: u32 = 8u;
const BLOCK: u32 = 256u;

struct ScanParams {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> sp: ScanParams;
@group(0) @binding(1) var<storage, read> scan_in: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

// One invocation: the sum of block b of scan_in.
@compute @workgroup_size(WG)
fn scan_reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * WG;
    let start = b * BLOCK;
    if start >= sp.n {
        return;
    }
    let end = min(start + BLOCK, sp.n);
    var s = 0u;
    for (var i = start; i < end; i++) {
        s += scan_in[i];
    }
    block_sums[b] = s;
}

@group(0) @binding(0) var<uniform> ap: ScanParams;
@group(0) @binding(1) var<storage, read> block_offsets: array<u32>;
@group(0) @binding(2) var<storage, read_write> scan_data: array<u32>;

// One invocation: exclusive scan of block b in place, starting from its block offset.
@compute @workgroup_size(WG)
fn scan_apply(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * WG;
    let start = b * BLOCK;
    if start >= ap.n {
        return;
    }
    let end = min(start + BLOCK, ap.n);
    var run = block_offsets[b];
    for (var i = start; i < end; i++) {
        let v = scan_data[i];
        scan_data[i] = run;
        run += v;
    }
}

@group(0) @binding(0) var<uniform> lp: ScanParams;
@group(0) @binding(1) var<storage, read_write> small: array<u32>;
@group(0) @binding(2) var<storage, read_write> small_total: array<u32>;

// A single invocation: exclusive scan of up to 1,024 elements in place; the total goes to
// small_total[0].
@compute @workgroup_size(1)
fn scan_single() {
    var run = 0u;
    for (var i = 0u; i < min(lp.n, 1024u); i++) {
        let v = small[i];
        small[i] = run;
        run += v;
    }
    small_total[0] = run;
}

struct SortParams {
    // Capacity in elements and the number of 256-element tiles it makes.
    cap: u32,
    tiles: u32,
    // Bit position of this pass's 8-bit digit in the 64-bit key (0, 8, ..., 56).
    shift: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> hp: SortParams;
@group(0) @binding(1) var<storage, read> count: array<u32>;
@group(0) @binding(2) var<storage, read> hkey_lo: array<u32>;
@group(0) @binding(3) var<storage, read> hkey_hi: array<u32>;
@group(0) @binding(4) var<storage, read_write> hist: array<u32>;

fn digit(lo: u32, hi: u32, shift: u32) -> u32 {
    if shift < 32u {
        return (lo >> shift) & 255u;
    }
    return (hi >> (shift - 32u)) & 255u;
}

// One invocation: the digit histogram of tile t, stored digit-major (hist[d * tiles + t]) so
// that one exclusive scan of hist gives every (digit, tile) its first output slot.
@compute @workgroup_size(WG)
fn radix_hist(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * WG;
    if t >= hp.tiles {
        return;
    }
    var counts: array<u32, 256>;
    for (var d = 0u; d < 256u; d++) {
        counts[d] = 0u;
    }
    let n = min(count[0], hp.cap);
    let start = t * BLOCK;
    let end = min(start + BLOCK, n);
    for (var i = start; i < end; i++) {
        let d = digit(hkey_lo[i], hkey_hi[i], hp.shift);
        counts[d] += 1u;
    }
    for (var d = 0u; d < 256u; d++) {
        hist[d * hp.tiles + t] = counts[d];
    }
}

@group(0) @binding(0) var<uniform> xp: SortParams;
@group(0) @binding(1) var<storage, read> xcount: array<u32>;
@group(0) @binding(2) var<storage, read> xhist: array<u32>;
@group(0) @binding(3) var<storage, read> in_lo: array<u32>;
@group(0) @binding(4) var<storage, read> in_hi: array<u32>;
@group(0) @binding(5) var<storage, read> in_val: array<u32>;
@group(0) @binding(6) var<storage, read_write> out_lo: array<u32>;
@group(0) @binding(7) var<storage, read_write> out_hi: array<u32>;
@group(0) @binding(8) var<storage, read_write> out_val: array<u32>;

// One invocation: scatter tile t in order, so equal digits keep their order (stable).
@compute @workgroup_size(WG)
fn radix_scatter(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * WG;
    if t >= xp.tiles {
        return;
    }
    var seen: array<u32, 256>;
    for (var d = 0u; d < 256u; d++) {
        seen[d] = 0u;
    }
    let n = min(xcount[0], xp.cap);
    let start = t * BLOCK;
    let end = min(start + BLOCK, n);
    for (var i = start; i < end; i++) {
        let lo = in_lo[i];
        let hi = in_hi[i];
        let d = digit(lo, hi, xp.shift);
        let pos = xhist[d * xp.tiles + t] + seen[d];
        seen[d] += 1u;
        out_lo[pos] = lo;
        out_hi[pos] = hi;
        out_val[pos] = in_val[i];
    }
}
