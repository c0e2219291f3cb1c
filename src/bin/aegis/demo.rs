//! `aegis demo`: the whole job on built-in synthetic data.

use std::path::PathBuf;

use aegis::demo::{run, DemoConfig};

use crate::device::AdapterArgs;
use crate::eval::{at_k, print_standard_error, print_table, print_turns, recall_json, turns_json};
use aegis::eval::{paired_difference, Difference};

/// `aegis demo`
#[derive(clap::Args)]
pub struct Args {
    /// Keep the data, runs and weights here (default: a temporary folder, removed at the end):
    /// data/, stage1/, aegis/, aegis-no-attention/ and untrained.safetensors. A folder that
    /// already holds one of them is refused unless --replace.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Remove what an earlier demo left in --out (the five entries above) before starting.
    #[arg(long, requires = "out")]
    replace: bool,
    /// Seed of the data, the initialisations and the tuples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON: {"seconds", "methods": [{"name", "recall": {"1", "2", "3"},
    /// "standard_error": {...}, "by_turn": [{"degrees", "queries", "recall"}, ...]}, ...],
    /// "comparisons": [{"a": "aegis", "b", "difference": {...}, "standard_error": {...}},
    /// ...]} (percentages; differences and their paired standard errors in points; by_turn
    /// groups the queries by the camera's turn from the database view they should retrieve).
    #[arg(long)]
    json: bool,
    /// Synthetic rooms (default 72: a sixth val rooms, a third test rooms, the rest train
    /// rooms). More rooms and tuples give the head more to learn from, at a cost in time.
    #[arg(long, value_name = "N")]
    rooms: Option<usize>,
    /// Val rooms (stage 2's progress; default a sixth of the rooms).
    #[arg(long, value_name = "N")]
    val_rooms: Option<usize>,
    /// Test rooms (the table's queries and database; default a third of the rooms).
    #[arg(long, value_name = "N")]
    test_rooms: Option<usize>,
    /// Stage-1 epochs (default 10).
    #[arg(long, value_name = "N")]
    stage1_epochs: Option<u64>,
    /// Stage 1: weight of the deformation regularisers (`aegis train
    /// --deform-fitting-power`; default 0.1, a tenth of the reference's 1, which on the demo's
    /// small clouds outweighs the cross-entropy several times).
    #[arg(long, value_name = "P")]
    deform_fitting_power: Option<f64>,
    /// Stage-2 epochs of each head variant (default 3).
    #[arg(long, value_name = "N")]
    stage2_epochs: Option<usize>,
    /// Stage-2 tuples per epoch at most (default 160).
    #[arg(long, value_name = "N")]
    tuples: Option<usize>,
    /// Points per cloud at most, in both stages and in the evaluation (default 600; the
    /// attention head's cost grows with the square of the tokens).
    #[arg(long, value_name = "N")]
    max_points: Option<usize>,
    /// Stage 2: hard-negative mining for both heads (`aegis train --hard-negatives`; default 6,
    /// in batches of anchors near one another; 0: random negatives, as the paper).
    #[arg(long, value_name = "N")]
    hard_negatives: Option<usize>,
    /// Stage 2: tuples per step for both heads (`aegis train --tuple-batch`; default 6, their
    /// clouds shared; 1: independent tuples, as the paper trains).
    #[arg(long, value_name = "B")]
    tuple_batch: Option<usize>,
    #[command(flatten)]
    adapter: AdapterArgs,
}

pub fn run_demo(args: &Args) -> anyhow::Result<()> {
    let gpu = args.adapter.open()?;
    let (out, temporary) = match &args.out {
        Some(p) => (p.clone(), false),
        None => (
            std::env::temp_dir().join(format!("aegis-demo-{}", std::process::id())),
            true,
        ),
    };
    let mut cfg = DemoConfig::new(&out);
    cfg.seed = args.seed;
    cfg.rooms = args.rooms.unwrap_or(cfg.rooms);
    cfg.val_rooms = args.val_rooms;
    cfg.test_rooms = args.test_rooms;
    cfg.stage1_epochs = args.stage1_epochs.unwrap_or(cfg.stage1_epochs);
    cfg.deform_fitting_power = args
        .deform_fitting_power
        .unwrap_or(cfg.deform_fitting_power);
    cfg.stage2_epochs = args.stage2_epochs.unwrap_or(cfg.stage2_epochs);
    cfg.stage2_tuples = args.tuples.unwrap_or(cfg.stage2_tuples);
    cfg.max_points = args.max_points.unwrap_or(cfg.max_points);
    cfg.hard_negatives = args.hard_negatives.unwrap_or(cfg.hard_negatives);
    cfg.tuple_batch = args.tuple_batch.unwrap_or(cfg.tuple_batch);
    cfg.replace = args.replace;
    if cfg.stage1_epochs == 0 || cfg.stage2_epochs == 0 || cfg.stage2_tuples == 0 {
        anyhow::bail!("the demo needs at least one epoch per stage and one tuple per epoch");
    }
    if cfg.max_points == 0 {
        anyhow::bail!("--max-points (the demo's point cap) must be at least 1");
    }
    aegis::demo::check(&cfg)?;
    eprintln!(
        "demo on {} (data and runs in {})",
        gpu.adapter().name,
        out.display()
    );
    if temporary {
        // An interrupt (Ctrl-C) removes it too.
        aegis::data::atomic::track_temporary(&out);
    }
    let report = run(&gpu, &cfg);
    if temporary {
        let _ = std::fs::remove_dir_all(&out);
        aegis::data::atomic::forget_temporary(&out);
    }
    let report = report?;
    let trained = &report.methods[0];
    let differences: Vec<(&str, Difference)> = report.methods[1..]
        .iter()
        .filter_map(|m| Some((m.name, paired_difference(&trained.recall, &m.recall)?)))
        .collect();
    if args.json {
        let methods: Vec<_> = report
            .methods
            .iter()
            .map(|m| {
                let r = recall_json(&m.recall);
                serde_json::json!({
                    "name": m.name,
                    "recall": r["recall"],
                    "standard_error": r["standard_error"],
                    "by_turn": turns_json(&m.turns),
                })
            })
            .collect();
        let comparisons: Vec<_> = differences
            .iter()
            .map(|(name, d)| {
                serde_json::json!({
                    "a": trained.name,
                    "b": name,
                    "difference": at_k(d.points),
                    "standard_error": at_k(d.standard_error),
                })
            })
            .collect();
        let v = serde_json::json!({
            "seconds": report.seconds,
            "methods": methods,
            "comparisons": comparisons,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "ScanNetPR protocol on the synthetic test split: {} queries, {} database entries",
        report.queries, report.database
    );
    let rows: Vec<(&str, aegis::eval::Recall)> = report
        .methods
        .iter()
        .map(|m| (m.name, m.recall.clone()))
        .collect();
    print_table(&rows);
    print_standard_error(&trained.recall);
    println!(
        "{} minus each other method, points (1.96 paired standard errors either side):",
        trained.name
    );
    for (name, d) in &differences {
        let cell = |k: usize| {
            format!(
                "{:+.1} \u{b1} {:.1}",
                d.points[k],
                1.96 * d.standard_error[k]
            )
        };
        println!(
            "  {:<22} {:>14} {:>14} {:>14}",
            name,
            cell(0),
            cell(1),
            cell(2)
        );
    }
    let turns: Vec<(&str, &[aegis::eval::TurnBin])> = report
        .methods
        .iter()
        .map(|m| (m.name, m.turns.as_slice()))
        .collect();
    print_turns(&turns);
    println!("({:.0} s in all)", report.seconds);
    Ok(())
}
