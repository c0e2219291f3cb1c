//! The attention-guided embedding head on the GPU (`model::head`) against a composition of the
//! f64 CPU references (`cpu::attention` blocks, `cpu::netvlad`, `cpu::linear`): the descriptor
//! and every weight gradient, for the `tiny` preset on random taps of awkward token counts,
//! with attention (dropout off and on, the masks rebuilt on the host from the same seeds) and
//! without; then determinism (bit-identical reruns), accumulation of the backward, the effect
//! of the dropout seed, and a batch of clouds against each cloud alone.

mod common;

use aegis::cpu::activation::{leaky_relu_bwd, leaky_relu_fwd};
use aegis::cpu::attention::{self as reference, BlockMasks, FeedForward, HEADS};
use aegis::cpu::linear::{linear_bwd, linear_fwd};
use aegis::cpu::netvlad::{netvlad_bwd, netvlad_fwd, NetVladWeights};
use aegis::model::head::{dropout_seeds, Head, HeadForward, Mode, BLOCK_PREFIXES};
use aegis::model::{head_keys, init_weights, DeviceParams, ModelConfig, Preset, Weights};
use aegis::ops::activation::{dropout_scale, Dropout};
use aegis::ops::attention::AttnDropout;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};
use std::collections::BTreeMap;

const REL: f32 = 2e-3;
const ABS: f32 = 2e-4;
/// Token counts of F2, F4, F5: none a multiple of a workgroup or tile size.
const ROWS: [usize; 3] = [37, 13, 5];

/// Initialised weights with every bias and norm parameter perturbed, so no term is trivially 0.
fn weights(cfg: &ModelConfig, seed: u64) -> Weights {
    let keys = head_keys(cfg);
    let mut w = init_weights(&keys, seed);
    let mut rng = Rng::new(seed ^ 0x5eed);
    for k in &keys {
        let p = w.get_mut(&k.name).expect("initialised");
        if k.shape.len() == 1 {
            p.data
                .iter_mut()
                .for_each(|v| *v += 0.2 * (2.0 * rng.f32() - 1.0));
        }
    }
    w
}

fn taps(cfg: &ModelConfig, seed: u64) -> [Vec<f64>; 3] {
    let mut rng = Rng::new(seed);
    let widths = cfg.tap_widths();
    std::array::from_fn(|i| {
        (0..ROWS[i] * widths[i])
            .map(|_| f64::from((2.0 * rng.f32() - 1.0).max(0.0)))
            .collect()
    })
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Reference block weights named `prefix.*` out of `w`.
fn cpu_block(w: &Weights, prefix: &str, dims: [usize; 3]) -> reference::EncoderBlockWeights {
    let mut b = reference::EncoderBlockWeights::zeros(dims[0], dims[1], dims[2], HEADS);
    for (name, t) in b.tensors_mut() {
        *t = f64s(&w.require(&format!("{prefix}.{name}")).unwrap().data);
    }
    b
}

fn cpu_netvlad(w: &Weights, cfg: &ModelConfig) -> NetVladWeights {
    let mut v = NetVladWeights::zeros(cfg.head_width, cfg.clusters, cfg.descriptor_dim);
    for (name, t) in v.tensors_mut() {
        *t = f64s(&w.require(&format!("vlad_layer.{name}")).unwrap().data);
    }
    v
}

/// The reference's outputs: the descriptor and every gradient by full key name.
struct Expected {
    descriptor: Vec<f64>,
    grads: BTreeMap<String, Vec<f64>>,
}

/// Host dropout masks of one block, as the GPU draws them from [`dropout_seeds`].
struct Masks {
    attn: Vec<f64>,
    attn_out: Vec<f64>,
    hidden: Vec<f64>,
    ff_out: Vec<f64>,
}

impl Masks {
    fn new(seed: u32, block: usize, n: usize, dims: [usize; 3], p: f32) -> Masks {
        let s = dropout_seeds(seed, block);
        let elementwise = |seed: u32, len: usize| -> Vec<f64> {
            (0..len as u32)
                .map(|i| f64::from(dropout_scale(Dropout { seed, p }, i)))
                .collect()
        };
        Masks {
            attn: AttnDropout { p, seed: s.attn }.mask(HEADS, n),
            attn_out: elementwise(s.attn_out, n * dims[0]),
            hidden: elementwise(s.hidden, n * dims[1]),
            ff_out: elementwise(s.ff_out, n * dims[2]),
        }
    }

    fn view(&self) -> BlockMasks<'_> {
        BlockMasks {
            attn: Some(&self.attn),
            attn_out: Some(&self.attn_out),
            hidden: Some(&self.hidden),
            ff_out: Some(&self.ff_out),
        }
    }
}

fn block_dims(cfg: &ModelConfig) -> [[usize; 3]; 4] {
    let [f2, f4, f5] = cfg.tap_widths();
    let d = cfg.head_width;
    [[f2, d, d], [f4, d, d], [f5, d, d], [d, cfg.ff_width, d]]
}

fn record_block(
    grads: &mut BTreeMap<String, Vec<f64>>,
    prefix: &str,
    mut g: reference::EncoderBlockWeights,
) {
    for (name, t) in g.tensors_mut() {
        grads.insert(format!("{prefix}.{name}"), std::mem::take(t));
    }
}

fn record_netvlad(grads: &mut BTreeMap<String, Vec<f64>>, mut g: NetVladWeights) {
    for (name, t) in g.tensors_mut() {
        grads.insert(format!("vlad_layer.{name}"), std::mem::take(t));
    }
}

/// The attention head composed of the reference blocks; `dropout` is the forward seed.
fn cpu_attention(
    cfg: &ModelConfig,
    w: &Weights,
    x: &[Vec<f64>; 3],
    dy: &[f64],
    dropout: Option<u32>,
) -> Expected {
    let dims = block_dims(cfg);
    let total: usize = ROWS.iter().sum();
    let rows = [ROWS[0], ROWS[1], ROWS[2], total];
    let masks: Vec<Option<Masks>> = (0..4)
        .map(|b| dropout.map(|s| Masks::new(s, b, rows[b], dims[b], cfg.dropout)))
        .collect();
    let view = |b: usize| {
        masks[b]
            .as_ref()
            .map_or_else(BlockMasks::default, Masks::view)
    };
    let blocks: Vec<_> = (0..4)
        .map(|b| cpu_block(w, BLOCK_PREFIXES[b], dims[b]))
        .collect();
    let mut tokens = Vec::new();
    let mut caches = Vec::new();
    for i in 0..3 {
        let (y, c) = reference::encoder_block_fwd(
            &blocks[i],
            FeedForward::NoResidual,
            &x[i],
            rows[i],
            view(i),
        );
        tokens.extend(y);
        caches.push(c);
    }
    let (z, layer) =
        reference::encoder_block_fwd(&blocks[3], FeedForward::Residual, &tokens, total, view(3));
    let nv = cpu_netvlad(w, cfg);
    let (descriptor, nvc) = netvlad_fwd(&nv, &z, total);
    let mut grads = BTreeMap::new();
    let (dz, gnv) = netvlad_bwd(&nv, &z, total, &nvc, dy);
    record_netvlad(&mut grads, gnv);
    let (dt, g3) = reference::encoder_block_bwd(
        &blocks[3],
        FeedForward::Residual,
        &tokens,
        total,
        view(3),
        &layer,
        &dz,
    );
    record_block(&mut grads, BLOCK_PREFIXES[3], g3);
    let d = cfg.head_width;
    let mut start = 0;
    for i in 0..3 {
        let dyi = &dt[start * d..(start + rows[i]) * d];
        start += rows[i];
        let (_, g) = reference::encoder_block_bwd(
            &blocks[i],
            FeedForward::NoResidual,
            &x[i],
            rows[i],
            view(i),
            &caches[i],
            dyi,
        );
        record_block(&mut grads, BLOCK_PREFIXES[i], g);
    }
    Expected { descriptor, grads }
}

/// The "w/o attention" head on the host.
fn cpu_plain(cfg: &ModelConfig, w: &Weights, x: &[Vec<f64>; 3], dy: &[f64]) -> Expected {
    let widths = cfg.tap_widths();
    let d = cfg.head_width;
    let slope = f64::from(cfg.leaky_slope);
    let total: usize = ROWS.iter().sum();
    let get = |name: &str| f64s(&w.require(name).unwrap().data);
    let mut pre = Vec::new();
    let mut tokens = Vec::new();
    for (i, prefix) in ["FC_2", "FC_4"].iter().enumerate() {
        let wt = get(&format!("{prefix}.mlp.weight"));
        let b = get(&format!("{prefix}.batch_norm.bias"));
        let p = linear_fwd(&x[i], ROWS[i], &wt, Some(&b), widths[i], d);
        tokens.extend(leaky_relu_fwd(&p, slope));
        pre.push(p);
    }
    tokens.extend_from_slice(&x[2]);
    let nv = cpu_netvlad(w, cfg);
    let (descriptor, nvc) = netvlad_fwd(&nv, &tokens, total);
    let mut grads = BTreeMap::new();
    let (dt, gnv) = netvlad_bwd(&nv, &tokens, total, &nvc, dy);
    record_netvlad(&mut grads, gnv);
    let mut start = 0;
    for (i, prefix) in ["FC_2", "FC_4"].iter().enumerate() {
        let dyi = &dt[start * d..(start + ROWS[i]) * d];
        start += ROWS[i];
        let dpre = leaky_relu_bwd(&pre[i], dyi, slope);
        let wt = get(&format!("{prefix}.mlp.weight"));
        let g = linear_bwd(&x[i], ROWS[i], &wt, widths[i], d, &dpre);
        grads.insert(format!("{prefix}.mlp.weight"), g.dw);
        grads.insert(format!("{prefix}.batch_norm.bias"), g.db);
    }
    Expected { descriptor, grads }
}

/// The GPU head's descriptor and gradients after one forward and `backwards` backward passes.
struct Got {
    descriptor: Vec<f32>,
    grads: BTreeMap<String, Vec<f32>>,
}

fn gpu_run(
    gpu: &Gpu,
    cfg: &ModelConfig,
    w: &Weights,
    x: &[Vec<f64>; 3],
    dy: &[f64],
    mode: Mode,
    backwards: usize,
) -> Got {
    let head = Head::new(cfg).unwrap();
    let params = DeviceParams::upload(gpu, w, &head.keys()).unwrap();
    let widths = cfg.tap_widths();
    let taps: Vec<Tensor> = (0..3)
        .map(|i| gpu.upload(&f32s(&x[i]), &[ROWS[i], widths[i]]).unwrap())
        .collect();
    let dy_t = gpu.upload(&f32s(dy), &[1, cfg.descriptor_dim]).unwrap();
    let mut r = gpu.recorder("head test");
    params.zero_grads(&mut r).unwrap();
    let fwd = head
        .forward(&mut r, &params, [&taps[0], &taps[1], &taps[2]], mode)
        .unwrap();
    for _ in 0..backwards {
        head.backward(&mut r, &params, &fwd, &dy_t).unwrap();
    }
    r.submit().unwrap();
    results(gpu, &params, &fwd)
}

/// The descriptor of a submitted forward and every gradient by name.
fn results(gpu: &Gpu, params: &DeviceParams, fwd: &HeadForward) -> Got {
    let grads = params
        .names()
        .iter()
        .map(|n| (n.clone(), gpu.read::<f32>(params.grad(n).unwrap()).unwrap()))
        .collect();
    Got {
        descriptor: gpu.read(&fwd.descriptor).unwrap(),
        grads,
    }
}

fn compare(got: &Got, want: &Expected, what: &str) {
    common::assert_close(
        &got.descriptor,
        &f32s(&want.descriptor),
        REL,
        ABS,
        &format!("{what}: descriptor"),
    );
    assert_eq!(
        got.grads.keys().collect::<Vec<_>>(),
        want.grads.keys().collect::<Vec<_>>(),
        "{what}: gradient names"
    );
    for (name, g) in &got.grads {
        let scale = want.grads[name].iter().fold(0f64, |m, v| m.max(v.abs())) as f32;
        // Gradients of very different magnitudes meet here: the absolute floor follows each
        // tensor's own scale.
        let abs = ABS.max(1e-3 * scale);
        common::assert_close(
            g,
            &f32s(&want.grads[name]),
            REL,
            abs,
            &format!("{what}: d {name}"),
        );
    }
}

fn upstream(cfg: &ModelConfig, seed: u64) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    (0..cfg.descriptor_dim)
        .map(|_| f64::from(2.0 * rng.f32() - 1.0))
        .collect()
}

#[test]
fn attention_head_matches_the_reference_without_dropout() {
    let gpu = common::gpu();
    let cfg = ModelConfig::new(Preset::Tiny);
    let w = weights(&cfg, 1);
    let x = taps(&cfg, 2);
    let dy = upstream(&cfg, 3);
    let got = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Eval, 1);
    compare(
        &got,
        &cpu_attention(&cfg, &w, &x, &dy, None),
        "attention, eval",
    );
}

#[test]
fn attention_head_matches_the_reference_with_dropout() {
    let gpu = common::gpu();
    let cfg = ModelConfig::new(Preset::Tiny);
    let w = weights(&cfg, 4);
    let x = taps(&cfg, 5);
    let dy = upstream(&cfg, 6);
    let seed = 0xabcd_1234;
    let got = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Train { seed }, 1);
    let want = cpu_attention(&cfg, &w, &x, &dy, Some(seed));
    compare(&got, &want, "attention, train");
}

#[test]
fn plain_head_matches_the_reference() {
    let gpu = common::gpu();
    let cfg = ModelConfig::new(Preset::Tiny).with_attention(false);
    let w = weights(&cfg, 7);
    let x = taps(&cfg, 8);
    let dy = upstream(&cfg, 9);
    let got = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Eval, 1);
    compare(&got, &cpu_plain(&cfg, &w, &x, &dy), "w/o attention");
}

/// Both heads, with the kernels a GPU picks (tiled products, blocked attention, a GPU's
/// scratch budget), against the reference.
#[test]
fn heads_with_a_gpus_kernels_match_the_reference() {
    let gpu = common::gpu_kernels();
    let cfg = ModelConfig::new(Preset::Tiny);
    let w = weights(&cfg, 10);
    let x = taps(&cfg, 11);
    let dy = upstream(&cfg, 12);
    let seed = 0x5eed_0001;
    let got = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Train { seed }, 1);
    let want = cpu_attention(&cfg, &w, &x, &dy, Some(seed));
    compare(&got, &want, "attention, train, a GPU's kernels");
    let cfg = cfg.with_attention(false);
    let w = weights(&cfg, 13);
    let x = taps(&cfg, 14);
    let got = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Eval, 1);
    compare(
        &got,
        &cpu_plain(&cfg, &w, &x, &dy),
        "w/o attention, a GPU's kernels",
    );
    let subgroup = [
        "matmul_subgroup",
        "matmul_subgroup_vec4",
        "matmul_subgroup_vec4_store",
    ];
    let fused = ["attend_fused", "attend_fused_dq", "attend_fused_dkv"];
    // delta_rows and softmax_bwd are the blocked attention's own (NetVLAD has a softmax_rows
    // too, so that name says nothing about the attention).
    let blocked = ["matmul_tiled", "delta_rows", "softmax_bwd"];
    common::assert_kernels(&gpu, &blocked, &subgroup);
    common::assert_kernels(&gpu, &[], &fused);
}

#[test]
fn head_is_deterministic_and_accumulates() {
    let gpu = common::gpu();
    let cfg = ModelConfig::new(Preset::Tiny);
    let w = weights(&cfg, 10);
    let x = taps(&cfg, 11);
    let dy = upstream(&cfg, 12);
    let train = Mode::Train { seed: 77 };
    let a = gpu_run(&gpu, &cfg, &w, &x, &dy, train, 1);
    let b = gpu_run(&gpu, &cfg, &w, &x, &dy, train, 1);
    assert_eq!(
        a.descriptor, b.descriptor,
        "same seed: same descriptor, bit for bit"
    );
    assert_eq!(a.grads, b.grads, "same seed: same gradients, bit for bit");
    // Two backward passes of one forward add up: exactly twice the gradient.
    let twice = gpu_run(&gpu, &cfg, &w, &x, &dy, train, 2);
    for (name, g) in &a.grads {
        let doubled: Vec<f32> = g.iter().map(|v| 2.0 * v).collect();
        assert_eq!(
            twice.grads[name], doubled,
            "{name}: backward must accumulate"
        );
    }
    // Dropout is live in training and off in inference.
    let other = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Train { seed: 78 }, 0);
    let eval = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Eval, 0);
    assert_ne!(
        a.descriptor, other.descriptor,
        "another seed drops other weights"
    );
    assert_ne!(a.descriptor, eval.descriptor, "inference has no dropout");
    let eval2 = gpu_run(&gpu, &cfg, &w, &x, &dy, Mode::Eval, 0);
    assert_eq!(
        eval.descriptor, eval2.descriptor,
        "inference is deterministic"
    );
    let norm: f32 = eval.descriptor.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!(
        (norm - 1.0).abs() < 1e-4,
        "descriptor is L2-normalised: {norm}"
    );
}

/// Random taps of `rows` tokens (ReLU-like, as the encoder's).
fn taps_of(cfg: &ModelConfig, rows: [usize; 3], seed: u64) -> [Vec<f32>; 3] {
    let mut rng = Rng::new(seed);
    let widths = cfg.tap_widths();
    std::array::from_fn(|i| {
        (0..rows[i] * widths[i])
            .map(|_| (2.0 * rng.f32() - 1.0).max(0.0))
            .collect()
    })
}

/// One cloud's three taps on the host and their row counts.
type HostCloud = ([Vec<f32>; 3], [usize; 3]);

/// Descriptors and gradients of `clouds` (taps and rows) through `forward_batch` with one
/// upstream row per cloud.
fn batch_run(gpu: &Gpu, cfg: &ModelConfig, w: &Weights, clouds: &[HostCloud], dy: &[f32]) -> Got {
    let head = Head::new(cfg).unwrap();
    let params = DeviceParams::upload(gpu, w, &head.keys()).unwrap();
    let widths = cfg.tap_widths();
    let rows: Vec<[usize; 3]> = clouds.iter().map(|c| c.1).collect();
    let taps: Vec<Tensor> = (0..3)
        .map(|i| {
            let data: Vec<f32> = clouds.iter().flat_map(|c| c.0[i].clone()).collect();
            let n = rows.iter().map(|r| r[i]).sum();
            gpu.upload(&data, &[n, widths[i]]).unwrap()
        })
        .collect();
    let dy_t = gpu.upload(dy, &[clouds.len(), cfg.descriptor_dim]).unwrap();
    let mut r = gpu.recorder("head batch test");
    params.zero_grads(&mut r).unwrap();
    let fwd = head
        .forward_batch(
            &mut r,
            &params,
            [&taps[0], &taps[1], &taps[2]],
            &rows,
            Mode::Eval,
        )
        .unwrap();
    head.backward(&mut r, &params, &fwd, &dy_t).unwrap();
    r.submit().unwrap();
    results(gpu, &params, &fwd)
}

/// Every gradient of `want` matches `got`'s within float rounding of sums in another order.
fn same_grads(got: &BTreeMap<String, Vec<f32>>, want: &BTreeMap<String, Vec<f32>>, what: &str) {
    for (name, want) in want {
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        common::assert_close(
            &got[name],
            want,
            1e-3,
            1e-5_f32.max(1e-4 * scale),
            &format!("{what}: d {name}"),
        );
    }
}

/// Seeded taps of clouds with `shapes` rows (cloud `b` from seed `tap_seed + b`) and a
/// descriptor gradient for the batch in [-1, 1) from `dy_seed`.
fn batch_inputs(
    cfg: &ModelConfig,
    shapes: &[[usize; 3]],
    tap_seed: u64,
    dy_seed: u64,
) -> (Vec<HostCloud>, Vec<f32>) {
    let clouds = shapes
        .iter()
        .enumerate()
        .map(|(b, &rows)| (taps_of(cfg, rows, tap_seed + b as u64), rows))
        .collect();
    let mut rng = Rng::new(dy_seed);
    let dy = (0..shapes.len() * cfg.descriptor_dim)
        .map(|_| 2.0 * rng.f32() - 1.0)
        .collect();
    (clouds, dy)
}

/// A batch whose widest tensor passes the device's storage-binding limit runs in parts
/// (`Head::parts`): on a device limited to 200,000 bytes a binding, the descriptors are the
/// same bits as on the unlimited device and the gradients the same sums, for both variants
/// (each with clouds that make two parts under its own row width).
#[test]
fn a_batch_past_the_binding_limit_runs_in_parts() {
    const LIMIT: u64 = 200_000;
    let gpu = common::gpu();
    let small = common::gpu_binding_limit(LIMIT);
    assert_eq!(small.caps().max_storage_binding, LIMIT);
    for (attention, shapes) in [
        (true, [[100usize, 20, 5], [8, 3, 1], [140, 20, 5]]),
        (false, [[200, 40, 9], [8, 3, 1], [150, 30, 5]]),
    ] {
        let cfg = ModelConfig::new(Preset::Tiny).with_attention(attention);
        let head = Head::new(&cfg).unwrap();
        assert_eq!(
            head.parts(&shapes, LIMIT),
            vec![(0, 2), (2, 1)],
            "attention {attention}"
        );
        assert_eq!(head.parts(&shapes, u64::MAX), vec![(0, 3)]);
        let w = weights(&cfg, 23);
        let (clouds, dy) = batch_inputs(&cfg, &shapes, 50, 41);
        let whole = batch_run(&gpu, &cfg, &w, &clouds, &dy);
        let parted = batch_run(&small, &cfg, &w, &clouds, &dy);
        assert_eq!(parted.descriptor, whole.descriptor, "attention {attention}");
        same_grads(
            &parted.grads,
            &whole.grads,
            &format!("attention {attention}, in parts"),
        );
    }
}

/// A batch of clouds through the head at once: in inference each descriptor is bit for bit
/// the cloud's alone, and the gradients of one backward are the sums of the clouds' own, for
/// both variants. The clouds' token counts differ (one has a single F5 token), so the tap
/// segments, the regrouping before the layer and NetVLAD's segments are all exercised.
#[test]
fn a_batch_of_clouds_matches_each_cloud_alone() {
    let gpu = common::gpu();
    let shapes = [[37usize, 13, 5], [8, 3, 1], [70, 20, 9]];
    for attention in [true, false] {
        let cfg = ModelConfig::new(Preset::Tiny).with_attention(attention);
        let w = weights(&cfg, 21);
        let o = cfg.descriptor_dim;
        let (clouds, dy) = batch_inputs(&cfg, &shapes, 30, 40);
        let batch = batch_run(&gpu, &cfg, &w, &clouds, &dy);
        let mut sums: BTreeMap<String, Vec<f32>> = BTreeMap::new();
        for (b, cloud) in clouds.iter().enumerate() {
            let alone = batch_run(&gpu, &cfg, &w, &clouds[b..=b], &dy[b * o..(b + 1) * o]);
            assert_eq!(
                batch.descriptor[b * o..(b + 1) * o],
                alone.descriptor[..],
                "attention {attention}: cloud {b} ({:?}) in the batch and alone",
                cloud.1
            );
            for (name, g) in alone.grads {
                let acc = sums.entry(name).or_insert_with(|| vec![0.0; g.len()]);
                acc.iter_mut().zip(&g).for_each(|(a, v)| *a += v);
            }
        }
        same_grads(
            &batch.grads,
            &sums,
            &format!("attention {attention}, the batch"),
        );
    }
    // Rows that do not add up to the taps, or a cloud without rows in a tap, are errors.
    let cfg = ModelConfig::new(Preset::Tiny);
    let head = Head::new(&cfg).unwrap();
    let params = DeviceParams::upload(&gpu, &weights(&cfg, 1), &head.keys()).unwrap();
    let widths = cfg.tap_widths();
    let taps: Vec<Tensor> = (0..3)
        .map(|i| gpu.zeros(&[6, widths[i]], aegis::gpu::DType::F32).unwrap())
        .collect();
    let t = [&taps[0], &taps[1], &taps[2]];
    let mut r = gpu.recorder("head batch errors");
    for bad in [&[[3usize, 3, 3], [3, 3, 2]][..], &[[6, 6, 0]], &[]] {
        assert!(head
            .forward_batch(&mut r, &params, t, bad, Mode::Eval)
            .is_err());
    }
    assert!(head
        .forward_batch(&mut r, &params, t, &[[2, 3, 1], [4, 3, 5]], Mode::Eval)
        .is_ok());
}

/// The `paper` preset's head (taps 128, 512 and 1024 wide, a 1024-wide layer of four 256-wide
/// heads, 64 clusters, the 65536 x 256 embedding) on a few tokens, with attention and without,
/// against the reference: the widths the tiny preset never reaches (a GPU user's model).
fn paper_heads(gpu: &Gpu) {
    let cfg = ModelConfig::new(Preset::Paper);
    let w = weights(&cfg, 21);
    let x = taps(&cfg, 22);
    let dy = upstream(&cfg, 23);
    let seed = 0x5eed_0002;
    let got = gpu_run(gpu, &cfg, &w, &x, &dy, Mode::Train { seed }, 1);
    let want = cpu_attention(&cfg, &w, &x, &dy, Some(seed));
    compare(&got, &want, "paper attention, train");
    let cfg = cfg.with_attention(false);
    let w = weights(&cfg, 24);
    let x = taps(&cfg, 25);
    let got = gpu_run(gpu, &cfg, &w, &x, &dy, Mode::Eval, 1);
    compare(&got, &cpu_plain(&cfg, &w, &x, &dy), "paper w/o attention");
}

#[test]
fn paper_heads_match_the_reference() {
    paper_heads(&common::gpu());
}

#[test]
fn paper_heads_with_a_gpus_kernels_match_the_reference() {
    let gpu = common::gpu_kernels();
    paper_heads(&gpu);
    common::assert_kernels(
        &gpu,
        &["matmul_tiled", "delta_rows", "softmax_bwd"],
        &["matmul_subgroup"],
    );
}
