//! Dropping objects onto the table: a stable pose (by its probability), a random yaw and a
//! random position in the workspace, retried until the object touches no earlier one.

use super::rng::Rng;
use crate::mesh::{Object, ObjectSet};
use parry3d::bounding_volume::BoundingVolume;
use parry3d::math::{Pose, Rotation, Vector};
use parry3d::query;

/// Region of the table where object centres of mass may land (table frame, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub center: [f32; 2],
    pub half_extents: [f32; 2],
}

impl Default for Workspace {
    fn default() -> Self {
        Workspace {
            center: [0.0, 0.0],
            half_extents: [0.18, 0.18],
        }
    }
}

/// One object in a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacedObject {
    /// Index into the [`ObjectSet`].
    pub object: usize,
    /// Which of the object's stable poses it rests in.
    pub stable_pose: usize,
    /// Object → table.
    pub pose: Pose,
}

/// Whether two posed objects interpenetrate: their hulls overlap and either their surfaces
/// cross or one's centre of mass is inside the other's hull (catches full containment).
pub fn objects_intersect(a: &Object, pa: &Pose, b: &Object, pb: &Pose) -> bool {
    if !a.shape.aabb(pa).intersects(&b.shape.aabb(pb)) {
        return false;
    }
    let hulls = query::intersection_test(pa, &a.hull, pb, &b.hull)
        .map(|r| r.intersecting)
        .unwrap_or(true);
    if !hulls {
        return false;
    }
    let surfaces = query::intersection_test(pa, &a.shape, pb, &b.shape)
        .map(|r| r.intersecting)
        .unwrap_or(true);
    if surfaces {
        return true;
    }
    use parry3d::query::PointQuery;
    let ca = pa * Vector::from_array(a.center_of_mass);
    let cb = pb * Vector::from_array(b.center_of_mass);
    b.hull.contains_point(pb, ca) || a.hull.contains_point(pa, cb)
}

/// Places `chosen` objects (indices into `set`) in order; an object that finds no free spot in
/// `max_attempts` tries is left out. Deterministic given the RNG state.
pub fn place_objects(
    set: &ObjectSet,
    chosen: &[usize],
    ws: &Workspace,
    max_attempts: usize,
    rng: &mut Rng,
) -> Vec<PlacedObject> {
    let mut placed: Vec<PlacedObject> = Vec::with_capacity(chosen.len());
    for &oi in chosen {
        let obj = &set[oi];
        let weights: Vec<f32> = obj
            .stable_poses
            .iter()
            .map(|s| s.probability.max(1e-6))
            .collect();
        for _ in 0..max_attempts.max(1) {
            let si = rng.weighted(&weights);
            let yaw = rng.range(0.0, std::f32::consts::TAU);
            let x = ws.center[0] + rng.range(-ws.half_extents[0], ws.half_extents[0]);
            let y = ws.center[1] + rng.range(-ws.half_extents[1], ws.half_extents[1]);
            let pose = Pose::from_parts(Vector::new(x, y, 0.0), Rotation::from_rotation_z(yaw))
                * obj.stable_poses[si].pose;
            let free = placed
                .iter()
                .all(|p| !objects_intersect(obj, &pose, &set[p.object], &p.pose));
            if free {
                placed.push(PlacedObject {
                    object: oi,
                    stable_pose: si,
                    pose,
                });
                break;
            }
        }
    }
    placed
}
