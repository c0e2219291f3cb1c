//! Matrix-product throughput (GFLOP/s) of every kernel variant on the adapter in use, at
//! 1024^3, 3300x1024x1024 (the paper's transformer width) and 3000x128x128.
//!
//! Run: `cargo bench --bench matmul` (needs `[[bench]] name = "matmul" harness = false` in
//! Cargo.toml; pick the adapter with `AEGIS_ADAPTER`). One shared device; every iteration is
//! one submission followed by a wait, so the time is the device's.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use aegis::gpu::DType;
use aegis::ops::matmul::{self, MatmulSpec, Variant};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const SHAPES: [(usize, usize, usize); 3] =
    [(1024, 1024, 1024), (3300, 1024, 1024), (3000, 128, 128)];

fn random(gpu: &Gpu, rng: &mut Rng, shape: [usize; 2]) -> Tensor {
    let data: Vec<f32> = (0..shape[0] * shape[1]).map(|_| rng.f32() - 0.5).collect();
    gpu.upload(&data, &shape).expect("upload")
}

fn product(gpu: &Gpu, a: &Tensor, b: &Tensor, c: &Tensor, variant: Variant) {
    let mut r = gpu.recorder("bench matmul");
    let spec = MatmulSpec {
        variant: Some(variant),
        ..MatmulSpec::default()
    };
    matmul::matmul(&mut r, a, b, c, spec).expect("matmul");
    r.submit().expect("submit");
    gpu.wait().expect("wait");
}

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("the benchmark needs a Vulkan adapter, e.g. Mesa's lavapipe");
    println!(
        "adapter: {} ({})",
        gpu.adapter().name,
        gpu.adapter().driver_info
    );
    let mut rng = Rng::new(1);
    let mut group = c.benchmark_group("matmul");
    group.sample_size(10);
    for (m, k, n) in SHAPES {
        let (a, b) = (
            random(&gpu, &mut rng, [m, k]),
            random(&gpu, &mut rng, [k, n]),
        );
        let out = gpu.empty(&[m, n], DType::F32).expect("alloc");
        // Criterion reports elements/s: one element is one floating-point operation.
        group.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        for variant in Variant::ALL.into_iter().filter(|v| v.available(&gpu)) {
            // The first dispatch compiles the shader; keep it out of the samples.
            product(&gpu, &a, &b, &out, variant);
            let id = BenchmarkId::new(variant.name(), format!("{m}x{k}x{n}"));
            group.bench_function(id, |bench| {
                bench.iter(|| product(&gpu, &a, &b, &out, variant))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
