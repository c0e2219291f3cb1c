//! Activations, dropout and residual adds on the GPU against the f64 references of
//! `cpu::activation`: awkward sizes (1, 7, 65, 1000), in-place and out-of-place variants, and
//! dropout reproducible for a seed with the right keep ratio. Outputs are poisoned with NaN
//! first.

mod common;

use aegis::cpu::activation as reference;
use aegis::gpu::DType;
use aegis::ops::activation::{self, Dropout, DROPOUT_P, LEAKY_SLOPE};
use aegis::ops::elementwise;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-5;
const ABS: f32 = 1e-6;
const SIZES: [usize; 4] = [1, 7, 65, 1000];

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

/// Values in [-1, 1) with exact zeros sprinkled in (the derivative's edge case).
fn values(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            if i % 5 == 3 {
                0.0
            } else {
                2.0 * rng.f32() - 1.0
            }
        })
        .collect()
}

#[test]
fn leaky_relu_and_relu_match_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(51);
    for &n in &SIZES {
        let (xh, dyh) = (values(&mut rng, n), values(&mut rng, n));
        let (xd, dyd) = (f64s(&xh), f64s(&dyh));
        let x = gpu.upload(&xh, &[n]).unwrap();
        let dy = gpu.upload(&dyh, &[n]).unwrap();
        for slope in [LEAKY_SLOPE, 0.0] {
            let what = format!("slope {slope}, n {n}");
            let (want_y, want_dx) = if slope == 0.0 {
                (reference::relu_fwd(&xd), reference::relu_bwd(&xd, &dyd))
            } else {
                let s = slope as f64;
                let y = reference::leaky_relu_fwd(&xd, s);
                (y, reference::leaky_relu_bwd(&xd, &dyd, s))
            };
            let (y, dx) = (poisoned(&gpu, &[n]), poisoned(&gpu, &[n]));
            let y_in = gpu.upload(&xh, &[n]).unwrap();
            let (dx_in, dx_out) = (
                gpu.upload(&dyh, &[n]).unwrap(),
                gpu.upload(&dyh, &[n]).unwrap(),
            );
            let mut r = gpu.recorder("activation");
            activation::leaky_relu(&mut r, &x, &y, slope).unwrap();
            activation::leaky_relu_inplace(&mut r, &y_in, slope).unwrap();
            activation::activation_backward(&mut r, &x, &dy, &dx, slope).unwrap();
            // In place on the gradient, from the forward input and from the forward output.
            activation::activation_backward_inplace(&mut r, &x, &dx_in, slope).unwrap();
            activation::activation_backward_inplace(&mut r, &y, &dx_out, slope).unwrap();
            r.submit().unwrap();
            let (want_y, want_dx) = (f32s(&want_y), f32s(&want_dx));
            common::assert_close(&read(&gpu, &y), &want_y, REL, ABS, &what);
            common::assert_close(&read(&gpu, &y_in), &want_y, REL, ABS, &what);
            for (t, how) in [(&dx, "dx"), (&dx_in, "dx in place"), (&dx_out, "dx from y")] {
                let label = format!("{what} {how}");
                common::assert_close(&read(&gpu, t), &want_dx, REL, ABS, &label);
            }
        }
    }
}

#[test]
fn relu_of_the_shorthand_is_slope_zero() {
    let gpu = common::gpu();
    let xh = [-2.0f32, -0.0, 0.0, 0.5, 3.0];
    let x = gpu.upload(&xh, &[5]).unwrap();
    let (y, y_in) = (poisoned(&gpu, &[5]), gpu.upload(&xh, &[5]).unwrap());
    let mut r = gpu.recorder("relu");
    activation::relu(&mut r, &x, &y).unwrap();
    activation::relu_inplace(&mut r, &y_in).unwrap();
    r.submit().unwrap();
    for t in [&y, &y_in] {
        assert_eq!(read(&gpu, t), [0.0, 0.0, 0.0, 0.5, 3.0]);
    }
}

/// `xh` through dropout `d` on the device, out of place (into a poisoned output) and in place.
fn both_dropouts(gpu: &Gpu, xh: &[f32], d: Dropout) -> (Vec<f32>, Vec<f32>) {
    let n = xh.len();
    let x = gpu.upload(xh, &[n]).unwrap();
    let y = poisoned(gpu, &[n]);
    let y_in = gpu.upload(xh, &[n]).unwrap();
    let mut r = gpu.recorder("dropout");
    activation::dropout(&mut r, &x, &y, d).unwrap();
    activation::dropout_inplace(&mut r, &y_in, d).unwrap();
    r.submit().unwrap();
    (read(gpu, &y), read(gpu, &y_in))
}

#[test]
fn dropout_matches_its_host_twin_and_the_cpu_reference() {
    let gpu = common::gpu();
    let mut rng = Rng::new(52);
    for &n in &SIZES {
        let xh = values(&mut rng, n);
        let d = Dropout {
            seed: rng.below(1 << 30) as u32,
            p: DROPOUT_P,
        };
        let (y, y_in) = both_dropouts(&gpu, &xh, d);
        let mask: Vec<f64> = (0..n)
            .map(|i| activation::dropout_scale(d, i as u32) as f64)
            .collect();
        let want = f32s(&reference::dropout_fwd(&f64s(&xh), Some(&mask)));
        let what = format!("dropout n {n}");
        common::assert_close(&y, &want, REL, ABS, &what);
        // The backward is the same masking of the gradient.
        let back = f32s(&reference::dropout_bwd(&f64s(&xh), Some(&mask)));
        common::assert_close(&y_in, &back, REL, ABS, &what);
    }
}

/// Dropout over a tensor past one storage binding runs in chunks, each starting its mask at
/// its own first element: every element keeps the mask it has in one piece (here a binding of
/// 64 KiB imposed on the device, so 50,001 floats take four chunks), in place too.
#[test]
fn dropout_past_one_binding_keeps_each_elements_mask() {
    let gpu = common::gpu_binding_limit(64 * 1024);
    let n = 50_001;
    assert!((n * 4) as u64 > gpu.caps().max_storage_binding);
    let mut rng = Rng::new(53);
    let xh = values(&mut rng, n);
    let d = Dropout {
        seed: 0x5eed,
        p: DROPOUT_P,
    };
    let (y, y_in) = both_dropouts(&gpu, &xh, d);
    let want: Vec<f32> = xh
        .iter()
        .enumerate()
        .map(|(i, v)| v * activation::dropout_scale(d, i as u32))
        .collect();
    assert_eq!(y, want);
    assert_eq!(y_in, want);
}

#[test]
fn dropout_is_reproducible_and_keeps_nine_in_ten() {
    let gpu = common::gpu();
    let n = 200_000;
    let ones = gpu.upload(&vec![1.0f32; n], &[n]).unwrap();
    let run = |seed: u32| {
        let y = poisoned(&gpu, &[n]);
        let mut r = gpu.recorder("dropout draw");
        let d = Dropout { seed, p: DROPOUT_P };
        activation::dropout(&mut r, &ones, &y, d).unwrap();
        r.submit().unwrap();
        read(&gpu, &y)
    };
    let (a, b, other) = (run(7), run(7), run(8));
    assert_eq!(a, b, "the same seed must give the same mask");
    let scale = 1.0 / (1.0 - DROPOUT_P);
    assert!(
        a.iter().all(|&v| v == 0.0 || v == scale),
        "values are 0 or 1/(1-p)"
    );
    let kept = a.iter().filter(|&&v| v != 0.0).count() as f64 / n as f64;
    // Binomial standard deviation at n = 200k is 0.00067; allow 5 sigma.
    assert!((kept - 0.9).abs() < 0.0034, "keep ratio {kept}");
    let differ = a.iter().zip(&other).filter(|(u, v)| u != v).count() as f64 / n as f64;
    // Independent masks disagree on 2 p (1 - p) = 18% of the elements.
    assert!(
        (differ - 0.18).abs() < 0.01,
        "seeds 7 and 8 differ on {differ}"
    );
    // Neighbouring elements are independent too: P(both dropped) = p^2.
    let pairs = a.windows(2).filter(|w| w[0] == 0.0 && w[1] == 0.0).count() as f64;
    let both = pairs / (n - 1) as f64;
    assert!((both - 0.01).abs() < 0.002, "adjacent drops {both}");
}

#[test]
fn dropout_rejects_a_bad_probability() {
    let gpu = common::gpu();
    let x = gpu.zeros(&[4], DType::F32).unwrap();
    let mut r = gpu.recorder("bad dropout");
    let err = activation::dropout_inplace(&mut r, &x, Dropout { seed: 1, p: 1.5 }).unwrap_err();
    assert!(err.to_string().contains("not in [0, 1]"), "{err}");
}

#[test]
fn residual_adds_match() {
    let gpu = common::gpu();
    let mut rng = Rng::new(53);
    for &n in &SIZES {
        let (ah, bh) = (values(&mut rng, n), values(&mut rng, n));
        let want: Vec<f32> = ah.iter().zip(&bh).map(|(a, b)| a + b).collect();
        let [a, b, z_in] = [&ah, &bh, &bh].map(|v| gpu.upload(v, &[n]).unwrap());
        let z = poisoned(&gpu, &[n]);
        let mut r = gpu.recorder("add");
        activation::add(&mut r, &a, &b, &z).unwrap();
        activation::add_inplace(&mut r, &a, &z_in).unwrap();
        r.submit().unwrap();
        assert_eq!(read(&gpu, &z), want, "add n {n}");
        assert_eq!(read(&gpu, &z_in), want, "add in place n {n}");
    }
    let (a, b) = (
        gpu.zeros(&[3], DType::F32).unwrap(),
        gpu.zeros(&[4], DType::F32).unwrap(),
    );
    let mut r = gpu.recorder("bad add");
    assert!(activation::add_inplace(&mut r, &a, &b).is_err());
}
