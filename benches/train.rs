//! One stage-2 training step (a tuple of 10 clouds: head forward in training mode, lazy
//! quadruplet loss, head backward, Adam) on the adapter in use, with the encoder's taps given
//! (stage 2 caches them, so a step costs the head only). Tap sizes are those of real clouds:
//! the `tiny` preset at the demo's 600-point cap (with and without attention) and at its default
//! 2000-point cap, and the
//! `paper` preset on 9000-point clouds (F2 1356, F4 335, F5 94 tokens, as `cargo bench --bench
//! encoder` measures them).
//!
//! Run: `cargo bench --bench train` (pick the adapter with `AEGIS_ADAPTER`). The `paper` step
//! takes minutes on lavapipe: it is timed once, outside criterion, and only with
//! `AEGIS_BENCH_PAPER=1`.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};

use aegis::model::head::Head;
use aegis::model::{init_model, DeviceParams, ModelConfig, Preset};
use aegis::ops::optim::AdamConfig;
use aegis::rng::Rng;
use aegis::train::stage2::{train_step, Update, TUPLE};
use aegis::{Gpu, Tensor};

/// A step's fixed inputs: the head, its parameters and the taps of the tuple's clouds.
struct Setup {
    head: Head,
    params: DeviceParams,
    taps: Vec<[Tensor; 3]>,
}

/// Random taps of `rows` tokens per tap for every cloud of a tuple (values do not change the
/// cost; a little variation in the token counts keeps the clouds distinct).
fn setup(gpu: &Gpu, preset: Preset, attention: bool, rows: [usize; 3]) -> Setup {
    let cfg = ModelConfig::new(preset).with_attention(attention);
    let head = Head::new(&cfg).unwrap();
    let params = DeviceParams::upload(gpu, &init_model(&cfg, 0), &head.keys()).unwrap();
    let widths = cfg.tap_widths();
    let mut rng = Rng::new(1);
    let taps = (0..TUPLE)
        .map(|k| {
            std::array::from_fn(|i| {
                let n = rows[i] + k % 3;
                let v: Vec<f32> = (0..n * widths[i]).map(|_| rng.f32()).collect();
                gpu.upload(&v, &[n, widths[i]]).unwrap()
            })
        })
        .collect();
    Setup { head, params, taps }
}

fn step(gpu: &Gpu, s: &mut Setup, k: u64) -> f32 {
    let adam = AdamConfig::new(1e-4, 1e-3);
    train_step(
        gpu,
        &s.head,
        &mut s.params,
        &s.taps,
        7,
        Update::lazy(k, &adam),
    )
    .unwrap()
}

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("a Vulkan adapter");
    let adapter = gpu.adapter().name.clone();
    eprintln!("adapter: {adapter}");
    let mut g = c.benchmark_group(format!("stage-2 step, 10 clouds [{adapter}]"));
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    for (label, attention, rows) in [
        ("tiny, 600-point cap", true, [405, 57, 22]),
        ("tiny, 2000-point cap", true, [657, 62, 25]),
        ("tiny w/o attention, 600-point cap", false, [405, 57, 22]),
    ] {
        let mut s = setup(&gpu, Preset::Tiny, attention, rows);
        let mut k = 1;
        step(&gpu, &mut s, k);
        g.bench_function(label, |b| {
            b.iter(|| {
                k += 1;
                step(&gpu, &mut s, k)
            })
        });
    }
    g.finish();
    if std::env::var("AEGIS_BENCH_PAPER").is_ok_and(|v| v == "1") {
        let mut s = setup(&gpu, Preset::Paper, true, [1356, 335, 94]);
        step(&gpu, &mut s, 1);
        let t = Instant::now();
        step(&gpu, &mut s, 2);
        eprintln!(
            "stage-2 step, 10 clouds [{adapter}]/paper, 9000-point clouds: {:.2} s (one step after a warm-up step)",
            t.elapsed().as_secs_f64()
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
