//! NetVLAD's data-driven initialisation (Arandjelović et al., "NetVLAD", CVPR 2016, section
//! 3.1): the cluster centres are the k-means centres of the features NetVLAD sees, and the
//! soft assignment starts as the nearest-centre rule softened by `alpha`:
//! `softmax_k(-alpha |x - c_k|^2) = softmax_k(2 alpha c_k . x - alpha |c_k|^2)`, so
//! `FC_1.weight[k] = 2 alpha c_k` and `FC_1.bias[k] = -alpha |c_k|^2`. `alpha` makes the
//! second-nearest centre weigh 1% of the nearest on average (`-ln 0.01 / mean(d2_2 - d2_1)`),
//! as the authors' code does.
//!
//! With the reference's random initialisation the residuals `x - c_k` of a cloud are all
//! dominated by the random centres, so every cloud starts with nearly the same descriptor and
//! the lazy quadruplet loss sits at its margins; with these centres the residuals describe the
//! features from the first step.

use crate::rng::Rng;

/// Squared Euclidean distance.
fn dist2(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = f64::from(*x) - f64::from(*y);
            d * d
        })
        .sum()
}

/// Index and squared distance of the nearest of `centres` (`[k, d]`) to `x`.
fn nearest(x: &[f32], centres: &[f32], d: usize) -> (usize, f64) {
    centres
        .chunks_exact(d)
        .map(|c| dist2(x, c))
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |best, (i, v)| {
                if v < best.1 {
                    (i, v)
                } else {
                    best
                }
            },
        )
}

/// k-means of the rows of `points` (`[n, d]`, row-major) into `k` centres (`[k, d]`): seeded
/// k-means++ seeding, then `iterations` Lloyd steps (fewer when the assignment stops changing).
/// A centre left without points keeps its place. With fewer distinct rows than `k`, some
/// centres coincide.
///
/// # Panics
/// If `points` is empty, `d` or `k` is 0, or the length is not a multiple of `d`.
pub fn kmeans(points: &[f32], d: usize, k: usize, iterations: usize, rng: &mut Rng) -> Vec<f32> {
    assert!(d > 0 && k > 0, "kmeans: d and k must be positive");
    assert!(
        !points.is_empty() && points.len().is_multiple_of(d),
        "kmeans: points must be a non-empty [n, {d}] matrix"
    );
    let n = points.len() / d;
    let row = |i: usize| &points[i * d..(i + 1) * d];
    // k-means++: each next centre drawn with probability proportional to the squared distance
    // to the nearest centre so far.
    let mut centres = Vec::with_capacity(k * d);
    centres.extend_from_slice(row(rng.below(n)));
    let mut near: Vec<f64> = (0..n).map(|i| dist2(row(i), &centres[..d])).collect();
    for _ in 1..k {
        let total: f64 = near.iter().sum();
        let pick = if total > 0.0 {
            let mut t = rng.f64() * total;
            let mut chosen = n - 1;
            for (i, &w) in near.iter().enumerate() {
                if t < w {
                    chosen = i;
                    break;
                }
                t -= w;
            }
            chosen
        } else {
            rng.below(n)
        };
        let start = centres.len();
        centres.extend_from_slice(row(pick));
        for (i, v) in near.iter_mut().enumerate() {
            *v = v.min(dist2(row(i), &centres[start..start + d]));
        }
    }
    let mut assign = vec![usize::MAX; n];
    for _ in 0..iterations {
        let mut changed = false;
        for (i, a) in assign.iter_mut().enumerate() {
            let (c, _) = nearest(row(i), &centres, d);
            changed |= *a != c;
            *a = c;
        }
        if !changed {
            break;
        }
        let mut sums = vec![0f64; k * d];
        let mut counts = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            counts[a] += 1;
            for (s, &v) in sums[a * d..(a + 1) * d].iter_mut().zip(row(i)) {
                *s += f64::from(v);
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                for j in 0..d {
                    centres[c * d + j] = (sums[c * d + j] / counts[c] as f64) as f32;
                }
            }
        }
    }
    centres
}

/// The NetVLAD parameters of `centres` (`[k, d]`) for the features `points` (`[n, d]`):
/// `(cluster_centers [d, k], FC_1.weight [k, d], FC_1.bias [k], alpha)`; see the module docs.
/// With fewer than two centres, or no gap between the nearest two, alpha is 1.
pub fn netvlad_parameters(
    points: &[f32],
    centres: &[f32],
    d: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, f64) {
    let k = centres.len() / d;
    let mut gap = 0.0;
    let mut rows = 0usize;
    if k >= 2 {
        for x in points.chunks_exact(d) {
            let mut best = [f64::INFINITY; 2];
            for c in centres.chunks_exact(d) {
                let v = dist2(x, c);
                if v < best[0] {
                    best = [v, best[0]];
                } else if v < best[1] {
                    best[1] = v;
                }
            }
            gap += best[1] - best[0];
            rows += 1;
        }
    }
    let mean_gap = if rows > 0 { gap / rows as f64 } else { 0.0 };
    let alpha = if mean_gap > 0.0 && mean_gap.is_finite() {
        -(0.01f64.ln()) / mean_gap
    } else {
        1.0
    };
    let mut cluster_centers = vec![0f32; d * k];
    let mut weight = vec![0f32; k * d];
    let mut bias = vec![0f32; k];
    for (c, centre) in centres.chunks_exact(d).enumerate() {
        let mut norm2 = 0.0;
        for (j, &v) in centre.iter().enumerate() {
            cluster_centers[j * k + c] = v;
            weight[c * d + j] = (2.0 * alpha * f64::from(v)) as f32;
            norm2 += f64::from(v) * f64::from(v);
        }
        bias[c] = (-alpha * norm2) as f32;
    }
    (cluster_centers, weight, bias, alpha)
}
