//! Data in and out: point clouds, PLY files, the ScanNetPR layout and synthetic indoor scenes.

pub mod atomic;
pub mod augment;
pub mod cloud;
pub mod inputs;
pub mod npy;
pub mod ply;
pub mod scannetpr;
pub mod synth;

pub use cloud::Cloud;
pub use ply::{
    parse_ply, read_ply, read_ply_full, write_ply, PlyCloud, PlyField, PlyFormat, ReadOptions,
};
pub use scannetpr::{Frame, ScanNetPR, SceneSet, Split};
