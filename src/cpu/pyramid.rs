//! The whole input pyramid on the CPU: the reference of [`crate::ops::pyramid`].

use crate::cpu::neighbors::{nearest_neighbors, radius_neighbors};
use crate::cpu::voxel::grid_subsample_batch;
use crate::pyramid::{widths, HostLevel, HostNeighbors, HostPyramid, PyramidSpec, LEVELS};

fn host(m: crate::cpu::neighbors::NeighborMatrix, lengths: &[usize]) -> HostNeighbors {
    HostNeighbors {
        width: widths(&m.count, lengths, m.limit),
        stride: m.limit,
        index: m.index,
        count: m.count,
    }
}

/// Build the pyramid of stacked level-0 clouds (already grid-subsampled at `spec.dl[0]`).
/// `limits` as in [`crate::pyramid::Limits`], resolved by the caller.
pub fn build(
    points: &[[f32; 3]],
    lengths: &[usize],
    colors: Option<Vec<[f32; 3]>>,
    labels: Option<Vec<i32>>,
    spec: &PyramidSpec,
    limits: [usize; LEVELS],
) -> HostPyramid {
    let mut pts: Vec<(Vec<[f32; 3]>, Vec<usize>)> = vec![(points.to_vec(), lengths.to_vec())];
    for l in 1..LEVELS {
        let (p, len) = &pts[l - 1];
        let (s, out_len) = grid_subsample_batch(p, len, None, None, spec.dl[l]);
        pts.push((s.points, out_len));
    }
    with_points(pts, colors, labels, spec, limits, limits)
}

/// The neighbour matrices of given level points (`points[l]` = stacked points and lengths of
/// level l), conv matrices `limits[l]` wide and pool matrices (l -> l+1) `pool_limits[l]` wide
/// (the same limits when given; without limits the device sizes each to its largest
/// neighbourhood). Tests use it to check the device's matrices on the device's own points,
/// since near-ties make neighbour order sensitive to the last bit of a coordinate.
pub fn with_points(
    pts: Vec<(Vec<[f32; 3]>, Vec<usize>)>,
    colors: Option<Vec<[f32; 3]>>,
    labels: Option<Vec<i32>>,
    spec: &PyramidSpec,
    limits: [usize; LEVELS],
    pool_limits: [usize; LEVELS],
) -> HostPyramid {
    let mut levels = Vec::with_capacity(LEVELS);
    for l in 0..LEVELS {
        let (p, len) = &pts[l];
        let nb = radius_neighbors(p, len, p, len, spec.radius[l], limits[l]);
        let (pools, upsamples) = if l + 1 < LEVELS {
            let (c, clen) = &pts[l + 1];
            let pool = radius_neighbors(c, clen, p, len, spec.radius[l], pool_limits[l]);
            let up = nearest_neighbors(p, len, c, clen, 2.0 * spec.radius[l]);
            (Some(host(pool, clen)), Some(host(up, len)))
        } else {
            (None, None)
        };
        levels.push(HostLevel {
            points: p.clone(),
            lengths: len.clone(),
            neighbors: host(nb, len),
            pools,
            upsamples,
        });
    }
    HostPyramid {
        levels,
        colors,
        labels,
        limits,
    }
}
