//! Dropping objects onto the table: a stable pose (by its probability), a random yaw and a
//! random position in the workspace, retried until the object touches no earlier one.

use super::rng::Rng;
use crate::mesh::{scaled_pose, Object, ObjectSet, COLLISION_SCALE};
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

/// Whether two posed objects (object → table poses, metres) interpenetrate: their hulls
/// overlap and either their surfaces cross or one's centre of mass is inside the other's hull
/// (catches full containment). Tested on the scaled collision shapes (see
/// [`crate::mesh::COLLISION_SCALE`]).
pub fn objects_intersect(a: &Object, pa: &Pose, b: &Object, pb: &Pose) -> bool {
    if !a.shape.aabb(pa).intersects(&b.shape.aabb(pb)) {
        return false;
    }
    let (sa, sb) = (scaled_pose(pa), scaled_pose(pb));
    let hulls = query::intersection_test(&sa, &a.collision_hull, &sb, &b.collision_hull)
        .map(|r| r.intersecting)
        .unwrap_or(true);
    if !hulls {
        return false;
    }
    if surfaces_intersect(a, pa, b, pb) {
        return true;
    }
    use parry3d::query::PointQuery;
    let ca = sa * (Vector::from_array(a.center_of_mass) * COLLISION_SCALE);
    let cb = sb * (Vector::from_array(b.center_of_mass) * COLLISION_SCALE);
    b.collision_hull.contains_point(&sb, ca) || a.collision_hull.contains_point(&sa, cb)
}

/// Whether the two objects' triangle surfaces cross (poses in metres).
pub fn surfaces_intersect(a: &Object, pa: &Pose, b: &Object, pb: &Pose) -> bool {
    query::intersection_test(
        &scaled_pose(pa),
        &a.collision_shape,
        &scaled_pose(pb),
        &b.collision_shape,
    )
    .map(|r| r.intersecting)
    .unwrap_or(true)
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
