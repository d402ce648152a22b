//! Test frames of an `exporter synth` dataset for `exporter eval`.

use super::command::{Camera, SceneData, Split};
use anyhow::{bail, Result};
use std::path::Path;

/// Scenes of `split` with their objects, poses, clouds and depth images.
pub fn load(
    dir: &Path,
    _split: Split,
    _camera: Camera,
    _max_frames: Option<usize>,
) -> Result<Vec<SceneData>> {
    bail!(
        "{}: reading synthetic datasets is not available yet (exporter::dataset has no frame \
         reader); a fixture folder with eval_golden.safetensors works",
        dir.display()
    )
}
