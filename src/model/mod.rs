//! The model's parameters as data: presets (what sizes the networks), the ordered PyTorch key
//! list of KP-FCNN and of the head, kernel-point dispositions, seeded initialisation, and
//! safetensors I/O with name and shape checks.
//!
//! ```no_run
//! use aegis::model::{init_model, model_keys, ModelConfig, Preset, Weights};
//! let cfg = ModelConfig::new(Preset::Tiny);
//! init_model(&cfg, 0).save("w.safetensors".as_ref())?;
//! let w = Weights::load_checked("w.safetensors".as_ref(), &model_keys(&cfg))?;
//! # Ok::<(), aegis::Error>(())
//! ```

pub mod head;
pub mod init;
pub mod kernel_points;
pub mod keys;
pub mod kpfcnn;
pub mod params;
pub mod preset;
pub mod weights;

pub use init::{init_model, init_weights};
pub use keys::{encoder_keys, head_keys, kpfcnn_keys, model_keys, trainable_params, KeySpec, Kind};
pub use params::{DeviceParam, DeviceParams};
pub use preset::{
    nyu40_to_class, BlockKind, DecoderUnary, EncoderBlock, ModelConfig, Preset, FIRST_KPCONV,
    NYU40_CLASSES, TAP_BLOCKS,
};
pub use weights::{Meta, Param, Weights};
