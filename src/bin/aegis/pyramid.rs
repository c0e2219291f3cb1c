//! `aegis subsample` and `aegis pyramid`.

use std::path::PathBuf;
use std::time::Instant;

use aegis::data::ply::{read_ply, write_ply, ReadOptions};
use aegis::ops::pyramid::{build, level0, subsample_clouds, PyramidConfig};
use aegis::pyramid::{PyramidSpec, LEVELS};
use anyhow::Context;

use crate::device::AdapterArgs;

/// `aegis subsample`
#[derive(clap::Args)]
pub struct SubsampleArgs {
    /// Input cloud (PLY).
    input: PathBuf,
    /// Output cloud, written in the ScanNetPR layout (binary PLY: x y z float, then red green
    /// blue uchar and class int when the input has colours and labels); not the input.
    output: PathBuf,
    /// Voxel side in metres.
    #[arg(long, default_value_t = 0.04)]
    voxel: f32,
    /// Drop points with NaN or infinite coordinates instead of failing.
    #[arg(long)]
    drop_invalid: bool,
    #[command(flatten)]
    adapter: AdapterArgs,
}

/// `aegis pyramid`
#[derive(clap::Args)]
pub struct PyramidArgs {
    /// Input cloud (PLY).
    input: PathBuf,
    /// Model preset: `paper` caps clouds at 9000 points, `tiny` at 2000.
    #[arg(long, default_value = "paper", value_parser = ["paper", "tiny"])]
    preset: String,
    /// Neighbour limits per level, e.g. 40,40,60,60,60 (default: no truncation).
    #[arg(long, value_delimiter = ',')]
    limits: Option<Vec<usize>>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Drop points with NaN or infinite coordinates instead of failing.
    #[arg(long)]
    drop_invalid: bool,
    #[command(flatten)]
    adapter: AdapterArgs,
}

/// A `--limits a,b,c,d,e` value (parsed by clap as a list) as per-level limits.
pub fn limits_arg(v: Option<&[usize]>) -> anyhow::Result<Option<[usize; LEVELS]>> {
    v.map(|v| {
        if v.len() != LEVELS || v.iter().any(|&l| l == 0 || l > MAX_LIMIT) {
            anyhow::bail!(
                "--limits takes {LEVELS} neighbour counts from 1 to {MAX_LIMIT}, e.g. \
                 40,40,60,60,60 (got {v:?})"
            );
        }
        Ok(std::array::from_fn(|i| v[i]))
    })
    .transpose()
}

/// The largest neighbour limit `--limits` takes: the paper's calibrated limits are below 300,
/// and a limit is a row width of every neighbour matrix, so a mistyped 40000000 would only
/// fail each cloud later as too large for the device.
const MAX_LIMIT: usize = 10_000;

pub fn subsample(args: &SubsampleArgs) -> anyhow::Result<()> {
    if !(args.voxel.is_finite() && args.voxel > 0.0) {
        anyhow::bail!(
            "--voxel must be a positive, finite grid size in metres, got {}",
            args.voxel
        );
    }
    let read = crate::extract::canonical([&args.input]);
    if crate::extract::overwritten(&[("OUTPUT", &args.output)], &read).is_some() {
        anyhow::bail!(
            "the output {} is the input cloud: writing it would destroy it; give the output \
             another name",
            args.output.display()
        );
    }
    let cloud = read_ply(
        &args.input,
        &ReadOptions {
            drop_invalid: args.drop_invalid,
        },
    )?;
    let gpu = args.adapter.open()?;
    let out = subsample_clouds(&gpu, std::slice::from_ref(&cloud), args.voxel)
        .with_context(|| args.input.display().to_string())?
        .remove(0);
    write_ply(&args.output, &out)?;
    eprintln!(
        "{} points -> {} voxels of {} m: {}",
        cloud.len(),
        out.len(),
        args.voxel,
        args.output.display()
    );
    Ok(())
}

/// Points cap per cloud of a preset (SPEC.md sections 2 and 7).
pub fn preset_cap(preset: &str) -> usize {
    if preset == "tiny" {
        2000
    } else {
        9000
    }
}

pub fn pyramid(args: &PyramidArgs) -> anyhow::Result<()> {
    let cloud = read_ply(
        &args.input,
        &ReadOptions {
            drop_invalid: args.drop_invalid,
        },
    )?;
    let gpu = args.adapter.open()?;
    let limits = limits_arg(args.limits.as_deref())?;
    let cfg = PyramidConfig {
        spec: PyramidSpec::default(),
        limits,
        max_points: Some(preset_cap(&args.preset)),
        seed: 0,
    };
    // Warm-up: shader compilation and device start are not part of the timing.
    let l0 = level0(&gpu, std::slice::from_ref(&cloud), &cfg)
        .with_context(|| args.input.display().to_string())?;
    build(&gpu, &l0, &cfg)
        .and_then(|p| p.download(&gpu))
        .with_context(|| args.input.display().to_string())?;
    let t = Instant::now();
    let l0 = level0(&gpu, std::slice::from_ref(&cloud), &cfg)?;
    let p = build(&gpu, &l0, &cfg)?;
    let n0 = p.level0_points(&gpu)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let host = p.download(&gpu)?;
    let stats = host.stats(&cfg.spec);
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "levels": stats, "time_ms": ms }))?
        );
        return Ok(());
    }
    println!(
        "{}: {} points, level 0 = {} points ({} cap), on {}",
        args.input.display(),
        cloud.len(),
        n0,
        args.preset,
        gpu.adapter().name
    );
    println!("level  points    dl     radius  limit  mean_nb  max_nb  truncated");
    for (l, s) in stats.iter().enumerate() {
        println!(
            "{l:>5}  {:>6}  {:>5.2}  {:>6.2}  {:>5}  {:>7.1}  {:>6}  {:>8.1}%",
            s.points,
            s.dl,
            s.radius,
            s.limit,
            s.mean_neighbors,
            s.max_neighbors,
            100.0 * s.truncated_fraction
        );
    }
    println!("pyramid on the device: {ms:.1} ms (after warm-up)");
    Ok(())
}

/// `aegis calibrate`
#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// ScanNetPR root (or synthetic data from `aegis synth`).
    #[arg(long)]
    data: PathBuf,
    /// Split whose clouds are sampled.
    #[arg(long, default_value = "train")]
    split: aegis::data::scannetpr::Split,
    /// Clouds to sample.
    #[arg(long, default_value_t = 200)]
    clouds: usize,
    /// Share of neighbourhoods each limit must leave untouched.
    #[arg(long, default_value_t = 0.9)]
    ratio: f64,
    /// Model preset (sets the point cap).
    #[arg(long, default_value = "paper", value_parser = ["paper", "tiny"])]
    preset: String,
    /// Seed of the sample and of the point cap.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    adapter: AdapterArgs,
}

pub fn calibrate(args: &CalibrateArgs) -> anyhow::Result<()> {
    if !(args.ratio > 0.0 && args.ratio <= 1.0) {
        anyhow::bail!("--ratio must be in (0, 1], got {}", args.ratio);
    }
    if args.clouds == 0 {
        anyhow::bail!("--clouds 0: the calibration needs at least one cloud");
    }
    let data = aegis::data::scannetpr::ScanNetPR::open(&args.data)?;
    let set = data.load_split(args.split)?;
    for (scene, why) in &set.skipped {
        eprintln!("skipped {scene}: {why}");
    }
    if set.frames.is_empty() {
        anyhow::bail!(
            "{}: the {} split has no usable cloud",
            args.data.display(),
            args.split.name()
        );
    }
    let mut rng = aegis::rng::Rng::new(args.seed);
    let picked = rng.sample_indices(set.frames.len(), args.clouds.min(set.frames.len()));
    let gpu = args.adapter.open()?;
    let paths: Vec<_> = picked
        .iter()
        .map(|&i| set.frames[i].cloud.clone())
        .collect();
    let bar = indicatif::ProgressBar::new(picked.len() as u64);
    let cal = aegis::pyramid::Calibration::measure(
        &gpu,
        &paths,
        Some(preset_cap(&args.preset)),
        args.seed,
        args.ratio,
        &mut |n| bar.inc(n as u64),
    )?;
    bar.finish_and_clear();
    let path = cal.save(&args.data)?;
    println!(
        "level  limit  (ratio {:.2} of neighbourhoods untouched, {} clouds)",
        args.ratio,
        picked.len()
    );
    for (l, lim) in cal.limits.iter().enumerate() {
        println!("{l:>5}  {lim:>5}");
    }
    println!("written to {}", path.display());
    Ok(())
}
