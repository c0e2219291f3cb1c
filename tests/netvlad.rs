//! NetVLAD on the GPU against the f64 reference of `cpu::netvlad`: the descriptor and every
//! gradient (dx, cluster centres, FC1 weight and bias, FC2 weight and bias) at awkward token
//! counts, widths and cluster counts, the paper's 1024 x 64 -> 256 layer (the 64 MB FC2), both
//! portable and subgroup matrix kernels, a clamped (all-zero) cluster column, accumulation, and
//! stacked clouds (segments) against each cloud alone.
//! Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::netvlad::{self as reference};
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::matmul::Variant;
use aegis::ops::netvlad::{self as vlad, NetVladGradients, NetVladWeights};
use aegis::rng::Rng;
use aegis::Gpu;

const REL: f32 = 1e-3;
const ABS: f32 = 1e-5;

struct Case {
    n: usize,
    x: Vec<f64>,
    dy: Vec<f64>,
    w: reference::NetVladWeights,
}

fn uniform64(rng: &mut Rng, len: usize, scale: f64) -> Vec<f64> {
    // Rounded to f32 so both sides see the same inputs.
    (0..len)
        .map(|_| f64::from((scale * (2.0 * rng.f64() - 1.0)) as f32))
        .collect()
}

impl Case {
    fn new(seed: u64, n: usize, (d, k, o): (usize, usize, usize)) -> Case {
        let mut rng = Rng::new(seed);
        let mut w = reference::NetVladWeights::zeros(d, k, o);
        w.cluster_centers = uniform64(&mut rng, d * k, 1.0 / (d as f64).sqrt());
        w.fc1_weight = uniform64(&mut rng, k * d, (3.0 / d as f64).sqrt());
        w.fc1_bias = uniform64(&mut rng, k, 0.5);
        w.fc2_weight = uniform64(&mut rng, o * d * k, (3.0 / (d * k) as f64).sqrt());
        w.fc2_bias = uniform64(&mut rng, o, 0.01);
        Case {
            n,
            x: uniform64(&mut rng, n * d, 1.0),
            dy: uniform64(&mut rng, o, 1.0),
            w,
        }
    }

    fn label(&self, what: &str, v: Option<Variant>) -> String {
        format!(
            "netvlad n={} D={} K={} O={} {v:?}: {what}",
            self.n, self.w.dim, self.w.clusters, self.w.out_dim
        )
    }
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

struct Got {
    y: Vec<f32>,
    dx: Vec<f32>,
    grads: reference::NetVladWeights,
}

fn run_gpu(gpu: &Gpu, case: &Case, variant: Option<Variant>) -> Got {
    let w = &case.w;
    let (n, d) = (case.n, w.dim);
    let wt = NetVladWeights::upload(gpu, w).unwrap();
    let g = NetVladWeights::zeros(gpu, d, w.clusters, w.out_dim).unwrap();
    let x = gpu.upload(&f32s(&case.x), &[n, d]).unwrap();
    let dy = gpu.upload(&f32s(&case.dy), &[w.out_dim]).unwrap();
    let y = gpu.empty(&[w.out_dim], DType::F32).unwrap();
    let dx = gpu.empty(&[n, d], DType::F32).unwrap();
    let mut r = gpu.recorder("netvlad test");
    for t in [
        &y,
        &dx,
        &g.cluster_centers,
        &g.fc1_weight,
        &g.fc1_bias,
        &g.fc2_weight,
        &g.fc2_bias,
    ] {
        elementwise::fill(&mut r, t, f32::NAN).unwrap();
    }
    let cache = vlad::netvlad_forward(&mut r, &wt, &x, &y, variant).unwrap();
    let grads = NetVladGradients {
        dx: Some(&dx),
        weights: &g,
        accumulate: false,
    };
    vlad::netvlad_backward(&mut r, &wt, &x, &cache, &dy, &grads, variant).unwrap();
    r.submit().unwrap();
    Got {
        y: gpu.read::<f32>(&y).unwrap(),
        dx: gpu.read::<f32>(&dx).unwrap(),
        grads: g.download(gpu).unwrap(),
    }
}

fn check(gpu: &Gpu, case: &Case, variant: Option<Variant>) {
    let got = run_gpu(gpu, case, variant);
    let (y, cache) = reference::netvlad_fwd(&case.w, &case.x, case.n);
    let (dx, mut grads) = reference::netvlad_bwd(&case.w, &case.x, case.n, &cache, &case.dy);
    common::assert_close(&got.y, &f32s(&y), REL, ABS, &case.label("y", variant));
    common::assert_close(&got.dx, &f32s(&dx), REL, ABS, &case.label("dx", variant));
    let mut got_grads = got.grads;
    for ((name, want), (_, g)) in grads.tensors_mut().into_iter().zip(got_grads.tensors_mut()) {
        common::assert_close(&f32s(g), &f32s(want), REL, ABS, &case.label(name, variant));
    }
}

#[test]
fn awkward_sizes_match_the_reference() {
    let gpu = common::gpu();
    let shapes = [
        (1usize, (8usize, 5usize, 16usize)),
        (7, (12, 3, 7)),
        (65, (64, 64, 33)),
        (300, (12, 7, 256)),
        (300, (8, 64, 1)),
    ];
    for (i, &(n, dims)) in shapes.iter().enumerate() {
        check(&gpu, &Case::new(10 + i as u64, n, dims), None);
    }
}

#[test]
fn the_paper_layer_with_every_matrix_kernel() {
    let gpu = common::gpu();
    // D = 1024, K = 64, O = 256: FC2 is 256 x 65,536 (64 MB), bound whole.
    let case = Case::new(30, 65, (1024, 64, 256));
    for variant in [Variant::Register, Variant::Subgroup] {
        if variant.available(&gpu) {
            check(&gpu, &case, Some(variant));
        }
    }
}

#[test]
fn the_portable_path_matches_on_a_plain_device() {
    let plain = common::gpu_plain();
    check(&plain, &Case::new(40, 65, (12, 7, 9)), None);
}

#[test]
fn a_cluster_whose_residual_vanishes_uses_the_clamped_norm() {
    let gpu = common::gpu();
    // One token equal to every centre column k = 0 would be hard to build; instead put all
    // assignment mass on cluster 0 (huge bias) and its centre at the single token: V_0 = 0, and
    // the other clusters carry ~zero mass, so their columns are tiny and clamped too.
    let mut case = Case::new(50, 1, (8, 3, 5));
    case.w.fc1_bias = vec![60.0, 0.0, 0.0];
    case.w.fc1_weight = vec![0.0; 3 * 8];
    for d in 0..8 {
        case.w.cluster_centers[d * 3] = case.x[d];
    }
    let got = run_gpu(&gpu, &case, None);
    let (y, cache) = reference::netvlad_fwd(&case.w, &case.x, case.n);
    assert!(
        cache.col_norms[0] <= reference::L2_EPS,
        "{:?}",
        cache.col_norms
    );
    common::assert_close(&got.y, &f32s(&y), REL, ABS, "clamped y");
    // The clamped columns' gradients are g / eps, up to ~1e12: compared relatively, each
    // tensor against its own scale.
    let (dx, mut grads) = reference::netvlad_bwd(&case.w, &case.x, case.n, &cache, &case.dy);
    let scaled = |got: &[f32], want: &[f64], what: &str| {
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())) as f32;
        common::assert_close(got, &f32s(want), 1e-3, 1e-4 * scale.max(1.0), what);
    };
    scaled(&got.dx, &dx, "clamped dx");
    let mut got_grads = got.grads;
    for ((name, want), (_, g)) in grads.tensors_mut().into_iter().zip(got_grads.tensors_mut()) {
        if name.starts_with("FC_1") {
            // The assignment's gradient da_0 = x . dV_0 - c_0 . dV_0 subtracts two terms near
            // 1e25 here (both norms clamped: dV ~ g / eps^2) that are equal in exact arithmetic
            // (c_0 = x); in f32 their rounding swamps the softmax's O(0.1) terms, which the
            // reference, forming x - c_0 first, keeps. Only this doubly clamped case (V near 0
            // in every cluster, so the descriptor's own norm is clamped too) meets it: finite
            // is what can be asked.
            assert!(g.iter().all(|v| v.is_finite()), "clamped d{name}");
            continue;
        }
        scaled(&f32s(g), want, &format!("clamped d{name}"));
    }
}

#[test]
fn accumulation_adds_to_existing_gradients() {
    let gpu = common::gpu();
    let case = Case::new(60, 7, (12, 5, 6));
    let once = run_gpu(&gpu, &case, None);
    let w = &case.w;
    let wt = NetVladWeights::upload(&gpu, w).unwrap();
    let g = NetVladWeights::zeros(&gpu, w.dim, w.clusters, w.out_dim).unwrap();
    let x = gpu.upload(&f32s(&case.x), &[case.n, w.dim]).unwrap();
    let dy = gpu.upload(&f32s(&case.dy), &[w.out_dim]).unwrap();
    let y = gpu.empty(&[w.out_dim], DType::F32).unwrap();
    let dx = gpu.zeros(&[case.n, w.dim], DType::F32).unwrap();
    let mut r = gpu.recorder("accumulate");
    let cache = vlad::netvlad_forward(&mut r, &wt, &x, &y, None).unwrap();
    let grads = NetVladGradients {
        dx: Some(&dx),
        weights: &g,
        accumulate: true,
    };
    for _ in 0..2 {
        vlad::netvlad_backward(&mut r, &wt, &x, &cache, &dy, &grads, None).unwrap();
    }
    r.submit().unwrap();
    let double = |v: &[f32]| v.iter().map(|x| 2.0 * x).collect::<Vec<f32>>();
    common::assert_close(&gpu.read(&dx).unwrap(), &double(&once.dx), 1e-5, 1e-6, "dx");
    let mut twice = g.download(&gpu).unwrap();
    let mut base = once.grads;
    for ((name, t), (_, b)) in twice.tensors_mut().into_iter().zip(base.tensors_mut()) {
        common::assert_close(&f32s(t), &double(&f32s(b)), 1e-5, 1e-6, name);
    }
}

#[test]
fn wrong_shapes_are_errors() {
    let gpu = common::gpu();
    let w = NetVladWeights::zeros(&gpu, 8, 4, 5).unwrap();
    let mut r = gpu.recorder("errors");
    let x = gpu.zeros(&[3, 9], DType::F32).unwrap();
    let y = gpu.zeros(&[5], DType::F32).unwrap();
    assert!(vlad::netvlad_forward(&mut r, &w, &x, &y, None).is_err());
    let x = gpu.zeros(&[3, 8], DType::F32).unwrap();
    let short = gpu.zeros(&[4], DType::F32).unwrap();
    assert!(vlad::netvlad_forward(&mut r, &w, &x, &short, None).is_err());
    assert!(vlad::netvlad_forward(&mut r, &w, &x, &y, None).is_ok());
}

/// Stacked clouds (`netvlad_forward_segments`): one descriptor per segment, each matching the
/// reference of that segment alone and bit for bit the GPU's descriptor of it alone; dx per
/// segment and the weight gradients summed over the segments, from one gradient per cloud.
/// Segments of 1, 40, 7 and 130 rows, at the tiny head's sizes and a wider one.
#[test]
fn stacked_clouds_give_each_its_own_descriptor() {
    let gpu = common::gpu();
    let segments = [1usize, 40, 7, 130];
    let total: usize = segments.iter().sum();
    for (seed, dims @ (d, k, o)) in [(5u64, (128usize, 8usize, 32usize)), (6, (12, 64, 7))] {
        let case = Case::new(seed, total, dims);
        let b = segments.len();
        let mut rng = Rng::new(seed + 100);
        let dy_all = uniform64(&mut rng, b * o, 1.0);
        let wt = NetVladWeights::upload(&gpu, &case.w).unwrap();
        let g = NetVladWeights::zeros(&gpu, d, k, o).unwrap();
        let x = gpu.upload(&f32s(&case.x), &[total, d]).unwrap();
        let dy = gpu.upload(&f32s(&dy_all), &[b, o]).unwrap();
        let y = gpu.empty(&[b, o], DType::F32).unwrap();
        let dx = gpu.empty(&[total, d], DType::F32).unwrap();
        let mut r = gpu.recorder("netvlad segments");
        for t in [&y, &dx] {
            elementwise::fill(&mut r, t, f32::NAN).unwrap();
        }
        let cache = vlad::netvlad_forward_segments(&mut r, &wt, &x, &segments, &y, None).unwrap();
        let grads = NetVladGradients {
            dx: Some(&dx),
            weights: &g,
            accumulate: false,
        };
        vlad::netvlad_backward(&mut r, &wt, &x, &cache, &dy, &grads, None).unwrap();
        r.submit().unwrap();
        let got_y = gpu.read::<f32>(&y).unwrap();
        let got_dx = gpu.read::<f32>(&dx).unwrap();
        let mut got_g = g.download(&gpu).unwrap();
        let mut want_g = reference::NetVladWeights::zeros(d, k, o);
        let mut start = 0;
        for (s, &n) in segments.iter().enumerate() {
            let label = format!("segment {s} ({n} rows) of D={d} K={k} O={o}");
            let xs = &case.x[start * d..(start + n) * d];
            let (ys, c) = reference::netvlad_fwd(&case.w, xs, n);
            let (dxs, mut gs) =
                reference::netvlad_bwd(&case.w, xs, n, &c, &dy_all[s * o..(s + 1) * o]);
            let mine = &got_y[s * o..(s + 1) * o];
            common::assert_close(mine, &f32s(&ys), REL, ABS, &label);
            let dx_rows = &got_dx[start * d..(start + n) * d];
            common::assert_close(dx_rows, &f32s(&dxs), REL, ABS, &label);
            for ((_, acc), (_, t)) in want_g.tensors_mut().into_iter().zip(gs.tensors_mut()) {
                for (a, v) in acc.iter_mut().zip(t.iter()) {
                    *a += *v;
                }
            }
            let xa = gpu.upload(&f32s(xs), &[n, d]).unwrap();
            let ya = gpu.empty(&[o], DType::F32).unwrap();
            let mut r = gpu.recorder("netvlad alone");
            vlad::netvlad_forward(&mut r, &wt, &xa, &ya, None).unwrap();
            r.submit().unwrap();
            assert_eq!(gpu.read::<f32>(&ya).unwrap(), mine, "{label}: alone");
            start += n;
        }
        for ((name, want), (_, got)) in want_g.tensors_mut().into_iter().zip(got_g.tensors_mut()) {
            let label = format!("{name} summed over {segments:?}, D={d} K={k} O={o}");
            common::assert_close(&f32s(got), &f32s(want), REL, ABS, &label);
        }
    }
    let w = NetVladWeights::zeros(&gpu, 8, 4, 5).unwrap();
    let x = gpu.zeros(&[6, 8], DType::F32).unwrap();
    let y = gpu.zeros(&[2, 5], DType::F32).unwrap();
    let mut r = gpu.recorder("netvlad bad segments");
    assert!(vlad::netvlad_forward_segments(&mut r, &w, &x, &[2, 3], &y, None).is_err());
    // A cloud of no tokens, with a result of the right size for three clouds.
    let y3 = gpu.zeros(&[3, 5], DType::F32).unwrap();
    let e = vlad::netvlad_forward_segments(&mut r, &w, &x, &[3, 3, 0], &y3, None).unwrap_err();
    assert!(e.to_string().contains("no tokens"), "{e}");
    assert!(vlad::netvlad_forward_segments(&mut r, &w, &x, &[3, 3], &y, None).is_ok());
}
