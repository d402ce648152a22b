//! Training-time label assignment: the paper's `utils/label_generation.py::process_grasp_labels`
//! (spec/economicgrasp.md §3) in plain Rust.
//!
//! Per object of a scene, the 300 view templates are rotated by the object pose and each scene
//! template `j` is matched to its nearest rotated object view `view_inds[j]` (first index on
//! ties). The stored best grasps sit in slots whose object view is `topview[p, s]`; slot `s`
//! answers scene view `j` when `view_inds[j] == topview[p, s]` and, when several `j` match the same
//! object view, only the largest `j` keeps it (PyTorch's CPU scatter order; the CUDA order is
//! undefined). Each seed then takes the nearest label point over all objects (first index on ties)
//! and the labels of the view it picked.
//!
//! Instead of the reference's `[all points, 300, 3, 3]` rotation tensor, each object keeps its 300
//! label-frame rotations `pose_R · R(−v_i, 0)` and the seeds index them by (object, view).

use std::ops::Range;

use anyhow::{bail, ensure, Result};
use econgrasp_runtime::gripper::{NUM_ANGLES, NUM_DEPTHS};
use econgrasp_runtime::views::{templates, view_rotation, NUM_VIEWS};

use crate::labels::EconomicLabels;

/// Match radius between a seed and its nearest label point (metres).
pub const VALID_POINT_DIST: f32 = 0.005;
/// Angle label of a seed without a matched view (the 13th, filler class).
pub const DEFAULT_ANGLE: u32 = NUM_ANGLES as u32;
/// Depth label of a seed without a matched view (the 5th, filler class).
pub const DEFAULT_DEPTH: u32 = NUM_DEPTHS as u32;
/// Width label (metres) of a seed without a matched view.
pub const DEFAULT_WIDTH: f32 = 0.1;

/// One object's economic labels in one frame.
#[derive(Debug, Clone, Copy)]
pub struct ObjectLabels<'a> {
    /// Label points in the object frame [Np].
    pub points: &'a [[f32; 3]],
    /// Object → camera, 3×4 row-major (may be the x-flipped pose, det −1, used as is).
    pub pose: [[f32; 4]; 3],
    /// Per point × 300 slots (slot order, as stored): angle class, depth class, score trunc(10·s),
    /// width mm.
    pub rotations: &'a [u8],
    pub depth: &'a [u8],
    pub scores: &'a [u8],
    pub widths: &'a [u8],
    /// Object view id of each slot [Np × 300].
    pub topview: &'a [u16],
    /// Normalised view graspness [Np × 300] in object-view order.
    pub vgraspness: &'a [f32],
}

impl<'a> ObjectLabels<'a> {
    /// Cuts object `obj` (`pointid == obj`) out of a scene's labels. The paper's files (and ours)
    /// store each object's points as one contiguous run; an object whose points are not contiguous
    /// is an error, an object without points gives empty labels.
    pub fn from_scene(labels: &'a EconomicLabels, obj: usize, pose: [[f32; 4]; 3]) -> Result<Self> {
        let r = object_range(labels, obj)?;
        Ok(Self::from_range(labels, r, pose))
    }

    /// All objects of a scene, object `i` with `poses[i]` (the frame's `meta['poses'][:, :, i]`,
    /// flip applied). Label points of objects `>= poses.len()` are an error.
    pub fn all_from_scene(
        labels: &'a EconomicLabels,
        poses: &[[[f32; 4]; 3]],
    ) -> Result<Vec<Self>> {
        if let Some(&m) = labels.pointid.iter().max() {
            ensure!(
                (m as usize) < poses.len(),
                "labels hold object {m} but only {} poses were given",
                poses.len()
            );
        }
        (0..poses.len())
            .map(|i| Self::from_scene(labels, i, poses[i]))
            .collect()
    }

    fn from_range(labels: &'a EconomicLabels, r: Range<usize>, pose: [[f32; 4]; 3]) -> Self {
        let v = r.start * NUM_VIEWS..r.end * NUM_VIEWS;
        ObjectLabels {
            points: &labels.points[r],
            pose,
            rotations: &labels.rotations[v.clone()],
            depth: &labels.depth[v.clone()],
            scores: &labels.scores[v.clone()],
            widths: &labels.widths[v.clone()],
            topview: &labels.topview[v.clone()],
            vgraspness: &labels.vgraspness[v],
        }
    }

    /// Number of label points.
    pub fn num_points(&self) -> usize {
        self.points.len()
    }
}

/// The contiguous point range of object `obj` in a scene's labels (empty when it has none).
pub fn object_range(labels: &EconomicLabels, obj: usize) -> Result<Range<usize>> {
    let id = |p: usize| labels.pointid[p] as usize;
    let n = labels.pointid.len();
    ensure!(
        labels.points.len() == n,
        "{} points but {n} point ids",
        labels.points.len()
    );
    let Some(start) = (0..n).find(|&p| id(p) == obj) else {
        return Ok(0..0);
    };
    let end = (start..n).find(|&p| id(p) != obj).unwrap_or(n);
    if (end..n).any(|p| id(p) == obj) {
        bail!("the points of object {obj} are not contiguous in the scene's labels");
    }
    Ok(start..end)
}

/// Per-seed labels of one scene.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Assignment {
    /// Nearest label point (camera frame).
    pub grasp_point: Vec<[f32; 3]>,
    /// Rotation the cylinder is grouped in at train time (row-major), `pose_R · R(−v_{view_inds[j]}, 0)`.
    pub view_rot: Vec<[f32; 9]>,
    /// Angle class 0..11, 12 without a matched view.
    pub angle: Vec<u32>,
    /// Depth class 0..3, 4 without a matched view.
    pub depth: Vec<u32>,
    /// Score in 0..1 (stored / 10), 0 without a matched view.
    pub score: Vec<f32>,
    /// Width in metres (stored / 1000), 0.1 without a matched view.
    pub width: Vec<f32>,
    /// `[M × 300]` view graspness of the nearest label point in scene-template order.
    pub view_graspness: Vec<f32>,
    /// Valid point (< 5 mm) and valid view: the mask of the angle, depth, score and width losses.
    pub valid: Vec<bool>,
}

/// The per-object view matching.
struct ObjectViews {
    /// `view_inds[j]`: the object view nearest to scene template j.
    view_inds: [u16; NUM_VIEWS],
    /// `owner[i]`: the largest j with `view_inds[j] == i`, or `u16::MAX` when no j maps to i.
    owner: [u16; NUM_VIEWS],
    /// `pose_R · R(−v_i, 0)` for each object view i (row-major).
    rot: [[f32; 9]; NUM_VIEWS],
}

fn mat3_mul(a: &[[f32; 4]; 3], b: &[f32; 9]) -> [f32; 9] {
    let mut r = [0f32; 9];
    for i in 0..3 {
        for j in 0..3 {
            r[i * 3 + j] = a[i][0] * b[j] + a[i][1] * b[3 + j] + a[i][2] * b[6 + j];
        }
    }
    r
}

fn rotate(pose: &[[f32; 4]; 3], v: &[f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| pose[i][0] * v[0] + pose[i][1] * v[1] + pose[i][2] * v[2])
}

fn transform(pose: &[[f32; 4]; 3], v: &[f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| pose[i][0] * v[0] + pose[i][1] * v[1] + pose[i][2] * v[2] + pose[i][3])
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

impl ObjectViews {
    fn new(pose: &[[f32; 4]; 3], tmpl: &[[f32; 3]; NUM_VIEWS], base_rot: &[[f32; 9]]) -> Self {
        let rotated: Vec<[f32; 3]> = tmpl.iter().map(|v| rotate(pose, v)).collect();
        let mut view_inds = [0u16; NUM_VIEWS];
        let mut owner = [u16::MAX; NUM_VIEWS];
        for (j, vj) in tmpl.iter().enumerate() {
            let mut best = (f32::INFINITY, 0usize);
            for (i, vi) in rotated.iter().enumerate() {
                let d = dist2(vi, vj);
                if d < best.0 {
                    best = (d, i);
                }
            }
            view_inds[j] = best.1 as u16;
            // j ascending: the last write, i.e. the largest j, keeps the object view.
            owner[best.1] = j as u16;
        }
        let rot = std::array::from_fn(|i| mat3_mul(pose, &base_rot[i]));
        ObjectViews {
            view_inds,
            owner,
            rot,
        }
    }
}

/// Assigns the labels of one scene to its seeds.
///
/// `seed_xyz` [M] camera frame, `picked_views` [M] template index each seed picked (multinomial at
/// train time). Panics when `objects` holds no label point at all, when a picked view is out of
/// range, or when an object's arrays disagree in length.
pub fn assign(
    seed_xyz: &[[f32; 3]],
    picked_views: &[usize],
    objects: &[ObjectLabels],
) -> Assignment {
    assert_eq!(
        seed_xyz.len(),
        picked_views.len(),
        "one picked view per seed"
    );
    let tmpl = templates();
    let base_rot: Vec<[f32; 9]> = (0..NUM_VIEWS).map(|i| view_rotation(i, 0.0)).collect();
    let views: Vec<ObjectViews> = objects
        .iter()
        .map(|o| {
            let n = o.points.len() * NUM_VIEWS;
            for (name, len) in [
                ("rotations", o.rotations.len()),
                ("depth", o.depth.len()),
                ("scores", o.scores.len()),
                ("widths", o.widths.len()),
                ("topview", o.topview.len()),
                ("vgraspness", o.vgraspness.len()),
            ] {
                assert_eq!(len, n, "object labels: {name} has {len} entries, want {n}");
            }
            ObjectViews::new(&o.pose, &tmpl, &base_rot)
        })
        .collect();
    // Label points in the camera frame, merged in object order.
    let mut pts: Vec<([f32; 3], u32, u32)> = Vec::new();
    for (k, o) in objects.iter().enumerate() {
        for (p, x) in o.points.iter().enumerate() {
            pts.push((transform(&o.pose, x), k as u32, p as u32));
        }
    }
    assert!(!pts.is_empty(), "assign: the scene has no label point");

    let m = seed_xyz.len();
    let mut out = Assignment {
        grasp_point: Vec::with_capacity(m),
        view_rot: Vec::with_capacity(m),
        angle: Vec::with_capacity(m),
        depth: Vec::with_capacity(m),
        score: Vec::with_capacity(m),
        width: Vec::with_capacity(m),
        view_graspness: Vec::with_capacity(m * NUM_VIEWS),
        valid: Vec::with_capacity(m),
    };
    for (seed, &j) in seed_xyz.iter().zip(picked_views) {
        assert!(j < NUM_VIEWS, "picked view {j} out of range");
        let mut best = (f32::INFINITY, 0usize);
        for (q, (x, _, _)) in pts.iter().enumerate() {
            let d = dist2(x, seed);
            if d < best.0 {
                best = (d, q);
            }
        }
        let (x, k, p) = pts[best.1];
        let (o, ov, p) = (&objects[k as usize], &views[k as usize], p as usize);
        out.grasp_point.push(x);
        let vg = &o.vgraspness[p * NUM_VIEWS..(p + 1) * NUM_VIEWS];
        out.view_graspness
            .extend(ov.view_inds.iter().map(|&i| vg[i as usize]));
        let i = ov.view_inds[j] as usize;
        out.view_rot.push(ov.rot[i]);
        let slot = if ov.owner[i] as usize == j {
            o.topview[p * NUM_VIEWS..(p + 1) * NUM_VIEWS]
                .iter()
                .position(|&t| t as usize == i)
        } else {
            None
        };
        let point_ok = best.0.sqrt() < VALID_POINT_DIST;
        match slot {
            Some(s) => {
                let s = p * NUM_VIEWS + s;
                out.angle.push(o.rotations[s] as u32);
                out.depth.push(o.depth[s] as u32);
                out.score.push(o.scores[s] as f32 / 10.0);
                out.width.push(o.widths[s] as f32 / 1000.0);
                out.valid.push(point_ok);
            }
            None => {
                out.angle.push(DEFAULT_ANGLE);
                out.depth.push(DEFAULT_DEPTH);
                out.score.push(0.0);
                out.width.push(DEFAULT_WIDTH);
                out.valid.push(false);
            }
        }
    }
    out
}

/// Reader of `fixtures/eg_train_golden.safetensors` for the tests of this module and of the losses.
#[cfg(test)]
pub(crate) mod golden {
    use safetensors::{Dtype, SafeTensors};
    use std::path::PathBuf;

    /// The shared folder (`ECONGRASP_SHARED`, default `../shared` next to the workspace).
    pub fn shared() -> PathBuf {
        PathBuf::from(
            std::env::var("ECONGRASP_SHARED").unwrap_or_else(|_| {
                concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").to_string()
            }),
        )
    }

    pub struct Golden {
        bytes: Vec<u8>,
    }

    impl Golden {
        /// The fixture, or `None` (with a message) when it is absent.
        pub fn open() -> Option<Golden> {
            let p = shared().join("fixtures/eg_train_golden.safetensors");
            match std::fs::read(&p) {
                Ok(bytes) => Some(Golden { bytes }),
                Err(_) => {
                    println!("skipped: {} not found", p.display());
                    None
                }
            }
        }

        fn st(&self) -> SafeTensors<'_> {
            SafeTensors::deserialize(&self.bytes).unwrap()
        }

        pub fn has(&self, name: &str) -> bool {
            self.st().tensor(name).is_ok()
        }

        fn raw(&self, name: &str, dtype: Dtype) -> (Vec<usize>, Vec<u8>) {
            let st = self.st();
            let t = st
                .tensor(name)
                .unwrap_or_else(|_| panic!("no tensor {name}"));
            assert_eq!(t.dtype(), dtype, "{name}");
            (t.shape().to_vec(), t.data().to_vec())
        }

        pub fn f32(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
            let (s, b) = self.raw(name, Dtype::F32);
            let v = b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            (s, v)
        }

        pub fn i32(&self, name: &str) -> (Vec<usize>, Vec<i32>) {
            let (s, b) = self.raw(name, Dtype::I32);
            let v = b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            (s, v)
        }

        pub fn u8(&self, name: &str) -> (Vec<usize>, Vec<u8>) {
            self.raw(name, Dtype::U8)
        }

        /// The `golden` metadata (JSON).
        pub fn meta(&self) -> serde_json::Value {
            let (_, m) = SafeTensors::read_metadata(&self.bytes).unwrap();
            let md = m.metadata().clone().unwrap();
            serde_json::from_str(&md["golden"]).unwrap()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::golden::{shared, Golden};
    use super::*;

    /// Identity pose: every template matches itself, a seed on a label point gets that point's
    /// stored labels; a seed far away is invalid but still labelled; pointid cuts objects.
    #[test]
    fn identity_pose_small_scene() {
        let np = 3;
        let mut l = EconomicLabels {
            points: vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]],
            pointid: vec![0, 0, 1],
            ..Default::default()
        };
        for p in 0..np {
            for s in 0..NUM_VIEWS {
                // Slot s holds object view (s * 7 + p) % 300 (a permutation).
                let v = (s * 7 + p) % NUM_VIEWS;
                l.topview.push(v as u16);
                l.rotations.push((v % 12) as u8);
                l.depth.push((v % 4) as u8);
                l.scores.push((v % 11) as u8);
                l.widths.push((v % 100) as u8);
            }
            for v in 0..NUM_VIEWS {
                l.vgraspness.push((p * 1000 + v) as f32);
            }
        }
        let eye = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        let mut shifted = eye;
        shifted[2][3] = 1.0;
        let objs = ObjectLabels::all_from_scene(&l, &[eye, shifted]).unwrap();
        assert_eq!(objs[0].num_points(), 2);
        assert_eq!(objs[1].num_points(), 1);
        assert!(ObjectLabels::all_from_scene(&l, &[eye]).is_err());
        let seeds = [[0.1, 0.0, 0.001], [0.0, 0.1, 0.999], [0.0, 0.0, 0.5]];
        let views = [10usize, 299, 42];
        let a = assign(&seeds, &views, &objs);
        assert_eq!(
            a.grasp_point,
            vec![[0.1, 0.0, 0.0], [0.0, 0.1, 1.0], [0.0, 0.0, 0.0]]
        );
        assert_eq!(a.valid, vec![true, true, false]);
        for (k, &v) in views.iter().enumerate() {
            assert_eq!(a.angle[k], (v % 12) as u32);
            assert_eq!(a.depth[k], (v % 4) as u32);
            assert!((a.score[k] - (v % 11) as f32 / 10.0).abs() < 1e-7);
            assert!((a.width[k] - (v % 100) as f32 / 1000.0).abs() < 1e-7);
            assert_eq!(a.view_rot[k], view_rotation(v, 0.0));
        }
        let p = [1usize, 2, 0];
        for (k, &pk) in p.iter().enumerate() {
            for j in 0..NUM_VIEWS {
                assert_eq!(a.view_graspness[k * NUM_VIEWS + j], (pk * 1000 + j) as f32);
            }
        }
    }

    /// Rotating an object by 180° about z maps its views onto other templates only roughly; a view
    /// claimed by several templates is kept by the largest one.
    #[test]
    fn reverse_map_keeps_largest_template() {
        let pose = [
            [0.3f32, -0.95, 0.0, 0.0],
            [0.95, 0.3, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        let t = templates();
        let base: Vec<[f32; 9]> = (0..NUM_VIEWS).map(|i| view_rotation(i, 0.0)).collect();
        let ov = ObjectViews::new(&pose, &t, &base);
        let mut seen = 0;
        for i in 0..NUM_VIEWS {
            let js: Vec<usize> = (0..NUM_VIEWS)
                .filter(|&j| ov.view_inds[j] as usize == i)
                .collect();
            match js.last() {
                Some(&j) => assert_eq!(ov.owner[i] as usize, j),
                None => assert_eq!(ov.owner[i], u16::MAX),
            }
            seen += (js.len() > 1) as usize;
        }
        assert!(seen > 0, "the test pose makes no ambiguous view");
    }

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    /// The paper's own `process_grasp_labels` on graspnet_mini (fixtures/eg_train_golden).
    #[test]
    fn golden_process_grasp_labels() {
        let Some(g) = Golden::open() else { return };
        let (s, seeds) = g.f32("seed_xyz");
        assert_eq!(s, [2, 128, 3]);
        let m = s[1];
        let (_, picked) = g.i32("pred_top_view_inds");
        let (_, rot) = g.f32("batch_grasp_views_rot");
        let (_, point) = g.f32("batch_grasp_point");
        let (_, angle) = g.i32("batch_grasp_rotations");
        let (_, depth) = g.i32("batch_grasp_depth");
        let (_, score) = g.f32("batch_grasp_score");
        let (_, width) = g.f32("batch_grasp_width");
        let (_, vg) = g.f32("batch_grasp_view_graspness");
        let (_, valid) = g.u8("batch_valid_mask");
        let (_, ambiguous) = g.u8("ambiguous_view");
        let mut n_valid = 0;
        for b in 0..2 {
            let path = shared().join(format!(
                "fixtures/graspnet_mini/economic_grasp_label_300views/scene_{b:04}_labels.npz"
            ));
            let labels = crate::economic::read_npz(&path).unwrap();
            let mut poses = Vec::new();
            while g.has(&format!("pose.b{b}.obj{}", poses.len())) {
                let (_, p) = g.f32(&format!("pose.b{b}.obj{}", poses.len()));
                poses.push(std::array::from_fn(|r| {
                    std::array::from_fn(|c| p[r * 4 + c])
                }));
            }
            let objs = ObjectLabels::all_from_scene(&labels, &poses).unwrap();
            let sx: Vec<[f32; 3]> = (0..m)
                .map(|k| std::array::from_fn(|c| seeds[(b * m + k) * 3 + c]))
                .collect();
            let pv: Vec<usize> = (0..m).map(|k| picked[b * m + k] as usize).collect();
            let a = assign(&sx, &pv, &objs);
            for k in 0..m {
                let i = b * m + k;
                let what = format!("b{b} seed {k} (ambiguous {})", ambiguous[i]);
                for c in 0..3 {
                    assert!(
                        close(a.grasp_point[k][c], point[i * 3 + c], 1e-5),
                        "{what} point"
                    );
                }
                for c in 0..9 {
                    assert!(close(a.view_rot[k][c], rot[i * 9 + c], 1e-5), "{what} rot");
                }
                assert_eq!(a.angle[k] as i32, angle[i], "{what} angle");
                assert_eq!(a.depth[k] as i32, depth[i], "{what} depth");
                assert!(close(a.score[k], score[i], 1e-5), "{what} score");
                assert!(close(a.width[k], width[i], 1e-5), "{what} width");
                assert_eq!(a.valid[k], valid[i] != 0, "{what} valid");
                for j in 0..NUM_VIEWS {
                    let (x, y) = (a.view_graspness[k * NUM_VIEWS + j], vg[i * NUM_VIEWS + j]);
                    assert!(close(x, y, 1e-5), "{what} view graspness {j}: {x} vs {y}");
                }
                n_valid += a.valid[k] as usize;
            }
        }
        let n_amb = ambiguous.iter().filter(|&&x| x != 0).count();
        println!("golden assignment matches: {n_valid} valid seeds, {n_amb} ambiguous");
    }
}
