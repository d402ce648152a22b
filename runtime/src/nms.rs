//! Grasp non-maximum suppression as graspnetAPI computes it (`GraspGroup.nms`, `graspnms.cpp`,
//! spec graspnet.md §2.3), and top-K selection. Both work in place on the caller's slice: the kept
//! grasps are moved to its front in descending score order, so no call allocates.

use crate::grasp::Grasp;

/// NMS thresholds: a later grasp is dropped when it is closer than `translation` metres AND
/// turned by less than `rotation` radians from a kept one (both strict).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NmsParams {
    pub translation: f32,
    pub rotation: f32,
}

impl Default for NmsParams {
    /// graspnetAPI's evaluator defaults: 0.03 m and 30°.
    fn default() -> Self {
        NmsParams {
            translation: 0.03,
            rotation: std::f32::consts::PI / 6.0,
        }
    }
}

/// Sort key: NaN scores go last, not first.
#[inline]
fn key(g: &Grasp) -> f32 {
    if g.score.is_nan() {
        f32::NEG_INFINITY
    } else {
        g.score
    }
}

/// Sorts by score, descending, in place (unstable like `std::sort` in graspnms; no allocation).
pub fn sort_by_score(grasps: &mut [Grasp]) {
    grasps.sort_unstable_by(|a, b| key(b).total_cmp(&key(a)));
}

/// Angle between two rotations, `acos((tr(R1 R2ᵀ) − 1) / 2)` with the trace clamped to [−1, 3].
/// `tr(R1 R2ᵀ)` is the elementwise dot product of the two matrices.
#[inline]
pub fn rotation_angle(r1: &[f32; 9], r2: &[f32; 9]) -> f32 {
    let tr: f32 = r1.iter().zip(r2).map(|(a, b)| a * b).sum();
    ((tr.clamp(-1.0, 3.0) - 1.0) * 0.5).acos()
}

/// Whether `a` suppresses `b` (the order does not matter).
#[inline]
fn suppresses(a: &Grasp, b: &Grasp, t2: f32, cos_thresh: f32) -> bool {
    let d = [
        a.translation[0] - b.translation[0],
        a.translation[1] - b.translation[1],
        a.translation[2] - b.translation[2],
    ];
    if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] >= t2 {
        return false;
    }
    // angle < θ  ⇔  (tr − 1)/2 > cos θ (acos is decreasing); the clamp does not change that.
    let tr: f32 = a.rotation.iter().zip(&b.rotation).map(|(x, y)| x * y).sum();
    (tr.clamp(-1.0, 3.0) - 1.0) * 0.5 > cos_thresh
}

/// Greedy NMS in place: sorts `grasps` by score (descending), then keeps each grasp that no
/// earlier kept grasp suppresses. The kept grasps end up in `grasps[..n]` in score order, and at
/// most `max_keep` are kept (later ones are never examined). Returns `n`.
pub fn nms_in_place(grasps: &mut [Grasp], params: NmsParams, max_keep: usize) -> usize {
    sort_by_score(grasps);
    let t2 = params.translation * params.translation;
    let cos_thresh = params.rotation.cos();
    let mut kept = 0;
    for i in 0..grasps.len() {
        if kept == max_keep {
            break;
        }
        let g = grasps[i];
        if grasps[..kept]
            .iter()
            .any(|k| suppresses(k, &g, t2, cos_thresh))
        {
            continue;
        }
        grasps[kept] = g;
        kept += 1;
    }
    kept
}

/// Same as [`nms_in_place`], but keeps the result in a fixed-capacity list (the bound `K` is the
/// most grasps a caller wants back); `grasps` is sorted in place.
pub fn nms_into<const K: usize>(
    grasps: &mut [Grasp],
    params: NmsParams,
    keep: &mut heapless::Vec<Grasp, K>,
) {
    keep.clear();
    sort_by_score(grasps);
    let t2 = params.translation * params.translation;
    let cos_thresh = params.rotation.cos();
    for g in grasps.iter() {
        if keep.is_full() {
            break;
        }
        if !keep.iter().any(|k| suppresses(k, g, t2, cos_thresh)) {
            // Cannot fail: checked `is_full` above.
            let _ = keep.push(*g);
        }
    }
}

/// Moves the `k` best grasps to the front of the slice, sorted by score (descending), and returns
/// how many there are (`min(k, len)`). O(n + k log k), no allocation.
pub fn top_k_in_place(grasps: &mut [Grasp], k: usize) -> usize {
    let k = k.min(grasps.len());
    if k == 0 {
        return 0;
    }
    if k < grasps.len() {
        grasps.select_nth_unstable_by(k - 1, |a, b| key(b).total_cmp(&key(a)));
    }
    sort_by_score(&mut grasps[..k]);
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::views::rotation_from_approach;

    fn g(score: f32, t: [f32; 3], approach: [f32; 3], angle: f32) -> Grasp {
        Grasp {
            score,
            width: 0.05,
            height: 0.02,
            depth: 0.02,
            rotation: rotation_from_approach(approach, angle),
            translation: t,
            object_id: -1.0,
        }
    }

    #[test]
    fn rotation_angle_values() {
        let a = rotation_from_approach([0.0, 0.0, 1.0], 0.0);
        let b = rotation_from_approach([0.0, 0.0, 1.0], 0.4);
        assert!((rotation_angle(&a, &b) - 0.4).abs() < 1e-3);
        assert_eq!(rotation_angle(&a, &a), 0.0);
        let c = rotation_from_approach([0.0, 0.0, 1.0], std::f32::consts::PI);
        assert!((rotation_angle(&a, &c) - std::f32::consts::PI).abs() < 1e-3);
    }

    #[test]
    fn suppresses_only_close_and_similar() {
        let z = [0.0, 0.0, 1.0];
        let mut v = vec![
            g(0.5, [0.0, 0.0, 0.5], z, 0.0), // suppressed by the 0.9 one: 1 cm, 10°
            g(0.9, [0.01, 0.0, 0.5], z, 0.17), // best
            g(0.8, [0.0, 0.0, 0.5], z, 0.7), // 40° away: kept
            g(0.7, [0.05, 0.0, 0.5], z, 0.17), // 4 cm away: kept
            g(0.6, [0.0, 0.029, 0.5], z, 0.7), // suppressed by the 0.8 one
            g(f32::NAN, [1.0, 0.0, 0.5], z, 0.0),
        ];
        let n = nms_in_place(&mut v, NmsParams::default(), usize::MAX);
        let scores: Vec<f32> = v[..n].iter().map(|g| g.score).collect();
        assert_eq!(&scores[..3], &[0.9, 0.8, 0.7]);
        assert_eq!(n, 4);
        assert!(scores[3].is_nan());

        let mut keep = heapless::Vec::<Grasp, 2>::new();
        let mut v2 = v.clone();
        nms_into(&mut v2, NmsParams::default(), &mut keep);
        assert_eq!(
            keep.iter().map(|g| g.score).collect::<Vec<_>>(),
            vec![0.9, 0.8]
        );
        assert_eq!(nms_in_place(&mut v2, NmsParams::default(), 2), 2);
    }

    #[test]
    fn flipped_gripper_is_different() {
        // No symmetry handling: a 180° turn about the approach axis survives.
        let z = [0.0, 0.0, 1.0];
        let mut v = vec![
            g(0.9, [0.0; 3], z, 0.0),
            g(0.8, [0.0; 3], z, std::f32::consts::PI),
        ];
        assert_eq!(nms_in_place(&mut v, NmsParams::default(), 10), 2);
    }

    #[test]
    fn top_k_orders_and_bounds() {
        let z = [0.0, 0.0, 1.0];
        let mut v: Vec<Grasp> = (0..20)
            .map(|i| g(((i * 7) % 20) as f32, [0.0; 3], z, 0.0))
            .collect();
        assert_eq!(top_k_in_place(&mut v, 5), 5);
        let s: Vec<f32> = v[..5].iter().map(|g| g.score).collect();
        assert_eq!(s, vec![19.0, 18.0, 17.0, 16.0, 15.0]);
        assert_eq!(top_k_in_place(&mut v[..3], 10), 3);
        assert_eq!(top_k_in_place(&mut v, 0), 0);
    }
}
