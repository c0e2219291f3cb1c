//! Stage 1: semantic segmentation training of KP-FCNN on a ScanNetPR split (SPEC.md 3): SGD
//! (lr 1e-2 decayed by 0.1^(1/150) per epoch, momentum 0.98, weight decay 1e-3, offsets at a
//! tenth of the rate, gradient values clipped at 100) on cross-entropy plus the deformation
//! regularisers (weighed by KPConv's `deform_fitting_power`, 1 by default); a validation pass
//! per epoch; checkpoints that a resumed run continues from bit
//! for bit.
//!
//! Reproducibility: the order of epoch `e` and every batch's point-cap draw come from the
//! epoch generator `Rng::new(seed).fork(e)`, whose state the checkpoint stores; together with
//! the parameters, BN statistics and momentum buffers this is the whole state of a run, so a
//! run resumed from a checkpoint (at an epoch boundary or after `--checkpoint-every` steps)
//! ends with the same weights as an uninterrupted one on the same device.
//!
//! Each training cloud is augmented before its pyramid as KPConv's loaders do
//! ([`Augmentation::KPCONV`]: a turn about the vertical axis, scales, a mirror, jitter), drawn
//! from the batch's seed; validation clouds are not. Not done (the reference does): dropping a
//! cloud's colours.

pub mod metrics;
pub mod trainer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::data::augment::Augmentation;
use crate::data::scannetpr::Split;
use crate::gpu::Gpu;
use crate::model::kpfcnn::DEFORM_FITTING_POWER;
use crate::model::{init_weights, kpfcnn_keys, ModelConfig, Preset, Weights};
use crate::pyramid::{Calibration, LEVELS};
use crate::rng::Rng;
use crate::train::batch::{batches, read_labelled, shuffled, Dataset, Prefetch};
use crate::train::{checkpoint_due, Checkpoint, RunDir};
use crate::{Error, Result};
pub use metrics::Confusion;
pub use trainer::{learning_rate, StepStats, Trainer};

/// Share of neighbourhoods an on-the-fly calibration leaves untouched (KPConv's 90%).
pub const CALIBRATION_RATIO: f64 = 0.9;
/// Mixed into a batch's seed for its augmentation draws, so that they are not the point cap's.
const AUGMENT_STREAM: u64 = 0x6175_676d_656e_7421;
/// Training clouds an on-the-fly calibration measures at most.
pub const CALIBRATION_CLOUDS: usize = 64;

/// The error for a `--deform-fitting-power` that is not a finite weight `>= 0` (told before
/// any work, by `aegis train` and `aegis demo`).
pub fn check_deform_fitting_power(power: f64) -> Result<()> {
    if power.is_finite() && power >= 0.0 {
        return Ok(());
    }
    Err(Error::Invalid(format!(
        "--deform-fitting-power must be finite and >= 0, got {power}"
    )))
}

/// What a stage-1 run does.
#[derive(Clone, Debug)]
pub struct Stage1Config {
    /// ScanNetPR root (train split for training, val split for validation).
    pub data: PathBuf,
    /// Model size.
    pub preset: Preset,
    /// Run folder.
    pub out: PathBuf,
    /// Total epochs (a resumed run counts the ones already done).
    pub epochs: u64,
    /// Clouds per batch.
    pub batch: usize,
    /// SGD learning rate of the first epoch (the paper's [`trainer::BASE_LR`]; decayed by
    /// 0.1^(1/150) per epoch, offsets at a tenth).
    pub lr: f64,
    /// Class weighting of the cross-entropy: each class weighs `f^-power`, `f` its share of
    /// the training split's labelled points ([`balanced_class_weights`]); 0 (the paper's): no
    /// weighting, 0.5: the inverse square root of the frequency.
    pub class_weight_power: f64,
    /// What each training cloud is augmented by ([`Augmentation::NONE`]: nothing).
    pub augment: Augmentation,
    /// Weight of the deformation regularisers in the loss (KPConv's `deform_fitting_power`;
    /// [`DEFORM_FITTING_POWER`], the reference's 1, by default). Small clouds have few points
    /// near the kernel points of the coarse levels, so there the regularisers are several
    /// times the cross-entropy (BENCHMARKS.md, "The deformation regularisers at the demo's
    /// budget").
    pub deform_fitting_power: f64,
    /// Initial weights (KP-FCNN tensors; more are ignored); `None`: a fresh seeded init.
    pub init: Option<PathBuf>,
    /// Continue from `RUN/checkpoint.safetensors` when there is one.
    pub resume: bool,
    /// Neighbour limits; `None`: the calibration beside the data, else one made now.
    pub limits: Option<[usize; LEVELS]>,
    /// Also checkpoint every this many steps.
    pub checkpoint_every: Option<u64>,
    /// Seed of the initialisation, the data order and the point caps.
    pub seed: u64,
    /// Points per cloud at most; `None`: the preset's cap.
    pub max_points: Option<usize>,
    /// Validation clouds at most (the first ones of the val split); `None`: all.
    pub val_clouds: Option<usize>,
    /// Stop after this many steps in total, as if killed (checkpoints as usual): for tests of
    /// resumption.
    pub stop_after: Option<u64>,
    /// Draw a progress bar.
    pub progress: bool,
    /// Colour input features ([1, r, g, b]); `false`: the no-colour model ([1]). Weights a run
    /// starts from (--init, or its checkpoint) say which themselves.
    pub colour: bool,
}

impl Stage1Config {
    /// Defaults for `data`, `preset`, `out`: one epoch, batch 4, KPConv's augmentation, fresh
    /// weights, seed 0.
    pub fn new(data: impl Into<PathBuf>, preset: Preset, out: impl Into<PathBuf>) -> Self {
        Stage1Config {
            data: data.into(),
            preset,
            out: out.into(),
            epochs: 1,
            batch: 4,
            lr: trainer::BASE_LR,
            class_weight_power: 0.0,
            augment: Augmentation::KPCONV,
            deform_fitting_power: DEFORM_FITTING_POWER,
            init: None,
            resume: false,
            limits: None,
            checkpoint_every: None,
            seed: 0,
            max_points: None,
            val_clouds: None,
            stop_after: None,
            progress: false,
            colour: true,
        }
    }
}

/// One epoch's line of `log.jsonl`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochRecord {
    /// Completed epochs (1 for the first).
    pub epoch: u64,
    /// Mean training loss over the epoch's steps.
    pub loss: f64,
    /// Its cross-entropy part (the rest is the deformable blocks' fitting and repulsion
    /// regularisers, times the deform fitting power).
    #[serde(default)]
    pub cross_entropy: f64,
    /// Training accuracy over the epoch (training mode, before each update).
    pub train_accuracy: f64,
    /// Validation overall accuracy (inference mode); NaN (null) without validation clouds.
    pub val_accuracy: f64,
    /// Validation mIoU over the classes present.
    pub val_miou: f64,
    /// Learning rate of the epoch.
    pub lr: f64,
    /// Optimiser steps so far.
    pub steps: u64,
    /// Wall time of the epoch (training and validation).
    pub seconds: f64,
}

/// Running sums of the current epoch (kept in mid-epoch checkpoints).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct EpochSums {
    batches_done: usize,
    loss: f64,
    cross_entropy: f64,
    correct: u64,
    labelled: u64,
    seconds: f64,
}

impl EpochSums {
    fn to_extra(self, out: &mut BTreeMap<String, String>) {
        out.insert("batches_done".into(), self.batches_done.to_string());
        // f64 bits, so a resumed epoch's mean is the uninterrupted one's.
        out.insert("loss_sum".into(), format!("{:016x}", self.loss.to_bits()));
        out.insert(
            "cross_entropy_sum".into(),
            format!("{:016x}", self.cross_entropy.to_bits()),
        );
        out.insert("correct".into(), self.correct.to_string());
        out.insert("labelled".into(), self.labelled.to_string());
        out.insert("seconds".into(), format!("{:016x}", self.seconds.to_bits()));
    }

    fn from_extra(path: &Path, m: &BTreeMap<String, String>) -> Result<EpochSums> {
        let get = |k: &str| {
            m.get(k)
                .ok_or_else(|| Error::checkpoint(path, format!("no {k} in the checkpoint")))
        };
        let bad = |k: &str| Error::checkpoint(path, format!("unreadable {k}"));
        let bits = |k: &str| -> Result<f64> {
            u64::from_str_radix(get(k)?, 16)
                .map(f64::from_bits)
                .map_err(|_| bad(k))
        };
        let bits_or_zero = |k: &str| {
            if m.contains_key(k) {
                bits(k)
            } else {
                Ok(0.0)
            }
        };
        Ok(EpochSums {
            batches_done: get("batches_done")?
                .parse()
                .map_err(|_| bad("batches_done"))?,
            loss: bits("loss_sum")?,
            // Checkpoints from before the split into cross-entropy and regularisers lack it.
            cross_entropy: bits_or_zero("cross_entropy_sum")?,
            correct: get("correct")?.parse().map_err(|_| bad("correct"))?,
            labelled: get("labelled")?.parse().map_err(|_| bad("labelled"))?,
            seconds: bits("seconds")?,
        })
    }
}

/// A point cap as a message says it.
fn cap_text(cap: Option<usize>) -> String {
    cap.map_or("no point cap".into(), |c| format!("a cap of {c} points"))
}

/// Where a run starts: weights, optimiser state, position and the epoch generator.
struct Start {
    weights: Weights,
    optimizer: Option<Weights>,
    epoch: u64,
    step: u64,
    rng: [u64; 4],
    sums: EpochSums,
}

/// The epoch generator's starting state.
fn epoch_rng(seed: u64, epoch: u64) -> [u64; 4] {
    Rng::new(seed).fork(epoch).state()
}

/// What else a checkpoint records of its run and a resume must match: the learning rate,
/// the point cap and the training clouds (a fingerprint of their ids). Checkpoints from
/// before these were kept are not checked for them.
type RunKey = [(&'static str, String); 3];

fn run_key(cfg: &Stage1Config, max_points: Option<usize>, train: &Dataset) -> RunKey {
    [
        ("lr", cfg.lr.to_string()),
        (
            "max_points",
            max_points.map_or("none".into(), |c| c.to_string()),
        ),
        (
            "data",
            super::fingerprint(train.ids.iter().map(String::as_str)),
        ),
    ]
}

/// Checks that a checkpoint belongs to this configuration.
fn check_resumable(path: &Path, ck: &Checkpoint, cfg: &Stage1Config, key: &RunKey) -> Result<()> {
    if ck.extra.keys().any(|k| k.starts_with("stage2.")) {
        return Err(Error::checkpoint(
            path,
            "it is a stage-2 checkpoint: resume that run with --stage 2, or give stage 1 \
             another --out",
        ));
    }
    let mut problems = super::preset_problems(ck, cfg.preset);
    // (key, asked value, value of a checkpoint written before the key existed)
    for (key, want, absent) in [
        ("seed", cfg.seed.to_string(), None),
        ("batch", cfg.batch.to_string(), None),
        // Checkpoints from before class weighting trained unweighted.
        (
            "class_weight_power",
            cfg.class_weight_power.to_string(),
            Some(0.0f64.to_string()),
        ),
        // Checkpoints from before augmentation trained without it.
        (
            "augment",
            format!("{:?}", cfg.augment),
            Some(format!("{:?}", Augmentation::NONE)),
        ),
        // Checkpoints from before the option weighed the regularisers by 1.
        (
            "deform_fitting_power",
            cfg.deform_fitting_power.to_string(),
            Some(DEFORM_FITTING_POWER.to_string()),
        ),
    ] {
        let got = ck.extra.get(key).cloned().or(absent);
        if got.as_ref() != Some(&want) {
            // Augmentation settings are kept as their Debug text: say on or off instead.
            let say = |v: &str| match key {
                "augment" if v == format!("{:?}", Augmentation::NONE) => "off".to_string(),
                "augment" => "on".to_string(),
                _ => v.to_string(),
            };
            let had = got.as_deref().map_or("none".into(), say);
            problems.push(format!("{key} {had} (asked: {})", say(&want)));
        }
    }
    if let (Some(l), Some(m)) = (cfg.limits, ck.model.meta.limits) {
        if l != m {
            problems.push(format!("limits {m:?} (asked: {l:?})"));
        }
    }
    problems.extend(super::key_problems(ck, key, |k| match k {
        "lr" => "--lr",
        "max_points" => "--max-points",
        _ => "training clouds",
    }));
    super::same_run(path, &problems)
}

/// Fresh or `--init` weights of the KP-FCNN.
fn initial_weights(model: &ModelConfig, cfg: &Stage1Config) -> Result<Weights> {
    let keys = kpfcnn_keys(model);
    let mut w = match &cfg.init {
        Some(path) => {
            let mut w = Weights::load_subset(path, &keys)?;
            // A checkpoint given as --init: its position and settings are not the model's.
            w.meta
                .extra
                .retain(|k, _| !k.starts_with(super::CHECKPOINT_META_PREFIX));
            if let Some(p) = w.meta.preset.filter(|&p| p != cfg.preset) {
                return Err(Error::checkpoint(
                    path,
                    format!("written for preset {p}, not {}", cfg.preset),
                ));
            }
            w
        }
        None => {
            let mut w = init_weights(&keys, cfg.seed);
            w.meta.seed = Some(cfg.seed);
            w
        }
    };
    w.meta.preset = Some(cfg.preset);
    w.meta.attention = None;
    Ok(w)
}

fn start(run: &RunDir, model: &ModelConfig, cfg: &Stage1Config, key: &RunKey) -> Result<Start> {
    let path = run.checkpoint_path();
    if cfg.resume && path.exists() {
        let ck = Checkpoint::load(&path)?;
        check_resumable(&path, &ck, cfg, key)?;
        // A damaged tensor header is named here, with the file, not later as weights the
        // model cannot use.
        ck.model.check(&path, &kpfcnn_keys(model), false)?;
        let sums = EpochSums::from_extra(&path, &ck.extra)?;
        // Epoch lines past the checkpoint were written by the killed run; they come again.
        let done = ck.epoch;
        run.retain_log(|l| l["epoch"].as_u64().is_some_and(|e| e <= done))?;
        return Ok(Start {
            weights: ck.model,
            optimizer: Some(ck.optimizer),
            epoch: ck.epoch,
            step: ck.step,
            rng: ck.rng,
            sums,
        });
    }
    if cfg.resume {
        eprintln!(
            "no checkpoint in {}: starting a new run",
            run.path().display()
        );
    }
    run.retain_log(|_| false)?;
    Ok(Start {
        weights: initial_weights(model, cfg)?,
        optimizer: None,
        epoch: 0,
        step: 0,
        rng: epoch_rng(cfg.seed, 0),
        sums: EpochSums::default(),
    })
}

/// Neighbour limits: asked for, stored in resumed weights, calibrated beside the data (with the
/// same point cap), or calibrated now on a sample of the training clouds (saved beside the data
/// unless a calibration for another cap is there).
pub fn resolve_limits(
    gpu: &Gpu,
    data: &Path,
    train: &Dataset,
    asked: Option<[usize; LEVELS]>,
    stored: Option<[usize; LEVELS]>,
    max_points: Option<usize>,
    seed: u64,
) -> Result<[usize; LEVELS]> {
    if let Some(l) = asked.or(stored) {
        return Ok(l);
    }
    let existing = Calibration::load(data)?;
    match &existing {
        Some(c) if c.max_points == max_points => return Ok(c.limits),
        Some(c) => eprintln!(
            "the calibration beside the data was made with {}, this run with {}: \
             calibrating anew (the file is kept)",
            cap_text(c.max_points),
            cap_text(max_points)
        ),
        None => {}
    }
    let picked = Rng::new(seed).sample_indices(train.len(), CALIBRATION_CLOUDS.min(train.len()));
    let paths: Vec<PathBuf> = picked.iter().map(|&i| train.paths[i].clone()).collect();
    let cal = Calibration::measure(
        gpu,
        &paths,
        max_points,
        seed,
        CALIBRATION_RATIO,
        &mut |_| {},
    )?;
    if existing.is_some() {
        eprintln!("calibrated neighbour limits {:?}", cal.limits);
        return Ok(cal.limits);
    }
    match cal.save(data) {
        Ok(p) => eprintln!(
            "calibrated neighbour limits {:?} -> {}",
            cal.limits,
            p.display()
        ),
        Err(e) => eprintln!(
            "calibrated neighbour limits {:?} (not saved: {e})",
            cal.limits
        ),
    }
    Ok(cal.limits)
}

/// Inference-mode accuracy and mIoU of `trainer`'s model on `data` (first `limit` clouds).
pub fn validate(
    trainer: &Trainer<'_>,
    data: &Dataset,
    batch: usize,
    limit: Option<usize>,
    seed: u64,
) -> Result<Confusion> {
    let mut confusion = Confusion::new(trainer.model().config().classes);
    let n = limit.map_or(data.len(), |l| l.min(data.len()));
    let order: Vec<usize> = (0..n).collect();
    let groups = batches(&order, batch);
    let files: Vec<Vec<PathBuf>> = groups.iter().map(|b| data.select(b)).collect();
    for (i, clouds) in Prefetch::start(files).enumerate() {
        // A fixed seed per batch: every epoch validates on the same capped clouds.
        let (labels, pred) = trainer.predict(&clouds?, seed ^ (i as u64))?;
        confusion.add(&labels, &pred);
    }
    Ok(confusion)
}

/// The progress bar of one epoch (hidden when not asked for or not on a terminal).
fn epoch_bar(
    cfg: &Stage1Config,
    epoch: u64,
    batches: usize,
    done: usize,
) -> indicatif::ProgressBar {
    if !cfg.progress {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(batches as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "epoch {prefix} {bar:30} {pos}/{len} batches {msg} ({eta} left)",
        )
        .expect("valid progress template"),
    );
    bar.set_prefix(format!("{}/{}", epoch + 1, cfg.epochs));
    bar.set_position(done as u64);
    bar
}

/// Training clouds [`class_counts`] reads at most (spread evenly over the split).
pub const CLASS_COUNT_CLOUDS: usize = 256;

/// Labelled points per class over at most `limit` clouds of `data`, spread evenly over it.
pub fn class_counts(data: &Dataset, classes: usize, limit: usize) -> Result<Vec<u64>> {
    let n = data.len();
    let take = n.min(limit.max(1));
    let mut counts = vec![0u64; classes];
    for k in 0..take {
        let i = k * n / take;
        let cloud = read_labelled(&data.paths[i])?;
        for &l in cloud.labels.as_deref().unwrap_or(&[]) {
            if let Ok(c) = usize::try_from(crate::model::nyu40_to_class(l)) {
                if c < classes {
                    counts[c] += 1;
                }
            }
        }
    }
    Ok(counts)
}

/// Class weights `f_c^-power` from per-class counts (`f_c` the class's share of the labelled
/// points; 0 for an absent class), scaled so that the mean weight of a labelled point is 1:
/// `power` 0.5 is the inverse square root of the frequency, 1 the inverse frequency.
pub fn balanced_class_weights(counts: &[u64], power: f64) -> Vec<f32> {
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return vec![1.0; counts.len()];
    }
    let raw: Vec<f64> = counts
        .iter()
        .map(|&n| {
            if n == 0 {
                0.0
            } else {
                (n as f64 / total as f64).powf(-power)
            }
        })
        .collect();
    let mean: f64 = counts
        .iter()
        .zip(&raw)
        .map(|(&n, w)| n as f64 * w)
        .sum::<f64>()
        / total as f64;
    raw.iter().map(|w| (w / mean) as f32).collect()
}

/// The model configuration of a run: the preset, with the input channels of the weights it
/// starts from (its checkpoint when it resumes, else --init), or `cfg.colour`'s for fresh ones.
fn input_config(cfg: &Stage1Config) -> Result<ModelConfig> {
    let fresh = ModelConfig::new(cfg.preset).with_colour(cfg.colour);
    let checkpoint = cfg.out.join(super::CHECKPOINT_FILE);
    let from = if cfg.resume && checkpoint.is_file() {
        Some(checkpoint)
    } else {
        cfg.init.clone()
    };
    let Some(path) = from else {
        return Ok(fresh);
    };
    let w = Weights::load(&path)?;
    let model = fresh
        .clone()
        .with_input_of(&w)
        .map_err(|e| Error::checkpoint(&path, e.to_string()))?;
    if !cfg.colour && model.in_features != fresh.in_features {
        return Err(Error::checkpoint(
            &path,
            "takes colour ([1, r, g, b]) input, but --no-colour asks for the no-colour model",
        ));
    }
    Ok(model)
}

/// Run stage-1 training as `cfg` says; returns the log records of the epochs run now.
pub fn run(gpu: &Gpu, cfg: &Stage1Config) -> Result<Vec<EpochRecord>> {
    let model_cfg = input_config(cfg)?;
    model_cfg.validate()?;
    if cfg.batch == 0 {
        return Err(Error::Invalid("--batch must be at least 1".into()));
    }
    if cfg.max_points == Some(0) {
        return Err(Error::Invalid("--max-points must be at least 1".into()));
    }
    check_deform_fitting_power(cfg.deform_fitting_power)?;
    if !(cfg.class_weight_power.is_finite() && cfg.class_weight_power >= 0.0) {
        return Err(Error::Invalid(format!(
            "--class-weights must be a finite power >= 0, got {}",
            cfg.class_weight_power
        )));
    }
    let max_points = Some(cfg.max_points.unwrap_or(model_cfg.max_points));
    // The run folder first: a bad --out is told before the data set is read.
    let run_dir = RunDir::start(&cfg.out, cfg.resume)?;
    let train = Dataset::open(&cfg.data, Split::Train)?;
    if train.is_empty() {
        return Err(Error::dataset(
            &cfg.data,
            "the train split has no usable cloud",
        ));
    }
    // An unlabelled data set fails on its first cloud, before a calibration is written
    // beside it.
    crate::train::batch::read_labelled(&train.select(&[0])[0])?;
    let val = Dataset::open(&cfg.data, Split::Val)?;
    let key = run_key(cfg, max_points, &train);
    let mut st = start(&run_dir, &model_cfg, cfg, &key)?;
    // Limits that the weights (an --init file) carry were measured at their cap: at another
    // one they would truncate far more (or fewer) neighbourhoods than calibrated.
    let stored = match (st.weights.meta.limits, st.weights.meta.max_points) {
        (Some(_), Some(c)) if Some(c) != max_points => {
            eprintln!(
                "note: the initial weights' neighbour limits were measured with a cap of {c} \
                 points, this run has {}: they are not used",
                cap_text(max_points)
            );
            None
        }
        (stored, _) => stored,
    };
    let limits = resolve_limits(
        gpu, &cfg.data, &train, cfg.limits, stored, max_points, cfg.seed,
    )?;
    st.weights.meta.limits = Some(limits);
    st.weights.meta.max_points = max_points;
    let mut trainer = Trainer::new(gpu, &model_cfg, &st.weights, limits, max_points)?;
    trainer.set_deform_fitting_power(cfg.deform_fitting_power)?;
    if cfg.class_weight_power != 0.0 {
        let counts = class_counts(&train, model_cfg.classes, CLASS_COUNT_CLOUDS)?;
        let w = balanced_class_weights(&counts, cfg.class_weight_power);
        if cfg.progress {
            eprintln!("class weights (power {}): {w:.2?}", cfg.class_weight_power);
        }
        trainer.set_class_weights(Some(&w))?;
    }
    if let Some(opt) = &st.optimizer {
        trainer.restore_optimizer(opt)?;
    }
    let counters = Counters::of(&st.weights, st.step);
    let mut records = Vec::new();
    let mut epoch_state = st.rng;
    let mut sums = st.sums;
    let mut step = st.step;
    for epoch in st.epoch..cfg.epochs {
        let started = Instant::now();
        let mut g = Rng::from_state(epoch_state);
        let order = shuffled(train.len(), &mut g);
        let groups = batches(&order, cfg.batch);
        if sums.batches_done > groups.len() {
            return Err(Error::checkpoint(
                run_dir.checkpoint_path(),
                format!(
                    "records {} batches of epoch {} done, but the epoch has {}: written for \
                     other data",
                    sums.batches_done,
                    epoch + 1,
                    groups.len()
                ),
            ));
        }
        let lr = learning_rate(cfg.lr, epoch);
        let files = groups[sums.batches_done..]
            .iter()
            .map(|b| train.select(b))
            .collect();
        let bar = epoch_bar(cfg, epoch, groups.len(), sums.batches_done);
        let first = sums.batches_done;
        for (k, clouds) in Prefetch::start(files).enumerate() {
            let bi = first + k;
            let t = Instant::now();
            let clouds = clouds?;
            let seed = g.fork(bi as u64).next_u64();
            let clouds = if cfg.augment.is_active() {
                cfg.augment.apply_batch(&clouds, seed ^ AUGMENT_STREAM)
            } else {
                clouds
            };
            let s = trainer.step(&clouds, lr, seed)?;
            step += 1;
            sums.batches_done = bi + 1;
            sums.loss += s.loss;
            sums.cross_entropy += s.cross_entropy;
            sums.correct += s.correct;
            sums.labelled += s.labelled;
            bar.inc(1);
            bar.set_message(format!(
                "loss {:.3} (cross-entropy {:.3}) acc {:.1}% {:.1} clouds/s",
                s.loss,
                s.cross_entropy,
                100.0 * s.accuracy(),
                clouds.len() as f64 / t.elapsed().as_secs_f64()
            ));
            let killed = cfg.stop_after.is_some_and(|n| step >= n);
            if checkpoint_due(step, cfg.checkpoint_every) && sums.batches_done < groups.len() {
                let mut s = sums;
                s.seconds += started.elapsed().as_secs_f64();
                let ck = checkpoint(
                    &trainer,
                    &counters,
                    cfg,
                    &key,
                    (epoch, step),
                    epoch_state,
                    s,
                )?;
                ck.save(&run_dir.checkpoint_path())?;
            }
            if killed {
                bar.abandon();
                return Ok(records);
            }
        }
        bar.finish_and_clear();
        let confusion = validate(&trainer, &val, cfg.batch, cfg.val_clouds, cfg.seed)?;
        let batches_run = sums.batches_done as f64;
        let record = EpochRecord {
            epoch: epoch + 1,
            loss: sums.loss / batches_run,
            cross_entropy: sums.cross_entropy / batches_run,
            train_accuracy: sums.correct as f64 / sums.labelled.max(1) as f64,
            val_accuracy: confusion.accuracy(),
            val_miou: confusion.miou(),
            lr,
            steps: step,
            seconds: sums.seconds + started.elapsed().as_secs_f64(),
        };
        if cfg.progress {
            // An empty val split has no accuracy: say so rather than NaN%.
            let val = if record.val_accuracy.is_finite() {
                format!(
                    "val acc {:.1}%, val mIoU {:.1}%",
                    100.0 * record.val_accuracy,
                    100.0 * record.val_miou
                )
            } else if cfg.val_clouds == Some(0) {
                "no validation (--val-clouds 0)".into()
            } else {
                "no validation (no labelled val points)".into()
            };
            eprintln!(
                "epoch {}: loss {:.4} (cross-entropy {:.4}), train acc {:.1}%, {val} ({:.1} s)",
                record.epoch,
                record.loss,
                record.cross_entropy,
                100.0 * record.train_accuracy,
                record.seconds
            );
        }
        let line = serde_json::to_value(&record).map_err(|e| Error::Invalid(e.to_string()))?;
        run_dir.append_log(&line)?;
        epoch_state = epoch_rng(cfg.seed, epoch + 1);
        sums = EpochSums::default();
        let ck = checkpoint(
            &trainer,
            &counters,
            cfg,
            &key,
            (epoch + 1, step),
            epoch_state,
            sums,
        )?;
        run_dir.save_model(&ck.model)?;
        ck.save(&run_dir.checkpoint_path())?;
        records.push(record);
        if cfg.stop_after.is_some_and(|n| step >= n) {
            break;
        }
    }
    Ok(records)
}

/// BatchNorm `num_batches_tracked` counters: their value at the run's start and the step then.
struct Counters {
    base: Vec<(String, i64)>,
    start_step: u64,
}

impl Counters {
    fn of(w: &Weights, step: u64) -> Counters {
        Counters {
            base: w.counters().map(|(n, v)| (n.to_string(), v)).collect(),
            start_step: step,
        }
    }

    /// Each counter advanced by the steps taken since the start.
    fn apply(&self, w: &mut Weights, step: u64) {
        for (n, v) in &self.base {
            w.set_counter(n, v + (step - self.start_step) as i64);
        }
    }
}

/// The run's state after `step` steps with `sums` of epoch `epoch` done.
fn checkpoint(
    trainer: &Trainer<'_>,
    counters: &Counters,
    cfg: &Stage1Config,
    key: &RunKey,
    (epoch, step): (u64, u64),
    rng: [u64; 4],
    sums: EpochSums,
) -> Result<Checkpoint> {
    let mut model = trainer.weights()?;
    counters.apply(&mut model, step);
    let mut extra = BTreeMap::new();
    extra.insert("stage".into(), "1".into());
    extra.insert("seed".into(), cfg.seed.to_string());
    extra.insert("batch".into(), cfg.batch.to_string());
    extra.insert(
        "class_weight_power".into(),
        cfg.class_weight_power.to_string(),
    );
    extra.insert("augment".into(), format!("{:?}", cfg.augment));
    extra.insert(
        "deform_fitting_power".into(),
        cfg.deform_fitting_power.to_string(),
    );
    for (k, v) in key {
        extra.insert(k.to_string(), v.clone());
    }
    sums.to_extra(&mut extra);
    Ok(Checkpoint {
        model,
        optimizer: trainer.optimizer_state()?,
        epoch,
        step,
        rng,
        extra,
    })
}
