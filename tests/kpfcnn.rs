//! KP-FCNN on the device against a CPU composition of the f64 references (src/cpu): the first
//! seven blocks forward (simple, resnet, strided, deformable), one resnet and one strided block
//! backward, determinism of the whole network, and central finite differences of the whole
//! training loss (cross-entropy + deformation regularisers) with respect to a few weights.
//!
//! The input is a real ScanNetPR-layout keyframe (tests/fixtures/scene9000_00_0_sub.ply) capped
//! at 600 points, as the trainer caps clouds, with labels made from the height (the file has
//! none).

mod common;

use aegis::cpu::activation::{leaky_relu_bwd, leaky_relu_fwd, LEAKY_SLOPE};
use aegis::cpu::kpconv::{
    deform_kernel_fwd, kpconv_bwd, kpconv_fwd, KernelPoints as CpuKernel, KpGeometry as CpuGeo,
};
use aegis::cpu::linear::{linear_bwd, linear_fwd};
use aegis::cpu::norm::{batch_norm_train_bwd, batch_norm_train_fwd, NormStats};
use aegis::cpu::pool::{concat_channels_fwd, max_pool_bwd, max_pool_fwd, nearest_upsample_fwd};
use aegis::data::{read_ply, Cloud, ReadOptions};
use aegis::gpu::{DType, Tensor};
use aegis::model::kpfcnn::{input_features, BlockTape, Forward, Kpfcnn, Levels, Mode};
use aegis::model::{init_model, BlockKind, EncoderBlock, ModelConfig, Preset, Weights};
use aegis::ops::loss::cross_entropy;
use aegis::ops::pyramid::{build, level0, PyramidConfig};
use aegis::pyramid::{HostNeighbors, HostPyramid};
use aegis::rng::Rng;
use aegis::Gpu;
use common::{assert_close, gpu};

const CAP: usize = 600;

/// The fixture capped at [`CAP`] points, with labels 0..20 from height bands.
fn fixture_cloud() -> Cloud {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/scene9000_00_0_sub.ply");
    let mut c = read_ply(&path, &ReadOptions::default()).expect("fixture readable");
    let labels = c
        .points
        .iter()
        .map(|p| ((p[2] + 2.0) * 4.0).floor().clamp(-1.0, 19.0) as i32)
        .collect();
    c.labels = Some(labels);
    c
}

/// A model with its pyramid, levels, input features and host copies.
struct Setup {
    gpu: Gpu,
    cfg: ModelConfig,
    weights: Weights,
    model: Kpfcnn,
    levels: Levels,
    host: HostPyramid,
    features: Tensor,
    labels: Tensor,
    host_features: Vec<f64>,
}

impl Setup {
    /// The encoder in training mode, recorded and submitted: one tape per block.
    fn encode(&self) -> Vec<BlockTape> {
        let mut r = self.gpu.recorder("encode");
        let tapes = self
            .model
            .encode(&mut r, &self.levels, &self.features, Mode::Train)
            .unwrap();
        r.submit().unwrap();
        tapes
    }

    /// The whole network in `mode`, recorded and submitted.
    fn forward(&self, mode: Mode) -> Forward {
        let mut r = self.gpu.recorder("forward");
        let fwd = self
            .model
            .forward(&mut r, &self.levels, &self.features, mode)
            .unwrap();
        r.submit().unwrap();
        fwd
    }
}

fn setup(seed: u64) -> Setup {
    setup_with(seed, vec![fixture_cloud()])
}

/// Two clouds of different density: the fixture, and its half with x below the mean, so their
/// largest pool neighbourhoods differ and one cloud's max-pool matrix is narrowed.
fn two_clouds() -> Vec<Cloud> {
    let c = fixture_cloud();
    let mean = c.points.iter().map(|p| p[0]).sum::<f32>() / c.len() as f32;
    let half: Vec<usize> = (0..c.len()).filter(|&i| c.points[i][0] < mean).collect();
    vec![c.clone(), c.select(&half)]
}

fn setup_with(seed: u64, clouds: Vec<Cloud>) -> Setup {
    setup_on(gpu(), seed, clouds)
}

fn setup_on(gpu: Gpu, seed: u64, clouds: Vec<Cloud>) -> Setup {
    setup_preset(gpu, Preset::Tiny, seed, clouds)
}

fn setup_preset(gpu: Gpu, preset: Preset, seed: u64, clouds: Vec<Cloud>) -> Setup {
    let cfg = ModelConfig::new(preset);
    let mut weights = init_model(&cfg, seed);
    perturb_norms(&mut weights, seed);
    let model = Kpfcnn::new(&gpu, &cfg, &weights).expect("model uploads");
    let pcfg = PyramidConfig {
        max_points: Some(CAP),
        seed,
        ..PyramidConfig::default()
    };
    let l0 = level0(&gpu, &clouds, &pcfg).unwrap();
    let pyramid = build(&gpu, &l0, &pcfg).unwrap();
    let levels = Levels::new(&gpu, &pyramid).unwrap();
    let host = pyramid.download(&gpu).unwrap();
    let features = input_features(&gpu, &l0, cfg.in_features).unwrap();
    let host_features = gpu
        .read::<f32>(&features)
        .unwrap()
        .iter()
        .map(|&v| v as f64)
        .collect();
    let labels = pyramid.labels.clone().expect("labels");
    Setup {
        gpu,
        cfg,
        weights,
        model,
        levels,
        host,
        features,
        labels,
        host_features,
    }
}

/// BN weights and biases away from 1 and 0, so that the tests see them.
fn perturb_norms(w: &mut Weights, seed: u64) {
    let mut rng = Rng::new(seed ^ 0xBA7C);
    let names: Vec<String> = w
        .iter()
        .map(|(n, _)| n.to_string())
        .filter(|n| n.ends_with("norm.weight") || n.ends_with("norm.bias"))
        .collect();
    for n in names {
        let p = w.get_mut(&n).unwrap();
        let base = if n.ends_with("weight") { 1.0 } else { 0.0 };
        p.data
            .iter_mut()
            .for_each(|v| *v = base + 0.3 * (rng.f32() - 0.5));
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn points64(p: &[[f32; 3]]) -> Vec<[f64; 3]> {
    p.iter().map(|q| q.map(|v| v as f64)).collect()
}

// ---------------------------------------------------------------------------------------------
// CPU composition of the encoder blocks (training mode)

/// The f64 weights of one block, by key suffix.
struct Params<'a> {
    w: &'a Weights,
    prefix: String,
}

impl Params<'_> {
    fn get(&self, leaf: &str) -> Vec<f64> {
        let name = format!("{}.{leaf}", self.prefix);
        f64s(
            &self
                .w
                .get(&name)
                .unwrap_or_else(|| panic!("no {name}"))
                .data,
        )
    }

    fn kp(&self, leaf: &str) -> Vec<[f64; 3]> {
        self.get(leaf)
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect()
    }

    fn bn(&self, p: &str) -> (Vec<f64>, Vec<f64>) {
        (
            self.get(&format!("{p}.batch_norm.weight")),
            self.get(&format!("{p}.batch_norm.bias")),
        )
    }
}

/// A normalised stage: pre-BN values, statistics, output (after the ReLU when asked).
struct Stage {
    pre: Vec<f64>,
    stats: NormStats,
    y: Vec<f64>,
}

fn stage(pre: Vec<f64>, n: usize, c: usize, bn: (Vec<f64>, Vec<f64>), act: bool) -> Stage {
    let (y, stats) = batch_norm_train_fwd(&pre, n, c, &bn.0, &bn.1);
    let y = if act {
        leaky_relu_fwd(&y, LEAKY_SLOPE)
    } else {
        y
    };
    Stage { pre, stats, y }
}

/// Where a block's KPConv looks, on the host.
struct Geo {
    queries: Vec<[f64; 3]>,
    supports: Vec<[f64; 3]>,
    neighbors: Vec<u32>,
    width: usize,
    /// The max-pool matrix of each cloud at that cloud's width, as the reference builds it
    /// (strided blocks).
    pools: Option<Vec<(Vec<u32>, usize)>>,
}

/// Per cloud (rows split by `lengths`), the first `width[cloud]` columns of a
/// `[rows, stride]` matrix.
fn narrow(m: &HostNeighbors, lengths: &[usize]) -> Vec<(Vec<u32>, usize)> {
    let mut start = 0;
    let mut out = Vec::new();
    for (&len, &w) in lengths.iter().zip(&m.width) {
        let mut rows = Vec::with_capacity(len * w);
        for r in start..start + len {
            rows.extend_from_slice(&m.index[r * m.stride..r * m.stride + w]);
        }
        out.push((rows, w));
        start += len;
    }
    out
}

/// Max-pool cloud by cloud, each at its own width; the results are stacked.
fn max_pool_clouds(x: &[f64], c: usize, pools: &[(Vec<u32>, usize)]) -> (Vec<f64>, Vec<u32>) {
    let (mut y, mut arg) = (Vec::new(), Vec::new());
    for (m, w) in pools {
        let mp = max_pool_fwd(x, c, m, *w);
        y.extend(mp.y);
        arg.extend(mp.argmax);
    }
    (y, arg)
}

fn geo_of(b: &EncoderBlock, hp: &HostPyramid) -> Geo {
    let here = &hp.levels[b.level];
    if b.kind == BlockKind::ResnetStrided {
        let next = &hp.levels[b.level + 1];
        let pools = here.pools.as_ref().unwrap();
        return Geo {
            queries: points64(&next.points),
            supports: points64(&here.points),
            neighbors: pools.index.clone(),
            width: pools.stride,
            pools: Some(narrow(pools, &next.lengths)),
        };
    }
    Geo {
        queries: points64(&here.points),
        supports: points64(&here.points),
        neighbors: here.neighbors.index.clone(),
        width: here.neighbors.stride,
        pools: None,
    }
}

impl Geo {
    fn cpu<'a>(&'a self, kernel: CpuKernel<'a>, sigma: f64) -> CpuGeo<'a> {
        CpuGeo::new(
            &self.queries,
            &self.supports,
            &self.neighbors,
            self.width,
            kernel,
            sigma,
        )
    }
}

/// A block's CPU forward values.
struct CpuBlock {
    geo: Geo,
    unary1: Option<Stage>,
    conv_x: Vec<f64>,
    conv: Stage,
    unary2: Option<Stage>,
    pooled: Option<(Vec<f64>, Vec<u32>)>,
    shortcut: Option<Stage>,
    sum: Vec<f64>,
    out: Vec<f64>,
}

fn cpu_block(b: &EncoderBlock, w: &Weights, hp: &HostPyramid, x: &[f64]) -> CpuBlock {
    let p = Params {
        w,
        prefix: format!("encoder_blocks.{}", b.index),
    };
    let geo = geo_of(b, hp);
    let (nq, ns) = (geo.queries.len(), geo.supports.len());
    let unary1 = b.has_unary1.then(|| {
        let lin = linear_fwd(
            x,
            ns,
            &p.get("unary1.mlp.weight"),
            None,
            b.in_dim,
            b.conv_in,
        );
        stage(lin, ns, b.conv_in, p.bn("unary1.batch_norm"), true)
    });
    let conv_x = unary1.as_ref().map_or_else(|| x.to_vec(), |u| u.y.clone());
    let sigma = b.extent as f64;
    let kp = p.kp("KPConv.kernel_points");
    let k = if b.deformable {
        let off_kp = p.kp("KPConv.offset_conv.kernel_points");
        let off_w = p.get("KPConv.offset_conv.weights");
        let rigid = geo.cpu(CpuKernel::Shared(&off_kp), sigma);
        let offsets = kpconv_fwd(&rigid, &conv_x, b.conv_in, &off_w, 45);
        let deformed = deform_kernel_fwd(&offsets, &p.get("KPConv.offset_bias"), &kp, sigma);
        let g = geo.cpu(CpuKernel::PerQuery(&deformed), sigma);
        kpconv_fwd(&g, &conv_x, b.conv_in, &p.get("KPConv.weights"), b.conv_out)
    } else {
        let g = geo.cpu(CpuKernel::Shared(&kp), sigma);
        kpconv_fwd(&g, &conv_x, b.conv_in, &p.get("KPConv.weights"), b.conv_out)
    };
    let bn_name = if b.kind == BlockKind::Simple {
        "batch_norm"
    } else {
        "batch_norm_conv"
    };
    let conv = stage(k, nq, b.conv_out, p.bn(bn_name), true);
    if b.kind == BlockKind::Simple {
        let out = conv.y.clone();
        return CpuBlock {
            geo,
            unary1,
            conv_x,
            conv,
            unary2: None,
            pooled: None,
            shortcut: None,
            sum: Vec::new(),
            out,
        };
    }
    let lin2 = linear_fwd(
        &conv.y,
        nq,
        &p.get("unary2.mlp.weight"),
        None,
        b.conv_out,
        b.out_dim,
    );
    let unary2 = stage(lin2, nq, b.out_dim, p.bn("unary2.batch_norm"), false);
    let pooled = geo.pools.as_ref().map(|m| max_pool_clouds(x, b.in_dim, m));
    let sc_in = pooled.as_ref().map_or(x, |(y, _)| y.as_slice());
    let shortcut = b.has_shortcut.then(|| {
        let w = p.get("unary_shortcut.mlp.weight");
        let lin = linear_fwd(sc_in, nq, &w, None, b.in_dim, b.out_dim);
        stage(lin, nq, b.out_dim, p.bn("unary_shortcut.batch_norm"), false)
    });
    let s = shortcut.as_ref().map_or(sc_in, |s| s.y.as_slice());
    let sum: Vec<f64> = unary2.y.iter().zip(s).map(|(a, b)| a + b).collect();
    let out = leaky_relu_fwd(&sum, LEAKY_SLOPE);
    CpuBlock {
        geo,
        unary1,
        conv_x,
        conv,
        unary2: Some(unary2),
        pooled,
        shortcut,
        sum,
        out,
    }
}

/// Gradients of a rigid block's CPU backward: `dx` and each parameter's, by key leaf.
fn cpu_block_backward(
    b: &EncoderBlock,
    w: &Weights,
    t: &CpuBlock,
    x: &[f64],
    dout: &[f64],
) -> (Vec<f64>, Vec<(String, Vec<f64>)>) {
    assert!(!b.deformable, "the CPU backward here covers rigid blocks");
    let p = Params {
        w,
        prefix: format!("encoder_blocks.{}", b.index),
    };
    let (nq, ns) = (t.geo.queries.len(), t.geo.supports.len());
    let mut grads = Vec::new();
    let mut dx = vec![0.0; x.len()];
    let bn_bwd =
        |s: &Stage, c: usize, name: &str, dy: &[f64], grads: &mut Vec<(String, Vec<f64>)>| {
            let (g, _) = p.bn(name);
            let r = batch_norm_train_bwd(&s.pre, c, &s.stats, &g, dy);
            grads.push((format!("{name}.batch_norm.weight"), r.dweight));
            grads.push((format!("{name}.batch_norm.bias"), r.dbias));
            r.dx
        };
    let dsum = leaky_relu_bwd(&t.sum, dout, LEAKY_SLOPE);
    let u2 = t.unary2.as_ref().unwrap();
    let dlin2 = bn_bwd(u2, b.out_dim, "unary2.batch_norm", &dsum, &mut grads);
    let l2 = linear_bwd(
        &t.conv.y,
        nq,
        &p.get("unary2.mlp.weight"),
        b.conv_out,
        b.out_dim,
        &dlin2,
    );
    grads.push(("unary2.mlp.weight".into(), l2.dw));
    // Shortcut.
    let d_sc_in = match &t.shortcut {
        Some(s) => {
            let dlin = bn_bwd(s, b.out_dim, "unary_shortcut.batch_norm", &dsum, &mut grads);
            let sc_in = t.pooled.as_ref().map_or(x, |(y, _)| y.as_slice());
            let l = linear_bwd(
                sc_in,
                nq,
                &p.get("unary_shortcut.mlp.weight"),
                b.in_dim,
                b.out_dim,
                &dlin,
            );
            grads.push(("unary_shortcut.mlp.weight".into(), l.dw));
            l.dx
        }
        None => dsum.clone(),
    };
    let d_sc = match &t.pooled {
        Some((_, argmax)) => max_pool_bwd(argmax, &d_sc_in, b.in_dim, ns),
        None => d_sc_in,
    };
    dx.iter_mut().zip(&d_sc).for_each(|(a, g)| *a += g);
    // Main branch.
    let dconv = leaky_relu_bwd(&t.conv.y, &l2.dx, LEAKY_SLOPE);
    let dk = bn_bwd(&t.conv, b.conv_out, "batch_norm_conv", &dconv, &mut grads);
    let kp = p.kp("KPConv.kernel_points");
    let g = t.geo.cpu(CpuKernel::Shared(&kp), b.extent as f64);
    let kg = kpconv_bwd(
        &g,
        &t.conv_x,
        b.conv_in,
        &p.get("KPConv.weights"),
        b.conv_out,
        &dk,
    );
    grads.push(("KPConv.weights".into(), kg.dw));
    let u1 = t.unary1.as_ref().unwrap();
    let du1 = leaky_relu_bwd(&u1.y, &kg.dx, LEAKY_SLOPE);
    let dlin1 = bn_bwd(u1, b.conv_in, "unary1.batch_norm", &du1, &mut grads);
    let l1 = linear_bwd(
        x,
        ns,
        &p.get("unary1.mlp.weight"),
        b.in_dim,
        b.conv_in,
        &dlin1,
    );
    grads.push(("unary1.mlp.weight".into(), l1.dw));
    dx.iter_mut().zip(&l1.dx).for_each(|(a, g)| *a += g);
    (dx, grads)
}

// ---------------------------------------------------------------------------------------------
// Tests

/// The GPU encoder's first seven blocks (simple, resnet, strided, resnet x2, strided, and the
/// first deformable block) match the CPU composition fed with the same inputs block by block,
/// on a batch of two clouds whose max-pool widths differ.
#[test]
fn encoder_blocks_match_the_cpu_composition() {
    encoder_blocks_match(&setup_with(1, two_clouds()));
}

/// The same with the kernels a GPU picks (tiled products, the portable radius search).
#[test]
fn encoder_blocks_with_a_gpus_kernels_match_the_cpu_composition() {
    let s = setup_on(common::gpu_kernels(), 1, two_clouds());
    encoder_blocks_match(&s);
    let subgroup = [
        "radius_query_subgroup",
        "matmul_subgroup",
        "matmul_subgroup_vec4",
    ];
    common::assert_kernels(&s.gpu, &["radius_query", "matmul_tiled"], &subgroup);
}

fn encoder_blocks_match(s: &Setup) {
    let narrowed = s.host.levels[..4].iter().enumerate().any(|(l, lv)| {
        let p = lv.pools.as_ref().unwrap();
        p.width.iter().any(|&w| w < p.stride) && s.levels.level(l).pool_max.is_some()
    });
    assert!(
        narrowed,
        "no cloud has a narrower max-pool matrix: the test would not see it"
    );
    let tapes = s.encode();
    let blocks = s.cfg.encoder_blocks();
    let mut x = s.host_features.clone();
    for b in blocks.iter().take(7) {
        let want = cpu_block(b, &s.weights, &s.host, &x);
        let got = s.gpu.read::<f32>(&tapes[b.index].out).unwrap();
        assert_close(
            &got,
            &f32s(&want.out),
            2e-3,
            2e-3,
            &format!("block {}", b.index),
        );
        // The next block starts from the device's values, so errors do not compound.
        x = f64s(&got);
    }
    assert!(blocks[6].deformable && blocks[2].kind == BlockKind::ResnetStrided);
}

/// The `paper` preset (the widths a GPU user trains, up to 2048 channels): its first seven
/// blocks on the same two clouds and a resnet and a strided block backward, with both kernel
/// sets, and its whole forward finite and deterministic.
#[test]
fn paper_encoder_matches_the_cpu_composition() {
    encoder_blocks_match(&setup_preset(gpu(), Preset::Paper, 5, two_clouds()));
    block_backward_matches(&setup_preset(
        gpu(),
        Preset::Paper,
        6,
        vec![fixture_cloud()],
    ));
    let s = setup_preset(common::gpu_kernels(), Preset::Paper, 5, two_clouds());
    encoder_blocks_match(&s);
    block_backward_matches(&s);
    common::assert_kernels(
        &s.gpu,
        &["radius_query", "matmul_tiled"],
        &["matmul_subgroup"],
    );
    forward_is_finite_and_deterministic(&setup_preset(
        gpu(),
        Preset::Paper,
        7,
        vec![fixture_cloud()],
    ));
}

/// The decoder (nearest upsampling, the skip concatenation, the unaries) and the segmentation
/// head (head_mlp, head_softmax) against a CPU composition, from the GPU encoder's outputs: the
/// logits, on two clouds, for both presets.
#[test]
fn decoder_and_logits_match_the_cpu_composition() {
    decoder_matches(&setup_with(8, two_clouds()));
    decoder_matches(&setup_preset(gpu(), Preset::Paper, 9, two_clouds()));
}

fn decoder_matches(s: &Setup) {
    let fwd = s.forward(Mode::Train);
    let blocks = s.cfg.encoder_blocks();
    let out_of = |i: usize| f64s(&s.gpu.read::<f32>(&fwd.blocks[i].out).unwrap());
    let out_level = |b: &EncoderBlock| b.level + usize::from(b.kind == BlockKind::ResnetStrided);
    let mut x = out_of(blocks.len() - 1);
    let mut cx = blocks.last().unwrap().output_width();
    let unaries = s.cfg.decoder_unaries();
    assert!(!unaries.is_empty());
    for u in &unaries {
        let here = &s.host.levels[u.level];
        let ups = here.upsamples.as_ref().expect("upsample matrix");
        let n = here.points.len();
        let up = nearest_upsample_fwd(&x, cx, &ups.index, ups.stride);
        assert_eq!(up.len(), n * cx, "decoder {}: upsampled rows", u.index);
        // The skip: the last encoder block whose output is at this level.
        let skip_at = blocks
            .iter()
            .rposition(|b| out_level(b) == u.level)
            .unwrap();
        let cs = blocks[skip_at].output_width();
        let cat = concat_channels_fwd(&up, cx, &out_of(skip_at), cs);
        assert_eq!(cx + cs, u.in_dim, "decoder {}: widths", u.index);
        let p = Params {
            w: &s.weights,
            prefix: format!("decoder_blocks.{}", u.index),
        };
        let lin = linear_fwd(&cat, n, &p.get("mlp.weight"), None, u.in_dim, u.out_dim);
        x = stage(lin, n, u.out_dim, p.bn("batch_norm"), true).y;
        cx = u.out_dim;
    }
    let n0 = s.host.levels[0].points.len();
    let head = |x: &[f64], prefix: &str, cin: usize, cout: usize, act: bool| {
        let p = Params {
            w: &s.weights,
            prefix: prefix.into(),
        };
        let b = p.get("batch_norm.bias");
        let y = linear_fwd(x, n0, &p.get("mlp.weight"), Some(&b), cin, cout);
        if act {
            leaky_relu_fwd(&y, LEAKY_SLOPE)
        } else {
            y
        }
    };
    let hidden = s.cfg.first_features_dim;
    let h = head(&x, "head_mlp", cx, hidden, true);
    let logits = head(&h, "head_softmax", hidden, s.cfg.classes, false);
    let got = s.gpu.read::<f32>(&fwd.logits).unwrap();
    let what = format!("{} logits", s.cfg.preset);
    assert_close(&got, &f32s(&logits), 2e-3, 2e-3, &what);
}

/// One resnet block (unary1 + shortcut unary) and one strided block (max-pool shortcut):
/// GPU backward against the CPU backward, input and every parameter gradient.
#[test]
fn resnet_and_strided_block_backward_match_the_cpu() {
    block_backward_matches(&setup(2));
}

/// The same with the kernels a GPU picks.
#[test]
fn resnet_and_strided_block_backward_with_a_gpus_kernels_match_the_cpu() {
    let s = setup_on(common::gpu_kernels(), 2, vec![fixture_cloud()]);
    block_backward_matches(&s);
    common::assert_kernels(&s.gpu, &["matmul_tiled"], &["matmul_subgroup_vec4"]);
}

fn block_backward_matches(s: &Setup) {
    let blocks = s.cfg.encoder_blocks();
    let mut rng = Rng::new(9);
    let tapes = s.encode();
    for index in [1usize, 2] {
        let b = &blocks[index];
        let x_dev = &tapes[index].x;
        let x = f64s(&s.gpu.read::<f32>(x_dev).unwrap());
        let cpu = cpu_block(b, &s.weights, &s.host, &x);
        let dout: Vec<f32> = (0..cpu.out.len()).map(|_| rng.f32() - 0.5).collect();
        let (dx_want, grads_want) = cpu_block_backward(b, &s.weights, &cpu, &x, &f64s(&dout));
        let dout_t = s.gpu.upload(&dout, tapes[index].out.shape()).unwrap();
        let dx = s.gpu.zeros(x_dev.shape(), DType::F32).unwrap();
        let mut r = s.gpu.recorder("block backward");
        s.model.zero_grads(&mut r).unwrap();
        s.model
            .block_backward(&mut r, &s.levels, index, &tapes[index], &dout_t, Some(&dx))
            .unwrap();
        r.submit().unwrap();
        let what = format!("block {index} dx");
        assert_close(
            &s.gpu.read(&dx).unwrap(),
            &f32s(&dx_want),
            2e-3,
            2e-3,
            &what,
        );
        for (leaf, want) in grads_want {
            let name = format!("encoder_blocks.{index}.{leaf}");
            let got = s
                .gpu
                .read::<f32>(s.model.params().grad(&name).unwrap())
                .unwrap();
            assert_close(&got, &f32s(&want), 2e-3, 2e-3, &name);
        }
    }
}

/// The same input gives bit-identical logits, in both modes, and every logit is finite.
#[test]
fn whole_forward_is_finite_and_deterministic() {
    forward_is_finite_and_deterministic(&setup(3));
}

fn forward_is_finite_and_deterministic(s: &Setup) {
    for mode in [Mode::Eval, Mode::Train] {
        let mut runs = Vec::new();
        for _ in 0..2 {
            let fwd = s.forward(mode);
            runs.push(s.gpu.read::<f32>(&fwd.logits).unwrap());
        }
        assert_eq!(runs[0].len(), s.levels.level(0).n * s.cfg.classes);
        assert!(
            runs[0].iter().all(|v| v.is_finite()),
            "{mode:?}: non-finite logits"
        );
        assert!(
            runs[0].iter().any(|&v| v != 0.0),
            "{mode:?}: all-zero logits"
        );
        let same = runs[0]
            .iter()
            .zip(&runs[1])
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{mode:?}: two runs differ");
    }
}

/// The loss whose exact gradient the backward pass computes: cross-entropy + the model's deform
/// fitting power times the sum of (2 fit + rep / 2). The training loss adds the whole
/// repulsion term, but its gradient (the reference's) detaches the partner points, which for
/// this symmetric pair sum is exactly half the full derivative. Also records the backward pass
/// when `backward`.
fn gradient_loss(s: &Setup, backward: bool) -> f64 {
    let mut r = s.gpu.recorder("loss");
    if backward {
        s.model.zero_grads(&mut r).unwrap();
    }
    let fwd = s
        .model
        .forward(&mut r, &s.levels, &s.features, Mode::Train)
        .unwrap();
    let dlogits = s.gpu.empty(fwd.logits.shape(), DType::F32).unwrap();
    let ce = cross_entropy(&mut r, &fwd.logits, &s.labels, &dlogits).unwrap();
    if backward {
        s.model.backward(&mut r, &s.levels, &fwd, &dlogits).unwrap();
    }
    r.submit().unwrap();
    let mut loss = s.gpu.read::<f32>(&ce).unwrap()[0] as f64;
    let power = s.model.deform_fitting_power();
    for (fit, rep) in fwd.regularisers() {
        let f = s.gpu.read::<f32>(&fit).unwrap()[0] as f64;
        let p = s.gpu.read::<f32>(&rep).unwrap()[0] as f64;
        loss += power * (2.0 * f + 0.5 * p);
    }
    loss
}

/// The gradient of `name` from the last backward pass.
fn grad_of(s: &Setup, name: &str) -> Vec<f32> {
    s.gpu
        .read::<f32>(s.model.params().grad(name).unwrap())
        .unwrap()
}

/// The Euclidean norm of `v`, in f64.
fn norm(v: &[f32]) -> f64 {
    v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt()
}

/// The gradient of `name` from the last backward pass, at its largest entry: `(index, value)`.
fn largest_entry(s: &Setup, name: &str) -> (usize, f32) {
    let g = grad_of(s, name);
    let (i, &v) = g
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        .unwrap();
    (i, v)
}

/// Central difference (eps 1e-3) of [`gradient_loss`] at entry `i` of `name` against the
/// backward pass's `analytic` value, with the tolerance of
/// [`whole_network_gradient_matches_finite_differences`].
fn check_entry(s: &Setup, name: &str, i: usize, analytic: f32) {
    let eps = 1e-3f32;
    let t = s.model.params().get(name).unwrap();
    let orig = s.gpu.read::<f32>(t).unwrap();
    let at = |delta: f32| {
        let mut v = orig.clone();
        v[i] += delta;
        s.gpu.write(t, &v).unwrap();
        gradient_loss(s, false)
    };
    let fd = (at(eps) - at(-eps)) / (2.0 * eps as f64);
    s.gpu.write(t, &orig).unwrap();
    let a = analytic as f64;
    let tol = (0.06 * (fd.abs() + a.abs())).max(5e-3);
    assert!(
        (fd - a).abs() <= tol,
        "{name}[{i}]: finite difference {fd}, backward {a} (tol {tol})"
    );
    assert!(a.abs() > 1e-4, "{name}: gradient {a} too small to test");
}

/// Central difference (eps 3e-3) of [`gradient_loss`] along the unit direction of `name`'s
/// whole gradient from the last backward pass, against its norm (within 3%).
fn check_direction(s: &Setup, name: &str) {
    let eps = 3e-3f64;
    let t = s.model.params().get(name).unwrap();
    let g = grad_of(s, name);
    let norm = norm(&g);
    let orig = s.gpu.read::<f32>(t).unwrap();
    let at = |delta: f64| {
        let v: Vec<f32> = orig
            .iter()
            .zip(&g)
            .map(|(o, gi)| o + (delta * f64::from(*gi) / norm) as f32)
            .collect();
        s.gpu.write(t, &v).unwrap();
        gradient_loss(s, false)
    };
    let fd = (at(eps) - at(-eps)) / (2.0 * eps);
    s.gpu.write(t, &orig).unwrap();
    assert!(
        (fd - norm).abs() <= 0.03 * norm,
        "{name}: derivative along the gradient {fd}, |gradient| {norm}"
    );
}

/// Central differences (f32, eps 1e-3) of the whole loss ([`gradient_loss`]) at the
/// largest-gradient entry of tensors spread over the graph, against the backward pass. The
/// tolerance is loose: besides f32 rounding, the fitting loss's nearest neighbour switches
/// inside the interval for the offset weights (the finite difference of the largest one moves
/// by 5% between eps 2.5e-4 and 1e-3).
#[test]
fn whole_network_gradient_matches_finite_differences() {
    let s = setup(4);
    gradient_loss(&s, true);
    let names = [
        "head_softmax.batch_norm.bias",
        "head_mlp.mlp.weight",
        "decoder_blocks.7.mlp.weight",
        "decoder_blocks.1.batch_norm.batch_norm.weight",
        "encoder_blocks.13.unary2.mlp.weight",
        "encoder_blocks.12.unary_shortcut.batch_norm.batch_norm.bias",
        "encoder_blocks.8.KPConv.offset_bias",
        "encoder_blocks.6.KPConv.offset_conv.weights",
        "encoder_blocks.6.KPConv.weights",
        "encoder_blocks.2.KPConv.weights",
        "encoder_blocks.1.unary1.mlp.weight",
        "encoder_blocks.0.KPConv.weights",
    ];
    let picked: Vec<(&str, usize, f32)> = names
        .iter()
        .map(|&n| {
            let (i, v) = largest_entry(&s, n);
            (n, i, v)
        })
        .collect();
    for (name, i, analytic) in picked {
        check_entry(&s, name, i, analytic);
    }
    // Along each tensor's whole gradient g (the unit direction g / |g|) the derivative is |g|:
    // a sum over every entry, far above the f32 loss's noise, so a term missing from a few
    // entries or a wrong scale shows. Tensors behind LeakyReLU kinks and max-pool or nearest-
    // kernel-point switches close to the input (blocks 0, 1 and 6's offset convolution) bend
    // too much over the step for it; they keep the per-entry check above, and blocks 1 and 2
    // have exact CPU backwards. Block 8's offset bias goes through the whole deformable chain
    // (offsets, deformed kernel points, fitting and repulsion).
    let bent = [
        "encoder_blocks.6.KPConv.offset_conv.weights",
        "encoder_blocks.1.unary1.mlp.weight",
        "encoder_blocks.0.KPConv.weights",
    ];
    for name in names.into_iter().filter(|n| !bent.contains(n)) {
        check_direction(&s, name);
    }
}

/// The deform fitting power weighs the regularisers' gradient as it weighs their loss: at 0
/// (the cross-entropy alone) and 0.25 the gradients of the deformable chain (block 8's offset
/// bias along its gradient, block 6's offset convolution and block 9's KPConv at their
/// largest entries) match central differences of that loss, and block 8's offset-bias
/// gradient differs from the one at the reference's 1 by more than the check's tolerance.
#[test]
fn deform_fitting_power_weighs_the_regularisers_gradient() {
    let mut s = setup(4);
    let bias = "encoder_blocks.8.KPConv.offset_bias";
    gradient_loss(&s, true);
    let g1 = grad_of(&s, bias);
    for power in [0.0, 0.25] {
        s.model.set_deform_fitting_power(power).unwrap();
        gradient_loss(&s, true);
        let g = grad_of(&s, bias);
        let diff: Vec<f32> = g.iter().zip(&g1).map(|(a, b)| a - b).collect();
        assert!(
            norm(&diff) > 0.1 * norm(&g1),
            "power {power}: the offset-bias gradient {} is within 10% of power 1's {}",
            norm(&g),
            norm(&g1)
        );
        check_direction(&s, bias);
        for name in [
            "encoder_blocks.6.KPConv.offset_conv.weights",
            "encoder_blocks.9.KPConv.weights",
        ] {
            let (i, v) = largest_entry(&s, name);
            check_entry(&s, name, i, v);
        }
    }
    assert!(s.model.set_deform_fitting_power(-1.0).is_err());
    assert!(s.model.set_deform_fitting_power(f64::NAN).is_err());
}

/// The strided shortcut's max-pool sees each cloud's matrix at the reference's width
/// min(limit, largest count of the cloud): on all-negative features, where a shadow entry
/// turns a maximum into 0, the device's pool over [`Levels`]' matrix equals the reference's
/// per-cloud pool, and at least one row is affected by the narrowing.
#[test]
fn max_pool_uses_each_clouds_own_width() {
    let s = setup_with(5, two_clouds());
    let mut rng = Rng::new(11);
    let mut affected = 0;
    for l in 0..4 {
        let (here, next) = (&s.host.levels[l], &s.host.levels[l + 1]);
        let pools = here.pools.as_ref().unwrap();
        let c = 3;
        let x: Vec<f32> = (0..here.points.len() * c)
            .map(|_| -0.1 - rng.f32())
            .collect();
        let xt = s.gpu.upload(&x, &[here.points.len(), c]).unwrap();
        let y = s.gpu.empty(&[next.points.len(), c], DType::F32).unwrap();
        let lv = s.levels.level(l);
        let mut r = s.gpu.recorder("pool");
        aegis::ops::pool::max_pool(
            &mut r,
            &xt,
            lv.pool_max.as_ref().unwrap(),
            lv.pool_stride,
            &y,
        )
        .unwrap();
        r.submit().unwrap();
        let got = s.gpu.read::<f32>(&y).unwrap();
        let (want, _) = max_pool_clouds(&f64s(&x), c, &narrow(pools, &next.lengths));
        assert_eq!(got, f32s(&want), "level {l}");
        // Rows the full-width matrix would clip at 0 but the reference does not.
        let full = max_pool_fwd(&f64s(&x), c, &pools.index, pools.stride).y;
        affected += full.iter().zip(&want).filter(|(a, b)| a != b).count();
    }
    assert!(
        affected > 0,
        "no row differs between the two widths: the test sees nothing"
    );
}
