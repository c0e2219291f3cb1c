//! The ScanNetPR place-recognition protocol (SPEC.md section 6) and a hand-crafted baseline.
//!
//! Per scan, the database starts with the scan's first keyframe (in frame order) and takes every
//! later keyframe whose world centroid is at least 3 m from all database centroids of that scan.
//! Every other keyframe is a query. Each query retrieves the 3 nearest database descriptors
//! (Euclidean) over the whole database, all scans together; a retrieval is correct iff it is of
//! the same scan and its centroid is less than 3 m from the query's. Recall@k is the share of
//! queries with a correct retrieval among the first k (cumulative), in percent.
//!
//! Determinism: the database is ordered by scan name, then frame id; equal distances are broken
//! by that database order (the earlier entry ranks first), and NaN distances rank last.

use crate::data::Cloud;
use crate::{Error, Result};
use glam::DVec3;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Database spacing and correctness radius of the protocol, metres.
pub const REVISIT_RADIUS: f64 = 3.0;

/// How many retrievals are scored (recall@1..=TOP_K).
pub const TOP_K: usize = 3;

/// One keyframe as the protocol sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// Scan (scene) name, e.g. `scene0707_00`.
    pub scan: String,
    /// Frame id within the scan.
    pub frame: u32,
    /// World centroid, metres.
    pub centroid: [f64; 3],
    /// The camera's axes in the world ([`camera_axes`]), when its pose gives them: what
    /// [`by_turn`] measures turns with.
    pub camera: Option<CameraAxes>,
}

/// Where a camera looks, which way is right and which way is down for it, in world
/// coordinates (unit vectors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraAxes {
    /// Its image's right direction (the camera's x).
    pub right: [f64; 3],
    /// Its image's down direction (the camera's y, ScanNet's convention).
    pub down: [f64; 3],
    /// Its optical axis (the camera's z).
    pub forward: [f64; 3],
}

/// The axes of a camera-to-world `pose` (the columns of its rotation), or `None` for a pose
/// that is not finite or whose columns are degenerate.
pub fn camera_axes(pose: &[[f64; 4]; 4]) -> Option<CameraAxes> {
    let column = |c: usize| unit(DVec3::new(pose[0][c], pose[1][c], pose[2][c]));
    Some(CameraAxes {
        right: column(0)?.to_array(),
        down: column(1)?.to_array(),
        forward: column(2)?.to_array(),
    })
}

/// `v` scaled to length 1, or `None` when it is (nearly) zero or not finite.
fn unit(v: DVec3) -> Option<DVec3> {
    let n = v.length();
    (n.is_finite() && n > 1e-6).then(|| v / n)
}

/// The world's up direction as a scan's cameras see it. A camera held level (no roll) has a
/// horizontal right axis whatever its pitch, so the vertical is perpendicular to the right
/// axes of all of them: the sum of the cross products of their pairs, each signed to point
/// against the cameras' mean down axis, weighs every pair by how far apart their headings are.
/// When the cameras all face about one way (no pair spans the horizontal plane) it falls back
/// to their mean up axis, which a pitched camera tilts. `None` without cameras.
pub fn scan_up(cameras: &[CameraAxes]) -> Option<[f64; 3]> {
    let down: DVec3 = cameras.iter().map(|c| DVec3::from(c.down)).sum();
    let rough = unit(-down)?;
    let mut up = DVec3::ZERO;
    for (i, a) in cameras.iter().enumerate() {
        for b in &cameras[i + 1..] {
            let c = DVec3::from(a.right).cross(DVec3::from(b.right));
            up += c.dot(rough).signum() * c;
        }
    }
    // Pairs under about 5 degrees apart on average say little about the vertical.
    let pairs = (cameras.len() * cameras.len().saturating_sub(1) / 2).max(1) as f64;
    let up = if up.length() / pairs > 0.08 {
        unit(up)?
    } else {
        rough
    };
    Some(up.to_array())
}

/// The angle in degrees, [0, 180], by which a camera looking along `a` would turn about the
/// vertical `up` to look along `b`: the angle between the two axes projected onto the plane
/// perpendicular to `up`. `None` when either looks (nearly) straight along `up`.
pub fn turn_about(up: [f64; 3], a: [f64; 3], b: [f64; 3]) -> Option<f64> {
    let up = DVec3::from(up);
    let flat = |v: [f64; 3]| {
        let v = DVec3::from(v);
        unit(v - v.dot(up) * up)
    };
    let (a, b) = (flat(a)?, flat(b)?);
    Some(a.dot(b).clamp(-1.0, 1.0).acos().to_degrees())
}

/// Upper ends, in degrees, of the turns [`by_turn`] groups queries by (the first starts at 0).
pub const TURN_BINS: [f64; 4] = [30.0, 60.0, 90.0, 180.0];

/// Recall of the queries whose camera turned by a similar angle ([`by_turn`]).
#[derive(Clone, Debug, PartialEq)]
pub struct TurnBin {
    /// The turn in degrees: at least `from`, less than `to` (the last bin includes 180).
    pub from: f64,
    /// See `from`.
    pub to: f64,
    /// Queries in the bin.
    pub queries: usize,
    /// Recall@1, @2, @3 of those queries in percent (0 when the bin is empty).
    pub recall: [f64; TOP_K],
}

/// Per query of `recall` (an [`evaluate`] of `keyframes`), the turn of its camera against the
/// database entry it should retrieve: the nearest (by centroid) entry of its scan less than
/// 3 m away, which every query has. The turn is about the scan's vertical as its cameras give
/// it ([`scan_up`]: hand-held and robot RGB-D cameras are held about level, and the world
/// frame's own up axis differs between data sets), so it is how far the camera turned on the
/// spot, whatever its pitch. Recall grouped by that turn ([`TURN_BINS`]) says how well a
/// method recognises a place seen from another direction; queries without camera axes (or
/// whose entry has none, or whose scan has no vertical) are left out of every bin.
pub fn by_turn(keyframes: &[Keyframe], recall: &Recall) -> Vec<TurnBin> {
    let db = build_database(keyframes);
    // Per bin, the rank of each of its queries' first correct retrieval.
    let mut ranks: Vec<Vec<Option<usize>>> = vec![Vec::new(); TURN_BINS.len()];
    let mut cameras: std::collections::HashMap<&str, Vec<CameraAxes>> = Default::default();
    for k in keyframes {
        if let Some(c) = k.camera {
            cameras.entry(k.scan.as_str()).or_default().push(c);
        }
    }
    let ups: std::collections::HashMap<&str, [f64; 3]> = cameras
        .iter()
        .filter_map(|(scan, c)| Some((*scan, scan_up(c)?)))
        .collect();
    for (&q, first) in db.queries.iter().zip(&recall.first_correct) {
        let query = &keyframes[q];
        let target = db
            .entries
            .iter()
            .map(|&e| &keyframes[e])
            .filter(|e| e.scan == query.scan)
            .map(|e| (distance(&e.centroid, &query.centroid), e))
            .filter(|(d, _)| *d < REVISIT_RADIUS)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let up = ups.get(query.scan.as_str());
        let turn = match (up, query.camera, target.and_then(|(_, e)| e.camera)) {
            (Some(&up), Some(qc), Some(ec)) => turn_about(up, qc.forward, ec.forward),
            _ => None,
        };
        let Some(turn) = turn else {
            continue;
        };
        if let Some(b) = TURN_BINS.iter().position(|&to| turn < to || to >= 180.0) {
            ranks[b].push(*first);
        }
    }
    TURN_BINS
        .iter()
        .zip(ranks)
        .enumerate()
        .map(|(b, (&to, ranks))| TurnBin {
            from: if b == 0 { 0.0 } else { TURN_BINS[b - 1] },
            to,
            queries: ranks.len(),
            recall: cumulative_recall(&ranks),
        })
        .collect()
}

/// The outcome of [`evaluate`].
#[derive(Clone, Debug, PartialEq)]
pub struct Recall {
    /// Number of queries.
    pub queries: usize,
    /// Number of database entries.
    pub database: usize,
    /// Recall@1, @2, @3 in percent (all 0 when there are no queries).
    pub recall: [f64; TOP_K],
    /// Per query (in [`Database::queries`] order), the rank (0-based) of its first correct
    /// retrieval among the top [`TOP_K`], or `None`: what [`paired_difference`] compares.
    pub first_correct: Vec<Option<usize>>,
}

impl Recall {
    /// One binomial standard error of recall@`k` (1-based), in points: `sqrt(p (1 - p) / n)`
    /// with the queries taken as independent (0 without queries).
    pub fn standard_error(&self, k: usize) -> f64 {
        let n = self.queries as f64;
        if self.queries == 0 {
            return 0.0;
        }
        let p = self.recall[k - 1] / 100.0;
        100.0 * (p * (1.0 - p) / n).sqrt()
    }
}

/// Recall of `a` minus recall of `b` on the same queries, with its paired standard error.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Difference {
    /// Recall@1, @2, @3 of `a` minus those of `b`, in points.
    pub points: [f64; TOP_K],
    /// One standard error of each difference, in points, from the per-query differences
    /// (`-1`, `0` or `1`) taken as independent.
    pub standard_error: [f64; TOP_K],
}

/// The difference of two evaluations of the same split ([`Difference`]): paired per query,
/// so what both methods get right or both miss does not add to its error, as it would when
/// comparing the two recalls' own standard errors. `None` when they do not cover the same
/// number of queries.
pub fn paired_difference(a: &Recall, b: &Recall) -> Option<Difference> {
    let n = a.first_correct.len();
    if b.first_correct.len() != n || n == 0 {
        return None;
    }
    let mut points = [0.0; TOP_K];
    let mut standard_error = [0.0; TOP_K];
    for k in 0..TOP_K {
        let hit = |r: &Option<usize>| f64::from(u8::from(r.is_some_and(|r| r <= k)));
        let d: Vec<f64> = a
            .first_correct
            .iter()
            .zip(&b.first_correct)
            .map(|(x, y)| hit(x) - hit(y))
            .collect();
        let mean = d.iter().sum::<f64>() / n as f64;
        let var = if n > 1 {
            d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64
        } else {
            0.0
        };
        points[k] = 100.0 * mean;
        standard_error[k] = 100.0 * (var / n as f64).sqrt();
    }
    Some(Difference {
        points,
        standard_error,
    })
}

/// The split of keyframes into database and queries (indices into the keyframe list).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Database {
    /// Database entries, ordered by scan name then frame id (the tie-break order).
    pub entries: Vec<usize>,
    /// Queries, in the same order.
    pub queries: Vec<usize>,
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Builds the database of SPEC.md section 6 from keyframes given in any order.
pub fn build_database(keyframes: &[Keyframe]) -> Database {
    let mut order: Vec<usize> = (0..keyframes.len()).collect();
    order.sort_by(|&a, &b| {
        let (ka, kb) = (&keyframes[a], &keyframes[b]);
        (ka.scan.as_str(), ka.frame, a).cmp(&(kb.scan.as_str(), kb.frame, b))
    });
    let mut db = Database {
        entries: Vec::new(),
        queries: Vec::new(),
    };
    // Entries of the current scan; the list is sorted by scan so one scan is one contiguous run.
    let mut scan_start = 0;
    for (pos, &i) in order.iter().enumerate() {
        if pos == 0 || keyframes[order[pos - 1]].scan != keyframes[i].scan {
            scan_start = db.entries.len();
        }
        let c = &keyframes[i].centroid;
        let far = db.entries[scan_start..]
            .iter()
            .all(|&e| distance(&keyframes[e].centroid, c) >= REVISIT_RADIUS);
        if far {
            db.entries.push(i);
        } else {
            db.queries.push(i);
        }
    }
    db
}

/// The `k` database positions nearest to `q` (Euclidean), ties to the earlier position.
fn top_k(q: &[f32], db: &[&[f32]], k: usize) -> Vec<usize> {
    let mut best: Vec<(f64, usize)> = Vec::with_capacity(k + 1);
    for (pos, d) in db.iter().enumerate() {
        let mut s = 0f64;
        for (x, y) in q.iter().zip(d.iter()) {
            s += (*x as f64 - *y as f64).powi(2);
        }
        let s = if s.is_nan() { f64::INFINITY } else { s };
        // Strict `<` keeps earlier entries ahead of later ones at equal distance.
        let at = best.iter().position(|&(b, _)| s < b).unwrap_or(best.len());
        if at < k {
            best.insert(at, (s, pos));
            best.truncate(k);
        }
    }
    best.into_iter().map(|(_, p)| p).collect()
}

/// Evaluates descriptors (`keyframes.len() * dim` values, row i for keyframe i) under the protocol.
pub fn evaluate(keyframes: &[Keyframe], descriptors: &[f32], dim: usize) -> Result<Recall> {
    if dim == 0 || descriptors.len() != keyframes.len() * dim {
        return Err(Error::Invalid(format!(
            "evaluate: {} keyframes x dim {dim} needs {} descriptor values, got {}",
            keyframes.len(),
            keyframes.len() * dim,
            descriptors.len()
        )));
    }
    let db = build_database(keyframes);
    let row = |i: usize| &descriptors[i * dim..(i + 1) * dim];
    let db_rows: Vec<&[f32]> = db.entries.iter().map(|&e| row(e)).collect();
    let first: Vec<Option<usize>> = db
        .queries
        .iter()
        .map(|&q| {
            let found = top_k(row(q), &db_rows, TOP_K);
            found.iter().position(|&pos| {
                let e = &keyframes[db.entries[pos]];
                e.scan == keyframes[q].scan
                    && distance(&e.centroid, &keyframes[q].centroid) < REVISIT_RADIUS
            })
        })
        .collect();
    Ok(Recall {
        queries: first.len(),
        database: db.entries.len(),
        recall: cumulative_recall(&first),
        first_correct: first,
    })
}

/// Recall@1..=TOP_K in percent of queries whose first correct retrieval has the given rank
/// (`None`: none in the top [`TOP_K`]); all 0 without queries.
fn cumulative_recall(first_correct: &[Option<usize>]) -> [f64; TOP_K] {
    let n = first_correct.len();
    std::array::from_fn(|k| {
        let hits = first_correct
            .iter()
            .filter(|r| r.is_some_and(|r| r <= k))
            .count();
        if n == 0 {
            0.0
        } else {
            100.0 * hits as f64 / n as f64
        }
    })
}

/// Bins per channel of the colour histogram of [`handcrafted_descriptor`].
const COLOR_BINS: usize = 4;
/// Height bins of [`handcrafted_descriptor`], over [-HEIGHT_RANGE, HEIGHT_RANGE] metres.
const HEIGHT_BINS: usize = 16;
const HEIGHT_RANGE: f32 = 2.0;

/// Length of [`handcrafted_descriptor`]'s output.
pub const HANDCRAFTED_DIM: usize = COLOR_BINS * COLOR_BINS * COLOR_BINS + HEIGHT_BINS;

/// A hand-crafted baseline descriptor: a joint RGB histogram (4 bins per channel) and a histogram
/// of height, each normalised to sum 1, concatenated and L2-normalised.
///
/// Height is `-y` in the cloud's frame (ScanNet camera frames have y pointing down), relative to
/// the cloud's mean, 16 bins over [-2, 2] m; points outside are clamped to the end bins. A cloud
/// without colours has a zero colour block; an empty cloud gives the zero vector.
pub fn handcrafted_descriptor(cloud: &Cloud) -> Vec<f32> {
    let mut out = vec![0f32; HANDCRAFTED_DIM];
    let n = cloud.len();
    if n == 0 {
        return out;
    }
    let (colour, height) = out.split_at_mut(COLOR_BINS.pow(3));
    if let Some(cols) = &cloud.colors {
        let bin = |v: f32| ((v.clamp(0.0, 1.0) * COLOR_BINS as f32) as usize).min(COLOR_BINS - 1);
        for c in cols {
            colour[bin(c[0]) * COLOR_BINS * COLOR_BINS + bin(c[1]) * COLOR_BINS + bin(c[2])] +=
                1.0 / n as f32;
        }
    }
    let mean_y = cloud.points.iter().map(|p| p[1] as f64).sum::<f64>() / n as f64;
    for p in &cloud.points {
        let h = -(p[1] - mean_y as f32);
        let t = (h + HEIGHT_RANGE) / (2.0 * HEIGHT_RANGE) * HEIGHT_BINS as f32;
        height[(t.max(0.0) as usize).min(HEIGHT_BINS - 1)] += 1.0 / n as f32;
    }
    let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        out.iter_mut().for_each(|v| *v /= norm);
    }
    out
}

/// The first row of `descriptors` (`dim` wide) that holds a NaN or an infinity, if any: such a
/// row has no distance to anything, and a recall computed with it means nothing.
pub fn first_non_finite(descriptors: &[f32], dim: usize) -> Option<usize> {
    descriptors
        .chunks(dim.max(1))
        .position(|row| row.iter().any(|v| !v.is_finite()))
}

/// Descriptor rows with ids, as `aegis extract` (or any other method) writes them: a float32
/// `[rows, dim]` `.npy` and an ids file whose i-th id (`sceneXXXX_YY/<fid>`) names row i.
#[derive(Clone, Debug, PartialEq)]
pub struct DescriptorFile {
    /// The `.npy` file.
    pub npy: PathBuf,
    /// The ids file.
    pub ids_path: PathBuf,
    /// One id per row.
    pub ids: Vec<String>,
    /// Rows of the `.npy`.
    pub rows: usize,
    /// Descriptor dimension (columns of the `.npy`).
    pub dim: usize,
    /// `rows * dim` values, row-major.
    pub values: Vec<f32>,
}

impl DescriptorFile {
    /// Reads both files; [`align_descriptors`] checks that they fit together.
    pub fn read(npy: &Path, ids: &Path) -> Result<Self> {
        let ([rows, dim], values) = crate::data::npy::read_npy_f32(npy)?;
        Ok(DescriptorFile {
            npy: npy.to_path_buf(),
            ids_path: ids.to_path_buf(),
            ids: crate::data::npy::read_ids(ids)?,
            rows,
            dim,
            values,
        })
    }

    /// The rows as they fit together, or an error that names the file at fault: ids and rows
    /// that do not pair up, dimension 0, and an id given twice (whichever split it is of).
    fn check(&self) -> Result<()> {
        let (npy, ids) = (&self.npy, self.ids_path.display());
        if self.dim == 0 {
            return Err(Error::dataset(
                npy,
                format!(
                    "shape [{}, 0]: descriptors of dimension 0 (the ids in {ids} need rows of \
                     at least one value)",
                    self.rows
                ),
            ));
        }
        if self.rows != self.ids.len() || self.values.len() != self.rows * self.dim {
            return Err(Error::dataset(
                &self.ids_path,
                format!(
                    "{} ids for {} descriptor rows in {} (one id per row)",
                    self.ids.len(),
                    self.values.len() / self.dim,
                    npy.display()
                ),
            ));
        }
        let mut row_of: HashMap<&str, usize> = HashMap::with_capacity(self.rows);
        for (row, id) in self.ids.iter().enumerate() {
            if let Some(first) = row_of.insert(id, row) {
                return Err(Error::dataset(
                    &self.ids_path,
                    format!(
                        "id {id} appears twice (ids {} and {} of the file, counted from 1); each \
                         cloud needs one row",
                        first + 1,
                        row + 1
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// What [`align_descriptors`] gives.
#[derive(Clone, Debug, PartialEq)]
pub struct Aligned {
    /// `set.frames.len() * dim` values in the frame order of the set (what [`evaluate`] takes).
    pub descriptors: Vec<f32>,
    /// Rows left out: clouds of the data set that the set does not evaluate (other splits,
    /// skipped frames).
    pub ignored: usize,
}

/// The rows of `file` reordered to the frame order of `set`. Every frame of the set needs
/// exactly one row. A row whose id is not a frame of the set is left out when `is_cloud` says
/// it is a cloud of the data set (of another split, say: `aegis extract` on a whole ScanNetPR
/// root); otherwise it is an error, since a misspelt id would be silently unevaluated.
pub fn align_descriptors(
    set: &crate::data::scannetpr::SceneSet,
    file: &DescriptorFile,
    mut is_cloud: impl FnMut(&str) -> bool,
) -> Result<Aligned> {
    file.check()?;
    let dim = file.dim;
    let ids_file = &file.ids_path;
    let mut out = vec![f32::NAN; set.frames.len() * dim];
    let mut row_of: Vec<Option<usize>> = vec![None; set.frames.len()];
    let mut unknown = Vec::new();
    let mut ignored = 0;
    for (row, id) in file.ids.iter().enumerate() {
        match set.index_of(id) {
            Some(i) => {
                let values = &file.values[row * dim..(row + 1) * dim];
                // Only the rows evaluated: another split's rows are left out whatever they hold.
                if values.iter().any(|v| !v.is_finite()) {
                    return Err(Error::dataset(
                        &file.npy,
                        format!(
                            "row {row} (0-based; cloud {id}, id {} of {}) holds NaN or \
                             infinite values: no recall can be computed from it; check the \
                             method that wrote it",
                            row + 1,
                            ids_file.display()
                        ),
                    ));
                }
                row_of[i] = Some(row);
                out[i * dim..(i + 1) * dim].copy_from_slice(values);
            }
            None if is_cloud(id) => ignored += 1,
            None => unknown.push((row, id.as_str())),
        }
    }
    if let Some(&(row, first)) = unknown.first() {
        return Err(Error::dataset(
            ids_file,
            format!(
                "{} ids are clouds of no split of the data set (first: {first}, id {} of the \
                 file): misspelt, or descriptors of other clouds (an id is \
                 sceneXXXX_YY/<frame id>, as aegis extract writes them)",
                unknown.len(),
                row + 1
            ),
        ));
    }
    let missing: Vec<String> = row_of
        .iter()
        .enumerate()
        .filter(|(_, r)| r.is_none())
        .map(|(i, _)| set.frames[i].id())
        .collect();
    if !missing.is_empty() {
        return Err(Error::dataset(
            ids_file,
            format!(
                "no descriptor for {} clouds of this split (first: {})",
                missing.len(),
                missing[0]
            ),
        ));
    }
    Ok(Aligned {
        descriptors: out,
        ignored,
    })
}

/// Descriptors of every frame of `set` by `describe`, in frame order (the order
/// [`evaluate`] expects with `set.keyframes()`), with a progress bar when `progress`.
/// `describe` gets up to `batch` clouds at a time (read in frame order) and returns one
/// `dim`-wide descriptor per cloud; when a batch fails, its clouds are described one at a time
/// so that the error names the file at fault.
pub fn describe_split(
    set: &crate::data::scannetpr::SceneSet,
    dim: usize,
    progress: bool,
    batch: usize,
    mut describe: impl FnMut(&[Cloud]) -> Result<Vec<Vec<f32>>>,
) -> Result<Vec<f32>> {
    let bar = if progress {
        indicatif::ProgressBar::new(set.frames.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut out = Vec::with_capacity(set.frames.len() * dim);
    for frames in set.frames.chunks(batch.max(1)) {
        let clouds = frames
            .iter()
            .map(|f| {
                crate::data::ply::read_ply(&f.cloud, &crate::data::ply::ReadOptions::default())
            })
            .collect::<Result<Vec<_>>>()?;
        let named = |f: &crate::data::scannetpr::Frame, e: Error| Error::Dataset {
            path: f.cloud.clone(),
            problem: e.to_string(),
        };
        let rows = match describe(&clouds) {
            Ok(rows) => rows,
            Err(e) if clouds.len() == 1 => return Err(named(&frames[0], e)),
            Err(_) => {
                let mut rows = Vec::with_capacity(clouds.len());
                for (f, c) in frames.iter().zip(&clouds) {
                    rows.extend(describe(std::slice::from_ref(c)).map_err(|e| named(f, e))?);
                }
                rows
            }
        };
        if rows.len() != clouds.len() || rows.iter().any(|r| r.len() != dim) {
            return Err(Error::Invalid(format!(
                "describing {} clouds gave {} descriptors (widths {:?}, expected {dim})",
                clouds.len(),
                rows.len(),
                rows.iter().map(Vec::len).collect::<Vec<_>>()
            )));
        }
        out.extend(rows.into_iter().flatten());
        bar.inc(clouds.len() as u64);
    }
    bar.finish_and_clear();
    Ok(out)
}

/// [`describe_split`] for a method that describes one cloud at a time.
pub fn describe_split_each(
    set: &crate::data::scannetpr::SceneSet,
    dim: usize,
    progress: bool,
    mut describe: impl FnMut(&Cloud) -> Result<Vec<f32>>,
) -> Result<Vec<f32>> {
    describe_split(set, dim, progress, 1, |clouds| {
        clouds.iter().map(&mut describe).collect()
    })
}
