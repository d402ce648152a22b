//! Gripper dimensions, in metres. One place for every gripper fact used by inference, labels and
//! evaluation (the three use different gripper models in the reference code, named here).

/// Grasp height written into every predicted grasp (graspnet-baseline / GSNet / EconomicGrasp).
pub const GRASP_HEIGHT: f32 = 0.02;
/// Largest jaw opening; predicted widths are clamped to `[0, MAX_WIDTH]`.
pub const MAX_WIDTH: f32 = 0.1;
/// Width prediction scale: the network regresses `width_m * 10`, decoded with a 1.2 enlargement.
pub const WIDTH_TARGET_SCALE: f32 = 10.0;
pub const WIDTH_DECODE_ENLARGE: f32 = 1.2;

/// In-plane angle bins (angle class `a` means `a * pi / 12`).
pub const NUM_ANGLES: usize = 12;
/// Approach depth bins (depth class `d` means `(d + 1) * DEPTH_STEP`).
pub const NUM_DEPTHS: usize = 4;
pub const DEPTH_STEP: f32 = 0.01;

/// Angle of angle class `a` (class 12, the "no label" filler, decodes to pi).
#[inline]
pub fn angle_of_class(a: usize) -> f32 {
    a as f32 * std::f32::consts::PI / NUM_ANGLES as f32
}

/// Depth of depth class `d` (class 4, the filler, decodes to 0.05).
#[inline]
pub fn depth_of_class(d: usize) -> f32 {
    (d + 1) as f32 * DEPTH_STEP
}

/// GraspNet evaluator's gripper (graspnetAPI `eval_utils.collision_detection`).
pub mod eval {
    /// Fixed height band |z| < HEIGHT / 2 (the grasp's own height is ignored).
    pub const HEIGHT: f32 = 0.02;
    /// Palm inner face sits DEPTH_BASE behind the grasp point.
    pub const DEPTH_BASE: f32 = 0.02;
    pub const FINGER_WIDTH: f32 = 0.01;
    /// Fewer points than this between the fingers: the grasp is "empty".
    pub const EMPTY_THRESH: usize = 10;
    /// Scene crop margin around the target object's model.
    pub const CROP_OUTLIER: f32 = 0.05;
    /// Friction coefficients tested for force closure.
    pub const FRICTION_COEFS: [f32; 6] = [0.2, 0.4, 0.6, 0.8, 1.0, 1.2];
}

/// Model-free collision detector's gripper (graspnet-baseline `ModelFreeCollisionDetector`).
pub mod model_free {
    pub const FINGER_WIDTH: f32 = 0.01;
    pub const FINGER_LENGTH: f32 = 0.06;
    /// Extra length behind the palm checked for the arm's approach.
    pub const APPROACH_DIST: f32 = 0.05;
    /// Palm thickness (bottom region spans `depth - 0.07 .. depth - 0.06`).
    pub const BOTTOM_THICKNESS: f32 = 0.01;
}
