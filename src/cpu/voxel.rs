//! Grid subsampling, KPConv style: the CPU reference of `shaders/voxel.wgsl`.
//!
//! Points are binned into cubic voxels of side `dl`; each non-empty voxel yields one point at the
//! barycentre of its points, their mean colour and their majority label (ties: smallest label).
//!
//! Exact definitions, so that the GPU kernel can match indices bit for bit:
//! - `origin[a] = floor(min[a] * inv) * dl`, computed in f32 with `inv = 1 / dl` rounded to f32
//!   once (the GPU multiplies by the same f32 value, and multiplication is correctly rounded in
//!   WGSL while division is not required to be);
//! - `index[a] = floor((p[a] - origin[a]) * inv)` in f32, clamped at 0 (f32 rounding of the
//!   origin can put the minimum point a hair below it);
//! - `nx, ny` = largest index + 1 along x and y; key = `ix + nx * iy + nx * ny * iz` (u64);
//! - outputs in ascending key order; sums accumulated in f64 in ascending source-index order,
//!   then divided and cast to f32.
//!
//! Sorting by key makes it O(N log N) and independent of any hash-map order.

/// The result of [`grid_subsample`]: one entry per non-empty voxel, in ascending key order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Subsampled {
    /// Barycentre of each voxel's points.
    pub points: Vec<[f32; 3]>,
    /// Mean colour per voxel, when colours were given.
    pub colors: Option<Vec<[f32; 3]>>,
    /// Majority label per voxel (ties to the smallest), when labels were given.
    pub labels: Option<Vec<i32>>,
    /// Number of source points in each voxel.
    pub counts: Vec<u32>,
    /// Linear voxel key of each output (ascending).
    pub keys: Vec<u64>,
}

impl Subsampled {
    /// Number of output points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are no output points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Grid origin `floor(min / dl) * dl` per axis, in f32 (the GPU computes the same expression).
pub fn grid_origin(points: &[[f32; 3]], dl: f32) -> [f32; 3] {
    let mut lo = [f32::INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
        }
    }
    let inv = 1.0 / dl;
    lo.map(|m| (m * inv).floor() * dl)
}

/// Voxel index of `p` along each axis, for a grid with `origin` and side `dl`.
pub fn voxel_index(p: [f32; 3], origin: [f32; 3], dl: f32) -> [u32; 3] {
    let mut ix = [0u32; 3];
    for a in 0..3 {
        let v = ((p[a] - origin[a]) * (1.0 / dl)).floor();
        ix[a] = if v > 0.0 { v as u32 } else { 0 };
    }
    ix
}

/// Linear voxel keys of all points (and nx, ny), as defined in the module docs.
pub fn voxel_keys(points: &[[f32; 3]], dl: f32) -> (Vec<u64>, [u64; 2]) {
    if points.is_empty() {
        return (Vec::new(), [0, 0]);
    }
    let origin = grid_origin(points, dl);
    let idx: Vec<[u32; 3]> = points.iter().map(|&p| voxel_index(p, origin, dl)).collect();
    let nx = idx.iter().map(|i| i[0]).max().unwrap_or(0) as u64 + 1;
    let ny = idx.iter().map(|i| i[1]).max().unwrap_or(0) as u64 + 1;
    let keys = idx
        .iter()
        .map(|i| i[0] as u64 + nx * i[1] as u64 + nx * ny * i[2] as u64)
        .collect();
    (keys, [nx, ny])
}

/// Grid-subsamples one cloud at voxel side `dl` (see the module docs for the exact semantics).
///
/// `colors` and `labels`, when given, must have one entry per point.
pub fn grid_subsample(
    points: &[[f32; 3]],
    colors: Option<&[[f32; 3]]>,
    labels: Option<&[i32]>,
    dl: f32,
) -> Subsampled {
    assert!(
        dl > 0.0 && dl.is_finite(),
        "grid_subsample: dl must be positive, got {dl}"
    );
    if let Some(c) = colors {
        assert_eq!(c.len(), points.len(), "grid_subsample: colours per point");
    }
    if let Some(l) = labels {
        assert_eq!(l.len(), points.len(), "grid_subsample: labels per point");
    }
    let (keys, _) = voxel_keys(points, dl);
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    // Stable: within a voxel the sources stay in ascending index order (the summation order).
    order.sort_by_key(|&i| keys[i as usize]);

    let mut out = Subsampled {
        colors: colors.map(|_| Vec::new()),
        labels: labels.map(|_| Vec::new()),
        ..Default::default()
    };
    let mut start = 0;
    while start < order.len() {
        let key = keys[order[start] as usize];
        let mut end = start + 1;
        while end < order.len() && keys[order[end] as usize] == key {
            end += 1;
        }
        let run = &order[start..end];
        out.keys.push(key);
        out.counts.push(run.len() as u32);
        out.points.push(mean3(run, points));
        if let (Some(c), Some(oc)) = (colors, out.colors.as_mut()) {
            oc.push(mean3(run, c));
        }
        if let (Some(l), Some(ol)) = (labels, out.labels.as_mut()) {
            ol.push(majority(run, l));
        }
        start = end;
    }
    out
}

/// Mean of `values[i]` over `run`, summed in f64 in the order of `run`.
fn mean3(run: &[u32], values: &[[f32; 3]]) -> [f32; 3] {
    let mut s = [0f64; 3];
    for &i in run {
        let v = values[i as usize];
        for a in 0..3 {
            s[a] += v[a] as f64;
        }
    }
    let n = run.len() as f64;
    s.map(|x| (x / n) as f32)
}

/// Most frequent label over `run`; ties go to the smallest label.
fn majority(run: &[u32], labels: &[i32]) -> i32 {
    let mut ls: Vec<i32> = run.iter().map(|&i| labels[i as usize]).collect();
    ls.sort_unstable();
    let (mut best, mut best_n) = (ls[0], 0usize);
    let mut i = 0;
    while i < ls.len() {
        let mut j = i;
        while j < ls.len() && ls[j] == ls[i] {
            j += 1;
        }
        // Strict `>` over ascending labels keeps the smallest label among equal counts.
        if j - i > best_n {
            best = ls[i];
            best_n = j - i;
        }
        i = j;
    }
    best
}

/// Grid-subsamples a batch of clouds stacked along the point axis (`lengths[b]` points each).
///
/// Each cloud gets its own grid (origin and extents), as KPConv's batch version does. Returns the
/// stacked outputs and the number of outputs per cloud.
pub fn grid_subsample_batch(
    points: &[[f32; 3]],
    lengths: &[usize],
    colors: Option<&[[f32; 3]]>,
    labels: Option<&[i32]>,
    dl: f32,
) -> (Subsampled, Vec<usize>) {
    let total: usize = lengths.iter().sum();
    assert_eq!(
        total,
        points.len(),
        "grid_subsample_batch: lengths must sum to the point count"
    );
    let mut out = Subsampled {
        colors: colors.map(|_| Vec::new()),
        labels: labels.map(|_| Vec::new()),
        ..Default::default()
    };
    let mut out_lengths = Vec::with_capacity(lengths.len());
    let mut start = 0;
    for &n in lengths {
        let r = start..start + n;
        let sub = grid_subsample(
            &points[r.clone()],
            colors.map(|c| &c[r.clone()]),
            labels.map(|l| &l[r.clone()]),
            dl,
        );
        out_lengths.push(sub.len());
        out.points.extend_from_slice(&sub.points);
        out.counts.extend_from_slice(&sub.counts);
        out.keys.extend_from_slice(&sub.keys);
        if let (Some(o), Some(s)) = (out.colors.as_mut(), sub.colors) {
            o.extend(s);
        }
        if let (Some(o), Some(s)) = (out.labels.as_mut(), sub.labels) {
            o.extend(s);
        }
        start += n;
    }
    (out, out_lengths)
}

/// [`grid_subsample`] of a [`Cloud`](crate::data::Cloud), keeping whichever attributes it has.
pub fn subsample_cloud(cloud: &crate::data::Cloud, dl: f32) -> crate::data::Cloud {
    let s = grid_subsample(
        &cloud.points,
        cloud.colors.as_deref(),
        cloud.labels.as_deref(),
        dl,
    );
    crate::data::Cloud {
        points: s.points,
        colors: s.colors,
        labels: s.labels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use std::collections::BTreeMap;

    fn random_points(rng: &mut Rng, n: usize, scale: f32) -> Vec<[f32; 3]> {
        (0..n)
            .map(|_| [0; 3].map(|_: i32| (rng.f32() - 0.3) * scale))
            .collect()
    }

    /// Brute force with a BTreeMap keyed by the same key: the definition, written differently.
    fn brute(points: &[[f32; 3]], labels: &[i32], dl: f32) -> Vec<(u64, [f32; 3], i32, u32)> {
        let origin = grid_origin(points, dl);
        let idx: Vec<[u32; 3]> = points.iter().map(|&p| voxel_index(p, origin, dl)).collect();
        let nx = idx.iter().map(|i| i[0] as u64).max().unwrap() + 1;
        let ny = idx.iter().map(|i| i[1] as u64).max().unwrap() + 1;
        let mut m: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
        for (i, v) in idx.iter().enumerate() {
            let k = v[0] as u64 + nx * v[1] as u64 + nx * ny * v[2] as u64;
            m.entry(k).or_default().push(i);
        }
        m.into_iter()
            .map(|(k, ids)| {
                let mut s = [0f64; 3];
                let mut hist: BTreeMap<i32, usize> = BTreeMap::new();
                for &i in &ids {
                    for a in 0..3 {
                        s[a] += points[i][a] as f64;
                    }
                    *hist.entry(labels[i]).or_default() += 1;
                }
                let maxc = *hist.values().max().unwrap();
                let lab = *hist.iter().find(|(_, &c)| c == maxc).unwrap().0;
                let n = ids.len() as f64;
                (k, s.map(|x| (x / n) as f32), lab, ids.len() as u32)
            })
            .collect()
    }

    #[test]
    fn empty_input() {
        let s = grid_subsample(&[], Some(&[]), Some(&[]), 0.04);
        assert!(s.is_empty());
        assert_eq!(s.colors, Some(vec![]));
        let (b, lens) = grid_subsample_batch(&[], &[0, 0], None, None, 0.1);
        assert!(b.is_empty());
        assert_eq!(lens, vec![0, 0]);
    }

    #[test]
    fn one_point() {
        let p = [[-1.234f32, 5.0, 0.017]];
        let s = grid_subsample(&p, Some(&[[0.1, 0.2, 0.3]]), Some(&[7]), 0.04);
        assert_eq!(s.points, p.to_vec());
        assert_eq!(s.colors.unwrap(), vec![[0.1, 0.2, 0.3]]);
        assert_eq!(s.labels.unwrap(), vec![7]);
        assert_eq!(s.counts, vec![1]);
        assert_eq!(s.keys, vec![0]);
    }

    #[test]
    fn one_voxel_mean_colour_and_majority_tie() {
        let p = [
            [0.01f32, 0.01, 0.01],
            [0.03, 0.02, 0.01],
            [0.02, 0.03, 0.035],
            [0.0, 0.0, 0.0],
        ];
        let c = [
            [1.0f32, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
        ];
        // Labels 5 and 3 tie at two votes each: the smaller wins.
        let l = [5, 3, 5, 3];
        let s = grid_subsample(&p, Some(&c), Some(&l), 0.04);
        assert_eq!(s.len(), 1);
        assert_eq!(s.labels.unwrap(), vec![3]);
        let m = s.points[0];
        assert!((m[0] - 0.015).abs() < 1e-7 && (m[1] - 0.015).abs() < 1e-7);
        assert_eq!(s.colors.unwrap()[0], [0.5, 0.5, 0.5]);
        assert_eq!(s.counts, vec![4]);
    }

    #[test]
    fn duplicates_collapse() {
        let p = vec![[0.5f32, -0.5, 2.0]; 9];
        let l = vec![1, 2, 2, 3, 3, 3, 2, 1, 1];
        let s = grid_subsample(&p, None, Some(&l), 0.04);
        assert_eq!(s.points, vec![[0.5, -0.5, 2.0]]);
        // 1 and 3 and 2 each have three votes: smallest wins.
        assert_eq!(s.labels.unwrap(), vec![1]);
        assert!(s.colors.is_none());
    }

    #[test]
    fn ascending_key_order_on_known_grid() {
        // Points in voxels (1,0,0), (0,1,0), (0,0,1), (0,0,0) of a 2x2x2 grid at dl = 1.
        let p = [
            [1.5f32, 0.5, 0.5],
            [0.5, 1.5, 0.5],
            [0.5, 0.5, 1.5],
            [0.5, 0.5, 0.5],
        ];
        let s = grid_subsample(&p, None, None, 1.0);
        assert_eq!(s.keys, vec![0, 1, 2, 4]);
        assert_eq!(s.points, vec![p[3], p[0], p[1], p[2]]);
    }

    #[test]
    fn matches_brute_force_at_awkward_sizes() {
        let mut rng = Rng::new(11);
        for &(n, dl, scale) in &[
            (1usize, 0.04f32, 1.0f32),
            (7, 0.04, 0.1),
            (65, 0.1, 1.0),
            (1000, 0.04, 2.0),
            (4099, 0.3, 5.0),
        ] {
            let p = random_points(&mut rng, n, scale);
            let l: Vec<i32> = (0..n).map(|_| rng.below(4) as i32).collect();
            let s = grid_subsample(&p, None, Some(&l), dl);
            let b = brute(&p, &l, dl);
            assert_eq!(s.len(), b.len(), "n={n}");
            for (i, (k, m, lab, c)) in b.into_iter().enumerate() {
                assert_eq!(s.keys[i], k);
                assert_eq!(s.points[i], m);
                assert_eq!(s.labels.as_ref().unwrap()[i], lab);
                assert_eq!(s.counts[i], c);
            }
            assert_eq!(s.counts.iter().sum::<u32>() as usize, n);
            assert!(s.keys.windows(2).all(|w| w[0] < w[1]));
        }
    }

    #[test]
    fn batch_equals_per_cloud() {
        let mut rng = Rng::new(3);
        let lens = [17usize, 0, 300, 1];
        let all: Vec<[f32; 3]> = lens
            .iter()
            .flat_map(|&n| random_points(&mut rng, n, 1.0))
            .collect();
        let cols: Vec<[f32; 3]> = all
            .iter()
            .map(|p| [p[0].abs(), p[1].abs(), p[2].abs()])
            .collect();
        let (b, out_lens) = grid_subsample_batch(&all, &lens, Some(&cols), None, 0.1);
        let mut start = 0;
        let mut ostart = 0;
        for (&n, &on) in lens.iter().zip(&out_lens) {
            let s = grid_subsample(
                &all[start..start + n],
                Some(&cols[start..start + n]),
                None,
                0.1,
            );
            assert_eq!(s.len(), on);
            assert_eq!(&b.points[ostart..ostart + on], &s.points[..]);
            assert_eq!(
                &b.colors.as_ref().unwrap()[ostart..ostart + on],
                &s.colors.unwrap()[..]
            );
            start += n;
            ostart += on;
        }
        assert_eq!(ostart, b.len());
    }

    #[test]
    fn indices_never_negative_at_grid_boundaries() {
        // Minima on exact multiples of dl, where f32 rounding of the origin is most fragile.
        let p: Vec<[f32; 3]> = (0..50)
            .map(|i| [0.12 + i as f32 * 0.04, 0.12, -0.36])
            .collect();
        let s = grid_subsample(&p, None, None, 0.04);
        let (keys, [nx, _]) = voxel_keys(&p, 0.04);
        // The minimum lands in voxel 0 (not -1 wrapped to a huge index) and keys stay in the grid.
        assert_eq!(keys[0], 0);
        assert!(keys.iter().all(|&k| k < nx));
        assert_eq!(s.counts.iter().sum::<u32>(), 50);
        // Points exactly on voxel faces are at the mercy of f32 rounding (`x * inv` may land a
        // hair below the integer): some merge with a neighbour, never most of them.
        assert!(s.len() > 25, "got {}", s.len());
    }
}
