//! # aegis
//!
//! AEGIS-Net indoor place recognition as WGSL compute shaders driven from Rust through wgpu.
//! An RGB point cloud of an indoor keyframe goes in; a 256-d L2-normalised descriptor comes out.
//!
//! Layout: [`gpu`] is the only module that names wgpu types; [`ops`] launches kernels;
//! [`cpu`] holds the plain-Rust reference of every kernel; [`data`] reads and writes clouds.

pub mod cpu;
pub mod data;
pub mod demo;
pub mod doctor;
pub mod error;
pub mod eval;
mod fnv;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod pyramid;
pub mod rng;
pub mod train;

pub use error::{Error, Result};
pub use gpu::{Gpu, GpuOptions, Tensor};

/// A fresh, empty folder for a unit test, named after `tag` and the process (tests of one
/// binary run in parallel threads; each test gives its own tag).
#[cfg(test)]
pub(crate) fn scratch_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("aegis-unit-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
