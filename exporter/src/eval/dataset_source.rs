//! Test frames of an `exporter synth` dataset for `exporter eval`.
//!
//! A split's scenes come from `dataset.json`; per scene, `scene.safetensors` gives the object ids
//! (indices into the dataset's object list) and `frames/%04d.safetensors` the depth image, the
//! workspace mask, the intrinsics, the camera → table pose and the object → camera poses. The
//! cloud is the depth image back-projected inside the workspace mask (GraspNet's crop, the cloud
//! the runtime gets from `--mask`), with the runtime's own `depth_to_points_into`.
//!
//! Meshes are not in the dataset. Each object is rebuilt from, in this order: the mesh path
//! recorded in `dataset.json` (datasets written since the `path`/`mesh_hash` fields exist), a file
//! with the object's name in a `--objects` folder or one of its subfolders (so `--objects
//! ../shared/data` finds `ycb/`, `kit/`, `dexnet_adversarial/`), or, for a procedural object
//! (`<family>_<seed>`), the generator. When `dataset.json` records the mesh hash, the rebuilt
//! mesh must match it; a missing mesh is an error that names the object and where it looked.
//!
//! With `labels`, each frame also carries the scene's economic label grasps (the best grasp per
//! view of every kept label point, spec/economicgrasp.md §5.2) in the camera frame: the
//! reference row from above.

use super::command::{FrameData, OwnedDepth, OwnedTable, SceneData, Split};
use super::{EvalObject, RigidPose};
use crate::dataset::TensorFile;
use crate::graspnet::Camera;
use crate::mesh::{Family, Mesh};
use anyhow::{bail, ensure, Context, Result};
use econgrasp_runtime::grasp::Grasp;
use econgrasp_runtime::gripper;
use econgrasp_runtime::views::view_rotation;
use nalgebra::Matrix3;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What to read besides the split.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Folders to look for meshes in (`exporter synth --objects`), searched with their
    /// immediate subfolders.
    pub objects: Vec<PathBuf>,
    /// At most this many frames per split.
    pub max_frames: Option<usize>,
    /// Views taken from each scene, evenly spaced over its trajectory (all when `None`).
    pub views_per_scene: Option<usize>,
    /// Attach the economic label grasps to every frame (`FrameData::given`).
    pub labels: bool,
    /// Label widths are multiplied by this (then clamped to 0.1 m), like the model's width
    /// decode (`gripper::WIDTH_DECODE_ENLARGE`): the stored width is the bare contact opening,
    /// truncated to the millimetre, which puts the evaluator's finger boxes on the surface.
    pub label_width_scale: f32,
}

/// The dataset splits `split` selects: the `test_*` split of that name, `train`, or for `all`
/// every `test_*` split present (every split when there is none, e.g. a custom `synth` run).
fn split_names(split: Split, available: &[String]) -> Result<Vec<String>> {
    let want = match split {
        Split::Seen => "test_seen",
        Split::Similar => "test_similar",
        Split::Novel => "test_novel",
        Split::Train => "train",
        Split::All => {
            let tests: Vec<String> = available
                .iter()
                .filter(|n| n.starts_with("test_"))
                .cloned()
                .collect();
            return Ok(if tests.is_empty() {
                available.to_vec()
            } else {
                tests
            });
        }
    };
    if !available.iter().any(|n| n == want) {
        bail!(
            "the dataset has no split `{want}` (it has: {}); build it with `exporter synth \
             --preset synth-v1 --splits {want}`",
            available.join(", ")
        );
    }
    Ok(vec![want.to_string()])
}

/// `dataset.json`'s record of one object.
#[derive(Debug, Clone)]
struct ObjectRecord {
    name: String,
    path: Option<PathBuf>,
    mesh_hash: Option<u64>,
}

/// Finds and loads meshes by the rules of the module doc; caches every object it prepared.
struct MeshResolver {
    dirs: Vec<PathBuf>,
    /// File stem → path over `dirs` and their subfolders (built on first use).
    index: Option<HashMap<String, PathBuf>>,
    cache: HashMap<u32, EvalObject>,
}

impl MeshResolver {
    fn new(objects: &[PathBuf]) -> Self {
        MeshResolver {
            dirs: objects.to_vec(),
            index: None,
            cache: HashMap::new(),
        }
    }

    fn index(&mut self) -> &HashMap<String, PathBuf> {
        self.index.get_or_insert_with(|| {
            let mut map = HashMap::new();
            let mut folders = Vec::new();
            for d in &self.dirs {
                folders.push(d.clone());
                if let Ok(rd) = std::fs::read_dir(d) {
                    let mut subs: Vec<PathBuf> = rd
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.is_dir())
                        .collect();
                    subs.sort();
                    folders.extend(subs);
                }
            }
            for f in folders {
                for p in crate::mesh::ObjectSet::mesh_files(&f, None).unwrap_or_default() {
                    if let Some(stem) = p.file_stem().and_then(|s| s.to_str()) {
                        map.entry(stem.to_string()).or_insert(p);
                    }
                }
            }
            map
        })
    }

    fn searched(&self) -> String {
        if self.dirs.is_empty() {
            "no --objects folder given".into()
        } else {
            self.dirs
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        }
    }

    fn mesh_of(&mut self, id: u32, rec: &ObjectRecord) -> Result<Mesh> {
        // A record with a hash but no path is a procedural object (newer dataset.json); older
        // ones have neither, and a file of that name wins over the generator.
        let gen = procedural(&rec.name).filter(|_| rec.path.is_none());
        let (mesh, from) = if let Some(p) = rec.path.as_ref().filter(|p| p.is_file()) {
            (Mesh::load(p)?, p.display().to_string())
        } else if let Some((fam, seed)) = gen.filter(|_| rec.mesh_hash.is_some()) {
            (fam.generate(seed), format!("procedural {}", rec.name))
        } else if let Some(p) = self.index().get(&rec.name).cloned() {
            (Mesh::load(&p)?, p.display().to_string())
        } else if let Some((fam, seed)) = gen {
            (fam.generate(seed), format!("procedural {}", rec.name))
        } else {
            let recorded = rec.path.as_ref().map_or(String::new(), |p| {
                format!(" (recorded at {}, not there)", p.display())
            });
            bail!(
                "mesh of object `{}` (id {id}) not found{recorded}; searched: {}. Give \
                 `--objects DIR` with the folder(s) `exporter synth` was run with (for synth-v1: \
                 the data root holding ycb/, kit/, dexnet_adversarial/)",
                rec.name,
                self.searched()
            );
        };
        if let Some(want) = rec.mesh_hash {
            let got = crate::dense::mesh_hash(&mesh);
            ensure!(
                got == want,
                "mesh of object `{}` from {from} is not the one the dataset was built with \
                 (hash {got:016x}, dataset.json has {want:016x})",
                rec.name
            );
        }
        Ok(mesh)
    }

    fn object(&mut self, id: u32, rec: &ObjectRecord) -> Result<EvalObject> {
        if let Some(o) = self.cache.get(&id) {
            return Ok(o.clone());
        }
        let mesh = self.mesh_of(id, rec)?;
        let o = EvalObject::from_mesh(&rec.name, mesh);
        self.cache.insert(id, o.clone());
        Ok(o)
    }
}

/// `<family>_<seed>` of a procedural object.
fn procedural(name: &str) -> Option<(Family, u64)> {
    let (fam, seed) = name.rsplit_once('_')?;
    let seed = seed.parse().ok()?;
    Family::parse(fam).map(|f| (f, seed))
}

/// Evenly spaced view indices: `n` of `total` (all when `n ≥ total`).
pub fn spread_views(total: usize, n: Option<usize>) -> Vec<usize> {
    match n {
        Some(n) if n < total => (0..n).map(|k| k * total / n).collect(),
        _ => (0..total).collect(),
    }
}

/// Scenes of `split` with their objects, poses, clouds and depth images.
pub fn load(dir: &Path, split: Split, camera: Camera, opt: &LoadOptions) -> Result<Vec<SceneData>> {
    if camera != Camera::Kinect {
        bail!(
            "{}: synthetic datasets are rendered with the Kinect intrinsics only (use --camera \
             kinect)",
            dir.display()
        );
    }
    let info = crate::data::read_info(dir)?;
    let splits = info["splits"]
        .as_array()
        .context("dataset.json: no `splits` list")?;
    let available: Vec<String> = splits
        .iter()
        .filter_map(|s| s["name"].as_str().map(str::to_string))
        .collect();
    let mut records: HashMap<u32, ObjectRecord> = HashMap::new();
    for o in info["objects"].as_array().into_iter().flatten() {
        let (Some(id), Some(name)) = (o["id"].as_u64(), o["name"].as_str()) else {
            continue;
        };
        records.insert(
            id as u32,
            ObjectRecord {
                name: name.to_string(),
                path: o["path"].as_str().map(PathBuf::from),
                mesh_hash: o["mesh_hash"]
                    .as_str()
                    .and_then(|h| u64::from_str_radix(h, 16).ok()),
            },
        );
    }
    let mut resolver = MeshResolver::new(&opt.objects);
    let mut out = Vec::new();
    for name in split_names(split, &available)? {
        let sp = splits
            .iter()
            .find(|s| s["name"].as_str() == Some(name.as_str()))
            .expect("listed above");
        let mut frames_left = opt.max_frames.unwrap_or(usize::MAX);
        for id in sp["scenes"].as_array().into_iter().flatten() {
            if frames_left == 0 {
                break;
            }
            let id = id.as_u64().context("dataset.json: scene id")? as u32;
            let sd = crate::data::scene_dir(dir, id);
            let mut scene = load_scene(&sd, id, &name, &records, &mut resolver, opt)
                .with_context(|| format!("scene {}", sd.display()))?;
            scene.frames.truncate(frames_left);
            frames_left -= scene.frames.len();
            out.push(scene);
        }
    }
    if out.is_empty() {
        bail!("{}: no scenes in split {split:?}", dir.display());
    }
    Ok(out)
}

fn load_scene(
    sd: &Path,
    id: u32,
    split: &str,
    records: &HashMap<u32, ObjectRecord>,
    resolver: &mut MeshResolver,
    opt: &LoadOptions,
) -> Result<SceneData> {
    let sf = TensorFile::open(&sd.join("scene.safetensors"))?;
    let ids = crate::data::u32s(&sf, "object_ids")?;
    let (cs, _) = sf.f32("camera_poses")?;
    let num_views = cs.first().copied().unwrap_or(0);
    let mut objects = Vec::with_capacity(ids.len());
    for &oid in &ids {
        let rec = records
            .get(&oid)
            .with_context(|| format!("object id {oid} is not in dataset.json's object list"))?;
        objects.push(resolver.object(oid, rec)?);
    }
    let labels = if opt.labels {
        Some(SceneLabels::read(
            &sd.join("economic.safetensors"),
            &ids,
            opt.label_width_scale,
        )?)
    } else {
        None
    };
    let mut frames = Vec::new();
    for v in spread_views(num_views, opt.views_per_scene) {
        let path = sd.join("frames").join(format!("{v:04}.safetensors"));
        let mut fr =
            read_frame(&path, ids.len()).with_context(|| format!("frame {}", path.display()))?;
        fr.name = format!("{v:04}");
        fr.split = split.to_string();
        if let Some(l) = &labels {
            fr.given = Some(l.grasps(&fr.poses));
        }
        frames.push(fr);
    }
    Ok(SceneData {
        name: format!("scene_{id:04}"),
        objects,
        frames,
    })
}

/// One frame file: cloud (workspace-masked), depth, poses, table.
pub fn read_frame(path: &Path, num_objects: usize) -> Result<FrameData> {
    let ff = crate::data::FrameFile::open(path, num_objects)?;
    let (_, cam) = ff.file.f32("camera_pose")?;
    let camera_to_table = RigidPose::from_row_major(&cam)?;
    let poses = ff
        .object_poses
        .iter()
        .map(|m| RigidPose::from_row_major(m))
        .collect::<Result<Vec<_>>>()?;
    let cloud = ff.cloud();
    let k = ff.intrinsics;
    Ok(FrameData {
        name: String::new(),
        split: String::new(),
        poses,
        table: OwnedTable::CameraToTable(camera_to_table),
        cloud,
        depth: Some(OwnedDepth {
            width: ff.width as u32,
            height: ff.height as u32,
            depth_mm: ff.depth,
            k: [k.fx, k.fy, k.cx, k.cy],
        }),
        given: None,
    })
}

/// A scene's economic label grasps in the object frames, ready to be posed per frame.
struct SceneLabels {
    /// (scene object, grasp in its object frame).
    grasps: Vec<(usize, Grasp)>,
}

impl SceneLabels {
    /// Every slot with a valid grasp (score > 0, which also means width ≤ 0.1 m): translation =
    /// the label point, rotation = `view_rotation(view, angle)` in the object frame (the views of
    /// the economic labels are object-frame templates), depth and width from their classes and
    /// millimetres (times `width_scale`, clamped to 0.1 m), score = `scores / 10` (`1.1 − μ`, GraspNet's `loadGrasp`), object id = the
    /// dataset's object id.
    fn read(path: &Path, ids: &[u32], width_scale: f32) -> Result<SceneLabels> {
        let (l, file_ids) = crate::economic::read_safetensors(path)?;
        ensure!(
            file_ids.is_empty() || file_ids == ids,
            "{}: object ids {file_ids:?}, the scene has {ids:?}",
            path.display()
        );
        let nv = econgrasp_runtime::views::NUM_VIEWS;
        let rotations: Vec<[[f32; 9]; gripper::NUM_ANGLES]> = (0..nv)
            .map(|v| std::array::from_fn(|a| view_rotation(v, gripper::angle_of_class(a))))
            .collect();
        let mut grasps = Vec::new();
        for (p, point) in l.points.iter().enumerate() {
            let obj = l.pointid[p] as usize;
            ensure!(obj < ids.len(), "label point {p} names scene object {obj}");
            for s in 0..nv {
                let i = p * nv + s;
                if l.scores[i] == 0 {
                    continue;
                }
                let view = l.topview[i] as usize;
                ensure!(view < nv, "label point {p}: view {view}");
                grasps.push((
                    obj,
                    Grasp {
                        score: l.scores[i] as f32 / 10.0,
                        width: (l.widths[i] as f32 / 1000.0 * width_scale).min(gripper::MAX_WIDTH),
                        height: gripper::GRASP_HEIGHT,
                        depth: gripper::depth_of_class(l.depth[i] as usize),
                        rotation: rotations[view][l.rotations[i] as usize % gripper::NUM_ANGLES],
                        translation: *point,
                        object_id: ids[obj] as f32,
                    },
                ));
            }
        }
        Ok(SceneLabels { grasps })
    }

    /// The label grasps in the camera frame of a view whose object → camera poses are `poses`.
    fn grasps(&self, poses: &[RigidPose]) -> Vec<Grasp> {
        self.grasps
            .iter()
            .map(|(obj, g)| {
                let pose = &poses[*obj];
                let r = Matrix3::from_row_slice(&g.rotation.map(|v| v as f64));
                let rc = pose.rotation * r;
                let t = pose.apply(&g.translation.map(|v| v as f64).into());
                let mut out = *g;
                for row in 0..3 {
                    for col in 0..3 {
                        out.rotation[row * 3 + col] = rc[(row, col)] as f32;
                    }
                }
                out.translation = [t.x as f32, t.y as f32, t.z as f32];
                out
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_names_parse() {
        assert_eq!(procedural("box_1000"), Some((Family::Box, 1000)));
        assert_eq!(procedural("mug_7"), Some((Family::Mug, 7)));
        assert_eq!(
            procedural("polytope_100003"),
            Some((Family::Polytope, 100003))
        );
        assert_eq!(procedural("a_lego_duplo"), None);
        assert_eq!(procedural("box_x"), None);
    }

    #[test]
    fn views_are_spread() {
        assert_eq!(spread_views(16, Some(4)), vec![0, 4, 8, 12]);
        assert_eq!(spread_views(3, Some(8)), vec![0, 1, 2]);
        assert_eq!(spread_views(2, None), vec![0, 1]);
    }

    #[test]
    fn split_selection() {
        let a = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let all = a(&["train", "test_seen", "test_novel"]);
        assert_eq!(
            split_names(Split::All, &all).unwrap(),
            a(&["test_seen", "test_novel"])
        );
        assert_eq!(
            split_names(Split::All, &a(&["train"])).unwrap(),
            a(&["train"])
        );
        assert_eq!(split_names(Split::Seen, &all).unwrap(), a(&["test_seen"]));
        let e = split_names(Split::Similar, &all).unwrap_err().to_string();
        assert!(e.contains("test_similar"), "{e}");
    }
}
