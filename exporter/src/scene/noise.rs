//! Sensor model: depth-dependent Gaussian noise, dropouts at depth edges and at random,
//! millimetre quantization to u16, and GraspNet's workspace crop. Noise is drawn per pixel from
//! a hash of (seed, pixel), so results are identical however the rows are split over threads.

use super::camera::Intrinsics;
use super::render::DepthImage;
use super::rng::mix64;
use parry3d::math::{Pose, Vector};
use rayon::prelude::*;

/// Parameters of the depth noise. σ(z) = `sigma_base` + `sigma_quad`·(z − 0.4 m)² (the Kinect
/// axial-noise fit of Nguyen et al. 2012, in metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    pub sigma_base: f32,
    pub sigma_quad: f32,
    /// A pixel is on an edge when a 4-neighbour's depth differs by more than this (m) or has no
    /// return.
    pub edge_threshold: f32,
    /// Probability that an edge pixel returns nothing.
    pub edge_dropout: f32,
    /// Probability that any pixel returns nothing.
    pub random_dropout: f32,
    /// Valid range of the sensor (m); outside it the pixel is 0.
    pub min_depth: f32,
    pub max_depth: f32,
}

impl NoiseModel {
    /// Only millimetre quantization (and the range limits).
    pub fn none() -> NoiseModel {
        NoiseModel {
            sigma_base: 0.0,
            sigma_quad: 0.0,
            edge_threshold: f32::INFINITY,
            edge_dropout: 0.0,
            random_dropout: 0.0,
            min_depth: 0.1,
            max_depth: 6.0,
        }
    }

    /// A Kinect-like sensor.
    pub fn kinect() -> NoiseModel {
        NoiseModel {
            sigma_base: 0.0012,
            sigma_quad: 0.0019,
            edge_threshold: 0.015,
            edge_dropout: 0.5,
            random_dropout: 0.002,
            min_depth: 0.25,
            max_depth: 3.0,
        }
    }

    /// The sensor's u16 millimetre depth of a clean rendering.
    pub fn apply(&self, img: &DepthImage, seed: u64) -> Vec<u16> {
        let (w, h) = (
            img.intrinsics.width as usize,
            img.intrinsics.height as usize,
        );
        let d = &img.depth;
        let mut out = vec![0u16; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                let i = v * w + u;
                let z = d[i];
                if z <= 0.0 || z < self.min_depth || z > self.max_depth {
                    continue;
                }
                let hsh = mix64(seed ^ mix64(i as u64));
                let r1 = unit(hsh);
                if r1 < self.random_dropout {
                    continue;
                }
                if self.edge_dropout > 0.0 && self.edge_threshold.is_finite() {
                    let edge = [(0i64, -1i64), (0, 1), (-1, 0), (1, 0)]
                        .iter()
                        .any(|&(du, dv)| {
                            let (uu, vv) = (u as i64 + du, v as i64 + dv);
                            if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                                return false;
                            }
                            let zn = d[vv as usize * w + uu as usize];
                            zn <= 0.0 || (zn - z).abs() > self.edge_threshold
                        });
                    if edge && unit(mix64(hsh ^ 0x5151)) < self.edge_dropout {
                        continue;
                    }
                }
                let sigma = self.sigma_base + self.sigma_quad * (z - 0.4) * (z - 0.4);
                let zn = z + sigma * gaussian(mix64(hsh ^ 0xA5A5), mix64(hsh ^ 0x3C3C));
                *px = quantize_mm(zn);
            }
        });
        out
    }
}

/// Metres → u16 millimetres (rounded; 0 for no return, saturated at 65535).
#[inline]
pub fn quantize_mm(z: f32) -> u16 {
    if z <= 0.0 {
        0
    } else {
        (z * 1000.0).round().clamp(1.0, 65535.0) as u16
    }
}

#[inline]
fn unit(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

#[inline]
fn gaussian(a: u64, b: u64) -> f32 {
    let u1 = ((a >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64);
    let u2 = (b >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// GraspNet's workspace crop (`data_utils.get_workspace_mask`): pixels whose table-frame point
/// lies inside the bounding box of the foreground (seg > 0) points, grown by `outlier` metres.
/// All false when there is no foreground.
pub fn workspace_mask(
    depth_mm: &[u16],
    seg: &[u8],
    k: &Intrinsics,
    cam_to_table: &Pose,
    outlier: f32,
) -> Vec<bool> {
    let w = k.width as usize;
    let point = |i: usize| {
        let z = depth_mm[i] as f32 * 1e-3;
        let p = k.back_project((i % w) as f32, (i / w) as f32, z);
        cam_to_table * Vector::from_array(p)
    };
    let mut lo = Vector::splat(f32::INFINITY);
    let mut hi = Vector::splat(f32::NEG_INFINITY);
    for i in 0..depth_mm.len() {
        if depth_mm[i] > 0 && seg[i] > 0 {
            let p = point(i);
            lo = lo.min(p);
            hi = hi.max(p);
        }
    }
    if lo.x > hi.x {
        return vec![false; depth_mm.len()];
    }
    lo -= Vector::splat(outlier);
    hi += Vector::splat(outlier);
    (0..depth_mm.len())
        .map(|i| {
            depth_mm[i] > 0 && {
                let p = point(i);
                p.cmpge(lo).all() && p.cmple(hi).all()
            }
        })
        .collect()
}
