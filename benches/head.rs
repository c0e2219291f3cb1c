//! Throughput (GFLOP/s) of the head's multi-head self-attention (4 heads, projections
//! included), forward and backward, on the adapter in use, at 3,300 tokens x 1024 (the paper's
//! transformer layer) and 3,000 x 128 (the F2 tap), beside the f64 CPU reference of
//! `cpu::attention` at 3,000 x 128; and the tiny preset's two attention shapes at the demo's cap
//! (405 x 16, 484 x 128) with each score/softmax kernel (`AttnKernel`) the adapter has; and the
//! whole tiny head in inference per cloud, one cloud a pass against 16 clouds in one batch
//! (`Head::forward_batch`, taps of the demo's cap).
//!
//! Run: `cargo bench --bench head` (needs `[[bench]] name = "head" harness = false` in
//! Cargo.toml; pick the adapter with `AEGIS_ADAPTER`). One shared device; every iteration is one
//! submission followed by a wait, so the time is the device's. FLOPs are counted as executed
//! (`ops::attention::forward_flops` / `backward_flops`: the backward recomputes the scores).

use criterion::{
    criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode, Throughput,
};

use aegis::cpu::attention::{self as reference, HEADS};
use aegis::gpu::DType;
use aegis::model::head::{Head, Mode};
use aegis::model::{init_model, DeviceParams, ModelConfig, Preset};
use aegis::ops::attention::{
    self as mha, AttnKernel, MhaCache, MhaGradients, MhaOptions, MhaWeights,
};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const GPU_SHAPES: [(usize, usize); 2] = [(3300, 1024), (3000, 128)];
const CPU_SHAPE: (usize, usize) = (3000, 128);

fn random_weights(rng: &mut Rng, d: usize) -> reference::MhaWeights {
    let mut w = reference::MhaWeights::zeros(d, HEADS);
    let s = (3.0 / d as f64).sqrt();
    for (_, t) in w.tensors_mut() {
        t.iter_mut().for_each(|v| *v = s * (2.0 * rng.f64() - 1.0));
    }
    w
}

fn random(rng: &mut Rng, len: usize) -> Vec<f64> {
    (0..len).map(|_| 2.0 * rng.f64() - 1.0).collect()
}

fn upload(gpu: &Gpu, v: &[f64], shape: &[usize]) -> Tensor {
    let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    gpu.upload(&f, shape).expect("upload")
}

/// Device state of one shape: weights, input, output, upstream gradient, gradients.
struct Setup {
    w: MhaWeights,
    g: MhaWeights,
    x: Tensor,
    y: Tensor,
    dy: Tensor,
    dx: Tensor,
}

fn forward(gpu: &Gpu, s: &Setup, opts: &MhaOptions) -> MhaCache {
    let mut r = gpu.recorder("bench mha forward");
    let cache = mha::mha_forward(&mut r, &s.w, &s.x, &s.y, opts).expect("fwd");
    r.submit().expect("submit");
    gpu.wait().expect("wait");
    cache
}

fn backward(gpu: &Gpu, s: &Setup, cache: &MhaCache, opts: &MhaOptions) {
    let mut r = gpu.recorder("bench mha backward");
    let grads = MhaGradients {
        dx: Some(&s.dx),
        weights: &s.g,
        accumulate: false,
    };
    mha::mha_backward(&mut r, &s.w, &s.x, cache, &s.dy, &grads, opts).expect("bwd");
    r.submit().expect("submit");
    gpu.wait().expect("wait");
}

fn setup(gpu: &Gpu, rng: &mut Rng, n: usize, d: usize) -> Setup {
    Setup {
        w: MhaWeights::upload(gpu, &random_weights(rng, d)).expect("weights"),
        g: MhaWeights::zeros(gpu, d, HEADS).expect("grads"),
        x: upload(gpu, &random(rng, n * d), &[n, d]),
        y: gpu.empty(&[n, d], DType::F32).expect("y"),
        dy: upload(gpu, &random(rng, n * d), &[n, d]),
        dx: gpu.empty(&[n, d], DType::F32).expect("dx"),
    }
}

/// Forward and backward of one shape under `opts`, as `{label} forward/backward`.
fn shape_benches(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    gpu: &Gpu,
    s: &Setup,
    (n, d): (usize, usize),
    (label, opts): (&str, MhaOptions),
) {
    // The first runs compile the shaders; keep them out of the samples.
    let cache = forward(gpu, s, &opts);
    backward(gpu, s, &cache, &opts);
    let shape = format!("{n}x{d}");
    group.throughput(Throughput::Elements(mha::forward_flops(n, d) as u64));
    group.bench_function(BenchmarkId::new(format!("{label} forward"), &shape), |b| {
        b.iter(|| forward(gpu, s, &opts))
    });
    group.throughput(Throughput::Elements(mha::backward_flops(n, d) as u64));
    group.bench_function(BenchmarkId::new(format!("{label} backward"), &shape), |b| {
        b.iter(|| backward(gpu, s, &cache, &opts))
    });
}

fn gpu_benches(c: &mut Criterion, gpu: &Gpu, rng: &mut Rng) {
    let mut group = c.benchmark_group("attention");
    group.sample_size(10);
    for (n, d) in GPU_SHAPES {
        let s = setup(gpu, rng, n, d);
        shape_benches(&mut group, gpu, &s, (n, d), ("gpu", MhaOptions::default()));
    }
    // The tiny preset's attention calls at the demo's 600-point cap (F2's tap block, 4 heads of
    // width 4; F4's, 4 heads of 16; the transformer layer, 4 heads of 16), with each
    // score/softmax kernel available.
    for (n, d) in [(405, 16), (150, 64), (484, 64)] {
        let s = setup(gpu, rng, n, d);
        for kernel in AttnKernel::ALL {
            if kernel.available(gpu, d / HEADS) {
                let opts = MhaOptions {
                    kernel: Some(kernel),
                    ..MhaOptions::default()
                };
                let label = format!("gpu {kernel:?}");
                shape_benches(&mut group, gpu, &s, (n, d), (&label, opts));
            }
        }
    }
    group.finish();
}

fn cpu_benches(c: &mut Criterion, rng: &mut Rng) {
    let (n, d) = CPU_SHAPE;
    let w = random_weights(rng, d);
    let x = random(rng, n * d);
    let dy = random(rng, n * d);
    let mut group = c.benchmark_group("attention");
    // Seconds per iteration: the fewest samples criterion allows, one iteration each.
    group.sample_size(10);
    group.sampling_mode(SamplingMode::Flat);
    let shape = format!("{n}x{d}");
    group.throughput(Throughput::Elements(mha::forward_flops(n, d) as u64));
    group.bench_function(BenchmarkId::new("cpu reference forward", &shape), |b| {
        b.iter(|| reference::mha_fwd(&w, &x, n, None))
    });
    let (_, cache) = reference::mha_fwd(&w, &x, n, None);
    // The reference backward recomputes each score row too, so the count is the GPU's.
    group.throughput(Throughput::Elements(mha::backward_flops(n, d) as u64));
    group.bench_function(BenchmarkId::new("cpu reference backward", &shape), |b| {
        b.iter(|| reference::mha_bwd(&w, &x, n, None, &cache, &dy))
    });
    group.finish();
}

/// Taps of the demo's 600-point cap (F2, F4, F5 tokens of a cloud).
const TINY_TAPS: [usize; 3] = [405, 57, 22];

/// The tiny attention head in inference over `batch` stacked clouds: one forward, one readback.
fn whole_head_benches(c: &mut Criterion, gpu: &Gpu, rng: &mut Rng) {
    let cfg = ModelConfig::new(Preset::Tiny);
    let head = Head::new(&cfg).expect("tiny head");
    let params = DeviceParams::upload(gpu, &init_model(&cfg, 0), &head.keys()).expect("params");
    let widths = cfg.tap_widths();
    let mut group = c.benchmark_group(format!("tiny head inference [{}]", gpu.adapter().name));
    group.sample_size(10);
    for batch in [1usize, 16] {
        let rows = vec![TINY_TAPS; batch];
        let taps: Vec<Tensor> = (0..3)
            .map(|i| {
                let n = batch * TINY_TAPS[i];
                let v: Vec<f64> = random(rng, n * widths[i]).iter().map(|x| x.abs()).collect();
                upload(gpu, &v, &[n, widths[i]])
            })
            .collect();
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_function(BenchmarkId::new("clouds per pass", batch), |b| {
            b.iter(|| {
                let mut r = gpu.recorder("head bench");
                let t = [&taps[0], &taps[1], &taps[2]];
                let fwd = head
                    .forward_batch(&mut r, &params, t, &rows, Mode::Eval)
                    .expect("forward");
                r.submit().expect("submit");
                gpu.read::<f32>(&fwd.descriptor).expect("read")
            })
        });
    }
    group.finish();
}

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("the benchmark needs a Vulkan adapter, e.g. Mesa's lavapipe");
    println!(
        "adapter: {} ({})",
        gpu.adapter().name,
        gpu.adapter().driver_info
    );
    let mut rng = Rng::new(1);
    gpu_benches(c, &gpu, &mut rng);
    cpu_benches(c, &mut rng);
    whole_head_benches(c, &gpu, &mut rng);
}

criterion_group!(benches, bench);
criterion_main!(benches);
