//! KPConv (rigid and deformable), forward and backward (f64 reference; KEYS.md 3.2 and 5.3-5.4).
//!
//! Conventions (binding for the whole crate):
//! - points are `[f64; 3]` in metres; features are row-major `[N, C]`;
//! - a neighbour matrix is `[Nq, H]` row-major `u32` indices into the `Ns` support points; the
//!   shadow index `Ns` means "no neighbour": its coordinates are [`SHADOW_COORD`] on every axis
//!   and its feature row is zero, so it contributes exactly nothing (KEYS.md 5.3);
//! - weights are `[K, Cin, Cout]`, right-multiplied; kernel points are `[K, 3]` in metres (rigid)
//!   or `[Nq, K, 3]` (deformable: one deformed set per query);
//! - influence `h_ijk = max(0, 1 - |d_ij - k_k| / sigma)` with `d_ij = s_n(i,j) - q_i`, sum
//!   aggregation, NO normalisation by the neighbour count:
//!   `y[i, o] = sum_k sum_c (sum_j h_ijk x[n(i,j), c]) W[k, c, o]`; no bias.
//! - Derivative of `h` with respect to the kernel point: `(d - k) / (|d - k| sigma)` where
//!   `h > 0`, and the subgradient 0 at `|d - k| = 0` and wherever `h = 0`.
//!
//! Deformable KPConv (KEYS.md 5.4): an offset KPConv (rigid, `3K` outputs) plus `offset_bias`
//! gives `[Nq, 3K]` offset features; channel `3k + c` is coordinate `c` of kernel point `k`;
//! `k~_ik = kernel_points[k] + sigma * offset_features[i, 3k + c]`. The re-filtering of
//! neighbours farther than sigma from every deformed point is skipped: their influence is already
//! 0. [`min_d2`] gives the per-(query, kernel point) nearest squared distance that the fitting
//! regulariser ([`crate::cpu::loss`]) needs, over the full row, shadows included.

// Index loops mirror the formulas the kernels implement.
#![allow(clippy::needless_range_loop)]

/// Coordinate of the shadow support point on every axis.
pub const SHADOW_COORD: f64 = 1e6;

/// Kernel point positions used by one KPConv call.
#[derive(Clone, Copy, Debug)]
pub enum KernelPoints<'a> {
    /// One set of `K` points shared by every query (rigid KPConv).
    Shared(&'a [[f64; 3]]),
    /// One set per query, `[Nq * K]` row-major (deformable KPConv's `k~_ik`).
    PerQuery(&'a [[f64; 3]]),
}

/// The geometry of one KPConv call: queries, supports, neighbours, kernel points and extent.
#[derive(Clone, Copy, Debug)]
pub struct KpGeometry<'a> {
    queries: &'a [[f64; 3]],
    supports: &'a [[f64; 3]],
    neighbors: &'a [u32],
    width: usize,
    kernel: KernelPoints<'a>,
    k: usize,
    sigma: f64,
}

impl<'a> KpGeometry<'a> {
    /// Checks the shapes and builds the geometry.
    ///
    /// # Panics
    /// If `neighbors` is not `[Nq, width]`, an index exceeds `Ns` (the shadow), a per-query
    /// kernel is not `[Nq, K]`, or `sigma` is not positive.
    pub fn new(
        queries: &'a [[f64; 3]],
        supports: &'a [[f64; 3]],
        neighbors: &'a [u32],
        width: usize,
        kernel: KernelPoints<'a>,
        sigma: f64,
    ) -> Self {
        let nq = queries.len();
        assert_eq!(
            neighbors.len(),
            nq * width,
            "kpconv: neighbors must be [{nq}, {width}]"
        );
        let ns = supports.len();
        if let Some(bad) = neighbors.iter().find(|&&s| s as usize > ns) {
            panic!("kpconv: neighbour index {bad} exceeds the shadow index {ns}");
        }
        assert!(sigma > 0.0, "kpconv: sigma must be positive, got {sigma}");
        let k = match kernel {
            KernelPoints::Shared(kp) => kp.len(),
            KernelPoints::PerQuery(kp) => {
                assert!(
                    nq > 0 && kp.len().is_multiple_of(nq),
                    "kpconv: per-query kernel must be [Nq, K]"
                );
                kp.len() / nq
            }
        };
        KpGeometry {
            queries,
            supports,
            neighbors,
            width,
            kernel,
            k,
            sigma,
        }
    }

    /// Number of query points `Nq`.
    pub fn num_queries(&self) -> usize {
        self.queries.len()
    }

    /// Number of support points `Ns` (also the shadow index).
    pub fn num_supports(&self) -> usize {
        self.supports.len()
    }

    /// Number of kernel points `K`.
    pub fn num_kernel_points(&self) -> usize {
        self.k
    }

    /// Neighbour matrix width `H`.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The influence extent sigma.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// Kernel point `k` as seen by query `i`.
    pub fn kernel_point(&self, i: usize, k: usize) -> [f64; 3] {
        match self.kernel {
            KernelPoints::Shared(kp) => kp[k],
            KernelPoints::PerQuery(kp) => kp[i * self.k + k],
        }
    }

    /// Whether the kernel points are per query (deformable).
    pub fn is_per_query(&self) -> bool {
        matches!(self.kernel, KernelPoints::PerQuery(_))
    }

    /// Support index and relative position `d_ij` of neighbour slot `j` of query `i`;
    /// `None` for the shadow.
    pub fn neighbor(&self, i: usize, j: usize) -> Option<(usize, [f64; 3])> {
        let s = self.neighbors[i * self.width + j] as usize;
        (s < self.supports.len()).then(|| (s, sub(self.supports[s], self.queries[i])))
    }

    /// Relative position of slot `j` of query `i`, with the shadow at [`SHADOW_COORD`].
    pub fn relative_with_shadow(&self, i: usize, j: usize) -> [f64; 3] {
        match self.neighbor(i, j) {
            Some((_, d)) => d,
            None => sub([SHADOW_COORD; 3], self.queries[i]),
        }
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Linear influence `max(0, 1 - |d - kp| / sigma)`.
pub fn influence(d: [f64; 3], kp: [f64; 3], sigma: f64) -> f64 {
    (1.0 - norm(sub(d, kp)) / sigma).max(0.0)
}

/// `F[k, c] = sum_j h_ijk x[n(i,j), c]` for query `i`, into `f` (`[K, Cin]`).
fn weighted_features(geo: &KpGeometry, x: &[f64], c_in: usize, i: usize, f: &mut [f64]) {
    f.fill(0.0);
    for j in 0..geo.width {
        let Some((s, d)) = geo.neighbor(i, j) else {
            continue;
        };
        let xs = &x[s * c_in..(s + 1) * c_in];
        for k in 0..geo.k {
            let h = influence(d, geo.kernel_point(i, k), geo.sigma);
            if h > 0.0 {
                for (acc, v) in f[k * c_in..(k + 1) * c_in].iter_mut().zip(xs) {
                    *acc += h * v;
                }
            }
        }
    }
}

fn check_shapes(geo: &KpGeometry, x: &[f64], c_in: usize, w: &[f64], c_out: usize) {
    let (ns, k) = (geo.num_supports(), geo.k);
    assert_eq!(
        x.len(),
        ns * c_in,
        "kpconv: x must be [{ns}, {c_in}] (no shadow row)"
    );
    assert_eq!(
        w.len(),
        k * c_in * c_out,
        "kpconv: weights must be [{k}, {c_in}, {c_out}]"
    );
}

/// KPConv forward: `y` (`[Nq, Cout]`) from support features `x` (`[Ns, Cin]`, without the
/// shadow row) and weights `w` (`[K, Cin, Cout]`).
pub fn kpconv_fwd(geo: &KpGeometry, x: &[f64], c_in: usize, w: &[f64], c_out: usize) -> Vec<f64> {
    check_shapes(geo, x, c_in, w, c_out);
    let mut y = vec![0.0; geo.num_queries() * c_out];
    let mut f = vec![0.0; geo.k * c_in];
    for (i, yi) in y
        .chunks_exact_mut(c_out.max(1))
        .enumerate()
        .take(geo.num_queries())
    {
        weighted_features(geo, x, c_in, i, &mut f);
        for (kc, &fk) in f.iter().enumerate() {
            if fk != 0.0 {
                for (acc, wv) in yi.iter_mut().zip(&w[kc * c_out..(kc + 1) * c_out]) {
                    *acc += fk * wv;
                }
            }
        }
    }
    y
}

/// Gradients of a KPConv.
#[derive(Clone, Debug, PartialEq)]
pub struct KpConvGrads {
    /// `dL/dx`, `[Ns, Cin]` (scattered over the neighbour lists).
    pub dx: Vec<f64>,
    /// `dL/dW`, `[K, Cin, Cout]`.
    pub dw: Vec<f64>,
    /// `dL/dk~`, `[Nq, K]` per-query kernel point gradients; `Some` only for
    /// [`KernelPoints::PerQuery`] (shared kernel points are not trained).
    pub dkernel: Option<Vec<[f64; 3]>>,
}

/// KPConv backward from the output gradient `dy` (`[Nq, Cout]`).
pub fn kpconv_bwd(
    geo: &KpGeometry,
    x: &[f64],
    c_in: usize,
    w: &[f64],
    c_out: usize,
    dy: &[f64],
) -> KpConvGrads {
    check_shapes(geo, x, c_in, w, c_out);
    let (nq, k) = (geo.num_queries(), geo.k);
    assert_eq!(
        dy.len(),
        nq * c_out,
        "kpconv_bwd: dy must be [{nq}, {c_out}]"
    );
    let mut dx = vec![0.0; x.len()];
    let mut dw = vec![0.0; w.len()];
    let mut dkernel = geo.is_per_query().then(|| vec![[0.0; 3]; nq * k]);
    let mut f = vec![0.0; k * c_in];
    let mut g = vec![0.0; k * c_in];
    for i in 0..nq {
        let dyi = &dy[i * c_out..(i + 1) * c_out];
        weighted_features(geo, x, c_in, i, &mut f);
        // dW[k,c,:] += F[k,c] dy_i and G[k,c] = dL/dF[k,c] = W[k,c,:] . dy_i.
        for kc in 0..k * c_in {
            let wrow = &w[kc * c_out..(kc + 1) * c_out];
            let dwrow = &mut dw[kc * c_out..(kc + 1) * c_out];
            let mut s = 0.0;
            for o in 0..c_out {
                dwrow[o] += f[kc] * dyi[o];
                s += wrow[o] * dyi[o];
            }
            g[kc] = s;
        }
        scatter_neighbors(geo, x, c_in, i, &g, &mut dx, dkernel.as_deref_mut());
    }
    KpConvGrads { dx, dw, dkernel }
}

/// For query `i`: `dx[n(i,j)] += sum_k h_ijk G[k]` and, per query, `dk~_ik += (G[k] . x_n) dh/dk`.
fn scatter_neighbors(
    geo: &KpGeometry,
    x: &[f64],
    c_in: usize,
    i: usize,
    g: &[f64],
    dx: &mut [f64],
    mut dkernel: Option<&mut [[f64; 3]]>,
) {
    for j in 0..geo.width {
        let Some((s, d)) = geo.neighbor(i, j) else {
            continue;
        };
        for k in 0..geo.k {
            let diff = sub(d, geo.kernel_point(i, k));
            let r = norm(diff);
            let h = 1.0 - r / geo.sigma;
            if h <= 0.0 {
                continue;
            }
            let gk = &g[k * c_in..(k + 1) * c_in];
            for (acc, gv) in dx[s * c_in..(s + 1) * c_in].iter_mut().zip(gk) {
                *acc += h * gv;
            }
            if let Some(dk) = dkernel.as_deref_mut() {
                if r > 0.0 {
                    let xs = &x[s * c_in..(s + 1) * c_in];
                    let dh: f64 = gk.iter().zip(xs).map(|(a, b)| a * b).sum();
                    let scale = dh / (r * geo.sigma);
                    let slot = &mut dk[i * geo.k + k];
                    for c in 0..3 {
                        slot[c] += scale * diff[c];
                    }
                }
            }
        }
    }
}

/// Deformed kernel points `k~_ik = kernel_points[k] + sigma (offset_features[i, 3k+c] +
/// offset_bias[3k+c])`, `[Nq, K]`, from the offset KPConv's output `[Nq, 3K]`.
pub fn deform_kernel_fwd(
    offset_features: &[f64],
    offset_bias: &[f64],
    kernel_points: &[[f64; 3]],
    sigma: f64,
) -> Vec<[f64; 3]> {
    let k = kernel_points.len();
    assert_eq!(
        offset_bias.len(),
        3 * k,
        "deform: offset_bias must have 3K = {} entries",
        3 * k
    );
    assert_eq!(
        offset_features.len() % (3 * k).max(1),
        0,
        "deform: offsets must be [Nq, 3K]"
    );
    let mut out = Vec::with_capacity(offset_features.len() / 3);
    for row in offset_features.chunks_exact(3 * k) {
        for (kk, kp) in kernel_points.iter().enumerate() {
            let mut p = *kp;
            for c in 0..3 {
                p[c] += sigma * (row[3 * kk + c] + offset_bias[3 * kk + c]);
            }
            out.push(p);
        }
    }
    out
}

/// Gradients of [`deform_kernel_fwd`].
#[derive(Clone, Debug, PartialEq)]
pub struct DeformGrads {
    /// `dL/d offset_features`, `[Nq, 3K]`.
    pub d_offset_features: Vec<f64>,
    /// `dL/d offset_bias`, `[3K]`.
    pub d_offset_bias: Vec<f64>,
}

/// Backward of [`deform_kernel_fwd`] from `dL/dk~` (`[Nq, K]`).
pub fn deform_kernel_bwd(d_kernel: &[[f64; 3]], k: usize, sigma: f64) -> DeformGrads {
    let mut d_offset_features = Vec::with_capacity(d_kernel.len() * 3);
    let mut d_offset_bias = vec![0.0; 3 * k];
    for (idx, g) in d_kernel.iter().enumerate() {
        for c in 0..3 {
            d_offset_features.push(sigma * g[c]);
            d_offset_bias[3 * (idx % k) + c] += sigma * g[c];
        }
    }
    DeformGrads {
        d_offset_features,
        d_offset_bias,
    }
}

/// Nearest squared distance from each (per-query) kernel point to the neighbour row.
#[derive(Clone, Debug, PartialEq)]
pub struct MinD2 {
    /// `min_j |d_ij - k~_ik|^2`, `[Nq, K]`.
    pub d2: Vec<f64>,
    /// The neighbour SLOT `j` attaining it (the first one on ties), `[Nq, K]`.
    pub argmin: Vec<u32>,
}

/// `min_d2[i, k] = min_j |d_ij - k~_ik|^2` over the full row, shadows included (at
/// [`SHADOW_COORD`] they never win unless the row is all shadow), as KPConv stores it for the
/// fitting regulariser before any re-filtering.
///
/// # Panics
/// If the neighbour matrix has width 0.
pub fn min_d2(geo: &KpGeometry) -> MinD2 {
    assert!(geo.width > 0, "min_d2: empty neighbour rows");
    let (nq, k) = (geo.num_queries(), geo.k);
    let mut d2 = vec![f64::INFINITY; nq * k];
    let mut argmin = vec![0u32; nq * k];
    for i in 0..nq {
        for j in 0..geo.width {
            let d = geo.relative_with_shadow(i, j);
            for kk in 0..k {
                let diff = sub(d, geo.kernel_point(i, kk));
                let v = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2];
                if v < d2[i * k + kk] {
                    d2[i * k + kk] = v;
                    argmin[i * k + kk] = j as u32;
                }
            }
        }
    }
    MinD2 { d2, argmin }
}
