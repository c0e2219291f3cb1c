//! Stage-1 training end to end on synthetic rooms (aegis::data::synth), `tiny` preset, clouds
//! capped at 600 points: the model overfits one cloud, beats the untrained model's validation
//! mIoU clearly after a few epochs, and a run resumed from a checkpoint (after an epoch, and in
//! the middle of one) ends bit for bit where an uninterrupted run does.

mod common;

use std::path::{Path, PathBuf};

use aegis::data::augment::Augmentation;
use aegis::data::synth::{generate, SynthConfig};
use aegis::data::Split;
use aegis::model::{init_weights, kpfcnn_keys, ModelConfig, Preset, Weights};
use aegis::ops::pyramid::{level0, neighbor_counts, PyramidConfig};
use aegis::pyramid::LEVELS;
use aegis::train::batch::{read_labelled, Dataset};
use aegis::train::stage1::{run, validate, Stage1Config, Trainer};

use common::gpu;

const CAP: usize = 600;
/// Validation clouds per epoch in the training test.
const VAL_CLOUDS: usize = 4;

/// A fresh temporary folder (removed when dropped).
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!(
            "aegis-train1-{tag}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn synth(dir: &Path, rooms: usize, keyframes: usize, seed: u64) -> PathBuf {
    let root = dir.join("data");
    let cfg = SynthConfig {
        rooms,
        scans_per_room: 1,
        keyframes_per_scan: keyframes,
        seed,
        ..Default::default()
    };
    generate(&root, &cfg).expect("synthetic rooms");
    root
}

/// Limits that truncate nothing on these clouds.
fn no_truncation(gpu: &aegis::Gpu, clouds: &[aegis::data::Cloud]) -> [usize; LEVELS] {
    let pcfg = PyramidConfig {
        max_points: Some(CAP),
        ..PyramidConfig::default()
    };
    let l0 = level0(gpu, clouds, &pcfg).unwrap();
    let c = neighbor_counts(gpu, &l0, &pcfg.spec).unwrap();
    std::array::from_fn(|l| c[l].iter().copied().max().unwrap_or(1).max(1) as usize)
}

/// The tiny model overfits one synthetic cloud: training accuracy above 90% within 150 steps
/// of the stage-1 optimiser.
#[test]
fn tiny_model_overfits_one_cloud() {
    let dir = TempDir::new("overfit");
    let root = synth(&dir.0, 2, 2, 3);
    let train = Dataset::open(&root, Split::Train).unwrap();
    let cloud = read_labelled(&train.paths[0]).unwrap();
    let gpu = gpu();
    let cfg = ModelConfig::new(Preset::Tiny);
    let weights = init_weights(&kpfcnn_keys(&cfg), 0);
    let limits = no_truncation(&gpu, std::slice::from_ref(&cloud));
    let mut trainer = Trainer::new(&gpu, &cfg, &weights, limits, Some(CAP)).unwrap();
    let mut history = Vec::new();
    for step in 0..150 {
        let s = trainer.step(std::slice::from_ref(&cloud), 1e-2, 7).unwrap();
        history.push((s.loss, s.accuracy()));
        if s.accuracy() > 0.9 {
            eprintln!("overfit after {} steps: {:?}", step + 1, history.last());
            return;
        }
    }
    panic!("no step above 90% training accuracy in 150 steps: {history:?}");
}

/// Some epochs on a small synthetic set lift the validation mIoU (inference mode) clearly above
/// that of the untrained model, under the same validation protocol. Inference mode normalises
/// with the BN running statistics, which move by 2% a step (momentum 0.02, as the reference):
/// they need ~140 steps before inference-mode predictions stop being one class, hence 160
/// steps (batch 1) here.
#[test]
fn training_beats_the_untrained_model() {
    let dir = TempDir::new("epochs");
    let root = synth(&dir.0, 3, 8, 5);
    let gpu = gpu();
    let mut cfg = Stage1Config::new(&root, Preset::Tiny, dir.0.join("run"));
    cfg.epochs = 20;
    cfg.batch = 1;
    cfg.max_points = Some(CAP);
    cfg.val_clouds = Some(VAL_CLOUDS);
    // The clouds as they are: turned and scaled, 8 clouds in 160 steps reach 0.9% val mIoU,
    // too little to tell learning from noise.
    cfg.augment = Augmentation::NONE;
    let records = run(&gpu, &cfg).unwrap();
    assert_eq!(records.len(), 20);
    assert_eq!(records[19].steps, 160, "8 training clouds, batch 1");
    let log: Vec<serde_json::Value> = std::fs::read_to_string(dir.0.join("run/log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(log.len(), 20);
    for key in ["epoch", "loss", "val_accuracy", "val_miou", "seconds"] {
        assert!(
            log[19][key].is_number(),
            "log line lacks {key}: {}",
            log[19]
        );
    }
    // The untrained model, validated the same way (same limits, same capped clouds).
    let model_cfg = ModelConfig::new(Preset::Tiny);
    let trained = Weights::load(&dir.0.join("run/model.safetensors")).unwrap();
    let limits = trained.meta.limits.expect("limits stored with the weights");
    // And the cap they were measured at, which describing with them applies.
    assert_eq!(trained.meta.max_points, Some(CAP));
    let fresh = init_weights(&kpfcnn_keys(&model_cfg), cfg.seed);
    let untrained = Trainer::new(&gpu, &model_cfg, &fresh, limits, Some(CAP)).unwrap();
    let val = Dataset::open(&root, Split::Val).unwrap();
    let before = validate(&untrained, &val, cfg.batch, Some(VAL_CLOUDS), cfg.seed)
        .unwrap()
        .miou();
    let after = records.last().unwrap().val_miou;
    eprintln!("val mIoU untrained {before:.3}, trained {after:.3}");
    assert!(
        after > before + 0.1 && after > 1.5 * before,
        "val mIoU {after:.3} is not clearly above the untrained {before:.3}"
    );
}

/// The tensors of a weights file, by name (metadata aside: its order is not fixed).
fn tensors(path: &Path) -> Vec<(String, Vec<u32>)> {
    let w = Weights::load(path).unwrap();
    let mut v: Vec<(String, Vec<u32>)> = w
        .iter()
        .map(|(n, p)| (n.to_string(), p.data.iter().map(|x| x.to_bits()).collect()))
        .collect();
    v.sort();
    let mut c: Vec<(String, Vec<u32>)> = w
        .counters()
        .map(|(n, x)| (n.to_string(), vec![x as u32]))
        .collect();
    c.sort();
    v.extend(c);
    v
}

/// The log's lines as written, without their wall times (compared as text: parsing could
/// hide a last-digit difference).
fn log_lines(run: &Path) -> Vec<String> {
    raw_log(run)
        .iter()
        .map(|l| {
            l.split(',')
                .filter(|field| !field.starts_with("\"seconds\""))
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

/// The lines of a run's `log.jsonl`.
fn raw_log(run: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    text.lines().map(str::to_string).collect()
}

/// The `steps` of a log line.
fn steps_of(line: &str) -> u64 {
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    v["steps"].as_u64().unwrap()
}

/// A short run on `root` into `dir/out`: batch 2, the test cap, 2 validation clouds.
fn quick_config(root: &Path, dir: &Path, out: &str) -> Stage1Config {
    let mut c = Stage1Config::new(root, Preset::Tiny, dir.join(out));
    c.batch = 2;
    c.max_points = Some(CAP);
    c.val_clouds = Some(2);
    c
}

#[test]
fn the_learning_rate_option_sets_the_schedule() {
    use aegis::train::stage1::{learning_rate, trainer::BASE_LR};
    assert_eq!(learning_rate(0.03, 0), 0.03);
    // 0.1 per 150 epochs, as the paper's schedule.
    assert!((learning_rate(BASE_LR, 150) - BASE_LR / 10.0).abs() < 1e-15);
    let dir = TempDir::new("lr");
    let root = synth(&dir.0, 2, 4, 9);
    let gpu = gpu();
    let trained = |lr: f64, out: &str| {
        let mut c = quick_config(&root, &dir.0, out);
        c.lr = lr;
        let records = run(&gpu, &c).unwrap();
        assert_eq!(records[0].lr, lr, "{out}: the epoch ran at another rate");
        tensors(&dir.0.join(out).join("model.safetensors"))
    };
    assert!(trained(BASE_LR, "paper") != trained(0.03, "faster"));
}

/// Class weights follow the label frequencies and change training; so does the deform fitting
/// power; a checkpoint resumes under neither another weighting nor another power, and bad values
/// are refused by their flag's name.
#[test]
fn class_weights_and_the_regularisers_weight_change_training() {
    use aegis::train::stage1::{balanced_class_weights, class_counts};
    // Shares 0.9 and 0.1: raw weights 0.9^-0.5 and 0.1^-0.5, scaled to a mean of 1 per point.
    let w = balanced_class_weights(&[900, 100, 0], 0.5);
    let raw = [0.9f64.powf(-0.5), 0.1f64.powf(-0.5)];
    let mean = 0.9 * raw[0] + 0.1 * raw[1];
    for (got, want) in w.iter().zip([raw[0] / mean, raw[1] / mean, 0.0]) {
        assert!((f64::from(*got) - want).abs() < 1e-6, "{w:?}");
    }
    assert_eq!(balanced_class_weights(&[5, 0, 7], 0.0), vec![1.0, 0.0, 1.0]);
    assert_eq!(balanced_class_weights(&[0, 0], 0.5), vec![1.0, 1.0]);

    let dir = TempDir::new("classw");
    let root = synth(&dir.0, 2, 4, 9);
    let train = Dataset::open(&root, Split::Train).unwrap();
    let counts = class_counts(&train, 20, usize::MAX).unwrap();
    let labelled: usize = train
        .paths
        .iter()
        .map(|p| {
            let c = read_labelled(p).unwrap();
            c.labels.unwrap().iter().filter(|&&l| l >= 0).count()
        })
        .sum();
    assert_eq!(counts.iter().sum::<u64>(), labelled as u64);
    // Walls and floor are most of a room: the weighted classes include rarer ones.
    let w = balanced_class_weights(&counts, 0.5);
    let (rare, common) = (0..20)
        .filter(|&c| counts[c] > 0)
        .fold(
            (0, 0),
            |(r, m), c| if w[c] > 1.0 { (r + 1, m) } else { (r, m + 1) },
        );
    assert!(rare > 0 && common > 0, "{counts:?} -> {w:?}");

    let gpu = gpu();
    let trained = |power: f64, deform: f64, out: &str| {
        let mut c = quick_config(&root, &dir.0, out);
        c.class_weight_power = power;
        c.deform_fitting_power = deform;
        run(&gpu, &c).unwrap();
        tensors(&dir.0.join(out).join("model.safetensors"))
    };
    let plain = trained(0.0, 1.0, "plain");
    assert!(plain != trained(0.5, 1.0, "weighted"));
    // The regularisers' weight changes what the step does too.
    assert!(plain != trained(0.0, 0.1, "light-regularisers"));
    // A checkpoint of one weighting does not resume under another.
    let mut other = quick_config(&root, &dir.0, "weighted");
    other.epochs = 2;
    other.resume = true;
    other.class_weight_power = 1.0;
    let err = run(&gpu, &other).unwrap_err().to_string();
    assert!(err.contains("class_weight_power"), "{err}");
    other.class_weight_power = f64::NAN;
    let err = run(&gpu, &other).unwrap_err().to_string();
    assert!(err.contains("--class-weights"), "{err}");
    // Nor under another weight of the deformation regularisers.
    other.class_weight_power = 0.5;
    other.deform_fitting_power = 0.1;
    let err = run(&gpu, &other).unwrap_err().to_string();
    assert!(err.contains("deform_fitting_power 1 (asked: 0.1)"), "{err}");
    other.deform_fitting_power = -1.0;
    let err = run(&gpu, &other).unwrap_err().to_string();
    assert!(err.contains("--deform-fitting-power"), "{err}");
}

/// Two epochs straight, one epoch then `--resume` to two, and a run killed after 3 steps (a
/// checkpoint every step) then resumed: the same weights, BN statistics and log, bit for bit.
#[test]
fn resumed_runs_equal_an_uninterrupted_run() {
    let dir = TempDir::new("resume");
    let root = synth(&dir.0, 2, 4, 9);
    let gpu = gpu();
    let base = |out: &str| {
        let mut c = quick_config(&root, &dir.0, out);
        c.seed = 4;
        c
    };
    let mut straight = base("straight");
    straight.epochs = 2;
    run(&gpu, &straight).unwrap();

    let mut first = base("epochwise");
    first.epochs = 1;
    run(&gpu, &first).unwrap();
    let mut rest = base("epochwise");
    rest.epochs = 2;
    rest.resume = true;
    run(&gpu, &rest).unwrap();

    let mut killed = base("killed");
    killed.epochs = 2;
    killed.checkpoint_every = Some(1);
    killed.stop_after = Some(3);
    run(&gpu, &killed).unwrap();
    let mut resumed = base("killed");
    resumed.epochs = 2;
    resumed.checkpoint_every = Some(1);
    resumed.resume = true;
    run(&gpu, &resumed).unwrap();

    let want = tensors(&dir.0.join("straight/model.safetensors"));
    let straight_log = log_lines(&dir.0.join("straight"));
    assert_eq!(straight_log.len(), 2);
    assert!(straight_log.iter().all(|l| !l.contains("seconds")));
    let steps = steps_of(&raw_log(&dir.0.join("straight"))[1]);
    assert!(
        steps > 3,
        "the kill at step 3 must fall before the end ({steps} steps)"
    );
    for run_name in ["epochwise", "killed"] {
        let got = tensors(&dir.0.join(format!("{run_name}/model.safetensors")));
        assert!(
            got == want,
            "{run_name}: weights differ from the uninterrupted run"
        );
        assert_eq!(
            log_lines(&dir.0.join(run_name)),
            straight_log,
            "{run_name}: log differs"
        );
    }
}

#[test]
fn paper_preset_runs_a_training_step() {
    // The paper-size network (6.8 M parameters of KP-FCNN, KEYS.md) on real-size clouds:
    // one SGD step and a validation pass, so every paper-width kernel and binding is exercised.
    let gpu = gpu();
    let tmp = TempDir::new("paper-step");
    let root = synth(&tmp.0, 3, 2, 7);
    let mut cfg = Stage1Config::new(&root, Preset::Paper, tmp.0.join("run"));
    cfg.batch = 1;
    cfg.stop_after = Some(1);
    cfg.checkpoint_every = Some(1);
    cfg.val_clouds = Some(1);
    cfg.max_points = Some(3000);
    run(&gpu, &cfg).expect("a paper training step");
    let loaded = Weights::load(&tmp.0.join("run").join("checkpoint.safetensors")).unwrap();
    let p = loaded
        .get("encoder_blocks.13.KPConv.weights")
        .expect("the paper's last encoder KPConv");
    assert_eq!(p.shape, vec![15, 256, 256]);
    assert!(p.data.iter().all(|v| v.is_finite()));
    // The step moved it away from the seeded initialisation.
    let fresh = aegis::model::init_model(&ModelConfig::new(Preset::Paper), cfg.seed);
    let before = fresh.get("encoder_blocks.13.KPConv.weights").unwrap();
    assert_ne!(before.data, p.data, "one SGD step changed nothing");
}

/// Augmentation is on by default and part of a run's identity: a run without it trains other
/// weights, and a checkpoint of one cannot be resumed as the other.
#[test]
fn augmentation_changes_the_run_and_is_checked_on_resume() {
    let dir = TempDir::new("augment");
    let root = synth(&dir.0, 2, 4, 9);
    let gpu = gpu();
    assert_eq!(
        quick_config(&root, &dir.0, "x").augment,
        Augmentation::KPCONV
    );
    let mut plain = quick_config(&root, &dir.0, "plain");
    plain.augment = Augmentation::NONE;
    run(&gpu, &plain).unwrap();
    run(&gpu, &quick_config(&root, &dir.0, "augmented")).unwrap();
    assert_ne!(
        tensors(&dir.0.join("plain/model.safetensors")),
        tensors(&dir.0.join("augmented/model.safetensors")),
        "the augmented run must see other clouds"
    );
    let mut resume = quick_config(&root, &dir.0, "plain");
    resume.epochs = 2;
    resume.resume = true;
    let err = run(&gpu, &resume).unwrap_err().to_string();
    // Said as on and off, not as the settings' Debug text.
    assert!(err.contains("augment off (asked: on)"), "{err}");
    // The learning rate, the point cap and the training clouds are the run's too: a resume
    // with others went on silently (and on a smaller train split panicked).
    resume.augment = Augmentation::NONE;
    resume.lr = 0.5;
    resume.max_points = Some(200);
    let err = run(&gpu, &resume).unwrap_err().to_string();
    assert!(
        err.contains("--lr 0.01 (asked: 0.5)") && err.contains("--max-points 600 (asked: 200)"),
        "{err}"
    );
    let fewer = synth(&dir.0.join("fewer"), 2, 2, 9);
    let mut other_data = quick_config(&fewer, &dir.0, "plain");
    other_data.augment = Augmentation::NONE;
    other_data.epochs = 2;
    other_data.resume = true;
    let err = run(&gpu, &other_data).unwrap_err().to_string();
    assert!(
        err.contains("training clouds ") && err.contains("clouds #") && !err.contains("--lr"),
        "{err}"
    );
}

/// Neighbour limits go with the point cap they were measured at: a run from an --init file
/// whose limits were measured at another cap calibrates its own, and keeps the file's at the
/// same cap.
#[test]
fn initial_limits_of_another_cap_are_not_used() {
    let dir = TempDir::new("init-cap");
    let root = synth(&dir.0, 3, 2, 6);
    let gpu = gpu();
    let model_cfg = ModelConfig::new(Preset::Tiny);
    let tight = [3; LEVELS];
    let run_at = |name: &str, file_cap: usize| {
        let mut w = init_weights(&kpfcnn_keys(&model_cfg), 0);
        w.meta.limits = Some(tight);
        w.meta.max_points = Some(file_cap);
        let init = dir.0.join(format!("{name}.safetensors"));
        w.save(&init).unwrap();
        let mut cfg = Stage1Config::new(&root, Preset::Tiny, dir.0.join(name));
        cfg.init = Some(init);
        cfg.epochs = 1;
        cfg.max_points = Some(CAP);
        cfg.val_clouds = Some(1);
        run(&gpu, &cfg).unwrap();
        Weights::load(&dir.0.join(name).join("model.safetensors")).unwrap()
    };
    let same = run_at("same", CAP);
    assert_eq!(same.meta.limits, Some(tight));
    let other = run_at("other", CAP * 3);
    assert_eq!(other.meta.max_points, Some(CAP));
    assert_ne!(
        other.meta.limits,
        Some(tight),
        "limits of another cap were used"
    );
}

/// The grid subsampling votes on the file's NYU40 ids and the classes come after: a voxel of
/// ids {14, 14, 13, 15, 17} is class 14's (13, 15 and 17 are not classes), as in the reference,
/// not ignored because the three ignored ids outvote it.
#[test]
fn the_voxel_vote_counts_nyu40_ids_before_they_become_classes() {
    let gpu = gpu();
    let cfg = ModelConfig::new(Preset::Tiny);
    let weights = init_weights(&kpfcnn_keys(&cfg), 0);
    let cloud = aegis::data::Cloud {
        points: (0..5).map(|i| [0.001 * i as f32, 0.002, 0.003]).collect(),
        colors: None,
        labels: Some(vec![14, 13, 15, 14, 17]),
    };
    let trainer = Trainer::new(&gpu, &cfg, &weights, [8; LEVELS], None).unwrap();
    let (labels, _) = trainer.predict(std::slice::from_ref(&cloud), 0).unwrap();
    assert_eq!(labels, vec![aegis::model::nyu40_to_class(14)]);
    assert_ne!(labels, vec![-1]);
}
