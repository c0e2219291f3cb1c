//! The k-means NetVLAD initialisation (aegis::train::vlad_init): k-means finds separated
//! clusters of awkward sizes and is deterministic per seed; the NetVLAD parameters it gives
//! assign every feature to its nearest centre, sharply, with the centres laid out [D, K] as
//! `vlad_layer.cluster_centers`; degenerate inputs (one cluster, fewer distinct points than
//! clusters) do not fail.

use aegis::rng::Rng;
use aegis::train::vlad_init::{kmeans, netvlad_parameters};

/// `n` points around each of `centres` (`[k, d]`), within `spread` per coordinate, shuffled.
fn blobs(centres: &[Vec<f32>], n: usize, spread: f32, rng: &mut Rng) -> Vec<f32> {
    let mut rows: Vec<Vec<f32>> = Vec::new();
    for (c, centre) in centres.iter().enumerate() {
        // Unequal cluster sizes: 1x, 2x, 3x ... of n.
        for _ in 0..n * (c + 1) {
            rows.push(
                centre
                    .iter()
                    .map(|&v| v + spread * (2.0 * rng.f64() as f32 - 1.0))
                    .collect(),
            );
        }
    }
    rng.shuffle(&mut rows);
    rows.concat()
}

fn true_centres() -> Vec<Vec<f32>> {
    vec![
        vec![0.0, 0.0, 0.0, 0.0, 0.0],
        vec![5.0, -3.0, 1.0, 0.0, 2.0],
        vec![-4.0, 4.0, -2.0, 3.0, 0.0],
    ]
}

#[test]
fn kmeans_finds_separated_clusters() {
    let mut rng = Rng::new(3);
    let truth = true_centres();
    let d = 5;
    let points = blobs(&truth, 31, 0.5, &mut rng);
    for seed in [1, 2, 9] {
        let got = kmeans(&points, d, 3, 50, &mut Rng::new(seed));
        assert_eq!(got.len(), 3 * d);
        // Each true centre has exactly one found centre within 0.2 per coordinate (the blobs'
        // means are within about 0.1 of the true centres).
        for t in &truth {
            let close = got
                .chunks_exact(d)
                .filter(|c| c.iter().zip(t).all(|(a, b)| (a - b).abs() < 0.2))
                .count();
            assert_eq!(close, 1, "seed {seed}: {t:?} in {got:?}");
        }
        assert_eq!(
            got,
            kmeans(&points, d, 3, 50, &mut Rng::new(seed)),
            "seed {seed}: not deterministic"
        );
    }
}

#[test]
fn netvlad_parameters_assign_to_the_nearest_centre() {
    let mut rng = Rng::new(4);
    let truth = true_centres();
    let (d, k) = (5, 3);
    let points = blobs(&truth, 17, 1.5, &mut rng);
    let centres = kmeans(&points, d, k, 50, &mut Rng::new(5));
    let (cc, weight, bias, alpha) = netvlad_parameters(&points, &centres, d);
    assert!(alpha > 0.0 && alpha.is_finite(), "alpha {alpha}");
    // cluster_centers is [D, K]: element [j, c] is coordinate j of centre c.
    for c in 0..k {
        for j in 0..d {
            assert_eq!(cc[j * k + c], centres[c * d + j]);
        }
    }
    let mut own = 0.0;
    for x in points.chunks_exact(d) {
        let logits: Vec<f64> = (0..k)
            .map(|c| {
                let w = &weight[c * d..(c + 1) * d];
                f64::from(bias[c])
                    + w.iter()
                        .zip(x)
                        .map(|(a, b)| f64::from(*a) * f64::from(*b))
                        .sum::<f64>()
            })
            .collect();
        let dist: Vec<f64> = centres
            .chunks_exact(d)
            .map(|c| {
                c.iter()
                    .zip(x)
                    .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                    .sum()
            })
            .collect();
        let argmax = (0..k)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap();
        let argmin = (0..k).min_by(|&a, &b| dist[a].total_cmp(&dist[b])).unwrap();
        assert_eq!(
            argmax, argmin,
            "x {x:?}: logits {logits:?}, distances {dist:?}"
        );
        // The logits are -alpha |x - c|^2 up to a per-point constant.
        for c in 1..k {
            let want = -alpha * (dist[c] - dist[0]);
            assert!(
                (logits[c] - logits[0] - want).abs() < 1e-3 * (1.0 + want.abs()),
                "{logits:?} against {dist:?}"
            );
        }
        let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logits.iter().map(|l| (l - m).exp()).sum();
        own += 1.0 / z;
    }
    // Sharp on average: the nearest centre takes most of each point's weight.
    let mean_own = own / (points.len() / d) as f64;
    assert!(
        mean_own > 0.9,
        "mean weight of the nearest centre {mean_own}"
    );
}

#[test]
fn degenerate_inputs_do_not_fail() {
    // One cluster: alpha falls back to 1, the centre is the mean.
    let points = [1.0f32, 2.0, 3.0, 4.0];
    let c = kmeans(&points, 2, 1, 10, &mut Rng::new(1));
    assert_eq!(c, vec![2.0, 3.0]);
    let (_, _, _, alpha) = netvlad_parameters(&points, &c, 2);
    assert_eq!(alpha, 1.0);
    // Two distinct points, four clusters: every centre is one of the two points.
    let points = [0.0f32, 0.0, 0.0, 0.0, 1.0, 1.0];
    let c = kmeans(&points, 2, 4, 10, &mut Rng::new(2));
    assert_eq!(c.len(), 8);
    for centre in c.chunks_exact(2) {
        assert!(centre == [0.0, 0.0] || centre == [1.0, 1.0], "{c:?}");
    }
    let (_, w, b, alpha) = netvlad_parameters(&points, &c, 2);
    assert!(alpha.is_finite() && w.iter().chain(&b).all(|v| v.is_finite()));
}
