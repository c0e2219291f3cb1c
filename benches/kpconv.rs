//! KPConv forward and backward throughput (GFLOP/s) at the sizes of every level of the paper's
//! encoder (SPEC.md section 3): the pyramid of a synthetic room capped at 9,000 level-0 points
//! (the stage-2 cloud size), neighbour limits calibrated at 90 % untouched as the reference
//! does, and the Cin -> Cout of each level's KPConvs. Deformable levels run with per-query
//! kernel points and their gradient.
//!
//! Run: `cargo bench --bench kpconv` (needs `[[bench]] name = "kpconv" harness = false` in
//! Cargo.toml; pick the adapter with `AEGIS_ADAPTER`). One shared device; every iteration is one
//! submission followed by a wait, so the time is the device's.
//!
//! FLOPs counted (multiply-adds as 2): forward `2 nq H K cin` for the weighted features plus
//! `2 nq K cin cout` for `F W`; backward `4 nq K cin cout` for `dF` and `dW` plus `2 nq H K cin`
//! for the per-slot gradients (twice that with the kernel point gradient). H is the matrix
//! width, shadow slots included.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use aegis::data::Cloud;
use aegis::gpu::DType;
use aegis::ops::kpconv::{self, KernelPoints, KpConvGrads, KpConvSaved, KpGeometry, KERNEL_POINTS};
use aegis::ops::neighbors::{invert, Inverted};
use aegis::ops::pyramid::{build, level0, DevicePyramid, PyramidConfig};
use aegis::pyramid::{calibrate_limit, PyramidSpec, LEVELS};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const K: usize = KERNEL_POINTS;

/// One KPConv of the encoder: support level, strided (queries on the next level), channels,
/// deformable.
struct Layer {
    name: &'static str,
    level: usize,
    strided: bool,
    cin: usize,
    cout: usize,
    deformable: bool,
}

/// The distinct KPConv shapes of the paper encoder (blocks 0-13 and the offset convs).
const LAYERS: [Layer; 11] = [
    layer("L0 block0", 0, false, 4, 32, false),
    layer("L0 resnetb", 0, false, 16, 16, false),
    layer("L0->1 strided", 0, true, 16, 16, false),
    layer("L1 resnetb", 1, false, 32, 32, false),
    layer("L1->2 strided", 1, true, 32, 32, false),
    layer("L2 offset conv", 2, false, 64, 45, false),
    layer("L2 deformable", 2, false, 64, 64, true),
    layer("L2->3 deformable strided", 2, true, 64, 64, true),
    layer("L3 deformable", 3, false, 128, 128, true),
    layer("L3->4 deformable strided", 3, true, 128, 128, true),
    layer("L4 deformable", 4, false, 256, 256, true),
];

const fn layer(
    name: &'static str,
    level: usize,
    strided: bool,
    cin: usize,
    cout: usize,
    deformable: bool,
) -> Layer {
    Layer {
        name,
        level,
        strided,
        cin,
        cout,
        deformable,
    }
}

/// A small room (one keyframe's worth of surface, about 12,000 cells of 4 cm): floor, three
/// walls and two boxes, densely and uniformly sampled.
fn room(rng: &mut Rng) -> Cloud {
    let (w, d, h) = (2.6f32, 2.2f32, 2.2f32);
    let mut points = Vec::new();
    let mut plane = |n: usize, f: &dyn Fn(f32, f32) -> [f32; 3], rng: &mut Rng| {
        for _ in 0..n {
            let p = f(rng.f32(), rng.f32());
            let jitter = 0.005 * (rng.f32() - 0.5);
            points.push([p[0] + jitter, p[1] + jitter, p[2]]);
        }
    };
    plane(120_000, &|a, b| [a * w, b * d, 0.0], rng);
    plane(70_000, &|a, b| [a * w, 0.0, b * h], rng);
    plane(60_000, &|a, b| [0.0, a * d, b * h], rng);
    plane(60_000, &|a, b| [w, a * d, b * h], rng);
    for (x0, y0, s, t) in [(0.3f32, 0.6f32, 0.7f32, 0.75f32), (1.5, 1.1, 0.9, 0.45)] {
        plane(15_000, &|a, b| [x0 + a * s, y0 + b * s, t], rng);
        plane(8_000, &|a, b| [x0 + a * s, y0, b * t], rng);
        plane(8_000, &|a, b| [x0, y0 + a * s, b * t], rng);
    }
    Cloud {
        points,
        colors: None,
        labels: None,
    }
}

/// The pyramid with limits calibrated at 90 % untouched on the unlimited one.
fn pyramid(gpu: &Gpu) -> (DevicePyramid, [usize; LEVELS]) {
    let cloud = room(&mut Rng::new(7));
    let mut cfg = PyramidConfig {
        max_points: Some(9000),
        ..PyramidConfig::default()
    };
    let l0 = level0(gpu, &[cloud], &cfg).expect("level 0");
    let counting = build(gpu, &l0, &cfg)
        .expect("pyramid")
        .download(gpu)
        .expect("download");
    let mut limits = [1; LEVELS];
    for (l, lv) in counting.levels.iter().enumerate() {
        limits[l] = calibrate_limit(&lv.neighbors.count, 0.9);
    }
    cfg.limits = Some(limits);
    (build(gpu, &l0, &cfg).expect("pyramid"), limits)
}

fn random(gpu: &Gpu, rng: &mut Rng, n: usize, scale: f32) -> Tensor {
    let v: Vec<f32> = (0..n).map(|_| scale * (2.0 * rng.f32() - 1.0)).collect();
    gpu.upload(&v, &[n.max(1)]).expect("upload")
}

/// Kernel points in the ball of 0.66 x the conv radius (the reference's mean), centre first;
/// per query with offsets up to sigma / 2 for deformable layers.
fn kernel_points(gpu: &Gpu, rng: &mut Rng, radius: f32, sigma: f32, nq: Option<usize>) -> Tensor {
    let mut kp = vec![0.0f32; 3];
    while kp.len() < 3 * K {
        let p = [0; 3].map(|_: i32| (2.0 * rng.f32() - 1.0) * 0.66 * radius);
        if p.iter().map(|v| v * v).sum::<f32>() < (0.66 * radius).powi(2) {
            kp.extend_from_slice(&p);
        }
    }
    if let Some(nq) = nq {
        let shared = kp.clone();
        kp = (0..nq * 3 * K)
            .map(|i| shared[i % (3 * K)] + 0.5 * sigma * (2.0 * rng.f32() - 1.0))
            .collect();
    }
    gpu.upload(&kp, &[kp.len()]).expect("upload")
}

/// Everything one layer's forward and backward need, resident on the device.
struct Setup<'p> {
    pyr: &'p DevicePyramid,
    layer: &'p Layer,
    nq: usize,
    ns: usize,
    stride: usize,
    sigma: f32,
    kernel: Tensor,
    x: Tensor,
    w: Tensor,
    y: Tensor,
    f: Tensor,
    dy: Tensor,
    dx: Tensor,
    dw: Tensor,
    dkernel: Tensor,
    inverted: Inverted,
}

impl<'p> Setup<'p> {
    fn new(gpu: &Gpu, pyr: &'p DevicePyramid, layer: &'p Layer, rng: &mut Rng) -> Setup<'p> {
        let spec = PyramidSpec::default();
        let l = layer.level;
        let count = |lv: usize| gpu.read::<u32>(&pyr.levels[lv].points.count).unwrap()[0] as usize;
        let ns = count(l);
        let nq = if layer.strided { count(l + 1) } else { ns };
        let nb = Self::matrix(pyr, layer);
        let sigma = spec.dl[l];
        // The kernel's own radius is the rigid conv radius (2.5 dl), also in deformable layers.
        let radius = 2.5 * spec.dl[l];
        let kernel = kernel_points(gpu, rng, radius, sigma, layer.deformable.then_some(nq));
        let (cin, cout) = (layer.cin, layer.cout);
        let mut r = gpu.recorder("bench invert");
        let inverted = invert(&mut r, &nb.index, nq, nb.width, ns).expect("invert");
        r.submit().expect("submit");
        let zeros = |n: usize| gpu.zeros(&[n], DType::F32).expect("alloc");
        Setup {
            pyr,
            layer,
            nq,
            ns,
            stride: nb.width,
            sigma,
            kernel,
            x: random(gpu, rng, ns * cin, 1.0),
            w: random(gpu, rng, K * cin * cout, 0.1),
            y: zeros(nq * cout),
            f: zeros(nq * K * cin),
            dy: random(gpu, rng, nq * cout, 1.0),
            dx: zeros(ns * cin),
            dw: zeros(K * cin * cout),
            dkernel: zeros(nq * K * 3),
            inverted,
        }
    }

    fn matrix<'a>(pyr: &'a DevicePyramid, layer: &Layer) -> &'a aegis::ops::neighbors::Neighbors {
        let lv = &pyr.levels[layer.level];
        if layer.strided {
            lv.pools.as_ref().expect("pool matrix")
        } else {
            &lv.neighbors
        }
    }

    fn geo(&self) -> KpGeometry<'_> {
        let l = self.layer.level;
        let q = if self.layer.strided { l + 1 } else { l };
        KpGeometry {
            queries: &self.pyr.levels[q].points.xyz,
            supports: &self.pyr.levels[l].points.xyz,
            neighbors: &Self::matrix(self.pyr, self.layer).index,
            nq: self.nq,
            ns: self.ns,
            stride: self.stride,
            sigma: self.sigma,
            kernel: if self.layer.deformable {
                KernelPoints::PerQuery(&self.kernel)
            } else {
                KernelPoints::Shared(&self.kernel)
            },
        }
    }

    fn forward(&self, gpu: &Gpu) {
        let mut r = gpu.recorder("bench kpconv forward");
        let (cin, cout) = (self.layer.cin, self.layer.cout);
        kpconv::kpconv_forward(
            &mut r,
            &self.geo(),
            &self.x,
            cin,
            &self.w,
            cout,
            &self.y,
            Some(&self.f),
        )
        .expect("forward");
        r.submit().expect("submit");
        gpu.wait().expect("wait");
    }

    fn backward(&self, gpu: &Gpu) {
        let mut r = gpu.recorder("bench kpconv backward");
        let saved = KpConvSaved {
            x: &self.x,
            cin: self.layer.cin,
            w: &self.w,
            cout: self.layer.cout,
            f: &self.f,
        };
        let grads = KpConvGrads {
            dx: Some(&self.dx),
            dw: Some(&self.dw),
            dkernel: self.layer.deformable.then_some(&self.dkernel),
            accumulate: false,
        };
        kpconv::kpconv_backward(
            &mut r,
            &self.geo(),
            &saved,
            &self.dy,
            Some(&self.inverted),
            &grads,
        )
        .expect("backward");
        r.submit().expect("submit");
        gpu.wait().expect("wait");
    }

    fn flops(&self) -> (u64, u64) {
        let (nq, h, cin, cout) = (self.nq, self.stride, self.layer.cin, self.layer.cout);
        let gather = 2 * nq * h * K * cin;
        let product = 2 * nq * K * cin * cout;
        let rows = if self.layer.deformable {
            2 * gather
        } else {
            gather
        };
        ((gather + product) as u64, (2 * product + rows) as u64)
    }
}

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("the benchmark needs a Vulkan adapter, e.g. Mesa's lavapipe");
    println!(
        "adapter: {} ({})",
        gpu.adapter().name,
        gpu.adapter().driver_info
    );
    let (pyr, limits) = pyramid(&gpu);
    println!("neighbour limits (90 % untouched): {limits:?}");
    let mut rng = Rng::new(1);
    let mut group = c.benchmark_group("kpconv");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(2));
    for layer in &LAYERS {
        let s = Setup::new(&gpu, &pyr, layer, &mut rng);
        println!(
            "{}: nq {} ns {} H {} cin {} cout {}",
            layer.name, s.nq, s.ns, s.stride, layer.cin, layer.cout
        );
        let (fwd, bwd) = s.flops();
        let id = format!("{} {}x{}", layer.name, layer.cin, layer.cout);
        // The first dispatches compile the shaders; keep them out of the samples.
        s.forward(&gpu);
        s.backward(&gpu);
        // Criterion reports elements/s: one element is one floating-point operation.
        group.throughput(Throughput::Elements(fwd));
        group.bench_function(BenchmarkId::new("forward", &id), |b| {
            b.iter(|| s.forward(&gpu))
        });
        group.throughput(Throughput::Elements(bwd));
        group.bench_function(BenchmarkId::new("backward", &id), |b| {
            b.iter(|| s.backward(&gpu))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
