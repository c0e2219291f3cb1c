//! Parameters on the device: one tensor per weight, its gradient, and optimiser state, uploaded
//! from and downloaded to [`Weights`]. Both training stages and inference use it.

use std::collections::BTreeMap;

use crate::gpu::{DType, Gpu, Recorder, Tensor};
use crate::model::{KeySpec, Weights};
use crate::ops::optim::{adam_step, sgd_step, AdamConfig, SgdConfig};
use crate::{Error, Result};

/// One parameter on the device.
#[derive(Clone, Debug)]
pub struct DeviceParam {
    /// PyTorch shape.
    pub shape: Vec<usize>,
    /// The values.
    pub value: Tensor,
    /// Its gradient (trainable parameters only).
    pub grad: Option<Tensor>,
    /// Optimiser state: SGD momentum, or Adam's first and second moments.
    pub state: Vec<Tensor>,
}

/// Named parameters on the device, in key order.
#[derive(Debug, Default)]
pub struct DeviceParams {
    order: Vec<String>,
    params: BTreeMap<String, DeviceParam>,
}

impl DeviceParams {
    /// Upload the tensors of `keys` from `weights` (which must hold them: use
    /// [`Weights::load_checked`] or `load_subset` first). Trainable ones get a zero gradient.
    pub fn upload(gpu: &Gpu, weights: &Weights, keys: &[KeySpec]) -> Result<DeviceParams> {
        let mut out = DeviceParams::default();
        for k in keys.iter().filter(|k| !k.is_int()) {
            let p = weights.require(&k.name)?;
            let grad = k
                .trainable()
                .then(|| gpu.zeros(&[p.data.len()], DType::F32))
                .transpose()?;
            out.order.push(k.name.clone());
            out.params.insert(
                k.name.clone(),
                DeviceParam {
                    shape: p.shape.clone(),
                    value: gpu.upload(&p.data, &[p.data.len()])?,
                    grad,
                    state: Vec::new(),
                },
            );
        }
        Ok(out)
    }

    /// Names in key order.
    pub fn names(&self) -> &[String] {
        &self.order
    }

    /// The parameter `name`.
    pub fn param(&self, name: &str) -> Result<&DeviceParam> {
        self.params
            .get(name)
            .ok_or_else(|| Error::Invalid(format!("no parameter {name} on the device")))
    }

    /// The values of `name`.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        Ok(&self.param(name)?.value)
    }

    /// The gradient of `name` (an error for a buffer such as a running mean).
    pub fn grad(&self, name: &str) -> Result<&Tensor> {
        self.param(name)?
            .grad
            .as_ref()
            .ok_or_else(|| Error::Invalid(format!("{name} has no gradient (not trainable)")))
    }

    /// Record zeroing of every gradient.
    pub fn zero_grads(&self, r: &mut Recorder<'_>) -> Result<()> {
        for p in self.params.values() {
            if let Some(g) = &p.grad {
                r.zero(g);
            }
        }
        Ok(())
    }

    /// Record one SGD step on every trainable parameter; `lr_of(name)` gives its learning rate
    /// (stage 1 runs offset parameters at a tenth of the rate).
    pub fn sgd(
        &mut self,
        r: &mut Recorder<'_>,
        cfg: &SgdConfig,
        lr_of: impl Fn(&str) -> f64,
    ) -> Result<()> {
        let gpu = r.gpu();
        for (name, p) in self.params.iter_mut() {
            let Some(g) = &p.grad else { continue };
            if p.state.is_empty() {
                p.state.push(gpu.zeros(&[p.value.len()], DType::F32)?);
            }
            let c = SgdConfig {
                lr: lr_of(name),
                ..*cfg
            };
            sgd_step(r, &p.value, g, &p.state[0], &c)?;
        }
        Ok(())
    }

    /// Record one Adam step (`step` counted from 1) on every trainable parameter.
    pub fn adam(&mut self, r: &mut Recorder<'_>, cfg: &AdamConfig, step: u64) -> Result<()> {
        let gpu = r.gpu();
        for p in self.params.values_mut() {
            let Some(g) = &p.grad else { continue };
            while p.state.len() < 2 {
                p.state.push(gpu.zeros(&[p.value.len()], DType::F32)?);
            }
            adam_step(r, &p.value, g, (&p.state[0], &p.state[1]), step, cfg)?;
        }
        Ok(())
    }

    /// Copy every value back into `weights` (same names and shapes).
    pub fn download(&self, gpu: &Gpu, weights: &mut Weights) -> Result<()> {
        for name in &self.order {
            let p = &self.params[name];
            weights.insert(name, p.shape.clone(), gpu.read(&p.value)?)?;
        }
        Ok(())
    }

    /// Optimiser state as named host tensors (`<name>.state<i>`), for checkpoints.
    pub fn download_state(&self, gpu: &Gpu, into: &mut Weights) -> Result<()> {
        for name in &self.order {
            let p = &self.params[name];
            for (i, s) in p.state.iter().enumerate() {
                into.insert(&format!("{name}.state{i}"), vec![s.len()], gpu.read(s)?)?;
            }
        }
        Ok(())
    }

    /// Restore optimiser state written by [`DeviceParams::download_state`].
    pub fn upload_state(&mut self, gpu: &Gpu, from: &Weights) -> Result<()> {
        for (name, p) in self.params.iter_mut() {
            p.state.clear();
            for i in 0.. {
                let Some(s) = from.get(&format!("{name}.state{i}")) else {
                    break;
                };
                if s.data.len() != p.value.len() {
                    return Err(Error::Invalid(format!(
                        "optimiser state of {name} has the wrong size"
                    )));
                }
                p.state.push(gpu.upload(&s.data, &[s.data.len()])?);
            }
        }
        Ok(())
    }
}
