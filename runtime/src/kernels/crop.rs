//! The crop of a cloud or a depth frame to the workspace (family `crop`): marking the kept
//! points as bits, AVX-512 (AVX-512BW for the depth frame without a box) or portable, with the
//! same comparisons and the same `x·x + y·y + z·z` (no FMA) on every level.

use super::project::DepthRow;
use super::Simd;

/// Whether every coordinate of `p` is finite.
#[inline]
pub fn finite(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// Whether `p` lies in the box `b = [x0, x1, y0, y1, z0, z1]` and is not at the origin.
#[inline]
pub fn keep(p: &[f32; 3], b: &[f32; 6]) -> bool {
    p[0] >= b[0]
        && p[0] <= b[1]
        && p[1] >= b[2]
        && p[1] <= b[3]
        && p[2] >= b[4]
        && p[2] <= b[5]
        && p[0] * p[0] + p[1] * p[1] + p[2] * p[2] > 0.0
}

/// Ors a 16-bit mask into `bits` at bit `at`.
#[inline]
pub fn or16(bits: &mut [u64], at: usize, m: u16) {
    let (w, s) = (at / 64, at % 64);
    bits[w] |= (m as u64) << s;
    if s > 48 {
        bits[w + 1] |= (m as u64) >> (64 - s);
    }
}

/// Marks `keep(p, b)` of every point of `cloud` into `bits` (bit `k`: point `k`; the bits must
/// start cleared); `Err` of the first point that is not finite. At [`Simd::active`].
pub fn mark_points(cloud: &[[f32; 3]], b: &[f32; 6], bits: &mut [u64]) -> Result<(), usize> {
    mark_points_on(Simd::active(), cloud, b, bits)
}

/// [`mark_points`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn mark_points_on(
    simd: Simd,
    cloud: &[[f32; 3]],
    b: &[f32; 6],
    bits: &mut [u64],
) -> Result<(), usize> {
    simd.check();
    assert!(
        bits.len() * 64 >= cloud.len(),
        "bits hold fewer than the points"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            // SAFETY: the CPU has the feature (checked); `bits` covers the cloud.
            return unsafe { x86::mark_avx512(cloud, b, bits) };
        }
    }
    for (k, p) in cloud.iter().enumerate() {
        if !finite(p) {
            return Err(k);
        }
        bits[k / 64] |= (keep(p, b) as u64) << (k % 64);
    }
    Ok(())
}

/// Marks the kept points of pixels `cols` of one depth row into `bits`, pixel `u` at bit
/// `bit0 + (u - cols.start)`: a valid pixel (nonzero depth, inside the mask) whose point
/// (`project`'s arithmetic) passes [`keep`]. `Ok(valid pixels)`, or `Err` of the first pixel
/// whose point is not finite. At [`Simd::active`].
pub fn mark_depth_row(
    px: &DepthRow<'_>,
    cols: std::ops::Range<usize>,
    b: &[f32; 6],
    bits: &mut [u64],
    bit0: usize,
) -> Result<usize, usize> {
    mark_depth_row_on(Simd::active(), px, cols, b, bits, bit0)
}

/// [`mark_depth_row`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn mark_depth_row_on(
    simd: Simd,
    px: &DepthRow<'_>,
    cols: std::ops::Range<usize>,
    b: &[f32; 6],
    bits: &mut [u64],
    bit0: usize,
) -> Result<usize, usize> {
    simd.check();
    let (u0, u1) = (cols.start, cols.end);
    assert!(u0 <= u1 && u1 <= px.depth.len(), "columns outside the row");
    if let Some(m) = px.mask {
        assert!(m.len() >= u1, "mask row shorter than the columns");
    }
    assert!(
        u0 == u1 || (bit0 + (u1 - u0)).div_ceil(64) <= bits.len(),
        "bits hold fewer than the columns"
    );
    let mut valid = 0;
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))] // set by the x86 bodies only
    let mut u = u0;
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            // SAFETY: the CPU has the feature (checked); the columns lie in the row and `bits`
            // covers them (checked).
            (u, valid) = unsafe { x86::mark_depth_avx512(px, u0, u1, b, bits, bit0) }?;
        }
    }
    for u in u..u1 {
        let d = px.depth[u];
        if d == 0 || px.mask.is_some_and(|m| m[u] == 0) {
            continue;
        }
        valid += 1;
        let z = d as f32 * px.inv_s;
        let q = [(u as f32 - px.cx) * z * px.ifx, px.yf * z, z];
        if !finite(&q) {
            return Err(u);
        }
        let k = bit0 + (u - u0);
        bits[k / 64] |= (keep(&q, b) as u64) << (k % 64);
    }
    Ok(valid)
}

/// Marks the valid pixels (nonzero depth, inside the mask) of `range` of a depth image into
/// `bits` (bit `j`: pixel `range.start + j`; `range.start` a multiple of 64, the bits cleared)
/// and returns the number of bits set in `bits`. At [`Simd::active`].
pub fn mark_valid(
    depth: &[u16],
    mask: Option<&[u8]>,
    range: std::ops::Range<usize>,
    bits: &mut [u64],
) -> usize {
    mark_valid_on(Simd::active(), depth, mask, range, bits)
}

/// [`mark_valid`] at level `simd` (AVX-512BW where the CPU has it at [`Simd::Avx512`], else
/// portable); panics if the CPU lacks the level.
pub fn mark_valid_on(
    simd: Simd,
    depth: &[u16],
    mask: Option<&[u8]>,
    range: std::ops::Range<usize>,
    bits: &mut [u64],
) -> usize {
    simd.check();
    assert!(
        range.start <= range.end && range.end <= depth.len(),
        "range outside the image"
    );
    if let Some(m) = mask {
        assert!(m.len() >= range.end, "mask shorter than the range");
    }
    assert!(
        bits.len() * 64 >= range.end - range.start,
        "bits hold fewer than the range"
    );
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))] // set by the x86 bodies only
    let mut i = range.start;
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 && super::simd::has_avx512bw() {
            // SAFETY: the CPU has the features (checked); the range lies in the image.
            i = unsafe { x86::mark_valid_avx512(depth, mask, range.clone(), bits) };
        }
    }
    for k in i..range.end {
        let j = k - range.start;
        let v = depth[k] != 0 && mask.is_none_or(|m| m[k] != 0);
        bits[j / 64] |= (v as u64) << (j % 64);
    }
    bits.iter().map(|w| w.count_ones() as usize).sum()
}

/// The body that runs the `crop` family at level `simd`: `"avx512bw"` (every function on
/// AVX-512, the plain depth marking on AVX-512BW), `"avx512"` (the plain depth marking
/// portable: no AVX-512BW) or `"portable"`.
pub(crate) fn path(simd: Simd) -> &'static str {
    match simd {
        Simd::Avx512 if super::simd::has_avx512bw() => "avx512bw",
        Simd::Avx512 => "avx512",
        _ => "portable",
    }
}

/// Asks for the cache line at `p` (a hint: no effect on memory, any address).
#[inline]
#[allow(clippy::not_unsafe_ptr_arg_deref)] // a prefetch never dereferences `p`
pub fn prefetch(p: *const i8) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch of any address has no effect on memory (SSE is baseline).
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::DepthRow;
    use std::arch::x86_64::*;

    /// `mark_valid` on AVX-512 (BW), one word (64 pixels) at a time; returns the first pixel it
    /// did not handle.
    ///
    /// # Safety
    /// The CPU has AVX-512BW; `range` lies in `depth` (and `mask`) and `bits` covers it.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn mark_valid_avx512(
        depth: &[u16],
        mask: Option<&[u8]>,
        range: std::ops::Range<usize>,
        bits: &mut [u64],
    ) -> usize {
        let d = depth.as_ptr();
        let mut i = range.start;
        let mut w = 0;
        while i + 64 <= range.end {
            let lo = _mm512_loadu_si512(d.add(i) as *const _);
            let hi = _mm512_loadu_si512(d.add(i + 32) as *const _);
            let mut m = (_mm512_test_epi16_mask(lo, lo) as u64)
                | ((_mm512_test_epi16_mask(hi, hi) as u64) << 32);
            if let Some(mask) = mask {
                let mv = _mm512_loadu_si512(mask.as_ptr().add(i) as *const _);
                m &= _mm512_test_epi8_mask(mv, mv);
            }
            bits[w] = m;
            w += 1;
            i += 64;
        }
        i
    }

    /// Pixels `u0..u1` of `mark_depth_row` on AVX-512, 16 at a time: the points of
    /// `project`'s AVX-512 body (same arithmetic), the finiteness check and the comparisons of
    /// [`mark_avx512`]. Returns (the first pixel it did not handle, valid pixels seen), or `Err`
    /// of the first pixel whose point is not finite.
    ///
    /// # Safety
    /// The CPU has AVX-512F; the pixels lie in the row (and its mask) and `bits` covers them
    /// from bit `bit0`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn mark_depth_avx512(
        px: &DepthRow<'_>,
        u0: usize,
        u1: usize,
        b: &[f32; 6],
        bits: &mut [u64],
        bit0: usize,
    ) -> Result<(usize, usize), usize> {
        let (vcx, vyf, vifx, vs) = (
            _mm512_set1_ps(px.cx),
            _mm512_set1_ps(px.yf),
            _mm512_set1_ps(px.ifx),
            _mm512_set1_ps(px.inv_s),
        );
        let lanes = _mm512_setr_ps(
            0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
        );
        let exp = _mm512_set1_epi32(0x7f80_0000);
        let bv = b.map(|v| _mm512_set1_ps(v));
        let zero = _mm512_setzero_ps();
        let (dp, mp) = (px.depth.as_ptr(), px.mask.map(|m| m.as_ptr()));
        let mut valid = 0;
        let mut u = u0;
        while u + 16 <= u1 {
            let d = _mm512_cvtepu16_epi32(_mm256_loadu_si256(dp.add(u) as *const _));
            let mut m = _mm512_test_epi32_mask(d, d);
            if let Some(mp) = mp {
                let mv = _mm512_cvtepu8_epi32(_mm_loadu_si128(mp.add(u) as *const _));
                m &= _mm512_test_epi32_mask(mv, mv);
            }
            if m != 0 {
                valid += m.count_ones() as usize;
                let z = _mm512_mul_ps(_mm512_cvtepi32_ps(d), vs);
                let uf = _mm512_add_ps(_mm512_set1_ps(u as f32), lanes);
                let x = _mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(uf, vcx), z), vifx);
                let y = _mm512_mul_ps(vyf, z);
                let bad = |v: __m512| {
                    let e = _mm512_and_si512(_mm512_castps_si512(v), exp);
                    _mm512_mask_cmpeq_epi32_mask(m, e, exp)
                };
                let bad = bad(x) | bad(y) | bad(z);
                if bad != 0 {
                    return Err(u + bad.trailing_zeros() as usize);
                }
                let r2 = _mm512_add_ps(
                    _mm512_add_ps(_mm512_mul_ps(x, x), _mm512_mul_ps(y, y)),
                    _mm512_mul_ps(z, z),
                );
                m &= _mm512_cmp_ps_mask::<_CMP_GT_OQ>(r2, zero);
                m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, bv[0])
                    & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(x, bv[1]);
                m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, bv[2])
                    & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, bv[3]);
                m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, bv[4])
                    & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, bv[5]);
                super::or16(bits, bit0 + (u - u0), m);
            }
            u += 16;
        }
        Ok((u, valid))
    }

    /// `mark_points` on AVX-512: 16 points (three vectors) at a time, deinterleaved by
    /// two permutes per axis; the same comparisons and the same `x·x + y·y + z·z` (no FMA).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn mark_avx512(
        cloud: &[[f32; 3]],
        b: &[f32; 6],
        bits: &mut [u64],
    ) -> Result<(), usize> {
        let full = cloud.len() / 16 * 16;
        let f = cloud.as_ptr() as *const f32;
        // Axis a of point j is float 3j + a: the first permute takes what lies in the first two
        // vectors (indices < 32), the second fills the rest from the third vector.
        let idx = |a: i32| -> (__m512i, __m512i, u16) {
            let mut i1 = [0i32; 16];
            let mut i2 = [0i32; 16];
            let mut from_third = 0u16;
            for j in 0..16 {
                let g = 3 * j as i32 + a;
                if g < 32 {
                    i1[j] = g;
                    i2[j] = j as i32;
                } else {
                    i2[j] = 16 + (g - 32);
                    from_third |= 1 << j;
                }
            }
            (
                _mm512_loadu_si512(i1.as_ptr() as *const _),
                _mm512_loadu_si512(i2.as_ptr() as *const _),
                from_third,
            )
        };
        let (x1, x2, _) = idx(0);
        let (y1, y2, _) = idx(1);
        let (z1, z2, _) = idx(2);
        let exp = _mm512_set1_epi32(0x7f80_0000);
        let bv = b.map(|v| _mm512_set1_ps(v));
        let zero = _mm512_setzero_ps();
        let mut k = 0;
        while k < full {
            let a0 = _mm512_loadu_ps(f.add(3 * k));
            let a1 = _mm512_loadu_ps(f.add(3 * k + 16));
            let a2 = _mm512_loadu_ps(f.add(3 * k + 32));
            // Not finite: all exponent bits set.
            let bad = |v: __m512| {
                let e = _mm512_and_si512(_mm512_castps_si512(v), exp);
                _mm512_cmpeq_epi32_mask(e, exp)
            };
            if (bad(a0) | bad(a1) | bad(a2)) != 0 {
                let i = cloud[k..k + 16]
                    .iter()
                    .position(|p| !super::finite(p))
                    .unwrap_or(0);
                return Err(k + i);
            }
            let x = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, x1, a1), x2, a2);
            let y = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, y1, a1), y2, a2);
            let z = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, z1, a1), z2, a2);
            let r2 = _mm512_add_ps(
                _mm512_add_ps(_mm512_mul_ps(x, x), _mm512_mul_ps(y, y)),
                _mm512_mul_ps(z, z),
            );
            let mut m = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(r2, zero);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, bv[0])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(x, bv[1]);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, bv[2])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, bv[3]);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, bv[4])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, bv[5]);
            bits[k / 64] |= (m as u64) << (k % 64);
            k += 16;
        }
        for (j, p) in cloud[full..].iter().enumerate() {
            let k = full + j;
            if !super::finite(p) {
                return Err(k);
            }
            bits[k / 64] |= (super::keep(p, b) as u64) << (k % 64);
        }
        Ok(())
    }
}
