//! A built pyramid as the network sees it: per level the host-known point count and cloud
//! lengths (read once per batch), the device points and neighbour matrices, and the pool
//! matrix that the strided blocks' max-pool uses.
//!
//! The max-pool matrix differs from the KPConv one in one way. The reference's pool matrix is
//! `min(limit, largest count of the cloud)` wide (SPEC.md 2), and a row with a shadow entry is
//! clipped at 0 by the max (KEYS.md 5.3). The device matrices are `limit` wide, so a row that
//! fills its cloud's width but not the limit would carry shadows the reference never sees. In
//! that case the slots past the cloud's width are filled with the row's first entry: a
//! duplicate changes no maximum, and the row keeps a shadow exactly when the reference's does.
//! KPConv keeps the original matrix (there a duplicate would count twice).

use crate::gpu::{DType, Gpu, Tensor};
use crate::ops::neighbors::Neighbors;
use crate::ops::pyramid::DevicePyramid;
use crate::pyramid::LEVELS;
use crate::{Error, Result};

/// One pyramid level with its sizes known on the host.
#[derive(Clone, Debug)]
pub struct Level {
    /// Points in the level (all clouds of the batch).
    pub n: usize,
    /// Points per cloud.
    pub lengths: Vec<usize>,
    /// f32 `[>= 3 n]`: x y z per point.
    pub points: Tensor,
    /// Conv neighbours, u32 `[>= n * stride]`; entries `>= n` are the shadow.
    pub neighbors: Tensor,
    /// Row width of `neighbors` (the level's limit).
    pub stride: usize,
    /// Pool neighbours to the next level (`[>= n_next * pool_stride]`), as KPConv reads them.
    pub pools: Option<Tensor>,
    /// The same matrix as the max-pool reads it (see the module docs).
    pub pool_max: Option<Tensor>,
    /// Row width of the pool matrices.
    pub pool_stride: usize,
    /// Nearest next-level point of each point (stride 1); shadow = `n_next`.
    pub upsamples: Option<Tensor>,
}

/// The five levels of one batch.
#[derive(Clone, Debug)]
pub struct Levels {
    /// Levels 0..5.
    pub levels: Vec<Level>,
}

/// Read several u32 ranges `(tensor, len)` (each from element 0) with one submission.
fn read_many(gpu: &Gpu, parts: &[(&Tensor, usize)]) -> Result<Vec<Vec<u32>>> {
    let total: usize = parts.iter().map(|(_, n)| n).sum();
    let staging = gpu.empty(&[total.max(1)], DType::U32)?;
    let mut r = gpu.recorder("pyramid sizes");
    let mut at = 0;
    for (t, n) in parts {
        r.copy(t, 0, &staging, at, *n)?;
        at += n;
    }
    r.submit()?;
    let all: Vec<u32> = gpu.read(&staging)?;
    let mut out = Vec::with_capacity(parts.len());
    let mut at = 0;
    for (_, n) in parts {
        out.push(all[at..at + n].to_vec());
        at += n;
    }
    Ok(out)
}

/// Per-cloud matrix width `min(limit, largest count of the cloud)` for rows split by `lengths`.
fn cloud_widths(count: &[u32], lengths: &[usize], limit: usize) -> Vec<usize> {
    crate::pyramid::widths(count, lengths, limit)
}

/// The max-pool view of a pool matrix (module docs); `None` when it equals the matrix.
fn pool_max_matrix(
    gpu: &Gpu,
    pools: &Neighbors,
    rows: usize,
    lengths: &[usize],
) -> Result<Option<Tensor>> {
    let stride = pools.width;
    let count = read_many(gpu, &[(&pools.count, rows)])?.remove(0);
    let widths = cloud_widths(&count, lengths, stride);
    if widths.iter().all(|&w| w >= stride) {
        return Ok(None);
    }
    let mut index = read_many(gpu, &[(&pools.index, rows * stride)])?.remove(0);
    let mut start = 0;
    for (&len, &w) in lengths.iter().zip(&widths) {
        for row in index[start * stride..(start + len) * stride].chunks_exact_mut(stride) {
            let first = row[0];
            row[w.max(1)..].iter_mut().for_each(|s| *s = first);
        }
        start += len;
    }
    Ok(Some(gpu.upload(&index, &[index.len()])?))
}

impl Levels {
    /// Reads the sizes of a built pyramid (one small readback, two more when a max-pool matrix
    /// must be narrowed) and collects its tensors.
    pub fn new(gpu: &Gpu, pyramid: &DevicePyramid) -> Result<Levels> {
        if pyramid.levels.len() != LEVELS {
            return Err(Error::Invalid(format!(
                "a pyramid of {} levels; the network needs {LEVELS}",
                pyramid.levels.len()
            )));
        }
        let mut parts = Vec::with_capacity(2 * LEVELS);
        for lv in &pyramid.levels {
            parts.push((&lv.points.count, 1));
            parts.push((&lv.points.lengths, lv.points.clouds));
        }
        let sizes = read_many(gpu, &parts)?;
        let n: Vec<usize> = (0..LEVELS).map(|l| sizes[2 * l][0] as usize).collect();
        let mut levels = Vec::with_capacity(LEVELS);
        for (l, lv) in pyramid.levels.iter().enumerate() {
            let lengths: Vec<usize> = sizes[2 * l + 1].iter().map(|&x| x as usize).collect();
            let pool_max = match (&lv.pools, n.get(l + 1)) {
                (Some(p), Some(&next)) => {
                    let next_lengths: Vec<usize> =
                        sizes[2 * l + 3].iter().map(|&x| x as usize).collect();
                    pool_max_matrix(gpu, p, next, &next_lengths)?.or_else(|| Some(p.index.clone()))
                }
                _ => None,
            };
            levels.push(Level {
                n: n[l],
                lengths,
                points: lv.points.xyz.clone(),
                neighbors: lv.neighbors.index.clone(),
                stride: lv.neighbors.width,
                pools: lv.pools.as_ref().map(|p| p.index.clone()),
                pool_max,
                pool_stride: lv.pools.as_ref().map_or(0, |p| p.width),
                upsamples: lv.upsamples.as_ref().map(|u| u.index.clone()),
            });
        }
        if levels.iter().any(|lv| lv.n == 0) {
            return Err(Error::Invalid(
                "a pyramid level has no points (is a cloud empty?)".into(),
            ));
        }
        Ok(Levels { levels })
    }

    /// Level `l`.
    pub fn level(&self, l: usize) -> &Level {
        &self.levels[l]
    }

    /// Number of clouds in the batch.
    pub fn clouds(&self) -> usize {
        self.levels[0].lengths.len()
    }
}
