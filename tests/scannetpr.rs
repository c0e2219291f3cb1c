//! The ScanNetPR reader on the real fixture, on synthetic data, and on broken layouts.

use aegis::data::scannetpr::{ScanNetPR, SceneSet, Split, CENTROID_CACHE};
use aegis::data::synth::{generate, SynthConfig};
use aegis::data::{read_ply, ReadOptions};
use std::path::{Path, PathBuf};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/redwood-scannetpr"
);

/// A fresh scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("aegis-scannetpr-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
            let mut perm = std::fs::metadata(&t).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&t, perm).unwrap();
        }
    }
}

/// World centroids of the fixture's frames, from numpy (pose @ mean of input_pcd).
const CENTROIDS: [(u32, [f64; 3]); 5] = [
    (0, [-2.14362925, 0.5758786, 2.80477598]),
    (15, [-2.14779892, 0.58246747, 2.79582364]),
    (30, [-2.13921342, 0.57570763, 2.7841816]),
    (45, [-2.14157616, 0.57002068, 2.77380118]),
    (60, [-2.1459232, 0.57222357, 2.77047422]),
];

#[test]
fn real_fixture_frames_centroids_and_positives() {
    let ds = ScanNetPR::open(FIXTURE).unwrap().without_cache();
    assert_eq!(ds.scene_names(Split::Test).unwrap(), vec!["scene9000_00"]);
    let set = ds.load_split(Split::Test).unwrap();
    assert!(set.skipped.is_empty(), "{:?}", set.skipped);
    assert_eq!(set.scenes.len(), 1);
    let frames: Vec<u32> = set.frames.iter().map(|f| f.frame).collect();
    assert_eq!(frames, vec![0, 15, 30, 45, 60]);
    for (f, (fid, c)) in set.frames.iter().zip(CENTROIDS) {
        assert_eq!(f.frame, fid);
        for a in 0..3 {
            assert!(
                (f.centroid[a] - c[a]).abs() < 1e-5,
                "frame {fid}: {:?} vs {c:?}",
                f.centroid
            );
        }
        assert_eq!(f.room(), "scene9000");
        assert!(f
            .cloud
            .ends_with(format!("input_pcd_0mean/scene9000_00_{fid}_sub.ply")));
        // The network's input is the zero-meaned twin, without labels.
        let cloud = read_ply(&f.cloud, &ReadOptions::default()).unwrap();
        assert!(cloud.labels.is_none() && cloud.colors.is_some());
    }
    // 1/30 s apart: everyone is everyone's positive, nobody a negative.
    for i in 0..5 {
        assert_eq!(set.positives(i).len(), 4);
        assert!(set.negatives(i).is_empty());
    }
    assert_eq!(set.index_of("scene9000_00/45"), Some(3));
    assert_eq!(set.index_of("scene9000_00/44"), None);
    let kfs = set.keyframes();
    assert_eq!(kfs[2].frame, 30);
    assert_eq!(kfs[2].scan, "scene9000_00");
    // Open3D's Redwood world has y up, not ScanNet's z: the cameras' own axes say so, and the
    // camera turns less than a degree over these two seconds.
    let cameras: Vec<_> = kfs.iter().map(|k| k.camera.unwrap()).collect();
    let up = aegis::eval::scan_up(&cameras).unwrap();
    assert!(up[1] > 0.99, "{up:?}");
    let turn = aegis::eval::turn_about(up, cameras[0].forward, cameras[4].forward).unwrap();
    assert!(turn < 2.0, "{turn}");
}

#[test]
fn centroid_cache_is_written_reused_and_invalidated() {
    let root = scratch("cache");
    copy_dir(Path::new(FIXTURE), &root);
    let scene = root.join("scans/scene9000_00");
    let first = ScanNetPR::open(&root)
        .unwrap()
        .load_split(Split::Val)
        .unwrap();
    let cache = scene.join(CENTROID_CACHE);
    assert!(cache.is_file());
    // A doctored cache entry is believed while the files match (proves the cache is read) ...
    let text = std::fs::read_to_string(&cache).unwrap();
    let doctored = text.replacen("-2.14", "-9.14", 1);
    assert_ne!(text, doctored);
    std::fs::write(&cache, &doctored).unwrap();
    let again = ScanNetPR::open(&root)
        .unwrap()
        .load_split(Split::Val)
        .unwrap();
    assert!((again.frames[0].centroid[0] - first.frames[0].centroid[0] + 7.0).abs() < 1e-9);
    // ... dropped when a cloud is rewritten in place at the same size (its modification time
    // moves) ...
    let name = first.frames[0].cloud.file_name().unwrap();
    let raw = std::fs::File::options()
        .write(true)
        .open(scene.join("input_pcd").join(name))
        .unwrap();
    raw.set_modified(std::time::UNIX_EPOCH + std::time::Duration::from_secs(86_400))
        .unwrap();
    drop(raw);
    let touched = ScanNetPR::open(&root)
        .unwrap()
        .load_split(Split::Val)
        .unwrap();
    assert_eq!(touched.frames[0].centroid, first.frames[0].centroid);
    // ... and when the frame list changes.
    for sub in ["input_pcd", "input_pcd_0mean"] {
        std::fs::remove_file(scene.join(sub).join("scene9000_00_60_sub.ply")).unwrap();
    }
    let fewer = ScanNetPR::open(&root)
        .unwrap()
        .load_split(Split::Val)
        .unwrap();
    assert_eq!(fewer.frames.len(), 4);
    assert_eq!(fewer.frames[0].centroid, first.frames[0].centroid);
    std::fs::remove_dir_all(&root).unwrap();
}

/// The test split of the root at `root`, read without the centroid cache.
fn test_split(root: &Path) -> SceneSet {
    ScanNetPR::open(root)
        .unwrap()
        .without_cache()
        .load_split(Split::Test)
        .unwrap()
}

fn err_of(root: &Path, split: Split) -> String {
    ScanNetPR::open(root)
        .unwrap()
        .without_cache()
        .load_split(split)
        .unwrap_err()
        .to_string()
}

#[test]
fn missing_paths_are_errors_that_name_them() {
    let nothing = scratch("nothing");
    let e = ScanNetPR::open(&nothing).unwrap_err().to_string();
    assert!(e.contains("scans"), "{e}");

    let root = scratch("missing");
    copy_dir(Path::new(FIXTURE), &root);
    let scene = root.join("scans/scene9000_00");
    std::fs::remove_file(root.join("views/Tasks/Benchmark/scannetv2_train.txt")).unwrap();
    let e = err_of(&root, Split::Train);
    assert!(e.contains("scannetv2_train.txt"), "{e}");

    std::fs::remove_file(scene.join("pose/30.txt")).unwrap();
    let e = err_of(&root, Split::Test);
    assert!(
        e.contains("pose/30.txt") && e.contains("missing pose"),
        "{e}"
    );
    std::fs::write(scene.join("pose/30.txt"), "1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
    let e = err_of(&root, Split::Test);
    assert!(e.contains("pose/30.txt") && e.contains("12 numbers"), "{e}");
    std::fs::write(scene.join("pose/30.txt"), "-inf -inf -inf -inf\n".repeat(4)).unwrap();
    let set = test_split(&root);
    assert_eq!(set.frames.len(), 4);
    assert_eq!(
        set.skipped,
        vec![(
            "scene9000_00/30".to_string(),
            "pose is not finite".to_string()
        )]
    );

    std::fs::remove_file(scene.join("input_pcd/scene9000_00_15_sub.ply")).unwrap();
    let e = err_of(&root, Split::Test);
    assert!(
        e.contains("input_pcd/scene9000_00_15_sub.ply") && e.contains("missing cloud"),
        "{e}"
    );

    std::fs::copy(
        scene.join("input_pcd_0mean/scene9000_00_15_sub.ply"),
        scene.join("input_pcd/scene9000_00_15_sub.ply"),
    )
    .unwrap();
    std::fs::write(scene.join("input_pcd_0mean/frame_7.ply"), b"ply").unwrap();
    let e = err_of(&root, Split::Test);
    assert!(e.contains("frame_7.ply"), "{e}");

    std::fs::write(
        root.join("views/Tasks/Benchmark/scannetv2_val.txt"),
        "scene9999_00\n",
    )
    .unwrap();
    let e = err_of(&root, Split::Val);
    assert!(
        e.contains("scans/scene9999_00") && e.contains("missing"),
        "{e}"
    );
    std::fs::remove_dir_all(&root).unwrap();
    std::fs::remove_dir_all(&nothing).unwrap();
}

/// The fixture in a scratch folder `tag` with a second test scene, scene9001_00, that holds
/// only the folder `part` (no clouds), and its test split loaded.
fn with_a_hollow_scene(tag: &str, part: &str) -> (PathBuf, SceneSet) {
    let root = scratch(tag);
    copy_dir(Path::new(FIXTURE), &root);
    std::fs::create_dir_all(root.join("scans/scene9001_00").join(part)).unwrap();
    std::fs::write(
        root.join("views/Tasks/Benchmark/scannetv2_test.txt"),
        "scene9001_00\nscene9000_00\n",
    )
    .unwrap();
    let set = test_split(&root);
    (root, set)
}

#[test]
fn scene_without_keyframes_is_reported_not_dropped() {
    let (root, set) = with_a_hollow_scene("empty", "input_pcd_0mean");
    assert_eq!(set.skipped.len(), 1, "{:?}", set.skipped);
    let (scene, why) = &set.skipped[0];
    assert_eq!(scene, "scene9001_00");
    assert!(
        why.starts_with("no usable keyframe")
            && why.contains("scene9001_00/input_pcd_0mean")
            && why.contains("no .ply"),
        "{why}"
    );
    assert_eq!(set.scenes.len(), 1);
    assert_eq!(set.frames.len(), 5);
    std::fs::remove_dir_all(&root).unwrap();
}

/// A keyframe whose `input_pcd/` cloud has no `input_pcd_0mean/` twin (the network's input) is
/// reported by frame and file, not dropped from the split unseen.
#[test]
fn a_keyframe_without_its_network_input_is_reported() {
    let root = scratch("no-meaned-twin");
    copy_dir(Path::new(FIXTURE), &root);
    let scene = root.join("scans/scene9000_00");
    std::fs::remove_file(scene.join("input_pcd_0mean/scene9000_00_30_sub.ply")).unwrap();
    let set = test_split(&root);
    let frames: Vec<u32> = set.frames.iter().map(|f| f.frame).collect();
    assert_eq!(frames, vec![0, 15, 45, 60]);
    assert_eq!(set.skipped.len(), 1, "{:?}", set.skipped);
    let (frame, why) = &set.skipped[0];
    assert_eq!(frame, "scene9000_00/30");
    assert!(
        why.contains("input_pcd/scene9000_00_30_sub.ply") && why.contains("input_pcd_0mean"),
        "{why}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_scene_without_its_cloud_folder_is_reported_naming_the_folder() {
    let (root, set) = with_a_hollow_scene("nofolder", "pose");
    assert_eq!(set.skipped.len(), 1, "{:?}", set.skipped);
    let (scene, why) = &set.skipped[0];
    assert_eq!(scene, "scene9001_00");
    assert!(
        why.contains("scans/scene9001_00/input_pcd_0mean") && why.contains("missing"),
        "{why}"
    );
    assert_eq!(set.frames.len(), 5);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_scene_listed_twice_is_an_error_naming_the_split_file() {
    let root = scratch("twice");
    copy_dir(Path::new(FIXTURE), &root);
    std::fs::write(
        root.join("views/Tasks/Benchmark/scannetv2_test.txt"),
        "scene9000_00\n\nscene9000_00\n",
    )
    .unwrap();
    let e = err_of(&root, Split::Test);
    assert!(
        e.contains("scannetv2_test.txt")
            && e.contains("scene9000_00 is listed twice")
            && e.contains("lines 1 and 3"),
        "{e}"
    );
    let ds = ScanNetPR::open(&root).unwrap().without_cache();
    let names = vec!["scene9000_00".to_string(), "scene9000_00".to_string()];
    let e = ds.load_scenes(&names).unwrap_err().to_string();
    assert!(e.contains("scene9000_00") && e.contains("twice"), "{e}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_split_index_knows_the_clouds_of_every_split() {
    let root = scratch("index");
    let cfg = SynthConfig {
        rooms: 6,
        scans_per_room: 1,
        keyframes_per_scan: 3,
        seed: 3,
        ..Default::default()
    };
    generate(&root, &cfg).unwrap();
    let ds = ScanNetPR::open(&root).unwrap();
    let mut index = ds.split_index().unwrap();
    for split in Split::ALL {
        for f in ds.load_split(split).unwrap().frames {
            assert!(index.is_cloud(&f.id()), "{}", f.id());
        }
    }
    let scene = ds.scene_names(Split::Test).unwrap()[0].clone();
    for bad in [
        format!("{scene}/999"),
        format!("{scene}/x"),
        scene.clone(),
        "scene9999_00/0".to_string(),
    ] {
        assert!(!index.is_cloud(&bad), "{bad}");
    }
    // A scene in scans/ that no split lists holds no cloud of a split.
    let listed: Vec<String> = Split::ALL
        .iter()
        .flat_map(|s| ds.scene_names(*s).unwrap())
        .collect();
    std::fs::write(ds.split_file(Split::Train), "").unwrap();
    std::fs::write(ds.split_file(Split::Val), "").unwrap();
    std::fs::write(ds.split_file(Split::Test), format!("{scene}\n")).unwrap();
    let mut index = ds.split_index().unwrap();
    assert!(index.is_cloud(&format!("{scene}/0")));
    let other = listed.iter().find(|s| **s != scene).unwrap();
    assert!(!index.is_cloud(&format!("{other}/0")), "{other}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn synthetic_data_reads_back_consistently() {
    let root = scratch("synth");
    let cfg = SynthConfig {
        rooms: 3,
        scans_per_room: 2,
        keyframes_per_scan: 6,
        seed: 5,
        ..Default::default()
    };
    let summary = generate(&root, &cfg).unwrap();
    let ds = ScanNetPR::open(&root).unwrap();
    for (i, split) in Split::ALL.iter().enumerate() {
        let set = ds.load_split(*split).unwrap();
        assert!(set.skipped.is_empty(), "{:?}", set.skipped);
        assert_eq!(set.frames.len(), summary.keyframes[i]);
        let names: Vec<&String> = set.scenes.iter().map(|(s, _)| s).collect();
        assert_eq!(names, summary.scenes[i].iter().collect::<Vec<_>>());
        for f in &set.frames {
            // input_pcd_0mean is input_pcd minus its mean: same points up to a shift.
            let a = read_ply(&f.raw, &ReadOptions::default()).unwrap();
            let b = read_ply(&f.cloud, &ReadOptions::default()).unwrap();
            assert_eq!(a.len(), b.len());
            assert_eq!(a.labels, b.labels);
            let mean: [f64; 3] = [0, 1, 2]
                .map(|k| b.points.iter().map(|p| p[k] as f64).sum::<f64>() / b.len() as f64);
            assert!(mean.iter().all(|m| m.abs() < 1e-4), "{mean:?}");
            // The positives never cross scans.
            let i = set.index_of(&f.id()).unwrap();
            assert!(set
                .positives(i)
                .iter()
                .all(|&j| set.frames[j].scene == f.scene));
        }
    }
    std::fs::remove_dir_all(&root).unwrap();
}

/// What a second black-box review found the reader took without a word, on copies of the real
/// fixture: a frame id two files share, poses that are no rigid transform, `.PLY` clouds, a
/// byte-order mark, a scene or pose path of the wrong kind, and scenes of two splits.
#[test]
fn layouts_the_reader_took_without_a_word() {
    let root = scratch("unsaid");
    copy_dir(Path::new(FIXTURE), &root);
    let scene = root.join("scans/scene9000_00");
    let load = || {
        ScanNetPR::open(&root)
            .unwrap()
            .without_cache()
            .load_split(Split::Test)
    };
    // `_15_` and `_015_` are one frame: an error naming both files, not two keyframes.
    for dir in ["input_pcd", "input_pcd_0mean"] {
        std::fs::copy(
            scene.join(dir).join("scene9000_00_15_sub.ply"),
            scene.join(dir).join("scene9000_00_015_sub.ply"),
        )
        .unwrap();
    }
    let e = load().unwrap_err().to_string();
    assert!(
        e.contains("scene9000_00_15_sub.ply")
            && e.contains("scene9000_00_015_sub.ply")
            && e.contains("frame 15 again"),
        "{e}"
    );
    for dir in ["input_pcd", "input_pcd_0mean"] {
        std::fs::remove_file(scene.join(dir).join("scene9000_00_015_sub.ply")).unwrap();
    }
    // A transposed pose (a column-major slip) and a scaled one are skipped with the reason.
    let pose = aegis::data::scannetpr::read_pose(&scene.join("pose/30.txt")).unwrap();
    let mut transposed = pose;
    for (r, row) in transposed.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = pose[c][r];
        }
    }
    aegis::data::scannetpr::write_pose(&scene.join("pose/30.txt"), &transposed).unwrap();
    let mut scaled = pose;
    for row in scaled.iter_mut().take(3) {
        for v in row.iter_mut().take(3) {
            *v *= 3.0;
        }
    }
    aegis::data::scannetpr::write_pose(&scene.join("pose/45.txt"), &scaled).unwrap();
    let set = load().unwrap();
    assert_eq!(set.frames.len(), 3);
    assert_eq!(set.skipped.len(), 2, "{:?}", set.skipped);
    assert_eq!(set.skipped[0].0, "scene9000_00/30");
    assert!(set.skipped[0].1.contains("bottom row"), "{:?}", set.skipped);
    assert_eq!(set.skipped[1].0, "scene9000_00/45");
    assert!(
        set.skipped[1]
            .1
            .contains("rotation block is off a rotation"),
        "{:?}",
        set.skipped
    );
    // A byte-order mark before a pose and before a split list is not part of the text.
    let mut bom = b"\xEF\xBB\xBF".to_vec();
    bom.extend(std::fs::read(Path::new(FIXTURE).join("scans/scene9000_00/pose/30.txt")).unwrap());
    std::fs::write(scene.join("pose/30.txt"), &bom).unwrap();
    std::fs::copy(
        Path::new(FIXTURE).join("scans/scene9000_00/pose/45.txt"),
        scene.join("pose/45.txt"),
    )
    .unwrap();
    let list = root.join("views/Tasks/Benchmark/scannetv2_test.txt");
    std::fs::write(&list, b"\xEF\xBB\xBFscene9000_00\r\n").unwrap();
    let set = load().unwrap();
    assert_eq!(set.frames.len(), 5, "{:?}", set.skipped);
    // A UTF-16 list is named as such.
    std::fs::write(&list, b"\xFF\xFEs\x00").unwrap();
    let e = load().unwrap_err().to_string();
    assert!(
        e.contains("scannetv2_test.txt") && e.contains("UTF-16"),
        "{e}"
    );
    std::fs::write(&list, "scene9000_00\n").unwrap();
    // Clouds named .PLY are clouds.
    for dir in ["input_pcd", "input_pcd_0mean"] {
        std::fs::rename(
            scene.join(dir).join("scene9000_00_60_sub.ply"),
            scene.join(dir).join("scene9000_00_60_sub.PLY"),
        )
        .unwrap();
    }
    let set = load().unwrap();
    assert_eq!(set.frames.len(), 5);
    assert!(set.frames[4].cloud.ends_with("scene9000_00_60_sub.PLY"));
    // Only one of the twins renamed: the other is found whatever its case.
    std::fs::rename(
        scene.join("input_pcd/scene9000_00_60_sub.PLY"),
        scene.join("input_pcd/scene9000_00_60_sub.ply"),
    )
    .unwrap();
    let set = load().unwrap();
    assert_eq!(set.frames.len(), 5);
    assert!(set.frames[4].raw.ends_with("scene9000_00_60_sub.ply"));
    // A pose that is a folder, and a scene that is a file, are named for what they are.
    std::fs::remove_file(scene.join("pose/0.txt")).unwrap();
    std::fs::create_dir(scene.join("pose/0.txt")).unwrap();
    let e = load().unwrap_err().to_string();
    assert!(e.contains("pose/0.txt") && e.contains("not a file"), "{e}");
    std::fs::remove_dir(scene.join("pose/0.txt")).unwrap();
    std::fs::copy(
        Path::new(FIXTURE).join("scans/scene9000_00/pose/0.txt"),
        scene.join("pose/0.txt"),
    )
    .unwrap();
    std::fs::write(&list, "scene9000_00\nscene9001_00\n").unwrap();
    std::fs::write(root.join("scans/scene9001_00"), b"").unwrap();
    let e = load().unwrap_err().to_string();
    assert!(
        e.contains("scene9001_00") && e.contains("is not a folder"),
        "{e}"
    );
    // The fixture lists its one scene in every split; what a split shares is said.
    let ds = ScanNetPR::open(FIXTURE).unwrap().without_cache();
    assert_eq!(
        ds.shared_scenes(Split::Test),
        vec![
            ("scene9000_00".to_string(), Split::Train),
            ("scene9000_00".to_string(), Split::Val)
        ]
    );
    std::fs::remove_dir_all(&root).unwrap();
}
