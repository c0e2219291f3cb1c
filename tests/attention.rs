//! Multi-head self-attention on the GPU against the f64 reference of `cpu::attention`: forward
//! output and every gradient (dX, in_proj weight and bias, out_proj weight and bias) at awkward
//! token counts and widths, several query blocks with a ragged last one, the streaming path at
//! 2,000 tokens, the attention-weight dropout mask shared with the host, every matrix-product
//! kernel, accumulation, bit-exact reproducibility, and stacked clouds (segments) against each
//! cloud alone. Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::attention::{self as reference, HEADS};
use aegis::gpu::DType;
use aegis::ops::attention::{
    self as mha, AttnDropout, AttnKernel, MhaGradients, MhaOptions, MhaWeights,
};
use aegis::ops::elementwise;
use aegis::ops::matmul::Variant;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-3;
const ABS: f32 = 1e-4;

/// One attention problem on the host: inputs, upstream gradient and the reference results.
struct Case {
    n: usize,
    d: usize,
    x: Vec<f64>,
    dy: Vec<f64>,
    w: reference::MhaWeights,
    mask: Option<Vec<f64>>,
    dropout: Option<AttnDropout>,
}

fn uniform64(rng: &mut Rng, len: usize, scale: f64) -> Vec<f64> {
    (0..len).map(|_| scale * (2.0 * rng.f64() - 1.0)).collect()
}

impl Case {
    fn new(seed: u64, n: usize, d: usize, dropout: Option<AttnDropout>) -> Case {
        let mut rng = Rng::new(seed);
        let mut w = reference::MhaWeights::zeros(d, HEADS);
        // Weights of PyTorch's init scale keep the scores O(1), so softmax rows are not one-hot.
        let s = (3.0 / d as f64).sqrt();
        w.in_proj_weight = uniform64(&mut rng, 3 * d * d, s);
        w.in_proj_bias = uniform64(&mut rng, 3 * d, 0.5);
        w.out_proj_weight = uniform64(&mut rng, d * d, s);
        w.out_proj_bias = uniform64(&mut rng, d, 0.5);
        // Round everything to f32 once so both sides see the same inputs.
        let round = |v: Vec<f64>| v.iter().map(|&x| f64::from(x as f32)).collect::<Vec<_>>();
        for (_, t) in w.tensors_mut() {
            *t = round(std::mem::take(t));
        }
        Case {
            n,
            d,
            x: round(uniform64(&mut rng, n * d, 1.0)),
            dy: round(uniform64(&mut rng, n * d, 1.0)),
            mask: dropout.map(|p| p.mask(HEADS, n)),
            w,
            dropout,
        }
    }

    fn label(&self, what: &str, opts: &MhaOptions) -> String {
        format!(
            "mha n={} d={} kernel={:?} block={:?} variant={:?} dropout={:?}: {what}",
            self.n, self.d, opts.kernel, opts.block_rows, opts.variant, self.dropout
        )
    }
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn poisoned(gpu: &Gpu, r: &mut aegis::gpu::Recorder<'_>, shape: &[usize]) -> Tensor {
    let t = gpu.empty(shape, DType::F32).unwrap();
    elementwise::fill(r, &t, f32::NAN).unwrap();
    t
}

/// GPU results of one forward and backward.
struct Got {
    y: Vec<f32>,
    dx: Vec<f32>,
    grads: reference::MhaWeights,
}

fn run_gpu(gpu: &Gpu, case: &Case, opts: &MhaOptions) -> Got {
    let (n, d) = (case.n, case.d);
    let w = MhaWeights::upload(gpu, &case.w).unwrap();
    let x = gpu.upload(&f32s(&case.x), &[n, d]).unwrap();
    let dy = gpu.upload(&f32s(&case.dy), &[n, d]).unwrap();
    let g = MhaWeights::zeros(gpu, d, HEADS).unwrap();
    let mut r = gpu.recorder("mha test");
    let y = poisoned(gpu, &mut r, &[n, d]);
    let dx = poisoned(gpu, &mut r, &[n, d]);
    for t in [
        &g.in_proj_weight,
        &g.in_proj_bias,
        &g.out_proj_weight,
        &g.out_proj_bias,
    ] {
        elementwise::fill(&mut r, t, f32::NAN).unwrap();
    }
    let cache = mha::mha_forward(&mut r, &w, &x, &y, opts).unwrap();
    let grads = MhaGradients {
        dx: Some(&dx),
        weights: &g,
        accumulate: false,
    };
    mha::mha_backward(&mut r, &w, &x, &cache, &dy, &grads, opts).unwrap();
    r.submit().unwrap();
    Got {
        y: gpu.read::<f32>(&y).unwrap(),
        dx: gpu.read::<f32>(&dx).unwrap(),
        grads: g.download(gpu).unwrap(),
    }
}

/// Compare the GPU forward and backward of `case` under `opts` with the reference.
fn check(gpu: &Gpu, case: &Case, opts: &MhaOptions) {
    let got = run_gpu(gpu, case, opts);
    let mask = case.mask.as_deref();
    let (y, cache) = reference::mha_fwd(&case.w, &case.x, case.n, mask);
    let (dx, mut grads) = reference::mha_bwd(&case.w, &case.x, case.n, mask, &cache, &case.dy);
    common::assert_close(&got.y, &f32s(&y), REL, ABS, &case.label("y", opts));
    common::assert_close(&got.dx, &f32s(&dx), REL, ABS, &case.label("dx", opts));
    let mut got_grads = got.grads;
    for ((name, want), (_, g)) in grads.tensors_mut().into_iter().zip(got_grads.tensors_mut()) {
        common::assert_close(&f32s(g), &f32s(want), REL, ABS, &case.label(name, opts));
    }
}

#[test]
fn awkward_sizes_match_the_reference_in_one_and_many_blocks() {
    let gpu = common::gpu();
    for (i, &(n, d)) in [(1usize, 8usize), (7, 12), (65, 64), (300, 8), (300, 12)]
        .iter()
        .enumerate()
    {
        let case = Case::new(100 + i as u64, n, d, None);
        check(&gpu, &case, &MhaOptions::default());
        // Blocks of 16 queries: several blocks and a ragged last one (except at n = 1).
        let opts = MhaOptions {
            block_rows: Some(16),
            kernel: Some(AttnKernel::Blocked),
            ..MhaOptions::default()
        };
        check(&gpu, &case, &opts);
    }
}

#[test]
fn every_matrix_kernel_gives_the_same_attention() {
    let gpu = common::gpu();
    let case = Case::new(200, 65, 64, None);
    for variant in Variant::ALL.into_iter().filter(|v| v.available(&gpu)) {
        let opts = MhaOptions {
            block_rows: Some(24),
            variant: Some(variant),
            kernel: Some(AttnKernel::Blocked),
            ..MhaOptions::default()
        };
        check(&gpu, &case, &opts);
    }
    // The portable kernels on a device without optional features (no subgroups at all).
    let plain = common::gpu_plain();
    check(&plain, &case, &MhaOptions::default());
}

/// Whether the fused kernels take heads `width` wide here: skipped with a note where the
/// adapter lacks them, and required on 8-lane lavapipe, where they are the default.
fn fused_runs(gpu: &Gpu, width: usize) -> bool {
    let what = format!("fused attention, heads {width} wide");
    common::subgroup_kernel(gpu, AttnKernel::Fused.available(gpu, width), &[8], &what)
}

#[test]
fn attention_weight_dropout_matches_the_reference_with_the_host_mask() {
    let gpu = common::gpu();
    let dropout = AttnDropout { p: 0.1, seed: 7 };
    for &(n, d, block) in &[(65usize, 12usize, Some(20usize)), (7, 8, None)] {
        let case = Case::new(300 + n as u64, n, d, Some(dropout));
        let opts = MhaOptions {
            dropout: Some(dropout),
            block_rows: block,
            kernel: Some(AttnKernel::Blocked),
            ..MhaOptions::default()
        };
        check(&gpu, &case, &opts);
        if fused_runs(&gpu, d / HEADS) {
            let fused = MhaOptions {
                kernel: Some(AttnKernel::Fused),
                ..opts
            };
            check(&gpu, &case, &fused);
        }
    }
}

#[test]
fn the_dropout_mask_drops_about_p_and_depends_on_every_coordinate() {
    let drop = AttnDropout { p: 0.1, seed: 3 };
    let n = 200;
    let mask = drop.mask(HEADS, n);
    let dropped = mask.iter().filter(|&&m| m == 0.0).count() as f64 / mask.len() as f64;
    assert!((dropped - 0.1).abs() < 0.005, "dropped fraction {dropped}");
    let keep = f64::from(1.0f32 / 0.9);
    assert!(mask.iter().all(|&m| m == 0.0 || m == keep));
    // Another seed, head, or swapped (i, j) gives a different pattern.
    let other = AttnDropout { p: 0.1, seed: 4 }.mask(HEADS, n);
    assert_ne!(mask, other);
    let (h0, h1) = (&mask[..n * n], &mask[n * n..2 * n * n]);
    assert_ne!(h0, h1);
    let transposed: Vec<f64> = (0..n * n).map(|t| h0[(t % n) * n + t / n]).collect();
    assert_ne!(h0, &transposed[..]);
    // p = 0 keeps everything with scale 1.
    let none = AttnDropout { p: 0.0, seed: 3 }.mask(1, 5);
    assert!(none.iter().all(|&m| m == 1.0));
}

#[test]
fn two_thousand_tokens_stream_through_query_blocks() {
    let gpu = common::gpu();
    let case = Case::new(400, 2000, 64, None);
    // 6 blocks of 384 queries (the last has 80): only a 384 x 2000 score block ever exists.
    let opts = MhaOptions {
        block_rows: Some(384),
        kernel: Some(AttnKernel::Blocked),
        ..MhaOptions::default()
    };
    check(&gpu, &case, &opts);
    if fused_runs(&gpu, 64 / HEADS) {
        let fused = MhaOptions {
            kernel: Some(AttnKernel::Fused),
            ..MhaOptions::default()
        };
        check(&gpu, &case, &fused);
    }
}

#[test]
fn the_fused_kernel_matches_the_reference_at_every_head_width_it_takes() {
    let gpu = common::gpu();
    // Head widths 1, 3, 4, 13, 16 (d = 4 heads x width), token counts off the 8-lane and
    // 64-row grid, with and without dropout.
    let dropout = AttnDropout { p: 0.1, seed: 11 };
    let sizes = [
        (1usize, 4usize),
        (7, 12),
        (9, 16),
        (65, 64),
        (130, 52),
        (301, 16),
    ];
    let mut ran = 0;
    for (i, &(n, d)) in sizes.iter().enumerate() {
        if !fused_runs(&gpu, d / HEADS) {
            continue;
        }
        for drop in [None, Some(dropout)] {
            let case = Case::new(700 + i as u64, n, d, drop);
            let opts = MhaOptions {
                dropout: drop,
                kernel: Some(AttnKernel::Fused),
                ..MhaOptions::default()
            };
            check(&gpu, &case, &opts);
            ran += 1;
        }
    }
    if common::lavapipe_lanes(&gpu) == Some(8) {
        // lavapipe has 8-lane subgroups: every size must have run, and it is the default there.
        assert_eq!(ran, 2 * sizes.len());
        assert_eq!(AttnKernel::pick(&gpu, 8), AttnKernel::Fused);
    }
    // Wider heads (and devices without subgroups) take the blocked kernel, which is faster on
    // lavapipe from 16 on though the fused kernels take heads that wide; forcing fused past 16
    // is an error, not a wrong answer.
    assert_eq!(AttnKernel::pick(&gpu, 16), AttnKernel::Blocked);
    assert_eq!(AttnKernel::pick(&gpu, 17), AttnKernel::Blocked);
    let plain = common::gpu_plain();
    assert!(!AttnKernel::Fused.available(&plain, 16));
    let w = MhaWeights::zeros(&gpu, 256, HEADS).unwrap();
    let x = gpu.zeros(&[5, 256], DType::F32).unwrap();
    let y = gpu.zeros(&[5, 256], DType::F32).unwrap();
    let forced = MhaOptions {
        kernel: Some(AttnKernel::Fused),
        ..MhaOptions::default()
    };
    let mut r = gpu.recorder("fused too wide");
    let err = mha::mha_forward(&mut r, &w, &x, &y, &forced).unwrap_err();
    assert!(err.to_string().contains("64 wide"), "{err}");
}

#[test]
fn accumulation_adds_and_repeated_runs_are_bit_identical() {
    let gpu = common::gpu();
    let case = Case::new(500, 65, 12, None);
    let (n, d) = (case.n, case.d);
    let opts = MhaOptions {
        block_rows: Some(16),
        ..MhaOptions::default()
    };
    let w = MhaWeights::upload(&gpu, &case.w).unwrap();
    let x = gpu.upload(&f32s(&case.x), &[n, d]).unwrap();
    let dy = gpu.upload(&f32s(&case.dy), &[n, d]).unwrap();
    let once = run_gpu(&gpu, &case, &opts);
    let again = run_gpu(&gpu, &case, &opts);
    assert_eq!(once.dx, again.dx, "dx differs between identical runs");
    assert_eq!(
        once.grads, again.grads,
        "weight gradients differ between runs"
    );

    // dx starts at 1 and every gradient is added twice.
    let g = MhaWeights::zeros(&gpu, d, HEADS).unwrap();
    let dx = gpu.upload(&vec![1.0f32; n * d], &[n, d]).unwrap();
    let mut r = gpu.recorder("accumulate");
    let y = gpu.empty(&[n, d], DType::F32).unwrap();
    let cache = mha::mha_forward(&mut r, &w, &x, &y, &opts).unwrap();
    let grads = MhaGradients {
        dx: Some(&dx),
        weights: &g,
        accumulate: true,
    };
    for _ in 0..2 {
        mha::mha_backward(&mut r, &w, &x, &cache, &dy, &grads, &opts).unwrap();
    }
    r.submit().unwrap();
    let want_dx: Vec<f32> = once.dx.iter().map(|v| 1.0 + 2.0 * v).collect();
    common::assert_close(&gpu.read(&dx).unwrap(), &want_dx, 1e-5, 1e-5, "dx");
    let mut twice = g.download(&gpu).unwrap();
    let mut base = once.grads;
    for ((name, t), (_, b)) in twice.tensors_mut().into_iter().zip(base.tensors_mut()) {
        let want: Vec<f32> = b.iter().map(|v| 2.0 * *v as f32).collect();
        common::assert_close(&f32s(t), &want, 1e-5, 1e-5, name);
    }
}

#[test]
fn bad_shapes_and_dropout_are_errors() {
    let gpu = common::gpu();
    let w = MhaWeights::zeros(&gpu, 8, HEADS).unwrap();
    let mut r = gpu.recorder("errors");
    let x = gpu.zeros(&[5, 12], DType::F32).unwrap();
    let y = gpu.zeros(&[5, 12], DType::F32).unwrap();
    let opts = MhaOptions::default();
    assert!(mha::mha_forward(&mut r, &w, &x, &y, &opts).is_err());
    assert!(MhaWeights::zeros(&gpu, 10, HEADS).is_err());
    let x = gpu.zeros(&[5, 8], DType::F32).unwrap();
    let y = gpu.zeros(&[5, 8], DType::F32).unwrap();
    let bad = MhaOptions {
        dropout: Some(AttnDropout { p: 1.0, seed: 0 }),
        ..MhaOptions::default()
    };
    assert!(mha::mha_forward(&mut r, &w, &x, &y, &bad).is_err());
    assert!(mha::mha_forward(&mut r, &w, &x, &y, &opts).is_ok());
}

/// Stacked clouds (`mha_forward_segments`): each segment attends only to itself and matches
/// the reference of that segment alone (its dropout mask from `for_segment`), its forward
/// rows are bit for bit those of the segment run alone (segment 0 with the call's own
/// dropout), and the weight gradients are the sums over the segments. Segments of 1, 7, 64,
/// 65 and 9 rows straddle the fused kernel's 64-row workgroups and the blocked kernel's
/// query blocks.
#[test]
fn stacked_segments_attend_only_within_themselves() {
    let gpu = common::gpu();
    let segments = [1usize, 7, 64, 65, 9];
    let total: usize = segments.iter().sum();
    for (d, kernel, drop) in [
        (12, AttnKernel::Blocked, None),
        (12, AttnKernel::Fused, None),
        (32, AttnKernel::Blocked, Some(0.25)),
        (16, AttnKernel::Fused, Some(0.25)),
    ] {
        if kernel == AttnKernel::Fused && !fused_runs(&gpu, d / HEADS) {
            continue;
        }
        let dropout = drop.map(|p| AttnDropout { p, seed: 77 });
        let opts = MhaOptions {
            dropout,
            block_rows: Some(10),
            kernel: Some(kernel),
            ..MhaOptions::default()
        };
        let case = Case::new(91, total, d, None);
        let w = MhaWeights::upload(&gpu, &case.w).unwrap();
        let x = gpu.upload(&f32s(&case.x), &[total, d]).unwrap();
        let dy = gpu.upload(&f32s(&case.dy), &[total, d]).unwrap();
        let g = MhaWeights::zeros(&gpu, d, HEADS).unwrap();
        let dx = gpu.empty(&[total, d], DType::F32).unwrap();
        let mut r = gpu.recorder("mha segments");
        let y = poisoned(&gpu, &mut r, &[total, d]);
        let cache = mha::mha_forward_segments(&mut r, &w, &x, &segments, &y, &opts).unwrap();
        let grads = MhaGradients {
            dx: Some(&dx),
            weights: &g,
            accumulate: false,
        };
        mha::mha_backward_segments(&mut r, &w, &x, &segments, &cache, &dy, &grads, &opts).unwrap();
        r.submit().unwrap();
        let got_y = gpu.read::<f32>(&y).unwrap();
        let got_dx = gpu.read::<f32>(&dx).unwrap();
        let mut got_g = g.download(&gpu).unwrap();
        let mut want_g = reference::MhaWeights::zeros(d, HEADS);
        let mut start = 0;
        for (s, &n) in segments.iter().enumerate() {
            let rows = start * d..(start + n) * d;
            let xs = &case.x[rows.clone()];
            let mask = dropout.map(|p| p.for_segment(s).mask(HEADS, n));
            let (ys, c) = reference::mha_fwd(&case.w, xs, n, mask.as_deref());
            let (dxs, mut gs) =
                reference::mha_bwd(&case.w, xs, n, mask.as_deref(), &c, &case.dy[rows.clone()]);
            let label = format!("segment {s} of {segments:?}, d {d}, {kernel:?}, {drop:?}");
            common::assert_close(&got_y[rows.clone()], &f32s(&ys), REL, ABS, &label);
            common::assert_close(&got_dx[rows.clone()], &f32s(&dxs), REL, ABS, &label);
            for ((_, acc), (_, t)) in want_g.tensors_mut().into_iter().zip(gs.tensors_mut()) {
                for (a, v) in acc.iter_mut().zip(t) {
                    *a += *v;
                }
            }
            // The segment alone, with the dropout segment s uses.
            let alone_opts = MhaOptions {
                dropout: dropout.map(|p| p.for_segment(s)),
                ..opts
            };
            let xa = gpu.upload(&f32s(xs), &[n, d]).unwrap();
            let mut r = gpu.recorder("mha alone");
            let ya = gpu.empty(&[n, d], DType::F32).unwrap();
            mha::mha_forward(&mut r, &w, &xa, &ya, &alone_opts).unwrap();
            r.submit().unwrap();
            assert_eq!(
                gpu.read::<f32>(&ya).unwrap(),
                got_y[rows].to_vec(),
                "{label}: alone"
            );
            start += n;
        }
        for ((name, want), (_, got)) in want_g.tensors_mut().into_iter().zip(got_g.tensors_mut()) {
            let label = format!("{name} over {segments:?}, d {d}, {kernel:?}, {drop:?}");
            common::assert_close(&f32s(got), &f32s(want), REL, ABS, &label);
        }
    }
    let case = Case::new(3, 10, 12, None);
    let w = MhaWeights::upload(&gpu, &case.w).unwrap();
    let x = gpu.upload(&f32s(&case.x), &[10, 12]).unwrap();
    let y = gpu.empty(&[10, 12], DType::F32).unwrap();
    let mut r = gpu.recorder("mha bad segments");
    for bad in [&[4usize, 5][..], &[10, 0], &[]] {
        let opts = MhaOptions::default();
        assert!(mha::mha_forward_segments(&mut r, &w, &x, bad, &y, &opts).is_err());
    }
}
