//! Pointwise activations and dropout, forward and backward (f64 reference).
//!
//! - LeakyReLU with slope 0.1 (every KPFCNN block); its derivative is 1 for `x > 0`, else the
//!   slope (PyTorch's choice at 0).
//! - ReLU (the attention head's feed-forward); derivative 1 for `x > 0`, else 0.
//! - Dropout takes an explicit per-element scale mask whose entries are `0` (dropped) or
//!   `1 / (1 - p)` (kept, rescaled as `nn.Dropout` does), so that a CPU reference and a GPU
//!   kernel can be run on the same draw. Inference passes no mask (identity).

use crate::rng::Rng;

/// LeakyReLU slope used throughout KPFCNN.
pub const LEAKY_SLOPE: f64 = 0.1;

/// Dropout probability of the attention head in training.
pub const DROPOUT_P: f64 = 0.1;

/// `max(x, slope x)` per element (for `0 <= slope <= 1`).
pub fn leaky_relu_fwd(x: &[f64], slope: f64) -> Vec<f64> {
    x.iter()
        .map(|&v| if v > 0.0 { v } else { slope * v })
        .collect()
}

/// LeakyReLU backward from the forward input `x`.
pub fn leaky_relu_bwd(x: &[f64], dy: &[f64], slope: f64) -> Vec<f64> {
    assert_eq!(x.len(), dy.len(), "leaky_relu_bwd: length mismatch");
    x.iter()
        .zip(dy)
        .map(|(&v, &g)| if v > 0.0 { g } else { slope * g })
        .collect()
}

/// `max(x, 0)` per element.
pub fn relu_fwd(x: &[f64]) -> Vec<f64> {
    x.iter().map(|&v| v.max(0.0)).collect()
}

/// ReLU backward from the forward input `x`.
pub fn relu_bwd(x: &[f64], dy: &[f64]) -> Vec<f64> {
    assert_eq!(x.len(), dy.len(), "relu_bwd: length mismatch");
    x.iter()
        .zip(dy)
        .map(|(&v, &g)| if v > 0.0 { g } else { 0.0 })
        .collect()
}

/// A dropout scale mask of `n` entries: `0` with probability `p`, else `1 / (1 - p)`.
///
/// # Panics
/// If `p` is not in `[0, 1]`.
pub fn dropout_mask(rng: &mut Rng, n: usize, p: f64) -> Vec<f64> {
    assert!(
        (0.0..=1.0).contains(&p),
        "dropout probability {p} not in [0, 1]"
    );
    // p == 1 drops everything (PyTorch returns zeros rather than dividing by 0).
    let keep = if p < 1.0 { 1.0 / (1.0 - p) } else { 0.0 };
    (0..n)
        .map(|_| if rng.f64() < p { 0.0 } else { keep })
        .collect()
}

/// Dropout forward with an explicit mask (`None` = inference, identity).
pub fn dropout_fwd(x: &[f64], mask: Option<&[f64]>) -> Vec<f64> {
    apply_mask(x, mask)
}

/// Dropout backward: the same masking applied to the incoming gradient.
pub fn dropout_bwd(dy: &[f64], mask: Option<&[f64]>) -> Vec<f64> {
    apply_mask(dy, mask)
}

fn apply_mask(v: &[f64], mask: Option<&[f64]>) -> Vec<f64> {
    match mask {
        None => v.to_vec(),
        Some(m) => {
            assert_eq!(
                m.len(),
                v.len(),
                "dropout: mask has {} entries, tensor {}",
                m.len(),
                v.len()
            );
            v.iter().zip(m).map(|(a, s)| a * s).collect()
        }
    }
}
