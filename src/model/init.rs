//! Fresh, seeded initialisation of every tensor (KEYS.md 3.5, PyTorch's defaults), so that
//! training from scratch needs no checkpoint.
//!
//! Each tensor draws from its own stream, forked from the seed by a hash of its name: a tensor's
//! values depend only on (seed, name, shape), not on which other tensors are initialised with
//! it, so the head initialised alone equals the head of a whole-model initialisation.

use super::kernel_points::{randomise, unit_disposition};
use super::keys::{model_keys, KeySpec, Kind};
use super::preset::ModelConfig;
use super::weights::Weights;
use crate::rng::Rng;

/// Stream (of the seed's generator) that draws unit dispositions for K other than 15.
const DISPOSITION_STREAM: u64 = 0xD15F_0517_1011;

/// PyTorch's fan_in of a weight: size(1) times the receptive field prod(size[2..]). For a
/// KPConv `[K, Cin, Cout]` this is Cin * Cout (KEYS.md 3.5); for nn.Linear `[out, in]`, `in`.
pub fn fan_in(shape: &[usize]) -> usize {
    shape.get(1).copied().unwrap_or(1) * shape.iter().skip(2).product::<usize>()
}

/// PyTorch's fan_out: size(0) times the receptive field.
pub fn fan_out(shape: &[usize]) -> usize {
    shape.first().copied().unwrap_or(1) * shape.iter().skip(2).product::<usize>()
}

/// Bound of `kaiming_uniform_(a = sqrt 5)`: gain sqrt(2 / (1 + a^2)) times sqrt(3 / fan_in),
/// which is 1 / sqrt(fan_in).
pub fn kaiming_bound(fan_in: usize) -> f64 {
    let a2 = 5.0f64;
    (2.0 / (1.0 + a2)).sqrt() * (3.0 / fan_in as f64).sqrt()
}

/// Bound of `xavier_uniform_` (gain 1): sqrt(6 / (fan_in + fan_out)).
pub fn xavier_bound(shape: &[usize]) -> f64 {
    (6.0 / (fan_in(shape) + fan_out(shape)) as f64).sqrt()
}

/// The generator of one tensor: the seed's generator forked by an FNV-1a hash of the name.
pub fn tensor_rng(seed: u64, name: &str) -> Rng {
    let mut hash = crate::fnv::Fnv::new();
    hash.write(name.as_bytes());
    let hash = hash.finish();
    Rng::new(seed).fork(hash)
}

/// Freshly initialised weights for the whole model of `cfg` (KP-FCNN and head), with the preset,
/// head variant and seed recorded in the metadata.
pub fn init_model(cfg: &ModelConfig, seed: u64) -> Weights {
    let mut w = init_weights(&model_keys(cfg), seed);
    w.meta.preset = Some(cfg.preset);
    w.meta.attention = Some(cfg.attention);
    w.meta.seed = Some(seed);
    w
}

/// Freshly initialised values for `keys`, in their order.
pub fn init_weights(keys: &[KeySpec], seed: u64) -> Weights {
    let mut dispositions: Vec<(usize, Vec<[f64; 3]>)> = Vec::new();
    let mut w = Weights::new();
    for key in keys {
        if key.is_int() {
            w.set_counter(&key.name, 0);
            continue;
        }
        let mut rng = tensor_rng(seed, &key.name);
        let data = match key.kind {
            Kind::KernelPoints { radius } => {
                let k = key.shape[0];
                if !dispositions.iter().any(|(n, _)| *n == k) {
                    let unit = unit_disposition(k, &mut Rng::new(seed).fork(DISPOSITION_STREAM));
                    dispositions.push((k, unit));
                }
                let unit = &dispositions
                    .iter()
                    .find(|(n, _)| *n == k)
                    .expect("cached")
                    .1;
                randomise(unit, radius, &mut rng).concat()
            }
            _ => init_tensor(key, &mut rng),
        };
        w.insert(&key.name, key.shape.clone(), data)
            .expect("initialised length matches the key's shape");
    }
    w
}

/// Values of one float tensor other than kernel points, drawn from `rng`.
pub fn init_tensor(key: &KeySpec, rng: &mut Rng) -> Vec<f32> {
    let n = key.numel();
    let uniform = |rng: &mut Rng, bound: f64| -> Vec<f32> {
        (0..n).map(|_| rng.range(-bound, bound) as f32).collect()
    };
    match key.kind {
        Kind::KpconvWeights | Kind::LinearWeight => uniform(rng, kaiming_bound(fan_in(&key.shape))),
        Kind::LinearBias { fan_in } => uniform(rng, 1.0 / (fan_in as f64).sqrt()),
        Kind::InProjWeight => uniform(rng, xavier_bound(&key.shape)),
        Kind::ClusterCenters => {
            let scale = 1.0 / (key.shape[0] as f64).sqrt();
            (0..n).map(|_| (rng.normal() * scale) as f32).collect()
        }
        Kind::NormWeight | Kind::RunningVar => vec![1.0; n],
        Kind::ZeroBias | Kind::NormBias | Kind::RunningMean | Kind::NumBatchesTracked => {
            vec![0.0; n]
        }
        Kind::KernelPoints { radius } => {
            let unit = unit_disposition(key.shape[0], &mut rng.fork(DISPOSITION_STREAM));
            randomise(&unit, radius, rng).concat()
        }
    }
}
