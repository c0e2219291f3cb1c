//! The GPU runtime, and the only module that names wgpu types: adapter choice and device
//! creation ([`Gpu`]), the shader table, the pipeline cache, tensors with their single readback
//! helper, and recording of dispatches into one submission.

mod context;
mod pipeline;
mod record;
mod shaders;
mod tensor;
mod timing;

pub use context::{
    list_adapters, AdapterDesc, Caps, Gpu, GpuOptions, ADAPTER_ENV, KERNELS_ENV, NO_OPTIONAL_ENV,
    PROFILE_ENV,
};
pub use pipeline::{Access, Constants, Kernel, W2R};
pub use record::{split_grid, Chunk, Recorder};
pub use shaders::{Needs, Shader};
pub use tensor::{Bind, DType, Element, Tensor};
pub use timing::Timer;
