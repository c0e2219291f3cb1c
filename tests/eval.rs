//! The place-recognition protocol on hand-built scans with known answers.

use aegis::data::scannetpr::{Frame, SceneSet};
use aegis::data::Cloud;
use aegis::eval::{
    align_descriptors, build_database, by_turn, camera_axes, evaluate, first_non_finite,
    handcrafted_descriptor, paired_difference, scan_up, turn_about, CameraAxes, DescriptorFile,
    Keyframe, Recall, HANDCRAFTED_DIM,
};
use std::path::PathBuf;

fn kf(scan: &str, frame: u32, x: f64) -> Keyframe {
    Keyframe {
        scan: scan.into(),
        frame,
        centroid: [x, 0.0, 0.0],
        camera: None,
    }
}

/// One-hot 4-d descriptors make "which entry is nearest" obvious.
fn onehot(i: usize) -> Vec<f32> {
    let mut v = vec![0.0; 4];
    v[i] = 1.0;
    v
}

#[test]
fn database_spacing_frame_order_and_single_keyframe_scan() {
    // Given out of frame order on purpose: the protocol sorts by frame within each scan.
    let kfs = vec![
        kf("a", 30, 3.5),
        kf("a", 0, 0.0),
        kf("a", 10, 1.0),
        kf("b", 0, 0.0),
        kf("a", 20, 2.0),
        kf("a", 40, 5.0),
        kf("a", 50, 7.0),
    ];
    let db = build_database(&kfs);
    // a: frame 0 (x=0), frame 30 (x=3.5, >= 3 from 0), frame 50 (x=7, 3.5 from 3.5); b: its only frame.
    assert_eq!(db.entries, vec![1, 0, 6, 3]);
    assert_eq!(db.queries, vec![2, 4, 5]);
}

#[test]
fn exactly_three_metres_goes_to_the_database() {
    let kfs = vec![kf("s", 0, 0.0), kf("s", 1, 3.0), kf("s", 2, 2.999_999)];
    let db = build_database(&kfs);
    assert_eq!(db.entries, vec![0, 1]);
    assert_eq!(db.queries, vec![2]);
}

#[test]
fn match_at_2_99_is_correct_and_at_3_01_is_wrong() {
    let kfs = vec![
        kf("s", 0, 0.0),   // database
        kf("s", 10, 6.0),  // database (6 m from the first)
        kf("s", 20, 2.99), // query: 2.99 m from frame 0, 3.01 m from frame 10
        kf("s", 30, 3.01), // query: 3.01 m from frame 0, 2.99 m from frame 10
    ];
    // Query 20 looks like frame 10 (3.01 m away: wrong), then frame 0 (2.99 m: right).
    // Query 30 looks like frame 0 (3.01 m away: wrong), then frame 10 (2.99 m: right).
    let d: Vec<f32> = [
        onehot(0),
        onehot(1),
        vec![0.0, 1.0, 0.1, 0.0],
        vec![1.0, 0.0, 0.1, 0.0],
    ]
    .concat();
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!((r.queries, r.database), (2, 2));
    assert_eq!(r.recall, [0.0, 100.0, 100.0]);

    // Swap the looks: now both queries retrieve their 2.99 m neighbour first.
    let d: Vec<f32> = [
        onehot(0),
        onehot(1),
        vec![1.0, 0.0, 0.1, 0.0],
        vec![0.0, 1.0, 0.1, 0.0],
    ]
    .concat();
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!(r.recall, [100.0, 100.0, 100.0]);
}

#[test]
fn cross_scan_near_neighbour_is_wrong() {
    // Scan "b" has a keyframe at the very place of the query and the query's exact descriptor,
    // but it is another scan: wrong. The right answer (scan "a", 1 m away) ranks second.
    let kfs = vec![kf("a", 0, 0.0), kf("a", 1, 1.0), kf("b", 0, 1.0)];
    let d: Vec<f32> = [onehot(0), onehot(1), onehot(1)].concat();
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!((r.queries, r.database), (1, 2));
    assert_eq!(r.recall, [0.0, 100.0, 100.0]);
}

#[test]
fn ties_break_by_database_order() {
    // Two database entries at the same distance from the query: the earlier in database order
    // (scan name, then frame) ranks first.
    let d: Vec<f32> = [onehot(2), onehot(2), onehot(2)].concat();
    // Database order: "a"/0 (wrong: other scan), then "b"/0 (right). Query "b"/5.
    let kfs = vec![kf("b", 0, 0.0), kf("b", 5, 0.5), kf("a", 0, 0.0)];
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!(r.recall, [0.0, 100.0, 100.0]);
    // Rename so the right scan sorts first: now it wins the tie.
    let kfs = vec![kf("a", 0, 0.0), kf("a", 5, 0.5), kf("c", 0, 0.0)];
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!(r.recall, [100.0, 100.0, 100.0]);
}

#[test]
fn recall_is_cumulative_over_top_three_only() {
    // Four database entries (a/0 and scans b..d); the right one is 4th nearest: a miss at all k.
    let mut kfs = vec![kf("a", 0, 0.0), kf("a", 1, 0.1)];
    for s in ["b", "c", "d"] {
        kfs.push(kf(s, 0, 0.0));
    }
    let q = [0.0f32, 0.0, 0.0, 1.0];
    let d: Vec<f32> = [
        vec![0.0, 0.0, 0.0, -1.0], // a/0: far from the query
        q.to_vec(),
        vec![0.0, 0.0, 0.0, 0.9],
        vec![0.0, 0.0, 0.0, 0.8],
        vec![0.0, 0.0, 0.0, 0.7],
    ]
    .concat();
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!((r.queries, r.database), (1, 4));
    assert_eq!(r.recall, [0.0, 0.0, 0.0]);
}

/// Three queries of scan "a", right at rank 1, rank 3, and rank 2.
#[test]
fn camera_axes_come_from_the_pose_and_turns_are_about_the_vertical() {
    // A camera looking along world x with its image's down along -z (ScanNet's z-up world).
    let mut pose = [[0.0; 4]; 4];
    pose[0][2] = 2.0; // forward, not yet of unit length
    pose[2][1] = -1.0; // down
    pose[0][0] = 1.0;
    pose[3][3] = 1.0;
    let c = camera_axes(&pose).unwrap();
    assert_eq!(
        (c.right, c.down, c.forward),
        ([1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
    );
    pose[1][2] = f64::NAN;
    assert_eq!(camera_axes(&pose), None);
    let up = [0.0, 0.0, 1.0];
    let close = |a: Option<f64>, b: f64| assert!((a.unwrap() - b).abs() < 1e-9, "{a:?} {b}");
    // Pitch does not count, only the turn about the vertical; past 180 it turns back.
    close(turn_about(up, [1.0, 0.0, -0.3], [0.0, 1.0, 0.5]), 90.0);
    close(
        turn_about(up, [1.0, 0.0, 0.0], [-1.0, -1e-3, 0.0]),
        180.0 - 0.057_295_760_7,
    );
    close(
        turn_about([0.0, 1.0, 0.0], [1.0, 0.2, 0.0], [0.0, -0.4, 1.0]),
        90.0,
    );
    // A camera looking straight up or down has no heading to turn from.
    assert_eq!(turn_about(up, [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]), None);
}

/// A level camera turned `heading` degrees about the world's up axis (z or y) and pitched
/// `pitch` degrees down, in ScanNet's convention (x right, y down, z forward).
fn camera_pitched(heading: f64, pitch: f64, z_up: bool) -> CameraAxes {
    let (s, c) = heading.to_radians().sin_cos();
    let (sp, cp) = pitch.to_radians().sin_cos();
    // In a z-up world: right horizontal, forward tilted down, down = forward x right.
    let (right, forward, down) = ([s, -c, 0.0], [cp * c, cp * s, -sp], [-sp * c, -sp * s, -cp]);
    // A y-up world is the same scene with (x, y, z) -> (x, z, -y).
    let swap = |v: [f64; 3]| if z_up { v } else { [v[0], v[2], -v[1]] };
    CameraAxes {
        right: swap(right),
        down: swap(down),
        forward: swap(forward),
    }
}

fn camera(heading: f64, z_up: bool) -> CameraAxes {
    camera_pitched(heading, 6.0, z_up)
}

#[test]
fn a_scans_vertical_comes_from_its_level_cameras_whatever_their_pitch() {
    for (z_up, up) in [(true, [0.0, 0.0, 1.0]), (false, [0.0, 1.0, 0.0])] {
        let cams: Vec<CameraAxes> = [(0.0, 30.0), (40.0, 25.0), (100.0, 35.0)]
            .iter()
            .map(|&(h, p)| camera_pitched(h, p, z_up))
            .collect();
        let got = scan_up(&cams).unwrap();
        assert!((0..3).all(|i| (got[i] - up[i]).abs() < 1e-9), "{got:?}");
        // Turned from one another about that vertical, the pitch does not count.
        let t = turn_about(got, cams[0].forward, cams[2].forward).unwrap();
        assert!((t - 100.0).abs() < 1e-9, "{t}");
    }
    // Cameras that all face one way fall back to their mean up axis, tilted by their pitch.
    let one_way = [
        camera_pitched(10.0, 20.0, true),
        camera_pitched(11.0, 20.0, true),
    ];
    let got = scan_up(&one_way).unwrap();
    assert!((got[2] - 20f64.to_radians().cos()).abs() < 1e-3, "{got:?}");
    assert_eq!(scan_up(&[]), None);
}

#[test]
fn recall_by_turn_measures_each_query_against_its_nearest_database_view() {
    for z_up in [true, false] {
        let at = |frame, x, heading: Option<f64>| Keyframe {
            camera: heading.map(|h| camera(h, z_up)),
            ..kf("s", frame, x)
        };
        let kfs = vec![
            at(0, 0.0, Some(170.0)),   // database
            at(10, 6.0, Some(0.0)),    // database
            at(20, 1.0, Some(-170.0)), // query near frame 0: turned 20 degrees (across +-180)
            at(30, 4.0, Some(0.0)),    // query nearer frame 10 (2 m) than frame 0 (4 m): turned 0
            at(40, 2.5, Some(100.0)),  // query nearer frame 0 (2.5 m): turned 70
            at(50, 5.5, None),         // query without camera axes: in no bin
        ];
        // Queries 20 and 40 retrieve frame 0 first, 30 and 50 frame 10 after frame 0.
        let d: Vec<f32> = [
            onehot(0),
            onehot(1),
            onehot(0),
            vec![1.0, 0.9, 0.0, 0.0],
            onehot(0),
            vec![1.0, 0.9, 0.0, 0.0],
        ]
        .concat();
        let r = evaluate(&kfs, &d, 4).unwrap();
        assert_eq!(r.first_correct, vec![Some(0), Some(1), Some(0), Some(1)]);
        let bins = by_turn(&kfs, &r);
        let counts: Vec<usize> = bins.iter().map(|b| b.queries).collect();
        assert_eq!(counts, vec![2, 0, 1, 0], "z up: {z_up}");
        assert_eq!((bins[0].from, bins[0].to), (0.0, 30.0));
        // 0-30: query 20 right at once, query 30 at its second retrieval.
        assert_eq!(bins[0].recall, [50.0, 100.0, 100.0]);
        assert_eq!(bins[2].recall, [100.0, 100.0, 100.0]);
        assert_eq!(bins[1].recall, [0.0; 3]);
        // A turn of exactly 180 degrees falls in the last bin.
        let kfs = vec![at(0, 0.0, Some(90.0)), at(1, 1.0, Some(-90.0))];
        let r = evaluate(&kfs, &[onehot(0), onehot(0)].concat(), 4).unwrap();
        assert_eq!(by_turn(&kfs, &r)[3].queries, 1);
    }
}

fn mixed() -> Recall {
    let kfs = vec![
        kf("a", 0, 0.0),
        kf("a", 1, 0.5),
        kf("a", 2, 1.0),
        kf("a", 3, 1.5),
        kf("b", 0, 0.0),
        kf("c", 0, 0.0),
    ];
    let d: Vec<f32> = [
        onehot(0),
        onehot(0),                // rank 1: a/0
        vec![0.1, 0.0, 1.0, 0.9], // c (dist^2 0.82), b (1.02), a/0 (2.62): right at rank 3
        onehot(3),                // b (0), then a/0 and c tie (2): see below
        vec![0.0, 0.0, 0.0, 1.0], // b
        vec![0.0, 0.0, 1.0, 0.0], // c
    ]
    .concat();
    evaluate(&kfs, &d, 4).unwrap()
}

#[test]
fn mixed_queries_give_fractional_recall() {
    let r = mixed();
    assert_eq!((r.queries, r.database), (3, 3));
    // Query a/3 = onehot(3) equals b exactly; then a/0 and c tie at sqrt(2): a/0 comes first in
    // database order, so it is right at rank 2.
    let want = [100.0 / 3.0, 200.0 / 3.0, 100.0];
    for (got, want) in r.recall.iter().zip(want) {
        assert!((got - want).abs() < 1e-9, "{:?}", r.recall);
    }
}

#[test]
fn each_query_keeps_the_rank_of_its_first_correct_retrieval() {
    let r = mixed();
    assert_eq!(r.first_correct, [Some(0), Some(2), Some(1)]);
    // p = 1/3 on 3 queries: sqrt(p (1 - p) / 3) = 0.2722.
    assert!(
        (r.standard_error(1) - 27.2166).abs() < 1e-3,
        "{}",
        r.standard_error(1)
    );
    assert_eq!(r.standard_error(3), 0.0, "every query right at 3");
}

#[test]
fn paired_differences_compare_query_by_query() {
    let a = mixed();
    // b: the first query missed, the second right at rank 1, the third at rank 2.
    let b = Recall {
        first_correct: vec![None, Some(0), Some(1)],
        recall: [100.0 / 3.0, 200.0 / 3.0, 200.0 / 3.0],
        ..a.clone()
    };
    let d = paired_difference(&a, &b).unwrap();
    // At k = 1 and 2 the per-query differences are (1, -1, 0): mean 0, variance 1, so the
    // standard error is sqrt(1 / 3). At k = 3 they are (1, 0, 0): mean 1/3, variance 1/3.
    let want_points = [0.0, 0.0, 100.0 / 3.0];
    let want_se = [100.0 / 3f64.sqrt(), 100.0 / 3f64.sqrt(), 100.0 / 3.0];
    for k in 0..3 {
        assert!((d.points[k] - want_points[k]).abs() < 1e-9, "{d:?}");
        assert!((d.standard_error[k] - want_se[k]).abs() < 1e-9, "{d:?}");
        assert!((d.points[k] - (a.recall[k] - b.recall[k])).abs() < 1e-9);
    }
    // A method against itself differs by nothing, with no error.
    let same = paired_difference(&a, &a).unwrap();
    assert_eq!(same.points, [0.0; 3]);
    assert_eq!(same.standard_error, [0.0; 3]);
    // Different query sets do not pair.
    let fewer = Recall {
        first_correct: vec![Some(0)],
        ..a.clone()
    };
    assert!(paired_difference(&a, &fewer).is_none());
}

#[test]
fn no_queries_and_bad_shapes() {
    let kfs = vec![kf("a", 0, 0.0), kf("b", 0, 0.0)];
    let r = evaluate(&kfs, &[onehot(0), onehot(1)].concat(), 4).unwrap();
    assert_eq!((r.queries, r.database), (0, 2));
    assert_eq!(r.recall, [0.0; 3]);
    assert!(evaluate(&kfs, &[0.0; 7], 4).is_err());
    assert!(evaluate(&kfs, &[], 0).is_err());
}

#[test]
fn nan_descriptors_rank_last() {
    let kfs = vec![kf("a", 0, 0.0), kf("a", 1, 1.0), kf("b", 0, 0.0)];
    let d: Vec<f32> = [onehot(0), onehot(1), vec![f32::NAN; 4]].concat();
    // b/0's descriptor is NaN: it ranks after a/0 whatever the order.
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!(r.recall, [100.0; 3]);
    let d: Vec<f32> = [vec![f32::NAN; 4], onehot(1), onehot(1)].concat();
    let r = evaluate(&kfs, &d, 4).unwrap();
    assert_eq!(r.recall, [0.0, 100.0, 100.0]);
}

#[test]
fn handcrafted_descriptor_is_normalised_and_separates_colours() {
    let pts: Vec<[f32; 3]> = (0..100)
        .map(|i| [0.0, i as f32 * 0.02 - 1.0, 2.0])
        .collect();
    let red = Cloud {
        points: pts.clone(),
        colors: Some(vec![[0.9, 0.1, 0.1]; 100]),
        labels: None,
    };
    let blue = Cloud {
        colors: Some(vec![[0.1, 0.1, 0.9]; 100]),
        ..red.clone()
    };
    let dr = handcrafted_descriptor(&red);
    let db = handcrafted_descriptor(&blue);
    assert_eq!(dr.len(), HANDCRAFTED_DIM);
    let norm = dr.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    let dist: f32 = dr.iter().zip(&db).map(|(a, b)| (a - b).powi(2)).sum();
    assert!(dist > 0.5, "red and blue clouds too close: {dist}");
    // Same colours, different height profile (a flat cloud): differs only in the height block.
    let flat = Cloud {
        points: pts.iter().map(|p| [p[1], 0.0, 2.0]).collect(),
        ..red.clone()
    };
    let df = handcrafted_descriptor(&flat);
    let dist_h: f32 = dr.iter().zip(&df).map(|(a, b)| (a - b).powi(2)).sum();
    assert!(dist_h > 0.1, "height histogram ignored: {dist_h}");
    assert!(handcrafted_descriptor(&Cloud::default())
        .iter()
        .all(|&v| v == 0.0));
}

/// A split of hand-built frames (scene, frame id), scenes in the order given.
fn split_of(frames: &[(&str, u32)]) -> SceneSet {
    let mut set = SceneSet::default();
    for &(scene, frame) in frames {
        if set.scenes.last().is_none_or(|(s, _)| s != scene) {
            let at = set.frames.len();
            set.scenes.push((scene.to_string(), at..at));
        }
        set.frames.push(Frame {
            scene: scene.into(),
            frame,
            cloud: PathBuf::from(format!("{scene}_{frame}_sub.ply")),
            raw: PathBuf::new(),
            pose: [[0.0; 4]; 4],
            centroid: [0.0; 3],
        });
        set.scenes.last_mut().unwrap().1.end += 1;
    }
    set
}

/// Rows of 2-d descriptors `[row, row]` named by `ids`, as read from `d.npy` and `d.ids.txt`.
fn rows(ids: &[&str]) -> DescriptorFile {
    DescriptorFile {
        npy: "/data/d.npy".into(),
        ids_path: "/data/d.ids.txt".into(),
        ids: ids.iter().map(|s| s.to_string()).collect(),
        rows: ids.len(),
        dim: 2,
        values: (0..ids.len()).flat_map(|i| [i as f32; 2]).collect(),
    }
}

fn align_err(set: &SceneSet, file: &DescriptorFile) -> String {
    align_descriptors(set, file, |_| false)
        .unwrap_err()
        .to_string()
}

#[test]
fn rows_are_reordered_to_the_frames_of_the_split() {
    let set = split_of(&[("a", 0), ("a", 5), ("b", 1)]);
    let got = align_descriptors(&set, &rows(&["b/1", "a/0", "a/5"]), |_| false).unwrap();
    assert_eq!(got.descriptors, [1.0, 1.0, 2.0, 2.0, 0.0, 0.0]);
    assert_eq!(got.ignored, 0);
}

#[test]
fn non_finite_rows_are_errors_naming_the_npy_and_the_cloud() {
    let set = split_of(&[("a", 0), ("a", 5), ("b", 1)]);
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut file = rows(&["a/0", "a/5", "b/1"]);
        file.values[3] = bad;
        file.values[5] = bad;
        assert_eq!(first_non_finite(&file.values, 2), Some(1));
        let e = align_err(&set, &file);
        assert!(
            e.contains("/data/d.npy") && e.contains("a/5") && e.contains("row 1"),
            "{bad}: {e}"
        );
    }
    // Every value NaN: the first row is named, and no recall comes out.
    let mut file = rows(&["a/0", "a/5", "b/1"]);
    file.values.fill(f32::NAN);
    let e = align_err(&set, &file);
    assert!(e.contains("/data/d.npy") && e.contains("a/0"), "{e}");
    assert_eq!(first_non_finite(&[1.0, 2.0, 3.0, 4.0], 2), None);
}

#[test]
fn alignment_errors_name_the_files() {
    let set = split_of(&[("a", 0), ("a", 5), ("b", 1)]);
    let e = align_err(&set, &rows(&["a/0", "a/5", "b/1", "a/0"]));
    assert!(
        e.contains("/data/d.ids.txt") && e.contains("a/0 appears twice"),
        "{e}"
    );
    let e = align_err(&set, &rows(&["a/0", "a/5", "b/1", "b/7"]));
    assert!(
        e.contains("/data/d.ids.txt") && e.contains("b/7") && e.contains("no split"),
        "{e}"
    );
    let e = align_err(&set, &rows(&["a/0", "b/1"]));
    assert!(e.contains("/data/d.ids.txt") && e.contains("a/5"), "{e}");
    // Shape [3, 0]: three ids, no values.
    let file = DescriptorFile {
        dim: 0,
        values: Vec::new(),
        ..rows(&["a/0", "a/5", "b/1"])
    };
    let e = align_err(&set, &file);
    assert!(
        e.contains("/data/d.npy") && e.contains("dimension 0"),
        "{e}"
    );
    // More ids than rows.
    let file = DescriptorFile {
        ids: vec!["a/0".into(), "a/5".into(), "b/1".into(), "c/0".into()],
        ..rows(&["a/0", "a/5", "b/1"])
    };
    let e = align_err(&set, &file);
    assert!(
        e.contains("/data/d.ids.txt") && e.contains("/data/d.npy") && e.contains("4 ids for 3"),
        "{e}"
    );
}

#[test]
fn rows_of_other_clouds_of_the_data_set_are_left_out() {
    // The rows of a whole data set: "t/*" is another split's scene, "a/9" a frame the split
    // skips; "x/1" is no cloud at all.
    let set = split_of(&[("a", 0), ("a", 5), ("b", 1)]);
    let elsewhere = |id: &str| id.starts_with("t/") || id == "a/9";
    let file = rows(&["t/0", "a/0", "t/3", "a/5", "a/9", "b/1"]);
    let got = align_descriptors(&set, &file, elsewhere).unwrap();
    assert_eq!(got.ignored, 3);
    assert_eq!(got.descriptors, [1.0, 1.0, 3.0, 3.0, 5.0, 5.0]);
    // A misspelt id is still an error, and so is a frame of the split without a row.
    let e = align_descriptors(&set, &rows(&["t/0", "a/0", "a/5", "b/1", "x/1"]), elsewhere)
        .unwrap_err()
        .to_string();
    assert!(e.contains("x/1") && e.contains("/data/d.ids.txt"), "{e}");
    let e = align_descriptors(&set, &rows(&["t/0", "a/0", "b/1"]), elsewhere)
        .unwrap_err()
        .to_string();
    assert!(e.contains("a/5"), "{e}");
    // Rows left out are left out whatever they hold (a NaN there failed the evaluation of
    // the other rows), but an id twice is an error of the file whichever split it is of (it
    // was accepted for another split's rows).
    let mut file = rows(&["t/0", "a/0", "a/5", "b/1"]);
    file.values[0] = f32::NAN;
    let got = align_descriptors(&set, &file, elsewhere).unwrap();
    assert_eq!(got.ignored, 1);
    let e = align_descriptors(&set, &rows(&["t/0", "a/0", "a/5", "t/0", "b/1"]), elsewhere)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("t/0 appears twice (ids 1 and 4 of the file"),
        "{e}"
    );
}
