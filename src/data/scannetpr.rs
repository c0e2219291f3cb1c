//! The ScanNetPR data set layout (SPEC.md section 6): split lists, keyframe clouds, poses and
//! world centroids, and the positive / negative lists recomputed from the centroids.
//!
//! ```text
//! ROOT/scans/sceneXXXX_YY/input_pcd_0mean/sceneXXXX_YY_<fid>_sub.ply   the network's input
//! ROOT/scans/sceneXXXX_YY/input_pcd/sceneXXXX_YY_<fid>_sub.ply         same cloud, not zero-meaned
//! ROOT/scans/sceneXXXX_YY/pose/<fid>.txt                               4x4 camera-to-world
//! ROOT/views/Tasks/Benchmark/scannetv2_{train,val,test}.txt             scene lists
//! ```
//!
//! The pickles under `VLAD_triplets/` are never read: the keyframes are the clouds present in
//! `input_pcd_0mean/`, and positives (< 2 m, same scan) and negatives (> 4 m, same scan) are
//! recomputed from the world centroids.
//!
//! Centroid cache: computing a centroid reads a PLY file, so each scene's centroids are stored in
//! `scans/<scene>/aegis_centroids.json`. An entry is reused only while the scene's frame list is
//! unchanged and its `input_pcd` file has the same size and modification time and its pose the
//! same 16 numbers;
//! otherwise the scene is recomputed and the file rewritten. A read-only data set works (the
//! write failure is ignored, the centroids are just recomputed next time).

use crate::data::npy::write_atomic;
use crate::data::ply::{read_ply, ReadOptions};
use crate::eval::Keyframe;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Positives: same scan, world centroid distance below this (metres).
pub const POSITIVE_RADIUS: f64 = 2.0;
/// Same-scan negatives: world centroid distance above this (metres).
pub const NEGATIVE_RADIUS: f64 = 4.0;
/// File name of the per-scene centroid cache.
pub const CENTROID_CACHE: &str = "aegis_centroids.json";

/// One of the three ScanNet v2 benchmark splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    /// `scannetv2_train.txt`.
    Train,
    /// `scannetv2_val.txt`.
    Val,
    /// `scannetv2_test.txt`.
    Test,
}

impl Split {
    /// All splits, in the order train, val, test.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// `train`, `val` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(Error::Invalid(format!(
                "unknown split {s:?}: use train, val or test"
            ))),
        }
    }
}

/// One keyframe cloud of a scan.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Scene (scan) name, `sceneXXXX_YY`.
    pub scene: String,
    /// Frame id, from the file name.
    pub frame: u32,
    /// The zero-meaned cloud (`input_pcd_0mean/`), the network's input.
    pub cloud: PathBuf,
    /// The un-meaned cloud (`input_pcd/`).
    pub raw: PathBuf,
    /// Camera-to-world pose, row-major.
    pub pose: [[f64; 4]; 4],
    /// World centroid: the pose applied to the mean of the `input_pcd` points.
    pub centroid: [f64; 3],
}

impl Frame {
    /// The id used in id lists: `sceneXXXX_YY/<fid>`.
    pub fn id(&self) -> String {
        format!("{}/{}", self.scene, self.frame)
    }

    /// The room: the first 9 characters of the scene name (`sceneXXXX`).
    pub fn room(&self) -> &str {
        room_of(&self.scene)
    }
}

/// The room of a scene: its first 9 characters (`sceneXXXX`), or the whole name if shorter.
pub fn room_of(scene: &str) -> &str {
    scene.get(..9).unwrap_or(scene)
}

/// The frame id of `sceneXXXX_YY_<fid>_sub.ply` for `scene` (the extension in any case, as
/// [`is_ply_name`] takes it), or `None` if the name differs.
pub fn parse_frame_id(scene: &str, file_name: &str) -> Option<u32> {
    const SUFFIX: &str = "_sub.ply";
    let stem = file_name.len().checked_sub(SUFFIX.len())?;
    if !file_name.get(stem..)?.eq_ignore_ascii_case(SUFFIX) {
        return None;
    }
    file_name[..stem]
        .strip_prefix(scene)?
        .strip_prefix('_')?
        .parse()
        .ok()
}

/// Whether a file name ends in `.ply`, in any case (`.PLY` too, as `aegis extract` reads).
pub fn is_ply_name(name: &str) -> bool {
    Path::new(name)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"))
}

/// The file `name` of folder `dir`, or when there is none, the one whose name differs only in
/// case (`_sub.ply` beside an input_pcd_0mean/ `_sub.PLY`); `dir/name` when neither exists.
fn twin(dir: &Path, name: &str) -> PathBuf {
    let exact = dir.join(name);
    if exact.exists() {
        return exact;
    }
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.eq_ignore_ascii_case(name))
        })
        .unwrap_or(exact)
}

/// Why `pose` (camera-to-world) cannot place a camera, or `None` when it is a rigid transform:
/// finite, a rotation block with orthonormal columns and determinant 1, and a bottom row
/// `0 0 0 1`. A transposed matrix (a column-major slip) fails on the bottom row.
pub fn pose_problem(pose: &[[f64; 4]; 4]) -> Option<String> {
    if pose.iter().flatten().any(|v| !v.is_finite()) {
        return Some("pose is not finite".into());
    }
    if (0..4).any(|c| (pose[3][c] - if c == 3 { 1.0 } else { 0.0 }).abs() > POSE_TOLERANCE) {
        return Some(format!(
            "pose is not a rigid transform: its bottom row is {:?}, not [0, 0, 0, 1]",
            pose[3]
        ));
    }
    let column = |c: usize| glam::DVec3::new(pose[0][c], pose[1][c], pose[2][c]);
    let (x, y, z) = (column(0), column(1), column(2));
    let worst = [
        x.dot(x) - 1.0,
        y.dot(y) - 1.0,
        z.dot(z) - 1.0,
        x.dot(y),
        y.dot(z),
        z.dot(x),
        x.cross(y).dot(z) - 1.0,
    ]
    .into_iter()
    .fold(0f64, |m, v| m.max(v.abs()));
    (worst > POSE_TOLERANCE).then(|| {
        format!(
            "pose is not a rigid transform: its rotation block is off a rotation by {worst:.3} \
             (columns not unit length, not orthogonal, or a mirror)"
        )
    })
}

/// How far a pose may be from a rigid transform (text poses carry 6-8 digits).
const POSE_TOLERANCE: f64 = 1e-3;

/// Reads a 4x4 pose text file (16 numbers, whitespace separated, row-major).
pub fn read_pose(path: &Path) -> Result<[[f64; 4]; 4]> {
    let text = crate::data::read_text(path)?;
    let nums: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::dataset(path, format!("pose is not 16 numbers: {e}")))?;
    if nums.len() != 16 {
        return Err(Error::dataset(
            path,
            format!("pose has {} numbers, a 4x4 matrix needs 16", nums.len()),
        ));
    }
    let mut m = [[0f64; 4]; 4];
    for (i, v) in nums.into_iter().enumerate() {
        m[i / 4][i % 4] = v;
    }
    Ok(m)
}

/// Writes a pose in the ScanNet text format (4 lines of 4 numbers).
pub fn write_pose(path: &Path, pose: &[[f64; 4]; 4]) -> Result<()> {
    let text: String = pose
        .iter()
        .map(|r| format!("{:.9} {:.9} {:.9} {:.9}\n", r[0], r[1], r[2], r[3]))
        .collect();
    write_atomic(path, text.as_bytes())
}

/// The world centroid of camera-frame `points` under a camera-to-world `pose`: the pose applied
/// to their mean (the mean of the mapped points, since the map is affine). `None` when empty.
pub fn world_centroid(points: &[[f32; 3]], pose: &[[f64; 4]; 4]) -> Option<[f64; 3]> {
    if points.is_empty() {
        return None;
    }
    let mut m = [0f64; 3];
    for p in points {
        for a in 0..3 {
            m[a] += p[a] as f64;
        }
    }
    let m = m.map(|s| s / points.len() as f64);
    Some([0, 1, 2].map(|r| pose[r][0] * m[0] + pose[r][1] * m[1] + pose[r][2] * m[2] + pose[r][3]))
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// A ScanNetPR root folder.
#[derive(Clone, Debug)]
pub struct ScanNetPR {
    root: PathBuf,
    cache: bool,
}

/// The keyframes of a set of scenes (usually one split), ordered by scene then frame id.
#[derive(Clone, Debug, Default)]
pub struct SceneSet {
    /// All usable keyframes.
    pub frames: Vec<Frame>,
    /// Each loaded scene and its range in `frames`, in the order asked for.
    pub scenes: Vec<(String, Range<usize>)>,
    /// What was left out and why: a scene name (no usable keyframe) or a frame id.
    pub skipped: Vec<(String, String)>,
}

impl SceneSet {
    /// The keyframes as the evaluation protocol sees them (same order as `frames`).
    pub fn keyframes(&self) -> Vec<Keyframe> {
        self.frames
            .iter()
            .map(|f| Keyframe {
                scan: f.scene.clone(),
                frame: f.frame,
                centroid: f.centroid,
                camera: crate::eval::camera_axes(&f.pose),
            })
            .collect()
    }

    /// The range in `frames` of the scan that holds frame `i`.
    fn scan_range(&self, i: usize) -> Range<usize> {
        self.scenes
            .iter()
            .find(|(_, r)| r.contains(&i))
            .map(|(_, r)| r.clone())
            .unwrap_or(i..i + 1)
    }

    /// Positives of frame `i`: other frames of its scan with centroid distance < 2 m.
    pub fn positives(&self, i: usize) -> Vec<usize> {
        let c = self.frames[i].centroid;
        self.scan_range(i)
            .filter(|&j| j != i && distance(&self.frames[j].centroid, &c) < POSITIVE_RADIUS)
            .collect()
    }

    /// Same-scan negatives of frame `i`: frames of its scan with centroid distance > 4 m.
    pub fn negatives(&self, i: usize) -> Vec<usize> {
        let c = self.frames[i].centroid;
        self.scan_range(i)
            .filter(|&j| distance(&self.frames[j].centroid, &c) > NEGATIVE_RADIUS)
            .collect()
    }

    /// The index of the frame with id `sceneXXXX_YY/<fid>`.
    pub fn index_of(&self, id: &str) -> Option<usize> {
        let (scene, fid) = id.rsplit_once('/')?;
        let fid: u32 = fid.parse().ok()?;
        let (_, r) = self.scenes.iter().find(|(s, _)| s == scene)?;
        let r = r.clone();
        self.frames[r.clone()]
            .binary_search_by_key(&fid, |f| f.frame)
            .ok()
            .map(|k| r.start + k)
    }
}

/// The scenes that the split files list and the clouds of those scenes (listed lazily, one
/// scene's `input_pcd_0mean/` at a time): whether an id (`sceneXXXX_YY/<fid>`) names a cloud of
/// some split, including frames that a split skips.
#[derive(Clone, Debug)]
pub struct SplitIndex {
    scans: PathBuf,
    listed: HashSet<String>,
    frames: HashMap<String, HashSet<u32>>,
}

impl SplitIndex {
    /// Whether `id` is a cloud in `input_pcd_0mean/` of a scene that some split file lists.
    pub fn is_cloud(&mut self, id: &str) -> bool {
        let Some((scene, fid)) = id.rsplit_once('/') else {
            return false;
        };
        let Ok(fid) = fid.parse::<u32>() else {
            return false;
        };
        if !self.listed.contains(scene) {
            return false;
        }
        let scans = &self.scans;
        self.frames
            .entry(scene.to_string())
            .or_insert_with(|| {
                let dir = scans.join(scene).join("input_pcd_0mean");
                std::fs::read_dir(dir)
                    .map(|entries| {
                        entries
                            .flatten()
                            .filter_map(|e| parse_frame_id(scene, e.file_name().to_str()?))
                            .collect()
                    })
                    .unwrap_or_default()
            })
            .contains(&fid)
    }
}

/// One cached centroid (see the module docs for when it is reused).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
struct CacheEntry {
    frame: u32,
    bytes: u64,
    /// Modification time of the `input_pcd` file, nanoseconds since the Unix epoch (0 where the
    /// file system keeps none): a cloud edited in place keeps its size.
    modified_ns: u64,
    pose: [f64; 16],
    centroid: [f64; 3],
}

#[derive(Serialize, Deserialize, Debug)]
struct CacheFile {
    version: u32,
    frames: Vec<CacheEntry>,
}

/// The clouds of one scene before their centroids are known.
struct Listing {
    frame: u32,
    cloud: PathBuf,
    raw: PathBuf,
    pose: [[f64; 4]; 4],
    bytes: u64,
    modified_ns: u64,
}

impl ScanNetPR {
    /// Opens a ScanNetPR root; it must hold a `scans/` folder.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let scans = root.join("scans");
        if !root.is_dir() {
            let what = if root.exists() {
                "a file, not a folder"
            } else {
                "no such folder"
            };
            return Err(Error::dataset(
                &root,
                format!(
                    "{what} (a ScanNetPR root is a folder holding scans/ and views/; `aegis \
                     synth --out DIR` writes one)"
                ),
            ));
        }
        if !scans.is_dir() {
            return Err(Error::dataset(
                &scans,
                "not a ScanNetPR root: no scans/ folder (generate one with `aegis synth --out DIR`)",
            ));
        }
        Ok(ScanNetPR { root, cache: true })
    }

    /// Neither reads nor writes the centroid cache.
    pub fn without_cache(mut self) -> Self {
        self.cache = false;
        self
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `views/Tasks/Benchmark/scannetv2_<split>.txt`.
    pub fn split_file(&self, split: Split) -> PathBuf {
        self.root
            .join("views/Tasks/Benchmark")
            .join(format!("scannetv2_{}.txt", split.name()))
    }

    /// The folder of one scene.
    pub fn scene_dir(&self, scene: &str) -> PathBuf {
        self.root.join("scans").join(scene)
    }

    /// Scenes of `split` that another split's list names too, with that split: a model trained
    /// on the one has seen them in the other. Lists that are absent or unreadable are left out
    /// (the commands that need them report them).
    pub fn shared_scenes(&self, split: Split) -> Vec<(String, Split)> {
        let Ok(names) = self.scene_names(split) else {
            return Vec::new();
        };
        let mut shared = Vec::new();
        for other in Split::ALL.into_iter().filter(|&o| o != split) {
            let Ok(theirs) = self.scene_names(other) else {
                continue;
            };
            let theirs: HashSet<&str> = theirs.iter().map(String::as_str).collect();
            shared.extend(
                names
                    .iter()
                    .filter(|n| theirs.contains(n.as_str()))
                    .map(|n| (n.clone(), other)),
            );
        }
        shared
    }

    /// The scene names listed for `split`. A scene listed twice is an error: its keyframes
    /// would count twice.
    pub fn scene_names(&self, split: Split) -> Result<Vec<String>> {
        let path = self.split_file(split);
        let text = crate::data::read_text(&path).map_err(|e| match e {
            Error::Io { error, .. } => Error::dataset(
                &path,
                format!("cannot read the {} split list: {error}", split.name()),
            ),
            other => other,
        })?;
        let mut names: Vec<String> = Vec::new();
        let mut line_of: HashMap<&str, usize> = HashMap::new();
        for (i, line) in text.lines().enumerate() {
            let name = line.trim();
            if name.is_empty() {
                continue;
            }
            if let Some(first) = line_of.insert(name, i + 1) {
                return Err(Error::dataset(
                    &path,
                    format!(
                        "scene {name} is listed twice (lines {first} and {}); \
                         its keyframes would count twice",
                        i + 1
                    ),
                ));
            }
            names.push(name.to_string());
        }
        Ok(names)
    }

    /// What tells a cloud of some split of this data set from an id that names none
    /// ([`SplitIndex`]): reads the split files that exist.
    pub fn split_index(&self) -> Result<SplitIndex> {
        let mut listed = HashSet::new();
        for split in Split::ALL {
            if self.split_file(split).is_file() {
                listed.extend(self.scene_names(split)?);
            }
        }
        Ok(SplitIndex {
            scans: self.root.join("scans"),
            listed,
            frames: HashMap::new(),
        })
    }

    /// Loads every scene of `split`.
    pub fn load_split(&self, split: Split) -> Result<SceneSet> {
        let names = self.scene_names(split)?;
        self.load_scenes(&names)
    }

    /// Loads the named scenes (keyframes, poses, centroids); a scene named twice is an error. A
    /// scene without a usable keyframe is skipped, with the reason in [`SceneSet::skipped`].
    pub fn load_scenes(&self, names: &[String]) -> Result<SceneSet> {
        let mut set = SceneSet::default();
        let mut seen = HashSet::new();
        for name in names {
            if !seen.insert(name.as_str()) {
                return Err(Error::Invalid(format!(
                    "scene {name} is asked for twice; its keyframes would count twice"
                )));
            }
            let frames = self.load_scene(name, &mut set.skipped)?;
            if frames.is_empty() {
                let why = self.why_no_keyframe(name);
                set.skipped.push((name.clone(), why));
                continue;
            }
            let start = set.frames.len();
            set.frames.extend(frames);
            set.scenes.push((name.clone(), start..set.frames.len()));
        }
        Ok(set)
    }

    /// Why a scene gave no usable keyframe, naming the folder when it is the folder.
    fn why_no_keyframe(&self, scene: &str) -> String {
        let meaned = self.scene_dir(scene).join("input_pcd_0mean");
        let has_ply = std::fs::read_dir(&meaned).ok().map(|entries| {
            entries
                .flatten()
                .any(|e| is_ply_name(&e.file_name().to_string_lossy()))
        });
        match has_ply {
            None => format!(
                "no usable keyframe: the cloud folder {} is missing",
                meaned.display()
            ),
            Some(false) => format!(
                "no usable keyframe: the cloud folder {} holds no .ply cloud",
                meaned.display()
            ),
            Some(true) => "no usable keyframe: each of its clouds is skipped".to_string(),
        }
    }

    /// The usable frames of one scene, sorted by frame id; unusable ones go to `skipped`.
    fn load_scene(&self, scene: &str, skipped: &mut Vec<(String, String)>) -> Result<Vec<Frame>> {
        let dir = self.scene_dir(scene);
        if !dir.is_dir() {
            let why = if dir.exists() {
                "scene listed in the split file is not a folder"
            } else {
                "scene folder listed in the split file is missing"
            };
            return Err(Error::dataset(&dir, why));
        }
        let listing = self.list_scene(scene, &dir, skipped)?;
        let cache_path = dir.join(CENTROID_CACHE);
        let cached = if self.cache {
            read_cache(&cache_path, &listing)
        } else {
            None
        };
        let centroids = match cached {
            Some(c) => c,
            None => {
                let c = listing
                    .iter()
                    .map(|l| {
                        let cloud = read_ply(&l.raw, &ReadOptions::default())?;
                        Ok(world_centroid(&cloud.points, &l.pose))
                    })
                    .collect::<Result<Vec<_>>>()?;
                if self.cache {
                    write_cache(&cache_path, &listing, &c);
                }
                c
            }
        };
        let mut frames = Vec::with_capacity(listing.len());
        for (l, c) in listing.into_iter().zip(centroids) {
            match c {
                Some(centroid) => frames.push(Frame {
                    scene: scene.to_string(),
                    frame: l.frame,
                    cloud: l.cloud,
                    raw: l.raw,
                    pose: l.pose,
                    centroid,
                }),
                None => skipped.push((format!("{scene}/{}", l.frame), "empty cloud".into())),
            }
        }
        Ok(frames)
    }

    /// The clouds of `input_pcd_0mean/`, with their `input_pcd/` twins and poses checked.
    fn list_scene(
        &self,
        scene: &str,
        dir: &Path,
        skipped: &mut Vec<(String, String)>,
    ) -> Result<Vec<Listing>> {
        let meaned = dir.join("input_pcd_0mean");
        // A missing folder leaves the scene without keyframes (reported by `load_scenes`);
        // one that exists but cannot be read is an error.
        let entries = match std::fs::read_dir(&meaned) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(Error::io(&meaned, e)),
        };
        let mut paths = entries
            .map(|e| e.map(|e| e.path()))
            .collect::<std::io::Result<Vec<_>>>()
            .map_err(|e| Error::io(&meaned, e))?;
        // Sorted, so that the first problem reported does not depend on the file system.
        paths.sort();
        let mut out = Vec::new();
        let mut listed = HashSet::new();
        for path in paths {
            let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if !is_ply_name(name) {
                continue;
            }
            let frame = parse_frame_id(scene, name).ok_or_else(|| {
                Error::dataset(
                    &path,
                    format!("cloud name is not {scene}_<frame id>_sub.ply"),
                )
            })?;
            listed.insert(frame);
            let raw = twin(&dir.join("input_pcd"), name);
            let meta = std::fs::metadata(&raw).map_err(|_| {
                Error::dataset(
                    &raw,
                    "missing cloud (input_pcd/ is needed for the centroid)",
                )
            })?;
            let bytes = meta.len();
            let modified_ns = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos() as u64);
            let pose_path = dir.join("pose").join(format!("{frame}.txt"));
            if !pose_path.is_file() {
                let why = if pose_path.exists() {
                    "the pose is not a file"
                } else {
                    "missing pose"
                };
                return Err(Error::dataset(&pose_path, why));
            }
            let pose = read_pose(&pose_path)?;
            // ScanNet marks frames without tracking by -inf poses: unusable, not fatal.
            if let Some(why) = pose_problem(&pose) {
                skipped.push((format!("{scene}/{frame}"), why));
                continue;
            }
            out.push(Listing {
                frame,
                cloud: path,
                raw,
                pose,
                bytes,
                modified_ns,
            });
        }
        // A keyframe of input_pcd/ whose network input is missing is told, not dropped
        // unseen (it would leave the recall's denominator without a word).
        if let Ok(entries) = std::fs::read_dir(dir.join("input_pcd")) {
            let mut orphans: Vec<(u32, String)> = entries
                .flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_str()?.to_string();
                    let frame = parse_frame_id(scene, &name).filter(|_| is_ply_name(&name))?;
                    (!listed.contains(&frame)).then_some((frame, name))
                })
                .collect();
            orphans.sort();
            for (frame, name) in orphans {
                skipped.push((
                    format!("{scene}/{frame}"),
                    format!("input_pcd/{name} has no input_pcd_0mean/ twin (the network's input)"),
                ));
            }
        }
        out.sort_by_key(|l| l.frame);
        // `..._105_sub.ply` and `..._0105_sub.ply` are one frame id: its keyframe would count
        // twice, and an ids file could name only one of them.
        if let Some(w) = out.windows(2).find(|w| w[0].frame == w[1].frame) {
            return Err(Error::dataset(
                &w[1].cloud,
                format!(
                    "frame {} again: {} is the same frame id",
                    w[0].frame,
                    w[0].cloud.display()
                ),
            ));
        }
        Ok(out)
    }
}

fn flat(pose: &[[f64; 4]; 4]) -> [f64; 16] {
    let mut f = [0f64; 16];
    for (i, v) in pose.iter().flatten().enumerate() {
        f[i] = *v;
    }
    f
}

/// Version of the cache file (1 had no modification times: such files are recomputed).
const CACHE_VERSION: u32 = 2;

/// The cached centroids when the cache matches `listing` exactly, else `None`.
fn read_cache(path: &Path, listing: &[Listing]) -> Option<Vec<Option<[f64; 3]>>> {
    let text = std::fs::read_to_string(path).ok()?;
    let file: CacheFile = serde_json::from_str(&text).ok()?;
    if file.version != CACHE_VERSION || file.frames.len() != listing.len() {
        return None;
    }
    listing
        .iter()
        .zip(&file.frames)
        .map(|(l, e)| {
            let same = e.frame == l.frame
                && e.bytes == l.bytes
                && e.modified_ns == l.modified_ns
                && e.pose == flat(&l.pose);
            same.then_some(Some(e.centroid))
        })
        .collect()
}

/// Best-effort write of the cache (empty clouds are not cached, so they are re-read next time).
fn write_cache(path: &Path, listing: &[Listing], centroids: &[Option<[f64; 3]>]) {
    if centroids.iter().any(Option::is_none) {
        return;
    }
    let frames = listing
        .iter()
        .zip(centroids)
        .filter_map(|(l, c)| {
            c.map(|centroid| CacheEntry {
                frame: l.frame,
                bytes: l.bytes,
                modified_ns: l.modified_ns,
                pose: flat(&l.pose),
                centroid,
            })
        })
        .collect();
    let file = CacheFile {
        version: CACHE_VERSION,
        frames,
    };
    if let Ok(text) = serde_json::to_string(&file) {
        // A read-only data set is fine: the centroids are recomputed next time.
        let _ = write_atomic(path, text.as_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ids_and_rooms() {
        assert_eq!(
            parse_frame_id("scene0707_00", "scene0707_00_15_sub.ply"),
            Some(15)
        );
        assert_eq!(
            parse_frame_id("scene0707_00", "scene0707_01_15_sub.ply"),
            None
        );
        assert_eq!(
            parse_frame_id("scene0707_00", "scene0707_00_x_sub.ply"),
            None
        );
        assert_eq!(parse_frame_id("scene0707_00", "scene0707_00_15.ply"), None);
        assert_eq!(room_of("scene0707_02"), "scene0707");
        assert_eq!("test".parse::<Split>().unwrap(), Split::Test);
        assert!("dev".parse::<Split>().is_err());
    }

    #[test]
    fn centroid_applies_the_pose_to_the_mean() {
        let pose = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let c = world_centroid(&[[1.0, 0.0, 0.0], [3.0, 2.0, 4.0]], &pose).unwrap();
        // Mean (2, 1, 2) -> (-1 + 1, 2 + 2, 2 + 3).
        assert_eq!(c, [0.0, 4.0, 5.0]);
        assert!(world_centroid(&[], &pose).is_none());
    }
}
