//! One encoder block, forward and backward (SPEC.md 3, KEYS.md 3.3 and 5.4-5.5):
//!
//! - simple: `LReLU(BN(KPConv(x)))`;
//! - resnetb: `LReLU(unary2(LReLU(BN(KPConv(unary1(x))))) + shortcut(x))`, the shortcut a
//!   unary without ReLU when the widths differ, else the identity;
//! - strided: the KPConv queries the next level through the pool neighbours, and the shortcut
//!   max-pools `x` over them first (shadow = a zero row);
//! - deformable: a rigid offset KPConv (`3K` outputs) plus `offset_bias`, scaled by sigma,
//!   moves each query's kernel points; in training the fitting and repulsion regularisers are
//!   computed with it, and their gradient (which does not depend on the upstream gradient) is
//!   recorded right away into the kernel-point gradient the backward pass continues from.

use super::layers::{self, mat, norm_backward, norm_forward, unary_backward, unary_forward};
use super::layers::{Mode, Normed};
use super::levels::Levels;
use crate::cpu::loss::{FIT_WEIGHT, REPULSE_EXTENT};
use crate::gpu::{DType, Recorder, Tensor};
use crate::model::{BlockKind, DeviceParams, EncoderBlock};
use crate::ops::activation::LEAKY_SLOPE;
use crate::ops::activation::{activation_backward, add, add_inplace, leaky_relu_inplace};
use crate::ops::kpconv::{
    deform_kernel_points, deform_kernel_points_backward, fitting_loss, fitting_loss_backward,
    kpconv_backward, kpconv_forward, min_d2, repulsion_loss, KernelPoints, KpConvGrads,
    KpConvSaved, KpGeometry, RepulsionGrad, KERNEL_POINTS,
};
use crate::ops::neighbors::Inverted;
use crate::ops::pool::{max_pool, max_pool_backward};
use crate::{Error, Result};

/// Where one block's KPConv looks: queries, supports, neighbour matrix and sizes.
#[derive(Clone, Copy, Debug)]
pub struct BlockGeometry<'a> {
    /// Query points (this level, or the next for a strided block).
    pub queries: &'a Tensor,
    /// Support points (this level).
    pub supports: &'a Tensor,
    /// Conv neighbours, or pool neighbours for a strided block.
    pub neighbors: &'a Tensor,
    /// The pool matrix as the strided shortcut's max-pool reads it.
    pub pool_max: Option<&'a Tensor>,
    /// Queries.
    pub nq: usize,
    /// Supports.
    pub ns: usize,
    /// Row width of `neighbors`.
    pub stride: usize,
}

impl<'a> BlockGeometry<'a> {
    /// The geometry of `block` in `levels`.
    pub fn of(block: &EncoderBlock, levels: &'a Levels) -> Result<BlockGeometry<'a>> {
        let here = levels.level(block.level);
        if block.kind != BlockKind::ResnetStrided {
            return Ok(BlockGeometry {
                queries: &here.points,
                supports: &here.points,
                neighbors: &here.neighbors,
                pool_max: None,
                nq: here.n,
                ns: here.n,
                stride: here.stride,
            });
        }
        let next = levels.levels.get(block.level + 1).ok_or_else(|| {
            Error::Invalid(format!("block {} pools past the last level", block.index))
        })?;
        let missing = || Error::Invalid(format!("level {} has no pool matrix", block.level));
        Ok(BlockGeometry {
            queries: &next.points,
            supports: &here.points,
            neighbors: here.pools.as_ref().ok_or_else(missing)?,
            pool_max: Some(here.pool_max.as_ref().ok_or_else(missing)?),
            nq: next.n,
            ns: here.n,
            stride: here.pool_stride,
        })
    }

    fn kp(&self, sigma: f32, kernel: KernelPoints<'a>) -> KpGeometry<'a> {
        KpGeometry {
            queries: self.queries,
            supports: self.supports,
            neighbors: self.neighbors,
            nq: self.nq,
            ns: self.ns,
            stride: self.stride,
            sigma,
            kernel,
        }
    }
}

/// The deformable part of a KPConv's saved state.
#[derive(Clone, Debug)]
struct Deform {
    /// The offset KPConv's weighted features (training).
    offset_f: Option<Tensor>,
    /// Deformed kernel points `[nq * K * 3]`.
    deformed: Tensor,
    /// Regulariser gradient w.r.t. the deformed points, the start of `dL/dkp~` (training).
    dkernel: Option<Tensor>,
}

/// What one block's forward pass keeps for its backward pass.
#[derive(Clone, Debug)]
pub struct BlockTape {
    /// The block's input `[ns, in_dim]`.
    pub x: Tensor,
    /// The block's output `[nq, width]`.
    pub out: Tensor,
    /// Output rows.
    pub nq: usize,
    /// The fitting and repulsion losses of a deformable block in training (`[1]` each,
    /// unweighted: the training loss adds `2 fit + rep`).
    pub regularisers: Option<(Tensor, Tensor)>,
    unary1: Option<Normed>,
    conv_x: Tensor,
    conv_f: Option<Tensor>,
    deform: Option<Deform>,
    conv: Normed,
    unary2: Option<Normed>,
    argmax: Option<Tensor>,
    shortcut_x: Tensor,
    shortcut: Option<Normed>,
}

/// Key prefix of block `b`.
fn prefix(b: &EncoderBlock) -> String {
    format!("encoder_blocks.{}", b.index)
}

/// The conv BN's key prefix: `batch_norm` in a simple block, `batch_norm_conv` in a resnet.
fn conv_bn(b: &EncoderBlock) -> String {
    match b.kind {
        BlockKind::Simple => format!("{}.batch_norm", prefix(b)),
        _ => format!("{}.batch_norm_conv", prefix(b)),
    }
}

/// What [`conv_forward`] produces.
struct ConvOut {
    /// The pre-BN output `[nq, conv_out]`.
    y: Tensor,
    /// The weighted features (training).
    f: Option<Tensor>,
    /// The deformation state of a deformable KPConv.
    deform: Option<Deform>,
    /// Its regularisers (training).
    regularisers: Option<(Tensor, Tensor)>,
}

/// Record the KPConv of block `b` (rigid or deformable) on `x` (`[ns, conv_in]`).
fn conv_forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    geo: &BlockGeometry<'_>,
    x: &Tensor,
    mode: Mode,
    power: f32,
) -> Result<ConvOut> {
    let kp = format!("{}.KPConv", prefix(b));
    let train = mode == Mode::Train;
    let (cin, cout, nq) = (b.conv_in, b.conv_out, geo.nq);
    let gpu = r.gpu();
    let feats = |cin: usize| -> Result<Option<Tensor>> {
        train
            .then(|| gpu.empty(&[nq * KERNEL_POINTS * cin], DType::F32))
            .transpose()
    };
    let kernel_points = p.get(&format!("{kp}.kernel_points"))?;
    let mut deform = None;
    let mut regs = None;
    if b.deformable {
        let offset_w = p.get(&format!("{kp}.offset_conv.weights"))?;
        let offset_kp = p.get(&format!("{kp}.offset_conv.kernel_points"))?;
        let rigid = geo.kp(b.extent, KernelPoints::Shared(offset_kp));
        let offsets = layers::empty(r, nq, 3 * KERNEL_POINTS)?;
        let offset_f = feats(cin)?;
        let k3 = 3 * KERNEL_POINTS;
        kpconv_forward(r, &rigid, x, cin, offset_w, k3, &offsets, offset_f.as_ref())?;
        let bias = p.get(&format!("{kp}.offset_bias"))?;
        let deformed = gpu.empty(&[nq * k3], DType::F32)?;
        let offsets = offsets.reshape(&[nq * k3])?;
        deform_kernel_points(r, &offsets, bias, kernel_points, nq, b.extent, &deformed)?;
        let mut dkernel = None;
        if train {
            let (tape, losses) = regularisers(r, geo, b.extent, &deformed, power)?;
            dkernel = Some(tape);
            regs = Some(losses);
        }
        deform = Some(Deform {
            offset_f,
            deformed,
            dkernel,
        });
    }
    let kernel = match &deform {
        Some(d) => KernelPoints::PerQuery(&d.deformed),
        None => KernelPoints::Shared(kernel_points),
    };
    let geo_kp = geo.kp(b.extent, kernel);
    let w = p.get(&format!("{kp}.weights"))?;
    let y = layers::empty(r, nq, cout)?;
    let f = feats(cin)?;
    kpconv_forward(r, &geo_kp, x, cin, w, cout, &y, f.as_ref())?;
    Ok(ConvOut {
        y,
        f,
        deform,
        regularisers: regs,
    })
}

/// Record the deformation regularisers of one layer and their gradient w.r.t. the deformed
/// kernel points (`power * (2 dL_fit + dL_rep)`, KEYS.md 5.5, `power` the deform fitting
/// power), returned as a fresh `[nq * K * 3]` tensor; the losses themselves are unweighted.
fn regularisers(
    r: &mut Recorder<'_>,
    geo: &BlockGeometry<'_>,
    sigma: f32,
    deformed: &Tensor,
    power: f32,
) -> Result<(Tensor, (Tensor, Tensor))> {
    let gpu = r.gpu();
    let nq = geo.nq;
    let geo_kp = geo.kp(sigma, KernelPoints::PerQuery(deformed));
    let dkernel = gpu.zeros(&[nq * KERNEL_POINTS * 3], DType::F32)?;
    let fit = gpu.empty(&[1], DType::F32)?;
    let rep = gpu.empty(&[1], DType::F32)?;
    let min = min_d2(r, &geo_kp)?;
    fitting_loss(r, &min, nq, sigma, &fit)?;
    fitting_loss_backward(r, &geo_kp, &min, FIT_WEIGHT as f32 * power, &dkernel, true)?;
    let grad = RepulsionGrad {
        dkernel: &dkernel,
        upstream: power,
        accumulate: true,
    };
    repulsion_loss(
        r,
        deformed,
        nq,
        sigma,
        REPULSE_EXTENT as f32,
        &rep,
        Some(grad),
    )?;
    Ok((dkernel, (fit, rep)))
}

/// Record block `b`'s forward pass on `x` (`[ns, in_dim]`); in training a deformable block's
/// regulariser gradient is weighed by `power` (the deform fitting power).
pub fn forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    levels: &Levels,
    x: &Tensor,
    mode: Mode,
    power: f32,
) -> Result<BlockTape> {
    let geo = BlockGeometry::of(b, levels)?;
    if x.shape() != [geo.ns, b.in_dim] {
        return Err(Error::Invalid(format!(
            "block {}: input is {:?}, expected [{}, {}]",
            b.index,
            x.shape(),
            geo.ns,
            b.in_dim
        )));
    }
    let pre = prefix(b);
    let unary1 = if b.has_unary1 {
        Some(unary_forward(
            r,
            p,
            &format!("{pre}.unary1"),
            x,
            b.conv_in,
            mode,
            true,
        )?)
    } else {
        None
    };
    let conv_x = unary1.as_ref().map_or_else(|| x.clone(), |u| u.y.clone());
    let conv_out = conv_forward(r, p, b, &geo, &conv_x, mode, power)?;
    let conv = norm_forward(r, p, &conv_bn(b), conv_out.y, mode, true)?;
    let mut tape = BlockTape {
        x: x.clone(),
        out: conv.y.clone(),
        nq: geo.nq,
        regularisers: conv_out.regularisers,
        unary1,
        conv_x,
        conv_f: conv_out.f,
        deform: conv_out.deform,
        conv,
        unary2: None,
        argmax: None,
        shortcut_x: x.clone(),
        shortcut: None,
    };
    if b.kind != BlockKind::Simple {
        residual_forward(r, p, b, &geo, mode, &mut tape)?;
    }
    Ok(tape)
}

/// The resnet part of block `b` after its conv stage: `unary2`, the shortcut (max-pooled for a
/// strided block), the sum and its LeakyReLU, into `tape`.
fn residual_forward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    geo: &BlockGeometry<'_>,
    mode: Mode,
    tape: &mut BlockTape,
) -> Result<()> {
    let pre = prefix(b);
    let x = tape.x.clone();
    let main = unary_forward(
        r,
        p,
        &format!("{pre}.unary2"),
        &tape.conv.y,
        b.out_dim,
        mode,
        false,
    )?;
    if let Some(pools) = geo.pool_max {
        let pooled = layers::empty(r, geo.nq, b.in_dim)?;
        tape.argmax = Some(max_pool(r, &x, pools, geo.stride, &pooled)?);
        tape.shortcut_x = pooled;
    }
    let shortcut = if b.has_shortcut {
        let s = unary_forward(
            r,
            p,
            &format!("{pre}.unary_shortcut"),
            &tape.shortcut_x,
            b.out_dim,
            mode,
            false,
        )?;
        let y = s.y.clone();
        tape.shortcut = Some(s);
        y
    } else {
        tape.shortcut_x.clone()
    };
    let out = layers::empty(r, geo.nq, b.out_dim)?;
    add(r, &main.y, &shortcut, &out)?;
    leaky_relu_inplace(r, &out, LEAKY_SLOPE)?;
    tape.unary2 = Some(main);
    tape.out = out;
    Ok(())
}

/// Inverted neighbour lists of one block's KPConv matrix, for its `dx`.
#[derive(Clone, Copy, Debug)]
pub struct BlockInverse<'a> {
    /// `invert(neighbors, nq, stride, ns)` of the block's KPConv matrix.
    pub conv: &'a Inverted,
}

/// Record block `b`'s backward pass from `dout` (the output's gradient): adds to the
/// parameter gradients and, when `dx` is given, to the input's gradient (`[ns, in_dim]`).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    levels: &Levels,
    tape: &BlockTape,
    inverse: BlockInverse<'_>,
    dout: &Tensor,
    dx: Option<&Tensor>,
) -> Result<()> {
    let geo = BlockGeometry::of(b, levels)?;
    let pre = prefix(b);
    let dconv_out = match b.kind {
        BlockKind::Simple => dout.clone(),
        _ => residual_backward(r, p, b, &geo, tape, dout, dx)?,
    };
    let dk = norm_backward(r, p, &conv_bn(b), &tape.conv, true, &dconv_out)?;
    // The KPConv input's gradient is only needed when something upstream wants it.
    let need_dconv_x = dx.is_some();
    let dconv_x = match (&tape.unary1, need_dconv_x) {
        (Some(_), _) => Some(layers::zeros(r, geo.ns, b.conv_in)?),
        (None, true) => dx.cloned(),
        (None, false) => None,
    };
    conv_backward(r, p, b, &geo, tape, inverse, &dk, dconv_x.as_ref())?;
    if let (Some(u1), Some(dcx)) = (&tape.unary1, &dconv_x) {
        let name = format!("{pre}.unary1");
        unary_backward(r, p, &name, &tape.x, u1, true, dcx, dx)?;
    }
    Ok(())
}

/// The backward of a resnet block's sum, shortcut and `unary2`: returns the gradient of the
/// conv stage's output and adds the shortcut's contribution to `dx`.
fn residual_backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    geo: &BlockGeometry<'_>,
    tape: &BlockTape,
    dout: &Tensor,
    dx: Option<&Tensor>,
) -> Result<Tensor> {
    let pre = prefix(b);
    let dsum = layers::empty(r, geo.nq, b.out_dim)?;
    activation_backward(r, &tape.out, dout, &dsum, LEAKY_SLOPE)?;
    let shortcut_name = format!("{pre}.unary_shortcut");
    let strided = tape.argmax.is_some();
    match (dx, &tape.shortcut) {
        (Some(dx), shortcut) => {
            // Where the shortcut input's gradient goes: dx itself, or (strided) the pooled
            // rows, which the max-pool backward then routes to dx.
            let d_pooled = match (shortcut, strided) {
                (Some(s), true) => {
                    let d = layers::zeros(r, geo.nq, b.in_dim)?;
                    let xs = &tape.shortcut_x;
                    unary_backward(r, p, &shortcut_name, xs, s, false, &dsum, Some(&d))?;
                    Some(d)
                }
                (Some(s), false) => {
                    let xs = &tape.shortcut_x;
                    unary_backward(r, p, &shortcut_name, xs, s, false, &dsum, Some(dx))?;
                    None
                }
                (None, true) => Some(dsum.clone()),
                (None, false) => {
                    add_inplace(r, &dsum, dx)?;
                    None
                }
            };
            if let (Some(d), Some(argmax)) = (d_pooled, &tape.argmax) {
                max_pool_backward(r, argmax, &d, &mat(dx, geo.ns, b.in_dim)?, true)?;
            }
        }
        (None, Some(s)) => {
            // No input gradient wanted: the shortcut's parameters still need theirs.
            let xs = &tape.shortcut_x;
            unary_backward(r, p, &shortcut_name, xs, s, false, &dsum, None)?;
        }
        (None, None) => {}
    }
    let main = tape
        .unary2
        .as_ref()
        .ok_or_else(|| Error::Invalid(format!("block {}: no unary2 saved", b.index)))?;
    let dconv = layers::zeros(r, geo.nq, b.conv_out)?;
    let name = format!("{pre}.unary2");
    unary_backward(r, p, &name, &tape.conv.y, main, false, &dsum, Some(&dconv))?;
    Ok(dconv)
}

/// The KPConv backward of block `b` from `dk` (its pre-BN output's gradient), through the
/// deformation when there is one; adds to the weights' gradients and to `dconv_x`.
#[allow(clippy::too_many_arguments)]
fn conv_backward(
    r: &mut Recorder<'_>,
    p: &DeviceParams,
    b: &EncoderBlock,
    geo: &BlockGeometry<'_>,
    tape: &BlockTape,
    inverse: BlockInverse<'_>,
    dk: &Tensor,
    dconv_x: Option<&Tensor>,
) -> Result<()> {
    let kp = format!("{}.KPConv", prefix(b));
    let (cin, nq) = (b.conv_in, geo.nq);
    let f = tape
        .conv_f
        .as_ref()
        .ok_or_else(|| Error::Invalid("backward through a KPConv run in inference mode".into()))?;
    let saved = KpConvSaved {
        x: &tape.conv_x,
        cin,
        w: p.get(&format!("{kp}.weights"))?,
        cout: b.conv_out,
        f,
    };
    let dx_flat = dconv_x.map(|t| t.reshape(&[t.len()])).transpose()?;
    let dk = dk.reshape(&[dk.len()])?;
    let Some(d) = &tape.deform else {
        let kernel = KernelPoints::Shared(p.get(&format!("{kp}.kernel_points"))?);
        let grads = KpConvGrads {
            dx: dx_flat.as_ref(),
            dw: Some(p.grad(&format!("{kp}.weights"))?),
            dkernel: None,
            accumulate: true,
        };
        let geo_kp = geo.kp(b.extent, kernel);
        return kpconv_backward(r, &geo_kp, &saved, &dk, Some(inverse.conv), &grads);
    };
    let (Some(dkernel), Some(offset_f)) = (&d.dkernel, &d.offset_f) else {
        return Err(Error::Invalid(
            "backward through a deformable KPConv run in inference mode".into(),
        ));
    };
    let geo_def = geo.kp(b.extent, KernelPoints::PerQuery(&d.deformed));
    let grads = KpConvGrads {
        dx: dx_flat.as_ref(),
        dw: Some(p.grad(&format!("{kp}.weights"))?),
        dkernel: Some(dkernel),
        accumulate: true,
    };
    kpconv_backward(r, &geo_def, &saved, &dk, Some(inverse.conv), &grads)?;
    let k3 = 3 * KERNEL_POINTS;
    let d_offsets = r.gpu().empty(&[nq * k3], DType::F32)?;
    let d_bias = p.grad(&format!("{kp}.offset_bias"))?;
    deform_kernel_points_backward(r, dkernel, nq, b.extent, &d_offsets, d_bias, true)?;
    let offset_kp = p.get(&format!("{kp}.offset_conv.kernel_points"))?;
    let saved = KpConvSaved {
        x: &tape.conv_x,
        cin,
        w: p.get(&format!("{kp}.offset_conv.weights"))?,
        cout: k3,
        f: offset_f,
    };
    let grads = KpConvGrads {
        dx: dx_flat.as_ref(),
        dw: Some(p.grad(&format!("{kp}.offset_conv.weights"))?),
        dkernel: None,
        accumulate: true,
    };
    let rigid = geo.kp(b.extent, KernelPoints::Shared(offset_kp));
    kpconv_backward(r, &rigid, &saved, &d_offsets, Some(inverse.conv), &grads)
}
