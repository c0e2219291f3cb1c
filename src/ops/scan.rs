//! Exclusive prefix sums and the stable LSD radix sort of `(u64 key, u32 value)` pairs
//! (`shaders/scan.wgsl`). Both are O(n), deterministic, and use no float atomics.

use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::Result;

const BLOCK: usize = 256;
const SINGLE: usize = 1024;

const REDUCE: Kernel = Kernel {
    shader: Shader::Scan,
    entry: "scan_reduce",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 8,
};
const APPLY: Kernel = Kernel {
    shader: Shader::Scan,
    entry: "scan_apply",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 8,
};
const SINGLE_SCAN: Kernel = Kernel {
    shader: Shader::Scan,
    entry: "scan_single",
    bindings: &[Access::Uniform, Access::ReadWrite, Access::ReadWrite],
    workgroup: 1,
};
const HIST: Kernel = Kernel {
    shader: Shader::Scan,
    entry: "radix_hist",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    workgroup: 8,
};
const SCATTER: Kernel = Kernel {
    shader: Shader::Scan,
    entry: "radix_scatter",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    workgroup: 8,
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScanParams {
    n: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SortParams {
    cap: u32,
    tiles: u32,
    shift: u32,
    _pad: u32,
}

/// Record an exclusive scan of the first `n` elements of `data` (u32) in place; the sum of all
/// of them is written to `total[0]`.
pub fn exclusive_scan(r: &mut Recorder<'_>, data: &Tensor, n: usize, total: &Tensor) -> Result<()> {
    let p = ScanParams {
        n: n as u32,
        _pad: [0; 3],
    };
    if n <= SINGLE {
        return r.dispatch(&SINGLE_SCAN, &[], &p, &[data.bind(), total.bind()], 1);
    }
    let blocks = n.div_ceil(BLOCK);
    let sums = r.gpu().zeros(&[blocks], DType::U32)?;
    r.dispatch(&REDUCE, &[], &p, &[data.bind(), sums.bind()], blocks as u32)?;
    exclusive_scan(r, &sums, blocks, total)?;
    r.dispatch(&APPLY, &[], &p, &[sums.bind(), data.bind()], blocks as u32)
}

/// Keys and values being sorted: `hi:lo` is the 64-bit key.
#[derive(Clone, Debug)]
pub struct SortPairs {
    /// Low 32 bits of each key.
    pub lo: Tensor,
    /// High 32 bits of each key.
    pub hi: Tensor,
    /// The payload.
    pub val: Tensor,
}

/// Record a stable ascending sort of the first `count[0]` (at most `cap`) pairs. `lo_bits` and
/// `hi_bits` are how many low bits of the low and high words can be non-zero (at most 32; one
/// 8-bit pass per started byte, so a bound known on the host saves whole passes). Returns the
/// sorted pairs (new tensors; the inputs are scratch afterwards, or returned as they are when no
/// pass is needed).
pub fn radix_sort(
    r: &mut Recorder<'_>,
    count: &Tensor,
    cap: usize,
    pairs: SortPairs,
    lo_bits: u32,
    hi_bits: u32,
) -> Result<SortPairs> {
    let lo_passes = lo_bits.min(32).div_ceil(8);
    let hi_passes = hi_bits.min(32).div_ceil(8);
    if lo_passes + hi_passes == 0 {
        return Ok(pairs);
    }
    let gpu = r.gpu();
    let tiles = cap.div_ceil(BLOCK).max(1);
    let hist = gpu.zeros(&[256 * tiles], DType::U32)?;
    let total = gpu.zeros(&[1], DType::U32)?;
    let mut src = pairs;
    let mut dst = SortPairs {
        lo: gpu.zeros(&[cap.max(1)], DType::U32)?,
        hi: gpu.zeros(&[cap.max(1)], DType::U32)?,
        val: gpu.zeros(&[cap.max(1)], DType::U32)?,
    };
    let shifts = (0..lo_passes)
        .map(|k| 8 * k)
        .chain((0..hi_passes).map(|k| 32 + 8 * k));
    for shift in shifts {
        let p = SortParams {
            cap: cap as u32,
            tiles: tiles as u32,
            shift,
            _pad: 0,
        };
        r.dispatch(
            &HIST,
            &[],
            &p,
            &[count.bind(), src.lo.bind(), src.hi.bind(), hist.bind()],
            tiles as u32,
        )?;
        exclusive_scan(r, &hist, 256 * tiles, &total)?;
        r.dispatch(
            &SCATTER,
            &[],
            &p,
            &[
                count.bind(),
                hist.bind(),
                src.lo.bind(),
                src.hi.bind(),
                src.val.bind(),
                dst.lo.bind(),
                dst.hi.bind(),
                dst.val.bind(),
            ],
            tiles as u32,
        )?;
        std::mem::swap(&mut src, &mut dst);
    }
    Ok(src)
}
