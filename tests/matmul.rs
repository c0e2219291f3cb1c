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

/// The subgroup sizes the subgroup kernel is written for.
const MATMUL_LANES: &[u32] = &[4, 8];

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
    if !common::subgroup_kernel(gpu, variant.available(gpu), MATMUL_LANES, variant.name()) {
        return;
    }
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
        if common::subgroup_kernel(&gpu, v.available(&gpu), MATMUL_LANES, v.name()) {
            check(&gpu, &cases, Some(v));
        }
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
    match common::lavapipe_lanes(&gpu) {
        // Mesa 25 lavapipe is this suite's adapter: its subgroups of 8 (4 at 128 bits) must be
        // detected.
        Some(l) if MATMUL_LANES.contains(&l) => {
            assert_eq!(Variant::best(&gpu), Variant::Subgroup, "{:?}", gpu.caps())
        }
        // At 512 bits (subgroups of 16) it takes the register tiles.
        Some(_) => assert_eq!(Variant::best(&gpu), Variant::Register, "{:?}", gpu.caps()),
        None => {}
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
    // 0 rows, one pass (up to 1024 rows), just past it (two passes, ragged last block), and
    // many blocks.
    for &(rows, cols) in &[
        (0usize, 3usize),
        (1, 1),
        (7, 65),
        (256, 5),
        (1000, 33),
        (1025, 3),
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

/// One operand of a batched product: stored `rows x cols` at `offset`, rows `stride` apart,
/// product `p` another `p * batch_stride` on.
#[derive(Clone, Copy, Debug)]
struct Layout {
    rows: usize,
    cols: usize,
    stride: usize,
    offset: usize,
    batch_stride: usize,
}

impl Layout {
    /// The `batch` matrices side by side (as attention heads in a packed projection): each
    /// row holds every product's columns, then `pad` unused ones.
    fn interleaved(rows: usize, cols: usize, batch: usize, pad: usize, offset: usize) -> Layout {
        Layout {
            rows,
            cols,
            stride: batch * cols + pad,
            offset,
            batch_stride: cols,
        }
    }

    /// The matrices one after the other, rows `cols + pad` apart, `gap` elements between them.
    fn stacked(rows: usize, cols: usize, pad: usize, gap: usize, offset: usize) -> Layout {
        let stride = cols + pad;
        Layout {
            rows,
            cols,
            stride,
            offset,
            batch_stride: rows * stride + gap,
        }
    }

    /// Elements a tensor needs for `batch` products, and a few spare ones after them up to a
    /// whole number of vec4s (the vec4 kernel binds whole vec4s only).
    fn extent(&self, batch: usize) -> usize {
        let end = self.offset
            + (batch - 1) * self.batch_stride
            + (self.rows - 1) * self.stride
            + self.cols;
        (end + 3).next_multiple_of(4)
    }

    fn at(&self, p: usize, i: usize, j: usize) -> usize {
        self.offset + p * self.batch_stride + i * self.stride + j
    }

    fn gather(&self, data: &[f32], p: usize) -> Vec<f64> {
        (0..self.rows)
            .flat_map(|i| (0..self.cols).map(move |j| (i, j)))
            .map(|(i, j)| f64::from(data[self.at(p, i, j)]))
            .collect()
    }

    fn view<'a>(&self, t: &'a Tensor) -> matmul::View<'a> {
        matmul::View::strided(t, self.rows, self.cols, self.stride, self.offset)
            .batched(self.batch_stride)
    }
}

/// How the products of a batch lie in their tensors.
#[derive(Clone, Copy, Debug)]
enum Arrange {
    /// Side by side in each row, as attention heads in the packed projection.
    SideBySide,
    /// One after the other.
    Stacked,
    /// One after the other, rows padded to a multiple of 4 floats.
    Padded,
}

/// A batch of products on strided views, with its host data.
struct BatchCase {
    batch: usize,
    ta: Trans,
    tb: Trans,
    layouts: [Layout; 3],
    data: [Vec<f32>; 3],
    bias: Option<Vec<f32>>,
    beta: f32,
}

impl BatchCase {
    /// `(m, k, n)` products laid out as `arrange` says, with `pad` spare columns per row
    /// (side by side, stacked) and every operand starting `offset` elements in.
    fn new(
        rng: &mut Rng,
        (batch, m, k, n): (usize, usize, usize, usize),
        (ta, tb): (Trans, Trans),
        (arrange, pad, offset): (Arrange, usize, usize),
    ) -> BatchCase {
        let a = if ta == Trans::Yes { (k, m) } else { (m, k) };
        let b = if tb == Trans::Yes { (n, k) } else { (k, n) };
        let lay = |(rows, cols): (usize, usize)| match arrange {
            Arrange::SideBySide => Layout::interleaved(rows, cols, batch, pad, offset),
            Arrange::Stacked => Layout::stacked(rows, cols, pad, 2 * pad + 1, offset),
            // Rows padded to whole vec4s, products a vec4 apart: ragged sizes, vec4 strides.
            Arrange::Padded => {
                let stride = cols.next_multiple_of(4);
                Layout::stacked(rows, cols, stride - cols, 4, offset)
            }
        };
        let layouts = [lay(a), lay(b), lay((m, n))];
        let data = layouts.map(|l| common::uniform(rng, l.extent(batch), -1.0, 1.0));
        BatchCase {
            batch,
            ta,
            tb,
            layouts,
            data,
            bias: None,
            beta: 0.0,
        }
    }

    /// Every element of C after the products: beta C + bias + op(A_p) op(B_p) inside the
    /// views, C's old value elsewhere.
    fn expected(&self) -> Vec<f32> {
        let [la, lb, lc] = self.layouts;
        let mut out = self.data[2].clone();
        let dims = MatDims::new(
            lc.rows,
            if self.ta == Trans::Yes {
                la.rows
            } else {
                la.cols
            },
            lc.cols,
        );
        for p in 0..self.batch {
            let mut c: Vec<f64> = lc
                .gather(&self.data[2], p)
                .iter()
                .map(|&x| f64::from(self.beta) * x)
                .collect();
            if let Some(bias) = &self.bias {
                for row in c.chunks_exact_mut(lc.cols) {
                    for (y, &b) in row.iter_mut().zip(bias) {
                        *y += f64::from(b);
                    }
                }
            }
            let (a, b) = (la.gather(&self.data[0], p), lb.gather(&self.data[1], p));
            reference::matmul_acc(&mut c, &a, self.ta, &b, self.tb, dims);
            for i in 0..lc.rows {
                for j in 0..lc.cols {
                    out[lc.at(p, i, j)] = c[i * lc.cols + j] as f32;
                }
            }
        }
        out
    }

    fn label(&self, v: Option<Variant>) -> String {
        format!(
            "{} batch {} ta={:?} tb={:?} bias={} beta={} {:?}",
            v.map_or("auto", Variant::name),
            self.batch,
            self.ta,
            self.tb,
            self.bias.is_some(),
            self.beta,
            self.layouts
        )
    }
}

/// Record every batched case into one submission, then compare all of C (the elements outside
/// the views must keep their values: they are random, so an element written by mistake, or
/// one left unwritten inside a view, fails).
fn check_batched(gpu: &Gpu, cases: &[BatchCase], variant: Option<Variant>) {
    let mut r = gpu.recorder("batched matmul test");
    let mut outputs = Vec::new();
    for case in cases {
        let [a, b, c] = [0, 1, 2].map(|i| {
            let d = &case.data[i];
            gpu.upload(d, &[d.len()]).unwrap()
        });
        let bias = case
            .bias
            .as_ref()
            .map(|v| gpu.upload(v, &[v.len()]).unwrap());
        let spec = MatmulSpec {
            ta: case.ta,
            tb: case.tb,
            bias: bias.as_ref(),
            beta: case.beta,
            variant,
        };
        let [la, lb, lc] = case.layouts;
        matmul::matmul_batched(
            &mut r,
            la.view(&a),
            lb.view(&b),
            lc.view(&c),
            case.batch,
            spec,
        )
        .unwrap();
        outputs.push((c, a, b, bias));
    }
    r.submit().unwrap();
    for (case, (c, ..)) in cases.iter().zip(&outputs) {
        let got = gpu.read::<f32>(c).unwrap();
        common::assert_close(&got, &case.expected(), REL, ABS, &case.label(variant));
    }
}

fn batched_cases(seed: u64) -> Vec<BatchCase> {
    let mut rng = Rng::new(seed);
    let mut cases = Vec::new();
    for (i, &t) in TRANSPOSES.iter().enumerate() {
        // Attention-like heads side by side (vec4-aligned strides and offsets), stacked score
        // blocks, and ragged sizes, strides and offsets that force scalar loads.
        let sizes = [
            (4, 20, 8, 20),
            (3, 33, 12, 40),
            (2, 7, 5, 3),
            (1, 65, 36, 9),
        ];
        for (j, &size) in sizes.iter().enumerate() {
            let layout = [
                (Arrange::SideBySide, 0, 0),
                (Arrange::Stacked, 4, 8),
                (Arrange::SideBySide, 3, 5),
                (Arrange::Stacked, 1, 3),
            ][(i + j) % 4];
            let mut case = BatchCase::new(&mut rng, size, t, layout);
            if j == 1 {
                case.bias = Some(common::uniform(&mut rng, size.3, -1.0, 1.0));
            }
            if j == 2 {
                case.beta = -0.5;
            }
            cases.push(case);
        }
        // Ragged sizes in rows padded to whole vec4s: the vec4 kernel reads the padding past
        // k, m or n and writes C's back unchanged.
        for (j, size) in [(2, 7, 5, 3), (3, 33, 13, 41)].into_iter().enumerate() {
            let mut case = BatchCase::new(&mut rng, size, t, (Arrange::Padded, 0, 4));
            case.beta = [0.0, 0.5][j];
            cases.push(case);
        }
    }
    cases
}

#[test]
fn batched_products_on_strided_views_match_the_reference_in_every_variant() {
    let gpu = common::gpu();
    for (i, v) in Variant::ALL.into_iter().enumerate() {
        if v.available(&gpu) {
            check_batched(&gpu, &batched_cases(80 + i as u64), Some(v));
        }
    }
    let plain = common::gpu_plain();
    check_batched(&plain, &batched_cases(85), None);
}

#[test]
fn aligned_views_take_the_vec4_kernels() {
    let gpu = aegis::Gpu::with_options(&aegis::GpuOptions {
        profile: true,
        ..Default::default()
    })
    .expect("the test suite needs a Vulkan adapter");
    if !common::subgroup_kernel(
        &gpu,
        Variant::Subgroup.available(&gpu),
        MATMUL_LANES,
        "vec4 views",
    ) {
        return;
    }
    let mut rng = Rng::new(90);
    // 4 heads of 8 columns side by side, offsets and strides multiples of 4: vec4 loads and
    // stores. Heads of C 18 columns wide (their batch stride is not): vec4 loads, scalar
    // stores. The first heads 5 elements in: scalar loads. Ragged sizes in padded rows: vec4.
    let side = Arrange::SideBySide;
    let runs = [
        ((4, 20, 8, 20), (side, 0), "matmul_subgroup_vec4_store"),
        ((4, 20, 8, 18), (side, 0), "matmul_subgroup_vec4"),
        ((4, 20, 8, 20), (side, 5), "matmul_subgroup"),
        (
            (2, 7, 5, 3),
            (Arrange::Padded, 4),
            "matmul_subgroup_vec4_store",
        ),
    ];
    for (size, (arrange, offset), entry) in runs {
        let layout = (arrange, 0, offset);
        let case = BatchCase::new(&mut rng, size, (Trans::No, Trans::Yes), layout);
        gpu.profile_reset();
        check_batched(&gpu, std::slice::from_ref(&case), Some(Variant::Subgroup));
        let ran: Vec<_> = gpu.profile().iter().map(|p| p.0).collect();
        assert_eq!(ran, [entry], "{size:?} at offset {offset}");
    }
}

#[test]
fn views_outside_their_tensor_are_errors() {
    let gpu = common::gpu();
    let t = gpu.zeros(&[64], DType::F32).unwrap();
    let mut r = gpu.recorder("views");
    let view = |rows, cols, stride, offset| matmul::View::strided(&t, rows, cols, stride, offset);
    let mut fits = |a, b, c, batch| {
        matmul::matmul_batched(&mut r, a, b, c, batch, MatmulSpec::default()).is_ok()
    };
    // 4 x 4 from 48 ends at 48 + 3 * 4 + 4 = 64: fits; one more element does not.
    assert!(fits(
        view(4, 4, 4, 48),
        view(4, 4, 4, 0),
        view(4, 4, 4, 16),
        1
    ));
    assert!(!fits(
        view(4, 4, 4, 49),
        view(4, 4, 4, 0),
        view(4, 4, 4, 16),
        1
    ));
    // Two products 36 apart: the second A would end at 16 + 36 + 16 = 68.
    let a = view(4, 4, 4, 16).batched(36);
    assert!(!fits(a, view(4, 4, 4, 0), view(4, 4, 4, 0), 2));
    // Rows wider than their stride overlap; mismatched shapes do not contract.
    assert!(!fits(
        view(4, 4, 3, 0),
        view(4, 4, 4, 0),
        view(4, 4, 4, 16),
        1
    ));
    assert!(!fits(
        view(4, 3, 4, 0),
        view(4, 4, 4, 0),
        view(4, 4, 4, 16),
        1
    ));
}
