//! A synthetic scene as GraspNet-1Billion files ([`crate::graspnet::GraspNetScene`]): every
//! view rendered with noise, the label image remapped to object id + 1, meta and annotation
//! poses object → camera, camera poses relative to view 0 and `cam0_wrt_table`.

use super::{pose_to_rows, NoiseModel, Scene};
use crate::graspnet::{Camera, Frame, GraspNetScene, Meta, ObjectPose};
use crate::mesh::ObjectSet;
use anyhow::{ensure, Result};
use parry3d::math::Pose;
use rayon::prelude::*;

fn rows64(p: &Pose) -> [[f64; 4]; 4] {
    pose_to_rows(p).map(|r| r.map(|x| x as f64))
}

/// Renders every view of `scene` into GraspNet's per-scene structure. `object_ids[i]` is the
/// dataset-wide 0-based id of scene object i (the label image stores id + 1).
pub fn to_graspnet_scene(
    scene: &Scene,
    set: &ObjectSet,
    scene_id: u32,
    object_ids: &[u32],
    camera: Camera,
    noise: &NoiseModel,
) -> Result<GraspNetScene> {
    ensure!(
        object_ids.len() == scene.objects.len(),
        "{} object ids for {} scene objects",
        object_ids.len(),
        scene.objects.len()
    );
    ensure!(object_ids.iter().all(|&i| i < 255), "object id above 254");
    let k = scene.intrinsics;
    let intrinsic = k.matrix().map(|r| r.map(|x| x as f64));
    let frames = (0..scene.num_views())
        .into_par_iter()
        .map(|v| {
            let f = scene.frame(set, v, noise);
            let poses = scene.object_poses_in_camera(v);
            let label = f
                .seg
                .iter()
                .map(|&s| {
                    if s == 0 {
                        0
                    } else {
                        object_ids[s as usize - 1] as u8 + 1
                    }
                })
                .collect();
            let meta = Meta {
                cls_indexes: object_ids.iter().map(|i| i + 1).collect(),
                poses: poses
                    .iter()
                    .map(|p| {
                        let r = pose_to_rows(p);
                        [r[0], r[1], r[2]]
                    })
                    .collect(),
                intrinsic,
                factor_depth: 1000.0,
            };
            let annotation = poses
                .iter()
                .zip(object_ids)
                .map(|(p, &id)| ObjectPose::from_matrix(id, &rows64(p)))
                .collect();
            Frame {
                width: k.width,
                height: k.height,
                depth: f.depth_mm,
                label,
                meta,
                annotation,
            }
        })
        .collect();
    Ok(GraspNetScene {
        scene_id,
        camera,
        object_ids: object_ids.to_vec(),
        cam_k: intrinsic,
        camera_poses: scene.camera_poses_wrt_cam0().iter().map(rows64).collect(),
        cam0_wrt_table: rows64(&scene.cam0_wrt_table()),
        frames,
    })
}
