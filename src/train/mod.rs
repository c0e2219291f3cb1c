//! Training: stage 1 (semantic segmentation, [`stage1`]), the clouds it reads ([`batch`]), and
//! the pieces every stage shares: a run folder ([`RunDir`]: `log.jsonl` lines and
//! `model.safetensors`) and checkpoints ([`Checkpoint`]: model, optimiser state, epoch, step
//! and random state in one safetensors file), all written atomically so a kill -9 at any
//! moment leaves either the old or the new file.

pub mod batch;
pub mod stage1;
pub mod stage2;
pub mod vlad_init;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::model::Weights;
use crate::{Error, Result};

/// File name of the epoch log in a run folder (one JSON object per line).
pub const LOG_FILE: &str = "log.jsonl";
/// File name of the latest model in a run folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// File name of the checkpoint in a run folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";

/// A run folder: `log.jsonl`, `model.safetensors`, `checkpoint.safetensors`.
///
/// The start of a resume check: the checkpoint's preset against the asked one, as a problem
/// for [`same_run`].
pub(crate) fn preset_problems(ck: &Checkpoint, asked: crate::model::Preset) -> Vec<String> {
    let own = ck.model.meta.preset;
    if own == Some(asked) {
        return Vec::new();
    }
    let had = own.map_or("unnamed".into(), |p| p.to_string());
    vec![format!("preset {had} (asked: {asked})")]
}

/// The resume problems of a checkpoint's recorded `key` entries (name, value asked) that it
/// holds with another value, each told by `name_of` its key; entries it lacks (checkpoints
/// from before the key was kept) are not checked.
pub(crate) fn key_problems<'k>(
    ck: &Checkpoint,
    key: impl IntoIterator<Item = &'k (&'static str, String)>,
    name_of: impl Fn(&str) -> &str,
) -> Vec<String> {
    key.into_iter()
        .filter_map(|(k, want)| {
            let had = ck.extra.get(*k).filter(|had| *had != want)?;
            Some(format!("{} {had} (asked: {want})", name_of(k)))
        })
        .collect()
}

/// The end of a resume check: `Ok` without `problems`, else one error naming the checkpoint
/// at `path` and every setting that differs from what was asked.
pub(crate) fn same_run(path: &Path, problems: &[String]) -> Result<()> {
    if problems.is_empty() {
        return Ok(());
    }
    Err(Error::checkpoint(
        path,
        format!(
            "written by a different run: {}; resume with the same settings or use another --out",
            problems.join(", ")
        ),
    ))
}

/// The folders [`RunDir::create`] made are removed again when the `RunDir` drops if they are
/// still empty, so a run that fails before writing anything (a missing `--init`, data it
/// cannot read) leaves no empty `--out` folder behind. A folder holding any file stays.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    /// The folders this run created, the run folder first, then the parents it needed.
    created: Vec<PathBuf>,
    /// The lock file [`RunDir::start`] holds while the run writes (removed on drop).
    lock: Option<PathBuf>,
}

/// File name of the lock a training run holds in its folder: `process id` as text.
pub const LOCK_FILE: &str = ".aegis-run.lock";

/// A short fingerprint of a list of names (their count and an FNV-1a hash): what a checkpoint
/// keeps of the clouds it trains on, so that a resume on other data is refused.
pub(crate) fn fingerprint<'a>(names: impl IntoIterator<Item = &'a str>) -> String {
    let (mut hash, mut count) = (crate::fnv::Fnv::new(), 0usize);
    for name in names {
        hash.write(name.as_bytes());
        hash.write(&[0]);
        count += 1;
    }
    format!("{count} clouds #{:016x}", hash.finish())
}

/// The non-blank lines of a log's `text`, each with its JSON, without an unfinished last line
/// that is not JSON (what a kill in the middle of an append leaves).
fn log_entries(
    text: &str,
) -> impl Iterator<Item = (&str, serde_json::Result<serde_json::Value>)> + '_ {
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let last = lines.len().wrapping_sub(1);
    lines.into_iter().enumerate().filter_map(move |(i, line)| {
        let v = serde_json::from_str(line);
        let unfinished = i == last && !text.ends_with('\n') && v.is_err();
        (!unfinished).then_some((line, v))
    })
}

/// Puts the lock `tmp` (holding `pid`) in place at `path`, failing with `AlreadyExists` when a
/// lock is there: by a hard link, or on a file system without them (some network and FUSE
/// mounts) by creating `path` exclusively and writing the id into it.
fn link_or_create(tmp: &Path, path: &Path, pid: u32) -> std::io::Result<()> {
    match std::fs::hard_link(tmp, path) {
        Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => {
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(path)?;
            f.write_all(pid.to_string().as_bytes())
        }
        linked => linked,
    }
}

/// Takes the run folder's lock for this process: an error naming the process that holds it
/// while that process runs; a lock its process left when killed is taken over. The lock is
/// written whole beside its name and hard-linked into place, so no reader sees it half written.
fn take_lock(root: &Path) -> Result<PathBuf> {
    let path = root.join(LOCK_FILE);
    let me = std::process::id();
    let tmp = root.join(format!("{LOCK_FILE}.{me}"));
    std::fs::write(&tmp, me.to_string()).map_err(|e| Error::io(&tmp, e))?;
    let taken = (|| {
        for _ in 0..3 {
            match link_or_create(&tmp, &path, me) {
                Ok(()) => return Ok(()),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path)
                        .ok()
                        .and_then(|t| t.trim().parse::<u32>().ok());
                    match holder {
                        // This process already holds it (a second RunDir of one run).
                        Some(pid) if pid == me => return Ok(()),
                        Some(pid) if crate::data::atomic::process_gone(pid) != Some(true) => {
                            return Err(Error::Invalid(format!(
                                "{} is in use by another aegis run (process {pid}): wait for \
                                 it to end or choose another --out (if no such run is alive, \
                                 remove {})",
                                root.display(),
                                path.display()
                            )))
                        }
                        _ => {
                            let _ = std::fs::remove_file(&path);
                        }
                    }
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::Invalid(format!(
            "{}: cannot take the run's lock {}",
            root.display(),
            path.display()
        )))
    })();
    let _ = std::fs::remove_file(&tmp);
    taken.map(|()| path)
}

impl RunDir {
    /// Opens (creating it and its parents if needed) the run folder `root`.
    pub fn create(root: impl AsRef<Path>) -> Result<RunDir> {
        let root = root.as_ref().to_path_buf();
        if root.exists() && !root.is_dir() {
            return Err(Error::dataset(
                &root,
                "is a file, not a run folder: give --out a folder (new or a run's)",
            ));
        }
        let created = root
            .ancestors()
            .take_while(|a| !a.as_os_str().is_empty() && !a.exists())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
        Ok(RunDir {
            root,
            created,
            lock: None,
        })
    }

    /// [`RunDir::create`] for a run that starts afresh unless `resume`, holding the folder's
    /// lock ([`LOCK_FILE`]) until it drops, so two runs never write one folder. A fresh run
    /// into a folder that already holds a model or a checkpoint is refused, and so is a resume
    /// of a folder that holds a model or a log but no checkpoint: an earlier run is never
    /// replaced (nor its log emptied) by accident. Temporary files that killed writers left
    /// in the folder are removed.
    pub fn start(root: impl AsRef<Path>, resume: bool) -> Result<RunDir> {
        let mut run = RunDir::create(root)?;
        run.lock = Some(take_lock(&run.root)?);
        crate::data::atomic::remove_stale_in(&run.root);
        if resume
            && !run.checkpoint_path().exists()
            && (run.model_path().exists() || run.logged_an_epoch())
        {
            let held = if run.model_path().exists() {
                MODEL_FILE
            } else {
                LOG_FILE
            };
            return Err(Error::Invalid(format!(
                "--resume: {} holds a {held} but no {CHECKPOINT_FILE} to continue from, so the \
                 run would start again and replace it: move that folder's files away or \
                 choose another --out",
                run.root.display()
            )));
        }
        if !resume {
            for held in [run.model_path(), run.checkpoint_path()] {
                if held.exists() {
                    return Err(Error::Invalid(format!(
                        "{} holds a run (its {}): pass --resume to continue it, or choose \
                         another --out (or remove that folder to start again)",
                        run.root.display(),
                        held.file_name().and_then(|n| n.to_str()).unwrap_or("files")
                    )));
                }
            }
        }
        Ok(run)
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// `RUN/log.jsonl`.
    pub fn log_path(&self) -> PathBuf {
        self.root.join(LOG_FILE)
    }

    /// `RUN/model.safetensors`.
    pub fn model_path(&self) -> PathBuf {
        self.root.join(MODEL_FILE)
    }

    /// `RUN/checkpoint.safetensors`.
    pub fn checkpoint_path(&self) -> PathBuf {
        self.root.join(CHECKPOINT_FILE)
    }

    /// Appends one JSON line to `log.jsonl` and syncs it.
    pub fn append_log(&self, line: &serde_json::Value) -> Result<()> {
        let path = self.log_path();
        let mut text = serde_json::to_string(line).map_err(|e| Error::Invalid(e.to_string()))?;
        text.push('\n');
        let io = |e| Error::io(&path, e);
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io)?;
        f.write_all(text.as_bytes()).map_err(io)?;
        f.sync_all().map_err(io)
    }

    /// Whether `log.jsonl` holds anything but the line of epoch 0 (stage 2's validation of
    /// the untrained head, written before the first checkpoint) and an unfinished last line
    /// (a kill during an append): what a run killed before its first checkpoint leaves is
    /// nothing a resume would lose.
    fn logged_an_epoch(&self) -> bool {
        let Ok(text) = std::fs::read_to_string(self.log_path()) else {
            return false;
        };
        let logged =
            log_entries(&text).any(|(_, v)| v.map_or(true, |v| v["epoch"].as_u64() != Some(0)));
        logged
    }

    /// The lines of `log.jsonl` (none when it does not exist).
    pub fn read_log(&self) -> Result<Vec<serde_json::Value>> {
        let path = self.log_path();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(Error::io(&path, e)),
        };
        text.lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| {
                serde_json::from_str(l)
                    .map_err(|e| Error::checkpoint(&path, format!("a log line is not JSON: {e}")))
            })
            .collect()
    }

    /// Rewrites `log.jsonl` (atomically) with only the lines `keep` accepts: a resumed run
    /// drops the lines of epochs its checkpoint does not cover, and an unfinished last line
    /// (a kill during its append). Kept lines are copied as written (re-serialising could
    /// change a float's last digit).
    pub fn retain_log(&self, keep: impl Fn(&serde_json::Value) -> bool) -> Result<()> {
        let path = self.log_path();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let mut out = String::new();
        for (line, v) in log_entries(&text) {
            let v =
                v.map_err(|e| Error::checkpoint(&path, format!("a log line is not JSON: {e}")))?;
            if keep(&v) {
                out.push_str(line);
                out.push('\n');
            }
        }
        crate::data::npy::write_atomic(&path, out.as_bytes())
    }

    /// Writes `model.safetensors` atomically.
    pub fn save_model(&self, weights: &Weights) -> Result<()> {
        weights.save(&self.model_path())
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        if let Some(lock) = &self.lock {
            let _ = std::fs::remove_file(lock);
        }
        // remove_dir refuses a folder that holds anything: nothing written is ever lost.
        for folder in &self.created {
            if std::fs::remove_dir(folder).is_err() {
                break;
            }
        }
    }
}

/// Prefix of the optimiser-state tensors inside a checkpoint file.
pub(crate) const OPTIMIZER_PREFIX: &str = "optimizer.";
/// Prefix of the metadata only a checkpoint file holds (position, random state, settings).
pub(crate) const CHECKPOINT_META_PREFIX: &str = "aegis.checkpoint.";
const META_EPOCH: &str = "aegis.checkpoint.epoch";
const META_STEP: &str = "aegis.checkpoint.step";
const META_RNG: &str = "aegis.checkpoint.rng";
const META_EXTRA: &str = "aegis.checkpoint.extra.";

/// Everything a run needs to continue where it stopped.
#[derive(Clone, Debug, Default)]
pub struct Checkpoint {
    /// Parameters and buffers (with their metadata: preset, seed, limits).
    pub model: Weights,
    /// Optimiser state ([`crate::model::DeviceParams::download_state`] names).
    pub optimizer: Weights,
    /// Completed epochs.
    pub epoch: u64,
    /// Completed optimiser steps, in total.
    pub step: u64,
    /// State of the run's random generator ([`crate::rng::Rng::state`]).
    pub rng: [u64; 4],
    /// Anything else the stage needs (kept as strings).
    pub extra: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Writes the checkpoint as one safetensors file, atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut all = self.model.clone();
        let mut opt = Weights::new();
        for (name, p) in self.optimizer.iter() {
            opt.insert(
                &format!("{OPTIMIZER_PREFIX}{name}"),
                p.shape.clone(),
                p.data.clone(),
            )?;
        }
        all.extend(opt)?;
        let extra = &mut all.meta.extra;
        extra.insert(META_EPOCH.into(), self.epoch.to_string());
        extra.insert(META_STEP.into(), self.step.to_string());
        let rng: Vec<String> = self.rng.iter().map(|v| format!("{v:016x}")).collect();
        extra.insert(META_RNG.into(), rng.join(","));
        for (k, v) in &self.extra {
            extra.insert(format!("{META_EXTRA}{k}"), v.clone());
        }
        all.save(path)
    }

    /// Reads a checkpoint written by [`Checkpoint::save`].
    pub fn load(path: &Path) -> Result<Checkpoint> {
        let all = Weights::load(path)?;
        let bad = |what: &str| Error::checkpoint(path, format!("not an aegis checkpoint: {what}"));
        let mut model = Weights::new();
        let mut optimizer = Weights::new();
        for (name, p) in all.iter() {
            match name.strip_prefix(OPTIMIZER_PREFIX) {
                Some(n) => optimizer.insert(n, p.shape.clone(), p.data.clone())?,
                None => model.insert(name, p.shape.clone(), p.data.clone())?,
            }
        }
        for (name, v) in all.counters() {
            model.set_counter(name, v);
        }
        let mut meta = all.meta.clone();
        let mut take = |key: &str| meta.extra.remove(key);
        let epoch = take(META_EPOCH)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad("no epoch"))?;
        let step = take(META_STEP)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad("no step"))?;
        let rng_text = take(META_RNG).ok_or_else(|| bad("no random state"))?;
        let words: Vec<u64> = rng_text
            .split(',')
            .map(|w| u64::from_str_radix(w, 16))
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad("unreadable random state"))?;
        let rng: [u64; 4] = words
            .try_into()
            .map_err(|_| bad("the random state is not 4 words"))?;
        let extra = meta
            .extra
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix(META_EXTRA)
                    .map(|k| (k.to_string(), v.clone()))
            })
            .collect();
        meta.extra.retain(|k, _| !k.starts_with(META_EXTRA));
        model.meta = meta;
        Ok(Checkpoint {
            model,
            optimizer,
            epoch,
            step,
            rng,
            extra,
        })
    }
}

/// Whether a checkpoint is due after `step` completed steps with `--checkpoint-every every`.
pub fn checkpoint_due(step: u64, every: Option<u64>) -> bool {
    every.is_some_and(|e| e > 0 && step.is_multiple_of(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        crate::scratch_dir(&format!("rundir-{tag}"))
    }

    #[test]
    fn a_run_that_wrote_nothing_leaves_no_folder_it_made() {
        let dir = scratch("empty");
        let out = dir.join("runs").join("a");
        drop(RunDir::start(&out, false).unwrap());
        assert!(!dir.join("runs").exists(), "the folders it made stay");
        // A folder that was there before stays, empty or not.
        drop(RunDir::start(&dir, false).unwrap());
        assert!(dir.exists());
        // A folder holding a file stays, and so do the parents above it.
        let run = RunDir::start(&out, false).unwrap();
        run.append_log(&serde_json::json!({"epoch": 0})).unwrap();
        drop(run);
        assert!(out.join(LOG_FILE).exists());
        // A file is no run folder.
        let e = RunDir::start(out.join(LOG_FILE), false).err().unwrap();
        assert!(e.to_string().contains("is a file, not a run folder"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A dead process's id: a child that has been waited for.
    fn dead_pid() -> u32 {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        pid
    }

    /// Two runs into one folder both went on and interleaved their log lines; the second is
    /// refused now while the first lives, and a lock its killed holder left is taken over.
    #[cfg(target_os = "linux")]
    #[test]
    fn one_run_at_a_time_holds_a_folder() {
        let dir = scratch("lock");
        let lock = dir.join(LOCK_FILE);
        // Process 1 (init) is alive for as long as the machine is.
        std::fs::write(&lock, "1").unwrap();
        let e = RunDir::start(&dir, false).err().unwrap().to_string();
        assert!(
            e.contains("in use by another aegis run (process 1)") && e.contains(LOCK_FILE),
            "{e}"
        );
        std::fs::write(&lock, dead_pid().to_string()).unwrap();
        let run = RunDir::start(&dir, false).unwrap();
        assert_eq!(
            std::fs::read_to_string(&lock).unwrap(),
            std::process::id().to_string()
        );
        drop(run);
        assert!(!lock.exists(), "the lock outlived its run");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Where no hard link can be made (here: its source is missing, as a file system without
    /// links fails every one), the lock is created exclusively instead, and still only once.
    #[test]
    fn the_lock_is_taken_without_hard_links_too() {
        let dir = scratch("lock-fallback");
        let path = dir.join(LOCK_FILE);
        link_or_create(&dir.join("no-such-tmp"), &path, 42).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "42");
        let again = link_or_create(&dir.join("no-such-tmp"), &path, 43).unwrap_err();
        assert_eq!(again.kind(), std::io::ErrorKind::AlreadyExists);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `--resume` of a folder whose checkpoint is gone started afresh over its model and log.
    #[test]
    fn a_resume_without_a_checkpoint_keeps_what_the_folder_holds() {
        let dir = scratch("resume-without");
        RunDir::start(&dir, false)
            .unwrap()
            .append_log(&serde_json::json!({"epoch": 1}))
            .unwrap();
        let e = RunDir::start(&dir, true).err().unwrap().to_string();
        assert!(
            e.contains("holds a log.jsonl but no checkpoint.safetensors"),
            "{e}"
        );
        std::fs::write(dir.join(MODEL_FILE), b"").unwrap();
        let e = RunDir::start(&dir, true).err().unwrap().to_string();
        assert!(e.contains("holds a model.safetensors"), "{e}");
        // Stage 2's line of epoch 0 (the untrained head's validation) comes before its first
        // checkpoint: a run killed between them resumes as a fresh one.
        let early = dir.join("early");
        RunDir::start(&early, false)
            .unwrap()
            .append_log(&serde_json::json!({"epoch": 0, "val_recall1": 10.0}))
            .unwrap();
        std::fs::write(
            early.join(LOG_FILE),
            std::fs::read_to_string(early.join(LOG_FILE)).unwrap() + "{\"epoch\": 1, \"lo",
        )
        .unwrap();
        drop(RunDir::start(&early, true).unwrap());
        // An empty folder resumes as a fresh run, as job scripts that always pass --resume do.
        let empty = dir.join("empty");
        drop(RunDir::start(&empty, true).unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A kill in the middle of a log append leaves an unfinished last line: a resume drops it
    /// (it refused to go on); a bad line elsewhere is still an error.
    #[test]
    fn an_unfinished_last_log_line_is_dropped() {
        let dir = scratch("log-tail");
        let run = RunDir::create(&dir).unwrap();
        std::fs::write(run.log_path(), "{\"epoch\": 1}\n{\"epoch\": 2, \"lo").unwrap();
        run.retain_log(|_| true).unwrap();
        assert_eq!(
            std::fs::read_to_string(run.log_path()).unwrap(),
            "{\"epoch\": 1}\n"
        );
        std::fs::write(run.log_path(), "{\"epoch\": 1\n{\"epoch\": 2}\n").unwrap();
        let e = run.retain_log(|_| true).unwrap_err().to_string();
        assert!(e.contains("a log line is not JSON"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Temporary files of killed writers went only when their own target was written again.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_run_sweeps_the_temporary_files_killed_writers_left() {
        let dir = scratch("stale");
        let pid = dead_pid();
        let stale = dir.join(format!(".checkpoint.safetensors.{pid}-0.tmp"));
        let mine = dir.join(format!(".model.safetensors.{}-0.tmp", std::process::id()));
        let other = dir.join("notes.tmp");
        for f in [&stale, &mine, &other] {
            std::fs::write(f, b"x").unwrap();
        }
        drop(RunDir::start(&dir, false).unwrap());
        assert!(!stale.exists());
        assert!(mine.exists() && other.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
