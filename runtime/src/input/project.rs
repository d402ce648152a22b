//! Depth image to camera-frame points (EconomicGrasp's `create_point_cloud_from_depth_image`).

use super::*;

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
        let mut u0 = 0;
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the feature.
                (u0, n) = unsafe { depth_row_avx512(row, mrow, k.cx, yf, ifx, inv_s, out, n) };
            }
        }
        for (u, &d) in row.iter().enumerate().skip(u0) {
            if d == 0 || mask.is_some_and(|m| m[v * width + u] == 0) {
                continue;
            }
            if n == out.len() {
                return n;
            }
            let z = d as f32 * inv_s;
            out[n] = [(u as f32 - k.cx) * z * ifx, yf * z, z];
            n += 1;
        }
    }
    n
}

/// The start of one row of [`depth_to_points_into`] on AVX-512, 16 pixels at a time while
/// `out` has room for 16 more points: valid pixels compressed, then interleaved to xyz by two
/// permutes per output vector. The arithmetic is the scalar loop's (`z = d·(1/s)`,
/// `x = (u − cx)·z·(1/fx)`, `y = yf·z`). Returns (pixels done, points written so far).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn depth_row_avx512(
    row: &[u16],
    mask: Option<&[u8]>,
    cx: f32,
    yf: f32,
    ifx: f32,
    inv_s: f32,
    out: &mut [[f32; 3]],
    mut n: usize,
) -> (usize, usize) {
    use std::arch::x86_64::*;
    // Output float 3j + a is axis a of point j: vector q of the interleaved 48 floats takes
    // floats 16q..16q+16; the first permute picks from (x, y), the second adds z.
    let idx = |q: usize| -> (__m512i, __m512i) {
        let (mut i1, mut i2) = ([0i32; 16], [0i32; 16]);
        for l in 0..16 {
            let g = 16 * q + l;
            let (j, a) = ((g / 3) as i32, g % 3);
            i1[l] = if a == 1 { 16 + j } else { j };
            i2[l] = if a == 2 { 16 + j } else { l as i32 };
        }
        (
            _mm512_loadu_si512(i1.as_ptr() as *const _),
            _mm512_loadu_si512(i2.as_ptr() as *const _),
        )
    };
    let (p0, q0) = idx(0);
    let (p1, q1) = idx(1);
    let (p2, q2) = idx(2);
    let vcx = _mm512_set1_ps(cx);
    let (vyf, vifx, vs) = (
        _mm512_set1_ps(yf),
        _mm512_set1_ps(ifx),
        _mm512_set1_ps(inv_s),
    );
    let lanes = _mm512_setr_ps(
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    );
    let full = row.len() / 16 * 16;
    let mut u = 0;
    while u < full && n + 16 <= out.len() {
        let d = _mm512_cvtepu16_epi32(_mm256_loadu_si256(row.as_ptr().add(u) as *const _));
        let mut valid = _mm512_test_epi32_mask(d, d);
        if let Some(m) = mask {
            let mv = _mm512_cvtepu8_epi32(_mm_loadu_si128(m.as_ptr().add(u) as *const _));
            valid &= _mm512_test_epi32_mask(mv, mv);
        }
        if valid != 0 {
            let z = _mm512_mul_ps(_mm512_cvtepi32_ps(d), vs);
            let uf = _mm512_add_ps(_mm512_set1_ps(u as f32), lanes);
            let x = _mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(uf, vcx), z), vifx);
            let y = _mm512_mul_ps(vyf, z);
            let (x, y, z) = (
                _mm512_maskz_compress_ps(valid, x),
                _mm512_maskz_compress_ps(valid, y),
                _mm512_maskz_compress_ps(valid, z),
            );
            let o = out.as_mut_ptr().add(n) as *mut f32;
            let c = valid.count_ones() as usize;
            let v0 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p0, y), q0, z);
            let v1 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p1, y), q1, z);
            let v2 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p2, y), q2, z);
            // Only the 3c floats of the c points are stored.
            let m = |q: usize| -> u16 {
                let left = (3 * c).saturating_sub(16 * q).min(16);
                ((1u32 << left) - 1) as u16
            };
            _mm512_mask_storeu_ps(o, m(0), v0);
            _mm512_mask_storeu_ps(o.add(16), m(1), v1);
            _mm512_mask_storeu_ps(o.add(32), m(2), v2);
            n += c;
        }
        u += 16;
    }
    (u, n)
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
