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
