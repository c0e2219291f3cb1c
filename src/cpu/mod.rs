//! Plain-Rust references for every GPU kernel, one file per kernel family (same names as
//! `shaders/` and `src/ops/`). They define what the kernels must compute; tests compare the two.

pub mod neighbors;
