//! The `aegis` binary as a user runs it: JSON shapes, exit codes, and errors that name the file.

use std::path::Path;
use std::process::Command;

fn aegis(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(args)
        .output()
        .expect("run aegis")
}

/// `aegis args`, which must succeed (its stderr is the failure message).
fn aegis_ok(args: &[&str]) -> std::process::Output {
    let out = aegis(args);
    assert!(
        out.status.success(),
        "aegis {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The arguments of `aegis eval --data DIR --descriptors NPY --ids IDS`, then `extra`.
fn eval_files<'a>(dir: &'a Path, npy: &'a Path, ids: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let path = |p: &'a Path| p.to_str().unwrap();
    let mut a = vec![
        "eval",
        "--data",
        path(dir),
        "--descriptors",
        path(npy),
        "--ids",
        path(ids),
    ];
    a.extend_from_slice(extra);
    a
}

/// A fresh synthetic ScanNetPR of `rooms` rooms, one scan each, in a temporary folder named
/// after `tag` (the caller removes it).
fn synth(tag: &str, rooms: usize, keyframes: usize) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("aegis-{tag}-{}", std::process::id()));
    let (r, k) = (rooms.to_string(), keyframes.to_string());
    aegis_ok(&[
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
    // With the optional features turned off, a feature the adapter has is said to be off,
    // not missing from the adapter.
    let devices: serde_json::Value =
        serde_json::from_slice(&aegis_ok(&["devices", "--json"]).stdout).unwrap();
    let has_subgroups = devices[0]["caps"]["subgroups"] == true;
    let out = Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(["doctor", "--adapter", devices[0]["name"].as_str().unwrap()])
        .env("AEGIS_NO_OPTIONAL_FEATURES", "1")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    let line = text.lines().find(|l| l.contains("subgroups")).unwrap();
    let says = if has_subgroups {
        "turned off"
    } else {
        "not on this adapter"
    };
    assert!(line.contains(says), "{line}");
}

#[test]
fn info_json_on_a_real_open3d_file() {
    let out = aegis_ok(&[
        "info",
        &fixture("redwood_frame0_raw_open3d_ascii.ply"),
        "--json",
    ]);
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

/// `aegis info X | head -0`: the reader is gone before the first line. The process must end
/// as Unix tools do (by SIGPIPE), not panic with exit code 101 and a backtrace.
#[cfg(unix)]
/// A file with some colour channels but not all three has no colour to aegis, and info says
/// which one is missing.
#[test]
fn info_names_a_missing_colour_channel() {
    let dir = fresh_dir("info-rg");
    let ply = dir.join("rg.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
         property float z\nproperty uchar red\nproperty uchar green\nend_header\n\
         0 0 0 1 2\n1 0 0 3 4\n",
    )
    .unwrap();
    let out = aegis_ok(&["info", ply.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("colour    no (red and green without blue"),
        "{text}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_closed_stdout_ends_the_process_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let o = Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(["info", &fixture("scene9000_00_0_sub.ply")])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run aegis");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    // 13: SIGPIPE on Linux and the BSDs.
    assert_eq!(o.status.signal(), Some(13), "{:?}: {stderr}", o.status);
}

/// Same seed, same bytes: the safetensors header (its metadata a `HashMap` in the safetensors
/// crate) is written in sorted order, so two processes write identical files.
#[test]
fn init_writes_the_same_bytes_for_the_same_seed() {
    let dir = std::env::temp_dir().join(format!("aegis-init-bytes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let files: Vec<Vec<u8>> = (0..3)
        .map(|i| {
            let w = dir.join(format!("w{i}.safetensors"));
            aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
            std::fs::read(&w).unwrap()
        })
        .collect();
    assert!(files[1] == files[0] && files[2] == files[0]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A bad flag is named as the problem, not the file it was given with.
#[test]
fn bad_flags_are_named_not_the_files_beside_them() {
    let ply = fixture("scene9000_00_0_sub.ply");
    let out = std::env::temp_dir().join(format!("aegis-flags-{}.ply", std::process::id()));
    let out = out.to_str().unwrap();
    let ids = fixture("redwood-scannetpr/views/Tasks/Benchmark/scannetv2_test.txt");
    let root = fixture("redwood-scannetpr");
    let tiny = fixture("tiny_stage1_synth.safetensors");
    let s1 = [
        "train",
        "--stage",
        "1",
        "--data",
        "nonexistent-aegis-data",
        "--out",
        out,
    ];
    let s1_mined = [&s1[..], &["--hard-negatives", "2", "--no-attention"]].concat();
    let s1_into_file = [&s1[..s1.len() - 1], &[ply.as_str()]].concat();
    let s2 = [
        "train",
        "--stage",
        "2",
        "--data",
        "nonexistent-aegis-data",
        "--out",
        out,
    ];
    let s2_unaugmented = [&s2[..], &["--no-augment"]].concat();
    let s2_deform = [&s2[..], &["--deform-fitting-power", "0.5"]].concat();
    let cases: [(&[&str], &str); 12] = [
        (
            &[
                "eval",
                "--data",
                &root,
                "--method",
                "handcrafted",
                "--batch",
                "3",
            ],
            "--batch sets how --weights",
        ),
        (
            &s1_mined,
            "--no-attention, --hard-negatives applies to stage 2 only",
        ),
        (&s2_unaugmented, "--no-augment applies to stage 1 only"),
        (&s2_deform, "--deform-fitting-power applies to stage 1 only"),
        (
            &[
                "features",
                "--weights",
                &tiny,
                "--input",
                &ply,
                "--out",
                out,
                "--preset",
                "paper",
            ],
            "of preset tiny, not paper",
        ),
        (
            // The run folder is checked before the data set is read.
            &s1_into_file,
            "is a file, not a run folder",
        ),
        (
            &["pyramid", &ply, "--limits", "100000000,1,1,1,1"],
            "--limits takes",
        ),
        (
            &[
                "train", "--stage", "1", "--data", &root, "--out", out, "--limits", "1,2",
            ],
            "--limits takes",
        ),
        (&["subsample", &ply, out, "--voxel", "0"], "--voxel must be"),
        (
            &["subsample", &ply, out, "--voxel", "inf"],
            "--voxel must be",
        ),
        (&["calibrate", "--data", &ply], "a file, not a folder"),
        (
            &[
                "eval",
                "--data",
                &root,
                "--ids",
                &ids,
                "--method",
                "handcrafted",
            ],
            "--ids IDS.txt names the rows of a --descriptors",
        ),
    ];
    for (args, says) in cases {
        let o = aegis(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
    assert!(!Path::new(out).exists());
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
    // A file that is not there: named, and the OS's reason said once. (Synthetic data in a
    // temporary folder: eval writes a centroid cache beside the data it reads.)
    let data = synth("missing-npy", 3, 3);
    let missing = data.join("no-such-descriptors.npy");
    let out = aegis(&eval_files(&data, &missing, &missing, &[]));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no-such-descriptors.npy"),
        "{err}"
    );
    assert_eq!(err.matches("os error").count(), 1, "{err}");
    std::fs::remove_dir_all(&data).unwrap();
}

#[test]
fn subsample_then_pyramid_json() {
    let dir = std::env::temp_dir().join(format!("aegis-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out_ply = dir.join("sub.ply");
    aegis_ok(&[
        "subsample",
        &fixture("redwood_frame0_raw_open3d_ascii.ply"),
        out_ply.to_str().unwrap(),
        "--voxel",
        "0.08",
    ]);
    let out = aegis_ok(&[
        "pyramid",
        out_ply.to_str().unwrap(),
        "--preset",
        "tiny",
        "--limits",
        "30,30,40,40,40",
        "--json",
    ]);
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
    // Cells too small for the cloud's extent: an error naming the file, nothing written.
    let tiny_cells = dir.join("tiny-cells.ply");
    let input = fixture("redwood_frame0_raw_open3d_ascii.ply");
    let o = aegis(&[
        "subsample",
        &input,
        tiny_cells.to_str().unwrap(),
        "--voxel",
        "1e-9",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("redwood_frame0_raw_open3d_ascii.ply"),
        "{err}"
    );
    assert!(!tiny_cells.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn synth_then_calibrate_writes_limits_beside_the_data() {
    let dir = synth("cal", 3, 4);
    let d = dir.to_str().unwrap();
    aegis_ok(&[
        "calibrate",
        "--data",
        d,
        "--clouds",
        "8",
        "--preset",
        "tiny",
    ]);
    let cal = aegis::pyramid::Calibration::load(&dir)
        .unwrap()
        .expect("calibration file");
    assert!(cal.limits.iter().all(|&l| l >= 1));
    assert_eq!(cal.max_points, Some(2000));
    // Deformable levels search 6 dl, rigid ones 2.5 dl: their neighbourhoods are larger.
    assert!(cal.limits[2] > cal.limits[0], "{:?}", cal.limits);
    // No clouds is a usage error that leaves the calibration as it was.
    let out = aegis(&[
        "calibrate",
        "--data",
        d,
        "--clouds",
        "0",
        "--preset",
        "tiny",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--clouds 0"));
    assert_eq!(
        aegis::pyramid::Calibration::load(&dir).unwrap(),
        Some(cal.clone())
    );
    // A calibration with a limit of 0 is an error naming its file.
    let file = dir.join(aegis::pyramid::CALIBRATION_FILE);
    let text = std::fs::read_to_string(&file).unwrap();
    let zeroed = text.replacen(&format!("{},", cal.limits[0]), "0,", 1);
    assert_ne!(zeroed, text);
    std::fs::write(&file, zeroed).unwrap();
    let e = aegis::pyramid::Calibration::load(&dir)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(aegis::pyramid::CALIBRATION_FILE) && e.contains("at least 1"),
        "{e}"
    );
    // A data set without a train split is an error naming the file.
    let out = aegis(&["calibrate", "--data", "/nonexistent-aegis-data"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("nonexistent-aegis-data: no such folder"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_of_descriptor_files_matches_the_builtin_method() {
    use aegis::data::scannetpr::{ScanNetPR, Split};
    let dir = synth("eval", 5, 8);
    let d = dir.to_str().unwrap();
    let builtin = aegis_ok(&["eval", "--data", d, "--method", "handcrafted", "--json"]);
    let builtin: serde_json::Value = serde_json::from_slice(&builtin.stdout).unwrap();
    // Neighbour limits are for the model only.
    let o = aegis(&[
        "eval",
        "--data",
        d,
        "--method",
        "handcrafted",
        "--limits",
        "8,8,8,8,8",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "--limits without --weights is a usage error"
    );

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
    let out = aegis_ok(&eval_files(Path::new(d), &npy, &idf, &["--json"]));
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
    let out = aegis(&eval_files(Path::new(d), &npy, &idf, &[]));
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(&ids[0]),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The recall grouped by the camera's turn covers every query of the synthetic split (each of
/// its cameras has a heading), and its bins' recalls weighted by their queries give the whole
/// split's.
fn check_turns(v: &serde_json::Value) {
    let bins = v["by_turn"].as_array().unwrap();
    assert_eq!(bins.len(), 4, "{v}");
    let n: u64 = bins.iter().map(|b| b["queries"].as_u64().unwrap()).sum();
    assert_eq!(n, v["queries"].as_u64().unwrap(), "{v}");
    for b in bins {
        // An empty bin has no recall (null), not a recall of 0.
        assert_eq!(b["queries"] == 0, b["recall"].is_null(), "{v}");
    }
    for k in ["1", "2", "3"] {
        let hits: f64 = bins
            .iter()
            .filter(|b| b["queries"] != 0)
            .map(|b| b["recall"][k].as_f64().unwrap() * b["queries"].as_f64().unwrap())
            .sum();
        let whole = v["recall"][k].as_f64().unwrap();
        assert!((hits / n as f64 - whole).abs() < 1e-9, "{k}: {v}");
    }
}

#[test]
fn eval_with_weights_runs_the_whole_model() {
    let dir = synth("evalw", 3, 4);
    let d = dir.to_str().unwrap();
    let w = dir.join("w.safetensors");
    aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    let out = aegis_ok(&[
        "eval",
        "--data",
        d,
        "--weights",
        w.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["queries"].as_u64().unwrap() > 0);
    for k in ["1", "2", "3"] {
        let r = v["recall"][k].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&r), "{k}: {r}");
    }
    // Recall is cumulative.
    assert!(v["recall"]["1"].as_f64() <= v["recall"]["3"].as_f64());
    check_turns(&v);
    // With neighbour limits the clouds are described in batches, to the same result at any
    // batch size (batches of 3 leave a short last one for the split of 4 keyframes).
    let with = |batch: &str| {
        let out = aegis_ok(&[
            "eval",
            "--data",
            d,
            "--weights",
            w.to_str().unwrap(),
            "--limits",
            "8,15,60,60,60",
            "--batch",
            batch,
            "--json",
        ]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    assert_eq!(with("1"), with("3"));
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
    assert_eq!(
        seen, ids,
        "the shards, concatenated in order, are the unsharded run's rows"
    );
    // A job array wider than the clouds: some shards write empty parts (here 0 of 8 of the 5
    // clouds).
    let (o, part) = run("part7.npy", &["--shard", "0/8"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (pids, pv, pd) = read(&part);
    assert!(pids.is_empty() && pv.is_empty() && pd == d, "{pids:?} {pd}");
    // A broken file is reported and skipped: failure unless --keep-going.
    let bad = fixture("broken_truncated_binary.ply");
    let (o, _) = run("bad.npy", &["--input", &bad]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    let line = err
        .lines()
        .find(|l| l.starts_with("skipped "))
        .unwrap_or_else(|| panic!("no skipped line in {err}"));
    assert!(line.contains("truncated body"), "the reason: {line}");
    assert_eq!(
        line.matches("broken_truncated_binary.ply").count(),
        1,
        "the file named once: {line}"
    );
    let (o, badnpy) = run("bad2.npy", &["--input", &bad, "--keep-going"]);
    assert!(o.status.success());
    assert_eq!(read(&badnpy).0.len(), 5);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A room-like cloud of `n` points with colours: floor, two walls and a table top, `scale`
/// metres wide (seeded).
fn room(seed: u64, n: usize, scale: f32) -> aegis::data::Cloud {
    let mut rng = aegis::rng::Rng::new(seed);
    let points = (0..n)
        .map(|i| {
            let (u, v) = (scale * (rng.f32() - 0.5), 0.75 * scale * (rng.f32() - 0.5));
            match i % 4 {
                0 => [u, v, -1.0],
                1 => [u, 0.375 * scale, v * 0.7],
                2 => [-0.5 * scale, v, u * 0.5],
                _ => [0.3 * u, 0.3 * v, -0.25],
            }
        })
        .collect();
    aegis::data::Cloud {
        colors: Some((0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()),
        labels: None,
        points,
    }
}

#[test]
fn describe_batch_gives_each_cloud_the_bits_it_gets_alone() {
    use aegis::model::{init_model, ModelConfig, Preset};
    use aegis::train::stage2::Embedder;
    let gpu = match aegis::Gpu::new() {
        Ok(g) => g,
        Err(e) => panic!("the test suite needs a Vulkan adapter: {e}"),
    };
    let cfg = ModelConfig::new(Preset::Tiny);
    let weights = init_model(&cfg, 7);
    // Limits below the clouds' largest neighbourhoods, so truncation is part of what must not
    // depend on the batch.
    let model = Embedder::new(&gpu, &weights, None, Some([20, 30, 60, 60, 30])).unwrap();
    // `a` and `c` are over the tiny cap after the level-0 grid; `b` is small and sparse.
    let (a, b, c) = (room(1, 3000, 4.0), room(2, 300, 2.0), room(3, 2600, 5.0));
    let pyramid = aegis::ops::pyramid::PyramidConfig::default();
    for big in [&a, &c] {
        let l0 = aegis::ops::pyramid::level0(&gpu, std::slice::from_ref(big), &pyramid).unwrap();
        assert!(l0[0].len() > cfg.max_points, "{} points", l0[0].len());
    }
    let alone: Vec<Vec<f32>> = [&a, &b, &c]
        .iter()
        .map(|x| model.describe(&gpu, x).unwrap())
        .collect();
    assert!(alone.iter().flatten().all(|x| x.is_finite()));
    assert_ne!(
        alone[0], alone[2],
        "different clouds, different descriptors"
    );
    let batch = model
        .describe_batch(&gpu, &[a.clone(), b.clone(), c.clone()])
        .unwrap();
    assert_eq!(batch.len(), 3);
    for (i, (got, want)) in batch.iter().zip(&alone).enumerate() {
        assert_eq!(got.len(), cfg.descriptor_dim);
        let same = got
            .iter()
            .zip(want)
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "cloud {i} of [a, b, c]: {got:?} vs {want:?}");
    }
    // Another position and other batch-mates: still the same bits.
    let swapped = model.describe_batch(&gpu, &[c, a.clone()]).unwrap();
    assert_eq!(swapped[0], alone[2]);
    assert_eq!(swapped[1], alone[0]);
    assert!(model.describe_batch(&gpu, &[]).unwrap().is_empty());
    let empty = aegis::data::Cloud {
        points: Vec::new(),
        colors: None,
        labels: None,
    };
    assert!(model.describe_batch(&gpu, &[b.clone(), empty]).is_err());
    // Without limits a batch's matrices are as wide as its largest conv neighbourhood and pool
    // rows are cut at that width, so batching would change frame 45 next to frame 15 (its
    // level-0 width is 22 alone, 23 beside 15); the clouds are described one by one instead.
    let unlimited = Embedder::new(&gpu, &weights, None, None).unwrap();
    assert!(unlimited.limits().is_none());
    let frame = |f: &str| {
        let p = fixture(&format!(
            "redwood-scannetpr/scans/scene9000_00/input_pcd_0mean/scene9000_00_{f}_sub.ply"
        ));
        aegis::data::ply::read_ply(std::path::Path::new(&p), &Default::default()).unwrap()
    };
    let (f15, f45) = (frame("15"), frame("45"));
    let pair = unlimited
        .describe_batch(&gpu, &[f15.clone(), f45.clone()])
        .unwrap();
    assert_eq!(pair[0], unlimited.describe(&gpu, &f15).unwrap());
    assert_eq!(pair[1], unlimited.describe(&gpu, &f45).unwrap());
}

/// The whole model on a device treated as binding at most 1 MiB, where one of these clouds
/// fits but the batch of eight does not (the head's layer not even for two): the batch is
/// described in halves, the head runs in parts, and the descriptors are the unlimited
/// device's, bit for bit.
#[test]
fn the_whole_model_splits_its_work_at_a_small_binding_limit() {
    use aegis::model::{init_model, ModelConfig, Preset};
    use aegis::train::stage2::Embedder;
    let gpu = aegis::Gpu::new().expect("the test suite needs a Vulkan adapter");
    let small = aegis::Gpu::with_options(&aegis::GpuOptions {
        max_storage_binding: Some(1 << 20),
        ..Default::default()
    })
    .unwrap();
    let weights = init_model(&ModelConfig::new(Preset::Tiny), 8);
    let limits = Some([20, 30, 60, 60, 30]);
    let clouds: Vec<_> = (0..8).map(|i| room(10 + i, 650, 2.5)).collect();
    let want = Embedder::new(&gpu, &weights, None, limits)
        .unwrap()
        .describe_batch(&gpu, &clouds)
        .unwrap();
    let model = Embedder::new(&small, &weights, None, limits).unwrap();
    assert_eq!(model.describe_batch(&small, &clouds).unwrap(), want);
    // The next batch as large starts in halves without trying the whole.
    assert_eq!(model.describe_batch(&small, &clouds).unwrap(), want);
}

#[test]
fn extract_writes_the_same_bits_at_any_batch_size() {
    let dir = std::env::temp_dir().join(format!("aegis-extract-batch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let w = dir.join("w.safetensors");
    assert!(
        aegis(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()])
            .status
            .success()
    );
    let frames = format!(
        "{}/scans/scene9000_00/input_pcd_0mean",
        fixture("redwood-scannetpr")
    );
    let mut files: Vec<String> = std::fs::read_dir(&frames)
        .unwrap()
        .map(|e| e.unwrap().path().to_str().unwrap().to_string())
        .collect();
    files.sort();
    assert_eq!(files.len(), 5);
    let run = |name: &str, inputs: &[String], extra: &[&str]| {
        let npy = dir.join(name);
        let mut a = vec!["extract", "--weights", w.to_str().unwrap(), "--input"];
        a.extend(inputs.iter().map(String::as_str));
        // Fixed limits (below some neighbourhoods), as calibrated weights carry: batching
        // needs them.
        a.extend_from_slice(&["--out", npy.to_str().unwrap(), "--limits", "20,30,60,60,30"]);
        a.extend_from_slice(extra);
        let o = aegis_ok(&a);
        let bytes = |p: &std::path::Path| std::fs::read(p).unwrap_or_default();
        (o, bytes(&npy), bytes(&npy.with_extension("ids.txt")))
    };
    let (_, one, ids) = run("b1.npy", &files, &["--batch", "1"]);
    assert_eq!(String::from_utf8_lossy(&ids).lines().count(), 5);
    // Batches of 3 and 2: the same file, byte for byte.
    let (_, three, ids3) = run("b3.npy", &files, &["--batch", "3"]);
    assert_eq!(ids3, ids);
    assert!(
        one == three,
        "--batch 1 and --batch 3 wrote different descriptors"
    );
    // Broken and empty files in the middle never enter a batch: the others' rows are unchanged.
    let mut mixed = files.clone();
    mixed.insert(1, fixture("broken_truncated_binary.ply"));
    mixed.insert(4, fixture("broken_zero_points.ply"));
    let (o, kept, ids_kept) = run("mixed.npy", &mixed, &["--batch", "3", "--keep-going"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("broken_truncated_binary.ply"), "{err}");
    assert!(err.contains("broken_zero_points.ply"), "{err}");
    assert_eq!(ids_kept, ids);
    assert!(
        kept == one,
        "a bad file changed its batch-mates' descriptors"
    );
    // Sharded and batched: the rows of a shard are the rows of the whole run.
    let (_, part, part_ids) = run("s1.npy", &files, &["--batch", "2", "--shard", "1/2"]);
    let ([rows, d], v) = aegis::data::npy::read_npy_f32(&dir.join("s1.npy")).unwrap();
    let ([_, _], all) = aegis::data::npy::read_npy_f32(&dir.join("b1.npy")).unwrap();
    let all_ids: Vec<String> = String::from_utf8_lossy(&ids)
        .lines()
        .map(String::from)
        .collect();
    let part_ids: Vec<String> = String::from_utf8_lossy(&part_ids)
        .lines()
        .map(String::from)
        .collect();
    assert!(!part.is_empty() && rows == part_ids.len() && rows > 0);
    for (k, id) in part_ids.iter().enumerate() {
        let j = all_ids.iter().position(|x| x == id).unwrap();
        assert_eq!(&v[k * d..(k + 1) * d], &all[j * d..(j + 1) * d], "{id}");
    }
    // The kernels a GPU picks (AEGIS_KERNELS=gpu): the same clouds, the same pyramids (the
    // portable radius search finds the same rows), descriptors equal up to float rounding of
    // sums in another order.
    let kernels = |value: &str, out: &str| {
        let npy = dir.join(out);
        let o = Command::new(env!("CARGO_BIN_EXE_aegis"))
            .env("AEGIS_KERNELS", value)
            .args(["extract", "--weights", w.to_str().unwrap(), "--input"])
            .args(&files)
            .args(["--out", npy.to_str().unwrap(), "--limits", "20,30,60,60,30"])
            .args(["--batch", "3"])
            .output()
            .unwrap();
        (o, npy)
    };
    let (o, npy) = kernels("gpu", "gpu-kernels.npy");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ([_, _], gpu_kernels) = aegis::data::npy::read_npy_f32(&npy).unwrap();
    assert_eq!(gpu_kernels.len(), all.len());
    for (i, (a, b)) in gpu_kernels.iter().zip(&all).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4,
            "row {} col {}: {a} against {b}",
            i / d,
            i % d
        );
    }
    let (o, npy) = kernels("fastest", "bogus.npy");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("AEGIS_KERNELS"),
        "{err}"
    );
    assert!(!npy.exists());
    let b0 = dir.join("b0.npy");
    let o = aegis(&[
        "extract",
        "--weights",
        w.to_str().unwrap(),
        "--input",
        &files[0],
        "--out",
        b0.to_str().unwrap(),
        "--batch",
        "0",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "--batch 0 is a usage error: {err}"
    );
    assert!(
        err.contains("--batch") && err.contains("at least 1"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Stage-2 settings the demo cannot train with stop it before any data or stage 1.
#[test]
fn a_demo_with_bad_stage2_settings_stops_at_once() {
    let dir = std::env::temp_dir().join(format!("aegis-demo-bad-{}", std::process::id()));
    for (flag, value) in [
        ("--tuple-batch", "0"),
        ("--hard-negatives", "9"),
        ("--max-points", "0"),
    ] {
        let o = aegis(&["demo", "--out", dir.to_str().unwrap(), flag, value]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(flag), "{flag}: {err}");
        assert!(
            !err.contains("demo on"),
            "{flag}: the banner came first: {err}"
        );
        assert!(
            !dir.join("data").exists(),
            "{flag}: the demo wrote data first"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A demo into a folder that already holds what it writes (a data set, a run) is refused before
/// anything is touched (--replace starts over: `a_small_demo_prints_the_four_methods_...`), and
/// a file as --out is named.
#[test]
fn a_demo_never_deletes_what_its_folder_holds_unasked() {
    let dir = fresh_dir("demo-owned");
    let d = dir.to_str().unwrap();
    std::fs::create_dir_all(dir.join("stage1")).unwrap();
    std::fs::write(dir.join("stage1/notes.txt"), "my run").unwrap();
    let o = aegis(&["demo", "--out", d, "--rooms", "6", "--stage1-epochs", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("stage1") && err.contains("--replace"), "{err}");
    assert!(!err.contains("demo on"), "the banner came first: {err}");
    assert_eq!(
        std::fs::read_to_string(dir.join("stage1/notes.txt")).unwrap(),
        "my run"
    );
    assert!(!dir.join("data").exists(), "the demo wrote data first");
    let file = dir.join("stage1/notes.txt");
    let o = aegis(&["demo", "--out", file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("not a folder"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A cloud without colour described by a colour model is told (its points are black to the
/// model); a no-colour model takes it without a word.
#[test]
fn a_colour_model_tells_of_clouds_without_colour() {
    let dir = fresh_dir("colourless");
    let ply = dir.join("xyz.ply");
    let mut text = String::from(
        "ply\nformat ascii 1.0\nelement vertex 40\nproperty float x\nproperty float y\n\
         property float z\nend_header\n",
    );
    for i in 0..40 {
        let t = i as f32 * 0.05;
        text.push_str(&format!("{t} {} {}\n", (3.0 * t).sin(), (2.0 * t).cos()));
    }
    std::fs::write(&ply, text).unwrap();
    for (flags, told) in [(&[][..], true), (&["--no-colour"][..], false)] {
        let w = dir.join("w.safetensors");
        let mut a = vec!["init", "--preset", "tiny", "--out", w.to_str().unwrap()];
        a.extend_from_slice(flags);
        let _ = std::fs::remove_file(&w);
        aegis_ok(&a);
        let npy = dir.join("d.npy");
        let o = aegis_ok(&[
            "extract",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            ply.to_str().unwrap(),
            "--out",
            npy.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(err.contains("xyz.ply: no colour"), told, "{flags:?}: {err}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A fresh folder for an extract test, named after `tag`, holding `tiny` weights as `aegis init`
/// writes them (no neighbour limits); the caller removes it.
fn extract_dir(tag: &str) -> (std::path::PathBuf, String) {
    let dir = fresh_dir(&format!("extract-{tag}"));
    let w = dir.join("w.safetensors");
    aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    (dir, w.to_str().unwrap().to_string())
}

/// Keyframe `fid` of the ScanNetPR fixture (zero-mean).
fn frame(fid: u32) -> String {
    fixture(&format!(
        "redwood-scannetpr/scans/scene9000_00/input_pcd_0mean/scene9000_00_{fid}_sub.ply"
    ))
}

/// `aegis extract --weights w --input inputs... --out out extra...`.
fn extract(w: &str, inputs: &[&str], out: &std::path::Path, extra: &[&str]) -> (bool, String) {
    let mut a = vec!["extract", "--weights", w, "--input"];
    a.extend_from_slice(inputs);
    a.extend_from_slice(&["--out", out.to_str().unwrap()]);
    a.extend_from_slice(extra);
    let o = aegis(&a);
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// The rows of a written `.npy` and the ids beside it (`<out>.ids.txt`), which must agree.
fn extracted(out: &std::path::Path) -> Vec<String> {
    let ([rows, _], _) = aegis::data::npy::read_npy_f32(out).unwrap();
    let ids = aegis::data::npy::read_ids(&out.with_extension("ids.txt")).unwrap();
    assert_eq!(ids.len(), rows, "{}: rows and ids", out.display());
    ids
}

#[test]
fn extract_that_describes_nothing_leaves_the_old_outputs_alone() {
    let (dir, w) = extract_dir("keep");
    let out = dir.join("keep.npy");
    let (ok, err) = extract(&w, &[&frame(0)], &out, &[]);
    assert!(ok, "{err}");
    let before = (
        std::fs::read(&out).unwrap(),
        std::fs::read(out.with_extension("ids.txt")).unwrap(),
    );
    for extra in [&[][..], &["--keep-going"][..]] {
        let (ok, err) = extract(&w, &[&fixture("broken_zero_points.ply")], &out, extra);
        assert!(!ok, "nothing described is a failure, {extra:?}: {err}");
        assert!(
            err.contains("no cloud was described") && err.contains("nothing was written"),
            "{err}"
        );
        let after = (
            std::fs::read(&out).unwrap(),
            std::fs::read(out.with_extension("ids.txt")).unwrap(),
        );
        assert!(after == before, "a failed run replaced keep.npy or its ids");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn extract_checks_outputs_and_ids_before_describing_any_cloud() {
    let (dir, w) = extract_dir("paths");
    // An id with a newline cannot be a line of the ids file: that input is skipped like a bad
    // file, and the others' rows and ids are written.
    let odd = dir.join("two\nlines.ply");
    std::fs::copy(frame(0), &odd).unwrap();
    let out = dir.join("odd.npy");
    let (ok, err) = extract(&w, &[&frame(15), odd.to_str().unwrap()], &out, &[]);
    assert!(!ok && err.contains("has a newline"), "{err}");
    // Its name is shown on one line, the newline escaped.
    assert!(err.contains("two\\nlines.ply"), "{err}");
    assert!(!err.contains("two\nlines.ply"), "{err}");
    assert_eq!(extracted(&out), ["scene9000_00/15"]);
    let (ok, err) = extract(
        &w,
        &[&frame(15), odd.to_str().unwrap()],
        &out,
        &["--keep-going"],
    );
    assert!(ok, "{err}");
    // An output that cannot be written fails at once: no input is read (the broken one would
    // be reported) and nothing is written.
    let inputs = [frame(0), fixture("broken_truncated_binary.ply")];
    let inputs: Vec<&str> = inputs.iter().map(String::as_str).collect();
    let nodir = dir.join("nodir");
    let ok_out = dir.join("o.npy");
    let ids = nodir.join("x.txt");
    for (out, extra) in [
        (&ok_out, vec!["--ids", ids.to_str().unwrap()]),
        (&nodir.join("o.npy"), vec![]),
    ] {
        let (ok, err) = extract(&w, &inputs, out, &extra);
        assert!(!ok, "{err}");
        assert!(
            err.contains("nodir") && err.contains("does not exist"),
            "{err}"
        );
        assert!(!err.contains("skipped"), "an input was read first: {err}");
        assert!(!ok_out.exists());
    }
    // The ids over the descriptors: a usage error, whichever way the path is spelt.
    let same = dir.join("same.npy");
    let mut a = vec!["extract", "--weights", &w, "--input", &inputs[0]];
    a.extend_from_slice(&["--out", same.to_str().unwrap(), "--ids"]);
    let spelt = dir.join(".").join("same.npy");
    a.push(spelt.to_str().unwrap());
    let o = aegis(&a);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--ids") && err.contains("--out"), "{err}");
    assert!(!same.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn outputs_never_overwrite_the_files_a_command_reads() {
    let (dir, w) = extract_dir("clobber");
    let cloud = dir.join("c.ply");
    std::fs::copy(frame(0), &cloud).unwrap();
    let (c, d) = (cloud.to_str().unwrap(), dir.to_str().unwrap());
    let before = (std::fs::read(&cloud).unwrap(), std::fs::read(&w).unwrap());
    let spelt = dir.join(".").join("c.ply");
    let spelt = spelt.to_str().unwrap();
    let x = dir.join("x.npy");
    let x = x.to_str().unwrap();
    // A cloud the run does not read (as a root's input_pcd/ twins are not) is still refused.
    let elsewhere = fresh_dir("clobber-other");
    let other = elsewhere.join("other.ply");
    std::fs::copy(frame(15), &other).unwrap();
    let other_before = std::fs::read(&other).unwrap();
    let other = other.to_str().unwrap();
    let clobbering: [&[&str]; 7] = [
        &["subsample", c, spelt],
        &["extract", "--weights", &w, "--input", c, "--out", spelt],
        &["extract", "--weights", &w, "--input", c, "--out", other],
        &["extract", "--weights", &w, "--input", d, "--out", &w],
        &[
            "extract",
            "--weights",
            &w,
            "--input",
            c,
            "--out",
            x,
            "--ids",
            c,
        ],
        &["features", "--weights", &w, "--input", c, "--out", &w],
        &["features", "--weights", &w, "--input", c, "--out", spelt],
    ];
    for args in clobbering {
        let o = aegis(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}: {err}");
        assert!(err.contains("destroy"), "{args:?}: {err}");
    }
    let after = (std::fs::read(&cloud).unwrap(), std::fs::read(&w).unwrap());
    assert!(after == before, "an input or the weights changed");
    assert!(
        std::fs::read(other).unwrap() == other_before,
        "{other} changed"
    );
    std::fs::remove_dir_all(&elsewhere).unwrap();
    // Overlapping inputs describe each file once.
    let out = dir.join("o.npy");
    let (ok, err) = extract(&w, &[d, c, spelt], &out, &[]);
    assert!(ok, "{err}");
    assert!(err.contains("described once"), "{err}");
    assert_eq!(extracted(&out).len(), 1);
    // Two files of one cloud id (a frame's raw and zero-mean twins) are refused before any
    // cloud is described.
    let twin = dir.join("twin");
    std::fs::create_dir_all(&twin).unwrap();
    let name = Path::new(&frame(0)).file_name().unwrap().to_owned();
    std::fs::copy(frame(0), twin.join(&name)).unwrap();
    let dup = dir.join("dup.npy");
    let (ok, err) = extract(&w, &[&frame(0), twin.to_str().unwrap()], &dup, &[]);
    assert!(!ok && err.contains("same cloud id scene9000_00/0"), "{err}");
    assert!(!dup.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn extract_names_the_inputs_that_hold_no_cloud() {
    let (dir, w) = extract_dir("empty");
    let empty = dir.join("emptydir");
    std::fs::create_dir_all(&empty).unwrap();
    // A ScanNetPR root without its scans/ folder.
    let root = dir.join("scannetpr");
    std::fs::create_dir_all(root.join("views")).unwrap();
    std::fs::write(root.join("views/train.txt"), "scene9000_00\n").unwrap();
    let out = dir.join("o.npy");
    for input in [&empty, &root] {
        let (ok, err) = extract(&w, &[input.to_str().unwrap()], &out, &[]);
        assert!(!ok, "{err}");
        assert!(
            err.contains(input.to_str().unwrap()) && err.contains("no .ply file"),
            "{err}"
        );
        assert!(!out.exists());
    }
    // Beside a cloud, a folder without one is a skipped input.
    let (ok, err) = extract(&w, &[&frame(0), empty.to_str().unwrap()], &out, &[]);
    assert!(!ok, "{err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("skipped "))
        .unwrap_or_else(|| panic!("no skipped line in {err}"));
    assert!(line.contains("emptydir"), "{line}");
    assert_eq!(extracted(&out), ["scene9000_00/0"]);
    let (ok, err) = extract(
        &w,
        &[&frame(0), empty.to_str().unwrap()],
        &out,
        &["--keep-going"],
    );
    assert!(ok, "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn extract_skips_a_cloud_whose_descriptor_is_not_finite() {
    let (dir, w) = extract_dir("nan");
    let mut weights = aegis::model::Weights::load(std::path::Path::new(&w)).unwrap();
    // Finite weights (a NaN in the file is refused when it is read) whose products overflow.
    let fc = weights
        .get_mut("vlad_layer.FC_2.weight")
        .expect("the tiny head has vlad_layer.FC_2.weight");
    fc.data.fill(f32::MAX);
    let nan = dir.join("nan.safetensors");
    weights.save(&nan).unwrap();
    let out = dir.join("o.npy");
    let (ok, err) = extract(nan.to_str().unwrap(), &[&frame(0), &frame(15)], &out, &[]);
    assert!(!ok, "{err}");
    let skipped: Vec<&str> = err.lines().filter(|l| l.starts_with("skipped ")).collect();
    assert_eq!(skipped.len(), 2, "{err}");
    for line in skipped {
        assert!(
            line.contains("not finite") && line.contains("diverged"),
            "{line}"
        );
    }
    assert!(!out.exists(), "a NaN descriptor was written");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn extract_says_truly_whether_clouds_go_in_batches() {
    let (dir, w) = extract_dir("onebyone");
    // Finite but kilometres wide: its level-0 grid has too many cells, so the device fails it.
    let huge = dir.join("huge.ply");
    std::fs::write(
        &huge,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
         property float z\nend_header\n0 0 0\n1e9 0 0\n0 1e9 1e9\n",
    )
    .unwrap();
    let inputs = [frame(0), huge.to_str().unwrap().to_string(), frame(15)];
    let inputs: Vec<&str> = inputs.iter().map(String::as_str).collect();
    let out = dir.join("o.npy");
    // No limits: one at a time, so no batch fails and nothing is described twice.
    let (ok, err) = extract(&w, &inputs, &out, &["--batch", "8"]);
    assert!(!ok, "{err}");
    assert!(err.contains("one at a time"), "{err}");
    assert!(!err.contains("a batch of"), "{err}");
    assert!(
        err.lines()
            .any(|l| l.starts_with("skipped ") && l.contains("huge.ply")),
        "{err}"
    );
    assert_eq!(extracted(&out), ["scene9000_00/0", "scene9000_00/15"]);
    // With limits the batch is real, and so is its retry cloud by cloud.
    let (ok, err) = extract(
        &w,
        &inputs,
        &out,
        &["--batch", "3", "--limits", "20,30,60,60,30"],
    );
    assert!(!ok, "{err}");
    assert!(!err.contains("one at a time"), "{err}");
    assert!(err.contains("a batch of 3 clouds failed"), "{err}");
    assert_eq!(extracted(&out), ["scene9000_00/0", "scene9000_00/15"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_small_demo_prints_the_four_methods_as_json_and_keeps_its_folder() {
    let out = std::env::temp_dir().join(format!("aegis-cli-demo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut args = vec![
        "demo",
        "--rooms",
        "5",
        "--test-rooms",
        "1",
        "--stage1-epochs",
        "1",
        "--stage2-epochs",
        "1",
        "--tuples",
        "2",
        "--max-points",
        "400",
        "--hard-negatives",
        "2",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = aegis(&args);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("stage 2"), "no progress shown: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["seconds"].as_f64().unwrap() > 0.0);
    let names: Vec<&str> = v["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["aegis", "aegis-no-attention", "untrained", "handcrafted"]
    );
    for m in v["methods"].as_array().unwrap() {
        let r: Vec<f64> = ["1", "2", "3"]
            .iter()
            .map(|k| m["recall"][k].as_f64().unwrap())
            .collect();
        assert!(
            (0.0..=100.0).contains(&r[0]) && r[0] <= r[1] && r[1] <= r[2],
            "{m}"
        );
        check_turns(&serde_json::json!({
            "queries": v["methods"][0]["by_turn"].as_array().unwrap().iter()
                .map(|b| b["queries"].as_u64().unwrap()).sum::<u64>(),
            "recall": m["recall"],
            "by_turn": m["by_turn"],
        }));
    }
    // The trained model against each other method, paired on the same queries.
    let comparisons = v["comparisons"].as_array().unwrap();
    let methods = v["methods"].as_array().unwrap();
    assert_eq!(comparisons.len(), 3);
    for (c, m) in comparisons.iter().zip(&methods[1..]) {
        assert_eq!((&c["a"], &c["b"]), (&methods[0]["name"], &m["name"]));
        for k in ["1", "2", "3"] {
            let want = methods[0]["recall"][k].as_f64().unwrap() - m["recall"][k].as_f64().unwrap();
            let got = c["difference"][k].as_f64().unwrap();
            assert!((got - want).abs() < 1e-9, "{c}");
            assert!(c["standard_error"][k].as_f64().unwrap() >= 0.0, "{c}");
        }
    }
    // --out keeps the data and every model.
    for p in [
        "data/views/Tasks/Benchmark/scannetv2_test.txt",
        "stage1/model.safetensors",
        "aegis/model.safetensors",
        "aegis-no-attention/model.safetensors",
        "untrained.safetensors",
    ] {
        assert!(out.join(p).exists(), "{p} missing");
    }
    let test_list = out.join("data/views/Tasks/Benchmark/scannetv2_test.txt");
    let test_rooms = std::fs::read_to_string(test_list).unwrap();
    assert_eq!(
        test_rooms.lines().count(),
        1,
        "--test-rooms 1: {test_rooms}"
    );
    // The demo's tenth of the regularisers' weight reaches stage 1.
    let c = aegis::train::Checkpoint::load(&out.join("stage1/checkpoint.safetensors")).unwrap();
    assert_eq!(
        c.extra.get("deform_fitting_power"),
        Some(&"0.1".to_string())
    );
    // The point cap and the mining reach both stages' runs.
    for run in ["aegis", "aegis-no-attention"] {
        let w = aegis::model::Weights::load(&out.join(run).join("model.safetensors")).unwrap();
        assert_eq!(w.meta.max_points, Some(400));
        let c = aegis::train::Checkpoint::load(&out.join(run).join("checkpoint.safetensors"));
        assert_eq!(
            c.unwrap().extra.get("stage2.hard_negatives"),
            Some(&"2".to_string()),
            "{run}"
        );
    }
    // A demo too small to split is refused with a usage error, one that leaves too few train
    // rooms for stage 2 with an error that says so, before any work.
    let o = aegis(&["demo", "--rooms", "2"]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("leave 0 train rooms"), "{stderr}");
    let o = aegis(&["demo", "--rooms", "5"]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("leave 2 train rooms"), "{stderr}");
    // The same demo into the same folder: refused, as it holds the first one's output; with
    // --replace it starts over and, with the same seed, prints the same table.
    let o = aegis(&args);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("--replace"),
        "{stderr}"
    );
    args.push("--replace");
    let again: serde_json::Value = serde_json::from_slice(&aegis_ok(&args).stdout).unwrap();
    assert_eq!(again["methods"], v["methods"]);
    std::fs::remove_dir_all(out).unwrap();
}

/// Issue 6's fault test as a user meets it: `aegis train` killed with SIGKILL right after its
/// first step checkpoint, then `--resume`d, ends with the same weights as a run never killed.
#[test]
fn a_training_run_killed_with_sigkill_resumes_to_the_same_weights() {
    let data = synth("kill9", 3, 6);
    let args: Vec<String> = [
        "--stage",
        "1",
        "--preset",
        "tiny",
        "--epochs",
        "4",
        "--batch",
        "2",
        "--max-points",
        "300",
        "--checkpoint-every",
        "1",
        "--seed",
        "9",
    ]
    .map(String::from)
    .to_vec();
    killed_and_resumed(&data, &args);
    std::fs::remove_dir_all(&data).unwrap();
}

/// The same for stage 2 with hard-negative mining: the first checkpoint falls inside the first
/// epoch, whose negatives were mined with the head as it stood at the epoch's start; the
/// resumed run must mine from those descriptors (kept in the checkpoint), not from the head
/// it resumes with.
#[test]
fn a_stage2_run_with_mining_killed_with_sigkill_resumes_to_the_same_weights() {
    stage2_killed_and_resumed("kill9-s2", "1");
}

/// The same with shared batches: the epoch's batches are composed from the mined descriptors,
/// so the resumed run must compose the same ones from the checkpoint's.
#[test]
fn a_stage2_run_with_mined_batches_killed_with_sigkill_resumes_to_the_same_weights() {
    stage2_killed_and_resumed("kill9-s2-batched", "2");
}

/// A mining stage-2 run of `tuple_batch` tuples a step, killed after its first checkpoint
/// (inside the first epoch) and resumed.
fn stage2_killed_and_resumed(name: &str, tuple_batch: &str) {
    let data = synth(name, 10, 4);
    // No --preset: every run takes the tiny one that --init (and, resumed, the checkpoint)
    // records.
    let args: Vec<String> = [
        "--tuple-batch",
        tuple_batch,
        "--stage",
        "2",
        "--epochs",
        "2",
        "--max-tuples",
        "5",
        "--max-points",
        "200",
        "--hard-negatives",
        "4",
        "--lr",
        "3e-3",
        "--checkpoint-every",
        "1",
        "--seed",
        "4",
        "--init",
        &fixture("tiny_stage1_synth.safetensors"),
    ]
    .map(String::from)
    .to_vec();
    killed_and_resumed(&data, &args);
    std::fs::remove_dir_all(&data).unwrap();
}

/// A --preset that the --init weights contradict is an error naming the file, before any run
/// folder is made, in both stages.
#[test]
fn train_refuses_a_preset_its_init_weights_contradict() {
    let dir = fresh_dir("preset-init");
    let out = dir.join("run");
    let init = fixture("tiny_stage1_synth.safetensors");
    for stage in ["1", "2"] {
        let o = aegis(&[
            "train",
            "--stage",
            stage,
            "--data",
            dir.to_str().unwrap(),
            "--preset",
            "paper",
            "--init",
            &init,
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "stage {stage}: {err}");
        assert!(
            err.contains("tiny_stage1_synth.safetensors") && err.contains("preset tiny, not paper"),
            "stage {stage}: {err}"
        );
        assert!(!out.exists(), "stage {stage}: a run folder was made");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Stage 2 from weights that carry no neighbour limits (`aegis init`'s) on data without a
/// calibration measures them, as stage 1 does and as --help says: the calibration is saved
/// beside the data and the model carries it, so it describes clouds in batches.
#[test]
fn stage2_from_weights_without_limits_calibrates_them() {
    let data = synth("s2-limits", 6, 4);
    let (w, out) = (data.join("w.safetensors"), data.join("run"));
    aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    assert!(aegis::model::Weights::read_meta(&w)
        .unwrap()
        .limits
        .is_none());
    aegis_ok(&[
        "train",
        "--stage",
        "2",
        "--data",
        data.to_str().unwrap(),
        "--init",
        w.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--epochs",
        "1",
        "--max-tuples",
        "1",
        "--max-points",
        "300",
    ]);
    let model = aegis::model::Weights::read_meta(&out.join("model.safetensors")).unwrap();
    let saved = std::fs::read_to_string(data.join("aegis_neighbor_limits.json")).unwrap();
    let limits = model.limits.expect("the model carries limits");
    let listed = format!("{:?}", limits).replace(' ', "");
    assert!(
        saved.replace([' ', '\n'], "").contains(&listed),
        "{saved} against {listed}"
    );
    std::fs::remove_dir_all(&data).unwrap();
}

/// `aegis train --data DATA ARGS --out` run whole, and run again killed (SIGKILL) as soon as it
/// has written a checkpoint, then resumed: both end with the same weights.
fn killed_and_resumed(data: &std::path::Path, args: &[String]) {
    use aegis::model::Weights;
    let root = data.with_extension("runs");
    let (whole, killed) = (root.join("whole"), root.join("killed"));
    let args = |out: &std::path::Path| -> Vec<String> {
        let mut a: Vec<String> = vec!["train".into(), "--data".into()];
        a.push(data.to_str().unwrap().into());
        a.extend_from_slice(args);
        a.extend(["--out".into(), out.to_str().unwrap().into()]);
        a
    };
    let o = Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(args(&whole))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let mut child = Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(args(&killed))
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let checkpoint = killed.join(aegis::train::CHECKPOINT_FILE);
    let t0 = std::time::Instant::now();
    while !checkpoint.exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before its first checkpoint"
        );
        assert!(t0.elapsed().as_secs() < 300, "no checkpoint after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(
        child.try_wait().unwrap().is_none(),
        "the run finished before it could be killed"
    );
    child.kill().unwrap(); // SIGKILL on Unix: no destructor, no flush, no cleanup
    child.wait().unwrap();
    assert!(
        !killed.join(aegis::train::MODEL_FILE).exists()
            || Weights::load(&killed.join(aegis::train::MODEL_FILE)).is_ok(),
        "a half-written model file was left behind"
    );

    let mut resume = args(&killed);
    resume.push("--resume".into());
    let o = Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(&resume)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = Weights::load(&whole.join(aegis::train::MODEL_FILE)).unwrap();
    let b = Weights::load(&killed.join(aegis::train::MODEL_FILE)).unwrap();
    assert!(
        a == b,
        "the resumed run's weights differ from the uninterrupted run's"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

/// The test split's cloud ids of synthetic data at `dir`, in frame order.
fn test_ids(dir: &std::path::Path) -> Vec<String> {
    use aegis::data::scannetpr::{ScanNetPR, Split};
    let set = ScanNetPR::open(dir)
        .unwrap()
        .load_split(Split::Test)
        .unwrap();
    set.frames.iter().map(|f| f.id()).collect()
}

/// `aegis eval --data DIR --descriptors NPY --ids IDS`, which must fail: its stderr.
fn eval_fails(dir: &std::path::Path, npy: &std::path::Path, ids: &std::path::Path) -> String {
    let out = aegis(&eval_files(dir, npy, ids, &[]));
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(!out.status.success(), "{stdout}");
    assert!(!stdout.contains("R@1"), "a recall was printed: {stdout}");
    stderr
}

#[test]
fn eval_of_non_finite_descriptors_is_an_error_naming_the_file_and_the_cloud() {
    let dir = synth("evalnan", 6, 3);
    let ids = test_ids(&dir);
    let (npy, idf) = (dir.join("d.npy"), dir.join("d.ids.txt"));
    aegis::data::npy::write_ids(&idf, &ids).unwrap();
    let n = ids.len();
    assert!(n >= 3);
    // All NaN: the first row is named.
    aegis::data::npy::write_npy_f32(&npy, n, 4, &vec![f32::NAN; n * 4]).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(e.contains("d.npy") && e.contains(&ids[0]), "{e}");
    // One infinity in row 2.
    let mut v: Vec<f32> = (0..n * 4).map(|i| i as f32).collect();
    v[2 * 4 + 1] = f32::INFINITY;
    aegis::data::npy::write_npy_f32(&npy, n, 4, &v).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(e.contains("d.npy") && e.contains(&ids[2]), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_with_weights_that_overflow_is_an_error_naming_the_weights_and_the_cloud() {
    let dir = synth("evalnanw", 6, 3);
    let w = dir.join("w.safetensors");
    aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    let mut weights = aegis::model::Weights::load(&w).unwrap();
    // Finite weights whose products overflow to non-finite descriptors.
    let fc = weights.get_mut("vlad_layer.FC_2.weight").unwrap();
    fc.data.fill(f32::MAX);
    weights.save(&w).unwrap();
    let out = aegis(&[
        "eval",
        "--data",
        dir.to_str().unwrap(),
        "--weights",
        w.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(
        e.contains("w.safetensors") && e.contains(&test_ids(&dir)[0]),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_alignment_errors_name_the_files() {
    let dir = synth("evalalign", 6, 3);
    let ids = test_ids(&dir);
    let n = ids.len();
    let (npy, idf) = (dir.join("d.npy"), dir.join("d.ids.txt"));
    let values: Vec<f32> = (0..(n + 1) * 4).map(|i| i as f32).collect();
    // One id twice.
    let mut twice = ids.clone();
    twice.push(ids[0].clone());
    aegis::data::npy::write_ids(&idf, &twice).unwrap();
    aegis::data::npy::write_npy_f32(&npy, n + 1, 4, &values).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(
        e.contains("d.ids.txt") && e.contains(&ids[0]) && e.contains("twice"),
        "{e}"
    );
    // A misspelt id.
    let mut misspelt = ids.clone();
    misspelt.push("scene0000_0/0".into());
    aegis::data::npy::write_ids(&idf, &misspelt).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(
        e.contains("d.ids.txt") && e.contains("scene0000_0/0"),
        "{e}"
    );
    // Shape [n, 0].
    aegis::data::npy::write_ids(&idf, &ids).unwrap();
    aegis::data::npy::write_npy_f32(&npy, n, 0, &[]).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(e.contains("d.npy") && e.contains("dimension 0"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_names_the_whole_dtype_it_cannot_read() {
    let dir = synth("evaldtype", 6, 3);
    let ids = test_ids(&dir);
    let (npy, idf) = (dir.join("d.npy"), dir.join("d.ids.txt"));
    aegis::data::npy::write_ids(&idf, &ids).unwrap();
    // What numpy writes for np.zeros(n, dtype=[('a', '<f4'), ('b', '<f4')]).
    let dtype = "[('a', '<f4'), ('b', '<f4')]";
    let mut header = format!(
        "{{'descr': {dtype}, 'fortran_order': False, 'shape': ({},), }}",
        ids.len()
    );
    header.push_str(&" ".repeat((64 - (10 + header.len() + 1) % 64) % 64));
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.resize(bytes.len() + ids.len() * 8, 0);
    std::fs::write(&npy, bytes).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(e.contains("d.npy") && e.contains(dtype), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_of_a_whole_data_set_extract_ignores_the_other_splits() {
    let dir = synth("evalall", 6, 3);
    let d = dir.to_str().unwrap();
    let w = dir.join("w.safetensors");
    let (npy, idf) = (dir.join("all.npy"), dir.join("all.ids.txt"));
    aegis_ok(&["init", "--preset", "tiny", "--out", w.to_str().unwrap()]);
    let w = w.to_str().unwrap();
    aegis_ok(&[
        "extract",
        "--weights",
        w,
        "--input",
        d,
        "--out",
        npy.to_str().unwrap(),
    ]);
    let out = aegis_ok(&eval_files(Path::new(d), &npy, &idf, &["--json"]));
    let all = aegis::data::npy::read_ids(&idf).unwrap();
    let test = test_ids(&dir);
    assert!(all.len() > test.len());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&format!("ignored {} rows", all.len() - test.len())),
        "{stderr}"
    );
    let from_file: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let direct = aegis_ok(&["eval", "--data", d, "--weights", w, "--json"]);
    let direct: serde_json::Value = serde_json::from_slice(&direct.stdout).unwrap();
    assert_eq!(from_file, direct, "the same clouds, the same descriptors");
    // An id that is no cloud of any split is still an error.
    let ([rows, dim], mut values) = aegis::data::npy::read_npy_f32(&npy).unwrap();
    values.extend_from_within(..dim);
    let mut ids = all.clone();
    ids.push(format!("{}/999", test[0].split('/').next().unwrap()));
    aegis::data::npy::write_npy_f32(&npy, rows + 1, dim, &values).unwrap();
    aegis::data::npy::write_ids(&idf, &ids).unwrap();
    let e = eval_fails(&dir, &npy, &idf);
    assert!(e.contains("all.ids.txt") && e.contains(&ids[rows]), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_without_queries_is_an_error_naming_the_split_and_the_data() {
    use aegis::data::scannetpr::{ScanNetPR, Split};
    let dir = synth("evalempty", 6, 3);
    let d = dir.to_str().unwrap();
    let ds = ScanNetPR::open(&dir).unwrap();
    let list = ds.split_file(Split::Test);
    let scenes = ds.scene_names(Split::Test).unwrap();
    let handcrafted = || aegis(&["eval", "--data", d, "--method", "handcrafted"]);
    let fails = || {
        let out = handcrafted();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(!out.status.success(), "{stdout}");
        assert!(!stdout.contains("R@1"), "a recall was printed: {stdout}");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    // A scene listed twice.
    std::fs::write(&list, format!("{}\n{}\n", scenes[0], scenes[0])).unwrap();
    let e = fails();
    assert!(
        e.contains("scannetv2_test.txt") && e.contains(&format!("{} is listed twice", scenes[0])),
        "{e}"
    );
    // An empty split.
    std::fs::write(&list, "").unwrap();
    let e = fails();
    assert!(
        e.contains(d) && e.contains("scannetv2_test.txt") && e.contains("no queries"),
        "{e}"
    );
    // A scene without its cloud folder: reported, naming the folder; with nothing else to
    // evaluate, an error.
    std::fs::write(&list, format!("{}\n", scenes[0])).unwrap();
    let folder = ds.scene_dir(&scenes[0]).join("input_pcd_0mean");
    std::fs::rename(&folder, dir.join("moved")).unwrap();
    let e = fails();
    assert!(
        e.contains(&folder.display().to_string()) && e.contains("missing"),
        "{e}"
    );
    assert!(
        e.contains("no queries") && e.contains("scannetv2_test.txt"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An empty folder in the temporary directory, named after `tag` (the caller removes it).
fn fresh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("aegis-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `aegis args` started with its output discarded and `envs` added to its environment.
fn spawn_quiet(args: &[&str], envs: &[(&str, &Path)]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_aegis"))
        .args(args)
        .envs(envs.iter().copied())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// Polls `dir` (every millisecond, up to 120 s) until an entry `seen` accepts appears, or
/// `child` ends; whether one appeared while it ran.
#[cfg(unix)]
fn wait_for_entry(
    child: &mut std::process::Child,
    dir: &Path,
    seen: impl Fn(&str) -> bool,
) -> bool {
    let t0 = std::time::Instant::now();
    while t0.elapsed().as_secs() < 120 {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        let found = std::fs::read_dir(dir).is_ok_and(|entries| {
            entries
                .flatten()
                .any(|e| seen(&e.file_name().to_string_lossy()))
        });
        if found {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    panic!("nothing appeared in {} within 120 s", dir.display());
}

/// Sends `sig` to `child` and returns the signal that ended it (`None`: it exited).
#[cfg(unix)]
fn interrupt(child: &mut std::process::Child, sig: libc::c_int) -> Option<i32> {
    use std::os::unix::process::ExitStatusExt;
    // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped yet.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, sig) }, 0);
    child.wait().unwrap().signal()
}

/// Ctrl-C (SIGINT) or SIGTERM during a write: the process ends by that signal, and the hidden
/// temporary file it was writing (140 MB for paper weights) does not stay behind.
#[cfg(unix)]
#[test]
fn an_interrupted_write_leaves_no_temporary_file() {
    let dir = fresh_dir("interrupt");
    let out = dir.join("w.safetensors");
    let mut interrupted = 0;
    for (attempt, sig) in [libc::SIGINT, libc::SIGTERM]
        .iter()
        .cycle()
        .take(8)
        .enumerate()
    {
        let mut child = spawn_quiet(
            &["init", "--preset", "paper", "--out", out.to_str().unwrap()],
            &[],
        );
        let writing = wait_for_entry(&mut child, &dir, |name| {
            name.starts_with(".w.safetensors.") && name.ends_with(".tmp")
        });
        let ended_by = interrupt(&mut child, *sig);
        let left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "attempt {attempt}: left behind {left:?}");
        if writing && ended_by == Some(*sig) {
            interrupted += 1;
        }
        if interrupted >= 2 {
            break;
        }
    }
    // The write takes long enough (a 170 MB file, synced) to be caught mid-way.
    assert!(interrupted >= 1, "no run was caught writing");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Ctrl-C during `aegis demo` without --out removes its temporary data folder.
#[cfg(unix)]
#[test]
fn an_interrupted_demo_removes_its_temporary_folder() {
    let tmp = fresh_dir("demo-interrupt");
    let demo = [
        "demo",
        "--rooms",
        "6",
        "--stage1-epochs",
        "1",
        "--tuples",
        "2",
    ];
    let mut child = spawn_quiet(&demo, &[("TMPDIR", tmp.as_path())]);
    assert!(
        wait_for_entry(&mut child, &tmp, |name| name.starts_with("aegis-demo-")),
        "the demo ended before making its folder"
    );
    assert_eq!(interrupt(&mut child, libc::SIGINT), Some(libc::SIGINT));
    let left: Vec<_> = std::fs::read_dir(&tmp).unwrap().flatten().collect();
    assert!(left.is_empty(), "left behind {:?}", left[0].path());
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// The no-colour model (input [1], the authors' second checkpoint, KEYS.md 1.6) end to end:
/// `init --no-colour` writes its shapes, stage 1 trains it, stage 2 and extract tell it by its
/// first convolution, and --no-colour beside colour weights is refused by name.
#[test]
fn the_no_colour_model_trains_and_describes() {
    let data = synth("no-colour", 6, 4);
    let dir = data.with_extension("runs");
    let path = |p: &str| dir.join(p).to_str().unwrap().to_string();
    std::fs::create_dir_all(&dir).unwrap();
    aegis_ok(&[
        "init",
        "--preset",
        "tiny",
        "--no-colour",
        "--out",
        &path("nc.st"),
    ]);
    let init = aegis::model::Weights::load(&dir.join("nc.st")).unwrap();
    assert_eq!(init.get(aegis::model::FIRST_KPCONV).unwrap().shape[1], 1);
    let d = data.to_str().unwrap();
    let stage1 = |out: &str, extra: &[&str]| {
        let mut a = vec![
            "train",
            "--stage",
            "1",
            "--preset",
            "tiny",
            "--data",
            d,
            "--max-points",
            "300",
            "--val-clouds",
            "2",
        ];
        let out = path(out);
        a.extend(["--out", out.as_str()]);
        a.extend_from_slice(extra);
        aegis(&a)
    };
    let o = stage1("s1", &["--no-colour"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Weights that say which input they take need no flag.
    let nc = path("nc.st");
    let o = stage1("s1-init", &["--init", &nc]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let colour = fixture("tiny_stage1_synth.safetensors");
    let o = stage1("s1-clash", &["--no-colour", "--init", &colour]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--no-colour asks for the no-colour model"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let (s1, s2) = (path("s1/model.safetensors"), path("s2"));
    aegis_ok(&[
        "train",
        "--stage",
        "2",
        "--preset",
        "tiny",
        "--data",
        d,
        "--init",
        &s1,
        "--out",
        &s2,
        "--epochs",
        "1",
        "--max-tuples",
        "2",
        "--max-points",
        "300",
    ]);
    let (model, npy) = (path("s2/model.safetensors"), path("d.npy"));
    aegis_ok(&["extract", "--weights", &model, "--input", d, "--out", &npy]);
    let ([rows, _], values) = aegis::data::npy::read_npy_f32(Path::new(&npy)).unwrap();
    assert_eq!(rows, 24);
    assert!(values.iter().all(|v| v.is_finite()));
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&data).unwrap();
}

/// The `paper` preset, which a GPU user trains, end to end on a few synthetic rooms at a small
/// point cap: stage 1, stage 2 on its encoder, recall, and descriptors of the trained model (256
/// values, unit length, the same bits at any batch size); then a real frame at full size.
#[test]
fn the_paper_preset_trains_both_stages_and_describes() {
    let dir = std::env::temp_dir().join(format!("aegis-paper-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = |p: &str| dir.join(p).to_str().unwrap().to_string();
    let data = path("data");
    aegis_ok(&[
        "synth",
        "--out",
        &data,
        "--rooms",
        "6",
        "--val-rooms",
        "1",
        "--test-rooms",
        "1",
        "--scans-per-room",
        "1",
        "--keyframes-per-scan",
        "4",
    ]);
    let common = [
        "--preset",
        "paper",
        "--data",
        &data,
        "--epochs",
        "1",
        "--max-points",
        "300",
    ];
    let mut s1 = vec!["train", "--stage", "1", "--out"];
    let s1_out = path("s1");
    s1.push(&s1_out);
    s1.extend_from_slice(&common);
    s1.extend_from_slice(&["--val-clouds", "1"]);
    aegis_ok(&s1);
    let (s2_out, init) = (path("s2"), path("s1/model.safetensors"));
    let mut s2 = vec!["train", "--stage", "2", "--out", &s2_out, "--init", &init];
    s2.extend_from_slice(&common);
    s2.extend_from_slice(&["--max-tuples", "1"]);
    aegis_ok(&s2);
    let log = std::fs::read_to_string(dir.join("s2/log.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(last["tuples"], 1, "{log}");
    assert!(last["loss"].as_f64().unwrap().is_finite(), "{log}");
    let w = path("s2/model.safetensors");
    let out = aegis_ok(&["eval", "--data", &data, "--weights", &w, "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["queries"].as_u64().unwrap() > 0);
    let frames = std::fs::read_dir(dir.join("data/scans"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path()
        .join("input_pcd_0mean");
    let frames = frames.to_str().unwrap();
    let describe = |batch: &str| {
        let npy = dir.join(format!("d{batch}.npy"));
        aegis_ok(&[
            "extract",
            "--weights",
            &w,
            "--input",
            frames,
            "--out",
            npy.to_str().unwrap(),
            "--batch",
            batch,
        ]);
        aegis::data::npy::read_npy_f32(&npy).unwrap()
    };
    let ([rows, cols], d) = describe("1");
    assert_eq!((rows, cols), (4, 256));
    for row in d.chunks(cols) {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "a descriptor of length {norm}");
    }
    assert!(describe("3").1 == d, "--batch 1 and --batch 3 differ");
    // A real frame at its full size (5,378 points, under the preset's 9,000-point cap) through
    // freshly initialised paper weights.
    let (fresh, npy) = (path("fresh.safetensors"), path("frame.npy"));
    aegis_ok(&["init", "--preset", "paper", "--out", &fresh]);
    let frame = fixture("scene9000_00_0_sub.ply");
    aegis_ok(&[
        "extract",
        "--weights",
        &fresh,
        "--input",
        &frame,
        "--out",
        &npy,
    ]);
    let ([rows, cols], d) = aegis::data::npy::read_npy_f32(Path::new(&npy)).unwrap();
    assert_eq!((rows, cols), (1, 256));
    let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-4, "a descriptor of length {norm}");
    std::fs::remove_dir_all(&dir).unwrap();
}
