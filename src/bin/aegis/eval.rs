//! `aegis eval`: the ScanNetPR recall protocol (SPEC.md section 6) on descriptors from a file
//! (any method) or from the hand-crafted baseline.

use std::path::PathBuf;

use anyhow::Context;

use aegis::data::scannetpr::{ScanNetPR, Split};
use aegis::eval::{
    align_descriptors, build_database, by_turn, evaluate, first_non_finite, handcrafted_descriptor,
    DescriptorFile, Keyframe, Recall, TurnBin, HANDCRAFTED_DIM,
};

/// `aegis eval`
#[derive(clap::Args)]
pub struct Args {
    /// ScanNetPR root (or synthetic data from `aegis synth`).
    #[arg(long)]
    data: PathBuf,
    /// Split to evaluate.
    #[arg(long, default_value = "test")]
    split: Split,
    /// Descriptors as float32 [N, D] .npy (with --ids).
    #[arg(long, requires = "ids", conflicts_with = "method")]
    descriptors: Option<PathBuf>,
    /// One cloud id per line (`sceneXXXX_YY/<fid>`), row i naming descriptor row i. Rows of
    /// clouds that the split does not evaluate (other splits, as from `aegis extract` of the
    /// whole data set) are left out; an id that is no cloud of the data set is an error.
    #[arg(long, requires = "descriptors")]
    ids: Option<PathBuf>,
    /// Compute the descriptors with a built-in method instead of reading them.
    #[arg(long, value_parser = ["handcrafted"], conflicts_with = "weights")]
    method: Option<String>,
    /// Compute the descriptors with the whole model from these weights.
    #[arg(long, value_name = "W", conflicts_with = "descriptors")]
    weights: Option<PathBuf>,
    /// With --weights: clouds described per device submission (the same descriptors at any
    /// batch when the weights carry neighbour limits; memory grows with the batch).
    #[arg(long, value_name = "B", default_value_t = 8, value_parser = crate::at_least_one::<u64>)]
    batch: u64,
    /// With --weights: neighbour limits per level, e.g. 40,40,60,60,60 (default: the weights'
    /// own, else none, and then clouds go one at a time).
    #[arg(long, value_delimiter = ',', requires = "weights", conflicts_with_all = ["method", "descriptors"])]
    limits: Option<Vec<usize>>,
    #[command(flatten)]
    adapter: crate::device::AdapterArgs,
    /// Print JSON: {"queries", "database", "recall": {"1", "2", "3"}, "standard_error": {"1",
    /// "2", "3"}, "by_turn": [{"degrees": [from, to], "queries", "recall": {"1", "2", "3"}},
    /// ...]} (percentages and points; one binomial standard error of each recall; by_turn
    /// groups the queries by how far the camera turned from the database view they should
    /// retrieve).
    #[arg(long)]
    json: bool,
}

/// `{"1", "2", "3"}` of three per-k values.
pub fn at_k(v: [f64; 3]) -> serde_json::Value {
    serde_json::json!({ "1": v[0], "2": v[1], "3": v[2] })
}

/// One binomial standard error of each recall, in points.
pub fn standard_errors(r: &Recall) -> [f64; 3] {
    [1, 2, 3].map(|k| r.standard_error(k))
}

/// JSON form of a result, as the README and `aegis demo` print it.
pub fn recall_json(r: &Recall) -> serde_json::Value {
    serde_json::json!({
        "queries": r.queries,
        "database": r.database,
        "recall": at_k(r.recall),
        "standard_error": at_k(standard_errors(r)),
    })
}

/// JSON form of [`by_turn`]'s bins; an empty bin's recall is `null` (the table's `-`), not 0.
pub fn turns_json(bins: &[TurnBin]) -> serde_json::Value {
    bins.iter()
        .map(|b| {
            let recall = if b.queries == 0 {
                serde_json::Value::Null
            } else {
                at_k(b.recall)
            };
            serde_json::json!({
                "degrees": [b.from, b.to],
                "queries": b.queries,
                "recall": recall,
            })
        })
        .collect()
}

/// Recall@1 of each row grouped by the camera's turn ([`by_turn`]), the bins' query counts in
/// the header.
pub fn print_turns(rows: &[(&str, &[TurnBin])]) {
    let Some((_, first)) = rows.first() else {
        return;
    };
    println!("R@1 by the camera's turn from the database view a query should retrieve:");
    let mut header = format!("{:<24}", "degrees (queries)");
    for b in first.iter() {
        header.push_str(&format!(
            " {:>14}",
            format!("{}-{} ({})", b.from, b.to, b.queries)
        ));
    }
    println!("{header}");
    for (name, bins) in rows {
        let mut line = format!("{name:<24}");
        for b in bins.iter() {
            let cell = if b.queries == 0 {
                "-".to_string()
            } else {
                format!("{:.1}", b.recall[0])
            };
            line.push_str(&format!(" {cell:>14}"));
        }
        println!("{line}");
    }
}

/// The paper-style table rows.
pub fn print_table(rows: &[(&str, Recall)]) {
    println!("{:<24} {:>7} {:>7} {:>7}", "method", "R@1", "R@2", "R@3");
    for (name, r) in rows {
        println!(
            "{:<24} {:>7.2} {:>7.2} {:>7.2}",
            name, r.recall[0], r.recall[1], r.recall[2]
        );
    }
}

/// The line under a table that says how far its recalls can be trusted.
pub fn print_standard_error(r: &Recall) {
    let [a, b, c] = standard_errors(r);
    println!(
        "one binomial standard error on {} queries: {a:.1} / {b:.1} / {c:.1} points",
        r.queries
    );
}

/// Checks that the flags name one source of descriptors, before any file is read.
fn sources(args: &Args) -> anyhow::Result<()> {
    if args.weights.is_none() && args.batch != 8 {
        anyhow::bail!("--batch sets how --weights describes the clouds: it needs --weights");
    }
    match (&args.weights, &args.descriptors, &args.ids, &args.method) {
        (Some(_), None, None, None) | (None, Some(_), Some(_), None) => Ok(()),
        (None, None, None, Some(_)) => Ok(()),
        (_, Some(_), None, _) => {
            anyhow::bail!("--descriptors D.npy needs --ids IDS.txt, the cloud id of each row")
        }
        (_, None, Some(_), _) => anyhow::bail!(
            "--ids IDS.txt names the rows of a --descriptors D.npy file: give both, or leave \
             --ids out"
        ),
        (None, None, None, None) => anyhow::bail!(
            "give --weights W, --descriptors D.npy --ids IDS.txt, or --method handcrafted"
        ),
        _ => anyhow::bail!(
            "give one of --weights W, --descriptors D.npy --ids IDS.txt and --method, not \
             several"
        ),
    }
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    sources(args)?;
    let data = ScanNetPR::open(&args.data)?;
    let set = data.load_split(args.split)?;
    for (scene, why) in &set.skipped {
        eprintln!("skipped {scene}: {why}");
    }
    crate::note_shared_scenes(&args.data, args.split);
    let keyframes = set.keyframes();
    // Before any descriptor is read or computed: without queries there is no recall.
    if build_database(&keyframes).queries.is_empty() {
        anyhow::bail!("{}", no_queries(args, &data, &set));
    }
    if let Some(w) = &args.weights {
        let gpu = args.adapter.open()?;
        let weights = aegis::model::Weights::load(w)?;
        let limits = crate::pyramid::limits_arg(args.limits.as_deref())?;
        let embedder = aegis::train::stage2::Embedder::new(&gpu, &weights, None, limits)
            .with_context(|| format!("loading {}", w.display()))?;
        let dim = embedder.config().descriptor_dim;
        let batch = args.batch as usize;
        let desc = aegis::eval::describe_split(&set, dim, true, batch, |c| {
            embedder.describe_batch(&gpu, c)
        })?;
        check_finite(&set, &desc, dim, &format!("the weights {}", w.display()))?;
        return report(
            args,
            "aegis",
            &keyframes,
            &evaluate(&keyframes, &desc, dim)?,
        );
    }
    let (name, dim, desc) = match (&args.descriptors, &args.ids, &args.method) {
        (Some(d), Some(i), None) => {
            for (flag, p) in [("--descriptors", d), ("--ids", i)] {
                if p.is_dir() {
                    anyhow::bail!("{flag} {}: is a folder, not a file", p.display());
                }
            }
            let file = DescriptorFile::read(d, i)?;
            let mut index = data.split_index()?;
            let aligned = align_descriptors(&set, &file, |id| index.is_cloud(id))?;
            if aligned.ignored > 0 {
                eprintln!(
                    "ignored {} rows of {}: clouds of the data set that the {} split does not \
                     evaluate (other splits, skipped frames)",
                    aligned.ignored,
                    d.display(),
                    args.split.name()
                );
            }
            ("descriptors", file.dim, aligned.descriptors)
        }
        (None, None, Some(_)) => {
            let desc = aegis::eval::describe_split_each(&set, HANDCRAFTED_DIM, true, |c| {
                Ok(handcrafted_descriptor(c))
            })?;
            check_finite(&set, &desc, HANDCRAFTED_DIM, "the handcrafted method")?;
            ("handcrafted", HANDCRAFTED_DIM, desc)
        }
        _ => unreachable!("sources() admits one source"),
    };
    report(args, name, &keyframes, &evaluate(&keyframes, &desc, dim)?)
}

/// Why the split gives no query, naming the split file and the data folder.
fn no_queries(args: &Args, data: &ScanNetPR, set: &aegis::data::scannetpr::SceneSet) -> String {
    let split = data.split_file(args.split);
    let listed = data.scene_names(args.split).map_or(0, |n| n.len());
    let what = if listed == 0 {
        "it lists no scene".to_string()
    } else if set.frames.is_empty() {
        format!("it lists {listed} scene(s), none with a usable keyframe (see the skipped above)")
    } else {
        format!(
            "its {} keyframes are all database entries (each scan's keyframes are at least \
             {} m apart)",
            set.frames.len(),
            aegis::eval::REVISIT_RADIUS
        )
    };
    format!(
        "{}: the {} split ({}) has no queries to evaluate: {what}",
        args.data.display(),
        args.split.name(),
        split.display()
    )
}

/// An error naming `source` and the first cloud whose descriptor is not finite.
fn check_finite(
    set: &aegis::data::scannetpr::SceneSet,
    desc: &[f32],
    dim: usize,
    source: &str,
) -> anyhow::Result<()> {
    if let Some(i) = first_non_finite(desc, dim) {
        let f = &set.frames[i];
        anyhow::bail!(
            "{source} gave a descriptor with NaN or infinite values for cloud {} ({}): no \
             recall can be computed from it",
            f.id(),
            f.cloud.display()
        );
    }
    Ok(())
}

fn report(args: &Args, name: &str, keyframes: &[Keyframe], r: &Recall) -> anyhow::Result<()> {
    let turns = by_turn(keyframes, r);
    if args.json {
        let mut v = recall_json(r);
        v["by_turn"] = turns_json(&turns);
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{} split of {}: {} queries, {} database entries",
            args.split.name(),
            args.data.display(),
            r.queries,
            r.database
        );
        print_table(&[(name, r.clone())]);
        print_standard_error(r);
        print_turns(&[(name, &turns)]);
    }
    Ok(())
}
