//! The input pyramid on the device: level-0 grid subsampling of the raw clouds (one readback,
//! to apply the per-cloud point cap), then levels 1-4 and every neighbour matrix recorded into
//! one submission, with the data staying on the device between levels.

use crate::data::Cloud;
use crate::gpu::{Gpu, Tensor};
use crate::ops::neighbors::{nearest_grid, nearest_search, search_grid, support_grid, Neighbors};
use crate::ops::voxel::{check_grids, grid_subsample, Points};
use crate::pyramid::{widths, HostLevel, HostNeighbors, HostPyramid, Limits, PyramidSpec, LEVELS};
use crate::rng::Rng;
use crate::{Error, Result};

/// How to build a pyramid. The default: the paper's grids, no truncation, no cap, seed 0.
#[derive(Clone, Debug, Default)]
pub struct PyramidConfig {
    /// Grids and radii.
    pub spec: PyramidSpec,
    /// Neighbour limits (`None`: no truncation; found by a counting pass first).
    pub limits: Limits,
    /// Cap on level-0 points per cloud (random subsample, seeded); `None`: no cap.
    pub max_points: Option<usize>,
    /// Seed of the cap's subsampling.
    pub seed: u64,
}

/// One level on the device.
pub struct DeviceLevel {
    /// The level's points.
    pub points: Points,
    /// Conv neighbours.
    pub neighbors: Neighbors,
    /// Pool neighbours to the next level.
    pub pools: Option<Neighbors>,
    /// Nearest next-level point (stride 1; counts 0 or 1: a nearest-only search).
    pub upsamples: Option<Neighbors>,
}

/// A pyramid on the device.
pub struct DevicePyramid {
    /// Levels 0..5.
    pub levels: Vec<DeviceLevel>,
    /// Level-0 colours `[n * 3]`.
    pub colors: Option<Tensor>,
    /// Level-0 labels `[n]`.
    pub labels: Option<Tensor>,
    /// The limits used.
    pub limits: [usize; LEVELS],
}

/// Stacked points, lengths, colours and labels.
type Stacked = (
    Vec<[f32; 3]>,
    Vec<usize>,
    Option<Vec<[f32; 3]>>,
    Option<Vec<i32>>,
);

/// Stack clouds for upload; colours and labels are kept only when every cloud has them.
fn stack(clouds: &[Cloud]) -> Result<Stacked> {
    let has_c = clouds.iter().all(|c| c.colors.is_some());
    let has_l = clouds.iter().all(|c| c.labels.is_some());
    let mut pts = Vec::new();
    let mut col = has_c.then(Vec::new);
    let mut lab = has_l.then(Vec::new);
    let mut lengths = Vec::with_capacity(clouds.len());
    for c in clouds {
        pts.extend_from_slice(&c.points);
        if let (Some(o), Some(s)) = (col.as_mut(), c.colors.as_ref()) {
            o.extend_from_slice(s);
        }
        if let (Some(o), Some(s)) = (lab.as_mut(), c.labels.as_ref()) {
            o.extend_from_slice(s);
        }
        lengths.push(c.len());
    }
    Ok((pts, lengths, col, lab))
}

/// Grid-subsample raw clouds at `dl` on the device and bring them back (one submission).
///
/// A batch whose points pass one storage binding is subsampled cloud by cloud, and a cloud
/// whose points alone pass it (more than about 11 million at 128 MiB) on the host by the
/// reference ([`crate::cpu::voxel::subsample_cloud`]: the same voxels, means and labels), so a
/// raw scan of any size reaches the pyramid.
pub fn subsample_clouds(gpu: &Gpu, clouds: &[Cloud], dl: f32) -> Result<Vec<Cloud>> {
    match subsample_on_device(gpu, clouds, dl) {
        Err(Error::TooLarge { .. }) if clouds.len() > 1 => clouds
            .iter()
            .map(|c| Ok(subsample_clouds(gpu, std::slice::from_ref(c), dl)?.remove(0)))
            .collect(),
        Err(Error::TooLarge { .. }) if clouds.len() == 1 => {
            Ok(vec![crate::cpu::voxel::subsample_cloud(&clouds[0], dl)])
        }
        done => done,
    }
}

fn subsample_on_device(gpu: &Gpu, clouds: &[Cloud], dl: f32) -> Result<Vec<Cloud>> {
    let (pts, lengths, col, lab) = stack(clouds)?;
    let p = Points::upload(gpu, &pts, &lengths)?;
    let ct = col
        .as_ref()
        .map(|c| gpu.upload(bytemuck::cast_slice::<[f32; 3], f32>(c), &[3 * c.len()]))
        .transpose()?;
    let lt = lab
        .as_ref()
        .map(|l| gpu.upload(l, &[l.len()]))
        .transpose()?;
    let mut r = gpu.recorder("subsample");
    let s = grid_subsample(&mut r, &p, ct.as_ref(), lt.as_ref(), dl)?;
    r.submit()?;
    check_grids(gpu, &s.grid, dl)?;
    let (points, lens) = s.points.download(gpu)?;
    let colors: Option<Vec<f32>> = s.colors.as_ref().map(|t| gpu.read(t)).transpose()?;
    let labels: Option<Vec<i32>> = s.labels.as_ref().map(|t| gpu.read(t)).transpose()?;
    let mut out = Vec::with_capacity(lens.len());
    let mut start = 0;
    for l in lens {
        let r = start..start + l;
        out.push(Cloud {
            points: points[r.clone()].to_vec(),
            colors: colors.as_ref().map(|c| {
                bytemuck::cast_slice::<f32, [f32; 3]>(&c[3 * r.start..3 * r.end]).to_vec()
            }),
            labels: labels.as_ref().map(|v| v[r.clone()].to_vec()),
        });
        start += l;
    }
    Ok(out)
}

/// Randomly keep at most `cap` points of a cloud (seeded; kept points stay in order).
pub fn cap_points(cloud: &Cloud, cap: usize, rng: &mut Rng) -> Cloud {
    if cloud.len() <= cap {
        return cloud.clone();
    }
    cloud.select(&rng.sample_indices(cloud.len(), cap))
}

/// Level-0 clouds: raw clouds subsampled at the level-0 grid, then capped.
pub fn level0(gpu: &Gpu, clouds: &[Cloud], cfg: &PyramidConfig) -> Result<Vec<Cloud>> {
    for (i, c) in clouds.iter().enumerate() {
        if c.is_empty() {
            return Err(Error::Invalid(format!(
                "cloud {i} of the batch has no points"
            )));
        }
    }
    let sub = subsample_clouds(gpu, clouds, cfg.spec.dl[0])?;
    let rng = Rng::new(cfg.seed);
    Ok(match cfg.max_points {
        Some(cap) => sub
            .iter()
            .enumerate()
            .map(|(i, c)| cap_points(c, cap, &mut rng.fork(i as u64)))
            .collect(),
        None => sub,
    })
}

/// Records the pyramid with conv matrices `limits[l]` wide and pool matrices (level l -> l+1)
/// `pool_limits[l]` wide (0: count only).
fn record(
    gpu: &Gpu,
    l0: &[Cloud],
    spec: &PyramidSpec,
    limits: [usize; LEVELS],
    pool_limits: [usize; LEVELS],
) -> Result<DevicePyramid> {
    let (pts, lengths, col, lab) = stack(l0)?;
    let p0 = Points::upload(gpu, &pts, &lengths)?;
    let colors = col
        .as_ref()
        .map(|c| gpu.upload(bytemuck::cast_slice::<[f32; 3], f32>(c), &[3 * c.len()]))
        .transpose()?;
    let labels = lab
        .as_ref()
        .map(|l| gpu.upload(l, &[l.len()]))
        .transpose()?;
    let mut r = gpu.recorder("pyramid");
    let mut points = vec![p0];
    let mut grids = Vec::new();
    for l in 1..LEVELS {
        let s = grid_subsample(&mut r, &points[l - 1], None, None, spec.dl[l])?;
        grids.push((s.grid, spec.dl[l]));
        points.push(s.points);
    }
    // Conv and pool neighbours of a level search its supports at the same radius: bin them
    // once. Upsampling l+1 -> l searches level l+1 within 2 r_l, which is r_{l+1} where the
    // radius factor stays (levels 0 -> 1 of the paper's spec): that grid is reused too. The
    // other levels bin at 2 r_l: the next level's grid (cells of 6 dl) also holds the answer,
    // but its larger cells made the nearest-only search 2x slower at level 1 (BENCHMARKS.md).
    let bins = (0..LEVELS)
        .map(|l| support_grid(&mut r, &points[l], spec.radius[l]))
        .collect::<Result<Vec<_>>>()?;
    let mut levels = Vec::with_capacity(LEVELS);
    for l in 0..LEVELS {
        let neighbors = search_grid(&mut r, &points[l], &points[l], &bins[l], limits[l])?;
        let (pools, upsamples) = if l + 1 < LEVELS {
            let pool = search_grid(&mut r, &points[l + 1], &points[l], &bins[l], pool_limits[l])?;
            let up_radius = 2.0 * spec.radius[l];
            let up = if up_radius == spec.radius[l + 1] {
                nearest_grid(&mut r, &points[l], &points[l + 1], &bins[l + 1], up_radius)?
            } else {
                let up = nearest_search(&mut r, &points[l], &points[l + 1], up_radius)?;
                grids.push((up.grid.clone(), up_radius));
                up
            };
            (Some(pool), Some(up))
        } else {
            (None, None)
        };
        grids.push((neighbors.grid.clone(), spec.radius[l]));
        levels.push(DeviceLevel {
            points: points[l].clone(),
            neighbors,
            pools,
            upsamples,
        });
    }
    r.submit()?;
    for (g, dl) in &grids {
        check_grids(gpu, g, *dl)?;
    }
    Ok(DevicePyramid {
        levels,
        colors,
        labels,
        limits,
    })
}

/// Build the pyramid of level-0 clouds (see [`level0`]) on the device. With no limits, a
/// counting pass finds the largest neighbourhood of each level first: conv matrices as wide as
/// the largest conv neighbourhood, pool matrices as the largest pool neighbourhood (a coarse
/// point can have more fine neighbours than any fine point has), so nothing is cut.
pub fn build(gpu: &Gpu, l0: &[Cloud], cfg: &PyramidConfig) -> Result<DevicePyramid> {
    let (limits, pool_limits) = match cfg.limits {
        Some(l) => (l, l),
        None => {
            let (conv, pool) = counts(gpu, l0, &cfg.spec)?;
            let widest = |c: &[u32]| c.iter().copied().max().unwrap_or(1).max(1) as usize;
            (
                std::array::from_fn(|l| widest(&conv[l])),
                std::array::from_fn(|l| pool.get(l).map_or(1, |p| widest(p))),
            )
        }
    };
    record(gpu, l0, &cfg.spec, limits, pool_limits)
}

/// Conv-neighbour counts of every point of every level, before truncation (for calibration and
/// for "no limit"): one counting pass, no matrices.
pub fn neighbor_counts(gpu: &Gpu, l0: &[Cloud], spec: &PyramidSpec) -> Result<[Vec<u32>; LEVELS]> {
    Ok(counts(gpu, l0, spec)?.0)
}

/// Per-level counts: the conv neighbours of every level, and the pool neighbours of levels
/// 1..LEVELS.
type Counts = ([Vec<u32>; LEVELS], Vec<Vec<u32>>);

/// The counts of [`neighbor_counts`], and the pool-neighbour counts of every point of levels
/// 1..LEVELS (in the level it pools into, index l for l -> l+1).
fn counts(gpu: &Gpu, l0: &[Cloud], spec: &PyramidSpec) -> Result<Counts> {
    let counting = record(gpu, l0, spec, [0; LEVELS], [0; LEVELS])?;
    let mut conv: [Vec<u32>; LEVELS] = Default::default();
    let mut pool = Vec::with_capacity(LEVELS - 1);
    for (l, lv) in counting.levels.iter().enumerate() {
        let n = gpu.read::<u32>(&lv.points.count)?[0] as usize;
        conv[l] = gpu.read::<u32>(&lv.neighbors.count)?[..n].to_vec();
        if let (Some(p), Some(next)) = (&lv.pools, counting.levels.get(l + 1)) {
            let m = gpu.read::<u32>(&next.points.count)?[0] as usize;
            pool.push(gpu.read::<u32>(&p.count)?[..m].to_vec());
        }
    }
    Ok((conv, pool))
}

fn host_neighbors(
    gpu: &Gpu,
    nb: &Neighbors,
    queries: usize,
    lengths: &[usize],
) -> Result<HostNeighbors> {
    let index: Vec<u32> = gpu.read_prefix(&nb.index, queries * nb.width)?;
    let count: Vec<u32> = gpu.read_prefix(&nb.count, queries)?;
    Ok(HostNeighbors {
        stride: nb.width,
        index,
        width: widths(&count, lengths, nb.width),
        count,
    })
}

impl DevicePyramid {
    /// Bring the whole pyramid back to the host.
    pub fn download(&self, gpu: &Gpu) -> Result<HostPyramid> {
        let mut levels = Vec::with_capacity(LEVELS);
        let mut host_pts = Vec::with_capacity(LEVELS);
        for lv in &self.levels {
            host_pts.push(lv.points.download(gpu)?);
        }
        for (l, lv) in self.levels.iter().enumerate() {
            let (points, lengths) = &host_pts[l];
            let neighbors = host_neighbors(gpu, &lv.neighbors, points.len(), lengths)?;
            let pools = match (&lv.pools, host_pts.get(l + 1)) {
                (Some(p), Some((next, next_len))) => {
                    Some(host_neighbors(gpu, p, next.len(), next_len)?)
                }
                _ => None,
            };
            let upsamples = lv
                .upsamples
                .as_ref()
                .map(|u| host_neighbors(gpu, u, points.len(), lengths))
                .transpose()?;
            levels.push(HostLevel {
                points: points.clone(),
                lengths: lengths.clone(),
                neighbors,
                pools,
                upsamples,
            });
        }
        let n0 = host_pts[0].0.len();
        let colors = self
            .colors
            .as_ref()
            .map(|t| {
                gpu.read_prefix::<f32>(t, 3 * n0)
                    .map(|v| bytemuck::cast_slice::<f32, [f32; 3]>(&v).to_vec())
            })
            .transpose()?;
        let labels = self
            .labels
            .as_ref()
            .map(|t| gpu.read_prefix::<i32>(t, n0))
            .transpose()?;
        Ok(HostPyramid {
            levels,
            colors,
            labels,
            limits: self.limits,
        })
    }

    /// Points in level 0 (a readback).
    pub fn level0_points(&self, gpu: &Gpu) -> Result<usize> {
        Ok(gpu.read::<u32>(&self.levels[0].points.count)?[0] as usize)
    }
}
