//! Synthetic GraspNet-style tabletop scenes: objects resting in stable poses on a table (table
//! frame: z up, table top at z = 0), a camera arc around the table centre, and rendered depth and
//! segmentation images with a sensor noise model.
//!
//! Conventions (spec/graspnet.md §4.4): camera frames are OpenCV (x right, y down, z forward);
//! `camera_poses[k]` in a [`Scene`] are camera → table. GraspNet's files want
//! `cam0_wrt_table` ([`Scene::cam0_wrt_table`]), `camera_poses` relative to view 0
//! ([`Scene::camera_poses_wrt_cam0`]) and object → camera poses per view
//! ([`Scene::object_poses_in_camera`]).
//!
//! Typical use:
//! ```no_run
//! # use econgrasp_exporter::{mesh::{Family, ObjectSet}, scene::*};
//! # fn f() -> anyhow::Result<()> {
//! let set = ObjectSet::procedural(Family::SYNTH_V1, 9, 0)?;
//! let cfg = SceneConfig { intrinsics: Intrinsics::KINECT.downscaled(2), ..Default::default() };
//! let scene = Scene::generate(&set, &(0..set.len()).collect::<Vec<_>>(), &cfg, 42)?;
//! let frame = scene.frame(&set, 0, &NoiseModel::kinect());
//! # Ok(()) }
//! ```

pub mod camera;
pub mod layout;
pub mod noise;
pub mod placement;
pub mod render;
pub mod rng;

pub use camera::{look_at, pose_from_rows, pose_to_rows, rotation_rows, Intrinsics, Trajectory};
pub use noise::{workspace_mask, NoiseModel};
pub use placement::{place_objects, PlacedObject, Workspace};
pub use render::{render_depth, DepthImage, Table};
pub use rng::Rng;

use crate::mesh::ObjectSet;
use anyhow::{ensure, Result};
use parry3d::math::Pose;

/// Everything that decides a scene besides the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// Inclusive range of how many objects to place (GraspNet: up to 10).
    pub num_objects: (usize, usize),
    pub workspace: Workspace,
    pub table: Table,
    pub trajectory: Trajectory,
    /// Camera and image size of every view.
    pub intrinsics: Intrinsics,
    /// Placement tries per object before it is left out.
    pub max_attempts: usize,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            num_objects: (1, 10),
            workspace: Workspace::default(),
            table: Table::default(),
            trajectory: Trajectory::default(),
            intrinsics: Intrinsics::KINECT,
            max_attempts: 50,
        }
    }
}

/// A tabletop scene: which objects lie where, and where the camera is in each view.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub seed: u64,
    /// Placed objects; scene object i has segmentation label i + 1.
    pub objects: Vec<PlacedObject>,
    /// Camera → table pose of each view.
    pub camera_poses: Vec<Pose>,
    pub intrinsics: Intrinsics,
    pub table: Table,
}

/// One view, as a sensor would give it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub view: usize,
    pub intrinsics: Intrinsics,
    /// Depth in millimetres, row-major `[height × width]`; 0 = no return.
    pub depth_mm: Vec<u16>,
    /// 0 = table or background, i + 1 = scene object i.
    pub seg: Vec<u8>,
    /// GraspNet's workspace crop (foreground box in the table frame ± 2 cm).
    pub workspace: Vec<bool>,
}

impl Frame {
    /// Camera-frame points of valid pixels (inside the workspace when `crop`), with their pixel
    /// index.
    pub fn cloud(&self, crop: bool) -> (Vec<[f32; 3]>, Vec<u32>) {
        let w = self.intrinsics.width as usize;
        let mut pts = Vec::new();
        let mut idx = Vec::new();
        for (i, &d) in self.depth_mm.iter().enumerate() {
            if d == 0 || (crop && !self.workspace[i]) {
                continue;
            }
            let (u, v) = ((i % w) as f32, (i / w) as f32);
            pts.push(self.intrinsics.back_project(u, v, d as f32 * 1e-3));
            idx.push(i as u32);
        }
        (pts, idx)
    }
}

impl Scene {
    /// A scene with between `cfg.num_objects.0` and `.1` objects drawn without repetition from
    /// `candidates` (indices into `set`), placed without interpenetration, and the camera arc.
    pub fn generate(
        set: &ObjectSet,
        candidates: &[usize],
        cfg: &SceneConfig,
        seed: u64,
    ) -> Result<Scene> {
        ensure!(!candidates.is_empty(), "no candidate objects");
        let mut rng = Rng::derive(seed, 1, 0);
        let (lo, hi) = cfg.num_objects;
        let hi = hi.min(candidates.len()).max(1);
        let lo = lo.clamp(1, hi);
        let n = lo + rng.below(hi - lo + 1);
        let chosen: Vec<usize> = rng
            .choose_distinct(candidates.len(), n)
            .into_iter()
            .map(|i| candidates[i])
            .collect();
        Self::with_objects(set, &chosen, cfg, seed)
    }

    /// A scene with exactly these objects (indices into `set`, in this order; an object that
    /// finds no free place in `cfg.max_attempts` tries is left out).
    pub fn with_objects(
        set: &ObjectSet,
        chosen: &[usize],
        cfg: &SceneConfig,
        seed: u64,
    ) -> Result<Scene> {
        for &i in chosen {
            ensure!(
                i < set.len(),
                "object index {i} out of range ({} objects)",
                set.len()
            );
        }
        let mut rng = Rng::derive(seed, 2, 0);
        let objects = place_objects(set, chosen, &cfg.workspace, cfg.max_attempts, &mut rng);
        ensure!(!objects.is_empty(), "no object could be placed");
        let mut rng = Rng::derive(seed, 3, 0);
        let mut traj = cfg.trajectory;
        traj.target = [cfg.workspace.center[0], cfg.workspace.center[1], 0.0];
        let camera_poses = traj.camera_poses(&mut rng);
        Ok(Scene {
            seed,
            objects,
            camera_poses,
            intrinsics: cfg.intrinsics,
            table: cfg.table,
        })
    }

    pub fn num_views(&self) -> usize {
        self.camera_poses.len()
    }

    /// GraspNet's `cam0_wrt_table.npy`: view 0's camera in the table frame.
    pub fn cam0_wrt_table(&self) -> Pose {
        self.camera_poses[0]
    }

    /// GraspNet's `camera_poses.npy`: camera k relative to camera 0.
    pub fn camera_poses_wrt_cam0(&self) -> Vec<Pose> {
        let inv0 = self.camera_poses[0].inverse();
        self.camera_poses.iter().map(|p| inv0 * *p).collect()
    }

    /// Object → camera poses of every scene object in `view` (GraspNet's meta `poses`).
    pub fn object_poses_in_camera(&self, view: usize) -> Vec<Pose> {
        let inv = self.camera_poses[view].inverse();
        self.objects.iter().map(|o| inv * o.pose).collect()
    }

    /// Noise-free depth (metres) and segmentation of `view`.
    pub fn render(&self, set: &ObjectSet, view: usize) -> DepthImage {
        render_depth(
            set,
            &self.objects,
            &self.table,
            &self.camera_poses[view],
            &self.intrinsics,
        )
    }

    /// The sensor's view: rendered, with noise (seeded by the scene seed and view), millimetre
    /// depth and the workspace crop.
    pub fn frame(&self, set: &ObjectSet, view: usize, noise: &NoiseModel) -> Frame {
        let img = self.render(set, view);
        let depth_mm = noise.apply(&img, rng::mix64(self.seed ^ rng::mix64(view as u64 + 1)));
        let workspace = workspace_mask(
            &depth_mm,
            &img.seg,
            &self.intrinsics,
            &self.camera_poses[view],
            0.02,
        );
        Frame {
            view,
            intrinsics: self.intrinsics,
            depth_mm,
            seg: img.seg,
            workspace,
        }
    }
}
