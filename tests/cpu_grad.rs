//! Finite-difference checks of every f64 CPU reference op (`aegis::cpu`), a few hand-computed
//! forward values, and end-to-end checks of one tiny resnet block and one tiny attention head.
//!
//! Each check builds `L = sum(out * w)` with fixed random `w` and compares central differences
//! of the forward with the analytic backward (`|a - b| <= max(R |a + b|, A)`). Inputs are seeded;
//! sizes are awkward on purpose (1, 7, 65 rows; widths not multiples of 4; shadow neighbours).

use aegis::cpu::activation::*;
use aegis::cpu::attention::*;
use aegis::cpu::gradcheck::{dot, fd_check, random_vec, FdOptions};
use aegis::cpu::kpconv::*;
use aegis::cpu::linear::*;
use aegis::cpu::loss::*;
use aegis::cpu::netvlad::*;
use aegis::cpu::norm::*;
use aegis::cpu::optim::*;
use aegis::cpu::pool::*;
use aegis::rng::Rng;

/// Panics with the mismatch report when analytic and numeric gradients disagree.
fn check(name: &str, x: &[f64], analytic: &[f64], f: impl FnMut(&[f64]) -> f64) {
    check_with(name, x, analytic, f, FdOptions::default());
}

fn check_with(name: &str, x: &[f64], analytic: &[f64], f: impl FnMut(&[f64]) -> f64, o: FdOptions) {
    if let Err(e) = fd_check(name, x, analytic, f, o) {
        panic!("{e}");
    }
}

fn assert_close(name: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{name}[{i}]: got {g}, want {w}");
    }
}

/// A set of named parameter tensors that can be perturbed one at a time.
trait Params: Clone {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)>;
}

impl Params for MhaWeights {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        self.tensors_mut()
            .into_iter()
            .map(|(n, t)| (n.to_string(), t))
            .collect()
    }
}

impl Params for EncoderBlockWeights {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        self.tensors_mut()
    }
}

impl Params for NetVladWeights {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        self.tensors_mut()
            .into_iter()
            .map(|(n, t)| (n.to_string(), t))
            .collect()
    }
}

/// Checks every tensor of `grads` against central differences of `loss` around `params`.
fn check_params<P: Params>(
    label: &str,
    params: &P,
    grads: &P,
    loss: impl Fn(&P) -> f64,
    o: FdOptions,
) {
    let mut g = grads.clone();
    let analytic: Vec<(String, Vec<f64>)> = g
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.clone()))
        .collect();
    let mut p = params.clone();
    let bases: Vec<Vec<f64>> = p.tensors().into_iter().map(|(_, t)| t.clone()).collect();
    assert_eq!(
        analytic.len(),
        bases.len(),
        "{label}: gradient and parameter sets differ"
    );
    for (ti, ((name, ga), base)) in analytic.iter().zip(&bases).enumerate() {
        let f = |v: &[f64]| {
            let mut p2 = params.clone();
            *p2.tensors().swap_remove(ti).1 = v.to_vec();
            loss(&p2)
        };
        check_with(&format!("{label} {name}"), base, ga, f, o);
    }
}

fn flat3(v: &[[f64; 3]]) -> Vec<f64> {
    v.iter().flatten().copied().collect()
}

fn unflat3(v: &[f64]) -> Vec<[f64; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn random_points(rng: &mut Rng, n: usize, scale: f64) -> Vec<[f64; 3]> {
    unflat3(&random_vec(rng, 3 * n, scale))
}

// ---------------------------------------------------------------------------------------------
// Linear algebra

#[test]
fn matmul_all_transposes_match_naive() {
    let mut rng = Rng::new(1);
    for &(m, k, n) in &[(1, 1, 1), (7, 5, 3), (65, 9, 13), (3, 1, 6)] {
        let a = random_vec(&mut rng, m * k, 1.0);
        let b = random_vec(&mut rng, k * n, 1.0);
        let at: Vec<f64> = (0..k * m).map(|t| a[(t % m) * k + t / m]).collect();
        let bt: Vec<f64> = (0..n * k).map(|t| b[(t % k) * n + t / k]).collect();
        let mut want = vec![0.5; m * n];
        for i in 0..m {
            for j in 0..n {
                want[i * n + j] += (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum::<f64>();
            }
        }
        let dims = MatDims::new(m, k, n);
        for (aa, ta) in [(&a, Trans::No), (&at, Trans::Yes)] {
            for (bb, tb) in [(&b, Trans::No), (&bt, Trans::Yes)] {
                let mut c = vec![0.5; m * n];
                matmul_acc(&mut c, aa, ta, bb, tb, dims);
                assert_close(
                    &format!("matmul {m}x{k}x{n} {ta:?}{tb:?}"),
                    &c,
                    &want,
                    1e-12,
                );
            }
        }
    }
}

#[test]
fn linear_forward_by_hand() {
    let y = linear_fwd(
        &[1.0, 2.0],
        1,
        &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
        Some(&[0.5, 0.0, -1.0]),
        2,
        3,
    );
    assert_eq!(y, vec![1.5, 2.0, 2.0]);
    let y = linear_fwd(&[1.0, 2.0], 1, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0], None, 2, 3);
    assert_eq!(y, vec![1.0, 2.0, 3.0]);
}

#[test]
fn linear_gradients() {
    let mut rng = Rng::new(2);
    for &(n, ci, co) in &[(1, 5, 3), (7, 6, 9), (65, 3, 1)] {
        let x = random_vec(&mut rng, n * ci, 1.0);
        let w = random_vec(&mut rng, co * ci, 1.0);
        let b = random_vec(&mut rng, co, 1.0);
        let wy = random_vec(&mut rng, n * co, 1.0);
        let g = linear_bwd(&x, n, &w, ci, co, &wy);
        check("linear dx", &x, &g.dx, |v| {
            dot(&linear_fwd(v, n, &w, Some(&b), ci, co), &wy)
        });
        check("linear dw", &w, &g.dw, |v| {
            dot(&linear_fwd(&x, n, v, Some(&b), ci, co), &wy)
        });
        check("linear db", &b, &g.db, |v| {
            dot(&linear_fwd(&x, n, &w, Some(v), ci, co), &wy)
        });
    }
}

// ---------------------------------------------------------------------------------------------
// Activations and dropout

/// Random values in `(-1, 1)` kept at least 0.01 away from 0 (the kink).
fn away_from_zero(rng: &mut Rng, n: usize) -> Vec<f64> {
    random_vec(rng, n, 1.0)
        .into_iter()
        .map(|v| {
            if v.abs() < 0.01 {
                v + 0.02_f64.copysign(v)
            } else {
                v
            }
        })
        .collect()
}

#[test]
fn activations_forward_and_gradients() {
    assert_eq!(
        leaky_relu_fwd(&[-2.0, 3.0, 0.0], LEAKY_SLOPE),
        vec![-0.2, 3.0, 0.0]
    );
    assert_eq!(relu_fwd(&[-2.0, 3.0]), vec![0.0, 3.0]);
    let mut rng = Rng::new(3);
    let x = away_from_zero(&mut rng, 65);
    let wy = random_vec(&mut rng, 65, 1.0);
    let g = leaky_relu_bwd(&x, &wy, LEAKY_SLOPE);
    check("leaky_relu", &x, &g, |v| {
        dot(&leaky_relu_fwd(v, LEAKY_SLOPE), &wy)
    });
    let g = relu_bwd(&x, &wy);
    check("relu", &x, &g, |v| dot(&relu_fwd(v), &wy));
}

#[test]
fn dropout_mask_and_gradient() {
    let mut rng = Rng::new(4);
    let mask = dropout_mask(&mut rng, 10_000, 0.25);
    let dropped = mask.iter().filter(|&&m| m == 0.0).count();
    assert!(
        (2300..2700).contains(&dropped),
        "dropped {dropped} of 10000 at p = 0.25"
    );
    assert!(mask
        .iter()
        .all(|&m| m == 0.0 || (m - 4.0 / 3.0).abs() < 1e-15));
    let mask = dropout_mask(&mut rng, 7, 0.5);
    let x = random_vec(&mut rng, 7, 1.0);
    let wy = random_vec(&mut rng, 7, 1.0);
    let y = dropout_fwd(&x, Some(&mask));
    for i in 0..7 {
        assert_eq!(y[i], x[i] * mask[i]);
    }
    assert_eq!(dropout_fwd(&x, None), x);
    let g = dropout_bwd(&wy, Some(&mask));
    check("dropout", &x, &g, |v| {
        dot(&dropout_fwd(v, Some(&mask)), &wy)
    });
}

// ---------------------------------------------------------------------------------------------
// Normalisation

#[test]
fn batch_norm_training_forward_and_running_update() {
    // One channel [1, 2, 3]: mean 2, biased variance 2/3, unbiased 1.
    let (y, stats) = batch_norm_train_fwd(&[1.0, 2.0, 3.0], 3, 1, &[2.0], &[0.5]);
    let s = 1.0 / (2.0f64 / 3.0 + NORM_EPS).sqrt();
    assert_close("bn y", &y, &[0.5 - 2.0 * s, 0.5, 0.5 + 2.0 * s], 1e-12);
    let (mut rm, mut rv) = (vec![0.0], vec![0.5]);
    batch_norm_running_update(&mut rm, &mut rv, &stats, 3, BN_MOMENTUM);
    assert_close("running mean", &rm, &[0.04], 1e-15);
    assert_close("running var", &rv, &[0.98 * 0.5 + 0.02], 1e-15);
    // One row: normalised to 0, so the output is the bias.
    let (y, _) = batch_norm_train_fwd(&[3.0, -1.0], 1, 2, &[1.0, 1.0], &[0.25, -0.5]);
    assert_close("bn one row", &y, &[0.25, -0.5], 1e-12);
}

#[test]
fn batch_norm_gradients() {
    let mut rng = Rng::new(5);
    for &(n, c) in &[(2, 3), (7, 5), (65, 6)] {
        let x = random_vec(&mut rng, n * c, 2.0);
        let w: Vec<f64> = random_vec(&mut rng, c, 0.5)
            .iter()
            .map(|v| 1.0 + v)
            .collect();
        let b = random_vec(&mut rng, c, 1.0);
        let wy = random_vec(&mut rng, n * c, 1.0);
        let (_, stats) = batch_norm_train_fwd(&x, n, c, &w, &b);
        let g = batch_norm_train_bwd(&x, c, &stats, &w, &wy);
        let f = |x: &[f64], w: &[f64], b: &[f64]| dot(&batch_norm_train_fwd(x, n, c, w, b).0, &wy);
        check("bn train dx", &x, &g.dx, |v| f(v, &w, &b));
        check("bn train dw", &w, &g.dweight, |v| f(&x, v, &b));
        check("bn train db", &b, &g.dbias, |v| f(&x, &w, v));
    }
}

#[test]
fn layer_norm_forward_and_gradients() {
    let (y, _) = layer_norm_fwd(&[1.0, 3.0], 2, &[1.0, 1.0], &[0.0, 0.0]);
    let s = 1.0 / (1.0 + NORM_EPS).sqrt();
    assert_close("ln", &y, &[-s, s], 1e-12);
    let mut rng = Rng::new(6);
    for &(n, c) in &[(1, 5), (7, 13), (3, 1)] {
        let x = random_vec(&mut rng, n * c, 2.0);
        let w: Vec<f64> = random_vec(&mut rng, c, 0.5)
            .iter()
            .map(|v| 1.0 + v)
            .collect();
        let b = random_vec(&mut rng, c, 1.0);
        let wy = random_vec(&mut rng, n * c, 1.0);
        let (_, stats) = layer_norm_fwd(&x, c, &w, &b);
        let g = layer_norm_bwd(&x, c, &stats, &w, &wy);
        let f = |x: &[f64], w: &[f64], b: &[f64]| dot(&layer_norm_fwd(x, c, w, b).0, &wy);
        check("ln dx", &x, &g.dx, |v| f(v, &w, &b));
        check("ln dw", &w, &g.dweight, |v| f(&x, v, &b));
        check("ln db", &b, &g.dbias, |v| f(&x, &w, v));
    }
}

// ---------------------------------------------------------------------------------------------
// KPConv

/// A random KPConv neighbourhood: supports around the queries, rows with a random number of
/// real neighbours (0 to width) padded with the shadow index.
struct Hood {
    queries: Vec<[f64; 3]>,
    supports: Vec<[f64; 3]>,
    neighbors: Vec<u32>,
    width: usize,
}

fn random_hood(rng: &mut Rng, nq: usize, ns: usize, width: usize) -> Hood {
    let queries = random_points(rng, nq, 0.5);
    let supports = random_points(rng, ns, 0.9);
    let mut neighbors = Vec::with_capacity(nq * width);
    for _ in 0..nq {
        let real = rng.below(width + 1).min(ns);
        let picks = rng.sample_indices(ns, real);
        let mut row: Vec<u32> = picks.iter().map(|&s| s as u32).collect();
        rng.shuffle(&mut row);
        row.resize(width, ns as u32);
        neighbors.extend(row);
    }
    Hood {
        queries,
        supports,
        neighbors,
        width,
    }
}

impl Hood {
    /// Replaces slot 0 of every row by a real support, so no row is all shadow (an all-shadow
    /// row has a 1e12-sized `min_d2` that swamps the fitting loss).
    fn with_real_first_neighbor(mut self) -> Self {
        let ns = self.supports.len();
        for (i, row) in self.neighbors.chunks_exact_mut(self.width).enumerate() {
            row[0] = (i % ns) as u32;
        }
        self
    }

    fn geo<'a>(&'a self, kernel: KernelPoints<'a>, sigma: f64) -> KpGeometry<'a> {
        KpGeometry::new(
            &self.queries,
            &self.supports,
            &self.neighbors,
            self.width,
            kernel,
            sigma,
        )
    }
}

const K: usize = 15;
const SIGMA: f64 = 0.6;

#[test]
fn kpconv_one_neighbour_on_a_kernel_point() {
    // Kernel points 1 apart with sigma 0.5: a neighbour on point 1 sees only point 1 (h = 1);
    // a neighbour at (0.25, 0, 0) sees only point 0 with h = 0.5; the shadow slot adds nothing.
    let kp = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    let queries = [[0.0; 3], [5.0, 5.0, 5.0]];
    let supports = [[1.0, 0.0, 0.0], [0.25, 0.0, 0.0]];
    let neighbors = [0, 1, 2, 2, 2, 2];
    let geo = KpGeometry::new(
        &queries,
        &supports,
        &neighbors,
        3,
        KernelPoints::Shared(&kp),
        0.5,
    );
    let x = [1.0, 2.0, -3.0, 4.0]; // x_a = (1, 2), x_b = (-3, 4)
    let w: Vec<f64> = (0..3 * 2 * 2).map(|t| t as f64 + 1.0).collect(); // W[k,c,o] = 4k + 2c + o + 1
    let y = kpconv_fwd(&geo, &x, 2, &w, 2);
    let w_at = |k: usize, c: usize, o: usize| (4 * k + 2 * c + o + 1) as f64;
    let want0: Vec<f64> = (0..2)
        .map(|o| {
            1.0 * w_at(1, 0, o)
                + 2.0 * w_at(1, 1, o)
                + 0.5 * (-3.0 * w_at(0, 0, o) + 4.0 * w_at(0, 1, o))
        })
        .collect();
    assert_close("kpconv hand", &y, &[want0[0], want0[1], 0.0, 0.0], 1e-12);
    assert_eq!(influence([1.0, 0.0, 0.0], kp[1], 0.5), 1.0);
    // Per query, the neighbour exactly on kernel point 1 takes the 0 subgradient (no NaN).
    let kt: Vec<[f64; 3]> = kp.iter().chain(kp.iter()).copied().collect();
    let geo = KpGeometry::new(
        &queries,
        &supports,
        &neighbors,
        3,
        KernelPoints::PerQuery(&kt),
        0.5,
    );
    let g = kpconv_bwd(&geo, &x, 2, &w, 2, &[1.0, 1.0, 1.0, 1.0]);
    let dk = g.dkernel.unwrap();
    assert_eq!(dk[1], [0.0; 3]);
    assert!(dk[0][0] != 0.0 && flat3(&dk).iter().all(|v| v.is_finite()));
}

#[test]
fn kpconv_rigid_gradients() {
    let mut rng = Rng::new(7);
    for &(nq, ns, width, ci, co) in &[(1, 1, 1, 1, 1), (7, 11, 5, 3, 5), (65, 40, 9, 2, 3)] {
        let hood = random_hood(&mut rng, nq, ns, width);
        let kp = random_points(&mut rng, K, 0.5);
        let geo = hood.geo(KernelPoints::Shared(&kp), SIGMA);
        let x = random_vec(&mut rng, ns * ci, 1.0);
        let w = random_vec(&mut rng, K * ci * co, 1.0);
        let wy = random_vec(&mut rng, nq * co, 1.0);
        let g = kpconv_bwd(&geo, &x, ci, &w, co, &wy);
        assert!(g.dkernel.is_none());
        check("kpconv dx", &x, &g.dx, |v| {
            dot(&kpconv_fwd(&geo, v, ci, &w, co), &wy)
        });
        check("kpconv dw", &w, &g.dw, |v| {
            dot(&kpconv_fwd(&geo, &x, ci, v, co), &wy)
        });
    }
}

#[test]
fn kpconv_per_query_kernel_gradients() {
    let mut rng = Rng::new(8);
    for &(nq, ns, width, ci, co) in &[(1, 3, 3, 2, 1), (7, 13, 6, 5, 3)] {
        let hood = random_hood(&mut rng, nq, ns, width).with_real_first_neighbor();
        let kt = random_points(&mut rng, nq * K, 0.5);
        let x = random_vec(&mut rng, ns * ci, 1.0);
        let w = random_vec(&mut rng, K * ci * co, 1.0);
        let wy = random_vec(&mut rng, nq * co, 1.0);
        let geo = hood.geo(KernelPoints::PerQuery(&kt), SIGMA);
        let g = kpconv_bwd(&geo, &x, ci, &w, co, &wy);
        let dk = flat3(&g.dkernel.expect("per-query kernels get a gradient"));
        assert!(
            dk.iter().any(|&v| v != 0.0),
            "no kernel point saw a neighbour"
        );
        let f = |v: &[f64]| {
            let kt = unflat3(v);
            dot(
                &kpconv_fwd(
                    &hood.geo(KernelPoints::PerQuery(&kt), SIGMA),
                    &x,
                    ci,
                    &w,
                    co,
                ),
                &wy,
            )
        };
        check("kpconv dkernel", &flat3(&kt), &dk, f);
        check("kpconv pq dx", &x, &g.dx, |v| {
            dot(&kpconv_fwd(&geo, v, ci, &w, co), &wy)
        });
    }
}

#[test]
fn deform_offsets_forward_and_gradients() {
    let kp = [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]];
    let feats = [0.1, 0.2, 0.3, -1.0, 0.0, 1.0];
    let bias = [0.0, 0.0, 0.1, 0.5, 0.5, 0.5];
    let kt = deform_kernel_fwd(&feats, &bias, &kp, 2.0);
    assert_close(
        "deformed",
        &flat3(&kt),
        &[1.2, 2.4, 3.8, -1.0, 1.0, 3.0],
        1e-12,
    );
    let mut rng = Rng::new(9);
    let nq = 7;
    let kp = random_points(&mut rng, K, 0.5);
    let feats = random_vec(&mut rng, nq * 3 * K, 1.0);
    let bias = random_vec(&mut rng, 3 * K, 1.0);
    let wk = random_vec(&mut rng, nq * K * 3, 1.0);
    let g = deform_kernel_bwd(&unflat3(&wk), K, SIGMA);
    check("offset features", &feats, &g.d_offset_features, |v| {
        dot(&flat3(&deform_kernel_fwd(v, &bias, &kp, SIGMA)), &wk)
    });
    check("offset bias", &bias, &g.d_offset_bias, |v| {
        dot(&flat3(&deform_kernel_fwd(&feats, v, &kp, SIGMA)), &wk)
    });
}

#[test]
fn min_d2_counts_shadows_but_they_never_win() {
    let kp = [[0.1, 0.0, 0.0]];
    let queries = [[0.0; 3], [1.0, 2.0, 3.0]];
    let supports = [[0.3, 0.0, 0.0]];
    let neighbors = [1, 0, 1, 1];
    let geo = KpGeometry::new(
        &queries,
        &supports,
        &neighbors,
        2,
        KernelPoints::Shared(&kp),
        0.5,
    );
    let m = min_d2(&geo);
    assert_eq!(m.argmin, vec![1, 0]);
    assert!((m.d2[0] - 0.04).abs() < 1e-15);
    // An all-shadow row measures to the shadow point at 1e6.
    let far: f64 = [1e6 - 1.1, 1e6 - 2.0, 1e6 - 3.0]
        .iter()
        .map(|v| v * v)
        .sum();
    assert!((m.d2[1] - far).abs() <= 1e-9 * far);
}

#[test]
fn fitting_and_repulsion_gradients() {
    let mut rng = Rng::new(10);
    let (nq, ns, width) = (7, 12, 5);
    let hood = random_hood(&mut rng, nq, ns, width);
    // Every row needs a real neighbour, else its min_d2 is the 1e12-sized shadow distance.
    let hood = hood.with_real_first_neighbor();
    let kt = random_points(&mut rng, nq * K, 0.5);
    let geo = hood.geo(KernelPoints::PerQuery(&kt), SIGMA);
    let m = min_d2(&geo);
    let g = flat3(&fitting_loss_bwd(&geo, &m));
    let fit = |v: &[f64]| {
        let kt = unflat3(v);
        fitting_loss_fwd(
            &min_d2(&hood.geo(KernelPoints::PerQuery(&kt), SIGMA)),
            SIGMA,
        )
    };
    check("fitting", &flat3(&kt), &g, fit);
    // Repulsion: the reference detaches the partner points, and each pair appears twice in the
    // loss, so the detached gradient is exactly half the full derivative.
    let rep = |v: &[f64]| repulsion_loss_fwd(&unflat3(v), K, SIGMA, REPULSE_EXTENT);
    assert!(
        rep(&flat3(&kt)) > 0.0,
        "no pair inside the repulsion extent"
    );
    let g = flat3(&repulsion_loss_bwd(&kt, K, SIGMA, REPULSE_EXTENT));
    let doubled: Vec<f64> = g.iter().map(|v| 2.0 * v).collect();
    check("repulsion (x2)", &flat3(&kt), &doubled, rep);
}

#[test]
fn deformable_kpconv_chain_gradients() {
    // x -> offset KPConv (3K channels) + offset_bias -> deformed kernel -> KPConv -> y, with the
    // fitting regulariser on the deformed points: L = sum(y w) + 2 L_fit.
    let mut rng = Rng::new(11);
    let (nq, ns, width, ci, co) = (6, 9, 4, 3, 5);
    let hood = random_hood(&mut rng, nq, ns, width);
    let hood = hood.with_real_first_neighbor();
    let kp = random_points(&mut rng, K, 0.5);
    let kp_off = random_points(&mut rng, K, 0.5);
    let x = random_vec(&mut rng, ns * ci, 1.0);
    let w_off = random_vec(&mut rng, K * ci * 3 * K, 0.1);
    let bias = random_vec(&mut rng, 3 * K, 0.2);
    let w = random_vec(&mut rng, K * ci * co, 1.0);
    let wy = random_vec(&mut rng, nq * co, 1.0);
    let forward = |x: &[f64], w_off: &[f64], bias: &[f64], w: &[f64]| {
        let off = kpconv_fwd(
            &hood.geo(KernelPoints::Shared(&kp_off), SIGMA),
            x,
            ci,
            w_off,
            3 * K,
        );
        let kt = deform_kernel_fwd(&off, bias, &kp, SIGMA);
        let geo = hood.geo(KernelPoints::PerQuery(&kt), SIGMA);
        dot(&kpconv_fwd(&geo, x, ci, w, co), &wy)
            + FIT_WEIGHT * fitting_loss_fwd(&min_d2(&geo), SIGMA)
    };
    // Backward.
    let geo_off = hood.geo(KernelPoints::Shared(&kp_off), SIGMA);
    let off = kpconv_fwd(&geo_off, &x, ci, &w_off, 3 * K);
    let kt = deform_kernel_fwd(&off, &bias, &kp, SIGMA);
    let geo = hood.geo(KernelPoints::PerQuery(&kt), SIGMA);
    let main = kpconv_bwd(&geo, &x, ci, &w, co, &wy);
    let mut dk = main.dkernel.unwrap();
    for (a, b) in dk.iter_mut().zip(fitting_loss_bwd(&geo, &min_d2(&geo))) {
        (0..3).for_each(|c| a[c] += FIT_WEIGHT * b[c]);
    }
    let dd = deform_kernel_bwd(&dk, K, SIGMA);
    let og = kpconv_bwd(&geo_off, &x, ci, &w_off, 3 * K, &dd.d_offset_features);
    let dx: Vec<f64> = main.dx.iter().zip(&og.dx).map(|(a, b)| a + b).collect();
    check("deform dx", &x, &dx, |v| forward(v, &w_off, &bias, &w));
    check("deform dw_off", &w_off, &og.dw, |v| {
        forward(&x, v, &bias, &w)
    });
    check("deform d offset_bias", &bias, &dd.d_offset_bias, |v| {
        forward(&x, &w_off, v, &w)
    });
    check("deform dw", &w, &main.dw, |v| forward(&x, &w_off, &bias, v));
}

// ---------------------------------------------------------------------------------------------
// Pooling, upsampling, concatenation

#[test]
fn max_pool_shadow_is_a_zero_row() {
    // x rows: a = (-1, 2), b = (-3, -0.5), c = (0, 0); the shadow index is 3.
    let x = [-1.0, 2.0, -3.0, -0.5, 0.0, 0.0];
    let pools = [0, 1, 1, 3, 2, 3, 3, 2];
    let mp = max_pool_fwd(&x, 2, &pools, 2);
    assert_eq!(mp.y, vec![-1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    // Row 1: the shadow's 0 beats b. Row 2: c attains 0 first. Row 3: the shadow comes first.
    assert_eq!(mp.argmax, vec![0, 0, 3, 3, 2, 2, 3, 3]);
    let dx = max_pool_bwd(&mp.argmax, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0], 2, 3);
    assert_eq!(dx, vec![1.0, 2.0, 0.0, 0.0, 5.0, 6.0]);
}

#[test]
fn pool_upsample_concat_gradients() {
    let mut rng = Rng::new(12);
    let (ns, c, nq, width) = (13, 5, 7, 4);
    let x = random_vec(&mut rng, ns * c, 1.0);
    let mut pools = Vec::new();
    for _ in 0..nq {
        let mut row: Vec<u32> = (0..width).map(|_| rng.below(ns + 1) as u32).collect();
        row.sort_unstable(); // shadows (ns) last, as in a real pool matrix
        pools.extend(row);
    }
    let wy = random_vec(&mut rng, nq * c, 1.0);
    let mp = max_pool_fwd(&x, c, &pools, width);
    let dx = max_pool_bwd(&mp.argmax, &wy, c, ns);
    check("max_pool", &x, &dx, |v| {
        dot(&max_pool_fwd(v, c, &pools, width).y, &wy)
    });

    let up: Vec<u32> = (0..nq * 2)
        .map(|t| {
            if t % 2 == 0 {
                rng.below(ns + 1) as u32
            } else {
                0
            }
        })
        .collect();
    let y = nearest_upsample_fwd(&x, c, &up, 2);
    for i in 0..nq {
        let s = up[2 * i] as usize;
        let want = if s < ns {
            x[s * c..(s + 1) * c].to_vec()
        } else {
            vec![0.0; c]
        };
        assert_eq!(&y[i * c..(i + 1) * c], &want[..]);
    }
    let dx = nearest_upsample_bwd(&wy, c, &up, 2, ns);
    check("upsample", &x, &dx, |v| {
        dot(&nearest_upsample_fwd(v, c, &up, 2), &wy)
    });

    let b = random_vec(&mut rng, nq * 3, 1.0);
    let a = random_vec(&mut rng, nq * c, 1.0);
    let wc = random_vec(&mut rng, nq * (c + 3), 1.0);
    let cat = concat_channels_fwd(&a, c, &b, 3);
    assert_eq!(&cat[c..c + 3], &b[..3]);
    let (da, db) = concat_channels_bwd(&wc, c, 3);
    check("concat a", &a, &da, |v| {
        dot(&concat_channels_fwd(v, c, &b, 3), &wc)
    });
    check("concat b", &b, &db, |v| {
        dot(&concat_channels_fwd(&a, c, v, 3), &wc)
    });
    let parts = concat_rows_bwd(&concat_rows_fwd(&[&a, &b]), &[a.len(), b.len()]);
    assert_eq!(parts, vec![a.clone(), b.clone()]);
}

// ---------------------------------------------------------------------------------------------
// Attention and the head's blocks

fn random_mha(rng: &mut Rng, d: usize) -> MhaWeights {
    let mut w = MhaWeights::zeros(d, HEADS);
    for (_, t) in w.tensors_mut() {
        *t = random_vec(rng, t.len(), 0.5);
    }
    w
}

#[test]
fn attention_of_identical_tokens_is_the_value_projection() {
    let mut rng = Rng::new(13);
    let (d, n) = (8, 5);
    let w = random_mha(&mut rng, d);
    let t = random_vec(&mut rng, d, 1.0);
    let x: Vec<f64> = (0..n).flat_map(|_| t.clone()).collect();
    let (y, _) = mha_fwd(&w, &x, n, None);
    // Uniform attention over equal values: out = (t Wv^T + bv) Wo^T + bo for every token.
    let v = linear_fwd(
        &t,
        1,
        &w.in_proj_weight[2 * d * d..],
        Some(&w.in_proj_bias[2 * d..]),
        d,
        d,
    );
    let want = linear_fwd(&v, 1, &w.out_proj_weight, Some(&w.out_proj_bias), d, d);
    for i in 0..n {
        assert_close("identical tokens", &y[i * d..(i + 1) * d], &want, 1e-12);
    }
}

#[test]
fn attention_two_tokens_by_hand() {
    // d = 4, 4 heads of width 1, identity projections, zero biases: head c attends with
    // softmax(q_c k_c) over the two tokens' channel c.
    let d = 4;
    let mut w = MhaWeights::zeros(d, HEADS);
    for r in 0..3 * d {
        w.in_proj_weight[r * d + r % d] = 1.0;
    }
    for r in 0..d {
        w.out_proj_weight[r * d + r] = 1.0;
    }
    let x = [1.0, 0.0, 2.0, -1.0, 0.5, 3.0, 0.0, 1.0];
    let (y, _) = mha_fwd(&w, &x, 2, None);
    for i in 0..2 {
        for c in 0..d {
            let (a, b) = (x[c], x[d + c]);
            let q = x[i * d + c];
            let (ea, eb) = ((q * a).exp(), (q * b).exp());
            let want = (ea * a + eb * b) / (ea + eb);
            assert!((y[i * d + c] - want).abs() < 1e-12, "token {i} channel {c}");
        }
    }
}

#[test]
fn attention_gradients() {
    let mut rng = Rng::new(14);
    for &(n, d, masked) in &[(1, 4, false), (7, 8, false), (6, 12, true)] {
        let w = random_mha(&mut rng, d);
        let x = random_vec(&mut rng, n * d, 1.0);
        let mask = dropout_mask(&mut rng, HEADS * n * n, 0.3);
        let mask = masked.then_some(&mask[..]);
        let wy = random_vec(&mut rng, n * d, 1.0);
        let (_, cache) = mha_fwd(&w, &x, n, mask);
        let (dx, g) = mha_bwd(&w, &x, n, mask, &cache, &wy);
        check("mha dx", &x, &dx, |v| dot(&mha_fwd(&w, v, n, mask).0, &wy));
        check_params(
            "mha",
            &w,
            &g,
            |w| dot(&mha_fwd(w, &x, n, mask).0, &wy),
            FdOptions::default(),
        );
    }
}

/// Random block weights; layer-norm weights near 1 so the normalised paths stay well scaled.
fn random_block(rng: &mut Rng, d_in: usize, d_hidden: usize, d_out: usize) -> EncoderBlockWeights {
    let mut w = EncoderBlockWeights::zeros(d_in, d_hidden, d_out, HEADS);
    for (name, t) in w.tensors_mut() {
        let base = if name.starts_with("norm") && name.ends_with("weight") {
            1.0
        } else {
            0.0
        };
        *t = random_vec(rng, t.len(), 0.5)
            .iter()
            .map(|v| base + v)
            .collect();
    }
    w
}

/// Dropout masks for one block (p = 0.1), owned.
struct Masks(Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

impl Masks {
    fn new(rng: &mut Rng, n: usize, w: &EncoderBlockWeights) -> Self {
        Masks(
            dropout_mask(rng, HEADS * n * n, DROPOUT_P),
            dropout_mask(rng, n * w.d_in, DROPOUT_P),
            dropout_mask(rng, n * w.d_hidden, DROPOUT_P),
            dropout_mask(rng, n * w.d_out, DROPOUT_P),
        )
    }

    fn view(&self) -> BlockMasks<'_> {
        BlockMasks {
            attn: Some(&self.0),
            attn_out: Some(&self.1),
            hidden: Some(&self.2),
            ff_out: Some(&self.3),
        }
    }
}

#[test]
fn encoder_block_gradients() {
    let mut rng = Rng::new(15);
    let cases = [
        (FeedForward::NoResidual, 5, 8, 12, 10, true),
        (FeedForward::NoResidual, 1, 4, 6, 7, false),
        (FeedForward::Residual, 6, 8, 12, 8, true),
    ];
    for &(kind, n, di, dh, dout, train) in &cases {
        let w = random_block(&mut rng, di, dh, dout);
        let x = random_vec(&mut rng, n * di, 1.0);
        let masks = Masks::new(&mut rng, n, &w);
        let m = if train {
            masks.view()
        } else {
            BlockMasks::default()
        };
        let wy = random_vec(&mut rng, n * dout, 1.0);
        let (_, cache) = encoder_block_fwd(&w, kind, &x, n, m);
        let (dx, g) = encoder_block_bwd(&w, kind, &x, n, m, &cache, &wy);
        let label = format!("{kind:?} block n={n}");
        check(&label, &x, &dx, |v| {
            dot(&encoder_block_fwd(&w, kind, v, n, m).0, &wy)
        });
        let loss = |w: &EncoderBlockWeights| dot(&encoder_block_fwd(w, kind, &x, n, m).0, &wy);
        check_params(&label, &w, &g, loss, FdOptions::default());
    }
}

// ---------------------------------------------------------------------------------------------
// NetVLAD

fn random_netvlad(rng: &mut Rng, d: usize, k: usize, o: usize) -> NetVladWeights {
    let mut w = NetVladWeights::zeros(d, k, o);
    for (_, t) in w.tensors_mut() {
        *t = random_vec(rng, t.len(), 0.5);
    }
    w
}

#[test]
fn netvlad_descriptor_has_unit_norm() {
    let mut rng = Rng::new(16);
    let w = random_netvlad(&mut rng, 6, 3, 5);
    let x = random_vec(&mut rng, 9 * 6, 1.0);
    let (y, cache) = netvlad_fwd(&w, &x, 9);
    assert_eq!(y.len(), 5);
    assert!((y.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12);
    // Each cluster column is a unit vector, so the flat vector has norm sqrt(K) before step 4.
    assert!((cache.flat_norm - 3f64.sqrt()).abs() < 1e-12);
    for r in 0..9 {
        assert!((cache.assign[r * 3..r * 3 + 3].iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn netvlad_gradients() {
    let mut rng = Rng::new(17);
    for &(n, d, k, o) in &[(1, 5, 3, 4), (7, 6, 5, 3)] {
        let w = random_netvlad(&mut rng, d, k, o);
        let x = random_vec(&mut rng, n * d, 1.0);
        let wy = random_vec(&mut rng, o, 1.0);
        let (_, cache) = netvlad_fwd(&w, &x, n);
        let (dx, g) = netvlad_bwd(&w, &x, n, &cache, &wy);
        check("netvlad dx", &x, &dx, |v| {
            dot(&netvlad_fwd(&w, v, n).0, &wy)
        });
        check_params(
            "netvlad",
            &w,
            &g,
            |w| dot(&netvlad_fwd(w, &x, n).0, &wy),
            FdOptions::default(),
        );
    }
}

#[test]
fn l2_normalize_of_zero_is_zero_with_clamped_gradient() {
    let (y, norm) = l2_normalize_fwd(&[0.0, 0.0]);
    assert_eq!((y, norm), (vec![0.0, 0.0], 0.0));
    assert_eq!(
        l2_normalize_bwd(&[0.0, 0.0], 0.0, &[1e-12, 0.0]),
        vec![1.0, 0.0]
    );
}

// ---------------------------------------------------------------------------------------------
// Losses and optimisers

#[test]
fn cross_entropy_values_and_gradients() {
    let (loss, grad) = cross_entropy(&[0.0; 10], &[3, -1], 5);
    assert!((loss - 5f64.ln()).abs() < 1e-12);
    assert_close("ignored row", &grad[5..], &[0.0; 5], 0.0);
    assert_eq!(cross_entropy(&[1.0, 2.0], &[-1], 2), (0.0, vec![0.0, 0.0]));
    let mut rng = Rng::new(18);
    let (n, c) = (65, 7);
    let logits = random_vec(&mut rng, n * c, 3.0);
    let labels: Vec<i32> = (0..n).map(|_| rng.below(c + 2) as i32 - 2).collect();
    let (_, grad) = cross_entropy(&logits, &labels, c);
    check("cross_entropy", &logits, &grad, |v| {
        cross_entropy(v, &labels, c).0
    });
}

#[test]
fn weighted_cross_entropy_values_and_gradients() {
    // Two rows of 2 classes, logits 0: each row's loss is ln 2, whatever the weights; with
    // weights 1 and 3 the mean is still ln 2 and the rows' gradients scale as 1/4 and 3/4.
    let w = [1.0, 3.0];
    let (loss, grad) = weighted_cross_entropy(&[0.0; 4], &[0, 1], 2, Some(&w));
    assert!((loss - 2f64.ln()).abs() < 1e-12, "loss {loss}");
    assert_close("row 0", &grad[..2], &[-0.125, 0.125], 1e-12);
    assert_close("row 1", &grad[2..], &[0.375, -0.375], 1e-12);
    // Unequal row losses: (1 l0 + 3 l1) / 4.
    let logits = [2.0, 0.0, 0.0, 1.0];
    let l0 = (2f64.exp() + 1.0).ln() - 2.0;
    let l1 = (1.0 + 1f64.exp()).ln() - 1.0;
    let (loss, _) = weighted_cross_entropy(&logits, &[0, 1], 2, Some(&w));
    assert!((loss - (l0 + 3.0 * l1) / 4.0).abs() < 1e-12, "loss {loss}");
    // Only zero-weight rows: 0 and a zero gradient.
    let (loss, grad) = weighted_cross_entropy(&logits, &[0, -1], 2, Some(&[0.0, 1.0]));
    assert_eq!((loss, grad), (0.0, vec![0.0; 4]));
    // Unit weights are the unweighted loss.
    let mut rng = Rng::new(19);
    let (n, c) = (65, 7);
    let logits = random_vec(&mut rng, n * c, 3.0);
    let labels: Vec<i32> = (0..n).map(|_| rng.below(c + 2) as i32 - 2).collect();
    assert_eq!(
        weighted_cross_entropy(&logits, &labels, c, Some(&[1.0; 7])),
        cross_entropy(&logits, &labels, c)
    );
    let w: Vec<f64> = (0..c).map(|k| 0.25 + k as f64).collect();
    let (_, grad) = weighted_cross_entropy(&logits, &labels, c, Some(&w));
    check("weighted cross_entropy", &logits, &grad, |v| {
        weighted_cross_entropy(v, &labels, c, Some(&w)).0
    });
}

#[test]
fn lazy_quadruplet_by_hand() {
    // 1-d descriptors: a = 0, p = (0.1, 0.3), negatives 0.4, 1..5, n* = 0.45.
    let desc = [0.0, 0.1, 0.3, 0.4, 1.0, 2.0, 3.0, 4.0, 5.0, 0.45];
    let loss = lazy_quadruplet_fwd(&desc, 1, TUPLE_POSITIVES, TUPLE_NEGATIVES);
    // [0.1 + 0.5 - 0.4]_+ = 0.2 and [0.1 + 0.2 - 0.05]_+ = 0.25.
    assert!((loss - 0.45).abs() < 1e-12, "loss {loss}");
    let g = lazy_quadruplet_bwd(&desc, 1, TUPLE_POSITIVES, TUPLE_NEGATIVES);
    // L = 2 |a - p1| + 0.7 - |a - n1| - |n* - n1|: d/da = -2 + 1, d/dp1 = 2,
    // d/dn1 = -1 + 1 = 0, d/dn* = -1; p2 and the other negatives get nothing.
    assert_close(
        "quad grad",
        &g,
        &[-1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
        1e-12,
    );
}

#[test]
fn lazy_quadruplet_gradients() {
    let mut rng = Rng::new(19);
    let dim = 6;
    let desc = random_vec(&mut rng, 10 * dim, 0.3);
    let f = |v: &[f64]| lazy_quadruplet_fwd(v, dim, TUPLE_POSITIVES, TUPLE_NEGATIVES);
    assert!(
        f(&desc) > 0.0,
        "both hinges inactive: the check would be vacuous"
    );
    let g = lazy_quadruplet_bwd(&desc, dim, TUPLE_POSITIVES, TUPLE_NEGATIVES);
    assert!(g.iter().filter(|v| **v != 0.0).count() >= 3 * dim);
    check("lazy_quadruplet", &desc, &g, f);
}

#[test]
fn mean_quadruplet_by_hand() {
    // 1-d: a = 0, p = (0.1, 0.3), negatives 0.4, 0.5, 2..5, n* = 0.45: two negatives in each
    // term, so the mean differs from the lazy loss over 6.
    let desc = [0.0, 0.1, 0.3, 0.4, 0.5, 2.0, 3.0, 4.0, 5.0, 0.45];
    let (p, n) = (TUPLE_POSITIVES, TUPLE_NEGATIVES);
    let loss = quadruplet_fwd(&desc, 1, p, n, Quadruplet::Mean);
    // ([0.6 - 0.4] + [0.6 - 0.5] + [0.3 - 0.05] + [0.3 - 0.05]) / 6.
    assert!((loss - 0.8 / 6.0).abs() < 1e-12, "loss {loss}");
    assert_eq!(
        quadruplet_fwd(&desc, 1, p, n, Quadruplet::Lazy),
        lazy_quadruplet_fwd(&desc, 1, p, n)
    );
    let g = quadruplet_bwd(&desc, 1, p, n, Quadruplet::Mean);
    // Four active hinges, each 1/6 (|a - p1| - |x - n_i|): a gets -1 from each and +1 from
    // the two first-term hinges, p1 +4, n1 -1 + 1, n2 -1 - 1, n* -1 + 1.
    let want: Vec<f64> = [-2.0, 4.0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        .iter()
        .map(|v| v / 6.0)
        .collect();
    assert_close("mean quad grad", &g, &want, 1e-12);
}

#[test]
fn mean_quadruplet_gradients() {
    let mut rng = Rng::new(23);
    let dim = 5;
    let desc = random_vec(&mut rng, 10 * dim, 0.3);
    let (p, n) = (TUPLE_POSITIVES, TUPLE_NEGATIVES);
    let f = |v: &[f64]| quadruplet_fwd(v, dim, p, n, Quadruplet::Mean);
    let lazy = lazy_quadruplet_fwd(&desc, dim, p, n);
    assert!(f(&desc) > 0.0 && f(&desc) < lazy, "{} {lazy}", f(&desc));
    let g = quadruplet_bwd(&desc, dim, p, n, Quadruplet::Mean);
    // More rows than the lazy loss's four reach a gradient.
    assert!(
        g.chunks(dim)
            .filter(|r| r.iter().any(|v| *v != 0.0))
            .count()
            > 4
    );
    check("mean_quadruplet", &desc, &g, f);
}

#[test]
fn sgd_matches_torch_by_hand() {
    let cfg = SgdConfig {
        lr: 0.1,
        momentum: 0.9,
        weight_decay: 0.01,
        clip: Some(100.0),
    };
    let (mut p, mut buf) = (vec![1.0, 1.0], vec![0.0, 0.0]);
    sgd_step(&mut p, &[0.5, 500.0], &mut buf, &cfg);
    // Element 0: g = 0.5 + 0.01 = 0.51, buf = 0.51, p = 0.949.
    // Element 1: clipped to 100 first, then g = 100.01, p = 1 - 10.001.
    assert_close("sgd step 1", &p, &[0.949, 1.0 - 10.001], 1e-12);
    sgd_step(&mut p, &[0.5, 0.0], &mut buf, &cfg);
    // g = 0.5 + 0.00949, buf = 0.9 * 0.51 + 0.50949 = 0.96849, p = 0.949 - 0.096849.
    assert!((p[0] - 0.852151).abs() < 1e-12, "sgd step 2: {}", p[0]);
}

#[test]
fn adam_matches_torch_by_hand() {
    let cfg = AdamConfig::new(0.1, 0.0);
    let (mut p, mut m, mut v) = (vec![1.0], vec![0.0], vec![0.0]);
    adam_step(&mut p, &[0.5], &mut m, &mut v, 1, &cfg);
    // Bias correction makes the first steps exactly lr * g / (|g| + eps').
    assert!((p[0] - 0.9).abs() < 1e-8, "adam step 1: {}", p[0]);
    adam_step(&mut p, &[0.5], &mut m, &mut v, 2, &cfg);
    assert!((p[0] - 0.8).abs() < 1e-8, "adam step 2: {}", p[0]);
    assert!((m[0] - 0.095).abs() < 1e-15 && (v[0] - 0.00049975).abs() < 1e-15);
    // L2 decay is added to the gradient: -0.05 + 0.1 * 1 > 0, so the parameter goes down.
    let cfg = AdamConfig::new(0.1, 0.1);
    let (mut p, mut m, mut v) = (vec![1.0], vec![0.0], vec![0.0]);
    adam_step(&mut p, &[-0.05], &mut m, &mut v, 1, &cfg);
    assert!((p[0] - 0.9).abs() < 1e-6, "adam with decay: {}", p[0]);
}

// ---------------------------------------------------------------------------------------------
// End to end: one tiny resnet bottleneck block and one tiny attention head

/// Named tensors of a composition, for [`check_params`].
#[derive(Clone)]
struct Named(Vec<(String, Vec<f64>)>);

impl Params for Named {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        self.0.iter_mut().map(|(n, t)| (n.clone(), t)).collect()
    }
}

impl Named {
    fn get(&self, i: usize) -> &[f64] {
        &self.0[i].1
    }
}

/// resnetb(in, out) at one level, training mode: main = unary1 -> KPConv -> BN -> LReLU ->
/// unary2 (no ReLU); shortcut = unary (no ReLU); out = LReLU(main + shortcut).
struct Resnet {
    hood: Hood,
    kp: Vec<[f64; 3]>,
    c_in: usize,
    c_mid: usize,
    c_out: usize,
}

const RESNET_TENSORS: [&str; 13] = [
    "x",
    "unary1.mlp.weight",
    "unary1.batch_norm.weight",
    "unary1.batch_norm.bias",
    "KPConv.weights",
    "batch_norm_conv.weight",
    "batch_norm_conv.bias",
    "unary2.mlp.weight",
    "unary2.batch_norm.weight",
    "unary2.batch_norm.bias",
    "unary_shortcut.mlp.weight",
    "unary_shortcut.batch_norm.weight",
    "unary_shortcut.batch_norm.bias",
];

/// Intermediate values of [`Resnet::forward`]: (pre-BN, BN stats, post-BN) per normalised stage.
struct Tape {
    u1: (Vec<f64>, NormStats, Vec<f64>),
    conv_in: Vec<f64>,
    conv: (Vec<f64>, NormStats, Vec<f64>),
    u2_in: Vec<f64>,
    u2: (Vec<f64>, NormStats, Vec<f64>),
    sc: (Vec<f64>, NormStats, Vec<f64>),
    sum: Vec<f64>,
}

fn unary(
    x: &[f64],
    n: usize,
    w: &[f64],
    g: &[f64],
    b: &[f64],
    ci: usize,
    co: usize,
) -> (Vec<f64>, NormStats, Vec<f64>) {
    let lin = linear_fwd(x, n, w, None, ci, co);
    let (y, stats) = batch_norm_train_fwd(&lin, n, co, g, b);
    (lin, stats, y)
}

impl Resnet {
    fn n(&self) -> usize {
        self.hood.supports.len()
    }

    fn forward(&self, p: &Named) -> (Vec<f64>, Tape) {
        let (n, ci, cm, co) = (self.n(), self.c_in, self.c_mid, self.c_out);
        let u1 = unary(p.get(0), n, p.get(1), p.get(2), p.get(3), ci, cm);
        let conv_in = leaky_relu_fwd(&u1.2, LEAKY_SLOPE);
        let geo = self.hood.geo(KernelPoints::Shared(&self.kp), SIGMA);
        let k = kpconv_fwd(&geo, &conv_in, cm, p.get(4), cm);
        let (kb, ks) = batch_norm_train_fwd(&k, n, cm, p.get(5), p.get(6));
        let conv = (k, ks, kb);
        let u2_in = leaky_relu_fwd(&conv.2, LEAKY_SLOPE);
        let u2 = unary(&u2_in, n, p.get(7), p.get(8), p.get(9), cm, co);
        let sc = unary(p.get(0), n, p.get(10), p.get(11), p.get(12), ci, co);
        let sum: Vec<f64> = u2.2.iter().zip(&sc.2).map(|(a, b)| a + b).collect();
        (
            leaky_relu_fwd(&sum, LEAKY_SLOPE),
            Tape {
                u1,
                conv_in,
                conv,
                u2_in,
                u2,
                sc,
                sum,
            },
        )
    }

    fn backward(&self, p: &Named, t: &Tape, dy: &[f64]) -> Named {
        let (n, ci, cm, co) = (self.n(), self.c_in, self.c_mid, self.c_out);
        let dsum = leaky_relu_bwd(&t.sum, dy, LEAKY_SLOPE);
        let bn_u2 = batch_norm_train_bwd(&t.u2.0, co, &t.u2.1, p.get(8), &dsum);
        let lin_u2 = linear_bwd(&t.u2_in, n, p.get(7), cm, co, &bn_u2.dx);
        let dconv = leaky_relu_bwd(&t.conv.2, &lin_u2.dx, LEAKY_SLOPE);
        let bn_conv = batch_norm_train_bwd(&t.conv.0, cm, &t.conv.1, p.get(5), &dconv);
        let geo = self.hood.geo(KernelPoints::Shared(&self.kp), SIGMA);
        let kg = kpconv_bwd(&geo, &t.conv_in, cm, p.get(4), cm, &bn_conv.dx);
        let du1 = leaky_relu_bwd(&t.u1.2, &kg.dx, LEAKY_SLOPE);
        let bn_u1 = batch_norm_train_bwd(&t.u1.0, cm, &t.u1.1, p.get(2), &du1);
        let lin_u1 = linear_bwd(p.get(0), n, p.get(1), ci, cm, &bn_u1.dx);
        let bn_sc = batch_norm_train_bwd(&t.sc.0, co, &t.sc.1, p.get(11), &dsum);
        let lin_sc = linear_bwd(p.get(0), n, p.get(10), ci, co, &bn_sc.dx);
        let dx: Vec<f64> = lin_u1
            .dx
            .iter()
            .zip(&lin_sc.dx)
            .map(|(a, b)| a + b)
            .collect();
        let grads = [
            dx,
            lin_u1.dw,
            bn_u1.dweight,
            bn_u1.dbias,
            kg.dw,
            bn_conv.dweight,
            bn_conv.dbias,
            lin_u2.dw,
            bn_u2.dweight,
            bn_u2.dbias,
            lin_sc.dw,
            bn_sc.dweight,
            bn_sc.dbias,
        ];
        Named(
            RESNET_TENSORS
                .iter()
                .map(|s| s.to_string())
                .zip(grads)
                .collect(),
        )
    }
}

#[test]
fn tiny_resnet_block_end_to_end() {
    let mut rng = Rng::new(20);
    let (n, width, c_in, c_out) = (20, 6, 5, 12);
    let c_mid = c_out / 4;
    let mut hood = random_hood(&mut rng, n, n, width);
    hood.queries = hood.supports.clone();
    for (i, row) in hood.neighbors.chunks_exact_mut(width).enumerate() {
        row[0] = i as u32; // a conv neighbourhood starts with the point itself
    }
    let net = Resnet {
        hood,
        kp: random_points(&mut rng, K, 0.5),
        c_in,
        c_mid,
        c_out,
    };
    let shapes = [
        n * c_in,
        c_mid * c_in,
        c_mid,
        c_mid,
        K * c_mid * c_mid,
        c_mid,
        c_mid,
        c_out * c_mid,
        c_out,
        c_out,
        c_out * c_in,
        c_out,
        c_out,
    ];
    let p = Named(
        RESNET_TENSORS
            .iter()
            .zip(shapes)
            .map(|(name, len)| {
                let base = if name.ends_with("norm.weight") || name.ends_with("conv.weight") {
                    1.0
                } else {
                    0.0
                };
                (
                    name.to_string(),
                    random_vec(&mut rng, len, 0.5)
                        .iter()
                        .map(|v| base + v)
                        .collect(),
                )
            })
            .collect(),
    );
    let wy = random_vec(&mut rng, n * c_out, 1.0);
    let (_, tape) = net.forward(&p);
    let g = net.backward(&p, &tape, &wy);
    check_params(
        "resnetb",
        &p,
        &g,
        |p| dot(&net.forward(p).0, &wy),
        FdOptions::default(),
    );
}

/// The tiny head: per-tap blocks on F2, F4, F5, token concatenation, one transformer layer,
/// NetVLAD (with its linear and the final L2 normalisation). The taps are inputs too.
#[derive(Clone)]
struct Head {
    taps: [Vec<f64>; 3],
    rows: [usize; 3],
    blocks: [EncoderBlockWeights; 3],
    te: EncoderBlockWeights,
    vlad: NetVladWeights,
}

impl Params for Head {
    fn tensors(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        let mut v: Vec<(String, &mut Vec<f64>)> = Vec::new();
        for (name, t) in ["F2", "F4", "F5"].iter().zip(self.taps.iter_mut()) {
            v.push((name.to_string(), t));
        }
        for (prefix, b) in ["TE_2", "TE_4", "TE_5"].iter().zip(self.blocks.iter_mut()) {
            v.extend(
                b.tensors_mut()
                    .into_iter()
                    .map(|(n, t)| (format!("{prefix}.{n}"), t)),
            );
        }
        v.extend(
            self.te
                .tensors_mut()
                .into_iter()
                .map(|(n, t)| (format!("TE.layers.0.{n}"), t)),
        );
        v.extend(
            self.vlad
                .tensors_mut()
                .into_iter()
                .map(|(n, t)| (format!("vlad_layer.{n}"), t)),
        );
        v
    }
}

struct HeadMasks {
    taps: [Masks; 3],
    te: Masks,
}

impl Head {
    fn forward(&self, m: &HeadMasks) -> (Vec<f64>, Vec<f64>) {
        let outs: Vec<Vec<f64>> = (0..3)
            .map(|t| {
                encoder_block_fwd(
                    &self.blocks[t],
                    FeedForward::NoResidual,
                    &self.taps[t],
                    self.rows[t],
                    m.taps[t].view(),
                )
                .0
            })
            .collect();
        let tokens = concat_rows_fwd(&[&outs[0], &outs[1], &outs[2]]);
        let n: usize = self.rows.iter().sum();
        let (z, _) = encoder_block_fwd(&self.te, FeedForward::Residual, &tokens, n, m.te.view());
        (netvlad_fwd(&self.vlad, &z, n).0, tokens)
    }

    fn backward(&self, m: &HeadMasks, dy: &[f64]) -> Head {
        let n: usize = self.rows.iter().sum();
        let (tap_out, tap_cache): (Vec<_>, Vec<_>) = (0..3)
            .map(|t| {
                encoder_block_fwd(
                    &self.blocks[t],
                    FeedForward::NoResidual,
                    &self.taps[t],
                    self.rows[t],
                    m.taps[t].view(),
                )
            })
            .unzip();
        let tokens = concat_rows_fwd(&[&tap_out[0], &tap_out[1], &tap_out[2]]);
        let (z, te_cache) =
            encoder_block_fwd(&self.te, FeedForward::Residual, &tokens, n, m.te.view());
        let (_, vcache) = netvlad_fwd(&self.vlad, &z, n);
        let (dz, vlad) = netvlad_bwd(&self.vlad, &z, n, &vcache, dy);
        let (dtokens, te) = encoder_block_bwd(
            &self.te,
            FeedForward::Residual,
            &tokens,
            n,
            m.te.view(),
            &te_cache,
            &dz,
        );
        let lens: Vec<usize> = tap_out.iter().map(|o| o.len()).collect();
        let parts = concat_rows_bwd(&dtokens, &lens);
        let mut taps: [Vec<f64>; 3] = Default::default();
        let mut blocks = self.blocks.clone();
        for t in 0..3 {
            let (dx, g) = encoder_block_bwd(
                &self.blocks[t],
                FeedForward::NoResidual,
                &self.taps[t],
                self.rows[t],
                m.taps[t].view(),
                &tap_cache[t],
                &parts[t],
            );
            taps[t] = dx;
            blocks[t] = g;
        }
        Head {
            taps,
            rows: self.rows,
            blocks,
            te,
            vlad,
        }
    }
}

#[test]
fn tiny_head_end_to_end() {
    let mut rng = Rng::new(21);
    let (width, ff, clusters, out) = (16, 32, 4, 8);
    let rows = [5, 4, 3];
    let dims = [8, 12, 16];
    let taps = [0, 1, 2].map(|t| random_vec(&mut rng, rows[t] * dims[t], 1.0));
    let blocks = [0, 1, 2].map(|t| random_block(&mut rng, dims[t], width, width));
    let te = random_block(&mut rng, width, ff, width);
    let vlad = random_netvlad(&mut rng, width, clusters, out);
    let head = Head {
        taps,
        rows,
        blocks,
        te,
        vlad,
    };
    let masks = HeadMasks {
        taps: [0, 1, 2].map(|t| Masks::new(&mut rng, rows[t], &head.blocks[t])),
        te: Masks::new(&mut rng, rows.iter().sum(), &head.te),
    };
    let (desc, tokens) = head.forward(&masks);
    assert_eq!(tokens.len(), 12 * width);
    assert!(
        (dot(&desc, &desc) - 1.0).abs() < 1e-12,
        "the descriptor is L2-normalised"
    );
    let wy = random_vec(&mut rng, out, 1.0);
    let grads = head.backward(&masks, &wy);
    check_params(
        "head",
        &head,
        &grads,
        |h| dot(&h.forward(&masks).0, &wy),
        FdOptions::default(),
    );
}
