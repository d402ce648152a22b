//! Depth and segmentation by ray casting: one ray per pixel centre against the table rectangle,
//! an optional floor, and every object's triangle mesh (parry3d's BVH), culled by each object's
//! projected bounding box. Rows run in parallel (rayon); the result does not depend on threads.

use super::camera::Intrinsics;
use super::placement::PlacedObject;
use crate::mesh::ObjectSet;
use parry3d::math::{Pose, Vector};
use parry3d::query::{Ray, RayCast};
use rayon::prelude::*;

/// The table: a rectangle at z = 0 centred on the table-frame origin, and optionally a floor
/// plane below it (so the sensor sees something beyond the table edge).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    pub half_extents: [f32; 2],
    /// z of an infinite floor plane (e.g. −0.75); `None` = no return beyond the table.
    pub floor_z: Option<f32>,
}

impl Default for Table {
    fn default() -> Self {
        Table {
            half_extents: [0.6, 0.45],
            floor_z: Some(-0.75),
        }
    }
}

/// A rendered view without noise.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub intrinsics: Intrinsics,
    /// z-depth in metres (camera frame), row-major; 0 = no return.
    pub depth: Vec<f32>,
    /// 0 = table/floor/nothing, i + 1 = scene object i.
    pub seg: Vec<u8>,
}

/// Farthest depth returned, metres.
const MAX_DEPTH: f32 = 10.0;

/// Renders noise-free z-depth and segmentation seen by a camera at `cam_to_table`.
pub fn render_depth(
    set: &ObjectSet,
    objects: &[PlacedObject],
    table: &Table,
    cam_to_table: &Pose,
    k: &Intrinsics,
) -> DepthImage {
    let (w, h) = (k.width as usize, k.height as usize);
    // Per object: camera → object pose and the pixel rectangle its bounding box covers.
    let prepared: Vec<(Pose, [i64; 4])> = objects
        .iter()
        .map(|o| {
            let cam_to_obj = o.pose.inverse() * *cam_to_table;
            let obj_to_cam = cam_to_obj.inverse();
            let aabb = set[o.object].shape.aabb(&obj_to_cam);
            let rect = if aabb.mins.z > 1e-3 {
                let (mut u0, mut v0, mut u1, mut v1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
                for c in aabb.vertices() {
                    let (u, v) = k.project(c);
                    u0 = u0.min(u);
                    v0 = v0.min(v);
                    u1 = u1.max(u);
                    v1 = v1.max(v);
                }
                [
                    u0.floor() as i64 - 1,
                    v0.floor() as i64 - 1,
                    u1.ceil() as i64 + 1,
                    v1.ceil() as i64 + 1,
                ]
            } else {
                [i64::MIN, i64::MIN, i64::MAX, i64::MAX]
            };
            (cam_to_obj, rect)
        })
        .collect();
    let mut depth = vec![0f32; w * h];
    let mut seg = vec![0u8; w * h];
    let rot = cam_to_table.rotation;
    let origin = cam_to_table.translation;
    depth
        .par_chunks_mut(w)
        .zip(seg.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, (drow, srow))| {
            for u in 0..w {
                // Direction with unit z in the camera frame: the ray parameter is the z-depth.
                let d_cam = k.ray_dir(u as f32, v as f32);
                let mut best = MAX_DEPTH;
                let mut label = 0u8;
                let d_tab = rot * d_cam;
                if d_tab.z < 0.0 {
                    let t = -origin.z / d_tab.z;
                    let p = origin + d_tab * t;
                    if p.x.abs() <= table.half_extents[0] && p.y.abs() <= table.half_extents[1] {
                        best = best.min(t);
                    } else if let Some(fz) = table.floor_z {
                        best = best.min((fz - origin.z) / d_tab.z);
                    }
                }
                for (i, (cam_to_obj, r)) in prepared.iter().enumerate() {
                    let (ui, vi) = (u as i64, v as i64);
                    if ui < r[0] || ui > r[2] || vi < r[1] || vi > r[3] {
                        continue;
                    }
                    let ray = Ray::new(cam_to_obj.translation, cam_to_obj.rotation * d_cam);
                    let shape = &set[objects[i].object].shape;
                    if let Some(t) = shape.cast_local_ray(&ray, best, true) {
                        if t < best {
                            best = t;
                            label = (i + 1).min(255) as u8;
                        }
                    }
                }
                if best < MAX_DEPTH {
                    drow[u] = best;
                    srow[u] = label;
                }
            }
        });
    DepthImage {
        intrinsics: *k,
        depth,
        seg,
    }
}

/// Camera-frame ray direction (unit z) of pixel (u, v); exposed for label visibility checks.
pub fn pixel_ray(k: &Intrinsics, u: f32, v: f32) -> Vector {
    k.ray_dir(u, v)
}
