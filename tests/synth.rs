//! Synthetic ScanNetPR: determinism, layout, labels, positives, and that place recognition on it
//! is neither trivial nor hopeless.

use aegis::data::scannetpr::{ScanNetPR, Split};
use aegis::data::synth::{generate, SynthConfig, LABELS};
use aegis::data::{read_ply, ReadOptions};
use aegis::eval::{evaluate, handcrafted_descriptor, HANDCRAFTED_DIM};
use aegis::rng::Rng;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("aegis-synth-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Every file under `dir` with its bytes, sorted by path.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let cfg = SynthConfig {
        rooms: 3,
        scans_per_room: 1,
        keyframes_per_scan: 4,
        seed: 42,
        ..Default::default()
    };
    let (a, b, c) = (scratch("det-a"), scratch("det-b"), scratch("det-c"));
    generate(&a, &cfg).unwrap();
    generate(&b, &cfg).unwrap();
    generate(
        &c,
        &SynthConfig {
            seed: 43,
            ..cfg.clone()
        },
    )
    .unwrap();
    let (ta, tb, tc) = (tree(&a), tree(&b), tree(&c));
    assert!(ta.len() > 10, "only {} files", ta.len());
    assert!(ta == tb, "same seed wrote different files");
    assert!(ta != tc, "different seeds wrote the same files");
    // A second data set into a folder holding one is refused, the first left as it was; with
    // `replace` it is the data set written alone, without the first one's keyframes.
    let fewer = SynthConfig {
        keyframes_per_scan: 2,
        ..cfg.clone()
    };
    let e = generate(&a, &fewer).unwrap_err().to_string();
    assert!(e.contains("scans") && e.contains("--replace"), "{e}");
    assert!(tree(&a) == ta, "a refused run changed the folder");
    let d = scratch("det-d");
    generate(&d, &fewer).unwrap();
    let replace = SynthConfig {
        replace: true,
        ..fewer
    };
    // A calibration of the first data set goes with it.
    std::fs::write(a.join(aegis::pyramid::CALIBRATION_FILE), "{}").unwrap();
    generate(&a, &replace).unwrap();
    assert!(
        tree(&a) == tree(&d),
        "replacing left files of the first data set"
    );
    std::fs::remove_dir_all(d).unwrap();
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn bad_configs_are_refused() {
    let d = scratch("bad");
    for cfg in [
        SynthConfig {
            rooms: 0,
            ..Default::default()
        },
        SynthConfig {
            scans_per_room: 0,
            ..Default::default()
        },
        SynthConfig {
            keyframes_per_scan: 0,
            ..Default::default()
        },
    ] {
        assert!(generate(&d, &cfg).is_err());
    }
    // Split sizes that leave no train room, or an empty split, are refused by name.
    for (val, test, says) in [
        (Some(2), Some(2), "cannot hold"),
        (Some(0), None, "at least 1"),
        (None, Some(4), "cannot hold"),
    ] {
        let cfg = SynthConfig {
            rooms: 4,
            val_rooms: val,
            test_rooms: test,
            ..Default::default()
        };
        let e = generate(&d, &cfg).unwrap_err().to_string();
        assert!(e.contains(says), "{e}");
    }
}

/// A data set that cannot be finished leaves no scenes behind to block the next run.
#[test]
fn a_failed_synth_leaves_no_half_data_set() {
    let d = scratch("half");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("views"), "a file where the split lists go").unwrap();
    let cfg = SynthConfig {
        rooms: 4,
        scans_per_room: 1,
        keyframes_per_scan: 2,
        ..Default::default()
    };
    let e = generate(&d, &cfg).unwrap_err().to_string();
    assert!(e.contains("views"), "{e}");
    assert!(!d.join("scans").exists(), "scenes were written");
    std::fs::remove_file(d.join("views")).unwrap();
    generate(&d, &cfg).unwrap();
    let file = d.join("views/Tasks/Benchmark/scannetv2_train.txt");
    let e = generate(&file, &cfg).unwrap_err().to_string();
    assert!(e.contains("is a file"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn split_sizes_can_be_asked_for() {
    let root = scratch("split-sizes");
    let cfg = SynthConfig {
        rooms: 7,
        scans_per_room: 2,
        keyframes_per_scan: 2,
        seed: 9,
        val_rooms: Some(1),
        test_rooms: Some(3),
        replace: false,
    };
    let summary = generate(&root, &cfg).unwrap();
    assert_eq!(
        summary.scenes.iter().map(Vec::len).collect::<Vec<_>>(),
        // 3 train rooms of 2 scans each; val and test rooms are scanned once.
        vec![6, 1, 3]
    );
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn layout_labels_positives_and_recall_mean_something() {
    let root = scratch("pr");
    let cfg = SynthConfig {
        rooms: 10,
        scans_per_room: 1,
        keyframes_per_scan: 14,
        seed: 7,
        ..Default::default()
    };
    let summary = generate(&root, &cfg).unwrap();
    // 60/20/20 by room, every split non-empty, each room in exactly one split.
    assert_eq!(
        summary.scenes.iter().map(Vec::len).collect::<Vec<_>>(),
        vec![6, 2, 2]
    );
    let ds = ScanNetPR::open(&root).unwrap();
    let mut all = Vec::new();
    for s in Split::ALL {
        all.extend(ds.scene_names(s).unwrap());
    }
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 10);
    let set = ds.load_scenes(&all).unwrap();
    assert!(set.skipped.is_empty(), "{:?}", set.skipped);
    assert!(
        set.frames.len() >= 100,
        "only {} keyframes",
        set.frames.len()
    );

    let mut descriptors = Vec::new();
    let mut sizes = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for f in &set.frames {
        let cloud = read_ply(&f.cloud, &ReadOptions::default()).unwrap();
        let labels = cloud
            .labels
            .as_ref()
            .expect("synthetic clouds carry labels");
        assert!(
            labels.iter().all(|l| LABELS.contains(l)),
            "label outside the NYU40 set"
        );
        seen.extend(labels.iter().copied());
        // Inside the 2 m crop (around the mean, which is the origin here).
        assert!(cloud
            .points
            .iter()
            .all(|p| p.iter().map(|v| v * v).sum::<f32>() < 4.0 * 4.0));
        sizes.push(cloud.len());
        descriptors.extend(handcrafted_descriptor(&cloud));
    }
    assert!(seen.len() >= 10, "only labels {seen:?}");
    let mean = sizes.iter().sum::<usize>() as f64 / sizes.len() as f64;
    assert!((1500.0..9000.0).contains(&mean), "mean cloud size {mean}");

    // Most keyframes have a positive (the lazy quadruplet needs two).
    let with_two = (0..set.frames.len())
        .filter(|&i| set.positives(i).len() >= 2)
        .count();
    assert!(
        with_two * 10 >= set.frames.len() * 6,
        "{with_two} of {} with 2 positives",
        set.frames.len()
    );

    let kfs = set.keyframes();
    let hand = evaluate(&kfs, &descriptors, HANDCRAFTED_DIM).unwrap();
    let mut rng = Rng::new(1);
    let random: Vec<f32> = (0..descriptors.len())
        .map(|_| rng.normal() as f32)
        .collect();
    let chance = evaluate(&kfs, &random, HANDCRAFTED_DIM).unwrap();
    eprintln!("handcrafted {hand:?}\nrandom {chance:?}");
    assert!(hand.queries >= 50 && hand.database >= 20, "{hand:?}");
    assert!(
        hand.recall[0] > chance.recall[0] + 15.0,
        "handcrafted no better than chance"
    );
    assert!(hand.recall[0] < 90.0, "the data set is too easy: {hand:?}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn train_rooms_are_rescanned_and_val_and_test_rooms_scanned_once() {
    let root = scratch("scans");
    let cfg = SynthConfig {
        rooms: 5,
        scans_per_room: 2,
        keyframes_per_scan: 2,
        seed: 3,
        ..Default::default()
    };
    let summary = generate(&root, &cfg).unwrap();
    // 3 train rooms x 2 scans; 1 val and 1 test room, one scan each (the protocol's "same scan"
    // rule would count the other scan of a val room as a miss).
    let [train, val, test] = &summary.scenes;
    assert_eq!(
        (train.len(), val.len(), test.len()),
        (6, 1, 1),
        "{summary:?}"
    );
    let room = |s: &String| s[..9].to_string();
    let rooms: std::collections::BTreeSet<String> = train.iter().map(room).collect();
    assert_eq!(rooms.len(), 3, "{train:?}");
    assert!(val.iter().chain(test).all(|s| s.ends_with("_00")));
    std::fs::remove_dir_all(root).unwrap();
}
