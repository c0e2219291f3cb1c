//! The model's parameters as data: key lists against the reference state_dicts, parameter
//! counts, initialisation, kernel points, and safetensors I/O (round trip, checks, atomicity).
//! No GPU needed.

use aegis::model::kernel_points::{optimise_disposition, randomise, K15_UNIT};
use aegis::model::keys::{encoder_keys, head_keys, kpfcnn_keys, model_keys, trainable_params};
use aegis::model::{init_model, init_weights, nyu40_to_class, Kind, ModelConfig, Preset, Weights};
use aegis::rng::Rng;
use aegis::Error;
use std::path::{Path, PathBuf};

/// One row of a reference TSV: name, shape, dtype, kind.
struct Row {
    name: String,
    shape: Vec<usize>,
    dtype: String,
    kind: String,
}

fn read_tsv(name: &str) -> Vec<Row> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/keys")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap();
    text.lines()
        .skip(1)
        .enumerate()
        .map(|(i, line)| {
            let f: Vec<&str> = line.split('\t').collect();
            assert_eq!(f.len(), 5, "{name} line {i}");
            assert_eq!(f[0].parse::<usize>().unwrap(), i, "{name}: index column");
            let dims = f[2].trim_matches(['[', ']']);
            let shape = if dims.is_empty() {
                Vec::new()
            } else {
                dims.split(',').map(|d| d.parse().unwrap()).collect()
            };
            Row {
                name: f[1].to_string(),
                shape,
                dtype: f[3].to_string(),
                kind: f[4].to_string(),
            }
        })
        .collect()
}

fn paper() -> ModelConfig {
    ModelConfig::new(Preset::Paper)
}

fn tiny() -> ModelConfig {
    ModelConfig::new(Preset::Tiny)
}

/// A fresh folder under cargo's per-target temp dir.
fn scratch(test: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("model_weights_{test}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn compare_with_tsv(keys: &[aegis::model::KeySpec], tsv: &str) {
    let rows = read_tsv(tsv);
    assert_eq!(keys.len(), rows.len(), "{tsv}: number of keys");
    for (i, (k, r)) in keys.iter().zip(&rows).enumerate() {
        assert_eq!(k.name, r.name, "{tsv} row {i}: name");
        assert_eq!(k.shape, r.shape, "{tsv} row {i} ({}): shape", r.name);
        assert_eq!(
            k.is_int(),
            r.dtype == "int64",
            "{tsv} row {i} ({}): dtype",
            r.name
        );
        assert_eq!(
            k.is_buffer(),
            r.kind.starts_with("buffer"),
            "{tsv} row {i} ({}): buffer",
            r.name
        );
        assert_eq!(
            k.trainable(),
            r.kind == "param (trainable)",
            "{tsv} row {i} ({}): trainable",
            r.name
        );
    }
}

#[test]
fn paper_keys_reproduce_the_reference_state_dicts() {
    compare_with_tsv(&kpfcnn_keys(&paper()), "kpfcnn_state_dict.tsv");
    compare_with_tsv(&head_keys(&paper()), "transprnet_state_dict.tsv");
}

#[test]
fn paper_parameter_counts_match_keys_md() {
    let cfg = paper();
    let kp = kpfcnn_keys(&cfg);
    assert_eq!(kp.len(), 336);
    assert_eq!(trainable_params(&kp), 6_841_148);
    let enc = encoder_keys(&cfg);
    assert_eq!(enc.len(), 308);
    assert_eq!(trainable_params(&enc), 5_789_288);
    let kernel_sets = kp
        .iter()
        .filter(|k| matches!(k.kind, Kind::KernelPoints { .. }))
        .count();
    assert_eq!(kernel_sets, 22);
    assert_eq!(kp.iter().filter(|k| k.is_buffer()).count(), 147);
    let buffer_scalars: usize = kp.iter().filter(|k| k.is_buffer()).map(|k| k.numel()).sum();
    assert_eq!(buffer_scalars, 20_593);
    let head = head_keys(&cfg);
    assert_eq!(head.len(), 53);
    assert_eq!(trainable_params(&head), 35_488_832);
    assert!(head.iter().all(|k| k.trainable()));
    assert_eq!(model_keys(&cfg).len(), 336 + 53);
}

#[test]
fn tiny_has_the_same_names_with_smaller_shapes() {
    let (p, t) = (model_keys(&paper()), model_keys(&tiny()));
    assert_eq!(p.len(), t.len());
    let mut smaller = 0;
    for (a, b) in p.iter().zip(&t) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.shape.len(), b.shape.len(), "{}", a.name);
        assert!(
            a.shape.iter().zip(&b.shape).all(|(x, y)| y <= x),
            "{}: {:?} vs {:?}",
            a.name,
            b.shape,
            a.shape
        );
        smaller += usize::from(b.numel() < a.numel());
    }
    assert!(smaller > p.len() / 2, "only {smaller} tensors shrank");
    let cfg = tiny();
    assert_eq!(cfg.tap_widths(), [16, 64, 128]);
    // The tiny attention head is half F5's width (SPEC.md 7's 64); without attention F5 goes
    // to NetVLAD raw, so that head is F5's 128 wide.
    assert_eq!((cfg.head_width, cfg.ff_width), (64, 128));
    let plain = cfg.clone().with_attention(false);
    assert_eq!((plain.head_width, plain.ff_width), (128, 256));
    plain.validate().unwrap();
    assert_eq!(plain.with_attention(true), cfg);
    let tk = model_keys(&cfg);
    let get = |n: &str| tk.iter().find(|k| k.name == n).unwrap().shape.clone();
    assert_eq!(get("encoder_blocks.0.KPConv.weights"), vec![15, 4, 4]);
    assert_eq!(
        get("encoder_blocks.13.KPConv.offset_conv.weights"),
        vec![15, 32, 45]
    );
    assert_eq!(get("vlad_layer.FC_2.weight"), vec![32, 64 * 8]);
    assert_eq!(get("TE.layers.0.linear1.weight"), vec![128, 64]);
    assert_eq!(get("TE_5.linear1.weight"), vec![64, 128]);
}

#[test]
fn architecture_follows_the_block_table() {
    let blocks = paper().encoder_blocks();
    assert_eq!(blocks.len(), 14);
    let io: Vec<(usize, usize)> = blocks
        .iter()
        .map(|b| (b.in_dim, b.output_width()))
        .collect();
    assert_eq!(
        io,
        [
            (4, 32),
            (32, 64),
            (64, 64),
            (64, 128),
            (128, 128),
            (128, 128),
            (128, 256),
            (256, 256),
            (256, 256),
            (256, 512),
            (512, 512),
            (512, 512),
            (512, 1024),
            (1024, 1024)
        ]
    );
    for b in &blocks {
        let want_r = 0.1 * (1 << b.level) as f32;
        assert!((b.radius - want_r).abs() < 1e-6, "block {} radius", b.index);
        assert!(
            (b.extent - 0.4 * want_r).abs() < 1e-6,
            "block {} sigma",
            b.index
        );
        assert_eq!(b.deformable, b.index >= 6, "block {}", b.index);
    }
    let dec: Vec<(usize, usize, usize)> = paper()
        .decoder_unaries()
        .iter()
        .map(|u| (u.index, u.in_dim, u.out_dim))
        .collect();
    assert_eq!(
        dec,
        [(1, 1536, 512), (3, 768, 256), (5, 384, 128), (7, 192, 64)]
    );
    assert_eq!(paper().tap_widths(), [128, 512, 1024]);
}

#[test]
fn no_attention_head_uses_prnet_names() {
    let cfg = paper().with_attention(false);
    cfg.validate().unwrap();
    let keys = head_keys(&cfg);
    let got: Vec<(&str, Vec<usize>)> = keys
        .iter()
        .map(|k| (k.name.as_str(), k.shape.clone()))
        .collect();
    assert_eq!(
        got,
        [
            ("FC_2.mlp.weight", vec![1024, 128]),
            ("FC_2.batch_norm.bias", vec![1024]),
            ("FC_4.mlp.weight", vec![1024, 512]),
            ("FC_4.batch_norm.bias", vec![1024]),
            ("vlad_layer.cluster_centers", vec![1024, 64]),
            ("vlad_layer.FC_1.weight", vec![64, 1024]),
            ("vlad_layer.FC_1.bias", vec![64]),
            ("vlad_layer.FC_2.weight", vec![256, 65536]),
            ("vlad_layer.FC_2.bias", vec![256]),
        ]
    );
    let mut bad = tiny().with_attention(false);
    bad.head_width = 64;
    assert!(bad.validate().is_err());
    tiny().validate().unwrap();
}

#[test]
fn presets_parse_and_classes_map() {
    assert_eq!("paper".parse::<Preset>().unwrap(), Preset::Paper);
    assert_eq!("tiny".parse::<Preset>().unwrap(), Preset::Tiny);
    let err = "huge".parse::<Preset>().unwrap_err().to_string();
    assert!(err.contains("huge") && err.contains("tiny"), "{err}");
    let classes: Vec<i32> = (0..41).map(nyu40_to_class).collect();
    let ids = [
        1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39,
    ];
    for (id, c) in classes.iter().enumerate() {
        let want = ids
            .iter()
            .position(|&x| x == id as i32)
            .map_or(-1, |p| p as i32);
        assert_eq!(*c, want, "NYU40 id {id}");
    }
    assert_eq!(nyu40_to_class(-5), -1);
    assert_eq!(paper().max_points, 9000);
    assert_eq!(tiny().max_points, 2000);
    assert_eq!(
        (
            paper().ff_width,
            paper().heads,
            paper().clusters,
            paper().descriptor_dim
        ),
        (2048, 4, 64, 256)
    );
}

#[test]
fn initialisation_respects_pytorch_bounds() {
    let cfg = tiny();
    let keys = model_keys(&cfg);
    let w = init_weights(&keys, 3);
    for k in &keys {
        if k.is_int() {
            assert_eq!(w.counter(&k.name), Some(0), "{}", k.name);
            continue;
        }
        let v = &w.get(&k.name).unwrap().data;
        let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let bound = match k.kind {
            Kind::KpconvWeights => 1.0 / ((k.shape[1] * k.shape[2]) as f32).sqrt(),
            Kind::LinearWeight => 1.0 / (k.shape[1] as f32).sqrt(),
            Kind::LinearBias { fan_in } => 1.0 / (fan_in as f32).sqrt(),
            Kind::InProjWeight => (6.0 / (4 * k.shape[1]) as f32).sqrt(),
            _ => continue,
        };
        assert!(max <= bound, "{}: max {max} over bound {bound}", k.name);
        // A uniform sample of this size reaches close to its bound.
        if v.len() >= 200 {
            assert!(
                max > 0.95 * bound,
                "{}: max {max} far below bound {bound}",
                k.name
            );
            let var = v.iter().map(|x| (x * x) as f64).sum::<f64>() / v.len() as f64;
            let want = (bound * bound / 3.0) as f64;
            assert!(
                (var / want - 1.0).abs() < 0.25,
                "{}: variance {var} vs {want}",
                k.name
            );
        }
    }
    let ones = |n: &str| w.get(n).unwrap().data.iter().all(|&x| x == 1.0);
    let zeros = |n: &str| w.get(n).unwrap().data.iter().all(|&x| x == 0.0);
    assert!(ones("encoder_blocks.3.unary1.batch_norm.batch_norm.weight"));
    assert!(zeros("encoder_blocks.3.unary1.batch_norm.batch_norm.bias"));
    assert!(zeros(
        "encoder_blocks.3.unary1.batch_norm.batch_norm.running_mean"
    ));
    assert!(ones(
        "encoder_blocks.3.unary1.batch_norm.batch_norm.running_var"
    ));
    assert!(zeros("encoder_blocks.9.KPConv.offset_bias"));
    assert!(zeros("TE_4.self_attn.in_proj_bias") && zeros("TE_4.self_attn.out_proj.bias"));
    assert!(ones("TE.layers.0.norm2.weight") && zeros("TE.layers.0.norm2.bias"));
    assert!(zeros("head_mlp.batch_norm.bias"));
    let c = &w.get("vlad_layer.cluster_centers").unwrap().data;
    let mean = c.iter().map(|&x| x as f64).sum::<f64>() / c.len() as f64;
    let std = (c.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / c.len() as f64).sqrt();
    let want = 1.0 / (cfg.head_width as f64).sqrt();
    assert!(
        mean.abs() < 0.2 * want && (std / want - 1.0).abs() < 0.1,
        "cluster centres mean {mean} std {std}"
    );
}

#[test]
fn initialisation_is_deterministic_per_seed_and_per_name() {
    let cfg = tiny();
    let a = init_model(&cfg, 11);
    assert_eq!(a, init_model(&cfg, 11));
    let b = init_model(&cfg, 12);
    let name = "encoder_blocks.5.KPConv.weights";
    assert_ne!(a.get(name).unwrap().data, b.get(name).unwrap().data);
    // The head initialised alone equals the head of the whole model.
    let head = init_weights(&head_keys(&cfg), 11);
    for (n, p) in head.iter() {
        assert_eq!(a.get(n).unwrap(), p, "{n}");
    }
    assert_eq!(a.meta.preset, Some(Preset::Tiny));
    assert_eq!(a.meta.seed, Some(11));
    assert_eq!(a.meta.attention, Some(true));
}

fn points(w: &Weights, name: &str) -> Vec<[f32; 3]> {
    let p = w.get(name).unwrap();
    assert_eq!(p.shape, vec![15, 3], "{name}");
    p.data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn norm(p: &[f32; 3]) -> f32 {
    (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
}

#[test]
fn kernel_points_are_randomised_per_instance_and_scaled_per_layer() {
    let cfg = tiny();
    let keys = kpfcnn_keys(&cfg);
    let w = init_weights(&keys, 5);
    let sets: Vec<(&str, f32)> = keys
        .iter()
        .filter_map(|k| match k.kind {
            Kind::KernelPoints { radius } => Some((k.name.as_str(), radius)),
            _ => None,
        })
        .collect();
    assert_eq!(sets.len(), 22);
    let mut seen: Vec<Vec<[f32; 3]>> = Vec::new();
    for &(name, r) in &sets {
        let p = points(&w, name);
        assert!(
            norm(&p[0]) < 0.06 * r,
            "{name}: centre {:?} at radius {r}",
            p[0]
        );
        let mean = p[1..].iter().map(norm).sum::<f32>() / 14.0;
        assert!(
            (mean / r - 0.66).abs() < 0.02,
            "{name}: mean radius {mean} at radius {r}"
        );
        // A rotation about z only: z is the table's z (times r) up to the 1% noise.
        for (q, u) in p.iter().zip(&K15_UNIT) {
            assert!(
                (q[2] - (u[2] as f32) * r).abs() < 0.05 * r,
                "{name}: z {} vs {}",
                q[2],
                u[2]
            );
        }
        assert!(!seen.contains(&p), "{name} repeats another set");
        seen.push(p);
    }
    let radii: Vec<f32> = sets.iter().map(|s| s.1).collect();
    assert!((radii[0] - 0.1).abs() < 1e-6);
    assert!((radii[21] - 1.6).abs() < 1e-6);
    let other = init_weights(&keys, 6);
    assert_ne!(points(&w, sets[0].0), points(&other, sets[0].0));
}

#[test]
fn randomise_rotates_about_z_and_scales() {
    // Statistics over many draws: the noise has sd 0.01 per coordinate, the angle is uniform.
    let mut rng = Rng::new(1);
    let mut zs = Vec::new();
    let mut angles = Vec::new();
    for _ in 0..400 {
        let p = randomise(&K15_UNIT, 2.0, &mut rng);
        zs.push(p[1][2] as f64 / 2.0 - K15_UNIT[1][2]);
        let (x, y) = (p[11][0] as f64, p[11][1] as f64);
        angles.push(y.atan2(x) - K15_UNIT[11][1].atan2(K15_UNIT[11][0]));
    }
    let sd = (zs.iter().map(|z| z * z).sum::<f64>() / zs.len() as f64).sqrt();
    assert!((sd - 0.01).abs() < 0.0015, "noise sd {sd}");
    // Uniform rotation: the mean resultant length of the angles is near 0.
    let (c, s) = angles
        .iter()
        .fold((0.0, 0.0), |(c, s), a| (c + a.cos(), s + a.sin()));
    let r = (c * c + s * s).sqrt() / angles.len() as f64;
    assert!(r < 0.15, "angles not uniform: resultant {r}");
}

#[test]
fn repulsion_optimisation_reproduces_the_shipped_disposition() {
    let unit = optimise_disposition(15, 4, &mut Rng::new(2));
    assert_eq!(unit.len(), 15);
    assert_eq!(unit[0], [0.0; 3]);
    let r: Vec<f64> = unit[1..]
        .iter()
        .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
        .collect();
    for x in &r {
        assert!((x - 0.66).abs() < 0.02, "radius {x}");
    }
    // Same shape as the table up to rotation: the sorted pairwise distances agree.
    let dists = |pts: &[[f64; 3]]| {
        let mut d = Vec::new();
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                d.push(
                    ((pts[i][0] - pts[j][0]).powi(2)
                        + (pts[i][1] - pts[j][1]).powi(2)
                        + (pts[i][2] - pts[j][2]).powi(2))
                    .sqrt(),
                );
            }
        }
        d.sort_by(f64::total_cmp);
        d
    };
    let (got, want) = (dists(&unit), dists(&K15_UNIT));
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 0.03, "pairwise distances differ by up to {worst}");
}

#[test]
fn save_then_load_is_exact_and_keeps_metadata() {
    let dir = scratch("roundtrip");
    let path = dir.join("w.safetensors");
    let cfg = tiny();
    let mut w = init_model(&cfg, 9);
    w.meta.limits = Some([20, 25, 30, 35, 40]);
    w.meta
        .extra
        .insert("note".into(), "stage 1, epoch 3".into());
    w.set_counter(
        "encoder_blocks.0.batch_norm.batch_norm.num_batches_tracked",
        1234,
    );
    w.save(&path).unwrap();
    let back = Weights::load_checked(&path, &model_keys(&cfg)).unwrap();
    assert_eq!(back, w);
    assert_eq!(back.meta.limits, Some([20, 25, 30, 35, 40]));
    assert_eq!(back.meta.extra["note"], "stage 1, epoch 3");
    // A non-finite value is named with its tensor when the file is read, not met later as a
    // diverged run.
    let mut bad = w.clone();
    bad.get_mut("vlad_layer.FC_2.bias").unwrap().data[3] = f32::NAN;
    let nan = dir.join("nan.safetensors");
    bad.save(&nan).unwrap();
    let e = Weights::load(&nan).unwrap_err().to_string();
    assert!(
        e.contains("nan.safetensors") && e.contains("vlad_layer.FC_2.bias") && e.contains("NaN"),
        "{e}"
    );
    // The header alone gives the same metadata; a file cut inside its header is named.
    assert_eq!(Weights::read_meta(&path).unwrap(), back.meta);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..40]).unwrap();
    let e = Weights::read_meta(&cut).unwrap_err().to_string();
    assert!(
        e.contains("cut.safetensors") && e.contains("cut short"),
        "{e}"
    );
    // Bit-exact, including the kernel points the file carries.
    let name = "encoder_blocks.7.KPConv.offset_conv.kernel_points";
    let a: Vec<u32> = w
        .get(name)
        .unwrap()
        .data
        .iter()
        .map(|x| x.to_bits())
        .collect();
    let b: Vec<u32> = back
        .get(name)
        .unwrap()
        .data
        .iter()
        .map(|x| x.to_bits())
        .collect();
    assert_eq!(a, b);
    // The encoder alone reads out of the whole-model file; strict loading refuses the extras.
    let enc = Weights::load_subset(&path, &encoder_keys(&cfg)).unwrap();
    assert_eq!(
        enc.len(),
        encoder_keys(&cfg).iter().filter(|k| !k.is_int()).count()
    );
    assert!(Weights::load_checked(&path, &encoder_keys(&cfg)).is_err());
}

#[test]
fn mismatches_are_all_listed_in_one_error() {
    let dir = scratch("mismatch");
    let path = dir.join("bad.safetensors");
    let cfg = tiny();
    let keys = kpfcnn_keys(&cfg);
    let full = init_weights(&keys, 1);
    let mut w = Weights::new();
    for (n, p) in full.iter() {
        if n != "head_mlp.mlp.weight" && n != "encoder_blocks.2.unary2.mlp.weight" {
            w.insert(n, p.shape.clone(), p.data.clone()).unwrap();
        }
    }
    w.insert("bogus.weight", vec![2], vec![1.0, 2.0]).unwrap();
    w.insert(
        "encoder_blocks.0.KPConv.weights",
        vec![15, 4, 5],
        vec![0.0; 300],
    )
    .unwrap();
    w.meta.preset = Some(Preset::Paper);
    // Counters are left out entirely: that is accepted, not reported.
    w.save(&path).unwrap();
    let err = Weights::load_checked(&path, &keys).unwrap_err();
    assert!(matches!(err, Error::Checkpoint { .. }), "{err:?}");
    let msg = err.to_string();
    for needle in [
        "bad.safetensors",
        "missing (2)",
        "head_mlp.mlp.weight",
        "encoder_blocks.2.unary2.mlp.weight",
        "extra (1): bogus.weight",
        "wrong shape (1)",
        "encoder_blocks.0.KPConv.weights is [15,4,5] in the file, [15,4,4] in the model",
        "preset paper",
    ] {
        assert!(msg.contains(needle), "message lacks {needle:?}:\n{msg}");
    }
    assert!(!msg.contains("num_batches_tracked"), "{msg}");
    // A file of the other preset fails on every tensor: the report names a dozen of each kind
    // and counts the rest.
    let paper = dir.join("paper.safetensors");
    init_weights(&kpfcnn_keys(&ModelConfig::new(Preset::Paper)), 2)
        .save(&paper)
        .unwrap();
    let msg = Weights::load_checked(&paper, &keys)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("more") && msg.len() < 4000,
        "{} bytes:\n{msg}",
        msg.len()
    );
    // Read as a part of a larger file, the extra tensor is no error, and the count says how
    // many of the part's tensors fail.
    let msg = Weights::load_subset(&path, &keys).unwrap_err().to_string();
    assert!(
        msg.contains("3 of the ")
            && msg.contains(" tensors read from the file's ")
            && !msg.contains("bogus"),
        "{msg}"
    );
    // With every counter absent but everything else right, loading succeeds and counts from 0.
    let mut ok = full.clone();
    let counter = "encoder_blocks.4.unary1.batch_norm.batch_norm.num_batches_tracked";
    ok.set_counter(counter, 7);
    let mut no_counters = Weights::new();
    for (n, p) in ok.iter() {
        no_counters
            .insert(n, p.shape.clone(), p.data.clone())
            .unwrap();
    }
    no_counters.save(&path).unwrap();
    let back = Weights::load_checked(&path, &keys).unwrap();
    assert_eq!(back.counter(counter), Some(0));
}

#[test]
fn saving_is_atomic_and_leaves_no_temporary() {
    let dir = scratch("atomic");
    let path = dir.join("model.safetensors");
    let cfg = tiny();
    init_model(&cfg, 1).save(&path).unwrap();
    let w2 = init_model(&cfg, 2);
    w2.save(&path).unwrap();
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["model.safetensors"]);
    assert_eq!(Weights::load(&path).unwrap().meta.seed, Some(2));
    // A destination that cannot be written is an I/O error naming it, with nothing left over.
    let missing = dir.join("no/such/dir/w.safetensors");
    let err = w2.save(&missing).unwrap_err();
    assert!(
        matches!(err, Error::Io { .. }) && err.to_string().contains("no/such/dir"),
        "{err}"
    );
    // A directory in the way of the rename: the temporary is removed.
    let blocked = dir.join("taken");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("x"), b"x").unwrap();
    assert!(w2.save(&blocked).is_err());
    let mut left: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["model.safetensors", "taken"]);
}

#[test]
fn other_float_dtypes_and_int_counters_load() {
    use safetensors::tensor::{Dtype, TensorView};
    let dir = scratch("dtypes");
    let path = dir.join("mixed.safetensors");
    let f64s: Vec<u8> = [0.5f64, -1.25, 3.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    // 1.0, -2.0, 65504 (max half), 2^-24 (smallest subnormal half).
    let f16s: Vec<u8> = [0x3c00u16, 0xc000, 0x7bff, 0x0001]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let bf16s: Vec<u8> = [0x3f80u16, 0xc040]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let count: Vec<u8> = 42i64.to_le_bytes().to_vec();
    let tensors = vec![
        ("a", TensorView::new(Dtype::F64, vec![3], &f64s).unwrap()),
        ("b", TensorView::new(Dtype::F16, vec![2, 2], &f16s).unwrap()),
        ("c", TensorView::new(Dtype::BF16, vec![2], &bf16s).unwrap()),
        (
            "x.batch_norm.num_batches_tracked",
            TensorView::new(Dtype::I64, vec![], &count).unwrap(),
        ),
    ];
    std::fs::write(&path, safetensors::serialize(tensors, None).unwrap()).unwrap();
    let w = Weights::load(&path).unwrap();
    assert_eq!(w.get("a").unwrap().data, [0.5, -1.25, 3.0]);
    assert_eq!(
        w.get("b").unwrap().data,
        [1.0, -2.0, 65504.0, 2f32.powi(-24)]
    );
    assert_eq!(w.get("b").unwrap().shape, [2, 2]);
    assert_eq!(w.get("c").unwrap().data, [1.0, -3.0]);
    assert_eq!(w.counter("x.batch_norm.num_batches_tracked"), Some(42));
    // An integer tensor that is not a counter is refused by name.
    let ints = [1i32, 2]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect::<Vec<u8>>();
    let bad = vec![("idx", TensorView::new(Dtype::I32, vec![2], &ints).unwrap())];
    std::fs::write(&path, safetensors::serialize(bad, None).unwrap()).unwrap();
    let err = Weights::load(&path).unwrap_err().to_string();
    assert!(err.contains("idx") && err.contains("I32"), "{err}");
    // Not a safetensors file at all.
    std::fs::write(&path, b"hello").unwrap();
    let err = Weights::load(&path).unwrap_err();
    assert!(matches!(err, Error::Checkpoint { .. }), "{err:?}");
}

#[test]
fn bad_metadata_is_reported() {
    let dir = scratch("meta");
    let path = dir.join("m.safetensors");
    let data = 1.0f32.to_le_bytes();
    let t = vec![(
        "a",
        safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, vec![1], &data)
            .unwrap(),
    )];
    // Not counts, and a level limited to no neighbour at all.
    for limits in ["1,2,x", "40,40,0,60,60"] {
        let meta = [("aegis.limits".to_string(), limits.to_string())]
            .into_iter()
            .collect();
        let bytes = safetensors::serialize(t.clone(), Some(meta)).unwrap();
        std::fs::write(&path, bytes).unwrap();
        let err = Weights::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("aegis.limits") && err.contains("m.safetensors"),
            "{limits}: {err}"
        );
    }
}

#[test]
fn a_loaded_kpfcnn_and_a_fresh_head_make_the_whole_model() {
    let cfg = tiny();
    let mut w = init_weights(&kpfcnn_keys(&cfg), 4);
    w.meta.limits = Some([1, 2, 3, 4, 5]);
    let head = init_model(&cfg, 8);
    let head_only = init_weights(&head_keys(&cfg), 8);
    w.extend(head_only.clone()).unwrap();
    let path = Path::new("whole.safetensors");
    w.check(path, &model_keys(&cfg), false).unwrap();
    assert_eq!(
        w.get("TE_5.linear1.weight"),
        head.get("TE_5.linear1.weight")
    );
    assert_eq!(w.meta.limits, Some([1, 2, 3, 4, 5]));
    let err = w.extend(head_only).unwrap_err().to_string();
    assert!(err.contains("TE_2.self_attn.in_proj_weight"), "{err}");
}

/// A checkpoint with zeroed data resumed silently with other weights, and one with a swapped
/// shape in its header failed as weights lacking the decoder; aegis's files carry a checksum
/// that names either as a damaged file. Files without one (other tools') still load.
#[test]
fn damaged_files_are_named_as_damaged() {
    let dir = scratch("damaged");
    let path = dir.join("w.safetensors");
    let w = init_model(&tiny(), 5);
    w.save(&path).unwrap();
    let good = std::fs::read(&path).unwrap();
    let damaged = |bytes: &[u8]| {
        std::fs::write(&path, bytes).unwrap();
        Weights::load(&path).unwrap_err().to_string()
    };
    // Four bytes near the end of the data zeroed.
    let mut zeroed = good.clone();
    let n = zeroed.len();
    zeroed[n - 64..n - 60].copy_from_slice(&[0, 0, 0, 0]);
    let e = damaged(&zeroed);
    assert!(
        e.contains("w.safetensors") && e.contains("the file is damaged"),
        "{e}"
    );
    // A shape in the header swapped for one of the same length and size.
    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(good[8..8 + header_len].to_vec()).unwrap();
    let swapped = header.replacen("[64,192]", "[192,64]", 1);
    assert_ne!(swapped, header, "the tiny model has a [64, 192] tensor");
    let mut bytes = good[..8].to_vec();
    bytes.extend_from_slice(swapped.as_bytes());
    bytes.extend_from_slice(&good[8 + header_len..]);
    let e = damaged(&bytes);
    assert!(e.contains("the file is damaged"), "{e}");
    // Without the checksum (as another tool writes) the same tensors load.
    let unsummed = header.replacen("\"aegis.checksum\"", "\"aegis.checksux\"", 1);
    let mut bytes = good[..8].to_vec();
    bytes.extend_from_slice(unsummed.as_bytes());
    bytes.extend_from_slice(&good[8 + header_len..]);
    std::fs::write(&path, &bytes).unwrap();
    let back = Weights::load(&path).unwrap();
    assert_eq!(
        back.get("encoder_blocks.0.KPConv.weights"),
        w.get("encoder_blocks.0.KPConv.weights")
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
