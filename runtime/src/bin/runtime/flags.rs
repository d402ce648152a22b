//! Command-line flags shared by several subcommands (one definition each).

use std::path::PathBuf;

use anyhow::Result;
use econgrasp_runtime::engine::DetectOptions;
use econgrasp_runtime::input::{Intrinsics, WorkspaceMask};

/// How a depth PNG becomes points (`detect`, `bench`).
#[derive(clap::Args, Debug, Clone)]
pub struct DepthFlags {
    /// Depth PNG intrinsics fx,fy,cx,cy (pixels).
    #[arg(long)]
    pub intrinsics: Option<Intrinsics>,
    /// Depth units per metre of a depth PNG.
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f32,
    #[command(flatten)]
    pub mask: MaskFlags,
}

/// Which depth pixels to keep (`detect`, `bench` through [`DepthFlags`], and `serve`).
#[derive(clap::Args, Debug, Clone)]
pub struct MaskFlags {
    /// Workspace mask PNG of the depth image's size (nonzero = keep).
    #[arg(long)]
    pub workspace_mask: Option<PathBuf>,
}

impl MaskFlags {
    /// Reads the mask, if one was given (its errors name the file).
    pub fn read(&self) -> Result<Option<WorkspaceMask>> {
        Ok(self
            .workspace_mask
            .as_deref()
            .map(WorkspaceMask::read)
            .transpose()?)
    }

    /// Reads the mask for a depth image of `width × height`: a mask of another size is an error.
    pub fn read_for(&self, width: usize, height: usize) -> Result<Option<WorkspaceMask>> {
        let (Some(mask), Some(path)) = (self.read()?, &self.workspace_mask) else {
            return Ok(None);
        };
        mask.fit(path, width, height)?;
        Ok(Some(mask))
    }
}

/// Seed selection and post-processing (`detect`, `bench`, `serve`).
#[derive(clap::Args, Debug, Clone)]
pub struct DetectFlags {
    /// Workspace box in the camera frame: xmin,xmax,ymin,ymax,zmin,zmax (metres).
    #[arg(long, value_parser = parse_workspace)]
    pub workspace: Option<[f32; 6]>,
    /// Keep the K best grasps.
    #[arg(long, default_value_t = 50)]
    pub top: usize,
    /// GraspNet NMS (0.03 m, 30°).
    #[arg(long)]
    pub nms: bool,
    /// Model-free collision filter against the input cloud.
    #[arg(long)]
    pub collision: bool,
    /// Sample seeds from every point, ignoring the graspness mask (untrained models, worst-case
    /// timing).
    #[arg(long)]
    pub all_seeds: bool,
}

impl DetectFlags {
    pub fn options(&self) -> DetectOptions {
        DetectOptions {
            top_k: self.top,
            nms: self.nms,
            collision: self.collision,
            workspace: self.workspace,
            all_seeds: self.all_seeds,
        }
    }
}

fn parse_workspace(s: &str) -> Result<[f32; 6], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|t| t.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    let b: [f32; 6] = v
        .try_into()
        .map_err(|_| "expected 6 numbers: xmin,xmax,ymin,ymax,zmin,zmax".to_string())?;
    if !b.iter().all(|x| x.is_finite()) || b[0] >= b[1] || b[2] >= b[3] || b[4] >= b[5] {
        return Err("workspace bounds must be finite with min < max".into());
    }
    Ok(b)
}
