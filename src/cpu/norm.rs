//! Batch norm (KPFCNN) and layer norm (attention head), forward and backward (f64 reference).
//!
//! Batch norm follows KPConv's `BatchNormBlock`: features `[N, C]` are normalised per channel
//! over ALL `N` stacked rows (every point of every cloud of the batch), eps `1e-5`.
//! - Training: batch mean and biased variance normalise; the running statistics move as
//!   `running = (1 - m) running + m batch` with `m = 0.02` and the UNBIASED batch variance
//!   (PyTorch's rule). With `N = 1` PyTorch refuses to train; here the unbiased variance of one
//!   row is taken as 0 (its biased value) so that a one-point level still runs.
//! - Inference: `y = (x - running_mean) / sqrt(running_var + eps) * weight + bias`.
//!
//! Layer norm normalises each row over its last dimension (biased variance, eps `1e-5`), then
//! applies `weight` and `bias` per channel, as `nn.LayerNorm`.

// Index loops mirror the formulas the kernels implement.
#![allow(clippy::needless_range_loop)]

/// Epsilon of every batch norm and layer norm in the model.
pub const NORM_EPS: f64 = 1e-5;

/// Momentum of the batch-norm running statistics (KPFCNN `batch_norm_momentum`).
pub const BN_MOMENTUM: f64 = 0.02;

/// Per-channel (batch norm) or per-row (layer norm) statistics saved by a training forward.
#[derive(Clone, Debug, PartialEq)]
pub struct NormStats {
    /// Mean.
    pub mean: Vec<f64>,
    /// Biased variance (the one that normalises).
    pub var: Vec<f64>,
    /// `1 / sqrt(var + eps)`.
    pub inv_std: Vec<f64>,
}

/// Batch norm in training mode: returns `y` (`[n, c]`) and the batch statistics.
pub fn batch_norm_train_fwd(
    x: &[f64],
    n: usize,
    c: usize,
    weight: &[f64],
    bias: &[f64],
) -> (Vec<f64>, NormStats) {
    assert_eq!(
        x.len(),
        n * c,
        "batch_norm: x has {} entries, expected {n}x{c}",
        x.len()
    );
    let mut mean = vec![0.0; c];
    for row in x.chunks_exact(c) {
        for ch in 0..c {
            mean[ch] += row[ch];
        }
    }
    let inv_n = 1.0 / n.max(1) as f64;
    mean.iter_mut().for_each(|m| *m *= inv_n);
    let mut var = vec![0.0; c];
    for row in x.chunks_exact(c) {
        for ch in 0..c {
            let d = row[ch] - mean[ch];
            var[ch] += d * d;
        }
    }
    var.iter_mut().for_each(|v| *v *= inv_n);
    let inv_std: Vec<f64> = var.iter().map(|v| 1.0 / (v + NORM_EPS).sqrt()).collect();
    let stats = NormStats { mean, var, inv_std };
    let y = affine_per_channel(x, c, &stats.mean, &stats.inv_std, weight, bias);
    (y, stats)
}

/// Batch norm in inference mode (running statistics).
pub fn batch_norm_eval_fwd(
    x: &[f64],
    c: usize,
    running_mean: &[f64],
    running_var: &[f64],
    weight: &[f64],
    bias: &[f64],
) -> Vec<f64> {
    let inv_std: Vec<f64> = running_var
        .iter()
        .map(|v| 1.0 / (v + NORM_EPS).sqrt())
        .collect();
    affine_per_channel(x, c, running_mean, &inv_std, weight, bias)
}

fn affine_per_channel(
    x: &[f64],
    c: usize,
    mean: &[f64],
    inv_std: &[f64],
    weight: &[f64],
    bias: &[f64],
) -> Vec<f64> {
    assert!(
        mean.len() == c && inv_std.len() == c && weight.len() == c && bias.len() == c,
        "norm: per-channel vectors must have {c} entries"
    );
    let mut y = vec![0.0; x.len()];
    for (yr, xr) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
        for ch in 0..c {
            yr[ch] = (xr[ch] - mean[ch]) * inv_std[ch] * weight[ch] + bias[ch];
        }
    }
    y
}

/// The running-statistics update of a training step: `running = (1 - m) running + m batch`,
/// with the unbiased variance `var * n / (n - 1)` (biased when `n == 1`).
pub fn batch_norm_running_update(
    running_mean: &mut [f64],
    running_var: &mut [f64],
    stats: &NormStats,
    n: usize,
    momentum: f64,
) {
    let unbias = if n > 1 {
        n as f64 / (n - 1) as f64
    } else {
        1.0
    };
    for ch in 0..running_mean.len() {
        running_mean[ch] = (1.0 - momentum) * running_mean[ch] + momentum * stats.mean[ch];
        running_var[ch] = (1.0 - momentum) * running_var[ch] + momentum * stats.var[ch] * unbias;
    }
}

/// Gradients of a normalisation layer.
#[derive(Clone, Debug, PartialEq)]
pub struct NormGrads {
    /// `dL/dx`.
    pub dx: Vec<f64>,
    /// `dL/dweight`.
    pub dweight: Vec<f64>,
    /// `dL/dbias`.
    pub dbias: Vec<f64>,
}

/// Batch norm backward in training mode (gradient through the batch statistics too):
/// `dx = inv_std / N (N g - sum g - xhat sum(g xhat))` with `g = dy * weight`.
pub fn batch_norm_train_bwd(
    x: &[f64],
    c: usize,
    stats: &NormStats,
    weight: &[f64],
    dy: &[f64],
) -> NormGrads {
    let n = x.len() / c;
    let mut dweight = vec![0.0; c];
    let mut dbias = vec![0.0; c];
    for (xr, gr) in x.chunks_exact(c).zip(dy.chunks_exact(c)) {
        for ch in 0..c {
            let xhat = (xr[ch] - stats.mean[ch]) * stats.inv_std[ch];
            dweight[ch] += gr[ch] * xhat;
            dbias[ch] += gr[ch];
        }
    }
    let inv_n = 1.0 / n.max(1) as f64;
    let mut dx = vec![0.0; x.len()];
    for ((dr, xr), gr) in dx
        .chunks_exact_mut(c)
        .zip(x.chunks_exact(c))
        .zip(dy.chunks_exact(c))
    {
        for ch in 0..c {
            let xhat = (xr[ch] - stats.mean[ch]) * stats.inv_std[ch];
            // sum(g) = weight * dbias and sum(g xhat) = weight * dweight.
            let g = gr[ch] - inv_n * (dbias[ch] + xhat * dweight[ch]);
            dr[ch] = weight[ch] * stats.inv_std[ch] * g;
        }
    }
    NormGrads { dx, dweight, dbias }
}

/// Layer norm over the last dimension `c` of `x` (`[n, c]`): returns `y` and per-row stats.
pub fn layer_norm_fwd(x: &[f64], c: usize, weight: &[f64], bias: &[f64]) -> (Vec<f64>, NormStats) {
    assert!(
        c > 0 && x.len().is_multiple_of(c),
        "layer_norm: {} entries is not a multiple of {c}",
        x.len()
    );
    assert!(
        weight.len() == c && bias.len() == c,
        "layer_norm: weight and bias need {c} entries"
    );
    let n = x.len() / c;
    let mut stats = NormStats {
        mean: vec![0.0; n],
        var: vec![0.0; n],
        inv_std: vec![0.0; n],
    };
    let mut y = vec![0.0; x.len()];
    for (r, (yr, xr)) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)).enumerate() {
        let mean = xr.iter().sum::<f64>() / c as f64;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / c as f64;
        let inv_std = 1.0 / (var + NORM_EPS).sqrt();
        for ch in 0..c {
            yr[ch] = (xr[ch] - mean) * inv_std * weight[ch] + bias[ch];
        }
        stats.mean[r] = mean;
        stats.var[r] = var;
        stats.inv_std[r] = inv_std;
    }
    (y, stats)
}

/// Layer norm backward: per row, `dx = inv_std (g - mean(g) - xhat mean(g xhat))`,
/// `g = dy * weight`.
pub fn layer_norm_bwd(
    x: &[f64],
    c: usize,
    stats: &NormStats,
    weight: &[f64],
    dy: &[f64],
) -> NormGrads {
    let mut dweight = vec![0.0; c];
    let mut dbias = vec![0.0; c];
    let mut dx = vec![0.0; x.len()];
    let rows = dx
        .chunks_exact_mut(c)
        .zip(x.chunks_exact(c))
        .zip(dy.chunks_exact(c));
    for (r, ((dr, xr), gr)) in rows.enumerate() {
        let (mean, inv_std) = (stats.mean[r], stats.inv_std[r]);
        let mut sum_g = 0.0;
        let mut sum_gx = 0.0;
        for ch in 0..c {
            let xhat = (xr[ch] - mean) * inv_std;
            let g = gr[ch] * weight[ch];
            sum_g += g;
            sum_gx += g * xhat;
            dweight[ch] += gr[ch] * xhat;
            dbias[ch] += gr[ch];
        }
        let (mg, mgx) = (sum_g / c as f64, sum_gx / c as f64);
        for ch in 0..c {
            let xhat = (xr[ch] - mean) * inv_std;
            dr[ch] = inv_std * (gr[ch] * weight[ch] - mg - xhat * mgx);
        }
    }
    NormGrads { dx, dweight, dbias }
}
