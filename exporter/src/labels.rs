//! Grasp label tables shared by the synthetic generator and the GraspNet-1Billion reader.
//!
//! Dense labels follow GraspNet-1Billion (spec/graspnet.md §4.5): for each label point (object
//! frame) × 300 views × 12 angles × 4 depths, the minimum friction coefficient μ in {0.1, …, 1.0}
//! (lower is better) or −1 when the grasp fails or collides with the object itself, and the width.
//! Flat index of a grasp: `((p * NUM_VIEWS + v) * NUM_ANGLES + a) * NUM_DEPTHS + d`.

pub use econgrasp_runtime::gripper::{NUM_ANGLES, NUM_DEPTHS};
pub use econgrasp_runtime::views::NUM_VIEWS;

/// Grasps per label point (300 × 12 × 4 = 14,400).
pub const GRASPS_PER_POINT: usize = NUM_VIEWS * NUM_ANGLES * NUM_DEPTHS;

/// Flat index of (point, view, angle, depth) in a dense table.
#[inline]
pub fn dense_index(p: usize, v: usize, a: usize, d: usize) -> usize {
    ((p * NUM_VIEWS + v) * NUM_ANGLES + a) * NUM_DEPTHS + d
}

/// Dense labels of one object (object frame).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DenseLabels {
    /// Label points `[Np]`, object frame, metres.
    pub points: Vec<[f32; 3]>,
    /// Minimum friction coefficient per grasp, or −1 (`[Np × 14400]`).
    pub scores: Vec<f32>,
    /// Jaw width per grasp in metres (`[Np × 14400]`).
    pub widths: Vec<f32>,
}

impl DenseLabels {
    pub fn num_points(&self) -> usize {
        self.points.len()
    }
}

/// Per-object scene collision of each dense grasp (`[Np × 14400]`, true = collides with another
/// object or the table), in the order of the scene's object list.
pub type SceneCollision = Vec<bool>;

/// Economic labels of one scene, exactly the arrays of the paper's `generate_economic.py`
/// (spec/economicgrasp.md §5.2): per kept point, the best grasp of each of the 300 views stored in
/// slots sorted by view graspness (`topview[p, s]` is the object view of slot s).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EconomicLabels {
    /// Kept label points `[Np, 3]`, object frame.
    pub points: Vec<[f32; 3]>,
    /// Angle class 0..11 per slot `[Np × 300]`.
    pub rotations: Vec<u8>,
    /// Depth class 0..3 per slot.
    pub depth: Vec<u8>,
    /// `trunc(10 · (1.1 − μ))` per slot, 0 when the view has no valid grasp.
    pub scores: Vec<u8>,
    /// `trunc(1000 · width)` mm per slot (uint8 wrap as in the reference).
    pub widths: Vec<u8>,
    /// Object index within the scene per point `[Np]`.
    pub pointid: Vec<u8>,
    /// Min-max normalised view graspness `[Np × 300]`, object-view order.
    pub vgraspness: Vec<f32>,
    /// Object view id of each slot `[Np × 300]`.
    pub topview: Vec<u16>,
}

impl EconomicLabels {
    pub fn num_points(&self) -> usize {
        self.points.len()
    }
}
