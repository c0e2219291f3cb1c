//! The quadruplet loss of one tuple on the GPU (lazy, SPEC.md 5, or PointNetVLAD's mean over the
//! negatives), value and gradient in one tiny kernel; the reference is
//! [`crate::cpu::loss::quadruplet_fwd`] / [`crate::cpu::loss::quadruplet_bwd`].
//!
//! A tuple's descriptors are the rows of one `[2 + P + N, dim]` tensor: anchor, `P` positives,
//! `N` negatives, then the other negative `n*` (SPEC.md 5: `P = 2`, `N = 6`, plain Euclidean
//! distances, margins 0.5 and 0.2).

use bytemuck::{Pod, Zeroable};

pub use crate::cpu::loss::{
    Quadruplet, QUAD_MARGIN_1, QUAD_MARGIN_2, TUPLE_NEGATIVES, TUPLE_POSITIVES,
};
use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    dim: u32,
    n_pos: u32,
    n_neg: u32,
    mean: u32,
    margin1: f32,
    margin2: f32,
    scale: f32,
    _pad1: u32,
}

const QUADRUPLET: Kernel = Kernel {
    shader: Shader::Quadruplet,
    entry: "quadruplet",
    bindings: &[
        Access::Uniform,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::Read,
    ],
    workgroup: 64,
};

/// Row counts of a tuple.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TupleShape {
    /// Positives (rows `1..=positives`).
    pub positives: usize,
    /// Negatives (the rows after the positives; the other negative is the last row).
    pub negatives: usize,
}

impl TupleShape {
    /// SPEC.md 5: 2 positives and 6 negatives.
    pub const PAPER: TupleShape = TupleShape {
        positives: TUPLE_POSITIVES,
        negatives: TUPLE_NEGATIVES,
    };

    /// Rows of the descriptor tensor: anchor, positives, negatives, other negative.
    pub fn rows(self) -> usize {
        2 + self.positives + self.negatives
    }
}

/// Record the loss of the tuple `desc` (`[rows, dim]`) into `loss` (1 element) and
/// `scale * dL/ddesc` into `grad` (shaped like `desc`).
#[allow(clippy::too_many_arguments)]
pub fn quadruplet(
    r: &mut Recorder<'_>,
    desc: &Tensor,
    shape: TupleShape,
    kind: Quadruplet,
    loss: &Tensor,
    grad: &Tensor,
    scale: f32,
) -> Result<()> {
    let dim = match desc.shape() {
        &[rows, dim] if rows == shape.rows() && dim > 0 && desc.dtype() == DType::F32 => dim,
        s => {
            return Err(Error::Invalid(format!(
                "quadruplet: descriptors are {s:?}, expected [{}, dim] f32",
                shape.rows()
            )))
        }
    };
    if shape.positives == 0 || shape.negatives == 0 {
        return Err(Error::Invalid(
            "quadruplet: a tuple needs positives and negatives".into(),
        ));
    }
    if loss.len() != 1 || grad.len() != desc.len() {
        return Err(Error::Invalid(format!(
            "quadruplet: loss is {:?} and grad {:?}, expected [1] and {:?}",
            loss.shape(),
            grad.shape(),
            desc.shape()
        )));
    }
    let params = Params {
        dim: dim as u32,
        n_pos: shape.positives as u32,
        n_neg: shape.negatives as u32,
        mean: u32::from(kind == Quadruplet::Mean),
        margin1: QUAD_MARGIN_1 as f32,
        margin2: QUAD_MARGIN_2 as f32,
        scale,
        _pad1: 0,
    };
    r.dispatch(
        &QUADRUPLET,
        &[],
        &params,
        &[loss.bind(), grad.bind(), desc.bind()],
        dim as u32,
    )
}
