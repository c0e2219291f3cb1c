//! Losses and regularisers, forward and backward (f64 reference).
//!
//! - Softmax cross-entropy over `[N, C]` logits with integer labels; a NEGATIVE label means
//!   "ignored" (the model maps the 20 NYU40 classes to `0..20` and everything else to `-1`,
//!   PyTorch's `ignore_index = -1`). The loss is the mean over the non-ignored points; with
//!   none it is 0 with a zero gradient (PyTorch would return NaN, which would poison training).
//! - Lazy quadruplet loss (SPEC.md 5) on plain Euclidean distances, margins 0.5 and 0.2:
//!   `L = max_i [min_j |a - p_j| + 0.5 - |a - n_i|]_+ + max_i [min_j |a - p_j| + 0.2 - |n* - n_i|]_+`.
//!   Subgradients: the first index attaining a min or max; a hinge passes gradient only where
//!   its argument is > 0; a distance of exactly 0 has gradient 0. The non-lazy quadruplet loss
//!   of PointNetVLAD (its `lazy=False`) replaces each `max_i` by the mean over the negatives.
//! - KPConv deformation regularisers (KEYS.md 5.5) of one deformable layer with extent sigma:
//!   fitting `L_fit = mean_{i,k} min_d2[i,k] / sigma^2` and repulsion
//!   `L_rep = sum_k (1/K) mean_i sum_{j != k} min(|u_ik - u_ij| - rho, 0)^2`, `u = k~ / sigma`,
//!   `rho = 1.2`, with the partner points `u_ij` DETACHED: the gradient reaches only point k.
//!   The training loss adds `2 L_fit + L_rep` per deformable layer.

// Index loops mirror the formulas the kernels implement.
#![allow(clippy::needless_range_loop)]

use super::kpconv::{KpGeometry, MinD2};

/// Margin between the anchor-positive and anchor-negative distances.
pub const QUAD_MARGIN_1: f64 = 0.5;
/// Margin between the anchor-positive and other-negative-to-negative distances.
pub const QUAD_MARGIN_2: f64 = 0.2;
/// Positives per tuple.
pub const TUPLE_POSITIVES: usize = 2;
/// Negatives per tuple (besides the other negative n*).
pub const TUPLE_NEGATIVES: usize = 6;
/// ScannetSLAM's `repulse_extent` rho.
pub const REPULSE_EXTENT: f64 = 1.2;
/// Weight of the fitting term in `L_reg = 2 L_fit + L_rep` (times `deform_fitting_power` 1).
pub const FIT_WEIGHT: f64 = 2.0;

/// Mean softmax cross-entropy and its gradient with respect to the logits (`[N, C]`).
///
/// # Panics
/// If a label is `>= c` or the shapes disagree.
pub fn cross_entropy(logits: &[f64], labels: &[i32], c: usize) -> (f64, Vec<f64>) {
    weighted_cross_entropy(logits, labels, c, None)
}

/// Softmax cross-entropy weighted per class as PyTorch's `CrossEntropyLoss(weight=w)`:
/// `sum_i w[y_i] l_i / sum_i w[y_i]` over the labelled rows (`None`: every weight 1, the plain
/// mean), and its gradient with respect to the logits (`[N, C]`). No labelled row, or a zero
/// weight sum, gives 0 and a zero gradient.
///
/// # Panics
/// If a label is `>= c` or the shapes disagree.
pub fn weighted_cross_entropy(
    logits: &[f64],
    labels: &[i32],
    c: usize,
    weights: Option<&[f64]>,
) -> (f64, Vec<f64>) {
    assert_eq!(
        logits.len(),
        labels.len() * c,
        "cross_entropy: logits must be [N, {c}]"
    );
    if let Some(w) = weights {
        assert_eq!(w.len(), c, "cross_entropy: {c} class weights expected");
    }
    let weight = |label: usize| weights.map_or(1.0, |w| w[label]);
    for &l in labels.iter().filter(|&&l| l >= 0) {
        assert!(
            (l as usize) < c,
            "cross_entropy: label {l} out of range 0..{c}"
        );
    }
    let total: f64 = labels
        .iter()
        .filter(|&&l| l >= 0)
        .map(|&l| weight(l as usize))
        .sum();
    let mut grad = vec![0.0; logits.len()];
    if total <= 0.0 {
        return (0.0, grad);
    }
    let mut loss = 0.0;
    for (i, &label) in labels.iter().enumerate() {
        if label < 0 {
            continue;
        }
        let label = label as usize;
        let scale = weight(label) / total;
        let row = &logits[i * c..(i + 1) * c];
        let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = row.iter().map(|v| (v - max).exp()).sum();
        loss += (max + sum.ln() - row[label]) * scale;
        let g = &mut grad[i * c..(i + 1) * c];
        for ch in 0..c {
            g[ch] = (row[ch] - max).exp() / sum * scale;
        }
        g[label] -= scale;
    }
    (loss, grad)
}

fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// Adds `s * d|a - b| / da` to `ga` and its negative to `gb` (0 when `a == b`).
fn add_dist_grad(desc: &[f64], dim: usize, a: usize, b: usize, s: f64, grad: &mut [f64]) {
    let (ra, rb) = (&desc[a * dim..(a + 1) * dim], &desc[b * dim..(b + 1) * dim]);
    let d = dist(ra, rb);
    if d == 0.0 {
        return;
    }
    for c in 0..dim {
        let g = s * (ra[c] - rb[c]) / d;
        grad[a * dim + c] += g;
        grad[b * dim + c] -= g;
    }
}

/// Row layout of a tuple: anchor 0, positives `1..=P`, negatives, then the other negative.
struct Tuple {
    pos: std::ops::Range<usize>,
    neg: std::ops::Range<usize>,
    other: usize,
}

impl Tuple {
    fn new(rows: usize, n_pos: usize, n_neg: usize) -> Self {
        assert_eq!(
            rows,
            2 + n_pos + n_neg,
            "quadruplet: expected 1 + {n_pos} + {n_neg} + 1 rows"
        );
        assert!(
            n_pos > 0 && n_neg > 0,
            "quadruplet: needs positives and negatives"
        );
        Tuple {
            pos: 1..1 + n_pos,
            neg: 1 + n_pos..1 + n_pos + n_neg,
            other: 1 + n_pos + n_neg,
        }
    }
}

/// The pieces of the lazy quadruplet loss: value, best positive, and the two hinge winners.
struct QuadTerms {
    loss: f64,
    best_pos: usize,
    /// `(negative index, hinge value)` of each term.
    terms: [(usize, f64); 2],
}

fn quadruplet_terms(desc: &[f64], dim: usize, t: &Tuple) -> QuadTerms {
    let row = |r: usize| &desc[r * dim..(r + 1) * dim];
    let mut best_pos = t.pos.start;
    for p in t.pos.clone() {
        if dist(row(0), row(p)) < dist(row(0), row(best_pos)) {
            best_pos = p;
        }
    }
    let dp = dist(row(0), row(best_pos));
    let mut terms = [(t.neg.start, f64::NEG_INFINITY); 2];
    for (slot, (margin, from)) in [(QUAD_MARGIN_1, 0), (QUAD_MARGIN_2, t.other)]
        .into_iter()
        .enumerate()
    {
        for ng in t.neg.clone() {
            let hinge = (dp + margin - dist(row(from), row(ng))).max(0.0);
            if hinge > terms[slot].1 {
                terms[slot] = (ng, hinge);
            }
        }
    }
    QuadTerms {
        loss: terms[0].1 + terms[1].1,
        best_pos,
        terms,
    }
}

/// How a quadruplet term reduces over the tuple's negatives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Quadruplet {
    /// SPEC.md 5: the hardest negative of each term (the lazy quadruplet loss).
    #[default]
    Lazy,
    /// PointNetVLAD's non-lazy loss: the mean of each term's hinges over the negatives. Unlike the
    /// lazy loss it does not reward pulling every descriptor together while the descriptors
    /// cannot tell positives from negatives (the nearest of six negatives is nearer than the
    /// nearer of two positives by chance alone; the mean of six is not).
    Mean,
}

impl Quadruplet {
    /// The name `--loss` takes.
    pub fn name(self) -> &'static str {
        match self {
            Quadruplet::Lazy => "lazy",
            Quadruplet::Mean => "mean",
        }
    }
}

impl std::str::FromStr for Quadruplet {
    type Err = crate::Error;
    fn from_str(s: &str) -> crate::Result<Self> {
        match s {
            "lazy" => Ok(Quadruplet::Lazy),
            "mean" => Ok(Quadruplet::Mean),
            other => Err(crate::Error::Invalid(format!(
                "unknown quadruplet loss {other:?}: use \"lazy\" or \"mean\""
            ))),
        }
    }
}

/// Quadruplet loss of one tuple of descriptors (`[2 + n_pos + n_neg, dim]`).
pub fn quadruplet_fwd(
    desc: &[f64],
    dim: usize,
    n_pos: usize,
    n_neg: usize,
    kind: Quadruplet,
) -> f64 {
    match kind {
        Quadruplet::Lazy => lazy_quadruplet_fwd(desc, dim, n_pos, n_neg),
        Quadruplet::Mean => mean_quadruplet(desc, dim, n_pos, n_neg, None),
    }
}

/// Gradient of [`quadruplet_fwd`] with respect to every descriptor.
pub fn quadruplet_bwd(
    desc: &[f64],
    dim: usize,
    n_pos: usize,
    n_neg: usize,
    kind: Quadruplet,
) -> Vec<f64> {
    match kind {
        Quadruplet::Lazy => lazy_quadruplet_bwd(desc, dim, n_pos, n_neg),
        Quadruplet::Mean => {
            let mut grad = vec![0.0; desc.len()];
            mean_quadruplet(desc, dim, n_pos, n_neg, Some(&mut grad));
            grad
        }
    }
}

/// The non-lazy loss, and its gradient added into `grad` when given.
fn mean_quadruplet(
    desc: &[f64],
    dim: usize,
    n_pos: usize,
    n_neg: usize,
    mut grad: Option<&mut [f64]>,
) -> f64 {
    let t = Tuple::new(desc.len() / dim, n_pos, n_neg);
    let row = |r: usize| &desc[r * dim..(r + 1) * dim];
    let best_pos = quadruplet_terms(desc, dim, &t).best_pos;
    let dp = dist(row(0), row(best_pos));
    let w = 1.0 / n_neg as f64;
    let mut loss = 0.0;
    for (margin, from) in [(QUAD_MARGIN_1, 0), (QUAD_MARGIN_2, t.other)] {
        for ng in t.neg.clone() {
            let hinge = dp + margin - dist(row(from), row(ng));
            if hinge > 0.0 {
                loss += w * hinge;
                if let Some(g) = grad.as_deref_mut() {
                    add_dist_grad(desc, dim, 0, best_pos, w, g);
                    add_dist_grad(desc, dim, from, ng, -w, g);
                }
            }
        }
    }
    loss
}

/// Lazy quadruplet loss of one tuple of descriptors (`[2 + n_pos + n_neg, dim]`).
pub fn lazy_quadruplet_fwd(desc: &[f64], dim: usize, n_pos: usize, n_neg: usize) -> f64 {
    let t = Tuple::new(desc.len() / dim, n_pos, n_neg);
    quadruplet_terms(desc, dim, &t).loss
}

/// Gradient of [`lazy_quadruplet_fwd`] with respect to every descriptor.
pub fn lazy_quadruplet_bwd(desc: &[f64], dim: usize, n_pos: usize, n_neg: usize) -> Vec<f64> {
    let t = Tuple::new(desc.len() / dim, n_pos, n_neg);
    let q = quadruplet_terms(desc, dim, &t);
    let mut grad = vec![0.0; desc.len()];
    for (slot, from) in [0, t.other].into_iter().enumerate() {
        let (ng, hinge) = q.terms[slot];
        if hinge > 0.0 {
            add_dist_grad(desc, dim, 0, q.best_pos, 1.0, &mut grad);
            add_dist_grad(desc, dim, from, ng, -1.0, &mut grad);
        }
    }
    grad
}

/// KPConv fitting loss of one layer: `mean(min_d2) / sigma^2`.
pub fn fitting_loss_fwd(min: &MinD2, sigma: f64) -> f64 {
    min.d2.iter().sum::<f64>() / (min.d2.len().max(1) as f64 * sigma * sigma)
}

/// Gradient of [`fitting_loss_fwd`] with respect to the deformed kernel points (`[Nq, K]`):
/// `2 (k~_ik - d_ij*) / (Nq K sigma^2)` with `j*` the nearest slot (shadow at 1e6 included).
pub fn fitting_loss_bwd(geo: &KpGeometry, min: &MinD2) -> Vec<[f64; 3]> {
    let k = geo.num_kernel_points();
    let nq = geo.num_queries();
    let s = 2.0 / ((nq * k).max(1) as f64 * geo.sigma() * geo.sigma());
    let mut grad = vec![[0.0; 3]; nq * k];
    for i in 0..nq {
        for kk in 0..k {
            let d = geo.relative_with_shadow(i, min.argmin[i * k + kk] as usize);
            let p = geo.kernel_point(i, kk);
            for c in 0..3 {
                grad[i * k + kk][c] = s * (p[c] - d[c]);
            }
        }
    }
    grad
}

/// KPConv repulsion loss of one layer from the deformed kernel points `[Nq, K]` (metres).
pub fn repulsion_loss_fwd(deformed: &[[f64; 3]], k: usize, sigma: f64, rho: f64) -> f64 {
    let nq = deformed.len() / k.max(1);
    let mut total = 0.0;
    for row in deformed.chunks_exact(k) {
        for a in 0..k {
            for b in 0..k {
                if a != b {
                    let r = dist(&row[a], &row[b]) / sigma;
                    total += (r - rho).min(0.0).powi(2);
                }
            }
        }
    }
    total / (k as f64 * nq.max(1) as f64)
}

/// Gradient of [`repulsion_loss_fwd`] as the reference computes it, with the partner points
/// detached: `(2 / (K Nq sigma)) sum_{j != k} min(r - rho, 0) (u_ik - u_ij) / r`. Because every
/// pair appears twice in the loss, this is exactly half the full derivative.
pub fn repulsion_loss_bwd(deformed: &[[f64; 3]], k: usize, sigma: f64, rho: f64) -> Vec<[f64; 3]> {
    let nq = deformed.len() / k.max(1);
    let s = 2.0 / (k as f64 * nq.max(1) as f64 * sigma);
    let mut grad = vec![[0.0; 3]; deformed.len()];
    for (row, grow) in deformed.chunks_exact(k).zip(grad.chunks_exact_mut(k)) {
        for a in 0..k {
            for b in 0..k {
                let r = dist(&row[a], &row[b]) / sigma;
                if a == b || r >= rho || r == 0.0 {
                    continue;
                }
                for c in 0..3 {
                    let du = (row[a][c] - row[b][c]) / sigma;
                    grow[a][c] += s * (r - rho) * du / r;
                }
            }
        }
    }
    grad
}
