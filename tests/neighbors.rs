//! GPU radius neighbours against the CPU reference, exactly: order (nearest first, ties by
//! index), truncation, shadow padding, counts before truncation; batches never cross clouds.
//! Every case runs with each search kernel the device offers (subgroup and portable), with and
//! without the host-known extent, and self searches also with the queries being the supports'
//! own tensors (the subgroup kernel then takes the queries in cell order). The nearest-only
//! search of upsampling (rows of one, counts 0 or 1) against its own reference, also on grids
//! coarser than its radius and on lattices full of exact ties across cell faces.

mod common;

use aegis::cpu::neighbors::{nearest_neighbors, radius_neighbors};
use aegis::ops::neighbors::{
    nearest_grid, radius_search, radius_search_with, support_grid, Variant,
};
use aegis::ops::voxel::{check_grids, Points};
use aegis::rng::Rng;
use aegis::Gpu;

fn cloud(rng: &mut Rng, lengths: &[usize], extent: f32) -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    for (b, &l) in lengths.iter().enumerate() {
        for _ in 0..l {
            // Clouds overlap in space on purpose: only the cloud ids may keep them apart.
            out.push([0; 3].map(|_: i32| rng.f32() * extent + 0.01 * b as f32));
        }
    }
    out
}

fn check(
    gpu: &Gpu,
    q: &[[f32; 3]],
    ql: &[usize],
    s: &[[f32; 3]],
    sl: &[usize],
    r: f32,
    limit: usize,
) {
    let want = radius_neighbors(q, ql, s, sl, r, limit);
    let same = q.as_ptr() == s.as_ptr() && ql == sl;
    // With the host-known extent (dense cell table, short sort keys) and without it (binary
    // search over the cells, full-width keys), each kernel, and for self searches with one
    // tensor on both sides: all must give the reference exactly.
    let variants: Vec<Variant> = Variant::ALL
        .into_iter()
        .filter(|v| v.available(gpu))
        .collect();
    assert!(variants.contains(&Variant::Portable));
    for variant in variants {
        for known in [true, false] {
            for shared in [false, true] {
                if shared && !same {
                    continue;
                }
                let mut qp = Points::upload(gpu, q, ql).unwrap();
                let mut sp = Points::upload(gpu, s, sl).unwrap();
                if !known {
                    qp.extent = None;
                    sp.extent = None;
                }
                let supports = if shared { &qp } else { &sp };
                let mut rec = gpu.recorder("neighbors test");
                let nb = radius_search_with(&mut rec, &qp, supports, r, limit, variant).unwrap();
                rec.submit().unwrap();
                check_grids(gpu, &nb.grid, r).unwrap();
                let what = format!("{variant:?}, extent known: {known}, one tensor: {shared}");
                let count: Vec<u32> = gpu.read(&nb.count).unwrap();
                assert_eq!(&count[..q.len()], want.count.as_slice(), "counts ({what})");
                if limit > 0 {
                    let index: Vec<u32> = gpu.read(&nb.index).unwrap();
                    assert_eq!(
                        &index[..q.len() * limit],
                        want.index.as_slice(),
                        "indices ({what})"
                    );
                }
            }
        }
    }
}

/// The default kernel is the subgroup one exactly on CPU adapters with subgroups of 8, and it
/// agrees with [`radius_search`] (the entry point the pyramid uses).
#[test]
fn default_variant_follows_the_adapter() {
    let gpu = common::gpu();
    let subgroup = Variant::Subgroup.available(&gpu);
    let want = if gpu.is_cpu() && common::subgroup_kernel(&gpu, subgroup, &[8], "subgroup search") {
        Variant::Subgroup
    } else {
        Variant::Portable
    };
    if std::env::var("AEGIS_NEIGHBORS").is_err() {
        assert_eq!(Variant::best(&gpu), want);
        // Self searches in cell order take the default; searches of other queries (pools,
        // upsampling) keep the portable kernel.
        assert_eq!(Variant::for_search(&gpu, true), want);
        assert_eq!(Variant::for_search(&gpu, false), Variant::Portable);
        // Without optional features there are no subgroups: the portable kernel, and asking
        // for the subgroup one is an error, not a wrong answer.
        let plain = common::gpu_plain();
        assert_eq!(Variant::best(&plain), Variant::Portable);
        let pts = Points::upload(&plain, &[[0.0; 3]], &[1]).unwrap();
        let mut rec = plain.recorder("neighbors plain");
        assert!(radius_search_with(&mut rec, &pts, &pts, 0.1, 4, Variant::Subgroup).is_err());
    }
    let mut rng = Rng::new(26);
    let p = cloud(&mut rng, &[400], 1.0);
    let pts = Points::upload(&gpu, &p, &[400]).unwrap();
    let mut rec = gpu.recorder("neighbors default");
    let nb = radius_search(&mut rec, &pts, &pts, 0.2, 12).unwrap();
    rec.submit().unwrap();
    let index: Vec<u32> = gpu.read(&nb.index).unwrap();
    let cpu = radius_neighbors(&p, &[400], &p, &[400], 0.2, 12);
    assert_eq!(&index[..400 * 12], cpu.index.as_slice());
}

#[test]
fn self_neighbors_match_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(21);
    for &(n, limit) in &[(1usize, 4usize), (7, 3), (65, 10), (1000, 17), (3001, 40)] {
        let p = cloud(&mut rng, &[n], 1.0);
        check(&gpu, &p, &[n], &p, &[n], 0.15, limit);
    }
}

/// Dense neighbourhoods (up to about 340 neighbours inside the cube, fewer near its faces):
/// queries with more than the device keeps from its first pass (256, UNSORTED in
/// shaders/neighbors_common.wgsl) fill their rows by a second visit of the candidates, the
/// others from the kept list; limits below and above the width that switches the device from
/// one insertion sort to distance buckets.
#[test]
fn crowded_neighbourhoods_match_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(27);
    let p = cloud(&mut rng, &[3000], 1.0);
    let counts = radius_neighbors(&p, &[3000], &p, &[3000], 0.3, 0).count;
    assert!(counts.iter().any(|&c| c > 256) && counts.iter().any(|&c| c <= 256));
    for &limit in &[1usize, 8, 9, 40, 64] {
        check(&gpu, &p, &[3000], &p, &[3000], 0.3, limit);
    }
}

#[test]
fn counts_only_and_no_truncation() {
    let gpu = common::gpu();
    let mut rng = Rng::new(22);
    let p = cloud(&mut rng, &[2000], 1.0);
    check(&gpu, &p, &[2000], &p, &[2000], 0.2, 0);
    check(&gpu, &p, &[2000], &p, &[2000], 0.2, 200);
}

#[test]
fn batches_never_cross_clouds() {
    let gpu = common::gpu();
    let mut rng = Rng::new(23);
    let lens = [500, 0, 3, 800];
    let p = cloud(&mut rng, &lens, 0.7);
    check(&gpu, &p, &lens, &p, &lens, 0.12, 12);
}

#[test]
fn queries_from_another_level() {
    // Pool-style (coarse queries, fine supports) and upsample-style (fine queries outside the
    // coarse supports' box).
    let gpu = common::gpu();
    let mut rng = Rng::new(24);
    let fine = cloud(&mut rng, &[1500, 700], 1.0);
    let coarse = cloud(&mut rng, &[90, 40], 0.8);
    check(&gpu, &coarse, &[90, 40], &fine, &[1500, 700], 0.2, 25);
    check(&gpu, &fine, &[1500, 700], &coarse, &[90, 40], 0.4, 1);
    // A cloud with no supports: every row is shadow (wide rows and the nearest-only search).
    check(&gpu, &coarse, &[90, 40], &fine[..1500], &[1500, 0], 0.3, 5);
    check(&gpu, &coarse, &[90, 40], &fine[..1500], &[1500, 0], 0.3, 1);
}

#[test]
fn duplicates_tie_by_index() {
    let gpu = common::gpu();
    let mut p = vec![[0.5f32, 0.5, 0.5]; 50];
    p.extend((0..50).map(|i| [0.5 + 0.001 * i as f32, 0.5, 0.5]));
    check(&gpu, &p, &[100], &p, &[100], 0.03, 60);
    // The nearest-only search breaks the same ties.
    check(&gpu, &p, &[100], &p, &[100], 0.03, 1);
}

#[test]
fn inverted_lists_group_positions_by_support() {
    use aegis::ops::neighbors::invert;
    let gpu = common::gpu();
    let mut rng = Rng::new(25);
    for &(rows, stride, ns) in &[
        (1usize, 1usize, 1usize),
        (7, 3, 5),
        (300, 17, 120),
        (1000, 40, 3000),
    ] {
        // Random entries with plenty of shadows (== ns) and supports nobody names.
        let index: Vec<u32> = (0..rows * stride)
            .map(|_| {
                if rng.below(4) == 0 {
                    ns as u32
                } else {
                    rng.below(ns) as u32
                }
            })
            .collect();
        let t = gpu.upload(&index, &[index.len()]).unwrap();
        let mut r = gpu.recorder("invert");
        let inv = invert(&mut r, &t, rows, stride, ns).unwrap();
        r.submit().unwrap();
        let entries: Vec<u32> = gpu.read(&inv.entries).unwrap();
        let start: Vec<u32> = gpu.read(&inv.start).unwrap();
        assert_eq!(start.len(), ns + 1);
        for s in 0..ns {
            let want: Vec<u32> = (0..index.len() as u32)
                .filter(|&p| index[p as usize] == s as u32)
                .collect();
            let got = &entries[start[s] as usize..start[s + 1] as usize];
            assert_eq!(got, want.as_slice(), "support {s} of {rows}x{stride}");
        }
        let shadows = index.iter().filter(|&&i| i as usize >= ns).count();
        assert_eq!(start[ns] as usize, index.len() - shadows);
    }
}

/// The nearest-only search on the device against [`nearest_neighbors`], exactly, with the
/// supports binned at `grid_r` >= `r`, with and without the host-known extent. The reference
/// itself is the first column of the radius search, with counts cut to 0/1.
fn check_nearest(
    gpu: &Gpu,
    q: &[[f32; 3]],
    ql: &[usize],
    s: &[[f32; 3]],
    sl: &[usize],
    r: f32,
    grid_r: f32,
) {
    let want = nearest_neighbors(q, ql, s, sl, r);
    let full = radius_neighbors(q, ql, s, sl, r, 1);
    assert_eq!(want.index, full.index, "reference: nearest first");
    let cut: Vec<u32> = full.count.iter().map(|&c| c.min(1)).collect();
    assert_eq!(want.count, cut, "reference: counts 0 or 1");
    for known in [true, false] {
        let mut qp = Points::upload(gpu, q, ql).unwrap();
        let mut sp = Points::upload(gpu, s, sl).unwrap();
        if !known {
            qp.extent = None;
            sp.extent = None;
        }
        let mut rec = gpu.recorder("nearest test");
        let grid = support_grid(&mut rec, &sp, grid_r).unwrap();
        let nb = nearest_grid(&mut rec, &qp, &sp, &grid, r).unwrap();
        rec.submit().unwrap();
        check_grids(gpu, &nb.grid, grid_r).unwrap();
        let what = format!("r {r}, grid {grid_r}, extent known: {known}");
        assert_eq!(nb.width, 1);
        let count: Vec<u32> = gpu.read(&nb.count).unwrap();
        assert_eq!(&count[..q.len()], want.count.as_slice(), "counts ({what})");
        let index: Vec<u32> = gpu.read(&nb.index).unwrap();
        assert_eq!(&index[..q.len()], want.index.as_slice(), "indices ({what})");
    }
}

#[test]
fn nearest_only_matches_cpu() {
    // Upsample-style: fine queries (also outside the coarse box), coarse supports, a batch of
    // two, awkward sizes, and a cloud without supports.
    let gpu = common::gpu();
    let mut rng = Rng::new(28);
    let (fl, cl) = ([1500, 7, 700], [90, 1, 40]);
    let fine = cloud(&mut rng, &fl, 1.0);
    let coarse = cloud(&mut rng, &cl, 0.8);
    for (r, grid_r) in [(0.2, 0.2), (0.4, 0.4), (0.15, 0.55)] {
        check_nearest(&gpu, &fine, &fl, &coarse, &cl, r, grid_r);
    }
    check_nearest(&gpu, &fine, &fl, &coarse[..91], &[90, 1, 0], 0.3, 0.3);
    // Self search: every query finds itself.
    check_nearest(&gpu, &coarse, &cl, &coarse, &cl, 0.1, 0.1);
}

/// Queries and supports on lattices of binary fractions: distances are exact, so many
/// supports tie at the nearest distance, in different cells (the skipped cells must not
/// hide a tie with a smaller index); support indices in random order; duplicates.
#[test]
fn nearest_only_ties_across_cells() {
    let gpu = common::gpu();
    let mut rng = Rng::new(29);
    let mut supports: Vec<[f32; 3]> = Vec::new();
    for x in 0..12 {
        for y in 0..12 {
            for z in 0..3 {
                supports.push([x as f32 * 0.125, y as f32 * 0.125, z as f32 * 0.125]);
            }
        }
    }
    supports.extend_from_within(..40);
    rng.shuffle(&mut supports);
    // Steps of half the supports' spacing, a little past the lattice on every side.
    let mut step = |n: usize| rng.below(n) as f32 * 0.0625 - 0.0625;
    let queries: Vec<[f32; 3]> = (0..700).map(|_| [step(26), step(26), step(8)]).collect();
    let (nq, ns) = (queries.len(), supports.len());
    for (r, grid_r) in [(0.25, 0.25), (0.3, 0.3), (0.125, 0.5), (0.0625, 0.25)] {
        check_nearest(&gpu, &queries, &[nq], &supports, &[ns], r, grid_r);
    }
}

#[test]
fn nearest_only_radius_above_the_grid_is_an_error() {
    let gpu = common::gpu();
    let pts = Points::upload(&gpu, &[[0.0; 3]], &[1]).unwrap();
    let mut rec = gpu.recorder("nearest radius");
    let grid = support_grid(&mut rec, &pts, 0.1).unwrap();
    let err = nearest_grid(&mut rec, &pts, &pts, &grid, 0.2).unwrap_err();
    assert!(err.to_string().contains("cell side"), "{err}");
}
