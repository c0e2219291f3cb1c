//! Data in and out: point clouds, PLY files, the ScanNetPR layout and synthetic indoor scenes.

pub mod cloud;

pub use cloud::Cloud;
