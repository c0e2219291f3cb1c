//! Model weights as data: an ordered map from PyTorch names to float tensors (plus the int64
//! `num_batches_tracked` counters of BatchNorm), saved to and loaded from safetensors.
//!
//! - Saving is atomic: the file is written beside its destination under a temporary name,
//!   synced, and renamed over it, so a crash never leaves a half-written weights file.
//! - Loading accepts float32, and float64 / float16 / bfloat16 converted to float32.
//!   [`Weights::load_checked`] compares the file with the model's key list and reports every
//!   missing, extra and wrongly shaped name in one [`Error::Checkpoint`]; `num_batches_tracked`
//!   entries are accepted whether present or not and never compared.
//! - Kernel points are ordinary tensors here: a loaded model uses the file's, verbatim.
//! - Small metadata (preset, head variant, seed, neighbour limits, anything else as strings)
//!   travels in the safetensors header's `__metadata__`.

use super::keys::KeySpec;
use super::preset::Preset;
use crate::pyramid::LEVELS;
use crate::{Error, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView, View};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

/// Suffix of the BatchNorm step counters that loading accepts and ignores.
pub const COUNTER_SUFFIX: &str = "num_batches_tracked";

const META_PRESET: &str = "aegis.preset";
const META_ATTENTION: &str = "aegis.attention";
const META_SEED: &str = "aegis.seed";
const META_LIMITS: &str = "aegis.limits";
/// Metadata key of [`Meta::max_points`].
pub const META_MAX_POINTS: &str = "aegis.max_points";
/// Metadata key of the checksum [`Weights::save`] writes and [`Weights::load`] checks.
const META_CHECKSUM: &str = "aegis.checksum";
/// Tensors a mismatch report names per kind (missing, extra, wrong shape) before it counts.
const LISTED: usize = 12;

/// One float tensor: shape in PyTorch `size()` order and row-major values.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    /// Shape (empty for 0-d).
    pub shape: Vec<usize>,
    /// Row-major values, `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

/// The metadata aegis keeps in a weights file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Meta {
    /// Preset the weights were made for.
    pub preset: Option<Preset>,
    /// Head variant: `true` attention (TransPRNet), `false` "w/o attention" (PRNet).
    pub attention: Option<bool>,
    /// Seed of the initialisation (a stage-2 model keeps its init file's and records its own
    /// run's as `stage2.seed`).
    pub seed: Option<u64>,
    /// Calibrated neighbour limits per level.
    pub limits: Option<[usize; LEVELS]>,
    /// The point cap the weights were trained at, which their neighbour limits were measured
    /// at and which describing clouds with them applies (`None`: the preset's default, for
    /// files that do not say).
    pub max_points: Option<usize>,
    /// Every other metadata entry, kept as written.
    pub extra: BTreeMap<String, String>,
}

/// Named tensors in insertion order (for a fresh or checked model: `state_dict` order).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    params: Vec<(String, Param)>,
    index: HashMap<String, usize>,
    counters: BTreeMap<String, i64>,
    /// File metadata.
    pub meta: Meta,
}

impl Weights {
    /// No tensors, no metadata.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces, keeping its position) the float tensor `name`.
    pub fn insert(&mut self, name: &str, shape: Vec<usize>, data: Vec<f32>) -> Result<()> {
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(Error::Invalid(format!(
                "tensor {name}: shape {} holds {numel} values, got {}",
                shape_str(&shape),
                data.len()
            )));
        }
        let param = Param { shape, data };
        match self.index.get(name) {
            Some(&i) => self.params[i].1 = param,
            None => {
                self.index.insert(name.to_string(), self.params.len());
                self.params.push((name.to_string(), param));
            }
        }
        Ok(())
    }

    /// Sets the int64 counter `name` (a BatchNorm `num_batches_tracked`).
    pub fn set_counter(&mut self, name: &str, value: i64) {
        self.counters.insert(name.to_string(), value);
    }

    /// The counter `name`, if present.
    pub fn counter(&self, name: &str) -> Option<i64> {
        self.counters.get(name).copied()
    }

    /// All counters, by name.
    pub fn counters(&self) -> impl Iterator<Item = (&str, i64)> {
        self.counters.iter().map(|(k, &v)| (k.as_str(), v))
    }

    /// The float tensor `name`, if present.
    pub fn get(&self, name: &str) -> Option<&Param> {
        self.index.get(name).map(|&i| &self.params[i].1)
    }

    /// The float tensor `name`, mutably (its shape must not change length).
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Param> {
        self.index.get(name).map(|&i| &mut self.params[i].1)
    }

    /// The float tensor `name`, or an error naming it.
    pub fn require(&self, name: &str) -> Result<&Param> {
        self.get(name)
            .ok_or_else(|| Error::Invalid(format!("the weights have no tensor named {name}")))
    }

    /// Float tensors in order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Param)> {
        self.params.iter().map(|(n, p)| (n.as_str(), p))
    }

    /// Number of float tensors.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// No float tensors.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Total float scalars.
    pub fn num_values(&self) -> usize {
        self.params.iter().map(|(_, p)| p.data.len()).sum()
    }

    /// Appends every tensor and counter of `other`; a name present in both is an error.
    /// Metadata fields unset here are taken from `other`.
    pub fn extend(&mut self, other: Weights) -> Result<()> {
        let dup = other
            .params
            .iter()
            .map(|(n, _)| n)
            .chain(other.counters.keys())
            .find(|n| self.index.contains_key(*n) || self.counters.contains_key(*n));
        if let Some(name) = dup {
            return Err(Error::Invalid(format!(
                "tensor {name} is present in both weight sets"
            )));
        }
        for (name, p) in other.params {
            self.insert(&name, p.shape, p.data)?;
        }
        self.counters.extend(other.counters);
        let m = other.meta;
        self.meta.preset = self.meta.preset.or(m.preset);
        self.meta.attention = self.meta.attention.or(m.attention);
        self.meta.seed = self.meta.seed.or(m.seed);
        self.meta.limits = self.meta.limits.or(m.limits);
        self.meta.max_points = self.meta.max_points.or(m.max_points);
        for (k, v) in m.extra {
            self.meta.extra.entry(k).or_insert(v);
        }
        Ok(())
    }

    /// Writes a safetensors file atomically (temporary file in the same folder, synced, renamed).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut views: Vec<(String, RawView)> = self
            .params
            .iter()
            .map(|(n, p)| (n.clone(), RawView::f32(&p.shape, &p.data)))
            .collect();
        views.extend(
            self.counters
                .iter()
                .map(|(n, &v)| (n.clone(), RawView::i64_scalar(v))),
        );
        let mut meta = self.meta.to_map();
        let tensors = views
            .iter()
            .map(|(n, v)| (n.as_str(), v.dtype, &v.shape[..], &v.bytes[..]));
        meta.insert(META_CHECKSUM.into(), checksum(tensors));
        let bytes = safetensors::serialize(views, Some(meta))
            .map_err(|e| e.to_string())
            .and_then(|b| sorted_header(&b))
            .map_err(|e| Error::checkpoint(path, format!("cannot serialise the weights: {e}")))?;
        crate::data::atomic::write_atomic(path, &bytes)
    }

    /// Reads every tensor of a safetensors file, whatever its names.
    pub fn load(path: &Path) -> Result<Weights> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| {
            Error::checkpoint(path, format!("not a readable safetensors file: {e}"))
        })?;
        let (_, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::checkpoint(path, format!("unreadable header: {e}")))?;
        let mut w = Weights::new();
        let mut map = header.metadata().clone();
        let written_sum = map.as_mut().and_then(|m| m.remove(META_CHECKSUM));
        w.meta = Meta::from_map(path, map.as_ref())?;
        // Offset order is the writer's order; a stable order keeps loads reproducible.
        let mut names: Vec<String> = header.offset_keys();
        names.retain(|n| n != "__metadata__");
        let mut views = Vec::with_capacity(names.len());
        for name in names {
            let view = st
                .tensor(&name)
                .map_err(|e| Error::checkpoint(path, format!("tensor {name}: {e}")))?;
            views.push((name, view));
        }
        // Files written by other tools carry no checksum; aegis's own are checked.
        if let Some(written) = written_sum {
            let tensors = views
                .iter()
                .map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data()));
            if checksum(tensors) != written {
                return Err(Error::checkpoint(
                    path,
                    "its tensors do not match the checksum they were written with: the file \
                     is damaged (a bad copy or disk); use another copy, or for a run's \
                     checkpoint, a copy of the run",
                ));
            }
        }
        for (name, view) in &views {
            w.add_view(path, name, view)?;
        }
        Ok(w)
    }

    /// The metadata of a safetensors file, read from its header alone (a paper model is 170
    /// MB): what a command needs to know of its `--init` before it builds the model.
    pub fn read_meta(path: &Path) -> Result<Meta> {
        use std::io::Read;
        let bad = |what: String| {
            Error::checkpoint(path, format!("not a readable safetensors file: {what}"))
        };
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut len = [0u8; 8];
        f.read_exact(&mut len)
            .map_err(|e| bad(format!("no header length ({e})")))?;
        let n = u64::from_le_bytes(len);
        // The safetensors format caps its header at 100 MB.
        if n > 100_000_000 {
            return Err(bad(format!("a header of {n} bytes")));
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header)
            .map_err(|e| bad(format!("the header is cut short ({e})")))?;
        let v: serde_json::Value =
            serde_json::from_slice(&header).map_err(|e| bad(format!("its header: {e}")))?;
        let mut map: Option<HashMap<String, String>> = match v.get("__metadata__") {
            None => None,
            Some(m) => Some(
                serde_json::from_value(m.clone()).map_err(|e| bad(format!("its metadata: {e}")))?,
            ),
        };
        if let Some(m) = map.as_mut() {
            m.remove(META_CHECKSUM);
        }
        Meta::from_map(path, map.as_ref())
    }

    /// Reads a file that must hold exactly `expected` (names and shapes), returned in that
    /// order; counters missing from the file are set to 0.
    pub fn load_checked(path: &Path, expected: &[KeySpec]) -> Result<Weights> {
        Weights::load(path)?.conform(path, expected, false)
    }

    /// Reads the `expected` tensors out of a file that may hold more (for example the encoder
    /// out of a whole-model file); the other tensors are dropped.
    pub fn load_subset(path: &Path, expected: &[KeySpec]) -> Result<Weights> {
        Weights::load(path)?.conform(path, expected, true)
    }

    /// Checks these weights against `expected`: one error listing every missing, extra (unless
    /// `allow_extra`) and wrongly shaped name. `path` names the file in the error.
    pub fn check(&self, path: &Path, expected: &[KeySpec], allow_extra: bool) -> Result<()> {
        let mut missing = Vec::new();
        let mut wrong = Vec::new();
        for key in expected.iter().filter(|k| !is_counter(&k.name)) {
            match self.get(&key.name) {
                None => missing.push(key.name.clone()),
                Some(p) if p.shape != key.shape => wrong.push(format!(
                    "{} is {} in the file, {} in the model",
                    key.name,
                    shape_str(&p.shape),
                    shape_str(&key.shape)
                )),
                Some(_) => {}
            }
        }
        let known: HashSet<&str> = expected.iter().map(|k| k.name.as_str()).collect();
        let extra: Vec<String> = if allow_extra {
            Vec::new()
        } else {
            self.params
                .iter()
                .map(|(n, _)| n)
                .chain(self.counters.keys())
                .filter(|n| !is_counter(n) && !known.contains(n.as_str()))
                .cloned()
                .collect()
        };
        if missing.is_empty() && extra.is_empty() && wrong.is_empty() {
            return Ok(());
        }
        Err(Error::checkpoint(
            path,
            self.mismatch_report(expected.len(), allow_extra, &missing, &extra, &wrong),
        ))
    }

    fn mismatch_report(
        &self,
        expected: usize,
        subset: bool,
        missing: &[String],
        extra: &[String],
        wrong: &[String],
    ) -> String {
        let held = self.params.len() + self.counters.len();
        let mut msg = if subset {
            // The file may hold more than the part of the model read from it.
            format!(
                "its tensors do not fit the model ({} of the {expected} tensors read from the \
                 file's {held} are missing or of another shape)",
                missing.len() + wrong.len()
            )
        } else {
            format!("its tensors do not fit the model ({expected} expected, the file has {held})")
        };
        if let Some(p) = self.meta.preset {
            msg.push_str(&format!("; the file was written for preset {p}"));
        }
        for (what, list, sep) in [
            ("missing", missing, ", "),
            ("extra", extra, ", "),
            ("wrong shape", wrong, "; "),
        ] {
            if !list.is_empty() {
                // A file of another preset fails on every tensor: name the first few.
                let shown = list[..list.len().min(LISTED)].join(sep);
                let more = match list.len().saturating_sub(LISTED) {
                    0 => String::new(),
                    n => format!("{sep}and {n} more"),
                };
                msg.push_str(&format!("\n  {what} ({}): {shown}{more}", list.len()));
            }
        }
        msg
    }

    /// Checks against `expected` and rebuilds the weights in its order.
    fn conform(mut self, path: &Path, expected: &[KeySpec], allow_extra: bool) -> Result<Weights> {
        self.check(path, expected, allow_extra)?;
        let mut out = Weights {
            meta: std::mem::take(&mut self.meta),
            ..Weights::default()
        };
        for key in expected {
            if key.is_int() {
                let stored = self.counter(&key.name).or_else(|| {
                    // A converter may have written the counter as a float tensor.
                    self.get(&key.name)
                        .and_then(|p| p.data.first())
                        .map(|&v| v as i64)
                });
                out.set_counter(&key.name, stored.unwrap_or(0));
            } else {
                let i = self.index[&key.name];
                let p = std::mem::replace(
                    &mut self.params[i].1,
                    Param {
                        shape: Vec::new(),
                        data: Vec::new(),
                    },
                );
                out.insert(&key.name, p.shape, p.data)?;
            }
        }
        Ok(out)
    }

    /// Converts one stored tensor to a float tensor or a counter.
    fn add_view(&mut self, path: &Path, name: &str, view: &TensorView<'_>) -> Result<()> {
        let shape = view.shape().to_vec();
        let raw = view.data();
        if let Some(data) = to_f32(view.dtype(), raw) {
            // A NaN in the weights would surface only later, as a "diverged" run or NaN
            // descriptors far from its cause.
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(Error::checkpoint(
                    path,
                    format!(
                        "tensor {name} holds a non-finite value ({} at element {i}): the \
                         weights are unusable (written by a run that diverged, or damaged); \
                         use another file",
                        data[i]
                    ),
                ));
            }
            return self
                .insert(name, shape, data)
                .map_err(|e| Error::checkpoint(path, e.to_string()));
        }
        let scalar = shape.iter().product::<usize>() == 1;
        let counter = match view.dtype() {
            Dtype::I64 if scalar => Some(i64::from_le_bytes(raw[..8].try_into().unwrap())),
            Dtype::I32 if scalar => Some(i32::from_le_bytes(raw[..4].try_into().unwrap()) as i64),
            _ => None,
        };
        match counter {
            Some(v) if is_counter(name) => {
                self.set_counter(name, v);
                Ok(())
            }
            _ => Err(Error::checkpoint(
                path,
                format!(
                    "tensor {name} has dtype {:?}; aegis reads F32, F64, F16 and BF16 weights \
                     (and integer num_batches_tracked counters)",
                    view.dtype()
                ),
            )),
        }
    }
}

/// Little-endian float data of any float dtype, as f32; `None` for other dtypes.
fn to_f32(dtype: Dtype, raw: &[u8]) -> Option<Vec<f32>> {
    let half = |b: &[u8]| u16::from_le_bytes([b[0], b[1]]);
    Some(match dtype {
        Dtype::F32 => raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        Dtype::F64 => raw
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32)
            .collect(),
        Dtype::F16 => raw.chunks_exact(2).map(|b| f16_to_f32(half(b))).collect(),
        Dtype::BF16 => raw
            .chunks_exact(2)
            .map(|b| f32::from_bits((half(b) as u32) << 16))
            .collect(),
        _ => return None,
    })
}

impl Meta {
    fn to_map(&self) -> HashMap<String, String> {
        let mut m: HashMap<String, String> = self.extra.clone().into_iter().collect();
        if let Some(p) = self.preset {
            m.insert(META_PRESET.into(), p.to_string());
        }
        if let Some(a) = self.attention {
            m.insert(META_ATTENTION.into(), a.to_string());
        }
        if let Some(s) = self.seed {
            m.insert(META_SEED.into(), s.to_string());
        }
        if let Some(l) = self.limits {
            let s: Vec<String> = l.iter().map(usize::to_string).collect();
            m.insert(META_LIMITS.into(), s.join(","));
        }
        if let Some(c) = self.max_points {
            m.insert(META_MAX_POINTS.into(), c.to_string());
        }
        m
    }

    fn from_map(path: &Path, map: Option<&HashMap<String, String>>) -> Result<Meta> {
        let mut meta = Meta::default();
        let bad = |key: &str, value: &str, want: &str| {
            Error::checkpoint(path, format!("metadata {key} = {value:?} is not {want}"))
        };
        for (key, value) in map.into_iter().flatten() {
            match key.as_str() {
                META_PRESET => {
                    meta.preset = Some(
                        value
                            .parse()
                            .map_err(|_| bad(key, value, "\"paper\" or \"tiny\""))?,
                    )
                }
                META_ATTENTION => {
                    meta.attention = Some(
                        value
                            .parse()
                            .map_err(|_| bad(key, value, "true or false"))?,
                    )
                }
                META_SEED => {
                    meta.seed = Some(
                        value
                            .parse()
                            .map_err(|_| bad(key, value, "an unsigned integer"))?,
                    )
                }
                META_LIMITS => {
                    meta.limits = Some(
                        parse_limits(value)
                            .filter(|l| l.iter().all(|&v| v > 0))
                            .ok_or_else(|| {
                                bad(key, value, "five comma-separated positive counts")
                            })?,
                    )
                }
                META_MAX_POINTS => {
                    meta.max_points = Some(
                        value
                            .parse()
                            .ok()
                            .filter(|&c: &usize| c > 0)
                            .ok_or_else(|| bad(key, value, "a positive count of points"))?,
                    )
                }
                _ => {
                    meta.extra.insert(key.clone(), value.clone());
                }
            }
        }
        Ok(meta)
    }
}

/// FNV-1a over every tensor's name, type, shape and bytes, in name order: what
/// [`META_CHECKSUM`] holds, so that damage to the data or to a tensor's header entry is told
/// as such, not as weights that train or describe wrongly.
fn checksum<'a>(tensors: impl Iterator<Item = (&'a str, Dtype, &'a [usize], &'a [u8])>) -> String {
    let mut tensors: Vec<_> = tensors.collect();
    tensors.sort_by_key(|t| t.0);
    let mut hash = crate::fnv::Fnv::new();
    for (name, dtype, shape, bytes) in tensors {
        hash.write(name.as_bytes());
        hash.write(format!("{dtype:?}{shape:?}").as_bytes());
        hash.write(bytes);
    }
    format!("fnv1a64:{:016x}", hash.finish())
}

/// Parses `a,b,c,d,e` (one neighbour limit per level).
pub fn parse_limits(s: &str) -> Option<[usize; LEVELS]> {
    let v: Vec<usize> = s
        .split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<_>>()?;
    v.try_into().ok()
}

/// `file` (a serialised safetensors file) with its JSON header's keys in sorted order.
/// safetensors takes the metadata as a `HashMap`, whose order changes from run to run, so the
/// same weights would otherwise not give the same bytes. The data section is unchanged (the
/// header's offsets count from its start); the header is padded with spaces to 8 bytes as
/// safetensors pads it.
fn sorted_header(file: &[u8]) -> std::result::Result<Vec<u8>, String> {
    let bad = || "a malformed safetensors header".to_string();
    let n = u64::from_le_bytes(
        file.get(..8)
            .ok_or_else(bad)?
            .try_into()
            .map_err(|_| bad())?,
    );
    let end = 8usize.checked_add(n as usize).ok_or_else(bad)?;
    let header = file.get(8..end).ok_or_else(bad)?;
    let parsed: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|_| bad())?;
    // Nested objects (each tensor's entry, the metadata) sorted too, whatever serde_json's
    // map type.
    let sorted: BTreeMap<String, BTreeMap<String, serde_json::Value>> = parsed
        .into_iter()
        .map(|(k, v)| match v {
            serde_json::Value::Object(o) => Ok((k, o.into_iter().collect())),
            _ => Err(bad()),
        })
        .collect::<std::result::Result<_, _>>()?;
    let mut text = serde_json::to_string(&sorted).map_err(|_| bad())?;
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + file.len() - end);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&file[end..]);
    Ok(out)
}

/// A BatchNorm step counter (never compared when loading).
fn is_counter(name: &str) -> bool {
    name.ends_with(COUNTER_SUFFIX)
}

fn shape_str(shape: &[usize]) -> String {
    let s: Vec<String> = shape.iter().map(usize::to_string).collect();
    format!("[{}]", s.join(","))
}

/// IEEE half to single precision (subnormals, infinities and NaN included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0f32 } else { 1.0 };
    let exp = (h >> 10) & 0x1f;
    let man = (h & 0x3ff) as u32;
    match exp {
        0 => sign * man as f32 * (2.0f32).powi(-24),
        0x1f => f32::from_bits(((h as u32 & 0x8000) << 16) | 0x7f80_0000 | (man << 13)),
        _ => f32::from_bits(((h as u32 & 0x8000) << 16) | ((exp as u32 + 112) << 23) | (man << 13)),
    }
}

/// A borrowed tensor in safetensors' terms.
struct RawView<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Cow<'a, [u8]>,
}

impl<'a> RawView<'a> {
    fn f32(shape: &[usize], data: &'a [f32]) -> Self {
        let bytes = if cfg!(target_endian = "little") {
            Cow::Borrowed(bytemuck::cast_slice(data))
        } else {
            Cow::Owned(data.iter().flat_map(|v| v.to_le_bytes()).collect())
        };
        RawView {
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            bytes,
        }
    }

    fn i64_scalar(v: i64) -> Self {
        RawView {
            dtype: Dtype::I64,
            shape: Vec::new(),
            bytes: Cow::Owned(v.to_le_bytes().to_vec()),
        }
    }
}

impl View for RawView<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}
