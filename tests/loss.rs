//! Softmax cross-entropy with ignored labels, class weights and per-row predictions on the GPU
//! against the f64 reference of `cpu::loss::weighted_cross_entropy`: awkward sizes (1, 7, 65,
//! 1000 rows; 1, 3, 20, 33 classes), ignored labels, all labels ignored (loss 0, zero gradient),
//! zero-weight classes, large logits (the max-shift), ties in the prediction. Gradients are
//! poisoned with NaN first.

mod common;

use aegis::cpu::loss as reference;
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::loss;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-4;
const ABS: f32 = 1e-6;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&a| a as f64).collect()
}

fn poisoned(gpu: &Gpu, shape: &[usize]) -> Tensor {
    let t = gpu.empty(shape, DType::F32).unwrap();
    let mut r = gpu.recorder("poison");
    elementwise::fill(&mut r, &t, f32::NAN).unwrap();
    r.submit().unwrap();
    t
}

/// Labels in `0..c`, a fraction `ignored` of them -1.
fn labels(rng: &mut Rng, n: usize, c: usize, ignored: f64) -> Vec<i32> {
    (0..n)
        .map(|_| {
            if rng.f64() < ignored {
                -1
            } else {
                rng.below(c) as i32
            }
        })
        .collect()
}

/// Runs the device loss (the unweighted entry point without `weights`) and compares the loss,
/// the weight sum (the labelled count without weights) and the gradient with the reference.
fn check_with(gpu: &Gpu, logits: &[f32], lab: &[i32], c: usize, w: Option<&[f32]>, what: &str) {
    let n = lab.len();
    let x = gpu.upload(logits, &[n, c]).unwrap();
    let l = gpu.upload(lab, &[n]).unwrap();
    let grad = poisoned(gpu, &[n, c]);
    let mut r = gpu.recorder("cross entropy");
    let out = match w {
        None => loss::cross_entropy(&mut r, &x, &l, &grad).unwrap(),
        Some(w) => {
            let wt = gpu.upload(w, &[c]).unwrap();
            loss::weighted_cross_entropy(&mut r, &x, &l, Some(&wt), &grad).unwrap()
        }
    };
    r.submit().unwrap();
    let w64 = w.map(f64s);
    let (want, want_grad) =
        reference::weighted_cross_entropy(&f64s(logits), lab, c, w64.as_deref());
    let got: Vec<f32> = gpu.read(&out).unwrap();
    let sum: f64 = lab
        .iter()
        .filter(|&&v| v >= 0)
        .map(|&v| w.map_or(1.0, |w| f64::from(w[v as usize])))
        .sum();
    common::assert_close(
        &got,
        &[want as f32, sum as f32],
        REL,
        ABS,
        &format!("{what}: loss and weight sum"),
    );
    let want_grad: Vec<f32> = want_grad.iter().map(|&v| v as f32).collect();
    let got_grad: Vec<f32> = gpu.read(&grad).unwrap();
    common::assert_close(&got_grad, &want_grad, REL, ABS, &format!("{what}: grad"));
}

/// [`check_with`] for the unweighted loss.
fn check(gpu: &Gpu, logits: &[f32], lab: &[i32], c: usize, what: &str) {
    check_with(gpu, logits, lab, c, None, what);
}

/// `f(rng, n, c, logits, labels)` for every awkward size: 1, 7, 65, 1000 rows of 1, 3, 20, 33
/// classes, logits in [-4, 4], 30% of the labels ignored.
fn each_size(rng: &mut Rng, mut f: impl FnMut(&mut Rng, usize, usize, Vec<f32>, Vec<i32>)) {
    for &n in &[1usize, 7, 65, 1000] {
        for &c in &[1usize, 3, 20, 33] {
            let logits = common::uniform(rng, n * c, -4.0, 4.0);
            let lab = labels(rng, n, c, 0.3);
            f(rng, n, c, logits, lab);
        }
    }
}

#[test]
fn cross_entropy_matches_cpu() {
    let gpu = common::gpu();
    each_size(&mut Rng::new(71), |_, n, c, logits, lab| {
        check(&gpu, &logits, &lab, c, &format!("{n} x {c}"));
    });
}

#[test]
fn weighted_cross_entropy_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(75);
    each_size(&mut rng, |rng, n, c, logits, lab| {
        // Some classes weigh nothing, the rest between 0.1 and 5.
        let w: Vec<f32> = (0..c)
            .map(|_| {
                if rng.f64() < 0.2 {
                    0.0
                } else {
                    0.1 + 4.9 * rng.f64() as f32
                }
            })
            .collect();
        check_with(&gpu, &logits, &lab, c, Some(&w), &format!("{n} x {c}"));
    });
    // Unit weights are the plain mean.
    let logits = common::uniform(&mut rng, 65 * 20, -4.0, 4.0);
    let lab = labels(&mut rng, 65, 20, 0.3);
    check_with(&gpu, &logits, &lab, 20, Some(&[1.0; 20]), "unit weights");
    check(
        &gpu,
        &logits,
        &lab,
        20,
        "unit weights, unweighted entry point",
    );
}

#[test]
fn mismatched_class_weights_are_an_error() {
    let gpu = common::gpu();
    let x = gpu.zeros(&[4, 3], DType::F32).unwrap();
    let l = gpu.zeros(&[4], DType::I32).unwrap();
    let g = gpu.zeros(&[4, 3], DType::F32).unwrap();
    let w = gpu.zeros(&[4], DType::F32).unwrap();
    let mut r = gpu.recorder("bad weights");
    let err = loss::weighted_cross_entropy(&mut r, &x, &l, Some(&w), &g).unwrap_err();
    assert!(err.to_string().contains("class weights"), "{err}");
}

#[test]
fn all_ignored_gives_zero_loss_and_gradient() {
    let gpu = common::gpu();
    let mut rng = Rng::new(72);
    for &n in &[1usize, 300] {
        let logits = common::uniform(&mut rng, n * 20, -4.0, 4.0);
        check(&gpu, &logits, &vec![-1; n], 20, &format!("{n} ignored"));
    }
}

#[test]
fn large_logits_do_not_overflow() {
    let gpu = common::gpu();
    let mut rng = Rng::new(73);
    let (n, c) = (65, 20);
    // exp(300) overflows f32; the max-shift keeps every term finite.
    let logits: Vec<f32> = common::uniform(&mut rng, n * c, 280.0, 300.0);
    let lab = labels(&mut rng, n, c, 0.1);
    check(&gpu, &logits, &lab, c, "large logits");
}

#[test]
fn predictions_take_the_first_maximum() {
    let gpu = common::gpu();
    let mut rng = Rng::new(74);
    for &(n, c) in &[(1usize, 1usize), (7, 3), (1000, 20)] {
        // A coarse grid of values makes ties common; most are negative and some rows wholly
        // so, which a maximum started at 0 would get wrong.
        let logits: Vec<f32> = (0..n * c)
            .map(|i| {
                let v = rng.below(5) as f32 - 5.0;
                if (i / c) % 3 == 0 {
                    v
                } else {
                    v + 3.0
                }
            })
            .collect();
        let x = gpu.upload(&logits, &[n, c]).unwrap();
        let mut r = gpu.recorder("predictions");
        let pred = loss::predictions(&mut r, &x).unwrap();
        r.submit().unwrap();
        let want: Vec<u32> = logits
            .chunks(c)
            .map(|row| {
                let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                row.iter().position(|&v| v == m).unwrap() as u32
            })
            .collect();
        assert_eq!(gpu.read::<u32>(&pred).unwrap(), want, "{n} x {c}");
    }
}

#[test]
fn mismatched_labels_are_an_error() {
    let gpu = common::gpu();
    let x = gpu.zeros(&[4, 3], DType::F32).unwrap();
    let l = gpu.zeros(&[5], DType::I32).unwrap();
    let g = gpu.zeros(&[4, 3], DType::F32).unwrap();
    let mut r = gpu.recorder("bad labels");
    let err = loss::cross_entropy(&mut r, &x, &l, &g).unwrap_err();
    assert!(err.to_string().contains("labels"), "{err}");
}
