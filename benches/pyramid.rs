//! Input-pyramid throughput on the device beside the CPU reference, in the same run: grid
//! subsampling and radius neighbours at 10k, 100k and 1M points (points/s), and the whole
//! 5-level pyramid of a 100k-point raw room scan. Where the device offers both radius-search
//! kernels (subgroup and portable), both are measured in the same run.
//!
//! Run: `cargo bench --bench pyramid` (pick the adapter with `AEGIS_ADAPTER`). One shared
//! device; every iteration is one submission followed by a readback of the result, so the
//! time is what a caller waits for. Pipelines are warmed up before timing.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use aegis::data::Cloud;
use aegis::ops::neighbors::{radius_search_with, Variant};
use aegis::ops::pyramid::{build, level0, PyramidConfig};
use aegis::ops::voxel::{grid_subsample, Points};
use aegis::rng::Rng;
use aegis::Gpu;

/// A raw scan of a 6 x 5 x 3 m room: floor, walls and a few boxes, 1 cm sensor noise.
fn room(n: usize, seed: u64) -> Cloud {
    let mut rng = Rng::new(seed);
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let (u, v) = (rng.f32(), rng.f32());
        let noise = 0.01 * (rng.f32() - 0.5);
        points.push(match i % 5 {
            0 => [6.0 * u, 5.0 * v, noise],
            1 => [6.0 * u, noise, 3.0 * v],
            2 => [noise, 5.0 * u, 3.0 * v],
            3 => [6.0 * u, 5.0 + noise, 3.0 * v],
            _ => [1.0 + 0.8 * u, 1.0 + 0.6 * v, 0.75 + noise],
        });
    }
    Cloud {
        colors: Some((0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()),
        labels: None,
        points,
    }
}

/// A raw scan of a closed 6 x 5 x 3 m room: `n` points spread evenly over its floor, ceiling and
/// four walls (each face gets points in proportion to its area), 1 cm sensor noise. At 100k
/// points its pyramid (levels of about 74k, 30k, 7.3k, 1.8k and 430 points) is a little larger
/// than the room scan (about 70k, 27k, 6.8k, 1.5k and 350).
fn closed_room(n: usize, seed: u64) -> Cloud {
    let (sx, sy, h) = (6.0f32, 5.0f32, 3.0f32);
    let areas = [sx * sy, sx * sy, sx * h, sx * h, sy * h, sy * h];
    let total: f32 = areas.iter().sum();
    let mut rng = Rng::new(seed);
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        let mut pick = rng.f32() * total;
        let mut face = 0;
        while face < areas.len() - 1 && pick >= areas[face] {
            pick -= areas[face];
            face += 1;
        }
        let (u, v) = (rng.f32(), rng.f32());
        let noise = 0.01 * (rng.f32() - 0.5);
        points.push(match face {
            0 => [sx * u, sy * v, noise],
            1 => [sx * u, sy * v, h + noise],
            2 => [sx * u, noise, h * v],
            3 => [sx * u, sy + noise, h * v],
            4 => [noise, sy * u, h * v],
            _ => [sx + noise, sy * u, h * v],
        });
    }
    Cloud {
        colors: Some((0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()),
        labels: None,
        points,
    }
}

/// `n` points on the floor and walls of a hall at level-0 density (625 points per m^2, jittered
/// by a quarter cell), so a 0.1 m neighbourhood holds about 20 points at every size.
fn level0_hall(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = Rng::new(seed);
    let side = ((n as f32 / 625.0) / 2.0).sqrt();
    (0..n)
        .map(|i| {
            let (u, v) = (rng.f32() * side, rng.f32() * side);
            let j = 0.01 * (rng.f32() - 0.5);
            if i % 2 == 0 {
                [u, v, j]
            } else {
                [u, j, v]
            }
        })
        .collect()
}

fn gpu_subsample(gpu: &Gpu, pts: &Points, dl: f32) -> usize {
    let mut r = gpu.recorder("bench subsample");
    let s = grid_subsample(&mut r, pts, None, None, dl).unwrap();
    r.submit().unwrap();
    gpu.read::<u32>(&s.points.count).unwrap()[0] as usize
}

fn gpu_neighbors(gpu: &Gpu, pts: &Points, radius: f32, limit: usize, v: Variant) -> u32 {
    let mut r = gpu.recorder("bench neighbors");
    let nb = radius_search_with(&mut r, pts, pts, radius, limit, v).unwrap();
    r.submit().unwrap();
    gpu.read::<u32>(&nb.count).unwrap()[0]
}

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new().expect("a Vulkan adapter");
    let adapter = gpu.adapter().name.clone();
    eprintln!("adapter: {adapter}");

    let mut g = c.benchmark_group(format!("subsample 0.04 [{adapter}]"));
    g.sample_size(10).measurement_time(Duration::from_secs(4));
    for &n in &[10_000usize, 100_000, 1_000_000] {
        let cloud = room(n, 1);
        let pts = Points::upload(&gpu, &cloud.points, &[n]).unwrap();
        gpu_subsample(&gpu, &pts, 0.04);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("gpu", n), &n, |b, _| {
            b.iter(|| gpu_subsample(&gpu, &pts, 0.04))
        });
        g.bench_with_input(BenchmarkId::new("cpu", n), &n, |b, _| {
            b.iter(|| aegis::cpu::voxel::grid_subsample(&cloud.points, None, None, 0.04).len())
        });
    }
    g.finish();

    // Neighbours at level-0 density (one point per 4 cm cell of surface, the output of the
    // first subsampling) within the level-0 radius 0.1 m: a hall whose size grows with n.
    let mut g = c.benchmark_group(format!("radius 0.1 limit 40, level-0 density [{adapter}]"));
    g.sample_size(10).measurement_time(Duration::from_secs(4));
    for &n in &[10_000usize, 100_000, 1_000_000] {
        let cloud = level0_hall(n, 2);
        let pts = Points::upload(&gpu, &cloud, &[n]).unwrap();
        g.throughput(Throughput::Elements(n as u64));
        // The default kernel choice, and the portable kernel where the default is another.
        let fits = (n * 40 * 4) as u64 <= gpu.caps().max_storage_binding;
        let default = Variant::for_search(&gpu, fits);
        for v in Variant::ALL
            .into_iter()
            .filter(|&v| v == default || v == Variant::Portable)
        {
            gpu_neighbors(&gpu, &pts, 0.1, 40, v);
            let id = BenchmarkId::new(format!("gpu {}", v.name()), n);
            g.bench_with_input(id, &n, |b, _| {
                b.iter(|| gpu_neighbors(&gpu, &pts, 0.1, 40, v))
            });
        }
        g.bench_with_input(BenchmarkId::new("cpu", n), &n, |b, _| {
            b.iter(|| {
                aegis::cpu::neighbors::radius_neighbors(&cloud, &[n], &cloud, &[n], 0.1, 40).count
                    [0]
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group(format!("pyramid of a 100k-point raw scan [{adapter}]"));
    g.sample_size(10).measurement_time(Duration::from_secs(6));
    let scan = closed_room(100_000, 3);
    let cfg = PyramidConfig {
        limits: Some([40, 40, 60, 60, 60]),
        max_points: Some(100_000),
        ..Default::default()
    };
    let run_gpu = || {
        let l0 = level0(&gpu, std::slice::from_ref(&scan), &cfg).unwrap();
        build(&gpu, &l0, &cfg)
            .unwrap()
            .download(&gpu)
            .unwrap()
            .levels
            .len()
    };
    {
        let l0 = level0(&gpu, std::slice::from_ref(&scan), &cfg).unwrap();
        let p = build(&gpu, &l0, &cfg).unwrap().download(&gpu).unwrap();
        let sizes: Vec<usize> = p.levels.iter().map(|l| l.points.len()).collect();
        eprintln!("pyramid of the 100k-point room: levels of {sizes:?} points");
    }
    // The default kernel choice per search, then the portable kernel everywhere (forced with
    // AEGIS_NEIGHBORS, which the library reads per search).
    g.bench_function("gpu", |b| b.iter(run_gpu));
    if Variant::Subgroup.available(&gpu) && std::env::var("AEGIS_NEIGHBORS").is_err() {
        std::env::set_var("AEGIS_NEIGHBORS", "portable");
        run_gpu();
        g.bench_function("gpu portable search", |b| b.iter(run_gpu));
        std::env::remove_var("AEGIS_NEIGHBORS");
    }
    g.bench_function("cpu", |b| {
        b.iter(|| {
            let l0 = aegis::cpu::voxel::grid_subsample(&scan.points, None, None, 0.04);
            let n = l0.len();
            aegis::cpu::pyramid::build(&l0.points, &[n], None, None, &cfg.spec, cfg.limits.unwrap())
                .levels
                .len()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
