//! Checks of the frames another process publishes, before anything trusts them (`serve` runs
//! them on every frame; the fuzz targets run them on arbitrary bytes). Nothing here allocates.

use super::{DepthFrame, PointCloudFrame};
use crate::engine::DetectError;
use crate::input::{Intrinsics, WorkspaceMask};

/// Why an input frame was refused; `Display` formats it without allocating.
#[derive(Debug)]
pub enum Refusal {
    CountOverCapacity {
        seq: u64,
        count: u32,
    },
    NonFinite {
        seq: u64,
        index: usize,
    },
    DepthSize {
        seq: u64,
        width: u32,
        height: u32,
    },
    DepthScale {
        seq: u64,
        scale: f32,
    },
    MaskSize {
        seq: u64,
        width: u32,
        height: u32,
        mask: (usize, usize),
    },
    Intrinsics {
        seq: u64,
        intr: Intrinsics,
    },
    Detect(DetectError),
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::CountOverCapacity { seq, count } => {
                write!(
                    f,
                    "cloud frame {seq}: count {count} exceeds {}",
                    super::MAX_CLOUD_POINTS
                )
            }
            Refusal::NonFinite { seq, index } => {
                write!(f, "cloud frame {seq}: point {index} is not finite")
            }
            Refusal::DepthSize { seq, width, height } => write!(
                f,
                "depth frame {seq}: size {width}x{height} outside 1..={} x 1..={}",
                super::MAX_DEPTH_WIDTH,
                super::MAX_DEPTH_HEIGHT
            ),
            Refusal::DepthScale { seq, scale } => {
                write!(f, "depth frame {seq}: depth scale {scale} must be positive")
            }
            Refusal::MaskSize {
                seq,
                width,
                height,
                mask: (mw, mh),
            } => write!(
                f,
                "depth frame {seq}: size {width}x{height} differs from the workspace mask's {mw}x{mh}"
            ),
            Refusal::Intrinsics { seq, intr } => {
                write!(f, "depth frame {seq}: implausible intrinsics {intr:?}")
            }
            Refusal::Detect(e) => write!(f, "detection failed: {e}"),
        }
    }
}

/// Checks a cloud frame from another process before anything trusts it.
pub fn validate_cloud(f: &PointCloudFrame) -> Result<&[[f32; 3]], Refusal> {
    let n = f.count as usize;
    if n > super::MAX_CLOUD_POINTS {
        return Err(Refusal::CountOverCapacity {
            seq: f.seq,
            count: f.count,
        });
    }
    let pts = &f.points[..n];
    if let Some(index) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Refusal::NonFinite { seq: f.seq, index });
    }
    Ok(pts)
}

/// A depth frame that passed [`validate_depth`].
pub struct ValidDepth<'m> {
    pub intrinsics: Intrinsics,
    pub width: usize,
    pub height: usize,
    /// The workspace mask, of the frame's size.
    pub mask: Option<&'m [u8]>,
}

/// Checks a depth frame's size and intrinsics (or uses the override), and that the workspace
/// mask (if any) has its size.
pub fn validate_depth<'m>(
    f: &DepthFrame,
    over: Option<Intrinsics>,
    mask: Option<&'m WorkspaceMask>,
) -> Result<ValidDepth<'m>, Refusal> {
    let (w, h) = (f.width as usize, f.height as usize);
    if w == 0 || h == 0 || w > super::MAX_DEPTH_WIDTH || h > super::MAX_DEPTH_HEIGHT {
        return Err(Refusal::DepthSize {
            seq: f.seq,
            width: f.width,
            height: f.height,
        });
    }
    if !(f.depth_scale.is_finite() && f.depth_scale > 0.0) {
        return Err(Refusal::DepthScale {
            seq: f.seq,
            scale: f.depth_scale,
        });
    }
    let intr = over.unwrap_or(Intrinsics {
        fx: f.fx,
        fy: f.fy,
        cx: f.cx,
        cy: f.cy,
    });
    let sane = |v: f32, lo: f32, hi: f32| v.is_finite() && v > lo && v < hi;
    if !(sane(intr.fx, 0.0, 1e5)
        && sane(intr.fy, 0.0, 1e5)
        && sane(intr.cx, -(w as f32), 2.0 * w as f32)
        && sane(intr.cy, -(h as f32), 2.0 * h as f32))
    {
        return Err(Refusal::Intrinsics { seq: f.seq, intr });
    }
    let mask = match mask {
        Some(m) => Some(m.for_size(w, h).ok_or(Refusal::MaskSize {
            seq: f.seq,
            width: f.width,
            height: f.height,
            mask: (m.width, m.height),
        })?),
        None => None,
    };
    Ok(ValidDepth {
        intrinsics: intr,
        width: w,
        height: h,
        mask,
    })
}
