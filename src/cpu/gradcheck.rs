//! Central finite differences for checking analytic backward passes against an f64 forward.
//!
//! The tests of every op build a scalar loss `L = sum(out * w)` with fixed random weights `w`,
//! perturb one input entry at a time by `+-eps`, and compare `(L(x+eps) - L(x-eps)) / (2 eps)`
//! with the analytic gradient under the project's tolerance `|a - b| <= max(R |a + b|, A)`
//! (burn's rule: relative for large values, absolute near zero).

use crate::rng::Rng;

/// Relative-plus-absolute tolerance: `a` and `b` agree when `|a - b| <= max(rel |a + b|, abs)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerance {
    /// Relative part, multiplied by `|a + b|`.
    pub rel: f64,
    /// Absolute floor, for values near zero.
    pub abs: f64,
}

impl Tolerance {
    /// Default for f64 central differences with `eps = 1e-6` on smooth, O(1)-scaled functions.
    pub const FD: Tolerance = Tolerance {
        rel: 1e-6,
        abs: 1e-7,
    };

    /// Whether `a` and `b` agree under this tolerance.
    pub fn close(&self, a: f64, b: f64) -> bool {
        (a - b).abs() <= (self.rel * (a + b).abs()).max(self.abs)
    }
}

/// How a finite-difference check is run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FdOptions {
    /// Step of the central difference.
    pub eps: f64,
    /// Agreement test between analytic and numeric values.
    pub tol: Tolerance,
    /// At most this many entries are checked, evenly spaced (large tensors cost 2 forwards each).
    pub max_entries: usize,
}

impl Default for FdOptions {
    fn default() -> Self {
        FdOptions {
            eps: 1e-6,
            tol: Tolerance::FD,
            max_entries: 400,
        }
    }
}

/// The indices checked for a tensor of `n` entries: all of them, or `max` evenly spaced ones
/// (always including the first and the last, where off-by-one errors live).
pub fn checked_indices(n: usize, max: usize) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    if max < 2 {
        return (0..max).collect();
    }
    (0..max).map(|t| t * (n - 1) / (max - 1)).collect()
}

/// Central-difference derivative of `f` with respect to `x[idx]`, restoring `x` afterwards.
pub fn central_diff(f: &mut dyn FnMut(&[f64]) -> f64, x: &mut [f64], idx: usize, eps: f64) -> f64 {
    let orig = x[idx];
    x[idx] = orig + eps;
    let plus = f(x);
    x[idx] = orig - eps;
    let minus = f(x);
    x[idx] = orig;
    (plus - minus) / (2.0 * eps)
}

/// Compares `analytic` (the gradient of `f` at `x`) with central differences of `f`.
///
/// Returns `Err` with the first few mismatches (index, analytic, numeric) so that a failing
/// test says where it failed. `name` labels the tensor in the message.
pub fn fd_check(
    name: &str,
    x: &[f64],
    analytic: &[f64],
    mut f: impl FnMut(&[f64]) -> f64,
    opts: FdOptions,
) -> Result<(), String> {
    if x.len() != analytic.len() {
        return Err(format!(
            "{name}: gradient has {} entries, input has {}",
            analytic.len(),
            x.len()
        ));
    }
    let mut xs = x.to_vec();
    let mut bad = Vec::new();
    let indices = checked_indices(x.len(), opts.max_entries);
    for &i in &indices {
        let num = central_diff(&mut f, &mut xs, i, opts.eps);
        let ana = analytic[i];
        if !opts.tol.close(ana, num) || ana.is_nan() {
            bad.push(format!("[{i}] analytic {ana:.10e} numeric {num:.10e}"));
        }
    }
    if bad.is_empty() {
        Ok(())
    } else {
        let n_bad = bad.len();
        bad.truncate(8);
        Err(format!(
            "{name}: {n_bad} of {} checked entries disagree: {}",
            indices.len(),
            bad.join("; ")
        ))
    }
}

/// `n` values uniform in `(-scale, scale)`.
pub fn random_vec(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| rng.range(-scale, scale)).collect()
}

/// `sum(a * b)`, the scalar loss that turns an output tensor into a gradient check.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot: length mismatch");
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_and_indices() {
        let t = Tolerance {
            rel: 1e-3,
            abs: 1e-6,
        };
        assert!(t.close(1000.0, 1000.5));
        assert!(!t.close(1.0, 1.01));
        assert!(t.close(0.0, 5e-7));
        assert_eq!(checked_indices(5, 10), vec![0, 1, 2, 3, 4]);
        let idx = checked_indices(100, 4);
        assert_eq!(idx, vec![0, 33, 66, 99]);
    }

    #[test]
    fn fd_check_catches_a_wrong_gradient() {
        let x = [0.3, -1.2, 2.0];
        let f = |v: &[f64]| v.iter().map(|a| a * a * a).sum::<f64>();
        let good: Vec<f64> = x.iter().map(|a| 3.0 * a * a).collect();
        assert!(fd_check("cube", &x, &good, f, FdOptions::default()).is_ok());
        let wrong: Vec<f64> = x.iter().map(|a| 2.0 * a * a).collect();
        assert!(fd_check("cube", &x, &wrong, f, FdOptions::default()).is_err());
    }
}
