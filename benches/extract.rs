//! Descriptor extraction throughput (`aegis extract`'s device work) in clouds/s: the whole
//! `paper` model (pyramid, KP-FCNN encoder in inference mode, attention head, NetVLAD) on
//! 9000-point synthetic room-like clouds, `B` clouds per submission with
//! `Embedder::describe_batch`.
//!
//! Run: `cargo bench --bench extract` (adapter: `AEGIS_ADAPTER`). Batch sizes come from
//! `AEGIS_EXTRACT_BATCHES` (default `1,8`; a GPU run can add 32: `AEGIS_EXTRACT_BATCHES=1,8,32`)
//! and repetitions from `AEGIS_EXTRACT_REPS` (default 3). A plain timing loop rather than
//! criterion: on lavapipe one batch of 8 takes close to a minute, and criterion's minimum of 10
//! samples per case would take most of an hour. The batch sizes run interleaved within each
//! repetition, so a change in the machine's load hits them alike. Weights are freshly
//! initialised (speed does not depend on their values); neighbour limits are fixed at a 90%
//! calibration of such clouds, as trained weights carry.

mod common;
use common::room_cloud;

use std::time::Instant;

use anyhow::Context;

use aegis::data::Cloud;
use aegis::model::{init_model, ModelConfig, Preset};
use aegis::train::stage2::Embedder;
use aegis::Gpu;

/// A comma-separated list of counts from the environment, or `default`.
fn env_list(name: &str, default: &str) -> anyhow::Result<Vec<usize>> {
    let text = std::env::var(name).unwrap_or_else(|_| default.to_string());
    text.split(',')
        .map(|s| {
            s.trim()
                .parse::<usize>()
                .ok()
                .filter(|&n| n > 0)
                .with_context(|| format!("{name}={text:?}: expected positive counts like 1,8"))
        })
        .collect()
}

/// Seconds to describe the clouds `first..first + batch` (cyclically) in one batch.
fn time_batch(gpu: &Gpu, model: &Embedder, clouds: &[Cloud], first: usize, batch: usize) -> f64 {
    let mine: Vec<Cloud> = (0..batch)
        .map(|i| clouds[(first + i) % clouds.len()].clone())
        .collect();
    let start = Instant::now();
    let out = model.describe_batch(gpu, &mine).expect("describe a batch");
    let s = start.elapsed().as_secs_f64();
    assert_eq!(out.len(), batch);
    s
}

fn main() -> anyhow::Result<()> {
    let batches = env_list("AEGIS_EXTRACT_BATCHES", "1,8")?;
    let reps = env_list("AEGIS_EXTRACT_REPS", "3")?[0];
    let gpu = Gpu::new()?;
    let adapter = gpu.adapter().name.clone();
    let cfg = ModelConfig::new(Preset::Paper);
    let weights = init_model(&cfg, 0);
    let limits = Some([19, 36, 274, 231, 94]);
    let model = Embedder::new(&gpu, &weights, Some(Preset::Paper), limits)?;
    let largest = batches.iter().copied().max().unwrap_or(1);
    let clouds: Vec<Cloud> = (0..largest.max(4) as u64).map(room_cloud).collect();
    eprintln!("adapter: {adapter}; paper preset, 9000-point clouds, batches {batches:?}");
    // Warm-up: pipeline compilation and the first allocations are not throughput.
    time_batch(&gpu, &model, &clouds, 0, 1);
    let mut seconds: Vec<Vec<f64>> = vec![Vec::new(); batches.len()];
    for rep in 0..reps {
        for (k, &b) in batches.iter().enumerate() {
            let s = time_batch(&gpu, &model, &clouds, rep, b);
            eprintln!("rep {rep}: batch {b}: {s:.2} s");
            seconds[k].push(s);
        }
    }
    println!("extract, paper preset, 9000-point clouds [{adapter}], {reps} repetitions");
    println!("| batch | seconds per batch (best / median) | clouds/s (best / median) |");
    println!("|---|---|---|");
    for (&b, s) in batches.iter().zip(&mut seconds) {
        s.sort_by(f64::total_cmp);
        let (best, median) = (s[0], s[s.len() / 2]);
        println!(
            "| {b} | {best:.2} / {median:.2} | {:.3} / {:.3} |",
            b as f64 / best,
            b as f64 / median
        );
    }
    Ok(())
}
