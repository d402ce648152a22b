//! The grasp record: 17 × f32 in GraspNet's order, so a grasp array in shared memory, in a
//! `.npy` file and in graspnetAPI's `GraspGroup` is the same bytes.

/// Number of floats in one GraspNet grasp row.
pub const GRASP_LEN: usize = 17;

/// One grasp, GraspNet `GraspGroup` row layout:
/// `[score, width, height, depth, rotation (3×3 row-major), translation (3), object_id]`.
/// Rotation columns are the gripper axes in the camera frame: x approach, y closing, z = x × y.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct Grasp {
    pub score: f32,
    pub width: f32,
    pub height: f32,
    pub depth: f32,
    pub rotation: [f32; 9],
    pub translation: [f32; 3],
    pub object_id: f32,
}

const _: () = assert!(std::mem::size_of::<Grasp>() == GRASP_LEN * 4);

impl Grasp {
    /// The record as its 17 floats.
    pub fn as_array(&self) -> [f32; GRASP_LEN] {
        let mut a = [0f32; GRASP_LEN];
        a[0] = self.score;
        a[1] = self.width;
        a[2] = self.height;
        a[3] = self.depth;
        a[4..13].copy_from_slice(&self.rotation);
        a[13..16].copy_from_slice(&self.translation);
        a[16] = self.object_id;
        a
    }

    /// Builds a record from a 17-float GraspNet row.
    pub fn from_array(a: &[f32; GRASP_LEN]) -> Self {
        let mut g = Grasp {
            score: a[0],
            width: a[1],
            height: a[2],
            depth: a[3],
            object_id: a[16],
            ..Default::default()
        };
        g.rotation.copy_from_slice(&a[4..13]);
        g.translation.copy_from_slice(&a[13..16]);
        g
    }

    /// Rotation entry at (row, col).
    #[inline]
    pub fn r(&self, row: usize, col: usize) -> f32 {
        self.rotation[row * 3 + col]
    }

    /// Gripper axis `col` (0 approach, 1 closing, 2 height) in the camera frame.
    #[inline]
    pub fn axis(&self, col: usize) -> [f32; 3] {
        [self.r(0, col), self.r(1, col), self.r(2, col)]
    }

    /// Views a slice of grasps as a flat `(n, 17)` float array (same bytes).
    pub fn as_flat(grasps: &[Grasp]) -> &[f32] {
        // SAFETY: Grasp is repr(C) of 17 f32 with no padding (asserted above).
        unsafe {
            std::slice::from_raw_parts(grasps.as_ptr() as *const f32, grasps.len() * GRASP_LEN)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn array_round_trip() {
        let a: [f32; GRASP_LEN] = std::array::from_fn(|i| i as f32);
        let g = Grasp::from_array(&a);
        assert_eq!(g.as_array(), a);
        assert_eq!(Grasp::as_flat(&[g]), &a[..]);
        assert_eq!(g.r(1, 2), 9.0);
    }
}
