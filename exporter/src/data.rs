//! Reading an `exporter synth` dataset, for training and evaluation alike: `dataset.json` and
//! its split lists, each scene's economic labels and object ids, and each frame file (depth,
//! workspace crop, intrinsics, poses), with the per-point labels training needs (objectness from
//! the segmentation, point graspness). File layout and tensor names: [`crate::dataset`].

use crate::dataset::TensorFile;
use crate::labels::EconomicLabels;
use anyhow::{bail, ensure, Context, Result};
use econgrasp_runtime::input::{depth_to_points_into, Intrinsics};
use safetensors::Dtype;
use std::path::{Path, PathBuf};

/// `dataset.json` of a dataset folder.
pub fn read_info(dir: &Path) -> Result<serde_json::Value> {
    let p = dir.join("dataset.json");
    let text = std::fs::read_to_string(&p).with_context(|| {
        format!(
            "{}: not an `exporter synth` dataset (no dataset.json) nor a fixture folder \
             (no eval_golden.safetensors)",
            dir.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// Scene ids of split `name` (`train`, `test_seen`, …).
pub fn split_scenes(dir: &Path, name: &str) -> Result<Vec<u32>> {
    let info = read_info(dir)?;
    let splits = info["splits"]
        .as_array()
        .context("dataset.json: no `splits` list")?;
    let Some(sp) = splits.iter().find(|s| s["name"].as_str() == Some(name)) else {
        let have: Vec<&str> = splits.iter().filter_map(|s| s["name"].as_str()).collect();
        bail!(
            "{}: no split `{name}` (it has: {}); build it with `exporter synth --preset synth-v1 \
             --splits {name}`",
            dir.display(),
            have.join(", ")
        );
    };
    sp["scenes"]
        .as_array()
        .context("split without `scenes`")?
        .iter()
        .map(|v| {
            v.as_u64()
                .map(|x| x as u32)
                .context("dataset.json: scene id")
        })
        .collect()
}

pub fn scene_dir(dir: &Path, id: u32) -> PathBuf {
    dir.join("scenes").join(format!("scene_{id:04}"))
}

/// A tensor of u32s.
pub fn u32s(f: &TensorFile, name: &str) -> Result<Vec<u32>> {
    let (_, d) = f.raw(name, Dtype::U32)?;
    Ok(d.chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// One scene's economic labels, object ids and frame files.
pub struct SceneRecord {
    pub id: u32,
    pub labels: EconomicLabels,
    pub object_ids: Vec<u32>,
    pub frames: Vec<PathBuf>,
}

pub fn read_scene(dir: &Path, id: u32) -> Result<SceneRecord> {
    let sd = scene_dir(dir, id);
    let sf = TensorFile::open(&sd.join("scene.safetensors"))?;
    let object_ids = u32s(&sf, "object_ids")?;
    let (cs, _) = sf.f32("camera_poses")?;
    let views = cs.first().copied().unwrap_or(0);
    let (labels, file_ids) = crate::economic::read_safetensors(&sd.join("economic.safetensors"))?;
    ensure!(
        file_ids.is_empty() || file_ids == object_ids,
        "{}: economic labels name objects {file_ids:?}, the scene has {object_ids:?}",
        sd.display()
    );
    let frames = (0..views)
        .map(|v| sd.join("frames").join(format!("{v:04}.safetensors")))
        .collect();
    Ok(SceneRecord {
        id,
        labels,
        object_ids,
        frames,
    })
}

/// A frame's workspace-cropped cloud with its per-point labels.
pub struct LabelledFrame {
    /// Camera-frame points (valid pixels inside the workspace, row-major pixel order).
    pub cloud: Vec<[f32; 3]>,
    /// 1 where the pixel belongs to an object (segmentation > 0).
    pub objectness: Vec<u8>,
    /// Point graspness (min-max normalised over the frame).
    pub graspness: Vec<f32>,
    /// Object → camera, 3×4 row-major, one per scene object.
    pub object_poses: Vec<[[f32; 4]; 3]>,
}

/// The arrays of one frame file that every reader uses.
pub struct FrameFile {
    pub file: TensorFile,
    pub width: usize,
    pub height: usize,
    /// Millimetres, row-major; 0 = no return.
    pub depth: Vec<u16>,
    /// GraspNet's workspace crop, as a 0/1 mask.
    pub workspace: Vec<u8>,
    pub intrinsics: Intrinsics,
    /// Object → camera, row-major 4×4, one per scene object.
    pub object_poses: Vec<[f32; 16]>,
}

impl FrameFile {
    pub fn open(path: &Path, num_objects: usize) -> Result<FrameFile> {
        let f = TensorFile::open(path)?;
        let (ds, depth) = f.u16("depth")?;
        ensure!(ds.len() == 2, "depth has shape {ds:?}, expected [H, W]");
        let (height, width) = (ds[0], ds[1]);
        let (ws, mask) = f.bool("workspace")?;
        ensure!(ws == ds, "workspace has shape {ws:?}, depth {ds:?}");
        let (_, k) = f.f32("intrinsics")?;
        ensure!(k.len() == 9, "intrinsics: {} floats, expected 9", k.len());
        let intrinsics = Intrinsics {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
        };
        intrinsics.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
        let (ps, op) = f.f32("object_poses")?;
        ensure!(
            ps.first() == Some(&num_objects) && op.len() == num_objects * 16,
            "object_poses has shape {ps:?}, the scene has {num_objects} objects"
        );
        let object_poses = op
            .chunks_exact(16)
            .map(|m| m.try_into().expect("16 floats"))
            .collect();
        Ok(FrameFile {
            file: f,
            width,
            height,
            depth,
            workspace: mask.iter().map(|&b| b as u8).collect(),
            intrinsics,
            object_poses,
        })
    }

    /// The depth image back-projected inside the workspace (valid pixels, row-major order): the
    /// cloud `runtime detect --workspace-mask` gets.
    pub fn cloud(&self) -> Vec<[f32; 3]> {
        let (w, h) = (self.width, self.height);
        let mut cloud = vec![[0f32; 3]; w * h];
        let k = &self.intrinsics;
        let n = depth_to_points_into(
            &self.depth,
            w,
            h,
            k,
            1000.0,
            Some(&self.workspace),
            &mut cloud,
        );
        cloud.truncate(n);
        cloud
    }
}

pub fn read_labelled_frame(path: &Path, num_objects: usize) -> Result<LabelledFrame> {
    let ff = FrameFile::open(path, num_objects)?;
    let f = &ff.file;
    let (ss, seg) = f.u8("seg")?;
    ensure!(
        ss == [ff.height, ff.width],
        "seg has shape {ss:?}, depth [{}, {}]",
        ff.height,
        ff.width
    );
    let (_, graspness) = f.f32("graspness")?;
    let index = u32s(f, "cloud_index")?;
    ensure!(
        index.len() == graspness.len(),
        "cloud_index has {} entries, graspness {}",
        index.len(),
        graspness.len()
    );
    let cloud = ff.cloud();
    ensure!(
        cloud.len() == index.len(),
        "{} cropped points, but graspness for {}",
        cloud.len(),
        index.len()
    );
    let objectness = index
        .iter()
        .map(|&p| seg.get(p as usize).map_or(0, |&s| (s > 0) as u8))
        .collect();
    let object_poses = ff
        .object_poses
        .iter()
        .map(|m| std::array::from_fn(|r| std::array::from_fn(|c| m[r * 4 + c])))
        .collect();
    Ok(LabelledFrame {
        cloud,
        objectness,
        graspness,
        object_poses,
    })
}
