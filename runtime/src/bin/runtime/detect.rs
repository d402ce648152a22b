//! `runtime detect`: grasps for one point cloud or depth image.

use std::path::PathBuf;
use std::time::Instant;

use crate::flags::{DepthFlags, DetectFlags};
use anyhow::{bail, Context, Result};
use econgrasp_runtime::engine::{Capacities, Engine};
use econgrasp_runtime::input::{self, DepthParams};
use econgrasp_runtime::model_format::Model;
use econgrasp_runtime::output;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (safetensors from `exporter init` or training).
    #[arg(long)]
    pub model: PathBuf,
    /// Point cloud: PLY (ascii or binary xyz), NPY (N×3 f32/f64), or a depth PNG (with --intrinsics).
    #[arg(long)]
    pub input: PathBuf,
    #[command(flatten)]
    pub depth: DepthFlags,
    #[command(flatten)]
    pub detect: DetectFlags,
    /// Write the grasps: `.npy` ((N,17) float32, graspnetAPI GraspGroup layout) or `.json`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the cloud and gripper meshes coloured by score as PLY (MeshLab).
    #[arg(long)]
    pub vis: Option<PathBuf>,
    /// Print the grasps and timings as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Reads the input file as a cloud (depth PNGs need intrinsics).
pub fn read_input(a: &Args) -> Result<Vec<[f32; 3]>> {
    let is_png = a
        .input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    let depth = match (is_png, a.depth.intrinsics) {
        (true, None) => bail!(
            "{} is a depth PNG: give --intrinsics fx,fy,cx,cy",
            a.input.display()
        ),
        (true, Some(k)) => Some(DepthParams {
            intrinsics: k,
            depth_scale: a.depth.depth_scale,
            mask: a.depth.mask.workspace_mask.clone(),
        }),
        (false, _) => None,
    };
    Ok(input::read_points(&a.input, depth.as_ref())?)
}

pub fn run(a: Args) -> Result<()> {
    let model = Model::load(&a.model).with_context(|| format!("loading {}", a.model.display()))?;
    let cloud = read_input(&a).with_context(|| format!("reading {}", a.input.display()))?;
    let mut engine = Engine::new(&model, Capacities::for_model(&model), a.detect.options())?;
    let t0 = Instant::now();
    let grasps = engine.detect(&cloud)?.to_vec();
    let total = t0.elapsed();

    if let Some(out) = &a.out {
        match out.extension().and_then(|e| e.to_str()) {
            Some("npy") => output::write_grasps_npy(out, &grasps)?,
            Some("json") => output::write_grasps_json(out, &grasps)?,
            _ => bail!("--out must end in .npy or .json"),
        }
    }
    if let Some(vis) = &a.vis {
        output::write_scene_ply(vis, &cloud, &grasps)?;
    }
    let stats = engine.stats();
    if a.json {
        let mut timing = serde_json::Map::new();
        for (name, d) in engine.timings() {
            timing.insert(name.to_string(), serde_json::json!(d.as_secs_f64() * 1e3));
        }
        timing.insert("total".into(), serde_json::json!(total.as_secs_f64() * 1e3));
        let mut v = output::grasps_json(&grasps);
        v["timing_ms"] = serde_json::Value::Object(timing);
        v["stats"] = serde_json::json!({
            "input_points": stats.input_points, "sampled_points": stats.sampled_points,
            "voxels": stats.voxels, "graspable_points": stats.graspable_points, "seeds": stats.seeds,
        });
        println!("{v}");
    } else {
        println!(
            "{} grasps from {} points ({} voxels, {} graspable points, {} seeds) in {:.1} ms",
            grasps.len(),
            stats.input_points,
            stats.voxels,
            stats.graspable_points,
            stats.seeds,
            total.as_secs_f64() * 1e3
        );
        for (i, g) in grasps.iter().take(10).enumerate() {
            println!(
                "{i:3}: score {:7.3} width {:.3} depth {:.2} at ({:.3}, {:.3}, {:.3})",
                g.score, g.width, g.depth, g.translation[0], g.translation[1], g.translation[2]
            );
        }
    }
    Ok(())
}
