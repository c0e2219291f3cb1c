//! Atomic file writes, for every file aegis writes (weights, checkpoints, descriptors, ids,
//! PLY clouds, logs, caches): the bytes go to a hidden temporary file beside the target (same
//! folder, so the rename stays on one file system), are synced, and the file is renamed over
//! the target. A reader never sees half a file, and a failed write leaves the old file as it
//! was.
//!
//! A process killed between the write and the rename leaves its temporary file behind; the
//! next successful write of the same target removes the temporary files of that target whose
//! process no longer runs (on Linux, where `/proc` tells). A process that can still act when it
//! is interrupted (the `aegis` binary on SIGINT, SIGTERM or SIGHUP) removes the temporary files
//! it is writing at that moment first: [`remove_live_temporaries`].

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use crate::{Error, Result};

/// `dir/.name.PID-N.tmp`: beside `path`, hidden, unique per call and process.
fn temp_path(path: &Path) -> PathBuf {
    sibling(path, "tmp")
}

fn sibling(path: &Path, ext: &str) -> PathBuf {
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    path.with_file_name(format!(".{name}.{}-{call}.{ext}", std::process::id()))
}

/// A file written in full (and synced) beside its final name but not yet renamed over it.
/// Files that belong together (descriptors and their ids) are all staged first and committed
/// together by [`commit_all`], so a failed write leaves the old files as they were.
#[must_use = "a staged file is removed unless it is committed"]
pub struct Staged {
    tmp: PathBuf,
    path: PathBuf,
    committed: bool,
}

impl Staged {
    /// A temporary name for `path`, for a writer that streams into [`Staged::tmp`] itself.
    pub fn new(path: &Path) -> Staged {
        let tmp = temp_path(path);
        track_temporary(&tmp);
        Staged {
            tmp,
            path: path.to_path_buf(),
            committed: false,
        }
    }

    /// The temporary file.
    pub fn tmp(&self) -> &Path {
        &self.tmp
    }

    /// Renames the staged file over its final name and syncs the folder (so that the rename,
    /// not only the data, survives a power loss), then removes the temporary files that
    /// killed writers of the same name left.
    pub fn commit(mut self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.committed = true;
        forget_temporary(&self.tmp);
        sync_folder(&self.path);
        remove_stale(&self.path);
        Ok(())
    }
}

/// Syncs the folder that holds `path`, where the platform opens folders as files (Unix);
/// best effort: the rename is done either way.
fn sync_folder(path: &Path) {
    #[cfg(unix)]
    {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    #[cfg(not(unix))]
    let _ = path;
}

impl Drop for Staged {
    /// An uncommitted file is removed: the final name never sees it.
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
            forget_temporary(&self.tmp);
        }
    }
}

/// The temporaries of this process that are still in use: the files of [`Staged`] writes not
/// yet committed or dropped, and the folders given to [`track_temporary`].
fn live() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    static LIVE: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
    // The list stays usable after a panic elsewhere: it holds only paths.
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Marks `path`, a file or folder this process made to remove itself, as one that
/// [`remove_live_temporaries`] removes if the process is interrupted first (the demo's
/// temporary data folder, for one).
pub fn track_temporary(path: &Path) {
    live().push(path.to_path_buf());
}

/// Undoes [`track_temporary`]: `path` is removed, committed or kept by its owner now.
pub fn forget_temporary(path: &Path) {
    let mut live = live();
    if let Some(i) = live.iter().position(|t| t == path) {
        live.swap_remove(i);
    }
}

/// Removes every temporary this process has in use (what an interrupt would otherwise leave
/// behind: half-written files, the demo's data folder) and returns how many there were. For a
/// process about to end: the writes can no longer be committed.
pub fn remove_live_temporaries() -> usize {
    let mut live = live();
    for path in live.iter() {
        // Not through a symbolic link: only what this process made goes.
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.is_dir() => {
                // Other threads may still be writing into it (the demo's scenes): a pass can
                // meet files made after it listed the folder, so passes go on until it is gone
                // (for 2 s at most).
                for _ in 0..200 {
                    if std::fs::remove_dir_all(path).is_ok()
                        || std::fs::symlink_metadata(path).is_err()
                    {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
            }
            Ok(_) => {
                let _ = std::fs::remove_file(path);
            }
            Err(_) => {}
        }
    }
    let n = live.len();
    live.clear();
    n
}

/// Writes `bytes` to a temporary file beside `path` and syncs it; [`Staged::commit`] puts it in
/// place.
pub fn stage(path: &Path, bytes: &[u8]) -> Result<Staged> {
    let staged = Staged::new(path);
    let written = (|| {
        let mut f = std::fs::File::create(&staged.tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    written.map_err(|e| Error::io(path, e))?;
    Ok(staged)
}

/// Writes `bytes` to a temporary file beside `path`, syncs it, and renames it over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    stage(path, bytes)?.commit()
}

/// Commits files that belong together. Each target that exists is first kept under a hard
/// link (or a copy); if a rename fails, the targets already renamed get their old contents
/// back and the new ones are removed, so the set stays as it was. (A process killed between
/// two renames can still leave a mixed set: the window is the time of one rename.)
pub fn commit_all(files: Vec<Staged>) -> Result<()> {
    // A file system without hard links gets a copy; one where neither works commits that
    // file without a way back rather than failing a run whose outputs are all written.
    let kept: Vec<Before> = files
        .iter()
        .map(|f| {
            if !f.path.exists() {
                return Before::Absent;
            }
            let o = sibling(&f.path, "old");
            if std::fs::hard_link(&f.path, &o).is_ok() || std::fs::copy(&f.path, &o).is_ok() {
                Before::Kept(o)
            } else {
                Before::Lost
            }
        })
        .collect();
    let mut done: Vec<(PathBuf, Before)> = Vec::new();
    let mut failure = None;
    for (f, old) in files.into_iter().zip(kept) {
        let path = f.path.clone();
        if failure.is_some() {
            // Not renamed: dropping it removes the temporary file.
            drop(f);
            old.discard();
            continue;
        }
        match f.commit() {
            Ok(()) => done.push((path, old)),
            Err(e) => {
                failure = Some(e);
                old.discard();
            }
        }
    }
    for (path, old) in done {
        match (failure.is_some(), old) {
            (true, Before::Kept(o)) => {
                let _ = std::fs::rename(o, &path);
            }
            (true, Before::Absent) => {
                let _ = std::fs::remove_file(&path);
            }
            (_, old) => old.discard(),
        }
    }
    failure.map_or(Ok(()), Err)
}

/// What a target of [`commit_all`] was before the commit.
enum Before {
    /// No file.
    Absent,
    /// A file, kept under this name until the set is in place.
    Kept(PathBuf),
    /// A file that could be neither linked nor copied: it cannot be put back.
    Lost,
}

impl Before {
    /// Removes the kept copy (the set went in, or this file was never renamed).
    fn discard(self) {
        if let Before::Kept(o) = self {
            let _ = std::fs::remove_file(o);
        }
    }
}

/// Removes the temporary files of `path` (`.name.PID-N.tmp` and `.old`, and the `name.PID.tmp`
/// of earlier versions) whose process is gone. Only where `/proc` lists processes (Linux);
/// best effort: a file that cannot be removed is left.
fn remove_stale(path: &Path) {
    let (Some(name), Some(dir)) = (path.file_name(), path.parent()) else {
        return;
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    sweep(dir, Some(&name.to_string_lossy()));
}

/// Whether process `pid` has ended: `None` where `/proc` does not list processes (not Linux).
pub fn process_gone(pid: u32) -> Option<bool> {
    let proc = Path::new("/proc");
    proc.join("self")
        .exists()
        .then(|| !proc.join(pid.to_string()).exists())
}

/// Removes from folder `dir` the temporary files ([`Staged`]'s `.name.PID-N.tmp` and `.old`) of
/// any target whose writer has ended: what a writer killed before its rename left, which
/// [`stage`] sweeps only for the target it writes. Best effort, Linux only, as there.
pub fn remove_stale_in(dir: &Path) {
    sweep(dir, None);
}

/// Removes from `dir` the temporary files of the target `name` (of any target when `None`)
/// whose writer's process has ended.
fn sweep(dir: &Path, name: Option<&str>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file = entry.file_name();
        let file = file.to_string_lossy();
        let Some(pid) = name
            .or_else(|| temp_target(&file))
            .and_then(|target| stale_pid(&file, target))
        else {
            continue;
        };
        if pid != std::process::id() && process_gone(pid) == Some(true) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// The target a temporary file `.name.PID-N.tmp` (or `.old`) was written for.
fn temp_target(file: &str) -> Option<&str> {
    file.strip_prefix('.')
        .and_then(|f| f.strip_suffix(".tmp").or_else(|| f.strip_suffix(".old")))
        .and_then(|f| f.rsplit_once('.'))
        .map(|(name, _)| name)
}

/// The writer's process id when `file` is a temporary file of the target `name`.
fn stale_pid(file: &str, name: &str) -> Option<u32> {
    let rest = file.strip_prefix('.').unwrap_or(file).strip_prefix(name)?;
    let rest = rest.strip_prefix('.')?;
    let rest = rest
        .strip_suffix(".tmp")
        .or_else(|| rest.strip_suffix(".old"))?;
    let pid = rest.split_once('-').map_or(rest, |(p, call)| {
        if call.bytes().all(|b| b.is_ascii_digit()) && !call.is_empty() {
            p
        } else {
            ""
        }
    });
    if pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        crate::scratch_dir(&format!("atomic-{tag}"))
    }

    #[test]
    fn temporary_names_are_recognised_and_others_are_not() {
        assert_eq!(stale_pid(".a.npy.123-4.tmp", "a.npy"), Some(123));
        assert_eq!(stale_pid(".a.npy.123-4.old", "a.npy"), Some(123));
        assert_eq!(stale_pid("a.npy.123.tmp", "a.npy"), Some(123));
        assert_eq!(stale_pid(".a.npy.123.tmp", "a.npy"), Some(123));
        for other in [
            "a.npy",
            ".b.npy.123-4.tmp",
            ".a.npy.x-4.tmp",
            ".a.npy.123-.tmp",
            ".a.npy.12a.tmp",
            ".a.npyx.123.tmp",
            ".a.npy.123-4.txt",
        ] {
            assert_eq!(stale_pid(other, "a.npy"), None, "{other}");
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_write_removes_what_dead_writers_of_its_target_left() {
        let dir = scratch("stale");
        let target = dir.join("x.bin");
        // Linux process ids stay below 2^22, so 999999999 names no process.
        let dead = [
            ".x.bin.999999999-0.tmp",
            "x.bin.999999999.tmp",
            ".x.bin.999999999-3.old",
        ];
        let alive = format!(".x.bin.{}-9999.tmp", std::process::id());
        let keep = [alive.as_str(), ".y.bin.999999999-0.tmp"];
        for f in dead.iter().chain(&keep) {
            std::fs::write(dir.join(f), b"left").unwrap();
        }
        write_atomic(&target, b"new").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        for f in dead {
            assert!(!dir.join(f).exists(), "{f} was left");
        }
        for f in keep {
            assert!(dir.join(f).exists(), "{f} was removed");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_commit_of_a_set_leaves_the_old_set() {
        let dir = scratch("set");
        let (a, b) = (dir.join("a.npy"), dir.join("a.ids.txt"));
        std::fs::write(&a, b"old a").unwrap();
        std::fs::write(&b, b"old b").unwrap();
        let sa = stage(&a, b"new a").unwrap();
        let sb = stage(&b, b"new b").unwrap();
        // The second rename fails: its temporary file has gone.
        std::fs::remove_file(sb.tmp()).unwrap();
        assert!(commit_all(vec![sa, sb]).is_err());
        assert_eq!(
            std::fs::read(&a).unwrap(),
            b"old a",
            "the first file was not restored"
        );
        assert_eq!(std::fs::read(&b).unwrap(), b"old b");
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(left.len(), 2, "temporary files left: {left:?}");
        // A target that was absent is absent again.
        let c = dir.join("c.npy");
        let sc = stage(&c, b"new c").unwrap();
        let sb = stage(&b, b"new b").unwrap();
        std::fs::remove_file(sb.tmp()).unwrap();
        assert!(commit_all(vec![sc, sb]).is_err());
        assert!(!c.exists(), "a new file was left from a failed set");
        assert_eq!(std::fs::read(&b).unwrap(), b"old b");
        // Both in place when nothing fails, with no file left beside them.
        let set = vec![stage(&a, b"new a").unwrap(), stage(&b, b"new b").unwrap()];
        commit_all(set).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"new a");
        assert_eq!(std::fs::read(&b).unwrap(), b"new b");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
