//! Matrix products and `nn.Linear` on the GPU against the f64 reference of `cpu::linear`: every
//! kernel variant, awkward sizes (1, 7, 65, 129: not multiples of 4, 8, 16, 32 or 64), all
//! transpose combinations, bias, accumulation, 10,000-row operands and the bias-gradient sums.
//! Outputs are poisoned with NaN first so an unwritten element fails.

mod common;

use aegis::cpu::linear::{self as reference, MatDims, Trans};
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::matmul::{self, LinearGradients, MatmulSpec, Variant};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-4;
const ABS: f32 = 1e-4;
const TRANSPOSES: [(Trans, Trans); 4] = [
    (Trans::No, Trans::No),
    (Trans::No, Trans::Yes),
    (Trans::Yes, Trans::No),
    (Trans::Yes, Trans::Yes),
];
/// (m, k, n): degenerate, odd, just past a tile, and not a multiple of any tile size.
const AWKWARD: [(usize, usize, usize); 7] = [
    (1, 1, 1),
    (7, 5, 3),
    (65, 7, 33),
    (100, 129, 65),
    (33, 64, 31),
    (129, 2, 7),
    (40, 0, 9),
];
/// (m, k, n, A transposed, B transposed) that the subgroup kernel reads with vec4 loads
/// (`matmul::vec4_loads`), with ragged 32 x 32 tiles: every size a multiple of 4, then ones
/// where only the transposes' stored rows are (a ragged k, m or n the vec4s never cross).
const VEC4: [(usize, usize, usize, Trans, Trans); 10] = [
    (68, 36, 44, Trans::No, Trans::No),
    (68, 36, 44, Trans::No, Trans::Yes),
    (68, 36, 44, Trans::Yes, Trans::No),
    (68, 36, 44, Trans::Yes, Trans::Yes),
    (4, 4, 4, Trans::No, Trans::No),
    (4, 4, 4, Trans::Yes, Trans::Yes),
    (36, 7, 40, Trans::Yes, Trans::No),
    (36, 1, 4, Trans::Yes, Trans::No),
    (5, 12, 9, Trans::No, Trans::Yes),
    (33, 260, 31, Trans::No, Trans::Yes),
];

/// One product with its inputs on the host and on the device.
struct Case {
    m: usize,
    k: usize,
    n: usize,
    ta: Trans,
    tb: Trans,
    a: Vec<f32>,
    b: Vec<f32>,
    bias: Option<Vec<f32>>,
    beta: f32,
    c0: Option<Vec<f32>>,
}

impl Case {
    fn new(rng: &mut Rng, (m, k, n): (usize, usize, usize), (ta, tb): (Trans, Trans)) -> Case {
        Case {
            m,
            k,
            n,
            ta,
            tb,
            a: common::uniform(rng, m * k, -1.0, 1.0),
            b: common::uniform(rng, k * n, -1.0, 1.0),
            bias: None,
            beta: 0.0,
            c0: None,
        }
    }

    fn with_bias(mut self, rng: &mut Rng) -> Case {
        self.bias = Some(common::uniform(rng, self.n, -1.0, 1.0));
        self
    }

    fn accumulating(mut self, rng: &mut Rng, beta: f32) -> Case {
        self.beta = beta;
        self.c0 = Some(common::uniform(rng, self.m * self.n, -1.0, 1.0));
        self
    }

    fn a_shape(&self) -> [usize; 2] {
        if self.ta == Trans::Yes {
            [self.k, self.m]
        } else {
            [self.m, self.k]
        }
    }

    fn b_shape(&self) -> [usize; 2] {
        if self.tb == Trans::Yes {
            [self.n, self.k]
        } else {
            [self.k, self.n]
        }
    }

    /// beta * C0 + bias + op(A) op(B) in f64.
    fn expected(&self) -> Vec<f32> {
        let f = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
        let mut c = match &self.c0 {
            Some(c0) => c0
                .iter()
                .map(|&x| f64::from(self.beta) * f64::from(x))
                .collect(),
            None => vec![0.0; self.m * self.n],
        };
        if let Some(bias) = &self.bias {
            for row in c.chunks_exact_mut(self.n) {
                for (y, &b) in row.iter_mut().zip(bias) {
                    *y += f64::from(b);
                }
            }
        }
        let dims = MatDims::new(self.m, self.k, self.n);
        reference::matmul_acc(&mut c, &f(&self.a), self.ta, &f(&self.b), self.tb, dims);
        c.iter().map(|&x| x as f32).collect()
    }

    fn label(&self, v: Option<Variant>) -> String {
        format!(
            "{} {}x{}x{} ta={:?} tb={:?} bias={} beta={}",
            v.map_or("auto", Variant::name),
            self.m,
            self.k,
            self.n,
            self.ta,
            self.tb,
            self.bias.is_some(),
            self.beta
        )
    }
}

/// Record every case into one submission (C poisoned with NaN unless it is accumulated into),
/// then compare each result with the reference.
fn check(gpu: &Gpu, cases: &[Case], variant: Option<Variant>) {
    let mut r = gpu.recorder("matmul test");
    let mut outputs: Vec<Tensor> = Vec::new();
    let mut keep = Vec::new();
    for case in cases {
        let a = gpu.upload(&case.a, &case.a_shape()).unwrap();
        let b = gpu.upload(&case.b, &case.b_shape()).unwrap();
        let bias = case
            .bias
            .as_ref()
            .map(|v| gpu.upload(v, &[case.n]).unwrap());
        let c = match &case.c0 {
            Some(c0) => gpu.upload(c0, &[case.m, case.n]).unwrap(),
            None => {
                let c = gpu.empty(&[case.m, case.n], DType::F32).unwrap();
                elementwise::fill(&mut r, &c, f32::NAN).unwrap();
                c
            }
        };
        let spec = MatmulSpec {
            ta: case.ta,
            tb: case.tb,
            bias: bias.as_ref(),
            beta: case.beta,
            variant,
        };
        matmul::matmul(&mut r, &a, &b, &c, spec).unwrap();
        outputs.push(c);
        keep.push((a, b, bias));
    }
    r.submit().unwrap();
    for (case, c) in cases.iter().zip(&outputs) {
        let got = gpu.read::<f32>(c).unwrap();
        common::assert_close(&got, &case.expected(), REL, ABS, &case.label(variant));
    }
}

fn awkward_cases(seed: u64) -> Vec<Case> {
    let mut rng = Rng::new(seed);
    let mut cases = Vec::new();
    for &t in &TRANSPOSES {
        for &size in &AWKWARD {
            cases.push(Case::new(&mut rng, size, t));
        }
    }
    cases
}

fn bias_and_accumulate_cases(seed: u64) -> Vec<Case> {
    let mut rng = Rng::new(seed);
    let mut cases = Vec::new();
    for (i, &t) in TRANSPOSES.iter().enumerate() {
        let size = [(65, 33, 70), (7, 130, 1), (37, 9, 64), (96, 64, 32)][i];
        cases.push(Case::new(&mut rng, size, t).with_bias(&mut rng));
        cases.push(Case::new(&mut rng, size, t).accumulating(&mut rng, 1.0));
        cases.push(
            Case::new(&mut rng, size, t)
                .with_bias(&mut rng)
                .accumulating(&mut rng, -0.5),
        );
    }
    cases
}

fn check_variant(gpu: &Gpu, variant: Variant, seed: u64) {
    assert!(
        variant.available(gpu),
        "{} unavailable on {}",
        variant.name(),
        gpu.adapter().name
    );
    check(gpu, &awkward_cases(seed), Some(variant));
    check(gpu, &bias_and_accumulate_cases(seed + 1), Some(variant));
}

#[test]
fn subgroup_kernel_matches_the_reference() {
    check_variant(&common::gpu(), Variant::Subgroup, 10);
}

#[test]
fn subgroup_kernel_with_scalar_loads_matches_the_reference() {
    check_variant(&common::gpu(), Variant::SubgroupScalar, 15);
}

#[test]
fn vec4_shapes_take_the_vec4_path_and_match_the_reference() {
    let gpu = common::gpu();
    let mut rng = Rng::new(16);
    let mut cases = Vec::new();
    for (m, k, n, ta, tb) in VEC4 {
        assert!(
            matmul::vec4_loads(m, k, n, ta, tb),
            "{m}x{k}x{n} {ta:?} {tb:?}"
        );
        cases.push(Case::new(&mut rng, (m, k, n), (ta, tb)).with_bias(&mut rng));
        cases.push(Case::new(&mut rng, (m, k, n), (ta, tb)).accumulating(&mut rng, 0.5));
    }
    // The awkward shapes keep the scalar path, but for one whose stored rows (A [33, 64],
    // B [31, 64]) are both multiples of 4; k = 0 binds too little for a vec4.
    for &(m, k, n) in &AWKWARD {
        for &(ta, tb) in &TRANSPOSES {
            let want = (m, k, n, ta, tb) == (33, 64, 31, Trans::No, Trans::Yes);
            assert_eq!(
                matmul::vec4_loads(m, k, n, ta, tb),
                want,
                "{m}x{k}x{n} {ta:?} {tb:?}"
            );
        }
    }
    for v in [Variant::Subgroup, Variant::SubgroupScalar] {
        check(&gpu, &cases, Some(v));
    }
}

#[test]
fn register_kernel_matches_the_reference() {
    check_variant(&common::gpu(), Variant::Register, 20);
}

#[test]
fn tiled_kernel_matches_the_reference() {
    check_variant(&common::gpu(), Variant::Tiled, 30);
}

#[test]
fn lavapipe_gets_the_subgroup_kernel_and_a_plain_device_a_portable_one() {
    let gpu = common::gpu();
    if gpu.adapter().name.contains("llvmpipe") {
        // Mesa 25 lavapipe is this suite's adapter: its subgroups of 8 must be detected.
        assert_eq!(Variant::best(&gpu), Variant::Subgroup, "{:?}", gpu.caps());
    }
    let plain = common::gpu_plain();
    assert!(!Variant::Subgroup.available(&plain));
    assert_ne!(Variant::best(&plain), Variant::Subgroup);
    // The automatic choice on the plain device computes the same products.
    check(&plain, &awkward_cases(40), None);
    check(&plain, &bias_and_accumulate_cases(41), None);
}

#[test]
fn forcing_an_unavailable_kernel_is_an_error() {
    let gpu = common::gpu_plain();
    let a = gpu.upload(&[1.0f32; 4], &[2, 2]).unwrap();
    let c = gpu.empty(&[2, 2], DType::F32).unwrap();
    let mut r = gpu.recorder("forced");
    let spec = MatmulSpec {
        variant: Some(Variant::Subgroup),
        ..MatmulSpec::default()
    };
    assert!(matmul::matmul(&mut r, &a, &a, &c, spec).is_err());
}

#[test]
fn mismatched_shapes_are_errors() {
    let gpu = common::gpu();
    let a = gpu.upload(&[1.0f32; 6], &[2, 3]).unwrap();
    let b = gpu.upload(&[1.0f32; 6], &[2, 3]).unwrap();
    let c = gpu.empty(&[2, 3], DType::F32).unwrap();
    let bias = gpu.upload(&[1.0f32; 2], &[2]).unwrap();
    let mut r = gpu.recorder("shapes");
    // [2,3] x [2,3] does not contract.
    assert!(matmul::matmul(&mut r, &a, &b, &c, MatmulSpec::default()).is_err());
    // A [2,3] times B^T [3,2] is 2x2, so a 2x3 C is wrong.
    let spec = MatmulSpec {
        tb: Trans::Yes,
        ..MatmulSpec::default()
    };
    assert!(matmul::matmul(&mut r, &a, &b, &c, spec).is_err());
    // Bias of the wrong length.
    let c2 = gpu.empty(&[2, 2], DType::F32).unwrap();
    let spec = MatmulSpec {
        tb: Trans::Yes,
        bias: Some(&c),
        ..MatmulSpec::default()
    };
    assert!(matmul::matmul(&mut r, &a, &b, &c2, spec).is_err());
    let spec = MatmulSpec {
        tb: Trans::Yes,
        bias: Some(&bias),
        ..MatmulSpec::default()
    };
    assert!(matmul::matmul(&mut r, &a, &b, &c2, spec).is_ok());
}

#[test]
fn ten_thousand_rows_in_every_variant() {
    let gpu = common::gpu();
    let mut rng = Rng::new(50);
    // Token-major operands as the attention head has them, forward and both backward shapes.
    let cases = [
        Case::new(&mut rng, (10_000, 36, 20), (Trans::No, Trans::Yes)).with_bias(&mut rng),
        Case::new(&mut rng, (10_000, 20, 36), (Trans::No, Trans::No)),
        Case::new(&mut rng, (20, 10_000, 36), (Trans::Yes, Trans::No)),
    ];
    for v in Variant::ALL.into_iter().filter(|v| v.available(&gpu)) {
        check(&gpu, &cases, Some(v));
    }
}

fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

#[test]
fn linear_forward_and_backward_match_the_reference() {
    let gpu = common::gpu();
    let mut rng = Rng::new(60);
    for &(n, c_in, c_out) in &[(300usize, 65usize, 33usize), (7, 1, 5), (1, 32, 64)] {
        let x = common::uniform(&mut rng, n * c_in, -1.0, 1.0);
        let w = common::uniform(&mut rng, c_out * c_in, -1.0, 1.0);
        let b = common::uniform(&mut rng, c_out, -1.0, 1.0);
        let dy = common::uniform(&mut rng, n * c_out, -1.0, 1.0);
        let want_y =
            reference::linear_fwd(&to_f64(&x), n, &to_f64(&w), Some(&to_f64(&b)), c_in, c_out);
        let want = reference::linear_bwd(&to_f64(&x), n, &to_f64(&w), c_in, c_out, &to_f64(&dy));

        let (xt, wt) = (
            gpu.upload(&x, &[n, c_in]).unwrap(),
            gpu.upload(&w, &[c_out, c_in]).unwrap(),
        );
        let (bt, dyt) = (
            gpu.upload(&b, &[c_out]).unwrap(),
            gpu.upload(&dy, &[n, c_out]).unwrap(),
        );
        let y = gpu.empty(&[n, c_out], DType::F32).unwrap();
        let dx = gpu.empty(&[n, c_in], DType::F32).unwrap();
        let dw = gpu.empty(&[c_out, c_in], DType::F32).unwrap();
        let db = gpu.empty(&[c_out], DType::F32).unwrap();
        let mut r = gpu.recorder("linear");
        for t in [&y, &dx, &dw, &db] {
            elementwise::fill(&mut r, t, f32::NAN).unwrap();
        }
        matmul::linear_forward(&mut r, &xt, &wt, Some(&bt), &y).unwrap();
        let grads = LinearGradients {
            dx: Some(&dx),
            dw: &dw,
            db: Some(&db),
            accumulate: false,
        };
        matmul::linear_backward(&mut r, &xt, &wt, &dyt, &grads).unwrap();
        // A second backward with accumulate doubles every gradient.
        matmul::linear_backward(
            &mut r,
            &xt,
            &wt,
            &dyt,
            &LinearGradients {
                accumulate: true,
                ..grads
            },
        )
        .unwrap();
        r.submit().unwrap();

        let what = format!("linear {n}x{c_in}->{c_out}");
        let twice = |v: &[f64]| to_f32(&v.iter().map(|x| 2.0 * x).collect::<Vec<_>>());
        common::assert_close(
            &gpu.read::<f32>(&y).unwrap(),
            &to_f32(&want_y),
            REL,
            ABS,
            &format!("{what} y"),
        );
        common::assert_close(
            &gpu.read::<f32>(&dx).unwrap(),
            &twice(&want.dx),
            REL,
            ABS,
            &format!("{what} dx"),
        );
        common::assert_close(
            &gpu.read::<f32>(&dw).unwrap(),
            &twice(&want.dw),
            REL,
            ABS,
            &format!("{what} dw"),
        );
        common::assert_close(
            &gpu.read::<f32>(&db).unwrap(),
            &twice(&want.db),
            REL,
            ABS,
            &format!("{what} db"),
        );
    }
}

#[test]
fn column_sums_are_exact_block_sums_at_any_row_count() {
    let gpu = common::gpu();
    let mut rng = Rng::new(70);
    // 0 rows, one block, exactly one block, two passes with a ragged last block.
    for &(rows, cols) in &[
        (0usize, 3usize),
        (1, 1),
        (7, 65),
        (256, 5),
        (1000, 33),
        (10_000, 2),
    ] {
        let x = common::uniform(&mut rng, rows * cols, -1.0, 1.0);
        let prior = common::uniform(&mut rng, cols, -1.0, 1.0);
        let xt = gpu.upload(&x, &[rows, cols]).unwrap();
        let fresh = gpu.empty(&[cols], DType::F32).unwrap();
        let acc = gpu.upload(&prior, &[cols]).unwrap();
        let mut r = gpu.recorder("sums");
        elementwise::fill(&mut r, &fresh, f32::NAN).unwrap();
        matmul::column_sums(&mut r, &xt, &fresh, 0.0).unwrap();
        matmul::column_sums(&mut r, &xt, &acc, 2.0).unwrap();
        r.submit().unwrap();
        let sums: Vec<f64> = (0..cols)
            .map(|j| (0..rows).map(|i| f64::from(x[i * cols + j])).sum())
            .collect();
        let with_prior: Vec<f64> = sums
            .iter()
            .zip(&prior)
            .map(|(s, &p)| s + 2.0 * f64::from(p))
            .collect();
        let what = format!("column sums {rows}x{cols}");
        common::assert_close(
            &gpu.read::<f32>(&fresh).unwrap(),
            &to_f32(&sums),
            REL,
            ABS,
            &what,
        );
        common::assert_close(
            &gpu.read::<f32>(&acc).unwrap(),
            &to_f32(&with_prior),
            REL,
            ABS,
            &what,
        );
    }
}
