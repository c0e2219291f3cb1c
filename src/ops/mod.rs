//! Host launchers, one module per kernel family (same names as `shaders/` and `src/cpu/`).
//! Each launcher records into a [`Recorder`](crate::gpu::Recorder) so a whole pass is one
//! submission.

pub mod activation;
pub mod attention;
pub mod elementwise;
pub mod kpconv;
pub mod loss;
pub mod matmul;
pub mod neighbors;
pub mod netvlad;
pub mod norm;
pub mod optim;
pub mod pool;
pub mod pyramid;
pub mod quadruplet;
pub mod scan;
pub mod voxel;

/// Reference (f64) values rounded to the device's f32.
pub(crate) fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Device (f32) values widened for the f64 reference.
pub(crate) fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}
