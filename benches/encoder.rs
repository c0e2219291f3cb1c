//! Throughput of the whole `paper` encoder (pyramid + KP-FCNN blocks 0-13, inference mode) in
//! clouds/s, on 9000-point synthetic room clouds, and of the whole model (encoder + head) per
//! cloud.
//!
//! Run: `cargo bench --bench encoder` (pick the adapter with `AEGIS_ADAPTER`). Weights are
//! freshly initialised (speed does not depend on their values); neighbour limits are fixed at a
//! 90% calibration of such clouds.

mod common;
use common::room_cloud;

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use aegis::data::Cloud;
use aegis::model::kpfcnn::Kpfcnn;
use aegis::model::{init_model, ModelConfig, Preset};
use aegis::train::stage2::{pyramid_config, record_taps, Embedder};
use aegis::Gpu;

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("a Vulkan adapter");
    let adapter = gpu.adapter().name.clone();
    eprintln!("adapter: {adapter}");
    let cfg = ModelConfig::new(Preset::Paper);
    let mut weights = init_model(&cfg, 0);
    let limits = Some([19, 36, 274, 231, 94]);
    weights.meta.limits = limits;
    let encoder = Kpfcnn::new(&gpu, &cfg, &weights).unwrap();
    let pyr = pyramid_config(&cfg, limits, 0);
    let clouds: Vec<Cloud> = (0..4).map(room_cloud).collect();
    let run = |i: usize| {
        let mut r = gpu.recorder("encoder bench");
        let taps = record_taps(&mut r, &encoder, &clouds[i % clouds.len()], &pyr).unwrap();
        r.submit().unwrap();
        gpu.read::<f32>(&taps[2]).unwrap().len()
    };
    run(0);
    let mut g = c.benchmark_group(format!("paper encoder, 9000-point clouds [{adapter}]"));
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.throughput(Throughput::Elements(1));
    let mut i = 0;
    g.bench_function("forward", |b| {
        b.iter(|| {
            i += 1;
            run(i)
        })
    });
    let embedder = Embedder::new(&gpu, &weights, Some(Preset::Paper), limits).unwrap();
    embedder.describe(&gpu, &clouds[0]).unwrap();
    g.bench_function("whole model (descriptor)", |b| {
        b.iter(|| {
            i += 1;
            embedder
                .describe(&gpu, &clouds[i % clouds.len()])
                .unwrap()
                .len()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
