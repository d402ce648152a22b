//! Our own dataset format (safetensors files) and `exporter labels`.
//!
//! Layout of a dataset folder (what `exporter synth` writes):
//! ```text
//! DIR/
//!   dataset.json                     # preset, splits, object list, parameters, timings
//!   objects/<name>.dense.safetensors # dense labels per object (only with --dense)
//!   scenes/scene_%04d/
//!     economic.safetensors           # economic labels of the scene
//!     collision.safetensors          # dense scene collision (only with --dense)
//!     frames/%04d.safetensors        # one camera view
//! ```
//!
//! Tensors (all little-endian, row-major):
//!
//! `*.dense.safetensors` (metadata `format = econgrasp-dense-v1`, `spacing`, `seed`):
//! | name | dtype | shape | content |
//! |---|---|---|---|
//! | `points` | F32 | [Np,3] | label points, object frame (m) |
//! | `scores` | U8 | [Np,300,12,4] | `10·μ` (1..=10), 0 = μ −1 (no force closure or self-collision) |
//! | `widths` | U16 | [Np,300,12,4] | width in units of 10 µm |
//!
//! `collision.safetensors` (`format = econgrasp-collision-v1`): `obj_%03d` BOOL [Np_i,300,12,4]
//! per object of the scene (scene order), true = collides with another object or the table
//! (grasps with μ = −1 are not tested and read false).
//!
//! `economic.safetensors`: E1's format (`economic::write_safetensors`): the arrays of the paper's
//! `generate_economic.py` with the same names, dtypes and shapes, plus metadata `object_ids`.
//!
//! `scene.safetensors` (`format = econgrasp-scene-v1`, metadata `seed`, `object_names` JSON):
//! `object_poses` F32 [n,4,4] object → table, `camera_poses` F32 [V,4,4] camera → table,
//! `object_ids` U32 [n] (index into `dataset.json`'s object list).
//!
//! `frames/%04d.safetensors` (`format = econgrasp-frame-v1`): `depth` U16 [H,W] millimetres
//! (0 = no return), `seg` U8 [H,W] (0 = background, i + 1 = scene object i), `workspace` BOOL
//! [H,W] (GraspNet's crop), `camera_pose` F32 [4,4] camera → table, `object_poses` F32 [n,4,4]
//! object → camera, `intrinsics` F32 [3,3], `graspness` F32 [M] point graspness of the cropped
//! cloud (valid pixels inside the workspace, row-major pixel order), `cloud_index` U32 [M] the
//! pixel index of each of those points.

use crate::labels::{DenseLabels, GRASPS_PER_POINT, NUM_ANGLES, NUM_DEPTHS};
use crate::labels::{SceneCollision, NUM_VIEWS};
use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::Path;

/// A tensor to be written: name, dtype, shape, little-endian bytes.
pub struct OwnedTensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl OwnedTensor {
    pub fn f32(name: &str, shape: Vec<usize>, v: &[f32]) -> Self {
        let data = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        OwnedTensor {
            name: name.into(),
            dtype: Dtype::F32,
            shape,
            data,
        }
    }
    pub fn u8(name: &str, shape: Vec<usize>, v: Vec<u8>) -> Self {
        OwnedTensor {
            name: name.into(),
            dtype: Dtype::U8,
            shape,
            data: v,
        }
    }
    pub fn u16(name: &str, shape: Vec<usize>, v: &[u16]) -> Self {
        let data = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        OwnedTensor {
            name: name.into(),
            dtype: Dtype::U16,
            shape,
            data,
        }
    }
    pub fn bool(name: &str, shape: Vec<usize>, v: &[bool]) -> Self {
        OwnedTensor {
            name: name.into(),
            dtype: Dtype::BOOL,
            shape,
            data: v.iter().map(|&b| b as u8).collect(),
        }
    }
}

/// Writes tensors and string metadata to a safetensors file.
pub fn write_tensors(
    path: &Path,
    tensors: &[OwnedTensor],
    meta: HashMap<String, String>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|t| {
            let v = safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.data)
                .map_err(|e| anyhow::anyhow!("tensor {}: {e}", t.name))?;
            Ok((t.name.clone(), v))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, Some(meta), path)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

/// A safetensors file read into memory.
pub struct TensorFile {
    bytes: Vec<u8>,
}

impl TensorFile {
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow::anyhow!("{}: not a safetensors file: {e}", path.display()))?;
        Ok(TensorFile { bytes })
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("validated at open")
    }

    pub fn metadata(&self) -> HashMap<String, String> {
        SafeTensors::read_metadata(&self.bytes)
            .ok()
            .and_then(|(_, m)| m.metadata().clone())
            .unwrap_or_default()
    }

    pub fn names(&self) -> Vec<String> {
        self.st().names().into_iter().map(String::from).collect()
    }

    /// Raw bytes and shape of tensor `name`, checking its dtype.
    pub fn raw(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, &[u8])> {
        let st = self.st();
        let t = st
            .tensor(name)
            .map_err(|_| anyhow::anyhow!("missing tensor `{name}`"))?;
        if t.dtype() != dtype {
            bail!(
                "tensor `{name}` has dtype {:?}, expected {dtype:?}",
                t.dtype()
            );
        }
        let shape = t.shape().to_vec();
        let data = t.data();
        // Re-borrow from our own buffer (the view borrows it too).
        let off = data.as_ptr() as usize - self.bytes.as_ptr() as usize;
        Ok((shape, &self.bytes[off..off + data.len()]))
    }

    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let (s, d) = self.raw(name, Dtype::F32)?;
        Ok((
            s,
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ))
    }
    pub fn u8(&self, name: &str) -> Result<(Vec<usize>, Vec<u8>)> {
        let (s, d) = self.raw(name, Dtype::U8)?;
        Ok((s, d.to_vec()))
    }
    pub fn u16(&self, name: &str) -> Result<(Vec<usize>, Vec<u16>)> {
        let (s, d) = self.raw(name, Dtype::U16)?;
        Ok((
            s,
            d.chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect(),
        ))
    }
    pub fn bool(&self, name: &str) -> Result<(Vec<usize>, Vec<bool>)> {
        let (s, d) = self.raw(name, Dtype::BOOL)?;
        Ok((s, d.iter().map(|&b| b != 0).collect()))
    }

    /// Sum of the tensor payload bytes (the header excluded).
    pub fn payload_bytes(&self) -> u64 {
        self.st()
            .tensors()
            .iter()
            .map(|(_, t)| t.data().len() as u64)
            .sum()
    }
}

fn expect_shape(name: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got != want {
        bail!("tensor `{name}` has shape {got:?}, expected {want:?}");
    }
    Ok(())
}

fn meta(format: &str) -> HashMap<String, String> {
    HashMap::from([("format".to_string(), format.to_string())])
}

fn grasp_shape(np: usize) -> Vec<usize> {
    vec![np, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS]
}

/// Writes an object's dense labels (`econgrasp-dense-v1`).
pub fn write_dense(path: &Path, l: &DenseLabels) -> Result<()> {
    let np = l.num_points();
    let pts: Vec<f32> = l.points.iter().flatten().copied().collect();
    let scores: Vec<u8> = l
        .scores
        .iter()
        .map(|&m| if m > 0.0 { (m * 10.0).round() as u8 } else { 0 })
        .collect();
    let widths: Vec<u16> = l
        .widths
        .iter()
        .map(|&w| {
            (w / crate::dense::WIDTH_UNIT)
                .round()
                .clamp(0.0, u16::MAX as f32) as u16
        })
        .collect();
    write_tensors(
        path,
        &[
            OwnedTensor::f32("points", vec![np, 3], &pts),
            OwnedTensor::u8("scores", grasp_shape(np), scores),
            OwnedTensor::u16("widths", grasp_shape(np), &widths),
        ],
        meta("econgrasp-dense-v1"),
    )
}

/// Reads an object's dense labels.
pub fn read_dense(path: &Path) -> Result<DenseLabels> {
    let f = TensorFile::open(path)?;
    read_dense_from(&f).with_context(|| format!("reading dense labels {}", path.display()))
}

fn read_dense_from(f: &TensorFile) -> Result<DenseLabels> {
    let (ps, pts) = f.f32("points")?;
    if ps.len() != 2 || ps[1] != 3 {
        bail!("tensor `points` has shape {ps:?}, expected [Np, 3]");
    }
    let np = ps[0];
    let (ss, s) = f.u8("scores")?;
    expect_shape("scores", &ss, &grasp_shape(np))?;
    let (ws, w) = f.u16("widths")?;
    expect_shape("widths", &ws, &grasp_shape(np))?;
    debug_assert_eq!(s.len(), np * GRASPS_PER_POINT);
    Ok(DenseLabels {
        points: pts.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        scores: s
            .iter()
            .map(|&k| {
                if k == 0 {
                    -1.0
                } else {
                    crate::dense::mu_of_class(k as usize)
                }
            })
            .collect(),
        widths: w
            .iter()
            .map(|&x| x as f32 * crate::dense::WIDTH_UNIT)
            .collect(),
    })
}

/// Writes a scene's dense collision tables (`econgrasp-collision-v1`).
pub fn write_collision(path: &Path, per_object: &[SceneCollision]) -> Result<()> {
    let t: Vec<OwnedTensor> = per_object
        .iter()
        .enumerate()
        .map(|(i, c)| {
            OwnedTensor::bool(
                &format!("obj_{i:03}"),
                grasp_shape(c.len() / GRASPS_PER_POINT),
                c,
            )
        })
        .collect();
    write_tensors(path, &t, meta("econgrasp-collision-v1"))
}

#[derive(clap::Args, Debug)]
pub struct LabelsArgs {
    /// Dataset folder written by `exporter synth`.
    #[arg(long)]
    pub data: std::path::PathBuf,
    /// Require and measure the dense label files (written by `synth --dense`); without it the
    /// dense size is only the GraspNet-layout estimate from the label point counts.
    #[arg(long)]
    pub dense: bool,
    /// Also time what a loader reads per batch of 4 training frames, economic against dense
    /// labels, over this many batches (`economy`).
    #[arg(long)]
    pub loading: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Label storage of a dataset (`exporter labels`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LabelBytes {
    pub scenes: usize,
    pub objects: usize,
    /// Economic label files (one per scene), bytes on disk.
    pub economic_bytes: u64,
    /// Dense files on disk: per-object labels plus per-scene collision (None when absent).
    pub dense_bytes: Option<u64>,
    pub dense_object_bytes: u64,
    pub dense_collision_bytes: u64,
    /// The same dense labels in GraspNet-1Billion's layout (`grasp_label` npz: points f32,
    /// offsets 3×f32, scores f32, collision bool per grasp; `collision_label`: bool per grasp
    /// per scene object), from the point counts.
    pub graspnet_dense_bytes: u64,
    /// `graspnet_dense_bytes / economic_bytes` (the paper: 55 GB / 1.6 GB ≈ 34).
    pub ratio_graspnet: f64,
    /// `dense_bytes / economic_bytes` when the dense files are present.
    pub ratio_dense: Option<f64>,
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

/// Measures the label storage of a dataset folder.
pub fn label_bytes(dir: &Path, require_dense: bool) -> Result<LabelBytes> {
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("dataset.json"))
            .with_context(|| format!("{}: not a dataset (no dataset.json)", dir.display()))?,
    )?;
    let mut points: HashMap<u64, u64> = HashMap::new();
    for o in info["objects"].as_array().into_iter().flatten() {
        if let (Some(id), Some(n)) = (o["id"].as_u64(), o["label_points"].as_u64()) {
            points.insert(id, n);
        }
    }
    let per_grasp_object = (3 * 4 + 4 + 1) as u64;
    let g = GRASPS_PER_POINT as u64;
    let mut r = LabelBytes {
        objects: points.len(),
        ..Default::default()
    };
    r.graspnet_dense_bytes = points
        .values()
        .map(|&n| n * 12 + n * g * per_grasp_object)
        .sum();
    let scenes = dir.join("scenes");
    let mut names: Vec<_> = std::fs::read_dir(&scenes)
        .with_context(|| format!("listing {}", scenes.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    names.sort();
    for sd in names {
        let econ = sd.join("economic.safetensors");
        if !econ.exists() {
            continue;
        }
        r.scenes += 1;
        r.economic_bytes += file_len(&econ);
        let (_, ids) = crate::economic::read_safetensors(&econ)?;
        for id in ids {
            r.graspnet_dense_bytes += points.get(&(id as u64)).copied().unwrap_or(0) * g;
        }
        let coll = sd.join("collision.safetensors");
        if coll.exists() {
            r.dense_collision_bytes += file_len(&coll);
        } else if require_dense {
            bail!(
                "{}: no dense collision (build with `synth --dense`)",
                coll.display()
            );
        }
    }
    let od = dir.join("objects");
    if od.exists() {
        for e in std::fs::read_dir(&od)?.flatten() {
            if e.path().to_string_lossy().ends_with(".dense.safetensors") {
                r.dense_object_bytes += file_len(&e.path());
            }
        }
    }
    if require_dense && r.dense_object_bytes == 0 {
        bail!(
            "{}: no dense object labels (build with `synth --dense`)",
            od.display()
        );
    }
    let e = r.economic_bytes.max(1) as f64;
    r.ratio_graspnet = r.graspnet_dense_bytes as f64 / e;
    if r.dense_object_bytes > 0 {
        let d = r.dense_object_bytes + r.dense_collision_bytes;
        r.dense_bytes = Some(d);
        r.ratio_dense = Some(d as f64 / e);
    }
    Ok(r)
}

pub fn run_labels(a: LabelsArgs) -> Result<()> {
    let r = label_bytes(&a.data, a.dense)?;
    let loading = match a.loading {
        Some(n) => Some(crate::economy::measure(&a.data, n.max(1), 4)?),
        None => None,
    };
    if a.json {
        let mut j = serde_json::to_value(&r)?;
        if let Some(l) = &loading {
            j["loading"] = serde_json::to_value(l)?;
        }
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    let mb = |b: u64| b as f64 / 1e6;
    println!("{} scenes, {} objects", r.scenes, r.objects);
    println!(
        "economic labels           {:>12.2} MB",
        mb(r.economic_bytes)
    );
    if let Some(d) = r.dense_bytes {
        println!(
            "dense labels (ours)       {:>12.2} MB  (objects {:.2}, scene collision {:.2}); ratio {:.1}",
            mb(d),
            mb(r.dense_object_bytes),
            mb(r.dense_collision_bytes),
            r.ratio_dense.unwrap_or(0.0)
        );
    }
    println!(
        "dense, GraspNet layout    {:>12.2} MB  ratio {:.1} (paper: 55 GB / 1.6 GB ≈ 34)",
        mb(r.graspnet_dense_bytes),
        r.ratio_graspnet
    );
    if let Some(l) = loading {
        println!(
            "per batch of {} frames (median of {}): frames {:.1} ms, economic labels {:.1} ms, \
             dense labels {:.1} ms ({:.1}x)",
            l.batch,
            l.batches,
            l.frames_ms,
            l.economic_labels_ms,
            l.dense_labels_ms,
            l.dense_labels_ms / l.economic_labels_ms.max(1e-9)
        );
        println!(
            "decoded labels of the train split: economic {:.1} MB, dense {:.1} MB ({} objects)",
            mb(l.economic_resident_bytes),
            mb(l.dense_resident_bytes),
            l.dense_objects
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense_round_trip() {
        let np = 2;
        let mut l = DenseLabels {
            points: vec![[0.1, 0.2, 0.3], [-0.1, 0.0, 0.5]],
            scores: vec![-1.0; np * GRASPS_PER_POINT],
            widths: vec![0.0; np * GRASPS_PER_POINT],
        };
        for i in 0..l.scores.len() {
            if i % 3 == 0 {
                l.scores[i] = crate::dense::mu_of_class(1 + i % 10);
                l.widths[i] = (i % 1000) as f32 * 1e-4;
            }
        }
        l.widths = l
            .widths
            .iter()
            .map(|w| (w / crate::dense::WIDTH_UNIT).round() * crate::dense::WIDTH_UNIT)
            .collect();
        let dir = std::env::temp_dir().join(format!("econgrasp-dense-rt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.safetensors");
        write_dense(&p, &l).unwrap();
        let r = read_dense(&p).unwrap();
        assert_eq!(r.points, l.points);
        assert_eq!(r.scores, l.scores);
        for (a, b) in r.widths.iter().zip(&l.widths) {
            assert!((a - b).abs() < 1e-7);
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
