//! Stage 2: the embedding head trained on tuples with the lazy quadruplet loss while the
//! KP-FCNN encoder stays frozen in inference mode (SPEC.md 5).
//!
//! - A tuple is 10 clouds: the anchor, 2 positives (same scan, < 2 m), 6 negatives (at most one
//!   from the anchor's scan at > 4 m, the rest from scans of other rooms) and the other
//!   negative `n*` ([`OtherNegative`]). Anchors with fewer than 2 positives are skipped.
//! - The encoder is frozen, so the taps of a cloud never change during the run: they are
//!   computed once, on first use, and kept on the host ([`TapCache`]); an epoch then costs one
//!   head forward and backward per tuple cloud and at most one encoder pass per cloud. A step's
//!   clouds go through the head as one batch ([`Head::forward_batch`]).
//! - Optionally ([`Stage2Options::hard_negatives`], off by default as in the paper), some of a
//!   tuple's other-room negatives are mined: the training clouds nearest the anchor under the
//!   head as it stood at the epoch's start ([`Mining`]), as PointNetVLAD trains; a checkpoint
//!   inside an epoch keeps those descriptors, so a resumed run mines the same negatives.
//! - Optionally ([`Stage2Options::tuple_batch`], 1 by default as in the paper), a step trains
//!   B tuples that share their clouds ([`TupleSampler::shared_batch`]): each anchor brings its
//!   positives and same-scan negative, the other-room negatives and `n*` come from the other
//!   anchors' clouds, each cloud goes through the head once and the step follows the mean loss.
//!   With mining too, the epoch's anchors are grouped into batches of anchors near one another
//!   ([`TupleSampler::mined_batches`]) and each tuple's mined negatives are the batch's clouds
//!   nearest its anchor, so the negatives are hard and still shared.
//! - Adam (lr 1e-4, L2 weight decay 1e-3 added to the gradient), lr x 0.9 per epoch; after every
//!   epoch recall@1 on the validation split (`eval::evaluate`), one JSON line in
//!   `RUN/log.jsonl` ([`EpochLog`]; epoch 0 is the untrained head), and
//!   `RUN/model.safetensors` (encoder + head) written atomically; `RUN/checkpoint.safetensors`
//!   (head, Adam state, position in the epoch, random state) at every epoch end and every
//!   `checkpoint_every` steps, for `resume`.
//! - Everything random comes from the run's seed: the tuples of epoch `e` from a stream forked
//!   by `e`, dropout masks from the global step (and a cloud's place in the step's batch), so a
//!   run resumed at an epoch boundary repeats the uninterrupted one.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use crate::data::ply::{read_ply, ReadOptions};
use crate::data::scannetpr::{ScanNetPR, SceneSet, Split};
use crate::data::Cloud;
use crate::eval::evaluate;
use crate::gpu::{DType, Gpu, Recorder, Tensor};
use crate::model::head::{Head, Mode};
use crate::model::kpfcnn::{input_features, Kpfcnn, Mode as EncoderMode};
use crate::model::{head_keys, init_weights, DeviceParams, ModelConfig, Preset, Weights};
use crate::ops::elementwise::axpy;
use crate::ops::optim::AdamConfig;
use crate::ops::pool::concat_rows;
use crate::ops::pyramid::{build, level0, PyramidConfig};
use crate::ops::quadruplet::{quadruplet, Quadruplet, TupleShape};
use crate::pyramid::{Calibration, Limits};
use crate::rng::Rng;
use crate::train::{checkpoint_due, vlad_init, Checkpoint, RunDir};
use crate::{Error, Result};

/// Positives per tuple.
pub const POSITIVES: usize = crate::ops::quadruplet::TUPLE_POSITIVES;
/// Negatives per tuple (without the other negative).
pub const NEGATIVES: usize = crate::ops::quadruplet::TUPLE_NEGATIVES;
/// Clouds per tuple: anchor, positives, negatives, other negative.
pub const TUPLE: usize = 2 + POSITIVES + NEGATIVES;

/// Where the other negative `n*` comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum OtherNegative {
    /// The paper: a room different from the anchor's and from every negative's.
    #[default]
    Paper,
    /// The authors' code (an inverted room test): a cloud of the anchor's own room that is not
    /// the anchor, one of its positives or one of the tuple's negatives.
    Reference,
}

impl std::str::FromStr for OtherNegative {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "paper" => Ok(OtherNegative::Paper),
            "reference" => Ok(OtherNegative::Reference),
            other => Err(Error::Invalid(format!(
                "unknown other-negative rule {other:?}: use \"paper\" or \"reference\""
            ))),
        }
    }
}

/// Draws the tuples of SPEC.md 5 from one split.
#[derive(Clone, Debug)]
pub struct TupleSampler {
    /// Frames with at least [`POSITIVES`] positives, in frame order.
    anchors: Vec<usize>,
    positives: Vec<Vec<usize>>,
    same_scan_negatives: Vec<Vec<usize>>,
    /// Room id of every frame.
    room: Vec<usize>,
    /// Frames of each room.
    rooms: Vec<Vec<usize>>,
    rule: OtherNegative,
}

/// One tuple: frame indices in the order the loss expects.
pub type Tuple = [usize; TUPLE];

/// Tuples that share their clouds ([`TupleSampler::shared_batch`]).
#[derive(Clone, Debug, PartialEq)]
pub struct SharedBatch {
    /// The distinct frames of the batch.
    pub clouds: Vec<usize>,
    /// Each tuple as positions in `clouds`, in the order the loss expects.
    pub tuples: Vec<[usize; TUPLE]>,
}

impl SharedBatch {
    /// Tuple `k` as frame indices.
    pub fn frames(&self, k: usize) -> Tuple {
        self.tuples[k].map(|c| self.clouds[c])
    }
}

/// Hard-negative mining (as PointNetVLAD's training does): descriptors of every frame of the
/// training split under the head as it stood at the start of the epoch, and how many of a
/// tuple's other-room negatives are the anchor's nearest in them.
#[derive(Clone, Debug, PartialEq)]
pub struct Mining {
    /// Row-major descriptors, one row per frame of the split.
    pub descriptors: Vec<f32>,
    /// Descriptor width.
    pub dim: usize,
    /// Negatives taken by distance (the rest are drawn at random).
    pub hard: usize,
}

impl Mining {
    /// The `count` frames of `pool` nearest `anchor` (Euclidean; ties to the smaller index).
    fn nearest(&self, anchor: usize, pool: Vec<usize>, count: usize) -> Result<Vec<usize>> {
        let row = |i: usize| {
            self.descriptors
                .get(i * self.dim..(i + 1) * self.dim)
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "stage 2 mining: no descriptor for frame {i} ({} rows of {})",
                        self.descriptors.len() / self.dim.max(1),
                        self.dim
                    ))
                })
        };
        let a = row(anchor)?;
        let mut scored = Vec::with_capacity(pool.len());
        for f in pool {
            let d: f32 = row(f)?.iter().zip(a).map(|(x, y)| (x - y) * (x - y)).sum();
            scored.push((d, f));
        }
        scored.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        Ok(scored.into_iter().take(count).map(|(_, f)| f).collect())
    }
}

/// Append the frames of `new` that `clouds` does not hold yet, in order.
fn add_distinct(clouds: &mut Vec<usize>, new: &[usize]) {
    for &f in new {
        if !clouds.contains(&f) {
            clouds.push(f);
        }
    }
}

impl TupleSampler {
    /// The sampler of `set` (its positives and negatives are computed here, once).
    pub fn new(set: &SceneSet, rule: OtherNegative) -> Result<TupleSampler> {
        let mut ids: HashMap<&str, usize> = HashMap::new();
        let room: Vec<usize> = set
            .frames
            .iter()
            .map(|f| {
                let next = ids.len();
                *ids.entry(f.room()).or_insert(next)
            })
            .collect();
        let mut rooms = vec![Vec::new(); ids.len()];
        for (i, &r) in room.iter().enumerate() {
            rooms[r].push(i);
        }
        let positives: Vec<Vec<usize>> = (0..set.frames.len()).map(|i| set.positives(i)).collect();
        let anchors: Vec<usize> = (0..set.frames.len())
            .filter(|&i| positives[i].len() >= POSITIVES)
            .collect();
        let sampler = TupleSampler {
            anchors,
            positives,
            same_scan_negatives: (0..set.frames.len()).map(|i| set.negatives(i)).collect(),
            room,
            rooms,
            rule,
        };
        sampler.check()?;
        Ok(sampler)
    }

    fn check(&self) -> Result<()> {
        if self.anchors.is_empty() {
            return Err(Error::Invalid(
                "stage 2: no training frame has 2 positives (same scan, < 2 m)".into(),
            ));
        }
        // The paper's rule needs a room for n* besides the anchor's and the negatives'; one
        // negative room is enough when every other-room negative is drawn from it.
        let needed = match self.rule {
            OtherNegative::Paper => 3,
            OtherNegative::Reference => 2,
        };
        if self.rooms.len() < needed {
            return Err(Error::Invalid(format!(
                "stage 2: the training split has {} room(s); tuples need at least {needed}",
                self.rooms.len()
            )));
        }
        Ok(())
    }

    /// Anchors (frames with at least 2 positives).
    pub fn anchors(&self) -> &[usize] {
        &self.anchors
    }

    /// The anchors of one epoch, shuffled.
    pub fn epoch_order(&self, rng: &mut Rng) -> Vec<usize> {
        let mut order = self.anchors.clone();
        rng.shuffle(&mut order);
        order
    }

    /// The frames of the rooms not in `avoid_rooms` that are not in `taken`, in frame order.
    fn pool(&self, avoid_rooms: &[usize], taken: &[usize]) -> Vec<usize> {
        (0..self.rooms.len())
            .filter(|r| !avoid_rooms.contains(r))
            .flat_map(|r| self.rooms[r].iter().copied())
            .filter(|f| !taken.contains(f))
            .collect()
    }

    /// A frame drawn uniformly from the rooms not in `avoid_rooms`, not in `taken`; `None`
    /// when no such frame exists.
    fn draw_outside(&self, rng: &mut Rng, avoid_rooms: &[usize], taken: &[usize]) -> Option<usize> {
        let pool = self.pool(avoid_rooms, taken);
        (!pool.is_empty()).then(|| pool[rng.below(pool.len())])
    }

    /// The start of `anchor`'s tuple: the anchor, 2 of its positives and, where it has one, a
    /// same-scan negative, drawn in that order.
    fn group(&self, anchor: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        let positives = &self.positives[anchor];
        if positives.len() < POSITIVES {
            return Err(Error::Invalid(format!(
                "stage 2: frame {anchor} has {} positives, a tuple needs {POSITIVES}",
                positives.len()
            )));
        }
        let mut g = vec![anchor];
        g.extend(
            rng.sample_indices(positives.len(), POSITIVES)
                .into_iter()
                .map(|k| positives[k]),
        );
        let same = &self.same_scan_negatives[anchor];
        if !same.is_empty() {
            g.push(same[rng.below(same.len())]);
        }
        Ok(g)
    }

    /// The tuple of `anchor`.
    pub fn tuple(&self, anchor: usize, rng: &mut Rng) -> Result<Tuple> {
        self.tuple_mined(anchor, rng, None)
    }

    /// The tuple of `anchor`, with the first `mining.hard` of its other-room negatives the
    /// clouds nearest the anchor in `mining`'s descriptors (of the split's frames, row-major)
    /// among every cloud the rules allow there, and the rest drawn as [`TupleSampler::tuple`]
    /// draws them. Positives, the same-scan negative and `n*` are drawn as without mining.
    pub fn tuple_mined(
        &self,
        anchor: usize,
        rng: &mut Rng,
        mining: Option<&Mining>,
    ) -> Result<Tuple> {
        let mut t = self.group(anchor, rng)?;
        let own = self.room[anchor];
        // The paper's n* room is fixed first, so the other-room negatives leave it free.
        let star_room = match self.rule {
            OtherNegative::Paper => {
                let others: Vec<usize> = (0..self.rooms.len()).filter(|&r| r != own).collect();
                Some(others[rng.below(others.len())])
            }
            OtherNegative::Reference => None,
        };
        let avoid: Vec<usize> = std::iter::once(own).chain(star_room).collect();
        if let Some(m) = mining {
            let hard = m.hard.min(1 + POSITIVES + NEGATIVES - t.len());
            t.extend(m.nearest(anchor, self.pool(&avoid, &t), hard)?);
        }
        while t.len() < 1 + POSITIVES + NEGATIVES {
            let f = self.draw_outside(rng, &avoid, &t).ok_or_else(|| {
                Error::Invalid("stage 2: too few clouds in other rooms for 6 negatives".into())
            })?;
            t.push(f);
        }
        t.push(self.other_negative(rng, own, star_room, &t)?);
        t.try_into()
            .map_err(|_| Error::Invalid("stage 2: a tuple has 10 clouds".into()))
    }

    /// The tuples of `anchors`, one each, sharing their clouds: every anchor brings its group
    /// (itself, 2 positives and, where it has one, its same-scan negative), and each tuple's
    /// other-room negatives and `n*` are drawn from the other groups' clouds under the same
    /// rules as [`TupleSampler::tuple`], topped up from the whole split only where the batch
    /// is short of clouds the rules allow. A step over the batch then costs one head forward
    /// and backward per distinct cloud (about 4 a tuple instead of 10).
    pub fn shared_batch(&self, anchors: &[usize], rng: &mut Rng) -> Result<SharedBatch> {
        self.shared_batch_mined(anchors, rng, None)
    }

    /// [`TupleSampler::shared_batch`], with the first `mining.hard` of each tuple's other-room
    /// negatives the batch's clouds nearest its anchor in `mining`'s descriptors among those
    /// the rules allow (the rest drawn at random from the batch as without mining). Batches
    /// composed by [`TupleSampler::mined_batches`] hold anchors near one another, so these
    /// negatives are hard without costing extra head passes.
    pub fn shared_batch_mined(
        &self,
        anchors: &[usize],
        rng: &mut Rng,
        mining: Option<&Mining>,
    ) -> Result<SharedBatch> {
        let mut clouds: Vec<usize> = Vec::new();
        let mut groups = Vec::with_capacity(anchors.len());
        for &anchor in anchors {
            let g = self.group(anchor, rng)?;
            add_distinct(&mut clouds, &g);
            groups.push(g);
        }
        let mut frames = Vec::with_capacity(groups.len());
        for mut t in groups {
            let own = self.room[t[0]];
            let batch_rooms: Vec<usize> = clouds
                .iter()
                .map(|&f| self.room[f])
                .filter(|&r| r != own)
                .collect();
            let star_room = match self.rule {
                OtherNegative::Paper if !batch_rooms.is_empty() => {
                    Some(batch_rooms[rng.below(batch_rooms.len())])
                }
                OtherNegative::Paper => {
                    let others: Vec<usize> = (0..self.rooms.len()).filter(|&r| r != own).collect();
                    Some(others[rng.below(others.len())])
                }
                OtherNegative::Reference => None,
            };
            let avoid: Vec<usize> = std::iter::once(own).chain(star_room).collect();
            let mut pool: Vec<usize> = clouds
                .iter()
                .copied()
                .filter(|&f| !avoid.contains(&self.room[f]) && !t.contains(&f))
                .collect();
            if let Some(m) = mining {
                let count = m.hard.min(1 + POSITIVES + NEGATIVES - t.len());
                let hard = m.nearest(t[0], pool.clone(), count)?;
                pool.retain(|f| !hard.contains(f));
                t.extend(hard);
            }
            let need = 1 + POSITIVES + NEGATIVES - t.len();
            t.extend(
                rng.sample_indices(pool.len(), need.min(pool.len()))
                    .into_iter()
                    .map(|k| pool[k]),
            );
            while t.len() < 1 + POSITIVES + NEGATIVES {
                let f = self.draw_outside(rng, &avoid, &t).ok_or_else(|| {
                    Error::Invalid("stage 2: too few clouds in other rooms for 6 negatives".into())
                })?;
                t.push(f);
            }
            // n* from the batch where the rule allows one there, else as a lone tuple draws it.
            let star_pool: Vec<usize> = clouds
                .iter()
                .copied()
                .filter(|&f| !t.contains(&f))
                .filter(|&f| match star_room {
                    Some(room) => self.room[f] == room,
                    None => self.room[f] == own && !self.positives[t[0]].contains(&f),
                })
                .collect();
            let star = if star_pool.is_empty() {
                self.other_negative(rng, own, star_room, &t)?
            } else {
                star_pool[rng.below(star_pool.len())]
            };
            t.push(star);
            add_distinct(&mut clouds, &t);
            frames.push(t);
        }
        let tuples = frames
            .iter()
            .map(|t| {
                let slots: Vec<usize> = t
                    .iter()
                    .map(|f| {
                        clouds
                            .iter()
                            .position(|c| c == f)
                            .expect("cloud of the batch")
                    })
                    .collect();
                slots
                    .try_into()
                    .map_err(|_| Error::Invalid("stage 2: a tuple has 10 clouds".into()))
            })
            .collect::<Result<Vec<[usize; TUPLE]>>>()?;
        Ok(SharedBatch { clouds, tuples })
    }

    /// The anchors of `order` rearranged into consecutive batches of `batch` that are hard for
    /// one another: each batch starts with the first anchor of `order` not placed yet, then
    /// takes the anchors not placed yet nearest it in `mining`'s descriptors, one a room while
    /// rooms last (then any room but the first anchor's, then any). Deterministic: it draws
    /// nothing, so a run resumed inside an epoch rebuilds the same batches from the
    /// checkpoint's descriptors. Every anchor of `order` appears once; only the last batch
    /// may be short.
    pub fn mined_batches(
        &self,
        order: &[usize],
        mining: &Mining,
        batch: usize,
    ) -> Result<Vec<usize>> {
        let mut placed: HashSet<usize> = HashSet::with_capacity(order.len());
        let mut out = Vec::with_capacity(order.len());
        for &seed in order {
            if !placed.insert(seed) {
                continue;
            }
            let mut members = vec![seed];
            let open: Vec<usize> = order
                .iter()
                .copied()
                .filter(|a| !placed.contains(a))
                .collect();
            let ranked = mining.nearest(seed, open, usize::MAX)?;
            // Pass 0 admits a new room, pass 1 any room but the seed's, pass 2 any anchor.
            for pass in 0..3 {
                for &a in &ranked {
                    if members.len() == batch {
                        break;
                    }
                    let admits = match pass {
                        0 => members.iter().all(|&b| self.room[b] != self.room[a]),
                        1 => self.room[a] != self.room[seed],
                        _ => true,
                    };
                    if admits && placed.insert(a) {
                        members.push(a);
                    }
                }
            }
            out.extend(members);
        }
        Ok(out)
    }

    fn other_negative(
        &self,
        rng: &mut Rng,
        own: usize,
        star_room: Option<usize>,
        taken: &[usize],
    ) -> Result<usize> {
        let pick = match star_room {
            Some(room) => {
                let avoid: Vec<usize> = (0..self.rooms.len()).filter(|&r| r != room).collect();
                self.draw_outside(rng, &avoid, taken)
            }
            None => {
                let anchor = taken[0];
                let mut avoid = taken.to_vec();
                avoid.extend_from_slice(&self.positives[anchor]);
                let others: Vec<usize> = (0..self.rooms.len()).filter(|&r| r != own).collect();
                self.draw_outside(rng, &others, &avoid)
            }
        };
        pick.ok_or_else(|| {
            Error::Invalid("stage 2: no cloud left for the other negative n*".into())
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Taps: the frozen encoder's outputs, computed once per cloud

/// One cloud's taps `F2`, `F4`, `F5` on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTaps {
    /// Rows (tokens) of each tap.
    pub rows: [usize; 3],
    /// Row-major values of each tap, `rows[i] x width_i`.
    pub data: [Vec<f32>; 3],
}

impl HostTaps {
    /// Upload as three `[rows, width]` tensors.
    pub fn upload(&self, gpu: &Gpu) -> Result<[Tensor; 3]> {
        let t = |i: usize| {
            let width = self.data[i].len() / self.rows[i].max(1);
            gpu.upload(&self.data[i], &[self.rows[i], width])
        };
        Ok([t(0)?, t(1)?, t(2)?])
    }

    /// A random share `keep` of each tap's rows (at least one row each, in their order): a
    /// cloud with parts of it missing, as the frozen encoder saw the whole of it.
    pub fn keep_rows(&self, keep: f32, rng: &mut Rng) -> HostTaps {
        let mut rows = self.rows;
        // Taps in order 0, 1, 2, so the draws do not depend on how the array is built.
        let data = std::array::from_fn(|i| {
            let n = self.rows[i];
            let kept = ((keep * n as f32).round() as usize).clamp(1, n.max(1));
            if n == 0 || kept == n {
                return self.data[i].clone();
            }
            let width = self.data[i].len() / n;
            rows[i] = kept;
            rng.sample_indices(n, kept)
                .into_iter()
                .flat_map(|r| self.data[i][r * width..(r + 1) * width].iter().copied())
                .collect()
        });
        HostTaps { rows, data }
    }

    /// Read device taps back.
    pub fn download(gpu: &Gpu, taps: &[Tensor; 3]) -> Result<HostTaps> {
        Ok(HostTaps {
            rows: [0, 1, 2].map(|i| taps[i].shape()[0]),
            data: [
                gpu.read(&taps[0])?,
                gpu.read(&taps[1])?,
                gpu.read(&taps[2])?,
            ],
        })
    }
}

/// The pyramid settings of a model: its grids, its point cap, and `limits`.
pub fn pyramid_config(cfg: &ModelConfig, limits: Limits, seed: u64) -> PyramidConfig {
    PyramidConfig {
        spec: cfg.pyramid.clone(),
        limits,
        max_points: Some(cfg.max_points),
        seed,
    }
}

/// Record the frozen encoder (inference mode) on one cloud and return its taps
/// `[F2, F4, F5]`. The pyramid is built (and its sizes read) before anything is recorded.
pub fn record_taps(
    r: &mut Recorder<'_>,
    encoder: &Kpfcnn,
    cloud: &Cloud,
    pyramid: &PyramidConfig,
) -> Result<[Tensor; 3]> {
    let gpu = r.gpu();
    let l0 = level0(gpu, std::slice::from_ref(cloud), pyramid)?;
    let pyr = build(gpu, &l0, pyramid)?;
    let features = input_features(gpu, &l0, encoder.config().in_features)?;
    let taps = encoder.forward_encoder(r, &pyr, &features, EncoderMode::Eval)?;
    Ok([taps.f2, taps.f4, taps.f5])
}

/// The taps of one data-set cloud read from disk, on the host. `index` seeds the point cap, so
/// a cloud is always subsampled the same way.
pub fn frame_taps(
    gpu: &Gpu,
    encoder: &Kpfcnn,
    path: &Path,
    pyramid: &PyramidConfig,
    index: usize,
) -> Result<HostTaps> {
    let cloud = read_ply(path, &ReadOptions::default())?;
    if cloud.is_empty() {
        return Err(Error::ply(path, "the cloud has no points"));
    }
    let cfg = PyramidConfig {
        seed: pyramid.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        ..pyramid.clone()
    };
    let mut r = gpu.recorder("stage 2 taps");
    let taps = record_taps(&mut r, encoder, &cloud, &cfg)?;
    r.submit()?;
    HostTaps::download(gpu, &taps)
}

/// The taps of every cloud of a split, filled on first use and kept for the whole run.
#[derive(Debug)]
pub struct TapCache {
    paths: Vec<PathBuf>,
    entries: Vec<Option<HostTaps>>,
    /// Stream of the cap's subsampling (train and val clouds draw differently).
    stream: u64,
}

impl TapCache {
    /// An empty cache for the clouds of `set`.
    pub fn new(set: &SceneSet, stream: u64) -> TapCache {
        TapCache {
            paths: set.frames.iter().map(|f| f.cloud.clone()).collect(),
            entries: vec![None; set.frames.len()],
            stream,
        }
    }

    /// Clouds of the split.
    pub fn len(&self) -> usize {
        self.paths.len()
    }

    /// Whether the split has no cloud.
    pub fn is_empty(&self) -> bool {
        self.paths.is_empty()
    }

    /// Clouds whose taps are cached.
    pub fn filled(&self) -> usize {
        self.entries.iter().filter(|e| e.is_some()).count()
    }

    /// The taps of cloud `i`, running the encoder the first time.
    pub fn get(
        &mut self,
        gpu: &Gpu,
        encoder: &Kpfcnn,
        pyramid: &PyramidConfig,
        i: usize,
    ) -> Result<&HostTaps> {
        if self.entries[i].is_none() {
            let index = (self.stream << 32) as usize ^ i;
            self.entries[i] = Some(frame_taps(gpu, encoder, &self.paths[i], pyramid, index)?);
        }
        Ok(self.entries[i].as_ref().expect("filled above"))
    }
}

/// The tap caches of a run's train and val splits and what made them (data, encoder file and
/// pyramid). Runs on the same stage-1 encoder and pyramid can hand them on
/// ([`run_sharing_taps`]): the demo trains two heads and runs the encoder once per cloud.
#[derive(Debug)]
pub struct SplitTaps {
    key: TapKey,
    train: TapCache,
    val: TapCache,
}

/// What the taps of a run depend on.
#[derive(Clone, Debug, PartialEq)]
struct TapKey {
    data: PathBuf,
    init: PathBuf,
    spec: crate::pyramid::PyramidSpec,
    limits: Limits,
    max_points: Option<usize>,
    seed: u64,
}

impl TapKey {
    fn of(opts: &Stage2Options, pyramid: &PyramidConfig) -> TapKey {
        TapKey {
            data: opts.data.clone(),
            init: opts.init.clone(),
            spec: pyramid.spec.clone(),
            limits: pyramid.limits,
            max_points: pyramid.max_points,
            seed: pyramid.seed,
        }
    }
}

impl SplitTaps {
    fn new(key: TapKey, train: &SceneSet, val: &SceneSet) -> SplitTaps {
        SplitTaps {
            key,
            train: TapCache::new(train, 0),
            val: TapCache::new(val, 1),
        }
    }

    /// Clouds whose taps are cached, train and val together.
    pub fn filled(&self) -> usize {
        self.train.filled() + self.val.filled()
    }
}

/// The whole model for inference (encoder in inference mode, head without dropout): cloud in,
/// descriptor out. `aegis extract` uses it.
#[derive(Debug)]
pub struct Embedder {
    encoder: Kpfcnn,
    head: Head,
    params: DeviceParams,
    pyramid: PyramidConfig,
    /// The fewest clouds a batch has had that did not fit one binding ([`usize::MAX`]: none
    /// yet): later batches of as many start in halves without trying.
    too_large_at: AtomicUsize,
}

impl Embedder {
    /// The model of `weights`: preset from the file's metadata (or `preset`), head variant from
    /// the metadata (or from which head keys it holds), limits from `limits`, else the
    /// metadata, else none.
    pub fn new(
        gpu: &Gpu,
        weights: &Weights,
        preset: Option<Preset>,
        limits: Limits,
    ) -> Result<Embedder> {
        let preset = Preset::of_weights(weights.meta.preset, preset)?;
        let attention = weights
            .meta
            .attention
            .unwrap_or_else(|| weights.get("TE_2.self_attn.in_proj_weight").is_some());
        let cfg = ModelConfig::new(preset)
            .with_attention(attention)
            .describing_with(weights)?;
        let head = Head::new(&cfg)?;
        if !head.keys().iter().any(|k| weights.get(&k.name).is_some()) {
            return Err(Error::Invalid(
                "the weights hold no place-recognition head (a stage-1 model, or an encoder \
                 alone): train one with aegis train --stage 2 --init on them"
                    .into(),
            ));
        }
        weights.check(Path::new("the weights"), &head.keys(), true)?;
        Ok(Embedder {
            encoder: Kpfcnn::new(gpu, &cfg, weights)?,
            params: DeviceParams::upload(gpu, weights, &head.keys())?,
            head,
            pyramid: pyramid_config(&cfg, limits.or(weights.meta.limits), 0),
            too_large_at: AtomicUsize::new(usize::MAX),
        })
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        self.head.config()
    }

    /// The neighbour limits the pyramids are built with (`None`: each pyramid's own largest
    /// neighbourhood, and no batching in [`Embedder::describe_batch`]).
    pub fn limits(&self) -> Limits {
        self.pyramid.limits
    }

    /// The descriptor of one cloud (`descriptor_dim` values, L2-normalised).
    pub fn describe(&self, gpu: &Gpu, cloud: &Cloud) -> Result<Vec<f32>> {
        if cloud.is_empty() {
            return Err(Error::Invalid("the cloud has no points".into()));
        }
        let mut r = gpu.recorder("describe");
        let taps = record_taps(&mut r, &self.encoder, cloud, &self.pyramid)?;
        let fwd = self.head.forward(
            &mut r,
            &self.params,
            [&taps[0], &taps[1], &taps[2]],
            Mode::Eval,
        )?;
        r.submit()?;
        gpu.read(&fwd.descriptor)
    }

    /// The descriptors of several clouds with one encoder pass, one head pass and one
    /// readback: the clouds share a pyramid (neighbours never cross clouds) and go through the
    /// head as one batch ([`Head::forward_batch`]). Each descriptor is bit for bit what [`describe`]
    /// gives for that cloud alone, whatever its batch-mates and its position: the point cap is
    /// drawn per cloud from the same stream as for a lone cloud.
    ///
    /// Batching needs fixed neighbour limits ([`Embedder::limits`]). Without them a pyramid's
    /// matrices are as wide as its largest conv neighbourhood and the pool rows are truncated
    /// at that width, so a cloud's pool neighbours would depend on its batch-mates; the clouds
    /// are then described one by one (same results, no batching).
    ///
    /// A batch one of whose tensors would pass the device's storage-binding limit (the encoder's
    /// weighted features of 32 clouds of 9,000 points in the `paper` preset) is described in
    /// halves, and those in halves while they do not fit, with the same results; later batches
    /// of that many clouds or more start in halves.
    ///
    /// An empty cloud fails the whole batch (leave empty clouds out beforehand).
    ///
    /// [`describe`]: Embedder::describe
    pub fn describe_batch(&self, gpu: &Gpu, clouds: &[Cloud]) -> Result<Vec<Vec<f32>>> {
        if clouds.is_empty() {
            return Ok(Vec::new());
        }
        if self.pyramid.limits.is_none() {
            return clouds.iter().map(|c| self.describe(gpu, c)).collect();
        }
        let halves = |clouds: &[Cloud]| -> Result<Vec<Vec<f32>>> {
            let (a, b) = clouds.split_at(clouds.len() / 2);
            let mut out = self.describe_batch(gpu, a)?;
            out.extend(self.describe_batch(gpu, b)?);
            Ok(out)
        };
        let n = clouds.len();
        if n > 1 && n >= self.too_large_at.load(Ordering::Relaxed) {
            return halves(clouds);
        }
        match self.describe_together(gpu, clouds) {
            // Caught while recording: nothing of the batch was submitted.
            Err(Error::TooLarge { .. }) if n > 1 => {
                self.too_large_at.fetch_min(n, Ordering::Relaxed);
                halves(clouds)
            }
            done => done,
        }
    }

    /// [`Embedder::describe_batch`] in one pyramid, one encoder pass and one head pass.
    fn describe_together(&self, gpu: &Gpu, clouds: &[Cloud]) -> Result<Vec<Vec<f32>>> {
        let l0 = level0_alone(gpu, clouds, &self.pyramid)?;
        let pyr = build(gpu, &l0, &self.pyramid)?;
        let features = input_features(gpu, &l0, self.encoder.config().in_features)?;
        let mut r = gpu.recorder("describe batch");
        let taps = self
            .encoder
            .forward_encoder(&mut r, &pyr, &features, EncoderMode::Eval)?;
        let dim = self.config().descriptor_dim;
        let rows: Vec<[usize; 3]> = (0..clouds.len())
            .map(|b| std::array::from_fn(|i| taps.lengths[i][b]))
            .collect();
        let fwd = self.head.forward_batch(
            &mut r,
            &self.params,
            [&taps.f2, &taps.f4, &taps.f5],
            &rows,
            Mode::Eval,
        )?;
        r.submit()?;
        let flat: Vec<f32> = gpu.read(&fwd.descriptor)?;
        Ok(flat.chunks_exact(dim).map(<[f32]>::to_vec).collect())
    }
}

/// Level-0 clouds of a batch, each capped exactly as [`level0`] caps a batch of one (the cap's
/// stream forked by position 0), so a cloud is subsampled the same way in any batch and at any
/// position; the grid subsampling still runs once for the whole batch.
fn level0_alone(gpu: &Gpu, clouds: &[Cloud], pyramid: &PyramidConfig) -> Result<Vec<Cloud>> {
    let uncapped = PyramidConfig {
        max_points: None,
        ..pyramid.clone()
    };
    let sub = level0(gpu, clouds, &uncapped)?;
    Ok(match pyramid.max_points {
        Some(cap) => sub
            .iter()
            .map(|c| crate::ops::pyramid::cap_points(c, cap, &mut Rng::new(pyramid.seed).fork(0)))
            .collect(),
        None => sub,
    })
}

// ---------------------------------------------------------------------------------------------
// Training

/// Settings of a stage-2 run (`aegis train --stage 2`).
#[derive(Clone, Debug)]
pub struct Stage2Options {
    /// ScanNetPR root (train split for tuples, val split for the recall).
    pub data: PathBuf,
    /// Stage-1 weights: the encoder (required) and, if present and of the right variant, a head
    /// to start from (otherwise the head is initialised from `seed`).
    pub init: PathBuf,
    /// Model preset.
    pub preset: Preset,
    /// The attention head (`false`: the "w/o attention" ablation).
    pub attention: bool,
    /// Run folder: `log.jsonl`, `model.safetensors`, `checkpoint.safetensors`.
    pub out: PathBuf,
    /// Epochs in all (a resumed run continues up to this many).
    pub epochs: usize,
    /// Continue from `out/checkpoint.safetensors`.
    pub resume: bool,
    /// Seed of the head's initialisation, the tuples and the dropout masks.
    pub seed: u64,
    /// Adam learning rate of the first epoch.
    pub lr: f64,
    /// L2 weight decay added to the gradient.
    pub weight_decay: f64,
    /// Learning-rate factor per epoch.
    pub lr_decay: f64,
    /// Rule for the other negative.
    pub other_negative: OtherNegative,
    /// Tuples per epoch at most (`None`: one per anchor).
    pub max_tuples: Option<usize>,
    /// Neighbour limits (`None`: the weights' metadata, then the data set's calibration).
    pub limits: Limits,
    /// Points per cloud at most (`None`: the preset's cap); kept in the model's metadata.
    pub max_points: Option<usize>,
    /// Also write the checkpoint every this many steps inside an epoch (`None`: at epoch
    /// ends only).
    pub checkpoint_every: Option<u64>,
    /// Evaluate the untrained head on the val split before the first epoch.
    pub validate_initial: bool,
    /// Start NetVLAD from k-means centres of the untrained head's tokens on a sample of
    /// training clouds ([`crate::train::vlad_init`]) instead of the reference's random
    /// centres; applies to a fresh head (not to one taken from the init file, nor on resume).
    pub netvlad_kmeans: bool,
    /// Hard-negative mining: this many of each tuple's other-room negatives are the anchor's
    /// nearest training clouds under the head as it stood at the start of the epoch (its
    /// descriptors of the whole training split are computed then; [`Mining`]); 0: every
    /// negative drawn at random, as SPEC.md 5. With `tuple_batch` > 1 the batches gather
    /// anchors near one another and the mined negatives are the batch's nearest clouds
    /// ([`TupleSampler::mined_batches`]).
    pub hard_negatives: usize,
    /// Tuples per step. 1 (the paper's): each step is one tuple of 10 clouds drawn from the
    /// whole split. B > 1: each step is B anchors whose tuples draw their other-room negatives
    /// and `n*` from one another's clouds ([`TupleSampler::shared_batch`]) and whose mean loss
    /// the step follows: about 4 head passes a tuple instead of 10.
    pub tuple_batch: usize,
    /// Share of each tap's tokens a cloud keeps in a training step, drawn anew at every step
    /// ([`HostTaps::keep_rows`]); 1 (the paper's): all. An augmentation the frozen encoder's
    /// cached taps allow for free (a keyframe with parts missing), and the attention's cost
    /// falls with the square of it.
    pub token_keep: f32,
    /// The loss: SPEC.md 5's lazy quadruplet loss, or PointNetVLAD's mean over the negatives.
    pub loss: Quadruplet,
    /// Show a progress bar.
    pub progress: bool,
}

/// Epochs of a stage-2 run that does not say: the paper's "about 20" (SPEC.md 5).
pub const DEFAULT_EPOCHS: usize = 20;

impl Stage2Options {
    /// SPEC.md 5's settings for `data`, `init` and `out`: 20 epochs, Adam lr 1e-4, decay 1e-3,
    /// lr x 0.9 per epoch, the paper's other negative, the `paper` preset with attention.
    pub fn new(data: PathBuf, init: PathBuf, out: PathBuf) -> Stage2Options {
        Stage2Options {
            data,
            init,
            preset: Preset::Paper,
            attention: true,
            out,
            epochs: DEFAULT_EPOCHS,
            resume: false,
            seed: 0,
            lr: 1e-4,
            weight_decay: 1e-3,
            lr_decay: 0.9,
            other_negative: OtherNegative::Paper,
            max_tuples: None,
            limits: None,
            max_points: None,
            checkpoint_every: None,
            validate_initial: true,
            netvlad_kmeans: false,
            hard_negatives: 0,
            tuple_batch: 1,
            token_keep: 1.0,
            loss: Quadruplet::Lazy,
            progress: true,
        }
    }

    /// The settings' own consistency, before any data is read: a batch of at least one tuple,
    /// a token share in (0, 1], no more mined negatives than a tuple holds, a positive cap.
    pub fn check(&self) -> Result<()> {
        if self.tuple_batch == 0 {
            return Err(Error::Invalid(
                "stage 2: --tuple-batch must be at least 1".into(),
            ));
        }
        if !(self.token_keep > 0.0 && self.token_keep <= 1.0) {
            return Err(Error::Invalid(format!(
                "stage 2: --token-keep must be in (0, 1], got {}",
                self.token_keep
            )));
        }
        if self.hard_negatives > NEGATIVES {
            return Err(Error::Invalid(format!(
                "stage 2: --hard-negatives {} is more than a tuple's {NEGATIVES} negatives",
                self.hard_negatives
            )));
        }
        if self.max_points == Some(0) {
            return Err(Error::Invalid(
                "stage 2: --max-points (the point cap) must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// One epoch's record (also one line of `log.jsonl`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochLog {
    /// 1-based epoch (0: the untrained model, with no loss).
    pub epoch: usize,
    /// Mean tuple loss of the epoch.
    pub loss: Option<f64>,
    /// Recall@1 (%) on the val split after the epoch.
    pub val_recall1: f64,
    /// Wall-clock seconds of the epoch (training and validation).
    pub seconds: f64,
    /// Tuples trained.
    pub tuples: usize,
    /// Learning rate of the epoch.
    pub lr: f64,
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct Stage2Report {
    /// Every epoch of `log.jsonl`, the untrained line (epoch 0) included when there is one.
    pub epochs: Vec<EpochLog>,
    /// The trained model (encoder + head).
    pub model: PathBuf,
}

const EXTRA_POSITION: &str = "stage2.position";
const EXTRA_LOSS_SUM: &str = "stage2.loss_sum";
const EXTRA_SECONDS: &str = "stage2.seconds";
const EXTRA_HARD: &str = "stage2.hard_negatives";
const EXTRA_TUPLE_BATCH: &str = "stage2.tuple_batch";
const EXTRA_TOKEN_KEEP: &str = "stage2.token_keep";
const EXTRA_LOSS: &str = "stage2.loss";
/// Metadata key of a stage-2 run's seed, in its checkpoints and its model: what draws its
/// tuples, caps and dropout, and the head's values when the init file holds none
/// (`aegis.seed` stays the init file's).
pub const STAGE2_SEED: &str = "stage2.seed";
/// Optimiser-state name of the mining descriptors of a checkpoint written inside an epoch.
const MINING_TENSOR: &str = "stage2.mining.descriptors";

/// The frozen encoder, the head and its parameters, and the caches of both splits.
struct Trainer<'g> {
    gpu: &'g Gpu,
    cfg: ModelConfig,
    encoder: Kpfcnn,
    head: Head,
    params: DeviceParams,
    pyramid: PyramidConfig,
    val: SceneSet,
    taps: SplitTaps,
    seed: u64,
    /// What else the run's checkpoints record and a resume must match ([`run_key`]).
    run_key: Vec<(&'static str, String)>,
    /// [`Stage2Options::hard_negatives`].
    hard_negatives: usize,
    /// [`Stage2Options::tuple_batch`].
    tuple_batch: usize,
    /// [`Stage2Options::token_keep`].
    token_keep: f32,
    /// [`Stage2Options::loss`].
    loss: Quadruplet,
}

/// The dropout seed of global step `step` (all its clouds go through the head as one batch).
fn dropout_seed(seed: u64, step: u64) -> u32 {
    let mut rng = Rng::new(seed ^ 0xD509_0A75).fork(step);
    rng.next_u64() as u32
}

/// Mixed into the run's seed for the tokens each step keeps ([`Stage2Options::token_keep`]).
const TOKEN_STREAM: u64 = 0x746f_6b65_6e73_2121;

impl<'g> Trainer<'g> {
    /// The cached taps of training clouds `clouds` on the device, each keeping the step's
    /// draw of its tokens (by the global step and its place in the step, so a resumed run
    /// draws the same).
    fn step_taps(&mut self, clouds: &[usize], step: u64) -> Result<Vec<[Tensor; 3]>> {
        let gpu = self.gpu;
        let draws = Rng::new(self.seed ^ TOKEN_STREAM).fork(step);
        let mut uploads = Vec::with_capacity(clouds.len());
        for (i, &f) in clouds.iter().enumerate() {
            let taps = self.taps.train.get(gpu, &self.encoder, &self.pyramid, f)?;
            uploads.push(if self.token_keep < 1.0 {
                taps.keep_rows(self.token_keep, &mut draws.fork(i as u64))
                    .upload(gpu)?
            } else {
                taps.upload(gpu)?
            });
        }
        Ok(uploads)
    }

    /// One training step on `tuple` (taps from the cache); returns the loss.
    fn step(&mut self, tuple: &Tuple, step: u64, adam: &AdamConfig) -> Result<f32> {
        let gpu = self.gpu;
        let uploads = self.step_taps(tuple, step)?;
        train_step(
            gpu,
            &self.head,
            &mut self.params,
            &uploads,
            dropout_seed(self.seed, step),
            Update {
                step,
                adam,
                loss: self.loss,
            },
        )
    }

    /// One training step on a shared batch (taps from the cache); returns the mean loss.
    fn step_shared(&mut self, batch: &SharedBatch, step: u64, adam: &AdamConfig) -> Result<f32> {
        let gpu = self.gpu;
        let uploads = self.step_taps(&batch.clouds, step)?;
        train_step_shared(
            gpu,
            &self.head,
            &mut self.params,
            &uploads,
            dropout_seed(self.seed, step),
            &batch.tuples,
            Update {
                step,
                adam,
                loss: self.loss,
            },
        )
    }

    /// Descriptors of every cloud of the val split (`val`) or the training split (inference
    /// mode), row-major.
    fn descriptors(&mut self, val: bool, bar: &indicatif::ProgressBar) -> Result<Vec<f32>> {
        const CHUNK: usize = 32;
        let gpu = self.gpu;
        let dim = self.cfg.descriptor_dim;
        let cache = if val {
            &mut self.taps.val
        } else {
            &mut self.taps.train
        };
        let n = cache.len();
        let mut out = Vec::with_capacity(n * dim);
        for start in (0..n).step_by(CHUNK) {
            let rows = CHUNK.min(n - start);
            let mut uploads = Vec::with_capacity(rows);
            for i in start..start + rows {
                uploads.push(
                    cache
                        .get(gpu, &self.encoder, &self.pyramid, i)?
                        .upload(gpu)?,
                );
            }
            let mut r = gpu.recorder("stage 2 descriptors");
            let (t, lengths) = stack_taps(&mut r, &uploads)?;
            let fwd = self.head.forward_batch(
                &mut r,
                &self.params,
                [&t[0], &t[1], &t[2]],
                &lengths,
                Mode::Eval,
            )?;
            r.submit()?;
            out.extend(gpu.read::<f32>(&fwd.descriptor)?);
            bar.inc(rows as u64);
        }
        Ok(out)
    }

    /// Replace the NetVLAD centres and assignment of `head` (the head's current values) by the
    /// k-means initialisation of [`crate::train::vlad_init`], from the inference-mode tokens of
    /// up to [`VLAD_INIT_CLOUDS`] training clouds spread over the `frames` of the split;
    /// returns alpha.
    fn kmeans_netvlad(&mut self, head: &mut Weights, frames: usize, seed: u64) -> Result<f64> {
        let gpu = self.gpu;
        let d = self.cfg.head_width;
        let k = self.cfg.clusters;
        let take = frames.min(VLAD_INIT_CLOUDS);
        let mut tokens = Vec::new();
        for j in 0..take {
            let f = j * frames / take;
            let t = self
                .taps
                .train
                .get(gpu, &self.encoder, &self.pyramid, f)?
                .upload(gpu)?;
            let mut r = gpu.recorder("NetVLAD k-means tokens");
            let fwd = self
                .head
                .forward(&mut r, &self.params, [&t[0], &t[1], &t[2]], Mode::Eval)?;
            r.submit()?;
            for t in fwd.tokens() {
                tokens.extend(gpu.read::<f32>(t)?);
            }
        }
        let n = tokens.len() / d;
        if n == 0 {
            return Err(Error::Invalid(
                "NetVLAD k-means initialisation: the training clouds gave no tokens".into(),
            ));
        }
        let sample: Vec<f32> = if n > VLAD_INIT_TOKENS {
            (0..VLAD_INIT_TOKENS)
                .flat_map(|i| {
                    let row = i * n / VLAD_INIT_TOKENS;
                    tokens[row * d..(row + 1) * d].iter().copied()
                })
                .collect()
        } else {
            tokens
        };
        let mut rng = Rng::new(seed ^ 0x7A1D_C3E5);
        let centres = vlad_init::kmeans(&sample, d, k, VLAD_INIT_ITERATIONS, &mut rng);
        let (cc, weight, bias, alpha) = vlad_init::netvlad_parameters(&sample, &centres, d);
        for (name, data) in [
            ("vlad_layer.cluster_centers", cc),
            ("vlad_layer.FC_1.weight", weight),
            ("vlad_layer.FC_1.bias", bias),
        ] {
            let p = head.get_mut(name).ok_or_else(|| {
                Error::Invalid(format!(
                    "NetVLAD k-means initialisation: no {name} in the head"
                ))
            })?;
            if p.data.len() != data.len() {
                return Err(Error::Invalid(format!(
                    "NetVLAD k-means initialisation: {name} holds {} values, not {}",
                    p.data.len(),
                    data.len()
                )));
            }
            p.data = data;
        }
        Ok(alpha)
    }

    /// Recall@1 (%) of the current head on the val split.
    fn validate(&mut self, progress: bool) -> Result<f64> {
        let bar = bar(self.val.frames.len(), "validation", progress);
        let desc = self.descriptors(true, &bar)?;
        bar.finish_and_clear();
        finite_descriptors(&desc, self.cfg.descriptor_dim, "validation")?;
        let recall = evaluate(&self.val.keyframes(), &desc, self.cfg.descriptor_dim)?;
        Ok(recall.recall[0])
    }

    /// The whole model: the init file's KP-FCNN tensors and the trained head.
    fn model_weights(&self, init: &Weights) -> Result<Weights> {
        let head = self.head.keys();
        let mut w = Weights::new();
        // A checkpoint given as --init brings its optimiser state and position too: not
        // part of a model.
        for (name, p) in init.iter() {
            if !head.iter().any(|k| k.name == name)
                && !is_head_name(name)
                && !name.starts_with(super::OPTIMIZER_PREFIX)
            {
                w.insert(name, p.shape.clone(), p.data.clone())?;
            }
        }
        for (name, v) in init.counters() {
            w.set_counter(name, v);
        }
        let mut trained = Weights::new();
        self.params.download(self.gpu, &mut trained)?;
        w.extend(trained)?;
        w.meta = init.meta.clone();
        w.meta
            .extra
            .retain(|k, _| !k.starts_with(super::CHECKPOINT_META_PREFIX));
        w.meta.preset = Some(self.cfg.preset);
        w.meta.attention = Some(self.cfg.attention);
        w.meta.limits = self.pyramid.limits.or(init.meta.limits);
        w.meta
            .extra
            .insert(STAGE2_SEED.into(), self.seed.to_string());
        // Always this run's cap: an --init file's own (or none) would describe clouds at
        // another one.
        w.meta.max_points = Some(self.cfg.max_points);
        Ok(w)
    }

    /// The head, its Adam state and where the run stands; `mining`, the epoch's mining
    /// descriptors, when the checkpoint falls inside an epoch that mines.
    fn checkpoint(&self, at: &Position, rng: &Rng, mining: Option<&Mining>) -> Result<Checkpoint> {
        let mut model = Weights::new();
        self.params.download(self.gpu, &mut model)?;
        model.meta.preset = Some(self.cfg.preset);
        model.meta.attention = Some(self.cfg.attention);
        let mut optimizer = Weights::new();
        self.params.download_state(self.gpu, &mut optimizer)?;
        if let Some(m) = mining {
            let rows = m.descriptors.len() / m.dim.max(1);
            optimizer.insert(MINING_TENSOR, vec![rows, m.dim], m.descriptors.clone())?;
        }
        let extra = [
            (EXTRA_POSITION, at.position.to_string()),
            (EXTRA_LOSS_SUM, format!("{:e}", at.loss_sum)),
            (EXTRA_SECONDS, format!("{:e}", at.seconds)),
            (EXTRA_HARD, self.hard_negatives.to_string()),
            (EXTRA_TUPLE_BATCH, self.tuple_batch.to_string()),
            (EXTRA_TOKEN_KEEP, self.token_keep.to_string()),
            (EXTRA_LOSS, self.loss.name().to_string()),
            (STAGE2_SEED, self.seed.to_string()),
        ];
        Ok(Checkpoint {
            model,
            optimizer,
            epoch: at.epoch as u64,
            step: at.step,
            rng: rng.state(),
            extra: extra
                .into_iter()
                .chain(self.run_key.iter().map(|(k, v)| (*k, v.clone())))
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        })
    }
}

/// Where a run stands: completed epochs, steps in all, and inside the current epoch the tuples
/// done, their summed loss and the seconds spent.
#[derive(Clone, Debug, Default, PartialEq)]
struct Position {
    epoch: usize,
    step: u64,
    position: usize,
    loss_sum: f64,
    seconds: f64,
}

impl Position {
    fn of(c: &Checkpoint) -> Result<Position> {
        let num = |k: &str| -> Result<f64> {
            c.extra
                .get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| Error::Invalid(format!("stage 2 checkpoint without {k}")))
        };
        Ok(Position {
            epoch: c.epoch as usize,
            step: c.step,
            position: num(EXTRA_POSITION)? as usize,
            loss_sum: num(EXTRA_LOSS_SUM)?,
            seconds: num(EXTRA_SECONDS)?,
        })
    }
}

/// What a training step does after the head's forward pass: the loss it follows, then Adam
/// step `step` (1-based) with `adam`'s settings.
#[derive(Clone, Copy, Debug)]
pub struct Update<'a> {
    /// Adam step, 1-based.
    pub step: u64,
    /// Learning rate and weight decay.
    pub adam: &'a AdamConfig,
    /// The tuple loss.
    pub loss: Quadruplet,
}

impl<'a> Update<'a> {
    /// Adam step `step` on SPEC.md 5's lazy quadruplet loss.
    pub fn lazy(step: u64, adam: &'a AdamConfig) -> Update<'a> {
        Update {
            step,
            adam,
            loss: Quadruplet::Lazy,
        }
    }
}

/// One stage-2 step on the taps of one tuple's clouds (anchor, positives, negatives, `n*`):
/// the head forward of the tuple as one batch (training mode, dropout seeded by `seed`), the
/// tuple loss, the backward and the Adam step of `update`, all in one submission. Returns the
/// loss.
pub fn train_step(
    gpu: &Gpu,
    head: &Head,
    params: &mut DeviceParams,
    taps: &[[Tensor; 3]],
    seed: u32,
    update: Update<'_>,
) -> Result<f32> {
    if taps.len() != TUPLE {
        return Err(Error::Invalid(format!(
            "stage 2: a tuple has {TUPLE} clouds, got {}",
            taps.len()
        )));
    }
    let tuple: [usize; TUPLE] = std::array::from_fn(|slot| slot);
    train_step_shared(gpu, head, params, taps, seed, &[tuple], update)
}

/// Taps of several clouds stacked along the rows, as [`Head::forward_batch`] takes them, and
/// each cloud's rows.
fn stack_taps(
    r: &mut Recorder<'_>,
    taps: &[[Tensor; 3]],
) -> Result<([Tensor; 3], Vec<[usize; 3]>)> {
    let rows: Vec<[usize; 3]> = taps
        .iter()
        .map(|t| {
            t.each_ref()
                .map(|x| x.shape().first().copied().unwrap_or(0))
        })
        .collect();
    let mut stacked = Vec::with_capacity(3);
    for i in 0..3 {
        let width = taps[0][i].shape().get(1).copied().unwrap_or(0);
        let n: usize = rows.iter().map(|r| r[i]).sum();
        let t = r.gpu().empty(&[n, width], DType::F32)?;
        let parts: Vec<&Tensor> = taps.iter().map(|c| &c[i]).collect();
        concat_rows(r, &parts, &t)?;
        stacked.push(t);
    }
    let stacked: [Tensor; 3] = stacked
        .try_into()
        .map_err(|_| Error::Invalid("stage 2: three taps expected".into()))?;
    Ok((stacked, rows))
}

/// One stage-2 step on tuples that share clouds ([`SharedBatch`]): `tuples` index `taps` (one
/// entry per distinct cloud). The head runs forward and backward once over all the clouds as
/// one batch ([`Head::forward_batch`], dropout seeded by `seed`); a cloud's descriptor
/// gradient is the sum of what every tuple holding it contributes, each tuple's loss weighted
/// by 1 / `tuples.len()`, so the step follows the mean tuple loss. Then the Adam step of
/// `update`; all in one submission. Returns the mean loss.
pub fn train_step_shared(
    gpu: &Gpu,
    head: &Head,
    params: &mut DeviceParams,
    taps: &[[Tensor; 3]],
    seed: u32,
    tuples: &[[usize; TUPLE]],
    update: Update<'_>,
) -> Result<f32> {
    if taps.is_empty() || tuples.is_empty() {
        return Err(Error::Invalid(format!(
            "stage 2: {} clouds and {} tuples",
            taps.len(),
            tuples.len()
        )));
    }
    if let Some(c) = tuples.iter().flatten().find(|&&c| c >= taps.len()) {
        return Err(Error::Invalid(format!(
            "stage 2: a tuple names cloud {c} of a batch of {}",
            taps.len()
        )));
    }
    let dim = head.config().descriptor_dim;
    let mut r = gpu.recorder("stage 2 step");
    params.zero_grads(&mut r)?;
    let (stacked, rows) = stack_taps(&mut r, taps)?;
    let mode = Mode::Train { seed };
    let fwd = head.forward_batch(
        &mut r,
        params,
        [&stacked[0], &stacked[1], &stacked[2]],
        &rows,
        mode,
    )?;
    let losses = gpu.empty(&[tuples.len()], DType::F32)?;
    let mut grads: Vec<Option<Tensor>> = (0..taps.len()).map(|_| None).collect();
    let scale = 1.0 / tuples.len() as f32;
    for (k, tuple) in tuples.iter().enumerate() {
        let desc = gpu.empty(&[TUPLE, dim], DType::F32)?;
        for (slot, &c) in tuple.iter().enumerate() {
            r.copy(&fwd.descriptor, c * dim, &desc, slot * dim, dim)?;
        }
        let loss = gpu.empty(&[1], DType::F32)?;
        let grad = gpu.empty(&[TUPLE, dim], DType::F32)?;
        let shape = TupleShape::PAPER;
        quadruplet(&mut r, &desc, shape, update.loss, &loss, &grad, scale)?;
        r.copy(&loss, 0, &losses, k, 1)?;
        for (slot, &c) in tuple.iter().enumerate() {
            let d = gpu.empty(&[1, dim], DType::F32)?;
            r.copy(&grad, slot * dim, &d, 0, dim)?;
            match &grads[c] {
                Some(sum) => axpy(&mut r, 1.0, &d, sum)?,
                None => grads[c] = Some(d),
            }
        }
    }
    // A cloud no tuple holds contributes nothing: its gradient row stays 0.
    let d_desc = gpu.zeros(&[taps.len(), dim], DType::F32)?;
    for (c, g) in grads.iter().enumerate() {
        if let Some(g) = g {
            r.copy(g, 0, &d_desc, c * dim, dim)?;
        }
    }
    head.backward(&mut r, params, &fwd, &d_desc)?;
    params.adam(&mut r, update.adam, update.step)?;
    r.submit()?;
    let losses = gpu.read::<f32>(&losses)?;
    Ok(losses.iter().sum::<f32>() / losses.len() as f32)
}

/// A head tensor of either variant (dropped from the init file: the trained head replaces it).
fn is_head_name(name: &str) -> bool {
    ["TE_", "TE.", "vlad_layer.", "FC_2.", "FC_4."]
        .iter()
        .any(|p| name.starts_with(p))
}

fn bar(len: usize, what: &str, show: bool) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(len as u64);
    let style = indicatif::ProgressStyle::with_template(
        "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})",
    )
    .map(|s| s.progress_chars("=> "))
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    b.set_style(style);
    b.set_prefix(what.to_string());
    b
}

/// The head's starting values: the init file's, when it holds this variant's head (`true`),
/// else fresh (`false`).
fn initial_head(init: &Weights, cfg: &ModelConfig, seed: u64) -> (Weights, bool) {
    let keys = head_keys(cfg);
    if init.check(Path::new("init"), &keys, true).is_ok() {
        let mut w = Weights::new();
        for k in &keys {
            if let Some(p) = init.get(&k.name) {
                w.insert(&k.name, p.shape.clone(), p.data.clone())
                    .expect("checked shape");
            }
        }
        return (w, true);
    }
    (init_weights(&keys, seed), false)
}

/// Training clouds whose tokens the k-means NetVLAD initialisation clusters at most.
pub const VLAD_INIT_CLOUDS: usize = 32;
/// Tokens it clusters at most (an even sample of those clouds' tokens).
pub const VLAD_INIT_TOKENS: usize = 16384;
/// Lloyd iterations of that k-means.
const VLAD_INIT_ITERATIONS: usize = 30;

/// Neighbour limits: --limits; else the --init file's, when they were measured at this run's
/// point cap `cap` (or the file does not say at which); else the calibration beside the data
/// made at this cap; else one measured now on the training clouds at this cap and saved
/// beside the data (as stage 1 does), so the model carries limits and describes clouds in
/// batches. Limits measured at another cap would truncate far more (or fewer) neighbourhoods
/// than calibrated, so they are not reused.
fn resolve_limits(gpu: &Gpu, opts: &Stage2Options, init: &Weights, cap: usize) -> Result<Limits> {
    if opts.limits.is_some() {
        return Ok(opts.limits);
    }
    match (init.meta.limits, init.meta.max_points) {
        (Some(l), None) => return Ok(Some(l)),
        (Some(l), Some(c)) if c == cap => return Ok(Some(l)),
        (Some(_), Some(c)) => eprintln!(
            "note: the neighbour limits of {} were measured with a cap of {c} points, this \
             run has {cap}: they are not used",
            opts.init.display()
        ),
        (None, _) => match Calibration::load(&opts.data)? {
            Some(c) if c.max_points == Some(cap) => return Ok(Some(c.limits)),
            // None beside the data, or one of another cap: measured now, as stage 1 does.
            _ => {}
        },
    }
    let train = super::batch::Dataset::open(&opts.data, Split::Train)?;
    super::stage1::resolve_limits(gpu, &opts.data, &train, None, None, Some(cap), opts.seed)
        .map(Some)
}

fn append_log(run: &RunDir, line: &EpochLog) -> Result<()> {
    let value = serde_json::to_value(line).map_err(|e| Error::Invalid(e.to_string()))?;
    run.append_log(&value)
}

/// The log lines of epochs up to `done`; a resumed run drops any line past its checkpoint.
fn resumed_log(run: &RunDir, done: usize) -> Result<Vec<EpochLog>> {
    let covered = |v: &serde_json::Value| v["epoch"].as_u64().is_some_and(|e| e as usize <= done);
    run.retain_log(covered)?;
    Ok(run
        .read_log()?
        .into_iter()
        .filter_map(|v| serde_json::from_value(v).ok())
        .collect())
}

/// The model configuration of a run: the preset, the head variant and the point cap.
fn run_config(opts: &Stage2Options) -> ModelConfig {
    let mut cfg = ModelConfig::new(opts.preset).with_attention(opts.attention);
    if let Some(cap) = opts.max_points {
        cfg.max_points = cap;
    }
    cfg
}

/// What a stage-2 checkpoint records of its run besides the settings [`check_resumable`] always
/// checked, each with the name a mismatch is told by: the learning rate, the point cap, the
/// tuples an epoch, the rule for the other negative, the training clouds (a fingerprint of
/// their ids) and the encoder (a fingerprint of the --init file's encoder tensors).
/// Checkpoints from before these were kept are not checked for them.
fn run_key(
    opts: &Stage2Options,
    cfg: &ModelConfig,
    train: &SceneSet,
    init: &Weights,
) -> Vec<(&'static str, String)> {
    let ids: Vec<String> = train.frames.iter().map(crate::data::Frame::id).collect();
    // FNV-1a over the encoder's values, in key order.
    let mut hash = crate::fnv::Fnv::new();
    for key in crate::model::encoder_keys(cfg) {
        for v in init.get(&key.name).map_or(&[][..], |p| &p.data[..]) {
            hash.write(&v.to_le_bytes());
        }
    }
    let hash = hash.finish();
    vec![
        ("stage2.lr", opts.lr.to_string()),
        ("stage2.max_points", cfg.max_points.to_string()),
        (
            "stage2.max_tuples",
            opts.max_tuples.map_or("all".into(), |t| t.to_string()),
        ),
        (
            "stage2.other_negative",
            format!("{:?}", opts.other_negative).to_lowercase(),
        ),
        (
            "stage2.data",
            super::fingerprint(ids.iter().map(String::as_str)),
        ),
        ("stage2.init", format!("encoder #{hash:016x}")),
    ]
}

/// How a mismatch of a [`run_key`] entry is told.
fn run_key_name(key: &str) -> &str {
    match key {
        "stage2.lr" => "--lr",
        "stage2.max_points" => "--max-points",
        "stage2.max_tuples" => "--max-tuples",
        "stage2.other_negative" => "--other-negative",
        "stage2.data" => "training clouds",
        "stage2.init" => "the --init file's",
        other => other,
    }
}

/// Refuses to resume from `c` (the checkpoint at `path`) a run other than the one `opts` asks
/// for: a stage-1 checkpoint, another preset or head, another seed, or other settings that
/// decide the tuples and the steps (`key`: [`run_key`]).
fn check_resumable(
    path: &Path,
    c: &Checkpoint,
    opts: &Stage2Options,
    key: &[(&'static str, String)],
) -> Result<()> {
    if !c.extra.contains_key(EXTRA_POSITION) {
        return Err(Error::checkpoint(
            path,
            "it is not a stage-2 checkpoint (a stage-1 run's?): resume that run with \
             --stage 1, or give stage 2 another --out",
        ));
    }
    let mut problems = super::preset_problems(c, opts.preset);
    let head = |attention: bool| if attention { "with" } else { "without" };
    if let Some(a) = c.model.meta.attention.filter(|a| *a != opts.attention) {
        problems.push(format!(
            "the head {} attention (asked: {})",
            head(a),
            head(opts.attention)
        ));
    }
    // Checkpoints from before the seed was kept are not checked for it.
    if let Some(seed) = c
        .extra
        .get(STAGE2_SEED)
        .filter(|s| **s != opts.seed.to_string())
    {
        problems.push(format!("seed {seed} (asked: {})", opts.seed));
    }
    // Checkpoints from before mining drew every negative at random, those from before
    // shared batches trained one tuple a step, those from before token keeping kept
    // every token, and those from before `--loss` followed the lazy loss.
    let setting = [
        (
            EXTRA_HARD,
            "0",
            "--hard-negatives",
            opts.hard_negatives.to_string(),
        ),
        (
            EXTRA_TUPLE_BATCH,
            "1",
            "--tuple-batch",
            opts.tuple_batch.to_string(),
        ),
        (
            EXTRA_TOKEN_KEEP,
            "1",
            "--token-keep",
            opts.token_keep.to_string(),
        ),
        (EXTRA_LOSS, "lazy", "--loss", opts.loss.name().to_string()),
    ];
    for (key, before, flag, value) in setting {
        let written = c.extra.get(key).map_or(before, String::as_str);
        if written != value {
            problems.push(format!("{flag} {written} (asked: {value})"));
        }
    }
    problems.extend(super::key_problems(c, key, run_key_name));
    super::same_run(path, &problems)
}

/// Trains the head (SPEC.md 5) and writes the run folder; see the module docs.
pub fn run(gpu: &Gpu, opts: &Stage2Options) -> Result<Stage2Report> {
    run_sharing_taps(gpu, opts, &mut None)
}

/// [`run`], taking the tap caches from `taps` when an earlier run on the same data, encoder
/// file and pyramid left them there (else starting empty ones), and leaving this run's caches
/// in `taps` for the next.
pub fn run_sharing_taps(
    gpu: &Gpu,
    opts: &Stage2Options,
    taps: &mut Option<SplitTaps>,
) -> Result<Stage2Report> {
    opts.check()?;
    let run = RunDir::start(&opts.out, opts.resume)?;
    let init = Weights::load(&opts.init)?;
    // A no-colour encoder (input [1]) is told by its first convolution's shape.
    let cfg = run_config(opts)
        .with_input_of(&init)
        .map_err(|e| Error::checkpoint(&opts.init, e.to_string()))?;
    // The encoder's tensors must be in the --init file: an error that names it, not "the
    // weights" of the model built from it.
    init.check(&opts.init, &crate::model::encoder_keys(&cfg), true)?;
    let dataset = ScanNetPR::open(&opts.data)?;
    let train = dataset.load_split(Split::Train)?;
    let val = dataset.load_split(Split::Val)?;
    if crate::eval::build_database(&val.keyframes())
        .queries
        .is_empty()
    {
        eprintln!(
            "note: the val split of {} has no queries: each epoch's val recall@1 is 0 and \
             says nothing of the head",
            opts.data.display()
        );
    }
    let sampler = TupleSampler::new(&train, opts.other_negative)?;
    let head = Head::new(&cfg)?;
    let limits = resolve_limits(gpu, opts, &init, cfg.max_points)?;
    let pyramid = pyramid_config(&cfg, limits, opts.seed);
    let key = TapKey::of(opts, &pyramid);
    let split_taps = match taps.take() {
        Some(t) if t.key == key => t,
        _ => SplitTaps::new(key, &train, &val),
    };
    let (head_weights, head_from_init) = initial_head(&init, &cfg, opts.seed);
    let run_key = run_key(opts, &cfg, &train, &init);
    let mut trainer = Trainer {
        gpu,
        encoder: Kpfcnn::new(gpu, &cfg, &init)?,
        params: DeviceParams::upload(gpu, &head_weights, &head.keys())?,
        head,
        pyramid,
        taps: split_taps,
        val,
        cfg,
        seed: opts.seed,
        run_key,
        hard_negatives: opts.hard_negatives,
        tuple_batch: opts.tuple_batch,
        token_keep: opts.token_keep,
        loss: opts.loss,
    };
    let mut at = Position::default();
    let mut resumed = None;
    let mut log = Vec::new();
    if opts.resume && run.checkpoint_path().exists() {
        let c = Checkpoint::load(&run.checkpoint_path())?;
        check_resumable(&run.checkpoint_path(), &c, opts, &trainer.run_key)?;
        c.model
            .check(&run.checkpoint_path(), &trainer.head.keys(), false)?;
        trainer.params = DeviceParams::upload(gpu, &c.model, &trainer.head.keys())?;
        trainer.params.upload_state(gpu, &c.optimizer)?;
        at = Position::of(&c)?;
        let mining = c.optimizer.get(MINING_TENSOR).map(|p| p.data.clone());
        resumed = Some((Rng::from_state(c.rng), mining));
        log = resumed_log(&run, at.epoch)?;
    } else {
        // A fresh run starts a fresh log.
        run.retain_log(|_| false)?;
        if opts.netvlad_kmeans && !head_from_init {
            let mut w = head_weights;
            let alpha = trainer.kmeans_netvlad(&mut w, train.frames.len(), opts.seed)?;
            if opts.progress {
                eprintln!(
                    "NetVLAD initialised from k-means of the head's tokens (alpha {alpha:.3e})"
                );
            }
            trainer.params = DeviceParams::upload(gpu, &w, &trainer.head.keys())?;
        }
        if opts.validate_initial {
            let t = Instant::now();
            let line = EpochLog {
                epoch: 0,
                loss: None,
                val_recall1: trainer.validate(opts.progress)?,
                seconds: t.elapsed().as_secs_f64(),
                tuples: 0,
                lr: 0.0,
            };
            append_log(&run, &line)?;
            log.push(line);
        }
    }
    while at.epoch < opts.epochs {
        let line = train_epoch(&mut trainer, &sampler, opts, &run, &mut at, resumed.take())?;
        // The log line first: a kill before the checkpoint redoes the epoch, and a resume
        // drops the lines its checkpoint does not cover, so no epoch's line is ever lost.
        append_log(&run, &line)?;
        log.push(line);
        trainer.model_weights(&init)?.save(&run.model_path())?;
        let fresh = Rng::new(opts.seed).fork(1 + at.epoch as u64);
        trainer
            .checkpoint(&at, &fresh, None)?
            .save(&run.checkpoint_path())?;
    }
    if !run.model_path().exists() {
        trainer.model_weights(&init)?.save(&run.model_path())?;
    }
    *taps = Some(trainer.taps);
    Ok(Stage2Report {
        epochs: log,
        model: run.model_path(),
    })
}

/// One epoch (`at.epoch` completed so far): with mining, the training split's descriptors
/// (the checkpoint's when resuming inside the epoch); the tuples of every anchor, from
/// `at.position` on (with the checkpoint's `rng` when resuming inside the epoch), then the
/// validation recall. Leaves `at` at the start of the next epoch.
/// An error unless every value of `desc` (the head's descriptors for `what`) is finite: a head
/// whose weights diverged gives NaN descriptors, which the loss's hinges can hide (a NaN
/// distance never wins a comparison) and under which every retrieval would count as correct.
fn finite_descriptors(desc: &[f32], dim: usize, what: &str) -> Result<()> {
    match crate::eval::first_non_finite(desc, dim) {
        None => Ok(()),
        Some(row) => Err(Error::Invalid(format!(
            "stage 2: training diverged: the head's {what} descriptor of cloud {row} holds NaN \
             or infinite values; lower the learning rate (--lr)"
        ))),
    }
}

fn train_epoch(
    trainer: &mut Trainer<'_>,
    sampler: &TupleSampler,
    opts: &Stage2Options,
    run: &RunDir,
    at: &mut Position,
    resumed: Option<(Rng, Option<Vec<f32>>)>,
) -> Result<EpochLog> {
    let t = Instant::now();
    let epoch = at.epoch;
    let lr = opts.lr * opts.lr_decay.powi(epoch as i32);
    let adam = AdamConfig::new(lr, opts.weight_decay);
    // The order is drawn first from the epoch's stream; the tuples continue the same stream.
    let mut rng = Rng::new(opts.seed).fork(1 + epoch as u64);
    let mut order = sampler.epoch_order(&mut rng);
    let mut saved = None;
    if let Some((r, m)) = resumed.filter(|_| at.position > 0) {
        rng = r;
        saved = m;
    }
    let dim = trainer.cfg.descriptor_dim;
    let mining = match (opts.hard_negatives, saved) {
        (0, _) => None,
        (hard, Some(descriptors)) => Some(Mining {
            descriptors,
            dim,
            hard,
        }),
        (hard, None) => {
            let bar = bar(trainer.taps.train.len(), "mining", opts.progress);
            let descriptors = trainer.descriptors(false, &bar)?;
            bar.finish_and_clear();
            finite_descriptors(&descriptors, dim, "mining")?;
            Some(Mining {
                descriptors,
                dim,
                hard,
            })
        }
    };
    let per_step = trainer.tuple_batch;
    if let (Some(m), true) = (mining.as_ref(), per_step > 1) {
        order = sampler.mined_batches(&order, m, per_step)?;
    }
    if let Some(cap) = opts.max_tuples {
        order.truncate(cap);
    }
    let label = format!("epoch {}/{}", epoch + 1, opts.epochs);
    let bar = bar(order.len(), &label, opts.progress);
    bar.set_position(at.position as u64);
    let (start, before) = (at.position, at.seconds);
    while at.position < order.len() {
        let k = at.position;
        let take = per_step.min(order.len() - k);
        let loss = if per_step == 1 {
            let tuple = sampler.tuple_mined(order[k], &mut rng, mining.as_ref())?;
            trainer.step(&tuple, at.step + 1, &adam)?
        } else {
            let batch =
                sampler.shared_batch_mined(&order[k..k + take], &mut rng, mining.as_ref())?;
            trainer.step_shared(&batch, at.step + 1, &adam)?
        };
        if !loss.is_finite() {
            return Err(Error::Invalid(format!(
                "stage 2: the loss became {loss} at step {}; lower the learning rate",
                at.step + 1
            )));
        }
        at.step += 1;
        at.position = k + take;
        at.loss_sum += f64::from(loss) * take as f64;
        at.seconds = before + t.elapsed().as_secs_f64();
        bar.inc(take as u64);
        let rate = (at.position - start) as f64 / t.elapsed().as_secs_f64().max(1e-9);
        bar.set_message(format!(
            "loss {:.4} {rate:.1} tuples/s",
            at.loss_sum / at.position as f64
        ));
        if checkpoint_due(at.step, opts.checkpoint_every) && at.position < order.len() {
            trainer
                .checkpoint(at, &rng, mining.as_ref())?
                .save(&run.checkpoint_path())?;
        }
    }
    bar.finish_and_clear();
    let val_recall1 = trainer.validate(opts.progress)?;
    let line = EpochLog {
        epoch: epoch + 1,
        loss: Some(at.loss_sum / order.len().max(1) as f64),
        val_recall1,
        seconds: before + t.elapsed().as_secs_f64(),
        tuples: order.len(),
        lr,
    };
    *at = Position {
        epoch: epoch + 1,
        step: at.step,
        ..Position::default()
    };
    Ok(line)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::scannetpr::Frame;

    #[test]
    fn keeping_tokens_keeps_whole_rows_in_order() {
        let taps = HostTaps {
            rows: [10, 3, 1],
            data: [
                (0..20).map(|v| v as f32).collect(),
                (0..12).map(|v| v as f32).collect(),
                vec![7.0, 8.0],
            ],
        };
        let kept = taps.keep_rows(0.5, &mut Rng::new(3));
        assert_eq!(
            kept.rows,
            [5, 2, 1],
            "half, rounded, and never below one row"
        );
        assert_eq!(kept.data[2], taps.data[2]);
        // Rows of F2 are [2r, 2r + 1]: whole rows, ascending, distinct.
        let firsts: Vec<f32> = kept.data[0].chunks(2).map(|r| r[0]).collect();
        assert!(kept.data[0]
            .chunks(2)
            .all(|r| r[1] == r[0] + 1.0 && r[0] % 2.0 == 0.0));
        assert!(firsts.windows(2).all(|w| w[0] < w[1]), "{firsts:?}");
        assert_ne!(
            kept,
            taps.keep_rows(0.5, &mut Rng::new(4)),
            "draws differ by seed"
        );
        assert_eq!(taps.keep_rows(1.0, &mut Rng::new(3)), taps);
    }

    /// `rooms` rooms of `scans` scans each, frames along a line 1 m apart.
    fn set(rooms: usize, scans: usize, frames: usize) -> SceneSet {
        let mut s = SceneSet::default();
        for room in 0..rooms {
            for scan in 0..scans {
                let scene = format!("scene{room:04}_{scan:02}");
                let start = s.frames.len();
                for f in 0..frames {
                    s.frames.push(Frame {
                        scene: scene.clone(),
                        frame: f as u32,
                        cloud: PathBuf::new(),
                        raw: PathBuf::new(),
                        pose: [[0.0; 4]; 4],
                        centroid: [f as f64, 0.0, 0.0],
                    });
                }
                s.scenes.push((scene, start..s.frames.len()));
            }
        }
        s
    }

    fn check_tuple(s: &SceneSet, t: &Tuple, rule: OtherNegative) {
        let a = &s.frames[t[0]];
        let dist = |i: usize| (s.frames[i].centroid[0] - a.centroid[0]).abs();
        let mut seen = t.to_vec();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), TUPLE, "clouds of a tuple are distinct: {t:?}");
        for &p in &t[1..1 + POSITIVES] {
            assert_eq!(s.frames[p].scene, a.scene);
            assert!(dist(p) < 2.0);
        }
        let negatives = &t[1 + POSITIVES..1 + POSITIVES + NEGATIVES];
        let same: Vec<_> = negatives
            .iter()
            .filter(|&&n| s.frames[n].room() == a.room())
            .collect();
        assert!(same.len() <= 1, "at most one same-scan negative");
        for &&n in &same {
            assert_eq!(s.frames[n].scene, a.scene);
            assert!(dist(n) > 4.0);
        }
        let star = &s.frames[t[TUPLE - 1]];
        match rule {
            OtherNegative::Paper => {
                assert_ne!(star.room(), a.room());
                for &n in negatives {
                    assert_ne!(star.room(), s.frames[n].room());
                }
            }
            OtherNegative::Reference => {
                assert_eq!(star.room(), a.room());
                assert!(!s.positives(t[0]).contains(&t[TUPLE - 1]));
            }
        }
    }

    #[test]
    fn tuples_follow_the_paper_and_the_reference_rules() {
        let s = set(4, 2, 8);
        for rule in [OtherNegative::Paper, OtherNegative::Reference] {
            let sampler = TupleSampler::new(&s, rule).unwrap();
            // 1 m spacing: every frame but the two ends of a scan has 2 positives.
            assert_eq!(sampler.anchors().len(), 4 * 2 * 6);
            let mut rng = Rng::new(3);
            for &a in &sampler.epoch_order(&mut rng) {
                let t = sampler.tuple(a, &mut rng).unwrap();
                check_tuple(&s, &t, rule);
            }
        }
    }

    #[test]
    fn shared_batches_follow_the_rules_and_share_their_clouds() {
        let s = set(8, 2, 8);
        for rule in [OtherNegative::Paper, OtherNegative::Reference] {
            let sampler = TupleSampler::new(&s, rule).unwrap();
            let mut rng = Rng::new(11);
            let order = sampler.epoch_order(&mut rng);
            for b in [1, 2, 3, 6] {
                let (mut clouds, mut tuples) = (0, 0);
                for chunk in order.chunks(b) {
                    let batch = sampler.shared_batch(chunk, &mut rng).unwrap();
                    assert_eq!(batch.tuples.len(), chunk.len());
                    let mut distinct = batch.clouds.clone();
                    distinct.sort_unstable();
                    distinct.dedup();
                    assert_eq!(distinct.len(), batch.clouds.len(), "{batch:?}");
                    for (k, &anchor) in chunk.iter().enumerate() {
                        let t = batch.frames(k);
                        assert_eq!(t[0], anchor);
                        check_tuple(&s, &t, rule);
                    }
                    // Every cloud of the batch is in some tuple.
                    for c in 0..batch.clouds.len() {
                        assert!(batch.tuples.iter().flatten().any(|&x| x == c));
                    }
                    clouds += batch.clouds.len();
                    tuples += chunk.len();
                }
                let per_tuple = clouds as f64 / tuples as f64;
                if b == 1 {
                    assert_eq!(per_tuple, TUPLE as f64);
                } else if b == 6 {
                    assert!(per_tuple < 5.5, "{per_tuple} clouds a tuple at batch {b}");
                }
            }
        }
    }

    /// One-dimensional descriptors of `n` frames scattered by a hash: nearness has nothing to do
    /// with rooms.
    fn scattered_descriptors(n: usize) -> Vec<f32> {
        (0..n as u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 8) as f32 / (1u32 << 24) as f32)
            .collect()
    }

    #[test]
    fn mined_negatives_are_the_anchors_nearest_the_rules_allow() {
        let s = set(5, 2, 8);
        let n = s.frames.len();
        let descriptors = scattered_descriptors(n);
        for rule in [OtherNegative::Paper, OtherNegative::Reference] {
            let sampler = TupleSampler::new(&s, rule).unwrap();
            for hard in [1, 3, NEGATIVES] {
                let mining = Mining {
                    descriptors: descriptors.clone(),
                    dim: 1,
                    hard,
                };
                let mut rng = Rng::new(7);
                for &a in &sampler.epoch_order(&mut rng) {
                    let t = sampler.tuple_mined(a, &mut rng, Some(&mining)).unwrap();
                    check_tuple(&s, &t, rule);
                    let first = 1 + POSITIVES + usize::from(!s.negatives(a).is_empty());
                    let mined = &t[first..(first + hard).min(1 + POSITIVES + NEGATIVES)];
                    let star = s.frames[t[TUPLE - 1]].room();
                    let room = |i: usize| s.frames[i].room();
                    let d = |i: usize| (descriptors[i] - descriptors[a]).abs();
                    // Every allowed cloud left out is at least as far as every mined one.
                    let worst = mined.iter().map(|&m| d(m)).fold(0.0, f32::max);
                    for f in 0..n {
                        let allowed = room(f) != room(a)
                            && (rule == OtherNegative::Reference || room(f) != star);
                        if allowed && !t.contains(&f) {
                            assert!(d(f) >= worst, "{f} is nearer {a} than a mined one: {t:?}");
                        }
                    }
                }
            }
        }
        // Descriptors that do not cover the split are an error, not a panic.
        let sampler = TupleSampler::new(&s, OtherNegative::Paper).unwrap();
        let short = Mining {
            descriptors: vec![0.0; 3],
            dim: 1,
            hard: 2,
        };
        let e = sampler
            .tuple_mined(sampler.anchors()[0], &mut Rng::new(1), Some(&short))
            .unwrap_err();
        assert!(e.to_string().contains("no descriptor"), "{e}");
    }

    #[test]
    fn mined_batches_gather_near_anchors_and_mine_inside_the_batch() {
        let s = set(8, 2, 8);
        let descriptors = scattered_descriptors(s.frames.len());
        let d = |a: usize, b: usize| (descriptors[a] - descriptors[b]).abs();
        let room = |i: usize| s.frames[i].room();
        for rule in [OtherNegative::Paper, OtherNegative::Reference] {
            let sampler = TupleSampler::new(&s, rule).unwrap();
            let mining = Mining {
                descriptors: descriptors.clone(),
                dim: 1,
                hard: 3,
            };
            let mut rng = Rng::new(5);
            let order = sampler.epoch_order(&mut rng);
            for b in [2, 3, 6] {
                let batches = sampler.mined_batches(&order, &mining, b).unwrap();
                // A permutation of the order, drawn without randomness.
                let mut sorted = batches.clone();
                sorted.sort_unstable();
                let mut expected = order.clone();
                expected.sort_unstable();
                assert_eq!(sorted, expected);
                assert_eq!(batches, sampler.mined_batches(&order, &mining, b).unwrap());
                let mut placed: Vec<usize> = Vec::new();
                for chunk in batches.chunks(b) {
                    // The first is the earliest anchor of the order not placed before.
                    let seed = chunk[0];
                    let first_open = *order.iter().find(|a| !placed.contains(a)).unwrap();
                    assert_eq!(seed, first_open);
                    placed.extend_from_slice(chunk);
                    // One anchor a room, and no open anchor of a new room nearer the first
                    // than a member.
                    let rooms: Vec<_> = chunk.iter().map(|&a| room(a)).collect();
                    let mut distinct = rooms.clone();
                    distinct.sort_unstable();
                    distinct.dedup();
                    if distinct.len() == chunk.len() && chunk.len() == b {
                        let worst = chunk[1..].iter().map(|&a| d(a, seed)).fold(0.0, f32::max);
                        for &a in &order {
                            if !placed.contains(&a) && !rooms.contains(&room(a)) {
                                assert!(d(a, seed) >= worst, "{a} is nearer {seed}: {chunk:?}");
                            }
                        }
                    }
                    // Inside the batch, the first mined negatives are its nearest allowed clouds.
                    let batch = sampler
                        .shared_batch_mined(chunk, &mut rng, Some(&mining))
                        .unwrap();
                    let group_end =
                        |a: usize| 1 + POSITIVES + usize::from(!s.negatives(a).is_empty());
                    // The anchors' own clouds, which every tuple of the batch can draw from (the
                    // clouds a tuple adds are there only for the tuples after it).
                    let groups: Vec<usize> = (0..chunk.len())
                        .flat_map(|k| batch.frames(k)[..group_end(chunk[k])].to_vec())
                        .collect();
                    for (k, &anchor) in chunk.iter().enumerate() {
                        let t = batch.frames(k);
                        check_tuple(&s, &t, rule);
                        let first = group_end(anchor);
                        let mined = &t[first..first + 3];
                        let worst = mined.iter().map(|&m| d(m, anchor)).fold(0.0, f32::max);
                        let star = room(t[TUPLE - 1]);
                        for &f in &groups {
                            let allowed = room(f) != room(anchor)
                                && (rule == OtherNegative::Reference || room(f) != star);
                            if allowed && !t.contains(&f) {
                                assert!(d(f, anchor) >= worst, "{f} nearer {anchor}: {t:?}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn anchors_without_two_positives_are_skipped() {
        // Two frames per scan: each has one positive only.
        let s = set(3, 1, 2);
        let e = TupleSampler::new(&s, OtherNegative::Paper).unwrap_err();
        assert!(e.to_string().contains("2 positives"), "{e}");
        // Four frames 1 m apart: the inner two of each scan have two positives (< 2 m).
        let mut s = set(3, 1, 4);
        assert_eq!(
            TupleSampler::new(&s, OtherNegative::Paper)
                .unwrap()
                .anchors(),
            [1, 2, 5, 6, 9, 10]
        );
        // Frame 2 of the first scan moved away: that scan has no anchor left.
        s.frames[2].centroid = [50.0, 0.0, 0.0];
        let sampler = TupleSampler::new(&s, OtherNegative::Paper).unwrap();
        assert_eq!(sampler.anchors(), [5, 6, 9, 10]);
    }

    #[test]
    fn too_few_rooms_is_an_error() {
        let e = TupleSampler::new(&set(2, 2, 8), OtherNegative::Paper).unwrap_err();
        assert!(e.to_string().contains("room"), "{e}");
        assert!(TupleSampler::new(&set(2, 2, 8), OtherNegative::Reference).is_ok());
    }
}
