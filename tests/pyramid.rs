//! The whole 5-level pyramid on the device against the CPU reference, on a real sensor frame
//! (Open3D's Redwood frame in the ScanNetPR layout) and on seeded batches: points exactly as
//! the level-by-level reference, neighbour, pool and upsample matrices index for index.

mod common;

use aegis::cpu::pyramid as cpu;
use aegis::data::Cloud;
use aegis::ops::pyramid::{build, level0, PyramidConfig};
use aegis::pyramid::{calibrate_limit, HostPyramid};
use aegis::rng::Rng;
use aegis::Gpu;

fn real_frame() -> Cloud {
    aegis::data::ply::read_ply(
        std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/redwood-scannetpr/scans/scene9000_00/input_pcd_0mean/scene9000_00_0_sub.ply"
        )),
        &Default::default(),
    )
    .unwrap()
}

fn room(rng: &mut Rng, n: usize) -> Cloud {
    // A floor, two walls and a box: surfaces like an indoor scan.
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let (u, v) = (rng.f32() * 3.0, rng.f32() * 2.5);
        points.push(match i % 4 {
            0 => [u, v, 0.0],
            1 => [u, 0.0, v],
            2 => [0.0, u * 0.8, v],
            _ => [
                1.0 + 0.5 * rng.f32(),
                1.0 + 0.4 * rng.f32(),
                0.6 * rng.f32(),
            ],
        });
    }
    Cloud {
        colors: Some((0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()),
        labels: Some((0..n).map(|_| rng.below(5) as i32).collect()),
        points,
    }
}

fn compare(gpu: &Gpu, clouds: &[Cloud], cfg: &PyramidConfig) -> HostPyramid {
    let l0 = level0(gpu, clouds, cfg).unwrap();
    let got = build(gpu, &l0, cfg).unwrap().download(gpu).unwrap();
    let pts: Vec<[f32; 3]> = l0.iter().flat_map(|c| c.points.clone()).collect();
    let lens: Vec<usize> = l0.iter().map(|c| c.len()).collect();
    // Points level by level against the CPU subsampling of the previous GPU level.
    for l in 1..got.levels.len() {
        let prev = &got.levels[l - 1];
        let (w, wl) = aegis::cpu::voxel::grid_subsample_batch(
            &prev.points,
            &prev.lengths,
            None,
            None,
            cfg.spec.dl[l],
        );
        let g = &got.levels[l];
        assert_eq!(g.lengths, wl, "level {l} lengths");
        for (i, (a, b)) in g.points.iter().zip(&w.points).enumerate() {
            for k in 0..3 {
                assert!(
                    (a[k] - b[k]).abs() <= 1e-6 * b[k].abs().max(1.0),
                    "level {l} point {i}"
                );
            }
        }
    }
    assert_eq!(got.levels[0].points, pts);
    assert_eq!(got.levels[0].lengths, lens);
    // Matrices exactly, on the device's own points.
    let levels = got
        .levels
        .iter()
        .map(|l| (l.points.clone(), l.lengths.clone()))
        .collect();
    let pool_limits = std::array::from_fn(|l| got.levels[l].pools.as_ref().map_or(1, |p| p.stride));
    if cfg.limits.is_some() {
        assert_eq!(
            pool_limits[..4],
            got.limits[..4],
            "given limits bound pools too"
        );
    }
    let want = cpu::with_points(levels, None, None, &cfg.spec, got.limits, pool_limits);
    for (l, (g, w)) in got.levels.iter().zip(&want.levels).enumerate() {
        assert_eq!(g.neighbors, w.neighbors, "level {l} neighbors");
        assert_eq!(g.pools, w.pools, "level {l} pools");
        assert_eq!(g.upsamples, w.upsamples, "level {l} upsamples");
    }
    got
}

#[test]
fn real_frame_pyramid_matches_cpu() {
    let gpu = common::gpu();
    let cfg = PyramidConfig {
        limits: Some([40, 40, 60, 60, 60]),
        ..Default::default()
    };
    let p = compare(&gpu, &[real_frame()], &cfg);
    let sizes: Vec<usize> = p.levels.iter().map(|l| l.points.len()).collect();
    assert!(
        sizes.windows(2).all(|w| w[0] > w[1]),
        "levels shrink: {sizes:?}"
    );
    // Conv neighbourhoods contain the point itself first.
    let nb = &p.levels[0].neighbors;
    assert!((0..p.levels[0].points.len()).all(|i| nb.index[i * nb.stride] == i as u32));
}

#[test]
fn batched_pyramid_matches_cpu_without_truncation() {
    let gpu = common::gpu();
    let mut rng = Rng::new(31);
    let clouds = vec![
        room(&mut rng, 3000),
        room(&mut rng, 1),
        room(&mut rng, 2222),
    ];
    let cfg = PyramidConfig {
        max_points: Some(1500),
        seed: 5,
        ..Default::default()
    };
    let p = compare(&gpu, &clouds, &cfg);
    assert!(p.levels[0].lengths.iter().all(|&l| l <= 1500));
    // No truncation: the limit is the largest neighbourhood, of the conv neighbours and of
    // the pool neighbours (a coarse point can have more fine neighbours than any fine point).
    for lv in &p.levels {
        for nb in std::iter::once(&lv.neighbors).chain(&lv.pools) {
            assert!(nb.count.iter().all(|&c| c as usize <= nb.stride));
        }
    }
}

/// Without limits no pool neighbour is cut either, on synthetic rooms whose coarse points have
/// more fine neighbours than any fine point (the case the conv counts alone missed).
#[test]
fn no_limits_keep_every_pool_neighbour() {
    let gpu = common::gpu();
    let dir = std::env::temp_dir().join(format!("aegis-pool-widths-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = aegis::data::synth::SynthConfig {
        rooms: 3,
        scans_per_room: 1,
        keyframes_per_scan: 4,
        ..Default::default()
    };
    aegis::data::synth::generate(&dir, &cfg).unwrap();
    let set = aegis::data::scannetpr::ScanNetPR::open(&dir).unwrap();
    let mut wider = 0;
    for split in [aegis::data::Split::Train, aegis::data::Split::Test] {
        for f in set.load_split(split).unwrap().frames {
            let cloud = aegis::data::ply::read_ply(&f.cloud, &Default::default()).unwrap();
            let p = compare(&gpu, &[cloud], &PyramidConfig::default());
            for (l, lv) in p.levels.iter().enumerate().take(4) {
                let pools = lv.pools.as_ref().unwrap();
                let most = pools.count.iter().copied().max().unwrap_or(0) as usize;
                assert!(
                    most <= pools.stride,
                    "level {l}: {most} pool neighbours cut"
                );
                wider += usize::from(most > p.limits[l]);
            }
        }
    }
    assert!(
        wider > 0,
        "no pool neighbourhood wider than the conv ones: the test shows nothing"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn same_input_same_pyramid_bit_for_bit() {
    let gpu = common::gpu();
    let mut rng = Rng::new(32);
    let clouds = vec![room(&mut rng, 4000)];
    let cfg = PyramidConfig {
        limits: Some([20, 20, 30, 30, 30]),
        ..Default::default()
    };
    let a = build(&gpu, &level0(&gpu, &clouds, &cfg).unwrap(), &cfg)
        .unwrap()
        .download(&gpu)
        .unwrap();
    let b = build(&gpu, &level0(&gpu, &clouds, &cfg).unwrap(), &cfg)
        .unwrap()
        .download(&gpu)
        .unwrap();
    assert_eq!(a, b);
}

#[test]
fn calibration_keeps_the_requested_share_untouched() {
    let counts: Vec<u32> = (1..=100).collect();
    assert_eq!(calibrate_limit(&counts, 0.9), 90);
    assert_eq!(calibrate_limit(&[5, 5, 5], 0.9), 5);
    assert_eq!(calibrate_limit(&[], 0.9), 1);
}

#[test]
fn empty_cloud_is_an_error() {
    let gpu = common::gpu();
    let err = level0(&gpu, &[Cloud::default()], &PyramidConfig::default()).unwrap_err();
    assert!(err.to_string().contains("no points"), "{err}");
}

#[test]
fn a_million_raw_points_and_a_matrix_past_one_binding() {
    use aegis::cpu::neighbors::radius_neighbors;
    use aegis::ops::neighbors::radius_search;
    use aegis::ops::voxel::Points;
    let gpu = common::gpu();
    let mut rng = Rng::new(33);
    let raw = room(&mut rng, 1_000_000);
    // Level 0 of a million raw points, against the CPU subsampling.
    let cfg = PyramidConfig {
        limits: Some([20, 20, 30, 30, 30]),
        ..Default::default()
    };
    let l0 = level0(&gpu, std::slice::from_ref(&raw), &cfg).unwrap();
    let want = aegis::cpu::voxel::grid_subsample(&raw.points, None, None, 0.04);
    assert_eq!(l0[0].len(), want.points.len());
    for (i, (a, b)) in l0[0].points.iter().zip(&want.points).enumerate() {
        for k in 0..3 {
            assert!(
                (a[k] - b[k]).abs() <= 1e-6 * b[k].abs().max(1.0),
                "level 0 point {i}: {a:?} against {b:?}"
            );
        }
    }
    // The levels above it and their matrices, against the CPU as for small clouds.
    compare(&gpu, std::slice::from_ref(&raw), &cfg);
    // A neighbour matrix of the raw points: 1e6 x 40 u32 = 160 MB, over lavapipe's 128 MiB
    // binding (imposed on any adapter), so the search writes it in chunks.
    let limit = 40;
    let gpu = common::gpu_binding_limit(common::LAVAPIPE_BINDING);
    let pts = Points::upload(&gpu, &raw.points, &[raw.len()]).unwrap();
    assert!((raw.len() * limit * 4) as u64 > gpu.caps().max_storage_binding);
    let mut r = gpu.recorder("big matrix");
    let nb = radius_search(&mut r, &pts, &pts, 0.02, limit).unwrap();
    r.submit().unwrap();
    let got: Vec<u32> = gpu.read(&nb.index).unwrap();
    let want = radius_neighbors(
        &raw.points,
        &[raw.len()],
        &raw.points,
        &[raw.len()],
        0.02,
        limit,
    );
    assert_eq!(gpu.read::<u32>(&nb.count).unwrap(), want.count);
    let bad = got.iter().zip(&want.index).filter(|(a, b)| a != b).count();
    assert_eq!(bad, 0, "{bad} of {} entries differ", got.len());
}
