//! `aegis features`: the stage-2 inputs of one cloud, computed by the KP-FCNN encoder in
//! inference mode: the taps F2, F4, F5 (outputs of blocks 4, 10 and 13) and their points P2,
//! P4, P5, written to a safetensors file.

use std::path::PathBuf;
use std::time::Instant;

use aegis::data::{read_ply, ReadOptions};
use aegis::model::kpfcnn::{input_features, Kpfcnn, Mode};
use aegis::model::{ModelConfig, Preset, Weights};
use aegis::ops::pyramid::{build, level0, PyramidConfig};
use aegis::Tensor;
use anyhow::Context;

use crate::device::AdapterArgs;

/// Write the encoder taps F2, F4, F5 and their points P2, P4, P5 of one cloud.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model weights (safetensors with at least the encoder's tensors).
    #[arg(long)]
    pub weights: PathBuf,
    /// Input cloud (PLY: x y z, optional red green blue).
    #[arg(long)]
    pub input: PathBuf,
    /// Neighbour limits "a,b,c,d,e"; default: the limits stored with the weights, else none.
    #[arg(long, value_name = "A,B,C,D,E", value_delimiter = ',')]
    pub limits: Option<Vec<usize>>,
    /// Model size, when the weights do not record it.
    #[arg(long)]
    pub preset: Option<Preset>,
    /// Seed of the point cap's random subsampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file (safetensors), written atomically.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

/// The first `rows * cols` values of `t` as an `[rows, cols]` tensor of `out`.
fn put(
    gpu: &aegis::Gpu,
    out: &mut Weights,
    name: &str,
    t: &Tensor,
    rows: usize,
    cols: usize,
) -> anyhow::Result<()> {
    let mut v: Vec<f32> = gpu.read(t)?;
    v.truncate(rows * cols);
    out.insert(name, vec![rows, cols], v)?;
    Ok(())
}

/// Runs `aegis features`.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let start = Instant::now();
    let read = crate::extract::canonical([&args.input, &args.weights]);
    if let Some((_, out)) = crate::extract::overwritten(&[("--out", &args.out)], &read) {
        anyhow::bail!(
            "--out {} is the input cloud or the weights: writing it would destroy them; give \
             the output another name",
            out.display()
        );
    }
    let weights = Weights::load(&args.weights)?;
    let preset = Preset::of_weights(weights.meta.preset, args.preset)
        .with_context(|| args.weights.display().to_string())?;
    // The cap the weights were trained at (the demo's 600), as extract and eval apply it.
    let cfg = ModelConfig::new(preset).describing_with(&weights)?;
    let limits = crate::pyramid::limits_arg(args.limits.as_deref())?.or(weights.meta.limits);
    let cloud = read_ply(&args.input, &ReadOptions::default())?;
    let gpu = args.adapter.open()?;
    let model = Kpfcnn::new(&gpu, &cfg, &weights)
        .with_context(|| format!("loading {}", args.weights.display()))?;
    let pcfg = PyramidConfig {
        limits,
        max_points: Some(cfg.max_points),
        seed: args.seed,
        ..PyramidConfig::default()
    };
    let l0 = level0(&gpu, std::slice::from_ref(&cloud), &pcfg)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let pyramid = build(&gpu, &l0, &pcfg)?;
    if cfg.in_features > 1 && cloud.colors.is_none() {
        eprintln!(
            "note: {}: {}",
            args.input.display(),
            crate::extract::COLOURLESS
        );
    }
    let features = input_features(&gpu, &l0, cfg.in_features)?;
    let mut r = gpu.recorder("features");
    let taps = model.forward_encoder(&mut r, &pyramid, &features, Mode::Eval)?;
    r.submit()?;
    let mut out = Weights::new();
    let [w2, w4, w5] = cfg.tap_widths();
    put(&gpu, &mut out, "F2", &taps.f2, taps.n2, w2)?;
    put(&gpu, &mut out, "F4", &taps.f4, taps.n4, w4)?;
    put(&gpu, &mut out, "F5", &taps.f5, taps.n5, w5)?;
    put(&gpu, &mut out, "P2", &taps.p2, taps.n2, 3)?;
    put(&gpu, &mut out, "P4", &taps.p4, taps.n4, 3)?;
    put(&gpu, &mut out, "P5", &taps.p5, taps.n5, 3)?;
    out.meta.preset = Some(preset);
    out.meta.limits = Some(pyramid.limits);
    out.meta.max_points = Some(cfg.max_points);
    out.meta
        .extra
        .insert("aegis.input".into(), args.input.display().to_string());
    out.save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!(
        "wrote {}: F2 {}x{w2}, F4 {}x{w4}, F5 {}x{w5} from {} points ({:.2} s)",
        args.out.display(),
        taps.n2,
        taps.n4,
        taps.n5,
        l0[0].len(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
