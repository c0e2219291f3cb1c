//! Turning command-line inputs into a list of clouds: files as given, folders searched for
//! `.ply` files, a ScanNetPR root reduced to its network inputs (`input_pcd_0mean/`), in a
//! sorted, reproducible order; and disjoint shards of that list for job runners.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Appends the `.ply` files under `dir` to `out`. `seen` holds the folders already walked (their
/// canonical paths): a folder that symlinks lead to more than once, or a symlink back up the
/// tree, is walked once, so loops end and each file is listed once.
fn walk(dir: &Path, out: &mut Vec<PathBuf>, seen: &mut HashSet<PathBuf>) -> Result<()> {
    if !seen.insert(std::fs::canonicalize(dir).map_err(|e| Error::io(dir, e))?) {
        return Ok(());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .map(|e| e.map(|e| e.path()).map_err(|err| Error::io(dir, err)))
        .collect::<Result<_>>()?;
    entries.sort_by(|a, b| natural_order(a, b));
    // In a ScanNetPR scan, input_pcd/ holds the same clouds un-meaned: the network reads
    // input_pcd_0mean/ only.
    let named = |name: &str| {
        entries
            .iter()
            .any(|p| p.file_name().is_some_and(|n| n == name))
    };
    let has_zero_mean = named("input_pcd_0mean");
    // A ScanNetPR root (scans/ beside views/) is read from scans/ alone: a copy of a data set
    // kept inside it (a demo's data/, say) would give every cloud id twice.
    let is_root = named("scans") && named("views");
    // A scan without its network inputs: its un-meaned clouds would be described under the
    // scan's ids, as if they were the inputs.
    if !has_zero_mean && named("input_pcd") && named("pose") {
        return Err(Error::dataset(
            dir,
            "a ScanNetPR scan folder with input_pcd/ but no input_pcd_0mean/, the clouds the \
             network reads; give input_pcd/ itself to describe the un-meaned clouds",
        ));
    }
    for p in entries {
        if is_root && p.file_name().is_none_or(|n| n != "scans") {
            continue;
        }
        if p.is_dir() {
            if has_zero_mean && p.file_name().is_some_and(|n| n == "input_pcd") {
                continue;
            }
            walk(&p, out, seen)?;
        } else if p
            .file_name()
            .is_some_and(|n| crate::data::scannetpr::is_ply_name(&n.to_string_lossy()))
        {
            out.push(p);
        }
    }
    Ok(())
}

/// Paths in "natural" order: runs of digits compare as numbers, so a scan's frames come as
/// 0, 15, 30, 120 (not 0, 120, 15, 30); equal numbers spelt differently (`015`, `15`) and
/// everything else compare as text.
fn natural_order(a: &Path, b: &Path) -> std::cmp::Ordering {
    fn chunks(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (sa, sb) = (a.to_string_lossy(), b.to_string_lossy());
    let (ca, cb) = (chunks(&sa), chunks(&sb));
    for (x, y) in ca.iter().zip(&cb) {
        let ord = match (x, y) {
            ((true, x), (true, y)) => {
                let (tx, ty) = (x.trim_start_matches('0'), y.trim_start_matches('0'));
                tx.len().cmp(&ty.len()).then_with(|| tx.cmp(ty))
            }
            ((_, x), (_, y)) => x.cmp(y),
        };
        if ord != std::cmp::Ordering::Equal {
            return ord;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| sa.cmp(&sb))
}

/// Every cloud named by `inputs`: a file is taken as it is; a folder (a ScanNetPR root, a scan,
/// any tree) contributes its `.ply` files in natural order (frame 15 before frame 120). A path
/// that does not exist is an error naming it.
pub fn expand(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut seen = HashSet::new();
    for p in inputs {
        if p.is_dir() {
            walk(p, &mut out, &mut seen)?;
        } else if p.exists() {
            out.push(p.clone());
        } else {
            return Err(Error::dataset(p, "no such file or folder"));
        }
    }
    Ok(out)
}

/// A shard `I/N` of a list (0-based I): the I-th of N consecutive parts whose sizes differ by
/// at most one, so the N shards are disjoint, cover the list, and concatenated in shard order
/// give the list itself (the rows of the run without `--shard`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = Error;

    fn from_str(s: &str) -> Result<Shard> {
        let bad = || {
            Error::Invalid(format!(
                "--shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4"
            ))
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// This shard's part of `list`.
    pub fn of<T: Clone>(&self, list: &[T]) -> Vec<T> {
        let at = |i: usize| i * list.len() / self.count;
        list[at(self.index)..at(self.index + 1)].to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_are_disjoint_and_cover() {
        let list: Vec<usize> = (0..23).collect();
        let parts: Vec<Vec<usize>> = (0..4)
            .map(|i| Shard { index: i, count: 4 }.of(&list))
            .collect();
        let sizes: Vec<usize> = parts.iter().map(Vec::len).collect();
        assert_eq!(sizes, [5, 6, 6, 6]);
        // Concatenated in shard order: the list itself.
        assert_eq!(parts.concat(), list);
        // More shards than entries: the extra ones are empty, the rest still cover the list.
        let wide: Vec<Vec<usize>> = (0..8)
            .map(|i| Shard { index: i, count: 8 }.of(&list[..3]))
            .collect();
        assert_eq!(wide.concat(), [0, 1, 2]);
        assert_eq!(wide.iter().filter(|p| p.is_empty()).count(), 5);
        assert!("4/4".parse::<Shard>().is_err());
        assert!("x".parse::<Shard>().is_err());
        assert_eq!(
            "1/3".parse::<Shard>().unwrap(),
            Shard { index: 1, count: 3 }
        );
    }

    #[test]
    fn frames_come_in_natural_order() {
        let mut v: Vec<PathBuf> = [
            "s_120_sub.ply",
            "s_15_sub.ply",
            "s_0_sub.ply",
            "s_30_sub.ply",
            "r_9.ply",
        ]
        .iter()
        .map(PathBuf::from)
        .collect();
        v.sort_by(|a, b| natural_order(a, b));
        let names: Vec<&str> = v.iter().map(|p| p.to_str().unwrap()).collect();
        assert_eq!(
            names,
            [
                "r_9.ply",
                "s_0_sub.ply",
                "s_15_sub.ply",
                "s_30_sub.ply",
                "s_120_sub.ply"
            ]
        );
        // A total order: equal numbers spelt differently still compare, as text.
        let (a, b) = (Path::new("s_015.ply"), Path::new("s_15.ply"));
        assert_ne!(natural_order(a, b), std::cmp::Ordering::Equal);
        assert_eq!(natural_order(a, b), natural_order(b, a).reverse());
    }

    /// A root with another data set kept inside it lists its own scans/ only.
    #[test]
    fn a_root_is_read_from_its_scans_only() {
        let root = crate::scratch_dir("root-in-root");
        for base in [root.clone(), root.join("data")] {
            let frames = base.join("scans/scene0001_00/input_pcd_0mean");
            std::fs::create_dir_all(&frames).unwrap();
            std::fs::create_dir_all(base.join("views")).unwrap();
            std::fs::write(frames.join("scene0001_00_0_sub.ply"), b"ply\n").unwrap();
        }
        std::fs::write(root.join("notes.ply"), b"ply\n").unwrap();
        let files = expand(std::slice::from_ref(&root)).unwrap();
        let want = root.join("scans/scene0001_00/input_pcd_0mean/scene0001_00_0_sub.ply");
        assert_eq!(files, vec![want]);
        // The inner data set given itself is read.
        assert_eq!(expand(&[root.join("data")]).unwrap().len(), 1);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn scannetpr_root_yields_zero_mean_clouds_only() {
        let root = PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/redwood-scannetpr"
        ));
        let files = expand(&[root]).unwrap();
        assert_eq!(files.len(), 5);
        assert!(files
            .iter()
            .all(|f| f.to_string_lossy().contains("input_pcd_0mean")));
        assert!(expand(&[PathBuf::from("/no/such/aegis/input")]).is_err());
    }

    /// Two symlinks back up the tree made the walk explore an exponential number of paths (it
    /// hung); each folder is walked once now, and the file under them is listed once.
    #[cfg(unix)]
    #[test]
    fn symlink_loops_end_and_list_each_file_once() {
        let root = crate::scratch_dir("symlink-loops");
        let sub = root.join("sub");
        std::fs::create_dir_all(&sub).unwrap();
        std::fs::write(sub.join("a.ply"), b"ply\n").unwrap();
        for name in ["up", "up2", "up3"] {
            std::os::unix::fs::symlink("..", sub.join(name)).unwrap();
        }
        std::os::unix::fs::symlink(&sub, root.join("again")).unwrap();
        let files = expand(std::slice::from_ref(&root)).unwrap();
        assert_eq!(files, vec![root.join("again").join("a.ply")], "{files:?}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A scan folder without input_pcd_0mean/ gave its un-meaned clouds under the scan's ids;
    /// now it is an error naming the folder, and its input_pcd/ given itself is read.
    #[test]
    fn a_scan_without_its_network_inputs_is_named() {
        let root = crate::scratch_dir("no-zero-mean");
        let scan = root.join("scans").join("scene0002_00");
        for dir in ["input_pcd", "pose"] {
            std::fs::create_dir_all(scan.join(dir)).unwrap();
        }
        std::fs::write(scan.join("input_pcd/scene0002_00_0_sub.ply"), b"ply\n").unwrap();
        let e = expand(std::slice::from_ref(&root)).unwrap_err().to_string();
        assert!(
            e.contains("scene0002_00") && e.contains("no input_pcd_0mean/"),
            "{e}"
        );
        assert_eq!(expand(&[scan.join("input_pcd")]).unwrap().len(), 1);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
