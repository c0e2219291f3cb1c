//! KP-FCNN on the device (SPEC.md 3): the 14 encoder blocks, the four-step decoder and the
//! segmentation head, forward (inference or training mode) and backward through the whole
//! graph, with the deformable blocks' regularisers in the training loss.
//!
//! ```text
//! features [N0, 4] -> blocks 0..13 (levels 0..4) -> 4 x (upsample, concat skip, unary)
//!                  -> head_mlp (Linear + bias, LeakyReLU) -> head_softmax (Linear + bias)
//! ```
//!
//! - A forward pass returns a [`Forward`]: a tape per block (what its backward pass needs),
//!   the decoder's and head's saved tensors, the logits, and in training the regulariser
//!   losses. [`Kpfcnn::backward`] walks it in reverse and ADDS to the parameter gradients
//!   (zero them first, [`Kpfcnn::zero_grads`]).
//! - Input features are `[1, r, g, b]` with colours in `[0, 1]` ([`input_features`]); a cloud
//!   without colours gets `[1, 0, 0, 0]` (black), a one-channel model `[1]`.
//! - The segmentation head's last layer has no LeakyReLU (SPEC.md 3 and upstream KPConv;
//!   the AEGIS fork keeps one, which changes no key).
//! - Everything is recorded into the caller's [`Recorder`]; the only readbacks are the pyramid
//!   sizes in [`Levels::new`].

pub mod block;
pub mod layers;
pub mod levels;

use crate::cpu::loss::FIT_WEIGHT;
use crate::data::Cloud;
use crate::gpu::{DType, Gpu, Recorder, Tensor};
use crate::model::{
    encoder_keys, kpfcnn_keys, DecoderUnary, DeviceParams, EncoderBlock, KeySpec, ModelConfig,
    Weights, TAP_BLOCKS,
};
use crate::ops::neighbors::{invert, Inverted};
use crate::ops::optim::SgdConfig;
use crate::ops::pool::{
    concat_channels, concat_channels_backward, nearest_upsample, nearest_upsample_backward,
    upsample_inverse,
};
use crate::ops::pyramid::DevicePyramid;
use crate::pyramid::LEVELS;
use crate::{Error, Result};
pub use block::{BlockGeometry, BlockInverse, BlockTape};
pub use layers::Mode;
pub use levels::{Level, Levels};

/// The stage-2 inputs: the outputs of blocks 4, 10 and 13 (F2 at level 1, F4 at level 3, F5 at
/// level 4) with their points.
#[derive(Clone, Debug)]
pub struct Taps {
    /// F2 `[n2, c2]`.
    pub f2: Tensor,
    /// F4 `[n4, c4]`.
    pub f4: Tensor,
    /// F5 `[n5, c5]`.
    pub f5: Tensor,
    /// Rows of F2 (level-1 points).
    pub n2: usize,
    /// Rows of F4 (level-3 points).
    pub n4: usize,
    /// Rows of F5 (level-4 points).
    pub n5: usize,
    /// Level-1 points, f32 `[>= 3 n2]` (x y z).
    pub p2: Tensor,
    /// Level-3 points, f32 `[>= 3 n4]`.
    pub p4: Tensor,
    /// Level-4 points, f32 `[>= 3 n5]`.
    pub p5: Tensor,
    /// Rows of each cloud of the batch in F2, F4 and F5 (clouds are contiguous, in order).
    pub lengths: [Vec<usize>; 3],
}

/// One decoder step's saved tensors.
#[derive(Clone, Debug)]
struct DecoderTape {
    /// The concatenation `[upsampled, skip]`, the unary's input.
    cat: Tensor,
    /// The unary.
    unary: layers::Normed,
}

/// Everything a forward pass keeps.
#[derive(Clone, Debug)]
pub struct Forward {
    /// The mode it ran in.
    pub mode: Mode,
    /// One tape per encoder block.
    pub blocks: Vec<BlockTape>,
    decoder: Vec<DecoderTape>,
    /// `head_mlp` output `[N0, first_features_dim]`.
    head_hidden: Tensor,
    /// The logits `[N0, classes]`.
    pub logits: Tensor,
}

impl Forward {
    /// The regulariser losses of the deformable blocks (training mode), `(fit, rep)` `[1]`
    /// each; the training loss adds `deform_fitting_power * (2 fit + rep)` of each (KEYS.md
    /// 5.5; [`Kpfcnn::set_deform_fitting_power`]).
    pub fn regularisers(&self) -> Vec<(Tensor, Tensor)> {
        self.blocks
            .iter()
            .filter_map(|t| t.regularisers.clone())
            .collect()
    }
}

/// The weight of the fitting loss in the regularisers `2 fit + rep` (the training loss weighs
/// their sum by the deform fitting power).
pub const FIT_LOSS_WEIGHT: f64 = FIT_WEIGHT;

/// KPConv's `deform_fitting_power`, the weight of the deformation regularisers in the training
/// loss: 1 in the reference and by default ([`Kpfcnn::set_deform_fitting_power`]; the demo
/// trains at 0.1, [`crate::demo::DemoConfig::new`]).
pub const DEFORM_FITTING_POWER: f64 = 1.0;

/// Input features `[N, in_features]` of stacked level-0 clouds: `[1, r, g, b]` (colours in
/// `[0, 1]`; `[1, 0, 0, 0]` for a cloud without colours) or `[1]` for a one-channel model.
pub fn input_features(gpu: &Gpu, clouds: &[Cloud], in_features: usize) -> Result<Tensor> {
    if in_features != 1 && in_features != 4 {
        return Err(Error::Invalid(format!(
            "input features: {in_features} channels; KP-FCNN takes 1 ([1]) or 4 ([1, r, g, b])"
        )));
    }
    let n: usize = clouds.iter().map(Cloud::len).sum();
    let mut f = Vec::with_capacity(n * in_features);
    for c in clouds {
        for i in 0..c.len() {
            f.push(1.0f32);
            if in_features == 4 {
                let rgb = c.colors.as_ref().map_or([0.0; 3], |col| col[i]);
                f.extend_from_slice(&rgb);
            }
        }
    }
    gpu.upload(&f, &[n, in_features])
}

/// The inverted neighbour lists a backward pass needs, per level: conv neighbours, pool
/// neighbours and the upsampling column.
struct Inverses {
    conv: Vec<Inverted>,
    pools: Vec<Option<Inverted>>,
    ups: Vec<Option<Inverted>>,
}

impl Inverses {
    fn record(r: &mut Recorder<'_>, levels: &Levels, decoder: bool) -> Result<Inverses> {
        let mut conv = Vec::with_capacity(LEVELS);
        let mut pools = Vec::with_capacity(LEVELS);
        let mut ups = Vec::with_capacity(LEVELS);
        for (l, lv) in levels.levels.iter().enumerate() {
            conv.push(invert(r, &lv.neighbors, lv.n, lv.stride, lv.n)?);
            let next = levels.levels.get(l + 1);
            pools.push(match (&lv.pools, next) {
                (Some(p), Some(nx)) => Some(invert(r, p, nx.n, lv.pool_stride, lv.n)?),
                _ => None,
            });
            ups.push(match (&lv.upsamples, next, decoder) {
                (Some(u), Some(nx), true) => Some(upsample_inverse(r, u, lv.n, 1, nx.n)?),
                _ => None,
            });
        }
        Ok(Inverses { conv, pools, ups })
    }

    fn of_block(&self, b: &EncoderBlock) -> Result<BlockInverse<'_>> {
        let conv = match b.kind {
            crate::model::BlockKind::ResnetStrided => self.pools[b.level].as_ref(),
            _ => Some(&self.conv[b.level]),
        };
        let conv = conv.ok_or_else(|| {
            Error::Invalid(format!("block {}: no pool matrix to invert", b.index))
        })?;
        Ok(BlockInverse { conv })
    }
}

/// KP-FCNN with its parameters on the device.
#[derive(Debug)]
pub struct Kpfcnn {
    cfg: ModelConfig,
    blocks: Vec<EncoderBlock>,
    decoder: Vec<DecoderUnary>,
    params: DeviceParams,
    has_decoder: bool,
    deform_fitting_power: f32,
}

/// Index of the encoder block whose output is the skip connection of level `l`: the last
/// block whose output lives at that level.
fn skip_block(blocks: &[EncoderBlock], level: usize) -> Result<usize> {
    blocks
        .iter()
        .rposition(|b| out_level(b) == level)
        .ok_or_else(|| Error::Invalid(format!("no encoder block outputs level {level}")))
}

/// The level a block's output lives at.
fn out_level(b: &EncoderBlock) -> usize {
    b.level + usize::from(b.kind == crate::model::BlockKind::ResnetStrided)
}

impl Kpfcnn {
    /// Upload the KP-FCNN tensors of `weights` (which may hold more, such as the head's). The
    /// encoder's are required; the decoder and segmentation head are taken when all of theirs
    /// are present (an encoder-only model runs [`Kpfcnn::forward_encoder`] only).
    pub fn new(gpu: &Gpu, cfg: &ModelConfig, weights: &Weights) -> Result<Kpfcnn> {
        cfg.validate()?;
        let name = std::path::Path::new("the weights");
        let all = kpfcnn_keys(cfg);
        let encoder = encoder_keys(cfg);
        let has_decoder = weights.check(name, &all, true).is_ok();
        let keys: &[KeySpec] = if has_decoder { &all } else { &encoder };
        weights.check(name, keys, true)?;
        Ok(Kpfcnn {
            cfg: cfg.clone(),
            blocks: cfg.encoder_blocks(),
            decoder: cfg.decoder_unaries(),
            params: DeviceParams::upload(gpu, weights, keys)?,
            has_decoder,
            deform_fitting_power: DEFORM_FITTING_POWER as f32,
        })
    }

    /// Weigh the deformation regularisers of training forwards by `power` (KPConv's
    /// `deform_fitting_power`; [`DEFORM_FITTING_POWER`] until set): the loss whose gradient
    /// the backward pass computes is the cross-entropy plus `power * (2 fit + rep)` of each
    /// deformable block. 0 leaves the offsets to the cross-entropy alone.
    pub fn set_deform_fitting_power(&mut self, power: f64) -> Result<()> {
        if !(power.is_finite() && power >= 0.0) {
            return Err(Error::Invalid(format!(
                "the deform fitting power must be finite and >= 0, got {power}"
            )));
        }
        self.deform_fitting_power = power as f32;
        Ok(())
    }

    /// The weight of the deformation regularisers ([`Kpfcnn::set_deform_fitting_power`]).
    pub fn deform_fitting_power(&self) -> f64 {
        f64::from(self.deform_fitting_power)
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The encoder blocks.
    pub fn blocks(&self) -> &[EncoderBlock] {
        &self.blocks
    }

    /// The parameters on the device.
    pub fn params(&self) -> &DeviceParams {
        &self.params
    }

    /// The parameters on the device, mutably (optimiser state).
    pub fn params_mut(&mut self) -> &mut DeviceParams {
        &mut self.params
    }

    /// Whether the decoder and segmentation head are loaded.
    pub fn has_decoder(&self) -> bool {
        self.has_decoder
    }

    /// Record zeroing of every parameter gradient (before a backward pass).
    pub fn zero_grads(&self, r: &mut Recorder<'_>) -> Result<()> {
        self.params.zero_grads(r)
    }

    /// Record one SGD step of every trainable parameter: `lr` for most, `lr * offset_factor`
    /// for those whose name contains "offset" (KEYS.md 5.5).
    pub fn sgd(
        &mut self,
        r: &mut Recorder<'_>,
        cfg: &SgdConfig,
        lr: f64,
        offset_factor: f64,
    ) -> Result<()> {
        self.params.sgd(r, cfg, |name| {
            if name.contains("offset") {
                lr * offset_factor
            } else {
                lr
            }
        })
    }

    /// Copy the parameters and BN statistics back into `weights`.
    pub fn download(&self, gpu: &Gpu, weights: &mut Weights) -> Result<()> {
        self.params.download(gpu, weights)
    }

    fn check_features(&self, levels: &Levels, features: &Tensor) -> Result<()> {
        let want = [levels.level(0).n, self.cfg.in_features];
        if features.shape() != want || features.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "input features are {:?} {:?}, expected {want:?} f32",
                features.shape(),
                features.dtype()
            )));
        }
        Ok(())
    }

    /// Record the encoder: one tape per block (block `i`'s output is `tapes[i].out`).
    pub fn encode(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        features: &Tensor,
        mode: Mode,
    ) -> Result<Vec<BlockTape>> {
        self.check_features(levels, features)?;
        let mut tapes: Vec<BlockTape> = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let x = tapes.last().map_or(features, |t| &t.out).clone();
            tapes.push(block::forward(
                r,
                &self.params,
                b,
                levels,
                &x,
                mode,
                self.deform_fitting_power,
            )?);
        }
        Ok(tapes)
    }

    /// Record the encoder of a built pyramid and return the stage-2 taps (normally in
    /// [`Mode::Eval`]). Reads the pyramid's sizes first ([`Levels::new`]).
    pub fn forward_encoder(
        &self,
        r: &mut Recorder<'_>,
        pyramid: &DevicePyramid,
        features: &Tensor,
        mode: Mode,
    ) -> Result<Taps> {
        let levels = Levels::new(r.gpu(), pyramid)?;
        self.taps(r, &levels, features, mode)
    }

    /// [`Kpfcnn::forward_encoder`] on levels already read.
    pub fn taps(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        features: &Tensor,
        mode: Mode,
    ) -> Result<Taps> {
        let tapes = self.encode(r, levels, features, mode)?;
        let tap = |i: usize| {
            let b = &self.blocks[TAP_BLOCKS[i]];
            let lv = levels.level(out_level(b));
            (
                tapes[TAP_BLOCKS[i]].out.clone(),
                lv.n,
                lv.points.clone(),
                lv.lengths.clone(),
            )
        };
        let (f2, n2, p2, l2) = tap(0);
        let (f4, n4, p4, l4) = tap(1);
        let (f5, n5, p5, l5) = tap(2);
        Ok(Taps {
            f2,
            f4,
            f5,
            n2,
            n4,
            n5,
            p2,
            p4,
            p5,
            lengths: [l2, l4, l5],
        })
    }

    fn require_decoder(&self) -> Result<()> {
        if self.has_decoder {
            Ok(())
        } else {
            Err(Error::Invalid(
                "this model holds only the encoder: the segmentation forward needs the \
                 decoder_blocks and head weights"
                    .into(),
            ))
        }
    }

    /// Record the whole network: encoder, decoder and segmentation head.
    pub fn forward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        features: &Tensor,
        mode: Mode,
    ) -> Result<Forward> {
        self.require_decoder()?;
        let blocks = self.encode(r, levels, features, mode)?;
        let mut x = blocks
            .last()
            .expect("KP-FCNN has encoder blocks")
            .out
            .clone();
        let mut decoder = Vec::with_capacity(self.decoder.len());
        for u in &self.decoder {
            let lv = levels.level(u.level);
            let coarse = levels.level(u.level + 1);
            let ups = lv.upsamples.as_ref().ok_or_else(|| {
                Error::Invalid(format!("level {} has no upsample matrix", u.level))
            })?;
            let skip = &blocks[skip_block(&self.blocks, u.level)?].out;
            let (cx, cs) = (x.shape()[1], skip.shape()[1]);
            if cx + cs != u.in_dim || x.shape()[0] != coarse.n {
                return Err(Error::Invalid(format!(
                    "decoder_blocks.{}: {cx} + {cs} channels, expected {}",
                    u.index, u.in_dim
                )));
            }
            let up = layers::empty(r, lv.n, cx)?;
            nearest_upsample(r, &x, ups, 1, &up)?;
            let cat = layers::empty(r, lv.n, u.in_dim)?;
            concat_channels(r, &up, skip, &cat)?;
            let prefix = format!("decoder_blocks.{}", u.index);
            let unary =
                layers::unary_forward(r, &self.params, &prefix, &cat, u.out_dim, mode, true)?;
            x = unary.y.clone();
            decoder.push(DecoderTape { cat, unary });
        }
        let hidden = self.cfg.first_features_dim;
        let head_hidden =
            layers::linear_bias_forward(r, &self.params, "head_mlp", &x, hidden, true)?;
        let logits = layers::linear_bias_forward(
            r,
            &self.params,
            "head_softmax",
            &head_hidden,
            self.cfg.classes,
            false,
        )?;
        Ok(Forward {
            mode,
            blocks,
            decoder,
            head_hidden,
            logits,
        })
    }

    /// Record the backward pass of a training-mode [`Kpfcnn::forward`] from the logits'
    /// gradient `dlogits` (`[N0, classes]`); the regularisers' gradients are included. Adds to
    /// the parameter gradients. Run it once per forward pass.
    pub fn backward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        fwd: &Forward,
        dlogits: &Tensor,
    ) -> Result<()> {
        self.require_decoder()?;
        if fwd.mode != Mode::Train {
            return Err(Error::Invalid(
                "backward needs a forward pass in training mode".into(),
            ));
        }
        let inverses = Inverses::record(r, levels, true)?;
        let douts = self.encoder_grads(r, &fwd.blocks)?;
        self.decoder_backward(r, levels, fwd, &inverses, &douts, dlogits)?;
        self.encoder_backward(r, levels, &fwd.blocks, &inverses, &douts)
    }

    /// Fresh zero gradients for every encoder block's output.
    fn encoder_grads(&self, r: &mut Recorder<'_>, tapes: &[BlockTape]) -> Result<Vec<Tensor>> {
        tapes
            .iter()
            .map(|t| layers::zeros(r, t.out.shape()[0], t.out.shape()[1]))
            .collect()
    }

    /// Backward of the head and decoder: adds to the gradients of the skip outputs and of the
    /// last block's output in `douts`.
    fn decoder_backward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        fwd: &Forward,
        inverses: &Inverses,
        douts: &[Tensor],
        dlogits: &Tensor,
    ) -> Result<()> {
        let p = &self.params;
        let n0 = levels.level(0).n;
        let last = fwd.decoder.last().map_or_else(
            || fwd.blocks.last().expect("encoder blocks").out.clone(),
            |d| d.unary.y.clone(),
        );
        let dhidden = layers::zeros(r, n0, fwd.head_hidden.shape()[1])?;
        layers::linear_bias_backward(
            r,
            p,
            "head_softmax",
            &fwd.head_hidden,
            &fwd.logits,
            false,
            dlogits,
            &dhidden,
        )?;
        let mut dy = layers::zeros(r, n0, last.shape()[1])?;
        let hidden = &fwd.head_hidden;
        layers::linear_bias_backward(r, p, "head_mlp", &last, hidden, true, &dhidden, &dy)?;
        for (j, (u, tape)) in self.decoder.iter().zip(&fwd.decoder).enumerate().rev() {
            let lv = levels.level(u.level);
            let prefix = format!("decoder_blocks.{}", u.index);
            let dcat = layers::zeros(r, lv.n, u.in_dim)?;
            layers::unary_backward(
                r,
                p,
                &prefix,
                &tape.cat,
                &tape.unary,
                true,
                &dy,
                Some(&dcat),
            )?;
            let skip = skip_block(&self.blocks, u.level)?;
            let cs = douts[skip].shape()[1];
            let dup = layers::zeros(r, lv.n, u.in_dim - cs)?;
            concat_channels_backward(r, &dcat, &dup, &douts[skip], true)?;
            let coarse = levels.level(u.level + 1).n;
            let dprev = if j == 0 {
                douts.last().expect("encoder blocks").clone()
            } else {
                layers::zeros(r, coarse, u.in_dim - cs)?
            };
            let inv = inverses.ups[u.level].as_ref().ok_or_else(|| {
                Error::Invalid(format!("level {} has no upsample inverse", u.level))
            })?;
            nearest_upsample_backward(r, inv, &dup, &dprev, true)?;
            dy = dprev;
        }
        Ok(())
    }

    /// Backward of the encoder from the accumulated output gradients `douts`.
    fn encoder_backward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        tapes: &[BlockTape],
        inverses: &Inverses,
        douts: &[Tensor],
    ) -> Result<()> {
        for (i, b) in self.blocks.iter().enumerate().rev() {
            let dx = if i > 0 { Some(&douts[i - 1]) } else { None };
            let inv = inverses.of_block(b)?;
            block::backward(r, &self.params, b, levels, &tapes[i], inv, &douts[i], dx)?;
        }
        Ok(())
    }

    /// Record the backward of encoder block `index` alone from `dout`, adding to its
    /// parameters' gradients and to `dx` (for tests of one block against a reference).
    pub fn block_backward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        index: usize,
        tape: &BlockTape,
        dout: &Tensor,
        dx: Option<&Tensor>,
    ) -> Result<()> {
        let b = self
            .blocks
            .get(index)
            .ok_or_else(|| Error::Invalid(format!("no encoder block {index}")))?;
        let inverses = Inverses::record(r, levels, false)?;
        let inv = inverses.of_block(b)?;
        block::backward(r, &self.params, b, levels, tape, inv, dout, dx)
    }

    /// Record encoder block `index` alone on `x` (for tests).
    pub fn block_forward(
        &self,
        r: &mut Recorder<'_>,
        levels: &Levels,
        index: usize,
        x: &Tensor,
        mode: Mode,
    ) -> Result<BlockTape> {
        let b = self
            .blocks
            .get(index)
            .ok_or_else(|| Error::Invalid(format!("no encoder block {index}")))?;
        block::forward(
            r,
            &self.params,
            b,
            levels,
            x,
            mode,
            self.deform_fitting_power,
        )
    }
}
