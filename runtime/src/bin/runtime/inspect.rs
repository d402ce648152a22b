//! `runtime inspect MODEL [--json]`: validates a model file the way the engine does before
//! running it, and prints its config, tensor count, parameters and bytes.

use anyhow::Context;
use econgrasp_runtime::model_format::Model;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (safetensors).
    #[arg(value_name = "MODEL", required_unless_present = "model")]
    path: Option<PathBuf>,
    /// Model file (same as the positional argument).
    #[arg(long, conflicts_with = "path")]
    model: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let path = a.model.or(a.path).context("no model file given")?;
    let m = Model::load(&path).context("model refused")?;
    let c = m.config();
    let by_dtype: serde_json::Map<String, serde_json::Value> = m
        .bytes_by_dtype()
        .into_iter()
        .map(|(k, v)| (k, v.into()))
        .collect();
    if a.json {
        let j = serde_json::json!({
            "path": path.display().to_string(),
            "valid": true,
            "format_version": c.format_version,
            "preset": c.preset,
            "quantization": c.quantization.as_str(),
            "created_by": c.created_by,
            "training": c.training,
            "arch": c.arch,
            "tensors": m.tensor_count(),
            "stored_parameters": m.stored_parameters(),
            "trainable_parameters": m.trainable_parameters(),
            "bytes": m.file_bytes(),
            "bytes_by_dtype": by_dtype,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    let r = m.arch();
    println!("{}: valid econgrasp model", path.display());
    println!("  format version      {}", c.format_version);
    println!("  preset              {}", c.preset);
    println!("  quantization        {}", c.quantization);
    if let Some(by) = &c.created_by {
        println!("  created by          {by}");
    }
    if let Some(t) = &c.training {
        println!("  training            {t}");
    }
    println!(
        "  backbone            stem {}³ {}→{}, planes {:?}, features {}",
        r.stem_kernel, r.in_channels, r.init_dim, r.planes, r.feat_dim
    );
    println!(
        "  input               {} points, voxel {} m",
        r.num_points, r.voxel_size
    );
    println!(
        "  heads               {} seeds (graspness > {}), {} views, {} angles, {} depths, {} score classes",
        r.num_seeds, r.graspness_threshold, r.num_views, r.num_angles, r.num_depths, r.num_score_classes
    );
    println!(
        "  cylinder grouping   r {} m, h ({}, {}) m, {} samples, MLP {:?} / {:?}, tokens {}",
        r.cylinder_radius,
        r.cylinder_hmin,
        r.cylinder_hmax,
        r.cylinder_samples,
        r.group_mlp,
        r.group_mlp2,
        r.token_dim
    );
    println!("  tensors             {}", m.tensor_count());
    println!(
        "  parameters          {} stored (BN folded), {} trainable",
        m.stored_parameters(),
        m.trainable_parameters()
    );
    let by: Vec<String> = m
        .bytes_by_dtype()
        .into_iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    println!(
        "  bytes               {} ({})",
        m.file_bytes(),
        by.join(", ")
    );
    Ok(())
}
