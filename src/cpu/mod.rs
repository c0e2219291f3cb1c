//! Plain-Rust references for every GPU kernel, one file per kernel family (same names as
//! `shaders/` and `src/ops/`). They define what the kernels must compute; tests compare the two.

pub mod activation;
pub mod attention;
pub mod gradcheck;
pub mod kpconv;
pub mod linear;
pub mod loss;
pub mod neighbors;
pub mod netvlad;
pub mod norm;
pub mod optim;
pub mod pool;
pub mod pyramid;
pub mod voxel;
