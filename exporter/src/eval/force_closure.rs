//! Force closure of a two-jaw grasp on the exact object mesh (spec/graspnet.md §3.1, §3.6, §3.7).
//!
//! The jaws sit on the fingertip line: centre `c = t + depth·approach`, closing axis `y`, endpoints
//! `c ∓ (w/2)·y`, all taken into the object frame. Each jaw travels from its endpoint towards the
//! centre; its contact is the first crossing of the mesh surface (a parry3d ray cast, non-solid, so a
//! jaw that starts inside finds where it leaves), with that triangle's face normal. Two contacts
//! pass the Nguyen antipodal test at μ when both friction angles
//! `α_i = acos(|n_i·(p_j − p_i)| / |p_j − p_i|)` are ≤ atan μ; the score is the smallest μ of the
//! ladder that passes, else −1 (also when a jaw finds no contact). The module doc of
//! [`crate::eval`] lists how this differs from dex-net's SDF contacts.

use super::{RigidPose, Vec3};
use econgrasp_runtime::grasp::Grasp;
use econgrasp_runtime::gripper::eval::FRICTION_COEFS;
use parry3d::math::Vector;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh;

/// A contact point and its surface normal (object frame; the normal's sign is irrelevant).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    pub point: Vec3,
    pub normal: Vec3,
}

/// First surface crossing going from `from` along unit `dir` for at most `len`.
pub fn first_crossing(shape: &TriMesh, from: &Vec3, dir: &Vec3, len: f64) -> Option<Contact> {
    let f = |v: &Vec3| Vector::new(v.x as f32, v.y as f32, v.z as f32);
    let ray = Ray::new(f(from), f(dir));
    let hit = shape.cast_local_ray_and_get_normal(&ray, len as f32, false)?;
    let n = Vec3::new(
        hit.normal.x as f64,
        hit.normal.y as f64,
        hit.normal.z as f64,
    );
    let norm = n.norm();
    if norm < 1e-12 {
        return None;
    }
    Some(Contact {
        point: from + dir * hit.time_of_impact as f64,
        normal: n / norm,
    })
}

/// The two jaw contacts of `g` on the object (`pose` object→camera), or None when a jaw closes to
/// the centre without touching the surface.
pub fn jaw_contacts(shape: &TriMesh, pose: &RigidPose, g: &Grasp) -> Option<(Contact, Contact)> {
    let w = g.width as f64;
    if w <= 0.0 {
        return None;
    }
    let col = |j: usize| {
        Vec3::new(
            g.rotation[j] as f64,
            g.rotation[3 + j] as f64,
            g.rotation[6 + j] as f64,
        )
    };
    let t = Vec3::from(g.translation.map(|v| v as f64));
    let c_cam = t + col(0) * g.depth as f64;
    let rt = pose.rotation.transpose();
    let c = rt * (c_cam - pose.translation);
    let axis = (rt * col(1)).normalize();
    let (g1, g2) = (c - axis * (w / 2.0), c + axis * (w / 2.0));
    let c1 = first_crossing(shape, &g1, &axis, w / 2.0)?;
    let c2 = first_crossing(shape, &g2, &(-axis), w / 2.0)?;
    Some((c1, c2))
}

/// The larger of the two friction angles (radians), or None for coincident contacts.
pub fn antipodal_angle(c1: &Contact, c2: &Contact) -> Option<f64> {
    let d = c2.point - c1.point;
    let len = d.norm();
    if len == 0.0 {
        return None;
    }
    let a = |n: &Vec3| (n.dot(&d).abs() / (n.norm() * len)).min(1.0).acos();
    Some(a(&c1.normal).max(a(&c2.normal)))
}

/// Smallest μ of the ladder whose friction cone holds `alpha`, else −1.
pub fn score_for_angle(alpha: f64) -> f32 {
    FRICTION_COEFS
        .iter()
        .copied()
        .find(|&mu| alpha <= (mu as f64).atan())
        .unwrap_or(-1.0)
}

/// graspnetAPI's `get_grasp_score` with mesh contacts.
pub fn grasp_score(shape: &TriMesh, pose: &RigidPose, g: &Grasp) -> f32 {
    jaw_contacts(shape, pose, g)
        .and_then(|(c1, c2)| antipodal_angle(&c1, &c2))
        .map_or(-1.0, score_for_angle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ladder_thresholds() {
        assert_eq!(score_for_angle(0.0), 0.2);
        assert_eq!(score_for_angle(11.0f64.to_radians()), 0.2);
        assert_eq!(score_for_angle(12.0f64.to_radians()), 0.4);
        assert_eq!(score_for_angle(50.0f64.to_radians()), 1.2);
        assert_eq!(score_for_angle(51.0f64.to_radians()), -1.0);
    }
}
