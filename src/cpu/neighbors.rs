//! Radius neighbours: the CPU reference of `shaders/neighbors.wgsl`.
//!
//! For each query, the supports of the same cloud with `d2 < r2` (strict; `d2 = dx*dx + dy*dy +
//! dz*dz` in f32 with `d = s - q`, `r2 = r*r` in f32), sorted by `(d2, index)`, truncated to
//! `limit` columns and padded with the shadow index (the number of supports). Clouds are
//! stacked with lengths; neighbours never cross clouds. A hash grid of side `r` keeps it O(N).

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

fn offsets(lengths: &[usize]) -> Vec<usize> {
    let mut o = vec![0];
    for &l in lengths {
        o.push(o.last().unwrap() + l);
    }
    o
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
    assert_eq!(
        q_lengths.len(),
        s_lengths.len(),
        "same clouds on both sides"
    );
    let shadow = supports.len() as u32;
    let r2 = radius * radius;
    let inv = 1.0 / radius;
    let qo = offsets(q_lengths);
    let so = offsets(s_lengths);
    let mut index = vec![shadow; queries.len() * limit];
    let mut count = vec![0u32; queries.len()];
    let cell = |p: [f32; 3]| p.map(|v| (v * inv).floor() as i64);
    for c in 0..q_lengths.len() {
        let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        for (s, &sp) in supports.iter().enumerate().take(so[c + 1]).skip(so[c]) {
            grid.entry(cell(sp)).or_default().push(s as u32);
        }
        let mut found: Vec<(f32, u32)> = Vec::new();
        for q in qo[c]..qo[c + 1] {
            let qp = queries[q];
            let k = cell(qp);
            found.clear();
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
                                found.push((d2, s));
                            }
                        }
                    }
                }
            }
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
