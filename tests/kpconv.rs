//! KPConv on the GPU against the f64 reference of `cpu::kpconv` and `cpu::loss`: forward,
//! every gradient (dx, dW, dkernel), rigid and per-query kernel points, the deformed kernel
//! points and the fitting and repulsion regularisers. Geometry comes from the real radius
//! search (random clouds, truncated rows and shadow padding, so row lengths vary), from a device
//! pyramid of a synthetic room, and from a hand-made matrix with known answers. Sizes are
//! awkward on purpose (nq = 1, 7, 65; cin 3, 5; cout 7, 33). Outputs are poisoned with NaN first.

mod common;

use aegis::cpu::kpconv::{self as reference, KernelPoints as CpuKernel, KpGeometry as CpuGeo};
use aegis::cpu::loss;
use aegis::cpu::neighbors::radius_neighbors;
use aegis::gpu::DType;
use aegis::ops::elementwise;
use aegis::ops::kpconv::{
    self, KernelPoints, KpConvGrads, KpConvSaved, KpGeometry, RepulsionGrad, KERNEL_POINTS,
};
use aegis::ops::neighbors::invert;
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

const K: usize = KERNEL_POINTS;
const REL: f32 = 1e-4;
const ABS: f32 = 1e-4;

/// A KPConv problem on the host (f32, as uploaded) with its sizes.
struct Problem {
    queries: Vec<[f32; 3]>,
    supports: Vec<[f32; 3]>,
    neighbors: Vec<u32>,
    stride: usize,
    sigma: f32,
    /// `[K]` shared or `[nq * K]` per query.
    kernel: Vec<[f32; 3]>,
    per_query: bool,
    cin: usize,
    cout: usize,
    x: Vec<f32>,
    w: Vec<f32>,
    dy: Vec<f32>,
}

fn to64(p: &[[f32; 3]]) -> Vec<[f64; 3]> {
    p.iter().map(|v| v.map(f64::from)).collect()
}

fn to64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn to32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn flat(p: &[[f64; 3]]) -> Vec<f32> {
    p.iter().flat_map(|v| v.map(|x| x as f32)).collect()
}

fn upload3(gpu: &Gpu, p: &[[f32; 3]]) -> Tensor {
    let f: Vec<f32> = p.iter().flatten().copied().collect();
    gpu.upload(&f, &[f.len()]).unwrap()
}

fn poisoned(gpu: &Gpu, n: usize) -> Tensor {
    let t = gpu.empty(&[n], DType::F32).unwrap();
    let mut r = gpu.recorder("poison");
    elementwise::fill(&mut r, &t, f32::NAN).unwrap();
    r.submit().unwrap();
    t
}

fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    gpu.read(t).unwrap()
}

/// Random kernel points in the ball of `radius`, the first at the centre (KEYS.md 4).
fn kernel_points(rng: &mut Rng, radius: f32) -> Vec<[f32; 3]> {
    let mut kp = vec![[0.0f32; 3]];
    while kp.len() < K {
        let p = [0; 3].map(|_: i32| (2.0 * rng.f32() - 1.0) * radius);
        if p.iter().map(|v| v * v).sum::<f32>() < radius * radius {
            kp.push(p);
        }
    }
    kp
}

impl Problem {
    /// Random supports in a box, the first `nq` of them (or fresh points) as queries, radius
    /// neighbours truncated at `limit`, so rows are partly shadow and partly cut.
    #[allow(clippy::too_many_arguments)]
    fn random(
        seed: u64,
        nq: usize,
        ns: usize,
        limit: usize,
        (cin, cout): (usize, usize),
        per_query: bool,
        strided: bool,
    ) -> Problem {
        let mut rng = Rng::new(seed);
        let extent = 1.0f32;
        let supports: Vec<[f32; 3]> = (0..ns)
            .map(|_| [0; 3].map(|_: i32| rng.f32() * extent))
            .collect();
        let queries: Vec<[f32; 3]> = if strided {
            (0..nq)
                .map(|_| [0; 3].map(|_: i32| rng.f32() * extent))
                .collect()
        } else {
            supports[..nq].to_vec()
        };
        let radius = 0.3f32;
        let m = radius_neighbors(&queries, &[nq], &supports, &[ns], radius, limit);
        let sigma = 0.12f32;
        let shared = kernel_points(&mut rng, 0.66 * radius);
        let kernel = if per_query {
            (0..nq)
                .flat_map(|_| {
                    shared
                        .iter()
                        .map(|p| p.map(|v| v + 0.5 * sigma * (2.0 * rng.f32() - 1.0)))
                        .collect::<Vec<_>>()
                })
                .collect()
        } else {
            shared
        };
        Problem {
            queries,
            supports,
            neighbors: m.index,
            stride: limit,
            sigma,
            kernel,
            per_query,
            cin,
            cout,
            x: common::uniform(&mut rng, ns * cin, -1.0, 1.0),
            w: common::uniform(&mut rng, K * cin * cout, -1.0, 1.0),
            dy: common::uniform(&mut rng, nq * cout, -1.0, 1.0),
        }
    }

    fn nq(&self) -> usize {
        self.queries.len()
    }

    fn ns(&self) -> usize {
        self.supports.len()
    }
}

/// The f64 view of a problem for the reference.
struct Host {
    queries: Vec<[f64; 3]>,
    supports: Vec<[f64; 3]>,
    kernel: Vec<[f64; 3]>,
}

impl Host {
    fn of(p: &Problem) -> Host {
        Host {
            queries: to64(&p.queries),
            supports: to64(&p.supports),
            kernel: to64(&p.kernel),
        }
    }

    fn geo<'a>(&'a self, p: &'a Problem) -> CpuGeo<'a> {
        let kernel = if p.per_query {
            CpuKernel::PerQuery(&self.kernel)
        } else {
            CpuKernel::Shared(&self.kernel)
        };
        CpuGeo::new(
            &self.queries,
            &self.supports,
            &p.neighbors,
            p.stride,
            kernel,
            f64::from(p.sigma),
        )
    }
}

/// No neighbour lies within 3e-6 sigma of a kernel point's influence boundary (where f32 and
/// f64 may disagree on whether `h > 0`, which switches a whole term of dL/dkernel).
fn assert_no_boundary_pairs(geo: &CpuGeo) {
    for i in 0..geo.num_queries() {
        for j in 0..geo.width() {
            let Some((_, d)) = geo.neighbor(i, j) else {
                continue;
            };
            for k in 0..K {
                let kp = geo.kernel_point(i, k);
                let r: f64 = (0..3).map(|a| (d[a] - kp[a]).powi(2)).sum::<f64>().sqrt();
                assert!(
                    (r / geo.sigma() - 1.0).abs() > 3e-6,
                    "seed gives a pair on the influence boundary: pick another seed"
                );
            }
        }
    }
}

/// The problem on the device.
struct Device {
    queries: Tensor,
    supports: Tensor,
    neighbors: Tensor,
    kernel: Tensor,
    x: Tensor,
    w: Tensor,
    dy: Tensor,
}

impl Device {
    fn of(gpu: &Gpu, p: &Problem) -> Device {
        Device {
            queries: upload3(gpu, &p.queries),
            supports: upload3(gpu, &p.supports),
            neighbors: gpu
                .upload(&p.neighbors, &[p.neighbors.len().max(1)])
                .unwrap(),
            kernel: upload3(gpu, &p.kernel),
            x: gpu.upload(&p.x, &[p.x.len()]).unwrap(),
            w: gpu.upload(&p.w, &[p.w.len()]).unwrap(),
            dy: gpu.upload(&p.dy, &[p.dy.len()]).unwrap(),
        }
    }

    fn geo<'a>(&'a self, p: &Problem) -> KpGeometry<'a> {
        KpGeometry {
            queries: &self.queries,
            supports: &self.supports,
            neighbors: &self.neighbors,
            nq: p.nq(),
            ns: p.ns(),
            stride: p.stride,
            sigma: p.sigma,
            kernel: if p.per_query {
                KernelPoints::PerQuery(&self.kernel)
            } else {
                KernelPoints::Shared(&self.kernel)
            },
        }
    }
}

/// Forward and backward on the device; returns `(y, dx, dw, dkernel)` (`dx` left poisoned
/// without `with_dx`, as the first block's convolution runs: its input needs no gradient).
fn run_gpu(gpu: &Gpu, p: &Problem, accumulate_from: Option<f32>, with_dx: bool) -> [Vec<f32>; 4] {
    let d = Device::of(gpu, p);
    let geo = d.geo(p);
    let (nq, ns) = (p.nq(), p.ns());
    let y = poisoned(gpu, nq * p.cout);
    let f = poisoned(gpu, nq * K * p.cin);
    let start = |n: usize| match accumulate_from {
        Some(v) => gpu.upload(&vec![v; n], &[n]).unwrap(),
        None => poisoned(gpu, n),
    };
    let dx = start(ns * p.cin);
    let dw = start(K * p.cin * p.cout);
    let dk = start(nq * K * 3);
    let mut r = gpu.recorder("kpconv test");
    kpconv::kpconv_forward(&mut r, &geo, &d.x, p.cin, &d.w, p.cout, &y, Some(&f)).unwrap();
    let inverted = invert(&mut r, &d.neighbors, nq, p.stride, ns).unwrap();
    let saved = KpConvSaved {
        x: &d.x,
        cin: p.cin,
        w: &d.w,
        cout: p.cout,
        f: &f,
    };
    let grads = KpConvGrads {
        dx: with_dx.then_some(&dx),
        dw: Some(&dw),
        dkernel: p.per_query.then_some(&dk),
        accumulate: accumulate_from.is_some(),
    };
    kpconv::kpconv_backward(&mut r, &geo, &saved, &d.dy, Some(&inverted), &grads).unwrap();
    r.submit().unwrap();
    [
        read(gpu, &y),
        read(gpu, &dx),
        read(gpu, &dw),
        read(gpu, &dk),
    ]
}

fn check(gpu: &Gpu, p: &Problem, what: &str) {
    let h = Host::of(p);
    let geo = h.geo(p);
    if p.per_query {
        assert_no_boundary_pairs(&geo);
    }
    let (x, w) = (to64s(&p.x), to64s(&p.w));
    let y = reference::kpconv_fwd(&geo, &x, p.cin, &w, p.cout);
    let g = reference::kpconv_bwd(&geo, &x, p.cin, &w, p.cout, &to64s(&p.dy));
    let [gy, gdx, gdw, gdk] = run_gpu(gpu, p, None, true);
    common::assert_close(&gy, &to32(&y), REL, ABS, &format!("{what}: y"));
    common::assert_close(&gdx, &to32(&g.dx), REL, ABS, &format!("{what}: dx"));
    common::assert_close(&gdw, &to32(&g.dw), REL, ABS, &format!("{what}: dw"));
    if let Some(dk) = &g.dkernel {
        common::assert_close(&gdk, &flat(dk), REL, 1e-3, &format!("{what}: dkernel"));
    }
    // Without dx (the first block's convolution): the same weight and kernel gradients.
    let [_, _, gdw, gdk] = run_gpu(gpu, p, None, false);
    common::assert_close(&gdw, &to32(&g.dw), REL, ABS, &format!("{what}: dw, no dx"));
    if let Some(dk) = &g.dkernel {
        common::assert_close(
            &gdk,
            &flat(dk),
            REL,
            1e-3,
            &format!("{what}: dkernel, no dx"),
        );
    }
}

#[test]
fn rigid_matches_cpu_at_awkward_sizes() {
    let gpu = common::gpu();
    for (seed, nq, ns, limit, io, strided) in [
        (1u64, 1usize, 40usize, 9usize, (3usize, 7usize), false),
        (2, 7, 60, 12, (5, 33), true),
        (3, 65, 200, 20, (3, 33), false),
        (4, 65, 150, 16, (16, 7), true),
    ] {
        let p = Problem::random(seed, nq, ns, limit, io, false, strided);
        check(&gpu, &p, &format!("rigid nq={nq} io={io:?}"));
    }
}

#[test]
fn per_query_kernel_points_match_cpu_with_every_gradient() {
    let gpu = common::gpu();
    for (seed, nq, ns, limit, io) in [
        (11u64, 1usize, 50usize, 10usize, (5usize, 7usize)),
        (12, 7, 80, 14, (3, 33)),
        (13, 65, 160, 18, (5, 7)),
        (14, 40, 120, 25, (37, 33)),
    ] {
        let p = Problem::random(seed, nq, ns, limit, io, true, nq % 2 == 1);
        check(&gpu, &p, &format!("deformable nq={nq} io={io:?}"));
    }
}

#[test]
fn backward_accumulates_into_existing_gradients() {
    let gpu = common::gpu();
    let p = Problem::random(21, 7, 60, 12, (5, 7), true, false);
    let h = Host::of(&p);
    let geo = h.geo(&p);
    assert_no_boundary_pairs(&geo);
    let g = reference::kpconv_bwd(
        &geo,
        &to64s(&p.x),
        p.cin,
        &to64s(&p.w),
        p.cout,
        &to64s(&p.dy),
    );
    let [_, gdx, gdw, gdk] = run_gpu(&gpu, &p, Some(0.25), true);
    let plus = |v: &[f64]| v.iter().map(|&x| x as f32 + 0.25).collect::<Vec<f32>>();
    common::assert_close(&gdx, &plus(&g.dx), REL, ABS, "accumulated dx");
    common::assert_close(&gdw, &plus(&g.dw), REL, ABS, "accumulated dw");
    let dk: Vec<f64> = g.dkernel.unwrap().iter().flatten().copied().collect();
    common::assert_close(&gdk, &plus(&dk), REL, 1e-3, "accumulated dkernel");
}

/// Query at the origin; kernel point 0 at the origin, the others far away (no influence).
/// Row 0: support 1 at the query (h = 1), support 0 at sigma / 2 (h = 1/2), then a shadow;
/// row 1 (query at support 2): only support 2 itself, then shadows.
#[test]
fn hand_made_matrix_gives_known_values() {
    let gpu = common::gpu();
    let sigma = 0.2f32;
    let mut kernel = vec![[0.0f32; 3]; K];
    for (k, kp) in kernel.iter_mut().enumerate().skip(1) {
        *kp = [10.0 * k as f32, 0.0, 0.0];
    }
    let p = Problem {
        queries: vec![[0.0; 3], [1.0, 1.0, 1.0]],
        supports: vec![[0.1, 0.0, 0.0], [0.0; 3], [1.0, 1.0, 1.0]],
        neighbors: vec![1, 0, 3, 2, 3, 3],
        stride: 3,
        sigma,
        kernel,
        per_query: false,
        cin: 2,
        cout: 1,
        x: vec![2.0, 4.0, 10.0, 20.0, 1.0, -1.0],
        // Only kernel point 0 matters: y = F[0, 0] * 1 + F[0, 1] * 3.
        w: (0..K * 2)
            .map(|i| if i < 2 { [1.0, 3.0][i] } else { 7.0 })
            .collect(),
        dy: vec![1.0, 2.0],
    };
    let [y, dx, dw, _] = run_gpu(&gpu, &p, None, true);
    // Row 0: F = 1 * (10, 20) + 0.5 * (2, 4) = (11, 22); y = 11 + 66 = 77. Row 1: F = (1, -1).
    common::assert_close(&y, &[77.0, -2.0], 1e-6, 1e-5, "hand-made y");
    // dF[0, 0, :] = dy * W[0] = (1, 3) and (2, 6); dx[s] = h * dF of the rows naming s.
    common::assert_close(
        &dx,
        &[0.5, 1.5, 1.0, 3.0, 2.0, 6.0],
        1e-6,
        1e-5,
        "hand-made dx",
    );
    let mut want_dw = vec![0.0f32; K * 2];
    want_dw[0] = 11.0 + 2.0;
    want_dw[1] = 22.0 - 2.0;
    common::assert_close(&dw, &want_dw, 1e-6, 1e-5, "hand-made dw");
}

/// KPConv at level 0 and the strided level 0 -> 1 of a device pyramid of a synthetic room:
/// device point and index tensors (with capacities and the device's shadow index) used as they
/// are, against the reference on the downloaded pyramid.
#[test]
fn device_pyramid_geometry_matches_cpu() {
    use aegis::data::Cloud;
    use aegis::ops::pyramid::{build, level0, PyramidConfig};
    let gpu = common::gpu();
    let mut rng = Rng::new(31);
    // A floor and two walls, 0.6 m x 0.6 m, jittered: a few hundred level-0 points.
    let mut points = Vec::new();
    for _ in 0..3000 {
        let (a, b) = (0.6 * rng.f32(), 0.6 * rng.f32());
        let n = 0.004 * rng.f32();
        points.push(match rng.below(3) {
            0 => [a, b, n],
            1 => [a, n, b],
            _ => [n, a, b],
        });
    }
    let cloud = Cloud {
        points,
        colors: None,
        labels: None,
    };
    let cfg = PyramidConfig {
        limits: Some([12, 12, 12, 12, 12]),
        ..PyramidConfig::default()
    };
    let l0 = level0(&gpu, &[cloud], &cfg).unwrap();
    let pyr = build(&gpu, &l0, &cfg).unwrap();
    let host = pyr.download(&gpu).unwrap();
    let mut rng = Rng::new(32);
    let (l0h, l1h) = (&host.levels[0], &host.levels[1]);
    let cases = [
        (
            &l0h.points,
            &l0h.points,
            &l0h.neighbors,
            &pyr.levels[0].neighbors,
            "level 0",
        ),
        (
            &l1h.points,
            &l0h.points,
            l0h.pools.as_ref().unwrap(),
            pyr.levels[0].pools.as_ref().unwrap(),
            "strided 0 -> 1",
        ),
    ];
    for (qh, sh, nh, nd, what) in cases {
        let (nq, ns) = (qh.len(), sh.len());
        assert!(nq > 10 && ns > 10, "{what}: the room is too small");
        assert!(
            nh.index.contains(&(ns as u32)),
            "{what}: no shadow neighbours, the test would miss them"
        );
        let radius = 0.1f32;
        let p = Problem {
            queries: qh.clone(),
            supports: sh.clone(),
            neighbors: nh.index.clone(),
            stride: nh.stride,
            sigma: 0.04,
            kernel: kernel_points(&mut rng, 0.66 * radius),
            per_query: false,
            cin: 5,
            cout: 7,
            x: common::uniform(&mut rng, ns * 5, -1.0, 1.0),
            w: common::uniform(&mut rng, K * 35, -1.0, 1.0),
            dy: common::uniform(&mut rng, nq * 7, -1.0, 1.0),
        };
        let h = Host::of(&p);
        let geo = h.geo(&p);
        let (x, w) = (to64s(&p.x), to64s(&p.w));
        let want_y = reference::kpconv_fwd(&geo, &x, 5, &w, 7);
        let want = reference::kpconv_bwd(&geo, &x, 5, &w, 7, &to64s(&p.dy));
        // The device's own tensors: queries and supports at their capacity.
        let (qd, sd) = if what == "level 0" {
            (&pyr.levels[0].points, &pyr.levels[0].points)
        } else {
            (&pyr.levels[1].points, &pyr.levels[0].points)
        };
        let d = Device::of(&gpu, &p);
        let geo_d = KpGeometry {
            queries: &qd.xyz,
            supports: &sd.xyz,
            neighbors: &nd.index,
            nq,
            ns,
            stride: nd.width,
            sigma: p.sigma,
            kernel: KernelPoints::Shared(&d.kernel),
        };
        let y = poisoned(&gpu, nq * 7);
        let f = poisoned(&gpu, nq * K * 5);
        let (dx, dw) = (poisoned(&gpu, ns * 5), poisoned(&gpu, K * 35));
        let mut r = gpu.recorder("pyramid kpconv");
        kpconv::kpconv_forward(&mut r, &geo_d, &d.x, 5, &d.w, 7, &y, Some(&f)).unwrap();
        let inv = invert(&mut r, &nd.index, nq, nd.width, ns).unwrap();
        let saved = KpConvSaved {
            x: &d.x,
            cin: 5,
            w: &d.w,
            cout: 7,
            f: &f,
        };
        let grads = KpConvGrads {
            dx: Some(&dx),
            dw: Some(&dw),
            ..KpConvGrads::default()
        };
        kpconv::kpconv_backward(&mut r, &geo_d, &saved, &d.dy, Some(&inv), &grads).unwrap();
        r.submit().unwrap();
        common::assert_close(
            &read(&gpu, &y),
            &to32(&want_y),
            REL,
            ABS,
            &format!("{what}: y"),
        );
        common::assert_close(
            &read(&gpu, &dx),
            &to32(&want.dx),
            REL,
            ABS,
            &format!("{what}: dx"),
        );
        common::assert_close(
            &read(&gpu, &dw),
            &to32(&want.dw),
            REL,
            ABS,
            &format!("{what}: dw"),
        );
    }
}

#[test]
fn deformed_kernel_points_forward_and_backward_match_cpu() {
    let gpu = common::gpu();
    let mut rng = Rng::new(41);
    let (nq, sigma) = (65usize, 0.16f32);
    let offsets = common::uniform(&mut rng, nq * 3 * K, -1.0, 1.0);
    let bias = common::uniform(&mut rng, 3 * K, -0.5, 0.5);
    let rigid = kernel_points(&mut rng, 0.3);
    let dk = common::uniform(&mut rng, nq * K * 3, -1.0, 1.0);
    let want = reference::deform_kernel_fwd(
        &to64s(&offsets),
        &to64s(&bias),
        &to64(&rigid),
        f64::from(sigma),
    );
    let dk3: Vec<[f64; 3]> = dk
        .chunks(3)
        .map(|c| [0, 1, 2].map(|a| f64::from(c[a])))
        .collect();
    let want_b = reference::deform_kernel_bwd(&dk3, K, f64::from(sigma));
    let t = |v: &[f32]| gpu.upload(v, &[v.len()]).unwrap();
    let (to, tb, tr, tdk) = (t(&offsets), t(&bias), upload3(&gpu, &rigid), t(&dk));
    let out = poisoned(&gpu, nq * K * 3);
    let d_off = poisoned(&gpu, nq * K * 3);
    let d_bias = t(&[1.0; 3 * K]);
    let mut r = gpu.recorder("deform test");
    kpconv::deform_kernel_points(&mut r, &to, &tb, &tr, nq, sigma, &out).unwrap();
    kpconv::deform_kernel_points_backward(&mut r, &tdk, nq, sigma, &d_off, &d_bias, true).unwrap();
    r.submit().unwrap();
    common::assert_close(
        &read(&gpu, &out),
        &flat(&want),
        REL,
        1e-6,
        "deformed points",
    );
    common::assert_close(
        &read(&gpu, &d_off),
        &to32(&want_b.d_offset_features),
        REL,
        1e-6,
        "d offsets",
    );
    let bias_plus: Vec<f32> = want_b
        .d_offset_bias
        .iter()
        .map(|&v| v as f32 + 1.0)
        .collect();
    common::assert_close(
        &read(&gpu, &d_bias),
        &bias_plus,
        REL,
        1e-5,
        "d bias (accumulated)",
    );
}

/// The nearest slot of every (query, kernel point) is clear of the second nearest, so f32 and
/// f64 agree on the argmin.
fn assert_clear_minima(geo: &CpuGeo) {
    for i in 0..geo.num_queries() {
        for k in 0..K {
            let kp = geo.kernel_point(i, k);
            let mut d: Vec<f64> = (0..geo.width())
                .map(|j| {
                    let r = geo.relative_with_shadow(i, j);
                    (0..3).map(|a| (r[a] - kp[a]).powi(2)).sum()
                })
                .collect();
            d.sort_by(f64::total_cmp);
            if d.len() > 1 {
                assert!(
                    d[1] - d[0] > 1e-5 * d[1] || d[1] == d[0],
                    "seed gives a near-tie for min_d2: pick another seed"
                );
            }
        }
    }
}

#[test]
fn regularisers_match_cpu() {
    let gpu = common::gpu();
    for (seed, nq, limit) in [(51u64, 1usize, 6usize), (52, 7, 10), (53, 65, 14)] {
        let p = Problem::random(seed, nq, 100, limit, (3, 7), true, true);
        let h = Host::of(&p);
        let geo = h.geo(&p);
        assert_clear_minima(&geo);
        let sigma = f64::from(p.sigma);
        let min = reference::min_d2(&geo);
        let fit = loss::fitting_loss_fwd(&min, sigma);
        let fit_g = loss::fitting_loss_bwd(&geo, &min);
        let rho = loss::REPULSE_EXTENT;
        let rep = loss::repulsion_loss_fwd(&h.kernel, K, sigma, rho);
        let rep_g = loss::repulsion_loss_bwd(&h.kernel, K, sigma, rho);

        let d = Device::of(&gpu, &p);
        let geo_d = d.geo(&p);
        let (fit_t, rep_t) = (poisoned(&gpu, 1), poisoned(&gpu, 1));
        let dk = poisoned(&gpu, nq * K * 3);
        let mut r = gpu.recorder("regularisers");
        let m = kpconv::min_d2(&mut r, &geo_d).unwrap();
        kpconv::fitting_loss(&mut r, &m, nq, p.sigma, &fit_t).unwrap();
        // dkernel = 2 dL_fit + 1 dL_rep, as the training loss weighs them.
        kpconv::fitting_loss_backward(&mut r, &geo_d, &m, 2.0, &dk, false).unwrap();
        let grad = RepulsionGrad {
            dkernel: &dk,
            upstream: 1.0,
            accumulate: true,
        };
        let rho32 = rho as f32;
        kpconv::repulsion_loss(&mut r, &d.kernel, nq, p.sigma, rho32, &rep_t, Some(grad)).unwrap();
        r.submit().unwrap();
        let what = format!("nq={nq}");
        let argmin: Vec<u32> = gpu.read(&m.argmin).unwrap();
        assert_eq!(argmin, min.argmin, "{what}: argmin");
        common::assert_close(
            &read(&gpu, &m.d2),
            &to32(&min.d2),
            REL,
            1e-7,
            &format!("{what}: d2"),
        );
        common::assert_close(
            &read(&gpu, &fit_t),
            &[fit as f32],
            REL,
            1e-7,
            &format!("{what}: fit"),
        );
        common::assert_close(
            &read(&gpu, &rep_t),
            &[rep as f32],
            REL,
            1e-6,
            &format!("{what}: rep"),
        );
        let want: Vec<f32> = fit_g
            .iter()
            .zip(&rep_g)
            .flat_map(|(f, r)| [0, 1, 2].map(|a| (2.0 * f[a] + r[a]) as f32))
            .collect();
        common::assert_close(
            &read(&gpu, &dk),
            &want,
            REL,
            1e-5,
            &format!("{what}: dkernel"),
        );
    }
}

#[test]
fn shared_kernel_points_have_no_kernel_gradient() {
    let gpu = common::gpu();
    let p = Problem::random(61, 7, 40, 8, (3, 7), false, false);
    let d = Device::of(&gpu, &p);
    let geo = d.geo(&p);
    let f = gpu.empty(&[p.nq() * K * p.cin], DType::F32).unwrap();
    let dk = gpu.empty(&[p.nq() * K * 3], DType::F32).unwrap();
    let saved = KpConvSaved {
        x: &d.x,
        cin: p.cin,
        w: &d.w,
        cout: p.cout,
        f: &f,
    };
    let grads = KpConvGrads {
        dkernel: Some(&dk),
        ..KpConvGrads::default()
    };
    let mut r = gpu.recorder("refused");
    let err = kpconv::kpconv_backward(&mut r, &geo, &saved, &d.dy, None, &grads);
    assert!(
        err.is_err(),
        "dkernel of shared kernel points must be refused"
    );
}
