//! Depth back-projection of one image row (family `project`, for
//! `input::depth_to_points_into`): AVX-512 (16 pixels a step, valid ones compressed) or
//! portable, with the same arithmetic: `z = d·(1/s)`, `x = (u − cx)·z·(1/fx)`, `y = yf·z`.

use super::Simd;

/// One row of a depth image and the constants of its back-projection.
#[derive(Debug, Clone, Copy)]
pub struct DepthRow<'a> {
    /// The row's depth in sensor units (0 = no depth).
    pub depth: &'a [u16],
    /// The row of the workspace mask (0 = drop), as long as `depth`.
    pub mask: Option<&'a [u8]>,
    pub cx: f32,
    /// Row factor `(v − cy)/fy`.
    pub yf: f32,
    /// `1/fx`.
    pub ifx: f32,
    /// `1/depth_scale`.
    pub inv_s: f32,
}

/// Writes the points of the row's valid pixels (nonzero depth, inside the mask) into `out`
/// from `out[n]` on, in pixel order, while `out` has room; returns the new count. At
/// [`Simd::active`].
pub fn depth_row(px: &DepthRow<'_>, out: &mut [[f32; 3]], n: usize) -> usize {
    depth_row_on(Simd::active(), px, out, n)
}

/// [`depth_row`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn depth_row_on(simd: Simd, px: &DepthRow<'_>, out: &mut [[f32; 3]], mut n: usize) -> usize {
    simd.check();
    assert!(n <= out.len(), "n is past the end of out");
    if let Some(m) = px.mask {
        assert!(
            m.len() >= px.depth.len(),
            "mask row shorter than the depth row"
        );
    }
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))] // set by the x86 bodies only
    let mut u0 = 0;
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            let p = px;
            // SAFETY: the CPU has the feature (checked); the mask row covers the depth row.
            (u0, n) = unsafe {
                x86::depth_row_avx512(p.depth, p.mask, p.cx, p.yf, p.ifx, p.inv_s, out, n)
            };
        }
    }
    for (u, &d) in px.depth.iter().enumerate().skip(u0) {
        if d == 0 || px.mask.is_some_and(|m| m[u] == 0) {
            continue;
        }
        if n == out.len() {
            return n;
        }
        let z = d as f32 * px.inv_s;
        out[n] = [(u as f32 - px.cx) * z * px.ifx, px.yf * z, z];
        n += 1;
    }
    n
}

/// The body that runs [`depth_row`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    super::rows::avx512_or_portable(simd)
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// The start of one row of `depth_row` on AVX-512, 16 pixels at a time while
    /// `out` has room for 16 more points: valid pixels compressed, then interleaved to xyz by two
    /// permutes per output vector. The arithmetic is the scalar loop's (`z = d·(1/s)`,
    /// `x = (u − cx)·z·(1/fx)`, `y = yf·z`). Returns (pixels done, points written so far).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn depth_row_avx512(
        row: &[u16],
        mask: Option<&[u8]>,
        cx: f32,
        yf: f32,
        ifx: f32,
        inv_s: f32,
        out: &mut [[f32; 3]],
        mut n: usize,
    ) -> (usize, usize) {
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
}
