//! Max-pooling, nearest upsampling and concatenation on the GPU against the f64 reference of
//! `cpu::pool`, on real radius-neighbour matrices of random clouds (so rows with shadows, and
//! rows of nothing but shadows, occur): the zero shadow row clips maxima at 0, ties go to the
//! first column, the argmax is compared exactly, and the backward passes (through inverted
//! lists) match the reference, also when accumulating. Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::neighbors::radius_neighbors;
use aegis::cpu::pool as reference;
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::neighbors::radius_search;
use aegis::ops::pool;
use aegis::ops::voxel::Points;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-5;
const ABS: f32 = 1e-5;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&a| a as f64).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&a| a as f32).collect()
}

fn poisoned(gpu: &Gpu, shape: &[usize]) -> Tensor {
    let t = gpu.empty(shape, DType::F32).unwrap();
    let mut r = gpu.recorder("poison");
    elementwise::fill(&mut r, &t, f32::NAN).unwrap();
    r.submit().unwrap();
    t
}

fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    gpu.read(t).unwrap()
}

fn cloud(rng: &mut Rng, n: usize) -> Vec<[f32; 3]> {
    (0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()
}

/// Features in [-1, 1] on a grid of 1/4, so ties between neighbours are common.
fn features(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| (rng.below(9) as f32 - 4.0) * 0.25).collect()
}

/// A neighbour matrix of `nq` random queries among `ns` random supports.
fn matrix(rng: &mut Rng, ns: usize, nq: usize, radius: f32, width: usize) -> Vec<u32> {
    let s = cloud(rng, ns);
    let q = cloud(rng, nq);
    radius_neighbors(&q, &[nq], &s, &[ns], radius, width).index
}

/// (Ns, Nq, C, radius, width): degenerate, odd, past a workgroup, and a big level.
const CASES: [(usize, usize, usize, f32, usize); 5] = [
    (1, 1, 1, 0.5, 1),
    (7, 3, 3, 0.6, 4),
    (65, 20, 33, 0.3, 8),
    (1000, 250, 7, 0.12, 16),
    (300, 65, 64, 0.2, 12),
];

/// Max-pool forward and backward of one case against the reference.
fn check_max_pool(gpu: &Gpu, rng: &mut Rng, ns: usize, c: usize, pools: &[u32], width: usize) {
    let nq = pools.len() / width;
    let what = format!("max pool {ns}->{nq} x{c} width {width}");
    let xh = features(rng, ns * c);
    let dyh = common::uniform(rng, nq * c, -1.0, 1.0);
    let prior = common::uniform(rng, ns * c, -1.0, 1.0);
    let x = gpu.upload(&xh, &[ns, c]).unwrap();
    let p = gpu.upload(pools, &[nq * width]).unwrap();
    let dy = gpu.upload(&dyh, &[nq, c]).unwrap();
    let (y, dx) = (poisoned(gpu, &[nq, c]), poisoned(gpu, &[ns, c]));
    let dx_acc = gpu.upload(&prior, &[ns, c]).unwrap();
    let mut r = gpu.recorder("max pool");
    let argmax = pool::max_pool(&mut r, &x, &p, width, &y).unwrap();
    pool::max_pool_backward(&mut r, &argmax, &dy, &dx, false).unwrap();
    pool::max_pool_backward(&mut r, &argmax, &dy, &dx_acc, true).unwrap();
    r.submit().unwrap();

    let want = reference::max_pool_fwd(&f64s(&xh), c, pools, width);
    assert_eq!(read(gpu, &y), f32s(&want.y), "{what}: y");
    assert_eq!(
        gpu.read::<u32>(&argmax).unwrap(),
        want.argmax,
        "{what}: argmax"
    );
    let want_dx = reference::max_pool_bwd(&want.argmax, &f64s(&dyh), c, ns);
    common::assert_close(&read(gpu, &dx), &f32s(&want_dx), REL, ABS, &what);
    let summed: Vec<f32> = want_dx
        .iter()
        .zip(&prior)
        .map(|(a, b)| *a as f32 + b)
        .collect();
    common::assert_close(
        &read(gpu, &dx_acc),
        &summed,
        REL,
        ABS,
        &format!("{what} acc"),
    );
}

#[test]
fn max_pool_matches_cpu_with_shadows() {
    let gpu = common::gpu();
    let mut rng = Rng::new(61);
    let (mut partial_rows, mut empty_rows) = (0, 0);
    for &(ns, nq, c, radius, width) in &CASES {
        let pools = matrix(&mut rng, ns, nq, radius, width);
        for row in pools.chunks(width) {
            let shadows = row.iter().filter(|&&s| s as usize >= ns).count();
            partial_rows += usize::from(shadows > 0 && shadows < width);
            empty_rows += usize::from(shadows == width);
        }
        check_max_pool(&gpu, &mut rng, ns, c, &pools, width);
    }
    assert!(partial_rows > 10, "only {partial_rows} rows have a shadow");
    assert!(empty_rows > 0, "no row is all shadow");
}

#[test]
fn max_pool_of_a_device_radius_search() {
    let gpu = common::gpu();
    let mut rng = Rng::new(62);
    let (ns, nq, width) = (700, 90, 10);
    let (s, q) = (cloud(&mut rng, ns), cloud(&mut rng, nq));
    let (sp, qp) = (
        Points::upload(&gpu, &s, &[ns]).unwrap(),
        Points::upload(&gpu, &q, &[nq]).unwrap(),
    );
    let mut r = gpu.recorder("pool neighbours");
    let nb = radius_search(&mut r, &qp, &sp, 0.15, width).unwrap();
    r.submit().unwrap();
    let pools: Vec<u32> = gpu.read(&nb.index).unwrap();
    let pools = &pools[..nq * width];
    assert!(
        pools.iter().any(|&i| i as usize == ns),
        "no shadow in the matrix"
    );
    check_max_pool(&gpu, &mut rng, ns, 19, pools, width);
}

#[test]
fn shadow_clips_negative_maxima_at_zero() {
    let gpu = common::gpu();
    // Two supports, both negative; row 0 has a shadow, row 1 does not, row 2 is all shadow.
    let x = gpu.upload(&[-1.0f32, -0.5, -2.0, -0.25], &[2, 2]).unwrap();
    let pools = gpu.upload(&[0u32, 2, 1, 0, 5, 2], &[6]).unwrap();
    let y = poisoned(&gpu, &[3, 2]);
    let mut r = gpu.recorder("clip");
    let argmax = pool::max_pool(&mut r, &x, &pools, 2, &y).unwrap();
    r.submit().unwrap();
    assert_eq!(read(&gpu, &y), [0.0, 0.0, -1.0, -0.25, 0.0, 0.0]);
    assert_eq!(gpu.read::<u32>(&argmax).unwrap(), [2, 2, 0, 1, 2, 2]);
}

#[test]
fn nearest_upsample_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(63);
    for &(ns, nf, c, radius, width) in &CASES {
        let what = format!("upsample {ns}->{nf} x{c}");
        let up = matrix(&mut rng, ns, nf, radius, width);
        let xh = common::uniform(&mut rng, ns * c, -1.0, 1.0);
        let dyh = common::uniform(&mut rng, nf * c, -1.0, 1.0);
        let prior = common::uniform(&mut rng, ns * c, -1.0, 1.0);
        let x = gpu.upload(&xh, &[ns, c]).unwrap();
        let u = gpu.upload(&up, &[nf * width]).unwrap();
        let dy = gpu.upload(&dyh, &[nf, c]).unwrap();
        let (y, dx) = (poisoned(&gpu, &[nf, c]), poisoned(&gpu, &[ns, c]));
        let dx_acc = gpu.upload(&prior, &[ns, c]).unwrap();
        let mut r = gpu.recorder("upsample");
        pool::nearest_upsample(&mut r, &x, &u, width, &y).unwrap();
        let inv = pool::upsample_inverse(&mut r, &u, nf, width, ns).unwrap();
        pool::nearest_upsample_backward(&mut r, &inv, &dy, &dx, false).unwrap();
        pool::nearest_upsample_backward(&mut r, &inv, &dy, &dx_acc, true).unwrap();
        r.submit().unwrap();

        let want = reference::nearest_upsample_fwd(&f64s(&xh), c, &up, width);
        assert_eq!(read(&gpu, &y), f32s(&want), "{what}: y");
        let want_dx = reference::nearest_upsample_bwd(&f64s(&dyh), c, &up, width, ns);
        common::assert_close(&read(&gpu, &dx), &f32s(&want_dx), REL, ABS, &what);
        let summed: Vec<f32> = want_dx
            .iter()
            .zip(&prior)
            .map(|(a, b)| *a as f32 + b)
            .collect();
        common::assert_close(&read(&gpu, &dx_acc), &summed, REL, ABS, &what);
    }
}

#[test]
fn concatenations_match_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(64);
    for &(n, ca, cb) in &[(1, 1, 1), (7, 3, 5), (65, 33, 1), (1000, 64, 32)] {
        let what = format!("concat {n} x ({ca} + {cb})");
        let (ah, bh) = (
            common::uniform(&mut rng, n * ca, -1.0, 1.0),
            common::uniform(&mut rng, n * cb, -1.0, 1.0),
        );
        let dyh = common::uniform(&mut rng, n * (ca + cb), -1.0, 1.0);
        let (a, b) = (
            gpu.upload(&ah, &[n, ca]).unwrap(),
            gpu.upload(&bh, &[n, cb]).unwrap(),
        );
        let dy = gpu.upload(&dyh, &[n, ca + cb]).unwrap();
        let y = poisoned(&gpu, &[n, ca + cb]);
        let (da, db) = (poisoned(&gpu, &[n, ca]), poisoned(&gpu, &[n, cb]));
        let (da_acc, db_acc) = (
            gpu.upload(&ah, &[n, ca]).unwrap(),
            gpu.upload(&bh, &[n, cb]).unwrap(),
        );
        let mut r = gpu.recorder("concat");
        pool::concat_channels(&mut r, &a, &b, &y).unwrap();
        pool::concat_channels_backward(&mut r, &dy, &da, &db, false).unwrap();
        pool::concat_channels_backward(&mut r, &dy, &da_acc, &db_acc, true).unwrap();
        r.submit().unwrap();

        let want = reference::concat_channels_fwd(&f64s(&ah), ca, &f64s(&bh), cb);
        assert_eq!(read(&gpu, &y), f32s(&want), "{what}");
        let (wa, wb) = reference::concat_channels_bwd(&f64s(&dyh), ca, cb);
        assert_eq!(read(&gpu, &da), f32s(&wa), "{what}: da");
        assert_eq!(read(&gpu, &db), f32s(&wb), "{what}: db");
        let plus = |w: &[f64], p: &[f32]| -> Vec<f32> {
            w.iter().zip(p).map(|(u, v)| *u as f32 + v).collect()
        };
        assert_eq!(read(&gpu, &da_acc), plus(&wa, &ah), "{what}: da acc");
        assert_eq!(read(&gpu, &db_acc), plus(&wb, &bh), "{what}: db acc");
    }
}

#[test]
fn row_concatenation_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(65);
    let c = 5;
    let lens = [7usize, 1, 65];
    let parts: Vec<Vec<f32>> = lens
        .iter()
        .map(|&n| common::uniform(&mut rng, n * c, -1.0, 1.0))
        .collect();
    let dev: Vec<Tensor> = parts
        .iter()
        .zip(&lens)
        .map(|(p, &n)| gpu.upload(p, &[n, c]).unwrap())
        .collect();
    let total: usize = lens.iter().sum();
    let y = poisoned(&gpu, &[total, c]);
    let mut r = gpu.recorder("concat rows");
    pool::concat_rows(&mut r, &dev.iter().collect::<Vec<_>>(), &y).unwrap();
    r.submit().unwrap();
    let host: Vec<Vec<f64>> = parts.iter().map(|p| f64s(p)).collect();
    let refs: Vec<&[f64]> = host.iter().map(|p| p.as_slice()).collect();
    let want = reference::concat_rows_fwd(&refs);
    assert_eq!(read(&gpu, &y), f32s(&want));
}
