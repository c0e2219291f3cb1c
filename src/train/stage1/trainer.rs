//! One stage-1 training step on the device, and inference-mode predictions for validation.
//!
//! A step builds the batch's pyramid, then records zeroing, the training forward, the
//! cross-entropy, the backward pass (with the deformation regularisers' gradients) and the SGD
//! update into ONE submission; the only readback is the loss terms and the predictions.

use crate::data::Cloud;
use crate::gpu::{DType, Gpu, Tensor};
use crate::model::kpfcnn::{input_features, Kpfcnn, Levels, Mode, FIT_LOSS_WEIGHT};
use crate::model::{ModelConfig, Weights};
use crate::ops::loss::{predictions, weighted_cross_entropy};
use crate::ops::optim::SgdConfig;
use crate::ops::pyramid::{build, level0, DevicePyramid, PyramidConfig};
use crate::pyramid::{PyramidSpec, LEVELS};
use crate::train::batch::map_labels;
use crate::{Error, Result};

/// Stage-1 learning rate at epoch 0 (SPEC.md 3).
pub const BASE_LR: f64 = 1e-2;
/// SGD momentum.
pub const MOMENTUM: f64 = 0.98;
/// L2 weight decay.
pub const WEIGHT_DECAY: f64 = 1e-3;
/// Gradient value clipping bound.
pub const GRAD_CLIP: f64 = 100.0;
/// Learning-rate factor of the offset (deformable) parameters.
pub const OFFSET_LR_FACTOR: f64 = 0.1;

/// The learning rate of epoch `epoch` (0-based) from the base rate `base`:
/// `base * 0.1^(epoch / 150)` (the paper's `base` is [`BASE_LR`]).
pub fn learning_rate(base: f64, epoch: u64) -> f64 {
    base * 0.1f64.powf(epoch as f64 / 150.0)
}

/// What one training step measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Training loss: cross-entropy + the deform fitting power times the regularisers.
    pub loss: f64,
    /// The cross-entropy part.
    pub cross_entropy: f64,
    /// The regularisers, unweighted: the sum over deformable blocks of (2 fit + rep).
    pub regularisers: f64,
    /// Correct predictions among the labelled points (training mode, before the update).
    pub correct: u64,
    /// Labelled points.
    pub labelled: u64,
    /// Points in the batch (level 0).
    pub points: usize,
}

impl StepStats {
    /// Training accuracy of the step.
    pub fn accuracy(&self) -> f64 {
        self.correct as f64 / self.labelled.max(1) as f64
    }
}

/// The model on the device with its optimiser settings and pyramid settings.
pub struct Trainer<'g> {
    gpu: &'g Gpu,
    model: Kpfcnn,
    template: Weights,
    pyramid: PyramidConfig,
    sgd: SgdConfig,
    /// `[classes]`, uploaded once: every step binds it (all 1 without weighting).
    class_weights: Tensor,
}

/// Stacked labels of level-0 clouds.
fn stacked_labels(clouds: &[Cloud]) -> Result<Vec<i32>> {
    let mut out = Vec::new();
    for (i, c) in clouds.iter().enumerate() {
        let l = c
            .labels
            .as_ref()
            .ok_or_else(|| Error::Invalid(format!("cloud {i} of the batch has no labels")))?;
        out.extend_from_slice(l);
    }
    Ok(out)
}

impl<'g> Trainer<'g> {
    /// Upload `weights` (the KP-FCNN tensors; see [`Kpfcnn::new`]) and set the pyramid's limits
    /// and per-cloud point cap.
    pub fn new(
        gpu: &'g Gpu,
        cfg: &ModelConfig,
        weights: &Weights,
        limits: [usize; LEVELS],
        max_points: Option<usize>,
    ) -> Result<Trainer<'g>> {
        let model = Kpfcnn::new(gpu, cfg, weights)?;
        if !model.has_decoder() {
            return Err(Error::Invalid(
                "stage 1 trains the whole KP-FCNN: the weights lack the decoder or head".into(),
            ));
        }
        let classes = model.config().classes;
        Ok(Trainer {
            class_weights: gpu.upload(&vec![1.0f32; classes], &[classes])?,
            gpu,
            model,
            template: weights.clone(),
            pyramid: PyramidConfig {
                spec: PyramidSpec::default(),
                limits: Some(limits),
                max_points,
                seed: 0,
            },
            sgd: SgdConfig {
                lr: BASE_LR,
                momentum: MOMENTUM,
                weight_decay: WEIGHT_DECAY,
                clip: Some(GRAD_CLIP),
            },
        })
    }

    /// Weigh the deformation regularisers by `power` ([`Kpfcnn::set_deform_fitting_power`]).
    pub fn set_deform_fitting_power(&mut self, power: f64) -> Result<()> {
        self.model.set_deform_fitting_power(power)
    }

    /// Weigh the cross-entropy per class (`[classes]`, each finite and `>= 0`; see
    /// [`crate::ops::loss::weighted_cross_entropy`]); `None`: every class weighs 1.
    pub fn set_class_weights(&mut self, weights: Option<&[f32]>) -> Result<()> {
        let classes = self.model.config().classes;
        let ones = vec![1.0f32; classes];
        let w = weights.unwrap_or(&ones);
        if w.len() != classes || w.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::Invalid(format!(
                "class weights must be {classes} finite values >= 0, got {w:?}"
            )));
        }
        self.class_weights = self.gpu.upload(w, &[classes])?;
        Ok(())
    }

    /// The model.
    pub fn model(&self) -> &Kpfcnn {
        &self.model
    }

    /// Level-0 clouds (subsampled and capped with `seed`) and their pyramid.
    fn pyramid(&self, clouds: &[Cloud], seed: u64) -> Result<(Vec<Cloud>, DevicePyramid)> {
        let cfg = PyramidConfig {
            seed,
            ..self.pyramid.clone()
        };
        let mut l0 = level0(self.gpu, clouds, &cfg)?;
        // Classes from the voxels' majority NYU40 ids (see `read_labelled`).
        l0.iter_mut().for_each(map_labels);
        let pyramid = build(self.gpu, &l0, &cfg)?;
        Ok((l0, pyramid))
    }

    /// One SGD step on a batch of labelled clouds (NYU40 ids, as [`read_labelled`] gives
    /// them: mapped to classes after the grid subsampling, other ids ignored) at learning
    /// rate `lr`; `seed` draws the point cap.
    ///
    /// [`read_labelled`]: crate::train::batch::read_labelled
    pub fn step(&mut self, clouds: &[Cloud], lr: f64, seed: u64) -> Result<StepStats> {
        let gpu = self.gpu;
        let (l0, pyramid) = self.pyramid(clouds, seed)?;
        let labels_host = stacked_labels(&l0)?;
        let levels = Levels::new(gpu, &pyramid)?;
        let features = input_features(gpu, &l0, self.model.config().in_features)?;
        let labels = gpu.upload(&labels_host, &[labels_host.len()])?;
        let mut r = gpu.recorder("stage-1 step");
        self.model.zero_grads(&mut r)?;
        let fwd = self
            .model
            .forward(&mut r, &levels, &features, Mode::Train)?;
        let dlogits = gpu.empty(fwd.logits.shape(), DType::F32)?;
        let ce = weighted_cross_entropy(
            &mut r,
            &fwd.logits,
            &labels,
            Some(&self.class_weights),
            &dlogits,
        )?;
        self.model.backward(&mut r, &levels, &fwd, &dlogits)?;
        let sgd = self.sgd;
        self.model.sgd(&mut r, &sgd, lr, OFFSET_LR_FACTOR)?;
        let pred = predictions(&mut r, &fwd.logits)?;
        let scalars = gather_losses(&mut r, &ce, &fwd.regularisers())?;
        r.submit()?;
        let s: Vec<f32> = gpu.read(&scalars)?;
        let pred: Vec<u32> = gpu.read(&pred)?;
        let regularisers: f64 = s[2..]
            .chunks_exact(2)
            .map(|fr| FIT_LOSS_WEIGHT * f64::from(fr[0]) + f64::from(fr[1]))
            .sum();
        let cross_entropy = f64::from(s[0]);
        let loss = cross_entropy + self.model.deform_fitting_power() * regularisers;
        if !loss.is_finite() {
            return Err(Error::Invalid(format!(
                "training diverged: the loss is {loss} (cross-entropy {cross_entropy}, \
                 regularisers {regularisers}); try a smaller learning rate or check the data"
            )));
        }
        let (correct, labelled) = count_correct(&labels_host, &pred);
        Ok(StepStats {
            loss,
            cross_entropy,
            regularisers,
            correct,
            labelled,
            points: labels_host.len(),
        })
    }

    /// Inference-mode predictions of a batch: `(labels, predicted classes)` per level-0 point
    /// (the clouds are subsampled and capped with `seed` as in training).
    pub fn predict(&self, clouds: &[Cloud], seed: u64) -> Result<(Vec<i32>, Vec<u32>)> {
        let gpu = self.gpu;
        let (l0, pyramid) = self.pyramid(clouds, seed)?;
        let labels = stacked_labels(&l0)?;
        let levels = Levels::new(gpu, &pyramid)?;
        let features = input_features(gpu, &l0, self.model.config().in_features)?;
        let mut r = gpu.recorder("stage-1 predict");
        let fwd = self.model.forward(&mut r, &levels, &features, Mode::Eval)?;
        let pred = predictions(&mut r, &fwd.logits)?;
        r.submit()?;
        Ok((labels, gpu.read(&pred)?))
    }

    /// The current parameters and BN statistics (with the metadata of the initial weights).
    pub fn weights(&self) -> Result<Weights> {
        let mut w = self.template.clone();
        self.model.download(self.gpu, &mut w)?;
        Ok(w)
    }

    /// The optimiser state (momentum buffers), for checkpoints.
    pub fn optimizer_state(&self) -> Result<Weights> {
        let mut w = Weights::new();
        self.model.params().download_state(self.gpu, &mut w)?;
        Ok(w)
    }

    /// Restore optimiser state written by [`Trainer::optimizer_state`].
    pub fn restore_optimizer(&mut self, state: &Weights) -> Result<()> {
        self.model.params_mut().upload_state(self.gpu, state)
    }
}

/// Copy the loss, the labelled count and each `(fit, rep)` into one tensor (one readback).
fn gather_losses(
    r: &mut crate::gpu::Recorder<'_>,
    ce: &Tensor,
    regs: &[(Tensor, Tensor)],
) -> Result<Tensor> {
    let scalars = r.gpu().empty(&[2 + 2 * regs.len()], DType::F32)?;
    r.copy(ce, 0, &scalars, 0, 2)?;
    for (i, (fit, rep)) in regs.iter().enumerate() {
        r.copy(fit, 0, &scalars, 2 + 2 * i, 1)?;
        r.copy(rep, 0, &scalars, 3 + 2 * i, 1)?;
    }
    Ok(scalars)
}

/// `(correct, labelled)` over points with a label `>= 0`.
fn count_correct(labels: &[i32], pred: &[u32]) -> (u64, u64) {
    labels
        .iter()
        .zip(pred)
        .filter(|(l, _)| **l >= 0)
        .fold((0, 0), |(c, n), (&l, &p)| {
            (c + u64::from(l as u32 == p), n + 1)
        })
}
