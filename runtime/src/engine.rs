//! The preallocated inference engine (to be completed): cloud → voxels → backbone → heads →
//! decode → NMS / collision filter → grasps. Built once; `detect` performs no heap allocation.

use crate::grasp::Grasp;
use crate::model_format::Model;

/// Capacities the engine preallocates for.
#[derive(Debug, Clone, Copy)]
pub struct Capacities {
    /// Largest input cloud accepted; larger clouds are subsampled deterministically.
    pub max_input_points: usize,
    /// Most grasps returned (after NMS / top-K).
    pub max_grasps: usize,
}

impl Capacities {
    pub fn for_model(_model: &Model) -> Self {
        Capacities {
            max_input_points: 1280 * 720,
            max_grasps: 1024,
        }
    }
}

/// Post-processing options.
#[derive(Debug, Clone, Copy)]
pub struct DetectOptions {
    /// Keep at most this many grasps (sorted by score, descending).
    pub top_k: usize,
    /// GraspNet NMS (0.03 m, 30°).
    pub nms: bool,
    /// Model-free collision filter against the input cloud.
    pub collision: bool,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            top_k: 1024,
            nms: false,
            collision: false,
        }
    }
}

/// Why a frame was refused.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("point {index} is not finite")]
    NonFinite { index: usize },
}

pub struct Engine {
    grasps: Vec<Grasp>,
    len: usize,
}

impl Engine {
    pub fn new(_model: &Model, caps: Capacities, _opts: DetectOptions) -> anyhow::Result<Engine> {
        Ok(Engine {
            grasps: vec![Grasp::default(); caps.max_grasps],
            len: 0,
        })
    }

    /// Grasps for one cloud (camera frame, metres), best first. An empty cloud gives no grasps.
    pub fn detect(&mut self, cloud: &[[f32; 3]]) -> Result<&[Grasp], DetectError> {
        if let Some(index) = cloud.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(DetectError::NonFinite { index });
        }
        self.len = 0;
        Ok(&self.grasps[..self.len])
    }
}
