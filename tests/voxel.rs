//! GPU grid subsampling against the CPU reference: indices (order, lengths, labels) exactly,
//! coordinates within 1e-6 relative, on seeded clouds of awkward sizes, batches, empty clouds,
//! clouds that collapse to one voxel, and duplicate points.

mod common;

use aegis::cpu::voxel as cpu;
use aegis::gpu::DType;
use aegis::ops::voxel::{check_grids, grid_subsample, Points};
use aegis::rng::Rng;
use aegis::Gpu;

struct Case {
    points: Vec<[f32; 3]>,
    colors: Vec<[f32; 3]>,
    labels: Vec<i32>,
    lengths: Vec<usize>,
}

fn random_case(rng: &mut Rng, lengths: &[usize], extent: f32, label_kinds: i32) -> Case {
    let n: usize = lengths.iter().sum();
    let mut points = Vec::with_capacity(n);
    for (b, &l) in lengths.iter().enumerate() {
        let shift = b as f32 * 3.7 - 2.0;
        for _ in 0..l {
            points.push([0; 3].map(|_: i32| rng.f32() * extent + shift));
        }
    }
    Case {
        colors: (0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect(),
        labels: (0..n)
            .map(|_| rng.below(label_kinds as usize) as i32 * 3 - 1)
            .collect(),
        points,
        lengths: lengths.to_vec(),
    }
}

/// Both with the host-known extent (short sort keys, output sized by the grid bound) and
/// without it (full-width keys, output as large as the input).
fn check(gpu: &Gpu, case: &Case, dl: f32) {
    for known in [true, false] {
        check_with(gpu, case, dl, known);
    }
}

fn check_with(gpu: &Gpu, case: &Case, dl: f32, extent_known: bool) {
    let mut pts = Points::upload(gpu, &case.points, &case.lengths).unwrap();
    if !extent_known {
        pts.extent = None;
    }
    let colors = gpu
        .upload(
            bytemuck::cast_slice::<[f32; 3], f32>(&case.colors),
            &[3 * case.points.len()],
        )
        .unwrap();
    let labels = gpu.upload(&case.labels, &[case.points.len()]).unwrap();
    let mut r = gpu.recorder("subsample test");
    let out = grid_subsample(&mut r, &pts, Some(&colors), Some(&labels), dl).unwrap();
    r.submit().unwrap();
    check_grids(gpu, &out.grid, dl).unwrap();
    let (got_pts, got_len) = out.points.download(gpu).unwrap();
    let got_col: Vec<f32> = gpu.read(out.colors.as_ref().unwrap()).unwrap();
    let got_lab: Vec<i32> = gpu.read(out.labels.as_ref().unwrap()).unwrap();

    let (want, want_len) = cpu::grid_subsample_batch(
        &case.points,
        &case.lengths,
        Some(&case.colors),
        Some(&case.labels),
        dl,
    );
    assert_eq!(got_len, want_len, "points per cloud");
    assert_eq!(got_pts.len(), want.points.len());
    let m = got_pts.len();
    assert_eq!(
        &got_lab[..m],
        want.labels.as_ref().unwrap().as_slice(),
        "labels"
    );
    for i in 0..m {
        for a in 0..3 {
            let (g, w) = (got_pts[i][a], want.points[i][a]);
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                "point {i} axis {a}: {g} vs {w}"
            );
            let (gc, wc) = (got_col[3 * i + a], want.colors.as_ref().unwrap()[i][a]);
            assert!((gc - wc).abs() <= 1e-5, "colour {i}: {gc} vs {wc}");
        }
    }
}

#[test]
fn matches_cpu_on_awkward_sizes() {
    let gpu = common::gpu();
    let mut rng = Rng::new(11);
    for &n in &[1usize, 7, 65, 257, 1000, 4099] {
        let case = random_case(&mut rng, &[n], 2.0, 5);
        check(&gpu, &case, 0.13);
    }
}

#[test]
fn batches_keep_clouds_apart() {
    let gpu = common::gpu();
    let mut rng = Rng::new(12);
    let case = random_case(&mut rng, &[300, 0, 1, 2000, 57], 3.0, 40);
    check(&gpu, &case, 0.1);
}

#[test]
fn many_clouds_use_the_high_key_word() {
    let gpu = common::gpu();
    let mut rng = Rng::new(13);
    let lengths: Vec<usize> = (0..300).map(|i| (i * 7) % 23).collect();
    let case = random_case(&mut rng, &lengths, 1.0, 3);
    check(&gpu, &case, 0.25);
}

#[test]
fn collapse_to_one_voxel_and_duplicates() {
    let gpu = common::gpu();
    let mut rng = Rng::new(14);
    // Everything in one voxel.
    let mut case = random_case(&mut rng, &[5000], 0.01, 20);
    check(&gpu, &case, 1.0);
    // Exact duplicates and a voxel with more than 16 distinct labels (exact fallback path).
    let p = case.points[0];
    for i in 0..case.points.len() {
        if i % 2 == 0 {
            case.points[i] = p;
        }
    }
    check(&gpu, &case, 0.004);
}

#[test]
fn real_sensor_frame_matches_cpu() {
    let gpu = common::gpu();
    let cloud = aegis::data::ply::read_ply(
        std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/redwood_frame0_raw_open3d_ascii.ply"
        )),
        &Default::default(),
    )
    .unwrap();
    let n = cloud.len();
    let case = Case {
        colors: cloud.colors.clone().unwrap(),
        labels: vec![0; n],
        points: cloud.points.clone(),
        lengths: vec![n],
    };
    check(&gpu, &case, 0.04);
}

/// A host extent that understates a cloud (the sort would be cut short) is caught by the grid
/// check rather than giving wrong voxels silently.
#[test]
fn an_understated_extent_is_an_error() {
    let gpu = common::gpu();
    let mut rng = Rng::new(14);
    let case = random_case(&mut rng, &[500], 2.0, 3);
    let mut pts = Points::upload(&gpu, &case.points, &case.lengths).unwrap();
    pts.extent = Some([0.1; 3]);
    let mut r = gpu.recorder("understated extent");
    let out = grid_subsample(&mut r, &pts, None, None, 0.05).unwrap();
    r.submit().unwrap();
    let err = check_grids(&gpu, &out.grid, 0.05).unwrap_err().to_string();
    assert!(err.contains("host-known extent"), "{err}");
}

#[test]
fn empty_input_gives_empty_output() {
    let gpu = common::gpu();
    let pts = Points::upload(&gpu, &[], &[0]).unwrap();
    let mut r = gpu.recorder("empty");
    let out = grid_subsample(&mut r, &pts, None, None, 0.1).unwrap();
    r.submit().unwrap();
    let (p, l) = out.points.download(&gpu).unwrap();
    assert!(p.is_empty());
    assert_eq!(l, vec![0]);
    let _ = DType::F32;
}

/// On a device that binds at most 64 KiB, a batch whose points pass that goes cloud by cloud,
/// and a cloud whose points alone pass it is subsampled on the host by the reference: the same
/// clouds as on a device with room for all of them.
#[test]
fn clouds_past_the_binding_limit_are_subsampled_all_the_same() {
    use aegis::ops::pyramid::subsample_clouds;
    let gpu = common::gpu();
    let limit = 64 << 10;
    let small = common::gpu_binding_limit(limit);
    let mut rng = Rng::new(77);
    let lengths = [3000, 2500, 7000];
    // 12 bytes a point: the first two fit alone but not together, the third not alone.
    assert!(12 * 3000 < limit && 12 * 5500 > limit && 12 * 7000 > limit);
    let case = random_case(&mut rng, &lengths, 1.5, 5);
    let mut clouds = Vec::new();
    let mut start = 0;
    for &n in &lengths {
        let r = start..start + n;
        clouds.push(aegis::data::Cloud {
            points: case.points[r.clone()].to_vec(),
            colors: Some(case.colors[r.clone()].to_vec()),
            labels: Some(case.labels[r].to_vec()),
        });
        start += n;
    }
    let want = subsample_clouds(&gpu, &clouds, 0.04).unwrap();
    let got = subsample_clouds(&small, &clouds, 0.04).unwrap();
    assert_eq!(got.len(), 3);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(g.len() > 100, "cloud {i}: {} points", g.len());
        assert_eq!(g.labels, w.labels, "cloud {i}: labels");
        let flat = |c: &aegis::data::Cloud| c.points.iter().flatten().copied().collect::<Vec<_>>();
        common::assert_close(&flat(g), &flat(w), 1e-6, 1e-6, &format!("cloud {i} points"));
        let colors = |c: &aegis::data::Cloud| {
            c.colors
                .iter()
                .flatten()
                .flatten()
                .copied()
                .collect::<Vec<f32>>()
        };
        common::assert_close(
            &colors(g),
            &colors(w),
            1e-6,
            1e-6,
            &format!("cloud {i} colours"),
        );
    }
}
