//! The table of WGSL sources. Every file in `shaders/` is listed here (as a shader, exactly
//! once, or as the prelude in front of the shaders that share it), so that the naga validation
//! test and the pipeline cache see the same set.

/// One WGSL source file of `shaders/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Shader {
    /// Self-tests for `aegis doctor`: known values, loop counts, optional features.
    Doctor,
    /// Doctor self-test of subgroup builtins.
    DoctorSubgroup,
    /// Doctor self-test of float atomics.
    DoctorAtomic,
    /// Doctor self-test of half precision.
    DoctorF16,
    /// Element-wise utilities (fill, affine, axpy) used by every family.
    Elementwise,
    /// Indirect dispatch arguments from a count on the device.
    Dispatch,
    /// Prefix sums and the stable radix sort.
    Scan,
    /// Grid subsampling and per-cloud grids.
    Voxel,
    /// Radius neighbour search.
    Neighbors,
    /// Radius neighbour search for CPU adapters: candidates shared by subgroup broadcast.
    NeighborsSubgroup,
    /// Portable matrix products (workgroup-tiled, register-tiled) and column sums.
    Matmul,
    /// Matrix product for CPU adapters: 32x4 tiles shared by subgroup broadcast.
    MatmulSubgroup,
    /// Batch norm and layer norm, forward and backward.
    Norm,
    /// Activations, dropout, residual adds and row-wise L2 normalisation.
    Activation,
    /// Max-pooling over pool neighbours, nearest upsampling and concatenation copies.
    Pool,
    /// Softmax cross-entropy with ignored labels and per-row predictions.
    Loss,
    /// Optimiser steps (SGD with momentum, Adam) on flat parameter buffers.
    Optim,
    /// KPConv gathers (weighted features, backward rows, dx gather), deformation and regularisers.
    Kpconv,
    /// Multi-head attention: head slices, block row softmax, the backward's element-wise step.
    Attention,
    /// Fused narrow-head attention for CPU adapters with subgroups.
    AttentionFused,
    /// NetVLAD: assignment softmax, residual and L2 normalisations, the split-k FC2 product.
    NetVlad,
    /// NetVLAD's per-cloud steps over stacked clouds: aggregation, the token backward products.
    NetVladSegments,
    /// Lazy quadruplet loss of one tuple and its gradient.
    Quadruplet,
}

/// One row of the shader table: the variant, its file (optionally `after` a shared prelude
/// file whose text comes first: WGSL has no includes), its source and what it needs.
macro_rules! shader_table {
    ($($v:ident => $file:literal $(after $prelude:literal)?, $needs:expr;)*) => {
        impl Shader {
            /// Every shader, for validation.
            pub const ALL: &'static [Shader] = &[$(Shader::$v),*];

            /// The file name under `shaders/`.
            pub fn file(self) -> &'static str {
                match self { $(Shader::$v => $file),* }
            }

            /// The WGSL source: the prelude's text, if any, then the file's.
            pub fn source(self) -> &'static str {
                match self { $(Shader::$v => concat!(
                    $(include_str!(concat!("../../shaders/", $prelude)),)?
                    include_str!(concat!("../../shaders/", $file))
                )),* }
            }

            /// The shared file under `shaders/` whose text [`Shader::source`] puts before
            /// [`Shader::file`]'s, if any.
            pub fn prelude(self) -> Option<&'static str> {
                match self { $(Shader::$v => None $(.or(Some($prelude)))?),* }
            }

            /// Optional device features the source needs to compile at all. Kernels that use
            /// such a feature live in their own file so the fallback file always builds.
            pub fn needs(self) -> Needs {
                match self { $(Shader::$v => $needs),* }
            }
        }
    };
}

const PLAIN: Needs = Needs {
    subgroups: false,
    f32_atomics: false,
    f16: false,
};

shader_table! {
    Doctor => "doctor.wgsl", PLAIN;
    DoctorSubgroup => "doctor_subgroup.wgsl", Needs { subgroups: true, ..PLAIN };
    DoctorAtomic => "doctor_atomic.wgsl", Needs { f32_atomics: true, ..PLAIN };
    DoctorF16 => "doctor_f16.wgsl", Needs { f16: true, ..PLAIN };
    Elementwise => "elementwise.wgsl", PLAIN;
    Dispatch => "dispatch.wgsl", PLAIN;
    Matmul => "matmul.wgsl" after "matmul_common.wgsl", PLAIN;
    MatmulSubgroup => "matmul_subgroup.wgsl" after "matmul_common.wgsl", Needs { subgroups: true, ..PLAIN };
    Norm => "norm.wgsl", PLAIN;
    Activation => "activation.wgsl", PLAIN;
    Pool => "pool.wgsl", PLAIN;
    Loss => "loss.wgsl", PLAIN;
    Optim => "optim.wgsl", PLAIN;
    Scan => "scan.wgsl", PLAIN;
    Voxel => "voxel.wgsl", PLAIN;
    Neighbors => "neighbors.wgsl" after "neighbors_common.wgsl", PLAIN;
    NeighborsSubgroup => "neighbors_subgroup.wgsl" after "neighbors_common.wgsl", Needs { subgroups: true, ..PLAIN };
    Kpconv => "kpconv.wgsl", PLAIN;
    Attention => "attention.wgsl", PLAIN;
    AttentionFused => "attention_fused.wgsl", Needs { subgroups: true, ..PLAIN };
    NetVlad => "netvlad.wgsl", PLAIN;
    NetVladSegments => "netvlad_segments.wgsl", PLAIN;
    Quadruplet => "quadruplet.wgsl", PLAIN;
}

/// Optional features a shader file needs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Needs {
    /// Uses subgroup builtins.
    pub subgroups: bool,
    /// Uses `atomic<f32>`.
    pub f32_atomics: bool,
    /// Uses `f16`.
    pub f16: bool,
}
