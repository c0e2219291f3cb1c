//! Optimiser steps on the GPU against the f64 reference of `cpu::optim` over several
//! iterations with fresh gradients each step: SGD with momentum, weight decay and value clipping
//! (gradients past the clip bound included) and without clipping, Adam with L2 decay at the
//! stage-2 and a larger learning rate; parameters and optimiser state are compared each step.

mod common;

use aegis::cpu::optim as reference;
use aegis::ops::optim::{self, AdamConfig, SgdConfig};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const SIZES: [usize; 4] = [1, 7, 65, 1000];
const STEPS: u64 = 8;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&a| a as f64).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&a| a as f32).collect()
}

fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    gpu.read(t).unwrap()
}

/// Gradients in `[-scale, scale]`; with `outliers`, every seventh is 300 times larger (past
/// the clip bound of 100).
fn gradient(rng: &mut Rng, n: usize, scale: f32, outliers: bool) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let g = scale * (2.0 * rng.f32() - 1.0);
            if outliers && i % 7 == 2 {
                300.0 * g
            } else {
                g
            }
        })
        .collect()
}

fn sgd_run(gpu: &Gpu, rng: &mut Rng, n: usize, cfg: &SgdConfig) {
    let p0 = common::uniform(rng, n, -1.0, 1.0);
    let (param, buf) = (
        gpu.upload(&p0, &[n]).unwrap(),
        gpu.upload(&vec![0.0f32; n], &[n]).unwrap(),
    );
    let grad = gpu.upload(&vec![0.0f32; n], &[n]).unwrap();
    let (mut p, mut b) = (f64s(&p0), vec![0.0; n]);
    for step in 1..=STEPS {
        // Unclipped outliers would make p a difference of large terms (f32 cancellation).
        let g = gradient(rng, n, 1.0, cfg.clip.is_some());
        gpu.write(&grad, &g).unwrap();
        let mut r = gpu.recorder("sgd");
        optim::sgd_step(&mut r, &param, &grad, &buf, cfg).unwrap();
        r.submit().unwrap();
        reference::sgd_step(&mut p, &f64s(&g), &mut b, cfg);
        let what = format!("sgd n {n} clip {:?} step {step}", cfg.clip);
        common::assert_close(&read(gpu, &param), &f32s(&p), 1e-5, 1e-5, &what);
        common::assert_close(
            &read(gpu, &buf),
            &f32s(&b),
            1e-5,
            1e-5,
            &format!("{what} buf"),
        );
    }
}

#[test]
fn sgd_matches_cpu_over_several_steps() {
    let gpu = common::gpu();
    let mut rng = Rng::new(81);
    for clip in [Some(100.0), None] {
        let cfg = SgdConfig {
            lr: 1e-2,
            momentum: 0.98,
            weight_decay: 1e-3,
            clip,
        };
        for &n in &SIZES {
            sgd_run(&gpu, &mut rng, n, &cfg);
        }
    }
}

#[test]
fn sgd_clips_the_raw_gradient_before_decay() {
    let gpu = common::gpu();
    // p = 10, grad = 500: clip to 100, add wd p = 1, buf = 101, p = 10 - 0.1 * 101.
    let cfg = SgdConfig {
        lr: 0.1,
        momentum: 0.9,
        weight_decay: 0.1,
        clip: Some(100.0),
    };
    let (param, grad, buf) = (
        gpu.upload(&[10.0f32], &[1]).unwrap(),
        gpu.upload(&[500.0f32], &[1]).unwrap(),
        gpu.upload(&[0.0f32], &[1]).unwrap(),
    );
    let mut r = gpu.recorder("sgd clip");
    optim::sgd_step(&mut r, &param, &grad, &buf, &cfg).unwrap();
    r.submit().unwrap();
    assert_eq!(read(&gpu, &buf), [101.0]);
    common::assert_close(&read(&gpu, &param), &[-0.1], 1e-5, 1e-6, "clipped step");
}

fn adam_run(gpu: &Gpu, rng: &mut Rng, n: usize, scale: f32, cfg: &AdamConfig) {
    let p0 = common::uniform(rng, n, -1.0, 1.0);
    let zeros = vec![0.0f32; n];
    let [param, m, v, grad] = [&p0, &zeros, &zeros, &zeros].map(|x| gpu.upload(x, &[n]).unwrap());
    let (mut p, mut mh, mut vh) = (f64s(&p0), vec![0.0; n], vec![0.0; n]);
    for step in 1..=STEPS {
        let g = gradient(rng, n, scale, false);
        gpu.write(&grad, &g).unwrap();
        let mut r = gpu.recorder("adam");
        optim::adam_step(&mut r, &param, &grad, (&m, &v), step, cfg).unwrap();
        r.submit().unwrap();
        reference::adam_step(&mut p, &f64s(&g), &mut mh, &mut vh, step, cfg);
        let what = format!("adam n {n} lr {} scale {scale} step {step}", cfg.lr);
        common::assert_close(&read(gpu, &param), &f32s(&p), 1e-5, 1e-6, &what);
        // m is a sum of terms of either sign: its f32 error scales with the gradients.
        let m_abs = 1e-6 * scale;
        common::assert_close(
            &read(gpu, &m),
            &f32s(&mh),
            1e-5,
            m_abs,
            &format!("{what} m"),
        );
        // v sums squares; (1 - beta2) in f32 is off by 1.3e-5 relative.
        let v_abs = 1e-9 * scale * scale;
        common::assert_close(
            &read(gpu, &v),
            &f32s(&vh),
            1e-4,
            v_abs,
            &format!("{what} v"),
        );
    }
}

#[test]
fn adam_matches_cpu_over_several_steps() {
    let gpu = common::gpu();
    let mut rng = Rng::new(82);
    // Adam's step is invariant to the gradient scale; 300 also exercises large moments.
    for (lr, scale) in [(1e-4, 1.0), (1e-2, 1.0), (1e-4, 300.0)] {
        let cfg = AdamConfig::new(lr, 1e-3);
        for &n in &SIZES {
            adam_run(&gpu, &mut rng, n, scale, &cfg);
        }
    }
}

#[test]
fn adam_rejects_step_zero_and_mismatched_state() {
    let gpu = common::gpu();
    let a = gpu.upload(&[0.0f32; 4], &[4]).unwrap();
    let b = gpu.upload(&[0.0f32; 3], &[3]).unwrap();
    let cfg = AdamConfig::new(1e-4, 1e-3);
    let mut r = gpu.recorder("bad adam");
    assert!(optim::adam_step(&mut r, &a, &a.clone(), (&a.clone(), &a.clone()), 0, &cfg).is_err());
    assert!(optim::adam_step(&mut r, &a, &a.clone(), (&b, &a.clone()), 1, &cfg).is_err());
}
