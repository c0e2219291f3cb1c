//! `aegis info FILE.ply [--json]`: what a PLY file holds, as aegis reads it.

use std::path::PathBuf;

use aegis::data::{read_ply_full, PlyCloud, ReadOptions};

/// Show the number of points, the fields, colour and label presence and the bounding box.
#[derive(clap::Args)]
pub struct Args {
    /// The PLY file (ascii, binary little- or big-endian).
    pub file: PathBuf,
    /// Print one JSON object (keys: points, fields, has_color, has_label, bbox_min, bbox_max).
    #[arg(long)]
    pub json: bool,
    /// Drop points with NaN or infinite coordinates instead of failing.
    #[arg(long)]
    pub drop_invalid: bool,
}

/// Runs `aegis info`.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let opts = ReadOptions {
        drop_invalid: args.drop_invalid,
    };
    let ply = read_ply_full(&args.file, &opts)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary_json(&ply))?);
    } else {
        print!("{}", summary_text(&args.file, &ply));
    }
    Ok(())
}

/// The JSON object; the reader never returns an empty cloud, so the box always exists.
fn summary_json(ply: &PlyCloud) -> serde_json::Value {
    let (lo, hi) = ply.cloud.bbox().unwrap_or_default();
    serde_json::json!({
        "points": ply.cloud.len(),
        "fields": ply.fields.iter().map(ToString::to_string).collect::<Vec<_>>(),
        "has_color": ply.cloud.colors.is_some(),
        "has_label": ply.cloud.labels.is_some(),
        "bbox_min": lo.map(shortest),
        "bbox_max": hi.map(shortest),
        "format": ply.format.to_string(),
        "dropped_invalid": ply.dropped,
    })
}

/// `v` as the f64 with the same shortest decimal form, so JSON shows `1.03281`, not
/// `1.0328099727630615` (the exact value of the f32 nearest 1.03281).
fn shortest(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(f64::from(v))
}

fn summary_text(file: &std::path::Path, ply: &PlyCloud) -> String {
    let (lo, hi) = ply.cloud.bbox().unwrap_or_default();
    let yes_no = |b: bool| if b { "yes" } else { "no" };
    let fields: Vec<String> = ply.fields.iter().map(ToString::to_string).collect();
    let mut s = format!("{}\n", file.display());
    s += &format!("  format    {}\n", ply.format);
    s += &format!("  points    {}\n", ply.cloud.len());
    if ply.dropped > 0 {
        s += &format!(
            "  dropped   {} with NaN or infinite coordinates\n",
            ply.dropped
        );
    }
    s += &format!("  fields    {}\n", fields.join(" "));
    s += &format!("  colour    {}\n", colour_text(ply));
    s += &format!("  labels    {}\n", yes_no(ply.cloud.labels.is_some()));
    s += &format!("  bbox min  {}\n", vec3(lo));
    s += &format!("  bbox max  {}\n", vec3(hi));
    s
}

/// "yes", or "no" with the colour channels the file does have when it has some but not all
/// three of one naming (red/green without blue, say: aegis reads no colour from it).
fn colour_text(ply: &PlyCloud) -> String {
    if ply.cloud.colors.is_some() {
        return "yes".into();
    }
    let families = [
        ["red", "green", "blue"],
        ["diffuse_red", "diffuse_green", "diffuse_blue"],
    ];
    let has = |n: &str| ply.fields.iter().any(|f| f.name == n);
    for family in families {
        let present: Vec<&str> = family.iter().copied().filter(|n| has(n)).collect();
        if !present.is_empty() {
            let missing: Vec<&str> = family.iter().copied().filter(|n| !has(n)).collect();
            return format!(
                "no ({} without {}: all three are needed)",
                present.join(" and "),
                missing.join(" and ")
            );
        }
    }
    "no".into()
}

fn vec3(v: [f32; 3]) -> String {
    format!("[{:.4}, {:.4}, {:.4}]", v[0], v[1], v[2])
}
