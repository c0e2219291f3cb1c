//! `aegis extract`: descriptors of PLY clouds through the whole model (frozen encoder and head,
//! inference mode), written as a float32 `[N, D]` `.npy` with one id per line beside it. Inputs
//! are files, folders or a ScanNetPR root; a reader thread parses the next clouds while the
//! device describes the current batch, with a bounded queue so memory does not grow with the
//! number of inputs. `--batch B` clouds share one pyramid, one encoder pass and one readback
//! ([`Embedder::describe_batch`]); a cloud's descriptor does not depend on its batch, so any
//! `--batch` and any `--shard I/N` (a disjoint part, for job arrays) give the same bits. A file
//! that cannot be read is reported and never enters a batch; a batch that fails on the device
//! is described again cloud by cloud, so only the cloud at fault is lost, and a descriptor that
//! is not finite is not written. Skipped files (and folders that hold no cloud) are listed at the
//! end and the run exits non-zero unless `--keep-going`.
//!
//! Nothing is lost to a late failure: both output paths and every input's id are checked before
//! the first cloud is described (an output may not be a file the run reads, and two inputs may
//! not share an id), the `.npy` and the ids are written to temporary files and renamed as a set
//! ([`commit_all`]), and a run that described no cloud writes nothing, except for a shard that
//! holds none, whose part is empty.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use aegis::data::npy::{check_id, commit_all, stage_ids, stage_npy_f32};
use aegis::data::ply::{read_ply, ReadOptions};
use aegis::data::scannetpr::parse_frame_id;
use aegis::data::Cloud;
use aegis::model::{Preset, Weights};
use aegis::train::stage2::Embedder;
use anyhow::Context;

use crate::device::AdapterArgs;

/// `aegis extract`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model weights (safetensors with the encoder and the head, e.g. a stage-2 run's
    /// model.safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Input clouds: PLY files, folders (searched for .ply), or a ScanNetPR root.
    #[arg(long, required = true, num_args = 1..)]
    input: Vec<PathBuf>,
    /// Process only shard I of N (0-based), e.g. 0/4: consecutive disjoint parts whose outputs,
    /// concatenated in shard order, are the rows of the run without --shard.
    #[arg(long, value_name = "I/N")]
    shard: Option<aegis::data::inputs::Shard>,
    /// Clouds per device submission: they share one pyramid, one encoder pass and one
    /// readback. Memory grows with it; the descriptors do not change with it. Needs neighbour
    /// limits (the weights' or --limits); without them clouds go one at a time.
    #[arg(long, default_value_t = 8, value_parser = crate::at_least_one::<u64>)]
    batch: u64,
    /// Clouds read ahead of the device at most (besides the batch being described).
    #[arg(long, default_value_t = 8)]
    read_ahead: usize,
    /// Output descriptors, float32 [N, D] in NumPy format.
    #[arg(long)]
    out: PathBuf,
    /// Ids of the rows, one per line (default: the output with the extension `ids.txt`).
    /// ScanNetPR files get `sceneXXXX_YY/<fid>`, others their path.
    #[arg(long)]
    ids: Option<PathBuf>,
    /// Neighbour limits per level, e.g. 40,40,60,60,60 (default: the weights' own, else none).
    #[arg(long, value_delimiter = ',')]
    limits: Option<Vec<usize>>,
    /// Preset, when the weights do not name one.
    #[arg(long)]
    preset: Option<Preset>,
    /// Exit with success even when some inputs were skipped.
    #[arg(long)]
    keep_going: bool,
    /// Drop points with NaN or infinite coordinates instead of rejecting the file.
    #[arg(long)]
    drop_invalid: bool,
    #[command(flatten)]
    adapter: AdapterArgs,
}

/// The id of an input: `sceneXXXX_YY/<fid>` for a ScanNetPR keyframe file, else its path.
fn cloud_id(path: &Path) -> String {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let scene = name.get(..12).unwrap_or("");
    match parse_frame_id(scene, name) {
        Some(fid) if scene.starts_with("scene") => format!("{scene}/{fid}"),
        _ => path.display().to_string(),
    }
}

/// What a colour model does with a cloud that has none.
pub const COLOURLESS: &str = "no colour (red, green, blue): the colour model sees its points \
    black; a no-colour model (aegis train --no-colour) is made for such clouds";
/// Colourless clouds named one by one; the rest are counted.
const COLOURLESS_NAMED: usize = 3;

/// What the run has produced so far: the rows in input order and the skipped inputs.
#[derive(Default)]
struct Collected {
    values: Vec<f32>,
    ids: Vec<String>,
    failed: Vec<PathBuf>,
}

impl Collected {
    fn skip(&mut self, bar: &indicatif::ProgressBar, path: &Path, why: &dyn std::fmt::Display) {
        // Reading errors already start with the file's name; say it once.
        let (name, why) = (path.display().to_string(), why.to_string());
        let line = if why.starts_with(&name) {
            format!("skipped {}", escape_breaks(&why))
        } else {
            format!("skipped {}: {}", escape_breaks(&name), escape_breaks(&why))
        };
        bar.suspend(|| eprintln!("{line}"));
        self.failed.push(path.to_path_buf());
    }

    /// Describe one batch and keep its rows. When the batch fails as a whole, each cloud is
    /// described alone (same bits), so one bad cloud does not take its batch-mates down. A
    /// descriptor with a NaN or an infinity is the cloud's failure, not a row.
    fn describe(
        &mut self,
        gpu: &aegis::Gpu,
        model: &Embedder,
        (paths, clouds): (&[PathBuf], &[Cloud]),
        bar: &indicatif::ProgressBar,
    ) {
        match model.describe_batch(gpu, clouds) {
            Ok(descriptors) => {
                for (path, d) in paths.iter().zip(descriptors) {
                    if d.iter().all(|x| x.is_finite()) {
                        self.values.extend(d);
                        self.ids.push(cloud_id(path));
                    } else {
                        let why = "its descriptor is not finite (NaN or infinite values): \
                                   the weights may have diverged";
                        self.skip(bar, path, &why);
                    }
                }
            }
            Err(e) if clouds.len() > 1 => {
                bar.suspend(|| {
                    eprintln!(
                        "a batch of {} clouds failed ({e}): describing them one by one",
                        clouds.len()
                    )
                });
                for i in 0..clouds.len() {
                    self.describe(gpu, model, (&paths[i..=i], &clouds[i..=i]), bar);
                }
            }
            Err(e) => self.skip(bar, &paths[0], &e),
        }
    }

    /// Inputs finished, described or skipped.
    fn done(&self) -> u64 {
        (self.ids.len() + self.failed.len()) as u64
    }
}

/// The progress bar's rate message.
fn rate(bar: &indicatif::ProgressBar, start: Instant) {
    bar.set_message(format!(
        "{:.1} clouds/s",
        bar.position() as f64 / start.elapsed().as_secs_f64().max(1e-9)
    ));
}

/// `path` as an absolute path with its folder resolved (`a.npy`, `./a.npy` and `dir/../a.npy`
/// are one file), for telling whether two outputs are the same file.
fn resolved(path: &Path) -> PathBuf {
    let folder = output_folder(path);
    let folder = folder
        .canonicalize()
        .unwrap_or_else(|_| folder.to_path_buf());
    folder.join(path.file_name().unwrap_or_default())
}

/// `paths` with symbolic links and `./` resolved (those that exist), for [`overwritten`].
pub(crate) fn canonical<'a>(paths: impl IntoIterator<Item = &'a PathBuf>) -> HashSet<PathBuf> {
    paths
        .into_iter()
        .filter_map(|p| p.canonicalize().ok())
        .collect()
}

/// The first of `outputs` (flag, path) that is one of the files in `read` (resolved, see
/// [`canonical`]), which writing it would destroy.
pub(crate) fn overwritten<'a, 'b>(
    outputs: &[(&'a str, &'b Path)],
    read: &HashSet<PathBuf>,
) -> Option<(&'a str, &'b Path)> {
    outputs
        .iter()
        .find(|(_, out)| out.canonicalize().is_ok_and(|o| read.contains(&o)))
        .copied()
}

/// The folder an output goes in (`.` for a bare file name).
fn output_folder(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Checks that `path` (the output of `flag`) can be written, before any cloud is described:
/// it names a file, its folder exists, and a file can be created there.
fn check_output(path: &Path, flag: &str) -> anyhow::Result<()> {
    let folder = output_folder(path);
    if path.file_name().is_none() || path.is_dir() {
        anyhow::bail!("{flag} {}: is a folder, not a file name", path.display());
    }
    // A cloud that this run does not read (an input_pcd/ twin inside a ScanNetPR root given
    // as input, say) is still somebody's data.
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    if path.is_file() && aegis::data::scannetpr::is_ply_name(&name) {
        anyhow::bail!(
            "{flag} {}: is a point cloud (.ply); writing descriptors over it would destroy it: \
             give the output another name",
            path.display()
        );
    }
    if !folder.is_dir() {
        anyhow::bail!(
            "{flag} {}: the folder {} does not exist; create it first",
            path.display(),
            folder.display()
        );
    }
    let mut probe = path.file_name().unwrap_or_default().to_os_string();
    probe.push(format!(".{}.probe", std::process::id()));
    let probe = path.with_file_name(probe);
    std::fs::File::create(&probe).with_context(|| {
        format!(
            "{flag} {}: cannot write in {}",
            path.display(),
            folder.display()
        )
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The clouds of `args.input` (this shard's), the inputs that held none, and every listed
/// cloud resolved (all shards'), which no output may overwrite.
type Listed = (Vec<PathBuf>, Vec<PathBuf>, HashSet<PathBuf>);

fn list_inputs(args: &Args) -> anyhow::Result<Listed> {
    let (mut inputs, mut empty) = (Vec::new(), Vec::new());
    for p in &args.input {
        let found = aegis::data::inputs::expand(std::slice::from_ref(p))?;
        if found.is_empty() {
            empty.push(p.clone());
        }
        inputs.extend(found);
    }
    // Overlapping inputs (a folder and a file inside it, one file named twice) would give one
    // cloud two rows under one id, which no evaluation accepts: each file is described once.
    let mut seen = HashSet::new();
    let listed = inputs.len();
    inputs.retain(|p| seen.insert(p.canonicalize().unwrap_or_else(|_| p.clone())));
    if inputs.len() < listed {
        eprintln!(
            "note: {} input(s) named more than once (by overlapping --input paths or symbolic \
             links) are described once",
            listed - inputs.len()
        );
    }
    if inputs.is_empty() {
        let names: Vec<String> = empty.iter().map(|p| p.display().to_string()).collect();
        anyhow::bail!(
            "no cloud to describe: {} held no .ply file (a ScanNetPR root holds them under \
             scans/); nothing was written",
            names.join(", ")
        );
    }
    if let Some(s) = args.shard {
        let n = inputs.len();
        inputs = s.of(&inputs);
        if inputs.is_empty() {
            // A job array of a fixed width over fewer clouds: its part is empty, not an error.
            eprintln!(
                "note: --shard {}/{} holds no cloud (there are {n}): its part is empty",
                s.index, s.count
            );
        }
    }
    Ok((inputs, empty, seen))
}

/// `text` on one line: a file name holding a newline would split a line of the skip list, so
/// line breaks are shown escaped (`\n`, `\r`).
fn escape_breaks(text: &str) -> String {
    text.replace('\n', "\\n").replace('\r', "\\r")
}

/// The closing list of skipped inputs (nothing when none was).
fn list_skipped(failed: &[PathBuf]) {
    if failed.is_empty() {
        return;
    }
    eprintln!("{} input(s) skipped:", failed.len());
    for f in failed {
        eprintln!("  {}", escape_breaks(&f.display().to_string()));
    }
}

/// Runs `aegis extract`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let ids_path = args
        .ids
        .clone()
        .unwrap_or_else(|| args.out.with_extension("ids.txt"));
    if resolved(&ids_path) == resolved(&args.out) {
        eprintln!(
            "error: --ids {} is the --out file: the ids would overwrite the descriptors; give \
             them another name (or leave --ids out for {})",
            ids_path.display(),
            args.out.with_extension("ids.txt").display()
        );
        return Ok(ExitCode::from(2));
    }
    check_output(&args.out, "--out")?;
    check_output(&ids_path, "--ids")?;
    let (inputs, empty, mut read) = list_inputs(args)?;
    // Only a shard can hold no cloud here: list_inputs refuses inputs that hold none.
    let empty_shard = inputs.is_empty();
    // One row per id: two files of one id (a frame's input_pcd/ and input_pcd_0mean/ twins,
    // or two copies of a data set) would make a descriptor file no evaluation accepts.
    let mut by_id: HashMap<String, &PathBuf> = HashMap::new();
    for p in &inputs {
        if let Some(first) = by_id.insert(cloud_id(p), p) {
            eprintln!(
                "error: {} and {} have the same cloud id {}: the ids file holds one row per \
                 id; give one of them (a ScanNetPR root is read from its input_pcd_0mean/ \
                 clouds only)",
                first.display(),
                p.display(),
                cloud_id(p)
            );
            return Ok(ExitCode::from(2));
        }
    }
    read.extend(canonical([&args.weights]));
    if let Some((flag, out)) = overwritten(&[("--out", &args.out), ("--ids", &ids_path)], &read) {
        eprintln!(
            "error: {flag} {} is one of the files this command reads (an input or the \
             weights): writing it would destroy them; give the output another name",
            out.display()
        );
        return Ok(ExitCode::from(2));
    }
    let gpu = args.adapter.open()?;
    let weights = Weights::load(&args.weights).context("reading the weights")?;
    let model = Embedder::new(
        &gpu,
        &weights,
        args.preset,
        crate::pyramid::limits_arg(args.limits.as_deref())?,
    )
    .with_context(|| format!("loading {}", args.weights.display()))?;
    let dim = model.config().descriptor_dim;
    // Without limits the model describes the clouds of a batch one by one anyway
    // (`Embedder::describe_batch`), so a batch would only tie them together: one bad cloud
    // would fail the rest and have them described again.
    let batch = if model.limits().is_none() {
        if args.batch > 1 {
            eprintln!(
                "note: the weights carry no neighbour limits, so clouds are described one at a \
                 time; pass --limits (see aegis calibrate) to batch them"
            );
        }
        1
    } else {
        args.batch as usize
    };
    let opts = ReadOptions {
        drop_invalid: args.drop_invalid,
    };
    let bar = indicatif::ProgressBar::new((empty.len() + inputs.len()) as u64);
    let mut got = Collected::default();
    for p in &empty {
        got.skip(
            &bar,
            p,
            &"the folder holds no .ply file (a ScanNetPR root holds them under scans/)",
        );
    }
    // An id that cannot be one line of the ids file is the input's failure, found now rather
    // than after every cloud was described.
    let inputs: Vec<PathBuf> = inputs
        .into_iter()
        .filter(|p| match check_id(&cloud_id(p)) {
            Ok(()) => true,
            Err(e) => {
                let why = format!("{e}, so it cannot be a line of {}", ids_path.display());
                got.skip(&bar, p, &why);
                false
            }
        })
        .collect();
    let start = Instant::now();
    // Parse PLYs on a reader thread while the device works; the bounded queue caps memory.
    let (tx, rx) = std::sync::mpsc::sync_channel(args.read_ahead.max(1));
    let reader = std::thread::spawn(move || {
        for p in inputs {
            let cloud = read_ply(&p, &opts);
            if tx.send((p, cloud)).is_err() {
                break;
            }
        }
    });
    let (mut paths, mut clouds) = (Vec::with_capacity(batch), Vec::with_capacity(batch));
    let mut rx = rx.into_iter().peekable();
    let colour_model = model.config().in_features > 1;
    let mut colourless = 0usize;
    while let Some((path, cloud)) = rx.next() {
        match cloud {
            Ok(c) if c.is_empty() => got.skip(&bar, &path, &"the cloud has no points"),
            Ok(c) => {
                if colour_model && c.colors.is_none() {
                    colourless += 1;
                    if colourless <= COLOURLESS_NAMED {
                        let name = escape_breaks(&path.display().to_string());
                        bar.suspend(|| eprintln!("note: {name}: {COLOURLESS}"));
                    }
                }
                paths.push(path);
                clouds.push(c);
            }
            Err(e) => got.skip(&bar, &path, &e),
        }
        // A full batch goes at once; a partial one only when no input is left.
        if clouds.len() == batch || (!clouds.is_empty() && rx.peek().is_none()) {
            got.describe(&gpu, &model, (&paths, &clouds), &bar);
            paths.clear();
            clouds.clear();
        }
        bar.set_position(got.done());
        rate(&bar, start);
    }
    bar.finish_and_clear();
    if colourless > COLOURLESS_NAMED {
        eprintln!(
            "note: {colourless} clouds in all had no colour (the first {COLOURLESS_NAMED} are \
             named above)"
        );
    }
    reader
        .join()
        .map_err(|_| anyhow::anyhow!("the PLY reader thread panicked"))?;
    let Collected {
        values,
        ids,
        failed,
    } = got;
    if empty_shard && empty.is_empty() {
        // Zero rows of the model's width, so that the parts still concatenate.
        let npy = stage_npy_f32(&args.out, 0, dim, &[])?;
        commit_all(vec![npy, stage_ids(&ids_path, &[])?])?;
        eprintln!(
            "0 descriptors of {dim} values: {} and {}",
            args.out.display(),
            ids_path.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    if ids.is_empty() {
        list_skipped(&failed);
        let kept = if args.out.exists() || ids_path.exists() {
            format!(
                " ({} and {} are as they were)",
                args.out.display(),
                ids_path.display()
            )
        } else {
            String::new()
        };
        anyhow::bail!(
            "no cloud was described (every input was skipped, listed above): nothing was \
             written{kept}"
        );
    }
    // Both files in full before either is renamed into place, and a failed rename puts the
    // first back, so a failed write (a full disk) leaves the old pair as it was rather than
    // new descriptors beside old ids or none.
    let npy = stage_npy_f32(&args.out, ids.len(), dim, &values)?;
    let id_file = stage_ids(&ids_path, &ids)?;
    commit_all(vec![npy, id_file])?;
    eprintln!(
        "{} descriptors of {dim} values in {:.1} s: {} and {}",
        ids.len(),
        start.elapsed().as_secs_f64(),
        args.out.display(),
        ids_path.display()
    );
    list_skipped(&failed);
    Ok(if failed.is_empty() || args.keep_going {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
