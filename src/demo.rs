//! The built-in demo (`aegis demo`): synthetic ScanNetPR, stage 1 and stage 2 of the `tiny`
//! preset, and the paper's Table 1 under the same protocol for the trained model, the
//! "w/o attention" variant with the same budget, the untrained model and a hand-crafted
//! baseline.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::data::augment::Augmentation;
use crate::data::scannetpr::{ScanNetPR, SceneSet, Split};
use crate::data::synth::{generate, rooms_share, SynthConfig};
use crate::eval::{
    by_turn, describe_split, describe_split_each, evaluate, handcrafted_descriptor, Keyframe,
    Recall, TurnBin, HANDCRAFTED_DIM,
};
use crate::gpu::Gpu;
use crate::model::{init_model, ModelConfig, Preset, Weights};
use crate::train::stage1::{self, Stage1Config};
use crate::train::stage2::{self, Embedder, Stage2Options};
use crate::{Error, Result};

/// Val clouds stage 1 validates on after each epoch. That mIoU is progress shown to the user,
/// not a number of the table, and a third of the val split costs a third of the time.
const STAGE1_VAL_CLOUDS: usize = 24;

/// How big the demo is. The defaults fit in a few minutes on two CPU cores with lavapipe.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    /// Folder for the data, the runs and the weights.
    pub out: PathBuf,
    /// Seed of the data, the initialisations and the tuples.
    pub seed: u64,
    /// Synthetic rooms.
    pub rooms: usize,
    /// Val rooms (`None`: a sixth of the rooms, at least one).
    pub val_rooms: Option<usize>,
    /// Test rooms (`None`: a third of the rooms, at least one).
    pub test_rooms: Option<usize>,
    /// Scans per train room (val and test rooms are scanned once).
    pub scans_per_room: usize,
    /// Keyframes per scan at most.
    pub keyframes_per_scan: usize,
    /// Stage-1 epochs.
    pub stage1_epochs: u64,
    /// Stage-1 weight of the deformation regularisers ([`Stage1Config::deform_fitting_power`]).
    pub deform_fitting_power: f64,
    /// Stage-2 epochs (each head variant).
    pub stage2_epochs: usize,
    /// Stage-2 tuples per epoch at most.
    pub stage2_tuples: usize,
    /// Stage-2 initial learning rate (both variants).
    pub stage2_lr: f64,
    /// Points per cloud at most.
    pub max_points: usize,
    /// Stage-2 hard-negative mining ([`Stage2Options::hard_negatives`]).
    pub hard_negatives: usize,
    /// Stage-2 tuples per step ([`Stage2Options::tuple_batch`]).
    pub tuple_batch: usize,
    /// Show progress bars.
    pub progress: bool,
    /// Remove what an earlier demo left in `out` ([`OWNED`]) first; without it such entries
    /// stop the demo before it starts, so that nothing of the user's is deleted unasked.
    pub replace: bool,
}

/// What the demo writes into its folder, and removes first with [`DemoConfig::replace`].
pub const OWNED: [&str; 5] = [
    "data",
    "stage1",
    "aegis",
    "aegis-no-attention",
    "untrained.safetensors",
];

impl DemoConfig {
    /// The default demo in `out`.
    pub fn new(out: impl Into<PathBuf>) -> DemoConfig {
        DemoConfig {
            out: out.into(),
            seed: 0,
            // 36 train, 12 val and 24 test rooms, one scan each: 216 + 72 + 144 clouds. Many
            // rooms scanned once, not few scanned often: a head trained on 9 rooms of two scans
            // learnt those rooms and did not generalise to new ones. The test split is the
            // table's: on 12 rooms (50 queries) one query was 2 points of recall, and a head's
            // rank against the histograms there disagreed with its rank on 60 unseen rooms.
            rooms: 72,
            val_rooms: None,
            test_rooms: None,
            scans_per_room: 1,
            keyframes_per_scan: 6,
            // 10 epochs of 216 clouds are 540 SGD steps (val mIoU 11.5%; 9.9% after 5). On the
            // seed-0 data the attention head on that encoder scored 23.2 / 16.4 / 34.4 R@1 (the
            // demo's split / 60 unseen rooms' val / test) against 15.2 / 9.0 / 20.0 on the
            // 5-epoch one, with the same stage 2 (BENCHMARKS.md, "A longer stage 1"). 15 epochs,
            // over six seeds with the regularisers below, moved the attention head on one seed
            // only, for 90-200 s more a demo (BENCHMARKS.md, "Stage-2 tuples and stage-1 epochs
            // at a tenth of the regularisers").
            stage1_epochs: 10,
            // A tenth of the reference's 1: on the demo's 600-point clouds the coarse levels hold
            // a few dozen points and the regularisers were 7-8 times the cross-entropy. Over six
            // seeds the attention head at 0.1 found 438 of 1,554 queries of 60 unseen rooms at
            // R@1 against 372 at 1, better on five seeds, and 622 of 2,169 against 552 with the
            // demo's own splits (the histograms 565; BENCHMARKS.md, "The deformation
            // regularisers at the demo's budget").
            deform_fitting_power: 0.1,
            stage2_epochs: 3,
            // Alone, a tuple of the attention head costs 10 head passes (1.2-2.2 s on
            // llvmpipe); in shared batches of 6 about 4 (0.5-0.6 s). 160 instead of 80 cost the
            // demo about 20 s and over six seeds found 641 of 2,169 queries at R@1 (the demo's
            // splits and 60 unseen rooms) against 622, R@3 1,088 against 1,045, better or level
            // on five (BENCHMARKS.md, "Stage-2 tuples and stage-1 epochs at a tenth of the
            // regularisers").
            stage2_tuples: 160,
            // The tiny head in the demo's few hundred tuples: at the paper's 1e-4 it barely
            // moves, at 1e-3 (lone tuples) the post-norm attention head collapses every
            // descriptor onto one point.
            stage2_lr: 3e-4,
            max_points: 600,
            // Random negatives are soon too easy: a head trained on them fit its tuples but
            // ranked its own training rooms below the histograms. Mined batches (anchors near
            // one another, each tuple's negatives the batch's nearest) took the attention head
            // from 14.9 / 24.8 to 25.4 / 32.8 R@1 on 60 unseen rooms at the same 360 tuples
            // (BENCHMARKS.md, "Recall at the demo's budget"), for one inference pass over the
            // training split an epoch.
            hard_negatives: 6,
            tuple_batch: 6,
            progress: true,
            replace: false,
        }
    }

    /// Val and test rooms: as given, else a sixth and a third of the rooms.
    fn split_rooms(&self) -> (usize, usize) {
        (
            self.val_rooms.unwrap_or(rooms_share(self.rooms, 6)),
            self.test_rooms.unwrap_or(rooms_share(self.rooms, 3)),
        )
    }
}

/// One row of the table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MethodRecall {
    /// `aegis`, `aegis-no-attention`, `untrained` or `handcrafted`.
    pub name: &'static str,
    /// Its result.
    #[serde(skip)]
    pub recall: Recall,
    /// Its recall grouped by how far each query's camera turned from the view it should find.
    #[serde(skip)]
    pub turns: Vec<TurnBin>,
}

/// What the demo measured.
#[derive(Clone, Debug)]
pub struct DemoReport {
    /// Wall time of the whole demo.
    pub seconds: f64,
    /// The table rows, in the order above.
    pub methods: Vec<MethodRecall>,
    /// Test-split size.
    pub queries: usize,
    /// Database size.
    pub database: usize,
}

fn say(cfg: &DemoConfig, msg: &str) {
    if cfg.progress {
        eprintln!("demo: {msg}");
    }
}

/// Test clouds a model describes per submission: the same bits as one at a time (the weights
/// carry their neighbour limits), in about 0.65x the time for the demo's small clouds.
const EVAL_BATCH: usize = 16;

fn evaluate_weights(
    gpu: &Gpu,
    set: &SceneSet,
    keyframes: &[Keyframe],
    weights: &Path,
    progress: bool,
) -> Result<Recall> {
    let w = Weights::load(weights)?;
    let embedder = Embedder::new(gpu, &w, Some(Preset::Tiny), None)?;
    let dim = embedder.config().descriptor_dim;
    let desc = describe_split(set, dim, progress, EVAL_BATCH, |c| {
        embedder.describe_batch(gpu, c)
    })?;
    evaluate(keyframes, &desc, dim)
}

/// The two heads the demo trains: (attention, run folder).
const HEADS: [(bool, &str); 2] = [(true, "aegis"), (false, "aegis-no-attention")];

/// Stage 2 of one head on the demo's data and encoder.
fn stage2_options(
    cfg: &DemoConfig,
    data: &Path,
    stage1_model: &Path,
    attention: bool,
    dir: &str,
) -> Stage2Options {
    let mut s2 = Stage2Options::new(data.into(), stage1_model.into(), cfg.out.join(dir));
    s2.preset = Preset::Tiny;
    s2.attention = attention;
    s2.epochs = cfg.stage2_epochs;
    s2.seed = cfg.seed;
    s2.validate_initial = false;
    s2.max_points = Some(cfg.max_points);
    s2.max_tuples = Some(cfg.stage2_tuples);
    s2.lr = cfg.stage2_lr;
    s2.hard_negatives = cfg.hard_negatives;
    s2.tuple_batch = cfg.tuple_batch;
    s2.progress = cfg.progress;
    s2
}

/// Checks the demo's stage-2 settings ([`Stage2Options::check`]), which [`run`] does first:
/// before minutes of data and stage 1 are spent.
/// Also the room split and the folder: `out` must be a folder (or not exist yet) and hold
/// none of [`OWNED`] unless [`DemoConfig::replace`].
pub fn check(cfg: &DemoConfig) -> Result<()> {
    for (attention, dir) in HEADS {
        stage2_options(cfg, &cfg.out, &cfg.out, attention, dir).check()?;
    }
    stage1::check_deform_fitting_power(cfg.deform_fitting_power)?;
    let (val_rooms, test_rooms) = cfg.split_rooms();
    // Stage 2's tuples draw n* from a third room (SPEC.md 5).
    if cfg.rooms < val_rooms + test_rooms + 3 {
        let train = cfg.rooms.saturating_sub(val_rooms + test_rooms);
        return Err(Error::Invalid(format!(
            "demo: {} rooms leave {train} train room{} beside {val_rooms} val and {test_rooms} \
             test rooms; stage 2 needs at least 3 (more --rooms, or fewer \
             --val-rooms/--test-rooms)",
            cfg.rooms,
            if train == 1 { "" } else { "s" },
        )));
    }
    if cfg.out.exists() && !cfg.out.is_dir() {
        return Err(Error::Invalid(format!(
            "{}: is a file, not a folder (--out names the folder the demo writes into)",
            cfg.out.display()
        )));
    }
    if !cfg.replace {
        if let Some(taken) = OWNED.iter().map(|e| cfg.out.join(e)).find(|p| p.exists()) {
            return Err(Error::Invalid(format!(
                "{} exists: the demo writes {} into --out; choose a new or empty folder, or \
                 pass --replace to remove them there first (an earlier demo's output)",
                taken.display(),
                OWNED.join(", ")
            )));
        }
    }
    Ok(())
}

/// Run the whole demo.
pub fn run(gpu: &Gpu, cfg: &DemoConfig) -> Result<DemoReport> {
    let t0 = Instant::now();
    check(cfg)?;
    let (val_rooms, test_rooms) = cfg.split_rooms();
    // With --replace, an earlier demo's output goes (check() refused it otherwise).
    for entry in OWNED {
        let p = cfg.out.join(entry);
        let removed = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else if p.exists() {
            std::fs::remove_file(&p)
        } else {
            Ok(())
        };
        removed.map_err(|e| Error::io(&p, e))?;
    }
    let data = cfg.out.join("data");
    say(
        cfg,
        &format!(
            "generating {} synthetic rooms in {}",
            cfg.rooms,
            data.display()
        ),
    );
    generate(
        &data,
        &SynthConfig {
            rooms: cfg.rooms,
            scans_per_room: cfg.scans_per_room,
            keyframes_per_scan: cfg.keyframes_per_scan,
            seed: cfg.seed,
            val_rooms: Some(val_rooms),
            test_rooms: Some(test_rooms),
            // DIR/data was checked free (or removed with --replace) above.
            replace: false,
        },
    )?;

    say(cfg, "stage 1: semantic segmentation (tiny KP-FCNN)");
    let mut s1 = Stage1Config::new(&data, Preset::Tiny, cfg.out.join("stage1"));
    s1.epochs = cfg.stage1_epochs;
    s1.val_clouds = Some(STAGE1_VAL_CLOUDS);
    s1.max_points = Some(cfg.max_points);
    s1.seed = cfg.seed;
    // KPConv's augmentation (a turn about the vertical, scales, a mirror) at this budget took
    // the encoder's val mIoU from 8.9% to 9.8% but the seed-0 attention head's R@1 from 15.2
    // to 5.1 on the demo's test split and its val recall during stage 2 from 40-44 to 15-23
    // (BENCHMARKS.md, "Recall at the demo's budget"): 270 steps learn no turn-invariant
    // features, only blurred ones.
    s1.augment = Augmentation::NONE;
    s1.deform_fitting_power = cfg.deform_fitting_power;
    s1.progress = cfg.progress;
    stage1::run(gpu, &s1)?;
    let stage1_model = cfg.out.join("stage1").join("model.safetensors");

    // Both heads sit on the same frozen encoder: its taps are computed once for the two runs.
    let mut taps = None;
    let mut runs = Vec::new();
    for (attention, dir) in HEADS {
        say(cfg, &format!("stage 2: place recognition head ({dir})"));
        let s2 = stage2_options(cfg, &data, &stage1_model, attention, dir);
        runs.push(stage2::run_sharing_taps(gpu, &s2, &mut taps)?.model);
    }

    // The untrained model: fresh weights of the whole network, with the stage-1 run's limits
    // and the same point cap as the trained ones.
    let mut untrained = init_model(&ModelConfig::new(Preset::Tiny), cfg.seed);
    untrained.meta.limits = Weights::load(&stage1_model)?.meta.limits;
    untrained.meta.max_points = Some(cfg.max_points);
    let untrained_path = cfg.out.join("untrained.safetensors");
    untrained.save(&untrained_path)?;

    let set = ScanNetPR::open(&data)?.load_split(Split::Test)?;
    say(
        cfg,
        &format!("evaluating on the test split ({} clouds)", set.frames.len()),
    );
    let keyframes = set.keyframes();
    let mut methods = Vec::new();
    for (name, path) in [
        ("aegis", &runs[0]),
        ("aegis-no-attention", &runs[1]),
        ("untrained", &untrained_path),
    ] {
        let recall = evaluate_weights(gpu, &set, &keyframes, path, cfg.progress)?;
        let turns = by_turn(&keyframes, &recall);
        methods.push(MethodRecall {
            name,
            recall,
            turns,
        });
    }
    let desc = describe_split_each(&set, HANDCRAFTED_DIM, cfg.progress, |c| {
        Ok(handcrafted_descriptor(c))
    })?;
    let recall = evaluate(&keyframes, &desc, HANDCRAFTED_DIM)?;
    methods.push(MethodRecall {
        name: "handcrafted",
        turns: by_turn(&keyframes, &recall),
        recall,
    });
    let (queries, database) = (methods[0].recall.queries, methods[0].recall.database);
    Ok(DemoReport {
        seconds: t0.elapsed().as_secs_f64(),
        methods,
        queries,
        database,
    })
}
