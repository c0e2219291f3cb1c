//! `aegis init`: writes freshly initialised weights for the whole model (KP-FCNN encoder,
//! decoder and segmentation head, and the place-recognition head) to one safetensors file.

use aegis::model::{init_model, keys::trainable_params, model_keys, ModelConfig, Preset};
use anyhow::Context;
use std::path::PathBuf;
use std::time::Instant;

/// Write freshly initialised weights (seeded) for the whole model.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model size: "paper" (the published model) or "tiny" (trains in minutes on a CPU).
    #[arg(long)]
    pub preset: Preset,
    /// Output weights file (safetensors), written atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Random seed; the same seed writes the same weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Use the "w/o attention" head of the paper's ablation (PRNet) instead of TransPRNet.
    #[arg(long)]
    pub no_attention: bool,
    /// The no-colour model: input features [1] instead of [1, r, g, b] (the authors' second
    /// checkpoint; KEYS.md 1.6), e.g. as the --like file of tools/convert_checkpoint.py.
    #[arg(long)]
    pub no_colour: bool,
}

/// Runs `aegis init`.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = ModelConfig::new(args.preset)
        .with_attention(!args.no_attention)
        .with_colour(!args.no_colour);
    cfg.validate()?;
    let start = Instant::now();
    let weights = init_model(&cfg, args.seed);
    weights
        .save(&args.out)
        .with_context(|| format!("writing the initial weights to {}", args.out.display()))?;
    let keys = model_keys(&cfg);
    eprintln!(
        "wrote {}: preset {}, {} head, seed {}, {} tensors, {} trainable parameters ({:.1} s)",
        args.out.display(),
        cfg.preset,
        if cfg.attention {
            "attention"
        } else {
            "w/o attention"
        },
        args.seed,
        keys.len(),
        trainable_params(&keys),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
