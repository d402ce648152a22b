//! The 300 Fibonacci view templates and the rotation from an approach vector and in-plane angle
//! (graspnet-baseline `generate_grasp_views` / `batch_viewpoint_params_to_matrix`).

/// Number of view templates.
pub const NUM_VIEWS: usize = 300;

/// View template `i` of `n` on the unit Fibonacci sphere, computed in f64 and cast to f32 like the
/// reference. Views point from the object towards the camera; the approach is `-view`.
pub fn view(i: usize, n: usize) -> [f32; 3] {
    let phi = (5f64.sqrt() - 1.0) / 2.0;
    let z = (2 * i + 1) as f64 / n as f64 - 1.0;
    let r = (1.0 - z * z).sqrt();
    let a = 2.0 * std::f64::consts::PI * i as f64 * phi;
    [(r * a.cos()) as f32, (r * a.sin()) as f32, z as f32]
}

/// All `NUM_VIEWS` templates.
pub fn templates() -> [[f32; 3]; NUM_VIEWS] {
    std::array::from_fn(|i| view(i, NUM_VIEWS))
}

/// Rotation (row-major 3×3) whose columns are the gripper axes: x = approach, y = closing,
/// z = x × y, with the closing axis turned by `angle` about the approach axis.
pub fn rotation_from_approach(approach: [f32; 3], angle: f32) -> [f32; 9] {
    let n =
        (approach[0] * approach[0] + approach[1] * approach[1] + approach[2] * approach[2]).sqrt();
    let x = [approach[0] / n, approach[1] / n, approach[2] / n];
    let mut y = [-approach[1], approach[0], 0.0];
    let ny = (y[0] * y[0] + y[1] * y[1]).sqrt();
    if ny == 0.0 {
        y = [0.0, 1.0, 0.0];
    } else {
        y = [y[0] / ny, y[1] / ny, 0.0];
    }
    let z = [
        x[1] * y[2] - x[2] * y[1],
        x[2] * y[0] - x[0] * y[2],
        x[0] * y[1] - x[1] * y[0],
    ];
    let (s, c) = angle.sin_cos();
    // R = [x y z] · Rx(angle): column 0 = x, column 1 = c·y + s·z, column 2 = −s·y + c·z.
    let mut r = [0f32; 9];
    for row in 0..3 {
        r[row * 3] = x[row];
        r[row * 3 + 1] = c * y[row] + s * z[row];
        r[row * 3 + 2] = -s * y[row] + c * z[row];
    }
    r
}

/// Rotation of a grasp approaching along `-template[view]` with in-plane `angle`.
pub fn view_rotation(view_idx: usize, angle: f32) -> [f32; 9] {
    let v = view(view_idx, NUM_VIEWS);
    rotation_from_approach([-v[0], -v[1], -v[2]], angle)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn spec_test_vectors() {
        let t = templates();
        assert!(close(&t[0], &[0.0815816, 0.0, -0.9966667], 1e-6));
        assert!(close(&t[1], &[-0.1040187, -0.0952896, -0.99], 1e-6));
        assert!(close(&t[150], &[-0.2783963, -0.9604605, 0.0033333], 1e-6));
        assert!(close(&t[299], &[0.0213603, -0.0787356, 0.9966667], 1e-6));
    }

    #[test]
    fn spec_rotation_example() {
        let r = view_rotation(0, 0.0);
        let want = [
            -0.0815816, 0.0, 0.9966667, 0.0, -1.0, 0.0, 0.9966667, 0.0, 0.0815816,
        ];
        assert!(close(&r, &want, 1e-6), "{r:?}");
    }

    #[test]
    fn rotations_are_orthonormal() {
        for i in (0..NUM_VIEWS).step_by(7) {
            let r = view_rotation(i, 0.7);
            for a in 0..3 {
                for b in 0..3 {
                    let d: f32 = (0..3).map(|k| r[k * 3 + a] * r[k * 3 + b]).sum();
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((d - want).abs() < 1e-5);
                }
            }
        }
    }
}
