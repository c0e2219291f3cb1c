//! The `aegis` binary as a user runs it: JSON shapes, exit codes, and errors that name the file.

use std::process::Command;

fn aegis(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(args)
        .output()
        .expect("run aegis")
}

/// A fresh synthetic ScanNetPR of `rooms` rooms, one scan each, in a temporary folder named
/// after `tag` (the caller removes it).
fn synth(tag: &str, rooms: usize, keyframes: usize) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("aegis-{tag}-{}", std::process::id()));
    let (r, k) = (rooms.to_string(), keyframes.to_string());
    let out = aegis(&[
        "synth",
        "--out",
        dir.to_str().unwrap(),
        "--rooms",
        &r,
        "--scans-per-room",
        "1",
        "--keyframes-per-scan",
        &k,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

fn fixture(name: &str) -> String {
    format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn devices_json_lists_adapters() {
    let out = aegis(&["devices", "--json"]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = v.as_array().unwrap();
    assert!(!list.is_empty());
    for key in ["name", "backend", "device_type", "driver"] {
        assert!(list[0][key].is_string(), "{key} missing");
    }
}

#[test]
fn doctor_passes_and_unknown_adapter_fails() {
    let out = aegis(&["doctor"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("loop-200000"));
    let out = aegis(&["doctor", "--adapter", "no-such-adapter-xyz"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("available adapters"));
}

#[test]
fn info_json_on_a_real_open3d_file() {
    let out = aegis(&[
        "info",
        &fixture("redwood_frame0_raw_open3d_ascii.ply"),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["points"], 20163);
    assert_eq!(v["has_color"], true);
    assert_eq!(v["has_label"], false);
    assert_eq!(v["bbox_min"].as_array().unwrap().len(), 3);
    assert!(v["fields"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f == "x:double" || f == "x:float"));
}

#[test]
fn broken_files_are_named_in_the_error() {
    for f in [
        "broken_truncated_binary.ply",
        "broken_not_ply.ply",
        "broken_nan.ply",
    ] {
        let path = fixture(f);
        let out = aegis(&["info", &path]);
        assert!(!out.status.success(), "{f} accepted");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(f),
            "{f}: error does not name the file"
        );
    }
}

#[test]
fn subsample_then_pyramid_json() {
    let dir = std::env::temp_dir().join(format!("aegis-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out_ply = dir.join("sub.ply");
    let out = aegis(&[
        "subsample",
        &fixture("redwood_frame0_raw_open3d_ascii.ply"),
        out_ply.to_str().unwrap(),
        "--voxel",
        "0.08",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = aegis(&[
        "pyramid",
        out_ply.to_str().unwrap(),
        "--preset",
        "tiny",
        "--limits",
        "30,30,40,40,40",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let levels = v["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 5);
    for key in [
        "points",
        "dl",
        "radius",
        "limit",
        "mean_neighbors",
        "max_neighbors",
        "truncated_fraction",
    ] {
        assert!(levels[0][key].is_number(), "{key}");
    }
    assert!(v["time_ms"].as_f64().unwrap() > 0.0);
    assert!(levels[0]["points"].as_u64().unwrap() <= 2000);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn synth_then_calibrate_writes_limits_beside_the_data() {
    let dir = synth("cal", 3, 4);
    let d = dir.to_str().unwrap();
    let out = aegis(&[
        "calibrate",
        "--data",
        d,
        "--clouds",
        "8",
        "--preset",
        "tiny",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cal = aegis::pyramid::Calibration::load(&dir)
        .unwrap()
        .expect("calibration file");
    assert!(cal.limits.iter().all(|&l| l >= 1));
    assert_eq!(cal.max_points, Some(2000));
    // Deformable levels search 6 dl, rigid ones 2.5 dl: their neighbourhoods are larger.
    assert!(cal.limits[2] > cal.limits[0], "{:?}", cal.limits);
    // A data set without a train split is an error naming the file.
    let out = aegis(&["calibrate", "--data", "/nonexistent-aegis-data"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nonexistent-aegis-data"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_of_descriptor_files_matches_the_builtin_method() {
    use aegis::data::scannetpr::{ScanNetPR, Split};
    let dir = synth("eval", 5, 8);
    let d = dir.to_str().unwrap();
    let builtin = aegis(&["eval", "--data", d, "--method", "handcrafted", "--json"]);
    assert!(
        builtin.status.success(),
        "{}",
        String::from_utf8_lossy(&builtin.stderr)
    );
    let builtin: serde_json::Value = serde_json::from_slice(&builtin.stdout).unwrap();

    // The same descriptors written by "another method", rows in reverse order.
    let set = ScanNetPR::open(&dir)
        .unwrap()
        .load_split(Split::Test)
        .unwrap();
    let mut ids = Vec::new();
    let mut rows = Vec::new();
    for f in set.frames.iter().rev() {
        let cloud = aegis::data::ply::read_ply(&f.cloud, &Default::default()).unwrap();
        rows.extend(aegis::eval::handcrafted_descriptor(&cloud));
        ids.push(f.id());
    }
    let npy = dir.join("d.npy");
    let idf = dir.join("ids.txt");
    aegis::data::npy::write_npy_f32(&npy, ids.len(), aegis::eval::HANDCRAFTED_DIM, &rows).unwrap();
    aegis::data::npy::write_ids(&idf, &ids).unwrap();
    let out = aegis(&[
        "eval",
        "--data",
        d,
        "--descriptors",
        npy.to_str().unwrap(),
        "--ids",
        idf.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let from_file: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(builtin, from_file);
    assert!(from_file["queries"].as_u64().unwrap() > 0);

    // One id short: an error that says which cloud has no descriptor.
    aegis::data::npy::write_npy_f32(
        &npy,
        ids.len() - 1,
        aegis::eval::HANDCRAFTED_DIM,
        &rows[aegis::eval::HANDCRAFTED_DIM..],
    )
    .unwrap();
    aegis::data::npy::write_ids(&idf, &ids[1..]).unwrap();
    let out = aegis(&[
        "eval",
        "--data",
        d,
        "--descriptors",
        npy.to_str().unwrap(),
        "--ids",
        idf.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(&ids[0]),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_with_weights_runs_the_whole_model() {
    let dir = synth("evalw", 3, 4);
    let d = dir.to_str().unwrap();
    let w = dir.join("w.safetensors");
    let out = aegis(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = aegis(&[
        "eval",
        "--data",
        d,
        "--weights",
        w.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["queries"].as_u64().unwrap() > 0);
    for k in ["1", "2", "3"] {
        let r = v["recall"][k].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&r), "{k}: {r}");
    }
    // Recall is cumulative.
    assert!(v["recall"]["1"].as_f64() <= v["recall"]["3"].as_f64());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn extract_shards_partition_the_inputs_and_agree_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("aegis-extract-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let w = dir.join("w.safetensors");
    assert!(
        aegis(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()])
            .status
            .success()
    );
    let root = fixture("redwood-scannetpr");
    let run = |out: &str, extra: &[&str]| {
        let npy = dir.join(out);
        let mut a = vec![
            "extract",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            &root,
            "--out",
            npy.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        let o = aegis(&a);
        (o, npy)
    };
    let read = |npy: &std::path::Path| {
        let ([rows, cols], v) = aegis::data::npy::read_npy_f32(npy).unwrap();
        let ids = aegis::data::npy::read_ids(&npy.with_extension("ids.txt")).unwrap();
        assert_eq!(ids.len(), rows);
        (ids, v, cols)
    };
    let (o, all) = run("all.npy", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (ids, v, d) = read(&all);
    assert_eq!(
        ids.len(),
        5,
        "the five zero-mean frames, not their input_pcd twins"
    );
    assert!(ids.iter().all(|i| i.starts_with("scene9000_00/")));
    let mut seen = Vec::new();
    for s in ["0/2", "1/2"] {
        let (o, part) = run(&format!("part{}.npy", &s[..1]), &["--shard", s]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let (pids, pv, _) = read(&part);
        for (k, id) in pids.iter().enumerate() {
            let j = ids.iter().position(|x| x == id).unwrap();
            assert_eq!(
                &pv[k * d..(k + 1) * d],
                &v[j * d..(j + 1) * d],
                "{id}: same cloud, same bits"
            );
            seen.push(id.clone());
        }
    }
    seen.sort();
    let mut want = ids.clone();
    want.sort();
    assert_eq!(seen, want, "shards are disjoint and cover the inputs");
    // A broken file is reported and skipped: failure unless --keep-going.
    let bad = fixture("broken_truncated_binary.ply");
    let (o, _) = run("bad.npy", &["--input", &bad]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("broken_truncated_binary.ply"));
    let (o, badnpy) = run("bad2.npy", &["--input", &bad, "--keep-going"]);
    assert!(o.status.success());
    assert_eq!(read(&badnpy).0.len(), 5);
    std::fs::remove_dir_all(&dir).unwrap();
}
