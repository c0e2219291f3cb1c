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
pub mod gpu;
pub mod model;
pub mod ops;
pub mod pyramid;
pub mod rng;
pub mod train;

pub use error::{Error, Result};
pub use gpu::{Gpu, GpuOptions, Tensor};
