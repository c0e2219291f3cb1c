//! Batch norm and layer norm on the GPU against the f64 reference of `cpu::norm`: training and
//! inference forward (with the running update), the training backward of batch norm and the
//! backward of layer norm, accumulation into the parameter gradients, awkward sizes (1, 7, 65,
//! 1000 rows; 1, 3, 33 channels; layer norm up to 1024 wide) and bit-for-bit reproducibility.
//! Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::norm::{self as reference, NormStats, BN_MOMENTUM};
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::norm::{self, BatchNorm, NormGradients};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const REL: f32 = 1e-4;
const ABS: f32 = 1e-4;
const ROWS: [usize; 4] = [1, 7, 65, 1000];
const CHANNELS: [usize; 3] = [1, 3, 33];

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

/// Features with an offset per channel, so a one-pass variance would lose digits.
fn features(rng: &mut Rng, n: usize, c: usize) -> Vec<f32> {
    let offsets = common::uniform(rng, c, -3.0, 3.0);
    (0..n * c)
        .map(|i| offsets[i % c] + 2.0 * rng.f32() - 1.0)
        .collect()
}

/// One batch-norm layer on the host and on the device.
struct Layer {
    host: [Vec<f32>; 4],
    dev: [Tensor; 4],
}

impl Layer {
    fn new(gpu: &Gpu, rng: &mut Rng, c: usize) -> Layer {
        let host = [
            common::uniform(rng, c, 0.5, 1.5),
            common::uniform(rng, c, -0.5, 0.5),
            common::uniform(rng, c, -1.0, 1.0),
            common::uniform(rng, c, 0.5, 2.0),
        ];
        let dev = host.clone().map(|v| gpu.upload(&v, &[c]).unwrap());
        Layer { host, dev }
    }

    fn bn(&self) -> BatchNorm<'_> {
        BatchNorm {
            weight: &self.dev[0],
            bias: &self.dev[1],
            running_mean: &self.dev[2],
            running_var: &self.dev[3],
        }
    }

    fn host(&self, k: usize) -> Vec<f64> {
        f64s(&self.host[k])
    }
}

fn check_stats(gpu: &Gpu, stats: &Tensor, want: &NormStats, what: &str) {
    let got: Vec<f32> = gpu.read(stats).unwrap();
    let half = got.len() / 2;
    common::assert_close(
        &got[..half],
        &f32s(&want.mean),
        REL,
        ABS,
        &format!("{what} mean"),
    );
    let inv = f32s(&want.inv_std);
    common::assert_close(&got[half..], &inv, REL, ABS, &format!("{what} inv_std"));
}

#[test]
fn batch_norm_training_forward_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(41);
    for &n in &ROWS {
        for &c in &CHANNELS {
            let what = format!("bn train {n}x{c}");
            let layer = Layer::new(&gpu, &mut rng, c);
            let xh = features(&mut rng, n, c);
            let x = gpu.upload(&xh, &[n, c]).unwrap();
            let y = poisoned(&gpu, &[n, c]);
            let mut r = gpu.recorder("bn train");
            let stats = norm::batch_norm_train_forward(&mut r, &layer.bn(), &x, &y).unwrap();
            r.submit().unwrap();

            let (w, b) = (layer.host(0), layer.host(1));
            let (want, st) = reference::batch_norm_train_fwd(&f64s(&xh), n, c, &w, &b);
            let got: Vec<f32> = gpu.read(&y).unwrap();
            common::assert_close(&got, &f32s(&want), REL, ABS, &what);
            check_stats(&gpu, &stats, &st, &what);

            let (mut rm, mut rv) = (layer.host(2), layer.host(3));
            reference::batch_norm_running_update(&mut rm, &mut rv, &st, n, BN_MOMENTUM);
            let got_rm: Vec<f32> = gpu.read(&layer.dev[2]).unwrap();
            let got_rv: Vec<f32> = gpu.read(&layer.dev[3]).unwrap();
            common::assert_close(
                &got_rm,
                &f32s(&rm),
                REL,
                1e-6,
                &format!("{what} running mean"),
            );
            common::assert_close(
                &got_rv,
                &f32s(&rv),
                REL,
                1e-6,
                &format!("{what} running var"),
            );
        }
    }
}

#[test]
fn batch_norm_eval_forward_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(42);
    for &n in &ROWS {
        for &c in &CHANNELS {
            let layer = Layer::new(&gpu, &mut rng, c);
            let xh = features(&mut rng, n, c);
            let x = gpu.upload(&xh, &[n, c]).unwrap();
            let y = poisoned(&gpu, &[n, c]);
            let mut r = gpu.recorder("bn eval");
            norm::batch_norm_eval_forward(&mut r, &layer.bn(), &x, &y).unwrap();
            r.submit().unwrap();
            let want = reference::batch_norm_eval_fwd(
                &f64s(&xh),
                c,
                &layer.host(2),
                &layer.host(3),
                &layer.host(0),
                &layer.host(1),
            );
            let got: Vec<f32> = gpu.read(&y).unwrap();
            common::assert_close(&got, &f32s(&want), REL, ABS, &format!("bn eval {n}x{c}"));
            // Inference leaves the running statistics alone.
            assert_eq!(gpu.read::<f32>(&layer.dev[2]).unwrap(), layer.host[2]);
            assert_eq!(gpu.read::<f32>(&layer.dev[3]).unwrap(), layer.host[3]);
        }
    }
}

/// Gradients on the device, poisoned (or seeded with `prior` to test accumulation).
struct Grads {
    dx: Tensor,
    dw: Tensor,
    db: Tensor,
}

impl Grads {
    fn new(gpu: &Gpu, n: usize, c: usize, prior: Option<(&[f32], &[f32])>) -> Grads {
        let (dw, db) = match prior {
            Some((w, b)) => (gpu.upload(w, &[c]).unwrap(), gpu.upload(b, &[c]).unwrap()),
            None => (poisoned(gpu, &[c]), poisoned(gpu, &[c])),
        };
        Grads {
            dx: poisoned(gpu, &[n, c]),
            dw,
            db,
        }
    }

    fn view(&self, accumulate: bool) -> NormGradients<'_> {
        NormGradients {
            dx: Some(&self.dx),
            dweight: &self.dw,
            dbias: &self.db,
            accumulate,
        }
    }

    fn check(&self, gpu: &Gpu, want: &reference::NormGrads, prior: [&[f32]; 2], what: &str) {
        let got: Vec<f32> = gpu.read(&self.dx).unwrap();
        common::assert_close(&got, &f32s(&want.dx), REL, ABS, &format!("{what} dx"));
        for (t, w, p, name) in [
            (&self.dw, &want.dweight, prior[0], "dweight"),
            (&self.db, &want.dbias, prior[1], "dbias"),
        ] {
            let got: Vec<f32> = gpu.read(t).unwrap();
            let want: Vec<f32> = w.iter().zip(p).map(|(a, b)| *a as f32 + b).collect();
            common::assert_close(&got, &want, REL, ABS, &format!("{what} {name}"));
        }
    }
}

#[test]
fn batch_norm_backward_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(43);
    for &n in &ROWS {
        for &c in &CHANNELS {
            let layer = Layer::new(&gpu, &mut rng, c);
            let xh = features(&mut rng, n, c);
            let dyh = common::uniform(&mut rng, n * c, -1.0, 1.0);
            let x = gpu.upload(&xh, &[n, c]).unwrap();
            let dy = gpu.upload(&dyh, &[n, c]).unwrap();
            let (xd, dyd, w) = (f64s(&xh), f64s(&dyh), layer.host(0));
            let (_, st) = reference::batch_norm_train_fwd(&xd, n, c, &w, &layer.host(1));
            let want = reference::batch_norm_train_bwd(&xd, c, &st, &w, &dyd);
            // Overwriting, and adding to earlier gradients as the model's blocks do.
            let zeros = vec![0.0f32; c];
            let prior_w = common::uniform(&mut rng, c, -1.0, 1.0);
            let prior_b = common::uniform(&mut rng, c, -1.0, 1.0);
            for accumulate in [false, true] {
                let priors = accumulate.then_some((&prior_w[..], &prior_b[..]));
                let g = Grads::new(&gpu, n, c, priors);
                let y = gpu.empty(&[n, c], DType::F32).unwrap();
                let mut r = gpu.recorder("bn train backward");
                let stats = norm::batch_norm_train_forward(&mut r, &layer.bn(), &x, &y).unwrap();
                let view = g.view(accumulate);
                norm::batch_norm_train_backward(&mut r, &x, &dy, &layer.dev[0], &stats, &view)
                    .unwrap();
                r.submit().unwrap();
                let added: [&[f32]; 2] = if accumulate {
                    [&prior_w, &prior_b]
                } else {
                    [&zeros, &zeros]
                };
                g.check(
                    &gpu,
                    &want,
                    added,
                    &format!("bn train {n}x{c} ({accumulate})"),
                );
            }
        }
    }
}

#[test]
fn layer_norm_matches_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(44);
    for &(n, c) in &[
        (1, 1),
        (7, 3),
        (65, 33),
        (1000, 3),
        (7, 1024),
        (65, 1024),
        (1, 1024),
    ] {
        let what = format!("ln {n}x{c}");
        let xh = features(&mut rng, n, c);
        let dyh = common::uniform(&mut rng, n * c, -1.0, 1.0);
        let wh = common::uniform(&mut rng, c, 0.5, 1.5);
        let bh = common::uniform(&mut rng, c, -0.5, 0.5);
        let [x, dy] = [(&xh, n), (&dyh, n)].map(|(v, n)| gpu.upload(v, &[n, c]).unwrap());
        let [w, b] = [&wh, &bh].map(|v| gpu.upload(v, &[c]).unwrap());
        let y = poisoned(&gpu, &[n, c]);
        let g = Grads::new(&gpu, n, c, None);
        let mut r = gpu.recorder("layer norm");
        let stats = norm::layer_norm_forward(&mut r, &x, &w, &b, &y).unwrap();
        norm::layer_norm_backward(&mut r, &x, &dy, &w, &stats, &g.view(false)).unwrap();
        r.submit().unwrap();

        let (xd, wd) = (f64s(&xh), f64s(&wh));
        let (want, st) = reference::layer_norm_fwd(&xd, c, &wd, &f64s(&bh));
        let got: Vec<f32> = gpu.read(&y).unwrap();
        common::assert_close(&got, &f32s(&want), REL, ABS, &what);
        check_stats(&gpu, &stats, &st, &what);
        let want = reference::layer_norm_bwd(&xd, c, &st, &wd, &f64s(&dyh));
        let zeros = vec![0.0f32; c];
        g.check(&gpu, &want, [&zeros, &zeros], &what);
    }
}

#[test]
fn statistics_are_reproducible_bit_for_bit() {
    let gpu = common::gpu();
    let mut rng = Rng::new(45);
    let (n, c) = (3001, 33);
    let x = gpu.upload(&features(&mut rng, n, c), &[n, c]).unwrap();
    let dy = gpu
        .upload(&common::uniform(&mut rng, n * c, -1.0, 1.0), &[n, c])
        .unwrap();
    let run = || {
        let layer = Layer::new(&gpu, &mut Rng::new(7), c);
        let (y, g) = (
            gpu.empty(&[n, c], DType::F32).unwrap(),
            Grads::new(&gpu, n, c, None),
        );
        let mut r = gpu.recorder("bn twice");
        let stats = norm::batch_norm_train_forward(&mut r, &layer.bn(), &x, &y).unwrap();
        norm::batch_norm_train_backward(&mut r, &x, &dy, &layer.dev[0], &stats, &g.view(false))
            .unwrap();
        r.submit().unwrap();
        [&y, &g.dx, &g.dw, &g.db, &layer.dev[3]].map(|t| gpu.read::<f32>(t).unwrap())
    };
    let (a, b) = (run(), run());
    for (k, (u, v)) in a.iter().zip(&b).enumerate() {
        let same = u.iter().zip(v).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same, "output {k} differs between two identical runs");
    }
}

#[test]
fn shape_errors_are_reported() {
    let gpu = common::gpu();
    let x = gpu.zeros(&[5, 4], DType::F32).unwrap();
    let short = gpu.zeros(&[3], DType::F32).unwrap();
    let y = gpu.zeros(&[5, 4], DType::F32).unwrap();
    let mut r = gpu.recorder("bad layer norm");
    let err = norm::layer_norm_forward(&mut r, &x, &short, &short, &y).unwrap_err();
    assert!(err.to_string().contains("layer norm weight"), "{err}");
}
