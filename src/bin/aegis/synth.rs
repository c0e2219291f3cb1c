//! `aegis synth`: writes a synthetic ScanNetPR (procedural indoor rooms) that every command
//! reading ScanNetPR takes unchanged.

use aegis::data::synth::{generate_with_progress, SynthConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

/// Generate synthetic indoor rooms in the ScanNetPR layout.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (the ScanNetPR root: scans/ and views/ are written inside).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of rooms (split about 60/20/20 into train/val/test, unless --val-rooms or
    /// --test-rooms says otherwise).
    #[arg(long, default_value_t = 8)]
    pub rooms: usize,
    /// Val rooms (default 20% of the rooms, at least one).
    #[arg(long, value_name = "N")]
    pub val_rooms: Option<usize>,
    /// Test rooms (default 20% of the rooms, at least one).
    #[arg(long, value_name = "N")]
    pub test_rooms: Option<usize>,
    /// Scans of each train room along different trajectories (val and test rooms are scanned once).
    #[arg(long, default_value_t = 3)]
    pub scans_per_room: usize,
    /// Keyframes per scan at most.
    #[arg(long, default_value_t = 20)]
    pub keyframes_per_scan: usize,
    /// Random seed; the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Remove the scans/ folder of an earlier data set in --out first (without it, a
    /// non-empty scans/ is an error: stale keyframes would mix into the new set).
    #[arg(long)]
    pub replace: bool,
}

/// Runs `aegis synth`.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = SynthConfig {
        rooms: args.rooms,
        scans_per_room: args.scans_per_room,
        keyframes_per_scan: args.keyframes_per_scan,
        seed: args.seed,
        val_rooms: args.val_rooms,
        test_rooms: args.test_rooms,
        replace: args.replace,
    };
    let start = Instant::now();
    eprintln!(
        "generating {} rooms x {} scans into {} ...",
        cfg.rooms,
        cfg.scans_per_room,
        args.out.display()
    );
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} scans, {elapsed} ({eta} left)")
            .expect("valid progress template"),
    );
    let s = generate_with_progress(&args.out, &cfg, &|done, all| {
        bar.set_length(all as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    let mut seen = std::collections::HashSet::new();
    let shared = s
        .scenes
        .iter()
        .flatten()
        .filter(|x| !seen.insert(*x))
        .count();
    if shared > 0 {
        eprintln!(
            "note: {} rooms are too few for three disjoint splits; rooms are shared between \
             train, val and test, so recall on them does not measure recognition of unseen \
             rooms (use --rooms 3 or more)",
            cfg.rooms
        );
    }
    println!("{:<6} {:>6} {:>10}", "split", "scans", "keyframes");
    for (i, name) in ["train", "val", "test"].iter().enumerate() {
        println!(
            "{:<6} {:>6} {:>10}",
            name,
            s.scenes[i].len(),
            s.keyframes[i]
        );
    }
    println!(
        "{} rooms, {:.0} points per keyframe on average, {:.1} s",
        cfg.rooms,
        s.mean_points,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
