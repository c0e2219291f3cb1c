//! Grid subsampling on the device (`shaders/voxel.wgsl`), KPConv semantics with a defined
//! output order (ascending voxel key per cloud), and the per-cloud cell grids that the radius
//! search reuses. The CPU reference is [`crate::cpu::voxel`].

use crate::gpu::{Access, DType, Gpu, Kernel, Recorder, Shader, Tensor};
use crate::ops::scan::{exclusive_scan, radix_sort, SortPairs};
use crate::{Error, Result};

/// Stacked clouds on the device. The number of points is a device value (`count[0]`), so a
/// level computed on the device feeds the next without a readback; buffers hold `cap` points.
#[derive(Clone, Debug)]
pub struct Points {
    /// Capacity in points.
    pub cap: usize,
    /// Number of clouds in the stack.
    pub clouds: usize,
    /// `[1]` u32: the number of points.
    pub count: Tensor,
    /// `[cap * 3]` f32: x y z per point.
    pub xyz: Tensor,
    /// `[cap]` u32: the cloud of each point (clouds are contiguous, in order).
    pub cloud: Tensor,
    /// `[clouds]` u32: points per cloud.
    pub lengths: Tensor,
    /// A host-known upper bound on every cloud's bounding-box size per axis (metres), when
    /// known: grids, sorts and output buffers are then sized without a readback (sort keys
    /// need fewer bits, a coarse level needs fewer slots). Subsampled levels inherit it, since
    /// barycentres stay inside the box.
    pub extent: Option<[f32; 3]>,
}

/// The largest bounding-box size per axis over the clouds of `points` (`None` when a
/// coordinate is not finite).
fn host_extent(points: &[[f32; 3]], lengths: &[usize]) -> Option<[f32; 3]> {
    let mut out = [0f32; 3];
    let mut start = 0;
    for &l in lengths {
        let cloud = &points[start..start + l];
        start += l;
        for a in 0..3 {
            let (lo, hi) = cloud.iter().fold((f32::MAX, f32::MIN), |(lo, hi), p| {
                (lo.min(p[a]), hi.max(p[a]))
            });
            if l > 0 {
                out[a] = out[a].max(hi - lo);
            }
        }
    }
    let finite = points.iter().flatten().all(|v| v.is_finite());
    finite.then_some(out)
}

impl Points {
    /// Upload stacked clouds: `points` holds `lengths[b]` points of cloud b in turn.
    pub fn upload(gpu: &Gpu, points: &[[f32; 3]], lengths: &[usize]) -> Result<Points> {
        let n: usize = lengths.iter().sum();
        if n != points.len() {
            return Err(Error::Invalid(format!(
                "{} points but the cloud lengths add up to {n}",
                points.len()
            )));
        }
        let cloud: Vec<u32> = lengths
            .iter()
            .enumerate()
            .flat_map(|(b, &l)| std::iter::repeat_n(b as u32, l))
            .collect();
        let lens: Vec<u32> = lengths.iter().map(|&l| l as u32).collect();
        Ok(Points {
            cap: n,
            clouds: lengths.len(),
            count: gpu.upload(&[n as u32], &[1])?,
            xyz: gpu.upload(bytemuck::cast_slice::<[f32; 3], f32>(points), &[n * 3])?,
            cloud: gpu.upload(&cloud, &[n])?,
            lengths: gpu.upload(&lens, &[lengths.len()])?,
            extent: host_extent(points, lengths),
        })
    }

    /// Read back the points and per-cloud lengths.
    pub fn download(&self, gpu: &Gpu) -> Result<(Vec<[f32; 3]>, Vec<usize>)> {
        let n = gpu.read::<u32>(&self.count)?[0] as usize;
        if n > self.cap {
            return Err(Error::Invalid(format!(
                "points: the device counts {n} points in a capacity of {}",
                self.cap
            )));
        }
        let xyz: Vec<f32> = gpu.read_prefix(&self.xyz, 3 * n)?;
        let lengths: Vec<u32> = gpu.read(&self.lengths)?;
        let pts = bytemuck::cast_slice::<f32, [f32; 3]>(&xyz).to_vec();
        Ok((pts, lengths.iter().map(|&l| l as usize).collect()))
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    cap: u32,
    clouds: u32,
    dl: f32,
    inv_dl: f32,
    has_color: u32,
    has_label: u32,
    /// Most cells a cloud's grid may have (the host bound the sort and buffers rely on).
    cell_limit: u32,
    /// Rows of the outputs (voxel_reduce): fewer than `cap` where the extent bounds the cells.
    out_cap: u32,
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const BOUNDS: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "cloud_bounds",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
const GRID: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "grid_setup",
    bindings: &[U, R, W],
    workgroup: 64,
};
const KEYS: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "cell_keys",
    bindings: &[U, R, R, R, R, W, W, W],
    workgroup: 64,
};
const HEADS: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "run_heads",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
const STARTS: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "run_starts",
    bindings: &[U, R, R, R, R, R, W, W, W],
    workgroup: 64,
};
const REDUCE: Kernel = Kernel {
    shader: Shader::Voxel,
    entry: "voxel_reduce",
    bindings: &[U, R, R, R, R, R, R, R, R, W, W, W, W, W],
    workgroup: 64,
};

/// Points binned into cubic cells of one side, per cloud, sorted by (cloud, cell key).
#[derive(Clone, Debug)]
pub struct Cells {
    /// `[clouds * 8]` u32: origin (f32 bits) xyz, extents nx ny nz, overflow flag, 0.
    pub grid: Tensor,
    /// `[cap]` u32: point indices in (cloud, cell key, index) order.
    pub order: Tensor,
    /// `[cap]` u32: for each run of equal cells, its first position in `order`.
    pub start: Tensor,
    /// `[cap]` u32: the cell key of each run.
    pub key: Tensor,
    /// `[cap]` u32: the cloud of each run.
    pub run_cloud: Tensor,
    /// `[1]` u32: number of runs (non-empty cells).
    pub runs: Tensor,
}

fn params(pts: &Points, dl: f32, color: bool, label: bool) -> Params {
    Params {
        cap: pts.cap as u32,
        clouds: pts.clouds as u32,
        dl,
        inv_dl: 1.0 / dl,
        has_color: color as u32,
        has_label: label as u32,
        cell_limit: cells_bound(pts.extent, dl).map_or(u32::MAX, |c| c as u32),
        out_cap: pts.cap as u32,
    }
}

/// Most cells of side `dl` that the grid of a cloud within `extent` can have, when known and
/// below 2^32: per axis floor(extent / dl) + 1, plus one cell for the origin's rounding down
/// and one of slack for f32 rounding.
pub(crate) fn cells_bound(extent: Option<[f32; 3]>, dl: f32) -> Option<u64> {
    let cells = extent?
        .iter()
        .map(|&e| (f64::from(e) / f64::from(dl)).floor() + 3.0)
        .product::<f64>();
    (cells < u32::MAX as f64).then_some(cells as u64)
}

/// Bits of a cell key (keys are below the cell count): 32 when no bound is known.
fn key_bits(extent: Option<[f32; 3]>, dl: f32) -> u32 {
    cells_bound(extent, dl).map_or(32, |c| u64::BITS - (c.max(1) - 1).leading_zeros())
}

fn hi_bits(clouds: usize) -> u32 {
    if clouds <= 1 {
        0
    } else {
        usize::BITS - (clouds - 1).leading_zeros()
    }
}

/// Record the binning of `pts` into cells of side `dl` (one grid per cloud).
pub fn bin(r: &mut Recorder<'_>, pts: &Points, dl: f32) -> Result<Cells> {
    if !(dl > 0.0 && dl.is_finite()) {
        return Err(Error::Invalid(format!(
            "grid size must be positive, got {dl}"
        )));
    }
    let gpu = r.gpu();
    let cap = pts.cap.max(1);
    let p = params(pts, dl, false, false);
    let init: Vec<u32> = (0..pts.clouds.max(1))
        .flat_map(|_| [u32::MAX, u32::MAX, u32::MAX, 0, 0, 0])
        .collect();
    let bounds = gpu.upload(&init, &[init.len()])?;
    r.dispatch(
        &BOUNDS,
        &[],
        &p,
        &[
            pts.count.bind(),
            pts.xyz.bind(),
            pts.cloud.bind(),
            bounds.bind(),
        ],
        pts.cap.div_ceil(64) as u32,
    )?;
    let grid = gpu.zeros(&[8 * pts.clouds.max(1)], DType::U32)?;
    r.dispatch(
        &GRID,
        &[],
        &p,
        &[bounds.bind(), grid.bind()],
        pts.clouds as u32,
    )?;
    let pairs = SortPairs {
        lo: gpu.zeros(&[cap], DType::U32)?,
        hi: gpu.zeros(&[cap], DType::U32)?,
        val: gpu.zeros(&[cap], DType::U32)?,
    };
    r.dispatch_counted(
        &KEYS,
        &[],
        &p,
        &[
            pts.count.bind(),
            pts.xyz.bind(),
            pts.cloud.bind(),
            grid.bind(),
            pairs.lo.bind(),
            pairs.hi.bind(),
            pairs.val.bind(),
        ],
        &pts.count,
        0,
        pts.cap as u32,
    )?;
    let sorted = radix_sort(
        r,
        &pts.count,
        pts.cap,
        pairs,
        key_bits(pts.extent, dl),
        hi_bits(pts.clouds),
    )?;
    let flags = gpu.zeros(&[cap], DType::U32)?;
    r.dispatch(
        &HEADS,
        &[],
        &p,
        &[
            pts.count.bind(),
            sorted.lo.bind(),
            sorted.hi.bind(),
            flags.bind(),
        ],
        cap as u32,
    )?;
    let runs = gpu.zeros(&[1], DType::U32)?;
    exclusive_scan(r, &flags, cap, &runs)?;
    let cells = Cells {
        grid,
        order: sorted.val,
        start: gpu.zeros(&[cap], DType::U32)?,
        key: gpu.zeros(&[cap], DType::U32)?,
        run_cloud: gpu.zeros(&[cap], DType::U32)?,
        runs,
    };
    r.dispatch_counted(
        &STARTS,
        &[],
        &p,
        &[
            pts.count.bind(),
            flags.bind(),
            cells.runs.bind(),
            sorted.lo.bind(),
            sorted.hi.bind(),
            cells.start.bind(),
            cells.key.bind(),
            cells.run_cloud.bind(),
        ],
        &pts.count,
        0,
        pts.cap as u32,
    )?;
    Ok(cells)
}

/// The result of [`grid_subsample`], on the device.
#[derive(Clone, Debug)]
pub struct Subsampled {
    /// One point per non-empty voxel (capacity = the input's).
    pub points: Points,
    /// `[cap * 3]` mean colours, when colours were given.
    pub colors: Option<Tensor>,
    /// `[cap]` majority labels, when labels were given.
    pub labels: Option<Tensor>,
    /// The voxel grid (per-cloud overflow flags are checked by [`check_grids`]).
    pub grid: Tensor,
}

/// Record the grid subsampling of `pts` at voxel side `dl`, with mean colours (`[cap * 3]`)
/// and majority labels (`[cap]` i32) when given.
pub fn grid_subsample(
    r: &mut Recorder<'_>,
    pts: &Points,
    colors: Option<&Tensor>,
    labels: Option<&Tensor>,
    dl: f32,
) -> Result<Subsampled> {
    let cells = bin(r, pts, dl)?;
    let gpu = r.gpu();
    // One point per non-empty voxel: at most the input's points, and at most the cells of
    // every cloud's grid (the grid check fails loudly if a grid exceeds that bound).
    let out_cap = match cells_bound(pts.extent, dl) {
        Some(c) => pts.cap.min(pts.clouds.saturating_mul(c as usize)),
        None => pts.cap,
    };
    let cap = out_cap.max(1);
    let out = Points {
        cap: out_cap,
        clouds: pts.clouds,
        count: cells.runs.clone(),
        xyz: gpu.zeros(&[3 * cap], DType::F32)?,
        cloud: gpu.zeros(&[cap], DType::U32)?,
        lengths: gpu.zeros(&[pts.clouds.max(1)], DType::U32)?,
        extent: pts.extent,
    };
    // Unused bindings still need a buffer, and a buffer may not be both read and written.
    let dummy_f = gpu.zeros(&[4], DType::F32)?;
    let dummy_i = gpu.zeros(&[4], DType::I32)?;
    let sink_f = gpu.zeros(&[4], DType::F32)?;
    let sink_i = gpu.zeros(&[4], DType::I32)?;
    let out_colors = colors
        .map(|_| gpu.zeros(&[3 * cap], DType::F32))
        .transpose()?;
    let out_labels = labels.map(|_| gpu.zeros(&[cap], DType::I32)).transpose()?;
    // A grid past its bound has more voxels than the outputs have rows: the kernel writes
    // none past them (check_grids then rejects the result).
    let p = Params {
        out_cap: out_cap as u32,
        ..params(pts, dl, colors.is_some(), labels.is_some())
    };
    r.dispatch_counted(
        &REDUCE,
        &[],
        &p,
        &[
            pts.count.bind(),
            cells.runs.bind(),
            cells.start.bind(),
            cells.order.bind(),
            cells.run_cloud.bind(),
            pts.xyz.bind(),
            colors.unwrap_or(&dummy_f).bind(),
            labels.unwrap_or(&dummy_i).bind(),
            out.xyz.bind(),
            out_colors.as_ref().unwrap_or(&sink_f).bind(),
            out_labels.as_ref().unwrap_or(&sink_i).bind(),
            out.cloud.bind(),
            out.lengths.bind(),
        ],
        &cells.runs,
        0,
        pts.cap as u32,
    )?;
    Ok(Subsampled {
        points: out,
        colors: out_colors,
        labels: out_labels,
        grid: cells.grid,
    })
}

/// Err when any cloud's grid had more cells than a 32-bit key can number, or more than the
/// host bound from the clouds' extent that sorts and buffers were sized for (after the work
/// ran).
pub fn check_grids(gpu: &Gpu, grid: &Tensor, dl: f32) -> Result<()> {
    let g: Vec<u32> = gpu.read(grid)?;
    if let Some(c) = g.chunks(8).position(|c| c[6] == 1) {
        return Err(Error::Invalid(format!(
            "cloud {c} spans more than 2^32 cells of {dl} m: the cells are too small for its extent, or it is far larger than an indoor scene (check its units)"
        )));
    }
    if let Some(c) = g.chunks(8).position(|c| c[6] != 0) {
        return Err(Error::Invalid(format!(
            "cloud {c}: its grid of {dl} m has more cells than its host-known extent allows (results discarded)"
        )));
    }
    Ok(())
}
