//! The KPConv input pyramid of SPEC.md section 2: the grids, radii and limits of each level,
//! and the host-side form of a built pyramid. The device builds it in [`crate::ops::pyramid`];
//! [`crate::cpu::pyramid`] is the reference.

/// Number of levels in the encoder.
pub const LEVELS: usize = 5;

/// Grid sizes and neighbourhood radii of the five levels.
#[derive(Clone, Debug, PartialEq)]
pub struct PyramidSpec {
    /// Grid size of level l (0.04 * 2^l).
    pub dl: [f32; LEVELS],
    /// Conv neighbourhood radius of level l: 2.5 dl for the rigid levels 0-1, 6.0 dl for the
    /// deformable levels 2-4. Pool neighbours of l -> l+1 use the radius of level l, and
    /// upsampling (l+1 -> l) searches within twice that.
    pub radius: [f32; LEVELS],
}

impl Default for PyramidSpec {
    fn default() -> Self {
        let dl = [0.04f32, 0.08, 0.16, 0.32, 0.64];
        let factor = [2.5f32, 2.5, 6.0, 6.0, 6.0];
        PyramidSpec {
            dl,
            radius: [0, 1, 2, 3, 4].map(|l| dl[l] * factor[l]),
        }
    }
}

/// Neighbour limits per level (conv and pool neighbours of level l use `limits[l]`); `None`
/// keeps every neighbour.
pub type Limits = Option<[usize; LEVELS]>;

/// A neighbour matrix on the host: `index[q * stride + j]`, shadow-padded with the number of
/// supports. Only the first `width[cloud]` columns belong to a cloud's matrix (KPConv's width:
/// min(limit, largest count in that cloud)).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HostNeighbors {
    /// Row stride.
    pub stride: usize,
    /// Support indices.
    pub index: Vec<u32>,
    /// Neighbours per query before truncation (0 or 1 for nearest-only upsampling).
    pub count: Vec<u32>,
    /// Matrix width per cloud.
    pub width: Vec<usize>,
}

/// One level of a pyramid on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct HostLevel {
    /// Stacked points.
    pub points: Vec<[f32; 3]>,
    /// Points per cloud.
    pub lengths: Vec<usize>,
    /// Conv neighbours within the level.
    pub neighbors: HostNeighbors,
    /// Pool neighbours: for each point of the next level, points of this level (not on the last).
    pub pools: Option<HostNeighbors>,
    /// Upsampling: for each point of this level, the nearest point of the next level within
    /// twice the pool radius, or the shadow index (stride 1; not on the last level). Its
    /// `count` is 1 where a row has a neighbour and 0 for a shadow row (a nearest-only search
    /// does not count the others).
    pub upsamples: Option<HostNeighbors>,
}

/// A whole pyramid on the host, with the level-0 features' sources.
#[derive(Clone, Debug, PartialEq)]
pub struct HostPyramid {
    /// Levels 0..5.
    pub levels: Vec<HostLevel>,
    /// Level-0 colours, when the input had them.
    pub colors: Option<Vec<[f32; 3]>>,
    /// Level-0 labels, when the input had them.
    pub labels: Option<Vec<i32>>,
    /// The limits used.
    pub limits: [usize; LEVELS],
}

/// Per-cloud widths: min(limit, largest count in the cloud).
pub fn widths(count: &[u32], lengths: &[usize], limit: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(lengths.len());
    let mut start = 0;
    for &l in lengths {
        let m = count[start..start + l].iter().copied().max().unwrap_or(0) as usize;
        out.push(m.min(limit));
        start += l;
    }
    out
}

/// Statistics of one level's conv neighbourhoods (for `aegis pyramid` and calibration).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct LevelStats {
    /// Points in the level.
    pub points: usize,
    /// Grid size.
    pub dl: f32,
    /// Neighbourhood radius.
    pub radius: f32,
    /// Limit applied.
    pub limit: usize,
    /// Mean neighbour count before truncation.
    pub mean_neighbors: f64,
    /// Largest neighbour count before truncation.
    pub max_neighbors: u32,
    /// Share of neighbourhoods the limit cut.
    pub truncated_fraction: f64,
}

impl HostPyramid {
    /// Per-level statistics of the conv neighbourhoods.
    pub fn stats(&self, spec: &PyramidSpec) -> Vec<LevelStats> {
        self.levels
            .iter()
            .enumerate()
            .map(|(l, lv)| {
                let c = &lv.neighbors.count;
                let n = c.len().max(1) as f64;
                LevelStats {
                    points: lv.points.len(),
                    dl: spec.dl[l],
                    radius: spec.radius[l],
                    limit: self.limits[l],
                    mean_neighbors: c.iter().map(|&x| x as f64).sum::<f64>() / n,
                    max_neighbors: c.iter().copied().max().unwrap_or(0),
                    truncated_fraction: c.iter().filter(|&&x| x as usize > self.limits[l]).count()
                        as f64
                        / n,
                }
            })
            .collect()
    }
}

/// The neighbour limit at which `ratio` of the neighbourhoods are not truncated: the smallest
/// L with at least `ratio` of the counts <= L (KPConv's calibration).
pub fn calibrate_limit(counts: &[u32], ratio: f64) -> usize {
    if counts.is_empty() {
        return 1;
    }
    let mut sorted = counts.to_vec();
    sorted.sort_unstable();
    let k = ((ratio * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    (sorted[k - 1] as usize).max(1)
}

/// Clouds [`Calibration::measure`] reads and counts a pass.
pub const MEASURE_BATCH: usize = 16;

/// File name of the neighbour-limit calibration, written beside a data set.
pub const CALIBRATION_FILE: &str = "aegis_neighbor_limits.json";

/// Neighbour limits calibrated on a sample of a data set (`aegis calibrate`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// Limit per level.
    pub limits: [usize; LEVELS],
    /// Share of neighbourhoods left untouched by each limit.
    pub ratio: f64,
    /// Clouds measured.
    pub clouds: usize,
    /// Point cap applied to each cloud before the pyramid.
    pub max_points: Option<usize>,
}

impl Calibration {
    /// Limits from per-level neighbour counts.
    pub fn from_counts(
        counts: &[Vec<u32>; LEVELS],
        ratio: f64,
        clouds: usize,
        max_points: Option<usize>,
    ) -> Self {
        Calibration {
            limits: std::array::from_fn(|l| calibrate_limit(&counts[l], ratio)),
            ratio,
            clouds,
            max_points,
        }
    }

    /// Measures the limits on the clouds `paths`: each read, grid-subsampled and capped at
    /// `max_points` with `seed` (as training and description do), then counted on the device,
    /// [`MEASURE_BATCH`] clouds a pass; `progress` gets the clouds done after each pass.
    pub fn measure(
        gpu: &crate::gpu::Gpu,
        paths: &[std::path::PathBuf],
        max_points: Option<usize>,
        seed: u64,
        ratio: f64,
        progress: &mut dyn FnMut(usize),
    ) -> crate::Result<Self> {
        use crate::ops::pyramid::{level0, neighbor_counts, PyramidConfig};
        let cfg = PyramidConfig {
            spec: PyramidSpec::default(),
            limits: None,
            max_points,
            seed,
        };
        let mut counts: [Vec<u32>; LEVELS] = Default::default();
        for chunk in paths.chunks(MEASURE_BATCH) {
            let clouds = chunk
                .iter()
                .map(|p| crate::data::ply::read_ply(p, &Default::default()))
                .collect::<crate::Result<Vec<_>>>()?;
            if let Some(i) = clouds.iter().position(|c| c.is_empty()) {
                return Err(crate::Error::dataset(&chunk[i], "the cloud has no points"));
            }
            let l0 = level0(gpu, &clouds, &cfg)?;
            let c = neighbor_counts(gpu, &l0, &cfg.spec)?;
            for l in 0..LEVELS {
                counts[l].extend_from_slice(&c[l]);
            }
            progress(chunk.len());
        }
        Ok(Self::from_counts(&counts, ratio, paths.len(), max_points))
    }

    /// Write `dir/aegis_neighbor_limits.json` atomically.
    pub fn save(&self, dir: &std::path::Path) -> crate::Result<std::path::PathBuf> {
        let path = dir.join(CALIBRATION_FILE);
        let json =
            serde_json::to_vec_pretty(self).map_err(|e| crate::Error::Invalid(e.to_string()))?;
        crate::data::npy::write_atomic(&path, &json)?;
        Ok(path)
    }

    /// Read `dir/aegis_neighbor_limits.json`; `Ok(None)` when there is none.
    pub fn load(dir: &std::path::Path) -> crate::Result<Option<Calibration>> {
        let path = dir.join(CALIBRATION_FILE);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(crate::Error::io(path, e)),
        };
        let cal: Calibration = serde_json::from_slice(&bytes).map_err(|e| {
            crate::Error::dataset(&path, format!("not a neighbour-limit calibration: {e}"))
        })?;
        if cal.limits.contains(&0) {
            return Err(crate::Error::dataset(
                path,
                format!(
                    "neighbour limits {:?}: every level needs a limit of at least 1 \
                     (run aegis calibrate again, or pass --limits)",
                    cal.limits
                ),
            ));
        }
        Ok(Some(cal))
    }
}
