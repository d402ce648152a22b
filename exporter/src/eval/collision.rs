//! The evaluator's collision and empty checks (graspnetAPI `eval_utils.collision_detection`,
//! spec/graspnet.md §1.2, §2.3 step 5): scene points cropped to the target object's model box
//! ± 5 cm, expressed in the gripper frame `q = Rᵀ (p − t)`, then tested against the two fingers,
//! the palm and the closing volume. Every point counts: the target, other objects, the table.

use super::Vec3;
use econgrasp_runtime::grasp::Grasp;
use econgrasp_runtime::gripper::eval::{
    CROP_OUTLIER, DEPTH_BASE, EMPTY_THRESH, FINGER_WIDTH, HEIGHT,
};

/// Scene points strictly inside the AABB of `model` (camera frame) grown by 5 cm, into `out`.
pub fn crop_to_model(scene: &[Vec3], model: &[Vec3], out: &mut Vec<Vec3>) {
    out.clear();
    let mut lo = Vec3::repeat(f64::INFINITY);
    let mut hi = Vec3::repeat(f64::NEG_INFINITY);
    for p in model {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let o = CROP_OUTLIER as f64;
    let (lo, hi) = (lo.add_scalar(-o), hi.add_scalar(o));
    out.extend(scene.iter().filter(|p| {
        p.x > lo.x && p.x < hi.x && p.y > lo.y && p.y < hi.y && p.z > lo.z && p.z < hi.z
    }));
}

/// (collision, empty) of one grasp against cropped scene points. Collision: a point in a finger
/// (−0.02 < x < depth, w/2 < |y| < w/2 + 0.01) or the palm (−0.03 < x < −0.02, |y| < w/2 + 0.01),
/// all within |z| < 0.01. Empty: fewer than 10 points with −0.02 < x < depth, |y| ≤ w/2 (reported
/// only for grasps that do not collide; graspnetAPI masks the union).
pub fn check(g: &Grasp, points: &[Vec3]) -> (bool, bool) {
    let r = |i: usize, j: usize| g.rotation[i * 3 + j] as f64;
    let t = Vec3::from(g.translation.map(|v| v as f64));
    let (depth, hw) = (g.depth as f64, g.width as f64 / 2.0);
    let (h2, base, fw) = (HEIGHT as f64 / 2.0, DEPTH_BASE as f64, FINGER_WIDTH as f64);
    let mut collision = false;
    let mut inner = 0usize;
    for p in points {
        let d = p - t;
        let z = d.x * r(0, 2) + d.y * r(1, 2) + d.z * r(2, 2);
        if !(z > -h2 && z < h2) {
            continue;
        }
        let x = d.x * r(0, 0) + d.y * r(1, 0) + d.z * r(2, 0);
        if x <= -(base + fw) {
            continue;
        }
        let y = d.x * r(0, 1) + d.y * r(1, 1) + d.z * r(2, 1);
        let in_span = y > -(hw + fw) && y < hw + fw;
        if x < -base {
            // Palm: −0.03 < x < −0.02.
            if in_span {
                collision = true;
                break;
            }
        } else if x > -base && x < depth {
            // Finger slabs or the closing volume.
            if in_span && (y < -hw || y > hw) {
                collision = true;
                break;
            }
            if y >= -hw && y <= hw {
                inner += 1;
            }
        }
    }
    (collision, !collision && inner < EMPTY_THRESH)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grasp_x(width: f32, depth: f32) -> Grasp {
        Grasp {
            width,
            depth,
            rotation: [1., 0., 0., 0., 1., 0., 0., 0., 1.],
            ..Default::default()
        }
    }

    #[test]
    fn regions() {
        let g = grasp_x(0.04, 0.02);
        let pts = |v: &[[f64; 3]]| v.iter().map(|p| Vec3::from(*p)).collect::<Vec<_>>();
        let inner: Vec<Vec3> = (0..10)
            .map(|i| Vec3::new(0.0, i as f64 * 0.001, 0.0))
            .collect();
        assert_eq!(check(&g, &inner), (false, false));
        assert_eq!(check(&g, &inner[..9]), (false, true));
        assert_eq!(check(&g, &pts(&[[0.0, 0.025, 0.0]])), (true, false));
        assert_eq!(check(&g, &pts(&[[-0.025, 0.0, 0.0]])), (true, false));
        assert!(!check(&g, &pts(&[[-0.035, 0.0, 0.0]])).0);
        assert!(!check(&g, &pts(&[[0.0, 0.025, 0.011]])).0);
    }
}
