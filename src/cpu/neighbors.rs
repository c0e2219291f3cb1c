//! Radius neighbours: the CPU reference of `shaders/neighbors.wgsl`.
//!
//! For each query, the supports of the same cloud with `d2 < r2` (strict; `d2 = dx*dx + dy*dy +
//! dz*dz` in f32 with `d = s - q`, `r2 = r*r` in f32), sorted by `(d2, index)`, truncated to
//! `limit` columns and padded with the shadow index (the number of supports). Clouds are
//! stacked with lengths; neighbours never cross clouds. A hash grid of side `r` keeps it O(N).
//!
//! [`nearest_neighbors`] is the nearest-only search of upsampling: the first column of the
//! same rows with `limit` 1, but its count is only whether the row has a neighbour (0 or 1),
//! which lets the device stop walking cells that cannot hold a nearer support.

use std::collections::HashMap;

/// Result of [`radius_neighbors`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NeighborMatrix {
    /// `[queries * limit]` support indices, shadow-padded.
    pub index: Vec<u32>,
    /// Neighbours within the radius per query, before truncation.
    pub count: Vec<u32>,
    /// Row width.
    pub limit: usize,
}

/// The supports of one cloud (stacked positions `range`) by cell of side `1 / inv`.
type CellGrid = HashMap<[i64; 3], Vec<u32>>;

fn cell_of(p: [f32; 3], inv: f32) -> [i64; 3] {
    p.map(|v| (v * inv).floor() as i64)
}

fn cloud_grid(supports: &[[f32; 3]], range: std::ops::Range<usize>, inv: f32) -> CellGrid {
    let mut grid = CellGrid::new();
    for s in range {
        grid.entry(cell_of(supports[s], inv))
            .or_default()
            .push(s as u32);
    }
    grid
}

/// Call `hit(d2, s)` for every support `s` of `grid` with `d2 < r2` from `qp` (27 cells).
fn for_within(
    grid: &CellGrid,
    supports: &[[f32; 3]],
    qp: [f32; 3],
    r2: f32,
    inv: f32,
    mut hit: impl FnMut(f32, u32),
) {
    let k = cell_of(qp, inv);
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                let Some(list) = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) else {
                    continue;
                };
                for &s in list {
                    let sp = supports[s as usize];
                    let d = [sp[0] - qp[0], sp[1] - qp[1], sp[2] - qp[2]];
                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    if d2 < r2 {
                        hit(d2, s);
                    }
                }
            }
        }
    }
}

fn offsets(lengths: &[usize]) -> Vec<usize> {
    let mut o = vec![0];
    for &l in lengths {
        o.push(o.last().unwrap() + l);
    }
    o
}

/// What both searches derive from their arguments: the shadow index, r^2, 1/r (the cell
/// scale) and the first query and support of every cloud.
struct Search {
    shadow: u32,
    r2: f32,
    inv: f32,
    qo: Vec<usize>,
    so: Vec<usize>,
}

impl Search {
    fn new(q_lengths: &[usize], s_lengths: &[usize], supports: usize, radius: f32) -> Search {
        assert_eq!(
            q_lengths.len(),
            s_lengths.len(),
            "same clouds on both sides"
        );
        Search {
            shadow: supports as u32,
            r2: radius * radius,
            inv: 1.0 / radius,
            qo: offsets(q_lengths),
            so: offsets(s_lengths),
        }
    }
}

/// Radius search of stacked `queries` (per-cloud `q_lengths`) among stacked `supports`.
pub fn radius_neighbors(
    queries: &[[f32; 3]],
    q_lengths: &[usize],
    supports: &[[f32; 3]],
    s_lengths: &[usize],
    radius: f32,
    limit: usize,
) -> NeighborMatrix {
    let Search {
        shadow,
        r2,
        inv,
        qo,
        so,
    } = Search::new(q_lengths, s_lengths, supports.len(), radius);
    let mut index = vec![shadow; queries.len() * limit];
    let mut count = vec![0u32; queries.len()];
    for c in 0..q_lengths.len() {
        let grid = cloud_grid(supports, so[c]..so[c + 1], inv);
        let mut found: Vec<(f32, u32)> = Vec::new();
        for q in qo[c]..qo[c + 1] {
            found.clear();
            for_within(&grid, supports, queries[q], r2, inv, |d2, s| {
                found.push((d2, s))
            });
            found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            count[q] = found.len() as u32;
            for (j, &(_, s)) in found.iter().take(limit).enumerate() {
                index[q * limit + j] = s;
            }
        }
    }
    NeighborMatrix {
        index,
        count,
        limit,
    }
}

/// Nearest-only search (upsampling) of stacked `queries` among stacked `supports`: per query
/// the nearest support of its cloud with `d2 < r2` (ties by index) or the shadow index, as a
/// matrix of width 1; `count` is 1 for a row with a neighbour and 0 for a shadow row.
pub fn nearest_neighbors(
    queries: &[[f32; 3]],
    q_lengths: &[usize],
    supports: &[[f32; 3]],
    s_lengths: &[usize],
    radius: f32,
) -> NeighborMatrix {
    let Search {
        shadow,
        r2,
        inv,
        qo,
        so,
    } = Search::new(q_lengths, s_lengths, supports.len(), radius);
    let mut index = vec![shadow; queries.len()];
    let mut count = vec![0u32; queries.len()];
    for c in 0..q_lengths.len() {
        let grid = cloud_grid(supports, so[c]..so[c + 1], inv);
        for q in qo[c]..qo[c + 1] {
            let mut best: Option<(f32, u32)> = None;
            for_within(&grid, supports, queries[q], r2, inv, |d2, s| {
                if best.is_none_or(|b| (d2, s) < b) {
                    best = Some((d2, s));
                }
            });
            if let Some((_, s)) = best {
                index[q] = s;
                count[q] = 1;
            }
        }
    }
    NeighborMatrix {
        index,
        count,
        limit: 1,
    }
}
