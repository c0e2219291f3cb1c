//! The clouds a training run reads: the keyframes of a ScanNetPR split, read from their PLY
//! files with NYU40 labels mapped to the 20 classes ([`nyu40_to_class`]: everything else is
//! -1, ignored by the loss), grouped into batches of B clouds in a seeded order, and read by a
//! background thread one batch ahead of the device ([`Prefetch`]).
//!
//! Capping (SPEC.md 2: at most `max_points` per cloud, seeded random subsampling) and stacking
//! happen when the pyramid is built ([`crate::ops::pyramid::level0`]), so that the cap's random
//! draw belongs to the batch seed.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

use crate::data::ply::{read_ply, ReadOptions};
use crate::data::scannetpr::{ScanNetPR, Split};
use crate::data::Cloud;
use crate::model::nyu40_to_class;
use crate::rng::Rng;
use crate::{Error, Result};

/// The clouds of one split.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    /// Cloud files (the zero-meaned `input_pcd_0mean/` clouds).
    pub paths: Vec<PathBuf>,
    /// Their ids, `sceneXXXX_YY/<fid>`.
    pub ids: Vec<String>,
}

impl Dataset {
    /// The keyframes of `split` under the ScanNetPR root `root`.
    pub fn open(root: &Path, split: Split) -> Result<Dataset> {
        let set = ScanNetPR::open(root)?.load_split(split)?;
        Ok(Dataset {
            paths: set.frames.iter().map(|f| f.cloud.clone()).collect(),
            ids: set.frames.iter().map(|f| f.id()).collect(),
        })
    }

    /// Number of clouds.
    pub fn len(&self) -> usize {
        self.paths.len()
    }

    /// No clouds.
    pub fn is_empty(&self) -> bool {
        self.paths.is_empty()
    }

    /// The cloud files of `indices`.
    pub fn select(&self, indices: &[usize]) -> Vec<PathBuf> {
        indices.iter().map(|&i| self.paths[i].clone()).collect()
    }
}

/// Map a cloud's NYU40 labels to classes (`0..20`, or -1 for ignored ids).
pub fn map_labels(cloud: &mut Cloud) {
    if let Some(l) = cloud.labels.as_mut() {
        l.iter_mut().for_each(|v| *v = nyu40_to_class(*v));
    }
}

/// Read a labelled training cloud: points, colours if present, and labels as the file has them
/// (NYU40 ids). The stage-1 trainer maps them to classes after the grid subsampling, whose
/// majority vote counts the file's ids as the reference's does (mapped first, every ignored id
/// would vote as one). A file without labels or without points is an error naming it.
pub fn read_labelled(path: &Path) -> Result<Cloud> {
    let cloud = read_ply(path, &ReadOptions::default())?;
    if cloud.is_empty() {
        return Err(Error::dataset(path, "the cloud has no points"));
    }
    if cloud.labels.is_none() {
        return Err(Error::dataset(
            path,
            "the cloud has no labels (a `class` or `label` vertex property); stage 1 trains \
             on labelled clouds",
        ));
    }
    Ok(cloud)
}

/// A seeded permutation of `0..n` (the epoch's order).
pub fn shuffled(n: usize, rng: &mut Rng) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    rng.shuffle(&mut order);
    order
}

/// Consecutive batches of at most `batch` indices.
pub fn batches(order: &[usize], batch: usize) -> Vec<Vec<usize>> {
    order.chunks(batch.max(1)).map(<[usize]>::to_vec).collect()
}

/// Reads batches of clouds on a background thread, one batch ahead of the consumer.
pub struct Prefetch {
    rx: Receiver<Result<Vec<Cloud>>>,
    handle: Option<JoinHandle<()>>,
}

impl Prefetch {
    /// Start reading `batches` (lists of cloud files) in order.
    pub fn start(batches: Vec<Vec<PathBuf>>) -> Prefetch {
        // One batch in the channel plus one being read: the device never waits on the disk
        // once the first batch is in, and memory stays at two batches.
        let (tx, rx) = sync_channel(1);
        let handle = std::thread::spawn(move || {
            for paths in batches {
                let clouds = paths
                    .iter()
                    .map(|p| read_labelled(p))
                    .collect::<Result<Vec<_>>>();
                if tx.send(clouds).is_err() {
                    return; // the consumer stopped early
                }
            }
        });
        Prefetch {
            rx,
            handle: Some(handle),
        }
    }
}

impl Iterator for Prefetch {
    type Item = Result<Vec<Cloud>>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.recv() {
            Ok(batch) => Some(batch),
            Err(_) => {
                // Every batch was sent; a panic in the reader is reported here.
                let panicked = self.handle.take().map(JoinHandle::join);
                match panicked {
                    Some(Err(_)) => Some(Err(Error::Invalid(
                        "the cloud-reading thread panicked".into(),
                    ))),
                    _ => None,
                }
            }
        }
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        // Unblock the reader (it sees a closed channel) before joining it.
        let (_, rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.rx, rx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
