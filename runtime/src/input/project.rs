//! Depth image to camera-frame points (EconomicGrasp's `create_point_cloud_from_depth_image`).

use super::*;
use crate::kernels::project::DepthRow;

/// Converts a depth image into camera-frame points, writing into `out` (no allocation); returns
/// how many were written. Pixels with zero depth or a zero mask are skipped; points beyond
/// `out.len()` are dropped (size `out` to `w·h` to keep all).
pub fn depth_to_points_into(
    depth: &[u16],
    width: usize,
    height: usize,
    k: &Intrinsics,
    depth_scale: f32,
    mask: Option<&[u8]>,
    out: &mut [[f32; 3]],
) -> usize {
    debug_assert!(depth.len() >= width * height);
    let inv_s = 1.0 / depth_scale;
    let (ifx, ify) = (1.0 / k.fx, 1.0 / k.fy);
    let mut n = 0;
    for v in 0..height {
        let row = &depth[v * width..(v + 1) * width];
        let yf = (v as f32 - k.cy) * ify;
        let mrow = mask.map(|m| &m[v * width..(v + 1) * width]);
        let px = DepthRow {
            depth: row,
            mask: mrow,
            cx: k.cx,
            yf,
            ifx,
            inv_s,
        };
        n = crate::kernels::project::depth_row(&px, out, n);
        if n == out.len() {
            return n;
        }
    }
    n
}

/// A depth frame handed to the engine as it is (no point cloud made first):
/// [`CropMask::build_depth`] marks the pixels that become kept points in one pass over the
/// image, and only the sampled ones are back-projected, with exactly the arithmetic of
/// [`depth_to_points_into`] (same points, same order as its cloud).
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Row-major depth in sensor units (`width·height` values; 0 = no depth).
    pub depth: &'a [u16],
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    /// Depth units per metre.
    pub depth_scale: f32,
    /// Optional workspace mask, one byte per pixel (0 = drop).
    pub mask: Option<&'a [u8]>,
}

impl DepthFrame<'_> {
    /// Pixels of the frame.
    pub fn pixels(&self) -> usize {
        self.width.saturating_mul(self.height)
    }

    /// Checks the sizes, the intrinsics and the scale.
    pub fn validate(&self) -> Result<(), InputError> {
        let n = self.pixels();
        if self.width.checked_mul(self.height).is_none() || self.depth.len() < n {
            return Err(InputError::Invalid(format!(
                "depth frame {}×{} holds {} values",
                self.width,
                self.height,
                self.depth.len()
            )));
        }
        if let Some(m) = self.mask {
            if m.len() < n {
                return Err(InputError::Invalid(format!(
                    "mask of {} values for a {}×{} depth frame",
                    m.len(),
                    self.width,
                    self.height
                )));
            }
        }
        self.intrinsics.validate()?;
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Err(InputError::Invalid(format!(
                "depth scale {} must be finite and > 0",
                self.depth_scale
            )));
        }
        Ok(())
    }

    /// Whether pixel `i` becomes a point (nonzero depth, inside the mask).
    #[inline]
    pub(super) fn valid(&self, i: usize) -> bool {
        self.depth[i] != 0 && self.mask.is_none_or(|m| m[i] != 0)
    }

    pub(super) fn projector(&self) -> Projector {
        let k = &self.intrinsics;
        Projector {
            width: self.width.max(1),
            cx: k.cx,
            cy: k.cy,
            ifx: 1.0 / k.fx,
            ify: 1.0 / k.fy,
            inv_s: 1.0 / self.depth_scale,
        }
    }
}

/// The constants of [`depth_to_points_into`]'s arithmetic for one frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct Projector {
    pub(super) width: usize,
    pub(super) cx: f32,
    pub(super) cy: f32,
    pub(super) ifx: f32,
    pub(super) ify: f32,
    pub(super) inv_s: f32,
}

impl Projector {
    /// Row factor `(v − cy)/fy`, as [`depth_to_points_into`] computes it per row.
    #[inline]
    pub(super) fn row(&self, v: usize) -> f32 {
        (v as f32 - self.cy) * self.ify
    }

    /// The point of pixel `(u, row factor yf)` with depth `d`.
    #[inline]
    pub(super) fn point(&self, u: usize, yf: f32, d: u16) -> [f32; 3] {
        let z = d as f32 * self.inv_s;
        [(u as f32 - self.cx) * z * self.ifx, yf * z, z]
    }

    /// Whether the point of every valid pixel of a `width × height` frame is finite and not at
    /// the origin, so the crop without a box keeps them all. Rounding is monotone, so bounds
    /// computed with the same operations bound every point: `z ≤ 65535·(1/s)`, `|x| ≤
    /// max|u − cx|·z_max·(1/fx)`, `|y| ≤ max|yf|·z_max`, and `r² ≥ z_min²` with `z_min = 1/s`.
    pub(super) fn always_kept(&self, width: usize, height: usize) -> bool {
        let zmax = 65535.0 * self.inv_s;
        let zmin = self.inv_s;
        let last = (width.max(1) - 1) as f32;
        let du = (0.0 - self.cx).abs().max((last - self.cx).abs());
        let yf = self.row(0).abs().max(self.row(height.max(1) - 1).abs());
        let xmax = du * zmax * self.ifx;
        let ymax = yf * zmax;
        zmax.is_finite() && xmax.is_finite() && ymax.is_finite() && zmin * zmin > 0.0
    }

    /// The point of pixel `i` (row-major) of `depth`.
    #[inline]
    pub(super) fn at(&self, depth: &[u16], i: usize) -> [f32; 3] {
        let (v, u) = (i / self.width, i % self.width);
        self.point(u, self.row(v), depth[i])
    }
}
