//! The model-free collision detector of graspnet-baseline / GSNet / EconomicGrasp
//! (`utils/collision_detector.py::ModelFreeCollisionDetector`, spec graspnet.md §6 and
//! economicgrasp.md §6): the scene cloud is voxel down-sampled, and a grasp collides when the
//! points inside its gripper volume, divided by that volume in voxels, exceed a threshold.
//!
//! In the grasp frame `q = Rᵀ(p − t)` (x approach, y closing, z height), with `D` = depth,
//! `w` = width, `h` = height, `a = max(approach_dist, finger width)`, `L` = finger length,
//! `F` = finger width:
//!
//! | region | x | y | z |
//! |---|---|---|---|
//! | left finger | D−L < x < D | −(w/2+F) < y < −w/2 | −h/2 < z < h/2 |
//! | right finger | D−L < x < D | w/2 < y < w/2+F | same |
//! | bottom (palm) | D−L−F < x ≤ D−L | −(w/2+F) < y < w/2+F | same |
//! | shifting (approach) | D−L−F−a < x ≤ D−L−F | same as bottom | same |
//!
//! `volume = (2·h·L·F + h·(w+2F)·F + h·(w+2F)·a) / v³`, collision ⇔ `count / (volume + 1e-6) >
//! thresh`. EconomicGrasp's `test.py` uses `voxel = 0.005` (its `cfgs.voxel_size`),
//! `approach_dist = 0.05`, `thresh = 0.01` when the filter is on (it is off by default there).
//!
//! Everything is preallocated for a maximum cloud size; a larger cloud is subsampled with a fixed
//! stride (deterministic), never reallocated.

use crate::grasp::Grasp;
use crate::gripper::model_free::{APPROACH_DIST, BOTTOM_THICKNESS, FINGER_LENGTH, FINGER_WIDTH};

/// Detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollisionParams {
    /// Voxel edge for the down-sampling and the volume normalisation (m).
    pub voxel_size: f32,
    /// Length of the approach slab behind the palm (m); at least the finger width is used.
    pub approach_dist: f32,
    /// Collision when `points / volume_in_voxels > thresh`.
    pub thresh: f32,
    /// Optional empty-grasp test: also reject a grasp whose closing volume holds fewer than
    /// `empty_thresh · volume_in_voxels` points (graspnet-baseline `return_empty_grasp`, 0.01).
    pub empty_thresh: Option<f32>,
}

impl Default for CollisionParams {
    /// EconomicGrasp's `test.py` settings.
    fn default() -> Self {
        CollisionParams {
            voxel_size: 0.005,
            approach_dist: APPROACH_DIST,
            thresh: 0.01,
            empty_thresh: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CollisionError {
    #[error("collision detector: {0}")]
    Invalid(String),
}

/// The detector: owns the down-sampled cloud (sorted by x for range queries) and its scratch.
#[derive(Debug, Clone)]
pub struct CollisionDetector {
    params: CollisionParams,
    capacity: usize,
    /// (voxel key, point index) scratch for the down-sampling.
    keys: Vec<(u64, u32)>,
    /// Voxel centroids, sorted by x.
    points: Vec<[f32; 3]>,
}

const KEY_BITS: u32 = 21;
const KEY_MAX: i64 = (1 << KEY_BITS) - 1;

impl CollisionDetector {
    /// Allocates for clouds of up to `max_points` points.
    pub fn new(params: CollisionParams, max_points: usize) -> Result<Self, CollisionError> {
        if !(params.voxel_size.is_finite() && params.voxel_size > 0.0) {
            return Err(CollisionError::Invalid(format!(
                "voxel size {} must be finite and > 0",
                params.voxel_size
            )));
        }
        if !params.approach_dist.is_finite() || !params.thresh.is_finite() {
            return Err(CollisionError::Invalid(
                "approach distance and threshold must be finite".into(),
            ));
        }
        if max_points == 0 || max_points > u32::MAX as usize {
            return Err(CollisionError::Invalid(format!(
                "capacity {max_points} out of range"
            )));
        }
        Ok(CollisionDetector {
            params,
            capacity: max_points,
            keys: Vec::with_capacity(max_points),
            points: Vec::with_capacity(max_points),
        })
    }

    pub fn params(&self) -> &CollisionParams {
        &self.params
    }

    /// The down-sampled scene, sorted by x.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// Sets the scene: non-finite points are skipped, a cloud over capacity is taken with a
    /// stride, then it is voxel down-sampled like Open3D's `voxel_down_sample` (voxel index
    /// `floor((p − (min − v/2)) / v)`, one centroid per voxel). Returns the voxel count.
    pub fn set_cloud(&mut self, cloud: &[[f32; 3]]) -> Result<usize, CollisionError> {
        self.keys.clear();
        self.points.clear();
        let stride = cloud.len().div_ceil(self.capacity).max(1);
        let finite = |p: &&[f32; 3]| p.iter().all(|v| v.is_finite());
        let mut min = [f32::INFINITY; 3];
        for p in cloud.iter().step_by(stride).filter(finite) {
            for k in 0..3 {
                min[k] = min[k].min(p[k]);
            }
        }
        if !min[0].is_finite() {
            return Ok(0);
        }
        let v = self.params.voxel_size as f64;
        let origin = [
            min[0] as f64 - 0.5 * v,
            min[1] as f64 - 0.5 * v,
            min[2] as f64 - 0.5 * v,
        ];
        for (i, p) in cloud.iter().enumerate().step_by(stride) {
            if !finite(&p) {
                continue;
            }
            let mut key = 0u64;
            for k in 0..3 {
                let c = ((p[k] as f64 - origin[k]) / v).floor() as i64;
                if c > KEY_MAX {
                    return Err(CollisionError::Invalid(format!(
                        "the cloud spans more than {KEY_MAX} voxels of {v} m along axis {k}"
                    )));
                }
                key = (key << KEY_BITS) | c.max(0) as u64;
            }
            self.keys.push((key, i as u32));
        }
        self.keys.sort_unstable();
        let mut start = 0;
        while start < self.keys.len() {
            let k = self.keys[start].0;
            let mut end = start;
            let mut s = [0f64; 3];
            while end < self.keys.len() && self.keys[end].0 == k {
                let p = cloud[self.keys[end].1 as usize];
                for a in 0..3 {
                    s[a] += p[a] as f64;
                }
                end += 1;
            }
            let n = (end - start) as f64;
            self.points
                .push([(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32]);
            start = end;
        }
        self.points.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]));
        Ok(self.points.len())
    }

    /// Points of the scene inside the grasp's collision regions, and inside its closing volume.
    pub fn count(&self, g: &Grasp) -> (usize, usize) {
        let (d, w, h) = (g.depth, g.width, g.height);
        let a = self.params.approach_dist.max(FINGER_WIDTH);
        let (l, f) = (FINGER_LENGTH, FINGER_WIDTH);
        let x_lo = d - l - BOTTOM_THICKNESS - a;
        // Camera-frame x range of the gripper box (centre ± half extent along camera x).
        let c = [(d + x_lo) * 0.5, 0.0, 0.0];
        let e = [(d - x_lo) * 0.5, w * 0.5 + f, h * 0.5];
        let cx = g.translation[0] + g.r(0, 0) * c[0];
        let ex = g.r(0, 0).abs() * e[0] + g.r(0, 1).abs() * e[1] + g.r(0, 2).abs() * e[2];
        let lo = self.points.partition_point(|p| p[0] <= cx - ex - 1e-6);
        let (mut hits, mut inner) = (0, 0);
        for p in &self.points[lo..] {
            if p[0] >= cx + ex + 1e-6 {
                break;
            }
            let dp = [
                p[0] - g.translation[0],
                p[1] - g.translation[1],
                p[2] - g.translation[2],
            ];
            // q = Rᵀ dp (the reference computes dp @ R).
            let qz = dp[0] * g.r(0, 2) + dp[1] * g.r(1, 2) + dp[2] * g.r(2, 2);
            if !(qz > -h * 0.5 && qz < h * 0.5) {
                continue;
            }
            let qy = dp[0] * g.r(0, 1) + dp[1] * g.r(1, 1) + dp[2] * g.r(2, 1);
            if !(qy > -(w * 0.5 + f) && qy < w * 0.5 + f) {
                continue;
            }
            let qx = dp[0] * g.r(0, 0) + dp[1] * g.r(1, 0) + dp[2] * g.r(2, 0);
            let finger_x = qx > d - l && qx < d;
            let between = qy >= -w * 0.5 && qy <= w * 0.5;
            let hit = (finger_x && !between)
                || (qx <= d - l && qx > d - l - BOTTOM_THICKNESS)
                || (qx <= d - l - BOTTOM_THICKNESS && qx > x_lo);
            if hit {
                hits += 1;
            } else if finger_x && between {
                inner += 1;
            }
        }
        (hits, inner)
    }

    /// Gripper volume in voxels (the denominator of the collision ratio).
    pub fn volume_voxels(&self, g: &Grasp) -> f32 {
        let v3 = self.params.voxel_size.powi(3);
        let a = self.params.approach_dist.max(FINGER_WIDTH);
        let (h, w, l, f) = (g.height, g.width, FINGER_LENGTH, FINGER_WIDTH);
        (2.0 * h * l * f + h * (w + 2.0 * f) * BOTTOM_THICKNESS + h * (w + 2.0 * f) * a) / v3
    }

    /// Whether the grasp collides with the scene (or is empty, when that test is on).
    pub fn collides(&self, g: &Grasp) -> bool {
        let (hits, inner) = self.count(g);
        if hits as f32 / (self.volume_voxels(g) + 1e-6) > self.params.thresh {
            return true;
        }
        if let Some(t) = self.params.empty_thresh {
            let inner_vol = g.height * FINGER_LENGTH * g.width / self.params.voxel_size.powi(3);
            return (inner as f32 / inner_vol) < t;
        }
        false
    }

    /// Keeps the grasps that do not collide, in their order, at the front of the slice; returns
    /// how many.
    pub fn filter_in_place(&self, grasps: &mut [Grasp]) -> usize {
        let mut n = 0;
        for i in 0..grasps.len() {
            if !self.collides(&grasps[i]) {
                grasps[n] = grasps[i];
                n += 1;
            }
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::views::rotation_from_approach;

    /// A 40 × 40 cm table plane z = 0.5 (camera looks down +z): two points in every 5 mm voxel
    /// (1 mm apart in x and y), so the down-sampled plane has 80 × 80 centroids.
    fn plane() -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        for i in 0..80 {
            for j in 0..80 {
                let (x, y) = (-0.2 + i as f32 * 0.005, -0.2 + j as f32 * 0.005);
                v.push([x, y, 0.5]);
                v.push([x + 0.001, y + 0.001, 0.5]);
            }
        }
        v
    }

    fn grasp(t: [f32; 3], approach: [f32; 3], depth: f32) -> Grasp {
        Grasp {
            score: 1.0,
            width: 0.04,
            height: 0.02,
            depth,
            rotation: rotation_from_approach(approach, 0.0),
            translation: t,
            object_id: -1.0,
        }
    }

    #[test]
    fn downsample_like_open3d() {
        let mut det = CollisionDetector::new(CollisionParams::default(), 100).unwrap();
        // Two points in one 5 mm voxel, one in another, one NaN.
        let cloud = [
            [0.0, 0.0, 0.0],
            [0.002, 0.001, 0.0],
            [0.01, 0.0, 0.0],
            [f32::NAN, 0.0, 0.0],
        ];
        assert_eq!(det.set_cloud(&cloud).unwrap(), 2);
        assert_eq!(det.points()[0], [0.001, 0.0005, 0.0]);
        assert_eq!(det.points()[1], [0.01, 0.0, 0.0]);
        // Over capacity: strided, still deterministic.
        let mut small = CollisionDetector::new(CollisionParams::default(), 10_000).unwrap();
        // 12,800 points, capacity 10,000: stride 2 keeps the first point of every pair.
        assert_eq!(small.set_cloud(&plane()).unwrap(), 6400);
        assert_eq!(small.points()[0][0], -0.2);
    }

    #[test]
    fn grasp_pressed_into_plane_collides_free_one_does_not() {
        let mut det = CollisionDetector::new(CollisionParams::default(), 50_000).unwrap();
        let n = det.set_cloud(&plane()).unwrap();
        assert_eq!(n, 80 * 80);
        let down = [0.0, 0.0, 1.0];
        // Grasp point 1 cm above the table, fingertips 1 cm into it: fingers cut the plane.
        let pressed = grasp([0.0, 0.0, 0.49], down, 0.02);
        let (hits, _) = det.count(&pressed);
        // Fingers: 2 × (1 cm × 2 cm) footprints on a 5 mm grid = 2 × 2 × 4 = 16 voxels.
        assert_eq!(hits, 16);
        assert!(det.collides(&pressed));
        // Same grasp 5 cm above the table (fingertips 3 cm above it): free.
        let free = grasp([0.0, 0.0, 0.45], down, 0.02);
        assert_eq!(det.count(&free), (0, 0));
        assert!(!det.collides(&free));
        // Approaching along the table surface from the side at table height: the palm, the
        // approach slab and the fingers all lie in the plane.
        let side = grasp([0.0, 0.0, 0.5], [1.0, 0.0, 0.0], 0.02);
        assert!(det.count(&side).0 > 100);
        assert!(det.collides(&side));
        // Far off the table edge: nothing.
        let off = grasp([0.5, 0.5, 0.5], down, 0.02);
        assert!(!det.collides(&off));

        let mut gs = [pressed, free, side, off];
        assert_eq!(det.filter_in_place(&mut gs), 2);
        assert_eq!(gs[0], free);
        assert_eq!(gs[1], off);
    }

    #[test]
    fn threshold_is_a_ratio_of_voxel_volume() {
        // One point inside a finger: volume (w = 0.08, h = 0.02, v = 0.01, a = 0.05) is 144
        // voxels (spec worked example), 1/144 < 0.01 → free, 2/144 > 0.01 → collision.
        let p = CollisionParams {
            voxel_size: 0.01,
            ..Default::default()
        };
        let mut det = CollisionDetector::new(p, 10).unwrap();
        let mut g = grasp([0.0; 3], [0.0, 0.0, 1.0], 0.02);
        g.width = 0.08;
        assert!((det.volume_voxels(&g) - 144.0).abs() < 1e-3);
        // Approach +z: grasp x = camera z, closing y = camera y (angle 0), so a left-finger
        // point is at camera (0, −0.045, 0).
        det.set_cloud(&[[0.0, -0.045, 0.0]]).unwrap();
        assert_eq!(det.count(&g).0, 1);
        assert!(!det.collides(&g));
        det.set_cloud(&[[0.0, -0.045, 0.0], [0.0, 0.045, -0.02]])
            .unwrap();
        assert_eq!(det.count(&g).0, 2);
        assert!(det.collides(&g));
        // Between the fingers is not a collision, but counts for the empty test.
        det.set_cloud(&[[0.0, 0.0, 0.0]]).unwrap();
        assert_eq!(det.count(&g), (0, 1));
        assert!(!det.collides(&g));
    }

    #[test]
    fn empty_test_rejects_grasps_with_nothing_between_the_fingers() {
        let p = CollisionParams {
            empty_thresh: Some(0.01),
            ..Default::default()
        };
        let mut det = CollisionDetector::new(p, 10).unwrap();
        det.set_cloud(&[[5.0, 5.0, 5.0]]).unwrap();
        let g = grasp([0.0; 3], [0.0, 0.0, 1.0], 0.02);
        assert!(det.collides(&g));
    }
}
