//! `aegis train`: stage 1 (semantic segmentation of KP-FCNN) or stage 2 (the place-recognition
//! head on the frozen encoder) on a ScanNetPR root, into a run folder with `log.jsonl`,
//! `model.safetensors` and a checkpoint that `--resume` continues from.

use std::path::PathBuf;

use aegis::data::augment::Augmentation;
use aegis::model::Preset;
use aegis::train::stage1::{self, Stage1Config};
use anyhow::{bail, Context};

use crate::device::AdapterArgs;

/// Train stage 1 (segmentation) or stage 2 (place recognition) of AEGIS-Net.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// 1: KP-FCNN semantic segmentation (SGD); 2: the attention head on the frozen encoder.
    #[arg(long)]
    pub stage: u8,
    /// ScanNetPR root (the train split trains, the val split validates).
    #[arg(long)]
    pub data: PathBuf,
    /// Model size: "paper" or "tiny". Default: the preset that --init's weights (or a resumed
    /// run's checkpoint) record, else paper.
    #[arg(long)]
    pub preset: Option<Preset>,
    /// Run folder: log.jsonl, model.safetensors, checkpoint.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Total epochs (a resumed run counts the epochs already done). Default: stage 1 one epoch
    /// (a first try: KPConv's own runs train hundreds), stage 2 the paper's 20 (SPEC.md 5).
    #[arg(long)]
    pub epochs: Option<u64>,
    /// Stage 1: clouds per batch.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Initial weights (safetensors); default: a fresh initialisation from --seed.
    #[arg(long, value_name = "W")]
    pub init: Option<PathBuf>,
    /// Continue from the run folder's checkpoint (a new run when there is none).
    #[arg(long)]
    pub resume: bool,
    /// Neighbour limits per level, "a,b,c,d,e"; default: the calibration beside the data, else
    /// one made now on a sample of the training clouds (and saved beside the data).
    #[arg(long, value_name = "A,B,C,D,E", value_delimiter = ',')]
    pub limits: Option<Vec<usize>>,
    /// Also write a checkpoint every this many steps (one is always written per epoch).
    #[arg(long, value_name = "S", value_parser = crate::at_least_one::<u64>)]
    pub checkpoint_every: Option<u64>,
    /// Seed of the initialisation, the data order and the point caps.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Points per cloud at most (seeded random subsampling); default: the preset's cap.
    #[arg(long, value_name = "N")]
    pub max_points: Option<usize>,
    /// Stage 1: validate on at most this many clouds of the val split per epoch; default: all.
    #[arg(long, value_name = "N")]
    pub val_clouds: Option<usize>,
    /// Stage 2: train the "w/o attention" head (the paper's ablation) instead.
    #[arg(long)]
    pub no_attention: bool,
    /// Stage 1: train the no-colour model (input features [1] instead of [1, r, g, b]).
    #[arg(long)]
    pub no_colour: bool,
    /// Stage 2: the rule for the other negative n*: `paper` (a room different from the anchor's
    /// and every negative's) or `reference` (the authors' code: the anchor's own room).
    #[arg(long, default_value = "paper")]
    pub other_negative: aegis::train::stage2::OtherNegative,
    /// Stage 2: tuples per epoch at most (default: one per anchor).
    #[arg(long, value_name = "N", value_parser = crate::at_least_one::<usize>)]
    pub max_tuples: Option<usize>,
    /// Initial learning rate: stage 1's SGD (default: the paper's 1e-2, x 0.1^(1/150) per
    /// epoch), stage 2's Adam (default: the paper's 1e-4, x 0.9 per epoch).
    #[arg(long, value_name = "LR")]
    pub lr: Option<f64>,
    /// Stage 1: weigh each class's cross-entropy by f^-POWER, f its share of the training
    /// split's labelled points (0, the paper's: unweighted; 0.5: inverse square root of the
    /// frequency, which lifts the classes that walls and floor drown out).
    #[arg(long, value_name = "POWER", default_value_t = 0.0)]
    pub class_weights: f64,
    /// Stage 1: train on the clouds as they are, without KPConv's augmentation (a turn about
    /// the vertical axis, per-axis scales in [0.9, 1.1), a mirror of x, 1 mm of jitter).
    #[arg(long)]
    pub no_augment: bool,
    /// Stage 1: weight of the deformable blocks' fitting and repulsion regularisers in the
    /// loss (KPConv's deform_fitting_power; 1, the reference's, by default; 0: the offsets
    /// follow the cross-entropy alone). On clouds of a few hundred points they are several
    /// times the cross-entropy.
    #[arg(long, value_name = "P", default_value_t = aegis::model::kpfcnn::DEFORM_FITTING_POWER)]
    pub deform_fitting_power: f64,
    /// Stage 2: start NetVLAD from k-means centres of the untrained head's tokens (the NetVLAD
    /// paper's initialisation) instead of the reference's random centres.
    #[arg(long)]
    pub netvlad_kmeans: bool,
    /// Stage 2: hard-negative mining. N of each tuple's 6 other-room negatives (at most 6) are
    /// the training clouds nearest the anchor under the head as it stood at the start of the
    /// epoch, whose descriptors of the whole training split are computed then (one inference
    /// pass per cloud and epoch); the rest are drawn at random. With --tuple-batch B > 1 they
    /// are the batch's clouds nearest the anchor, each batch gathering anchors near one
    /// another. Default 0: all at random, as the paper.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub hard_negatives: usize,
    /// Stage 2: tuples per step. 1 (the paper's): a step is one tuple of 10 clouds. B > 1: a
    /// step is B anchors whose tuples draw their other-room negatives and n* from one another's
    /// clouds, each cloud through the head once, the step following the mean loss: about 4
    /// head passes a tuple instead of 10. With --hard-negatives, each batch gathers anchors
    /// near one another and the mined negatives are the batch's nearest clouds.
    #[arg(long, value_name = "B", default_value_t = 1)]
    pub tuple_batch: usize,
    /// Stage 2: each training step keeps this share of each cloud's tokens (a fresh random
    /// draw per step, an augmentation; the attention's cost falls with its square); default 1
    /// (the paper's): all of them.
    #[arg(long, value_name = "F", default_value_t = 1.0)]
    pub token_keep: f32,
    /// Stage 2: the tuple loss. `lazy` (the paper's): each margin term takes the tuple's
    /// hardest negative. `mean` (PointNetVLAD's non-lazy quadruplet loss): the mean of the
    /// terms over the negatives, which does not reward pulling all descriptors together while
    /// they cannot yet tell positives from negatives.
    #[arg(long, default_value = "lazy")]
    pub loss: aegis::cpu::loss::Quadruplet,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

/// Runs `aegis train`.
pub fn run(args: &Args) -> anyhow::Result<()> {
    if let Some(lr) = args.lr {
        if !(lr.is_finite() && lr > 0.0) {
            bail!("--lr {lr}: the learning rate must be a positive number");
        }
    }
    other_stage_flags(args)?;
    if matches!(args.stage, 1 | 2) {
        crate::note_shared_scenes(&args.data, aegis::data::Split::Train);
    }
    match args.stage {
        1 => stage1_entry(args),
        2 => stage2_entry(args),
        s => bail!("--stage {s}: there are two stages, 1 (segmentation) and 2 (place recognition)"),
    }
}

/// The preset to train: `--preset`, else the one that a resumed run's checkpoint or the
/// `--init` weights record, else paper. A `--preset` that a file contradicts is an error
/// naming the file (not a wall of tensor shapes later).
fn preset(args: &Args) -> anyhow::Result<Preset> {
    let checkpoint = args.out.join(aegis::train::CHECKPOINT_FILE);
    let resumed = (args.resume && checkpoint.is_file()).then_some(checkpoint);
    let mut recorded = None;
    for path in resumed.iter().chain(args.init.iter()) {
        let own = aegis::model::Weights::read_meta(path)?.preset;
        if own.is_some() {
            Preset::of_weights(own, args.preset).with_context(|| format!("{}", path.display()))?;
            recorded = recorded.or(own);
        }
    }
    Ok(args.preset.or(recorded).unwrap_or(Preset::Paper))
}

/// "1 epoch", "3 epochs".
fn epochs(n: usize) -> String {
    format!("{n} epoch{}", if n == 1 { "" } else { "s" })
}

/// `--epochs` of a stage-1 run that does not say.
const STAGE1_EPOCHS: u64 = 1;

fn stage1_entry(args: &Args) -> anyhow::Result<()> {
    let gpu = args.adapter.open()?;
    let cfg = Stage1Config {
        epochs: args.epochs.unwrap_or(STAGE1_EPOCHS),
        batch: args.batch,
        init: args.init.clone(),
        resume: args.resume,
        limits: crate::pyramid::limits_arg(args.limits.as_deref())?,
        checkpoint_every: args.checkpoint_every,
        seed: args.seed,
        max_points: args.max_points,
        val_clouds: args.val_clouds,
        progress: true,
        lr: args.lr.unwrap_or(aegis::train::stage1::trainer::BASE_LR),
        class_weight_power: args.class_weights,
        deform_fitting_power: args.deform_fitting_power,
        augment: if args.no_augment {
            Augmentation::NONE
        } else {
            Augmentation::KPCONV
        },
        colour: !args.no_colour,
        ..Stage1Config::new(&args.data, preset(args)?, &args.out)
    };

    eprintln!(
        "stage 1: preset {}, {}, batch {}, on {}",
        cfg.preset,
        epochs(cfg.epochs as usize),
        cfg.batch,
        gpu.adapter().name
    );
    let records = stage1::run(&gpu, &cfg)
        .with_context(|| format!("stage-1 training into {}", args.out.display()))?;
    match records.last() {
        Some(r) if r.val_accuracy.is_finite() => eprintln!(
            "done: epoch {}, val accuracy {:.1}%, val mIoU {:.1}%; weights in {}",
            r.epoch,
            100.0 * r.val_accuracy,
            100.0 * r.val_miou,
            args.out.join(aegis::train::MODEL_FILE).display()
        ),
        Some(r) => eprintln!(
            "done: epoch {}, no validation ({}); weights in {}",
            r.epoch,
            if cfg.val_clouds == Some(0) {
                "--val-clouds 0"
            } else {
                "the val split has no labelled point"
            },
            args.out.join(aegis::train::MODEL_FILE).display()
        ),
        None => {
            match aegis::train::Checkpoint::load(&args.out.join(aegis::train::CHECKPOINT_FILE)) {
                Ok(c) => eprintln!(
                    "nothing to do: the run in {} has done {} (asked --epochs {})",
                    args.out.display(),
                    epochs(c.epoch as usize),
                    cfg.epochs
                ),
                Err(_) => eprintln!(
                    "nothing to do: --epochs {} trains nothing; no run was started in {}",
                    cfg.epochs,
                    args.out.display()
                ),
            }
        }
    }
    Ok(())
}

/// Refuses a flag of the other stage (one set away from its default), which would otherwise
/// be ignored without a word.
fn other_stage_flags(args: &Args) -> anyhow::Result<()> {
    let (other, given) = match args.stage {
        1 => (
            2,
            [
                ("--no-attention", args.no_attention),
                (
                    "--other-negative",
                    args.other_negative != Default::default(),
                ),
                ("--max-tuples", args.max_tuples.is_some()),
                ("--netvlad-kmeans", args.netvlad_kmeans),
                ("--hard-negatives", args.hard_negatives != 0),
                ("--tuple-batch", args.tuple_batch != 1),
                ("--token-keep", args.token_keep != 1.0),
                ("--loss", args.loss != Default::default()),
            ]
            .to_vec(),
        ),
        2 => (
            1,
            [
                ("--class-weights", args.class_weights != 0.0),
                ("--no-augment", args.no_augment),
                (
                    "--deform-fitting-power",
                    args.deform_fitting_power != aegis::model::kpfcnn::DEFORM_FITTING_POWER,
                ),
                ("--val-clouds", args.val_clouds.is_some()),
                ("--batch", args.batch != 4),
                ("--no-colour", args.no_colour),
            ]
            .to_vec(),
        ),
        _ => return Ok(()),
    };
    let named: Vec<&str> = given
        .iter()
        .filter(|(_, on)| *on)
        .map(|(f, _)| *f)
        .collect();
    if !named.is_empty() {
        bail!(
            "{} applies to stage {other} only, not to --stage {}",
            named.join(", "),
            args.stage
        );
    }
    Ok(())
}

/// Stage 2: the head on the frozen encoder of `--init` (SPEC.md 5).
fn stage2_entry(args: &Args) -> anyhow::Result<()> {
    let gpu = args.adapter.open()?;
    let init = args
        .init
        .clone()
        .context("stage 2 needs --init STAGE1.safetensors: the trained encoder")?;
    let opts = aegis::train::stage2::Stage2Options {
        preset: preset(args)?,
        epochs: args
            .epochs
            .map_or(aegis::train::stage2::DEFAULT_EPOCHS, |e| e as usize),
        resume: args.resume,
        seed: args.seed,
        limits: crate::pyramid::limits_arg(args.limits.as_deref())?,
        max_points: args.max_points,
        checkpoint_every: args.checkpoint_every,
        attention: !args.no_attention,
        other_negative: args.other_negative,
        max_tuples: args.max_tuples,
        netvlad_kmeans: args.netvlad_kmeans,
        hard_negatives: args.hard_negatives,
        tuple_batch: args.tuple_batch,
        token_keep: args.token_keep,
        loss: args.loss,
        ..aegis::train::stage2::Stage2Options::new(args.data.clone(), init, args.out.clone())
    };
    let opts = aegis::train::stage2::Stage2Options {
        lr: args.lr.unwrap_or(opts.lr),
        ..opts
    };
    eprintln!(
        "stage 2: preset {}, {}, on {}",
        opts.preset,
        epochs(opts.epochs),
        gpu.adapter().name
    );
    let report = aegis::train::stage2::run(&gpu, &opts)?;
    if let Some(last) = report.epochs.last() {
        if last.epoch > opts.epochs {
            eprintln!(
                "nothing to do: the run in {} has done {} (asked --epochs {})",
                args.out.display(),
                epochs(last.epoch),
                opts.epochs
            );
        }
        eprintln!(
            "epoch {}: val recall@1 {:.2} %; model: {}",
            last.epoch,
            last.val_recall1,
            report.model.display()
        );
    }
    Ok(())
}
