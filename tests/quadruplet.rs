//! The quadruplet loss on the GPU, lazy and mean over the negatives, against the f64 reference
//! of `cpu::loss`: value and gradient of all ten descriptors of the paper's tuple at several
//! widths (1, 7, 65, 256), both hinges active, one or both inactive, other tuple shapes, and
//! the gradient scale. Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::loss::{quadruplet_bwd, quadruplet_fwd};
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::quadruplet::{self, Quadruplet, TupleShape};
use aegis::rng::Rng;
use aegis::Gpu;

const KINDS: [Quadruplet; 2] = [Quadruplet::Lazy, Quadruplet::Mean];

/// One tuple's loss and gradient on the device.
struct Case {
    shape: TupleShape,
    kind: Quadruplet,
    scale: f32,
}

fn run(gpu: &Gpu, desc: &[f32], dim: usize, case: &Case) -> (f32, Vec<f32>) {
    let Case { shape, kind, scale } = *case;
    let rows = shape.rows();
    let d = gpu.upload(desc, &[rows, dim]).unwrap();
    let loss = gpu.empty(&[1], DType::F32).unwrap();
    let grad = gpu.empty(&[rows, dim], DType::F32).unwrap();
    let mut r = gpu.recorder("quadruplet test");
    elementwise::fill(&mut r, &loss, f32::NAN).unwrap();
    elementwise::fill(&mut r, &grad, f32::NAN).unwrap();
    quadruplet::quadruplet(&mut r, &d, shape, kind, &loss, &grad, scale).unwrap();
    r.submit().unwrap();
    (gpu.read::<f32>(&loss).unwrap()[0], gpu.read(&grad).unwrap())
}

/// Compare with the reference; returns the loss so callers can check which regime they hit.
fn check(gpu: &Gpu, desc: &[f32], dim: usize, case: &Case, what: &str) -> f64 {
    let Case { shape, kind, scale } = *case;
    let what = format!("{what}, {kind:?}");
    let d64: Vec<f64> = desc.iter().map(|&x| f64::from(x)).collect();
    let (p, n) = (shape.positives, shape.negatives);
    let want_loss = quadruplet_fwd(&d64, dim, p, n, kind);
    let want: Vec<f32> = quadruplet_bwd(&d64, dim, p, n, kind)
        .iter()
        .map(|&g| (g * f64::from(scale)) as f32)
        .collect();
    let (loss, grad) = run(gpu, desc, dim, case);
    common::assert_close(
        &[loss],
        &[want_loss as f32],
        1e-5,
        1e-6,
        &format!("{what} loss"),
    );
    common::assert_close(&grad, &want, 1e-4, 1e-6, &format!("{what} grad"));
    want_loss
}

/// Random unit-ish descriptors; `spread` scales the negatives away from the anchor.
fn tuple(rng: &mut Rng, dim: usize, shape: TupleShape, spread: f32) -> Vec<f32> {
    let mut v = common::uniform(rng, shape.rows() * dim, -1.0, 1.0);
    let scale = 1.0 / (dim as f32).sqrt();
    for (i, x) in v.iter_mut().enumerate() {
        let row = i / dim;
        let is_negative = row > shape.positives;
        *x *= scale * if is_negative { spread } else { 1.0 };
    }
    v
}

#[test]
fn the_paper_tuple_matches_the_reference_at_awkward_widths() {
    let gpu = common::gpu();
    let mut rng = Rng::new(1);
    for dim in [1usize, 7, 65, 256] {
        let desc = tuple(&mut rng, dim, TupleShape::PAPER, 1.0);
        for kind in KINDS {
            let case = Case {
                shape: TupleShape::PAPER,
                kind,
                scale: 1.0,
            };
            check(&gpu, &desc, dim, &case, &format!("dim {dim}"));
        }
    }
}

#[test]
fn active_and_inactive_hinges() {
    let gpu = common::gpu();
    let mut rng = Rng::new(2);
    let shape = TupleShape::PAPER;
    let dim = 33;
    let near = tuple(&mut rng, dim, shape, 0.2);
    let mut far = tuple(&mut rng, dim, shape, 1.0);
    for row in 1 + shape.positives..1 + shape.positives + shape.negatives {
        far[row * dim] += 100.0 + row as f32;
    }
    // Far from the anchor only (n* sits among the negatives): only the second hinge.
    let mut second = far.clone();
    let last = shape.rows() - 1;
    for c in 0..dim {
        second[last * dim + c] = second[(1 + shape.positives) * dim + c];
    }
    // The premise: the first hinge (margin 0.5) is zero for every negative, the second one
    // (margin 0.2) is not for the negative that n* sits on.
    let row = |v: &[f32], r: usize| v[r * dim..(r + 1) * dim].to_vec();
    let dist = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt()
    };
    let anchor = row(&second, 0);
    let d_pos = (1..=shape.positives)
        .map(|r| dist(&anchor, &row(&second, r)))
        .fold(f32::INFINITY, f32::min);
    let negatives = 1 + shape.positives..1 + shape.positives + shape.negatives;
    let star = row(&second, last);
    for r in negatives.clone() {
        assert!(
            0.5 + d_pos < dist(&anchor, &row(&second, r)),
            "first hinge of {r}"
        );
    }
    let d_star = negatives
        .map(|r| dist(&star, &row(&second, r)))
        .fold(f32::INFINITY, f32::min);
    assert!(0.2 + d_pos > d_star, "the second hinge is not active");
    for kind in KINDS {
        let case = Case {
            shape,
            kind,
            scale: 1.0,
        };
        // Negatives close to everything: both hinges active (every negative's, for the mean).
        assert!(check(&gpu, &near, dim, &case, "near") > 0.7);
        // Negatives far from the anchor and from n*: both hinges zero, zero gradient.
        assert_eq!(check(&gpu, &far, dim, &case, "far"), 0.0);
        assert!(run(&gpu, &far, dim, &case).1.iter().all(|&g| g == 0.0));
        let loss = check(&gpu, &second, dim, &case, "second only");
        assert!(loss > 0.0 && loss <= 0.2 + 1.0, "{loss}");
    }
}

#[test]
fn other_tuple_shapes_and_the_gradient_scale() {
    let gpu = common::gpu();
    let mut rng = Rng::new(3);
    let shapes = [
        TupleShape {
            positives: 1,
            negatives: 1,
        },
        TupleShape {
            positives: 3,
            negatives: 9,
        },
    ];
    for shape in shapes {
        let desc = tuple(&mut rng, 16, shape, 0.5);
        for kind in KINDS {
            let case = Case {
                shape,
                kind,
                scale: 0.25,
            };
            check(&gpu, &desc, 16, &case, &format!("{shape:?}"));
        }
    }
}

#[test]
fn wrong_shapes_are_errors() {
    let gpu = common::gpu();
    let desc = gpu.zeros(&[9, 4], DType::F32).unwrap();
    let loss = gpu.zeros(&[1], DType::F32).unwrap();
    let grad = gpu.zeros(&[9, 4], DType::F32).unwrap();
    let mut r = gpu.recorder("errors");
    let paper = TupleShape::PAPER;
    let lazy = Quadruplet::Lazy;
    assert!(quadruplet::quadruplet(&mut r, &desc, paper, lazy, &loss, &grad, 1.0).is_err());
    let desc = gpu.zeros(&[10, 4], DType::F32).unwrap();
    assert!(quadruplet::quadruplet(&mut r, &desc, paper, lazy, &loss, &grad, 1.0).is_err());
    let grad = gpu.zeros(&[10, 4], DType::F32).unwrap();
    assert!(quadruplet::quadruplet(&mut r, &desc, paper, lazy, &loss, &grad, 1.0).is_ok());
}
