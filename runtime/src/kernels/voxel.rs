//! Voxel coordinates of a cloud (family `voxel`): `floor(p / s)` per axis and the box of
//! the coordinates, AVX-512 or portable.

use super::Simd;

/// Writes `out[i] = floor(points[i] / voxel_size)` (per axis, as `i32`) and widens `lo`/`hi`
/// to the box of the coordinates, up to the first point with an axis that is NaN or whose
/// floor exceeds `limit` in magnitude; returns how many points were done (`points.len()` when
/// all are in range). `out` holds at least `points.len()` rows.
pub fn point_coords(
    points: &[[f32; 3]],
    voxel_size: f32,
    limit: f32,
    out: &mut [[i32; 3]],
    lo: &mut [i32; 3],
    hi: &mut [i32; 3],
) -> usize {
    point_coords_on(Simd::active(), points, voxel_size, limit, out, lo, hi)
}

/// [`point_coords`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn point_coords_on(
    simd: Simd,
    points: &[[f32; 3]],
    voxel_size: f32,
    limit: f32,
    out: &mut [[i32; 3]],
    lo: &mut [i32; 3],
    hi: &mut [i32; 3],
) -> usize {
    simd.check();
    assert!(
        out.len() >= points.len(),
        "out holds fewer rows than points"
    );
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))] // set by the x86 bodies only
    let mut first = 0;
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            // SAFETY: the CPU has the feature (checked); `out` holds a row per point.
            first = unsafe { x86::coords_avx512(points, voxel_size, limit, out, lo, hi) };
        }
    }
    first
        + portable(
            &points[first..],
            voxel_size,
            limit,
            &mut out[first..],
            lo,
            hi,
        )
}

/// The body that runs [`point_coords`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    super::rows::avx512_or_portable(simd)
}

/// [`point_coords`] one point at a time.
fn portable(
    points: &[[f32; 3]],
    voxel_size: f32,
    limit: f32,
    out: &mut [[i32; 3]],
    lo: &mut [i32; 3],
    hi: &mut [i32; 3],
) -> usize {
    for (i, (p, o)) in points.iter().zip(out.iter_mut()).enumerate() {
        let mut c = [0i32; 3];
        for a in 0..3 {
            let v = (p[a] / voxel_size).floor();
            // Also rejects NaN.
            if v.is_nan() || v.abs() > limit {
                return i;
            }
            c[a] = v as i32;
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
        *o = c;
    }
    points.len()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// The first loop of `Voxelizer::voxelize` on AVX-512, 16 points a step: `floor(p / s)` per
    /// axis (the same division, an exact floor), the box's corners. Stops before the first group
    /// holding a point that is out of range (the scalar loop then finds and reports it). Returns
    /// the points done.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `out` holds `points.len()` rows.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn coords_avx512(
        points: &[[f32; 3]],
        voxel_size: f32,
        limit: f32,
        out: &mut [[i32; 3]],
        lo: &mut [i32; 3],
        hi: &mut [i32; 3],
    ) -> usize {
        // Float 3j + a is axis a of point j: `gather[a]` picks axis a of the 16 points from the
        // 48 floats (first two vectors, then the third); `scatter[q]` builds output vector q.
        let mut gi = [[0i32; 16]; 3];
        let mut gj = [[0i32; 16]; 3];
        for a in 0..3 {
            for j in 0..16 {
                let g = 3 * j as i32 + a as i32;
                if g < 32 {
                    gi[a][j] = g;
                    gj[a][j] = j as i32;
                } else {
                    gj[a][j] = 16 + (g - 32);
                }
            }
        }
        let mut si = [[0i32; 16]; 3];
        let mut sj = [[0i32; 16]; 3];
        for q in 0..3 {
            for l in 0..16 {
                let g = 16 * q + l;
                let (j, a) = ((g / 3) as i32, g % 3);
                si[q][l] = if a == 1 { 16 + j } else { j };
                sj[q][l] = if a == 2 { 16 + j } else { l as i32 };
            }
        }
        let ld = |v: &[i32; 16]| _mm512_loadu_si512(v.as_ptr() as *const _);
        let (g1, g2) = (
            [ld(&gi[0]), ld(&gi[1]), ld(&gi[2])],
            [ld(&gj[0]), ld(&gj[1]), ld(&gj[2])],
        );
        let (s1, s2) = (
            [ld(&si[0]), ld(&si[1]), ld(&si[2])],
            [ld(&sj[0]), ld(&sj[1]), ld(&sj[2])],
        );
        let vs = _mm512_set1_ps(voxel_size);
        let lim = _mm512_set1_ps(limit);
        let (mut vlo, mut vhi) = (
            [_mm512_set1_epi32(i32::MAX); 3],
            [_mm512_set1_epi32(i32::MIN); 3],
        );
        let f = points.as_ptr() as *const f32;
        let o = out.as_mut_ptr() as *mut i32;
        let full = points.len() / 16 * 16;
        let mut k = 0;
        while k < full {
            let v = [
                _mm512_loadu_ps(f.add(3 * k)),
                _mm512_loadu_ps(f.add(3 * k + 16)),
                _mm512_loadu_ps(f.add(3 * k + 32)),
            ];
            let mut c = [_mm512_setzero_si512(); 3];
            let mut bad = 0u16;
            for a in 0..3 {
                let x =
                    _mm512_permutex2var_ps(_mm512_permutex2var_ps(v[0], g1[a], v[1]), g2[a], v[2]);
                let fl = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(
                    _mm512_div_ps(x, vs),
                );
                // NaN or |v| > lim (unordered compares true for NaN).
                bad |= _mm512_cmp_ps_mask::<_CMP_NLE_UQ>(_mm512_abs_ps(fl), lim);
                c[a] = _mm512_cvttps_epi32(fl);
            }
            if bad != 0 {
                break;
            }
            for a in 0..3 {
                vlo[a] = _mm512_min_epi32(vlo[a], c[a]);
                vhi[a] = _mm512_max_epi32(vhi[a], c[a]);
            }
            let (x, y, z) = (
                _mm512_castsi512_ps(c[0]),
                _mm512_castsi512_ps(c[1]),
                _mm512_castsi512_ps(c[2]),
            );
            for q in 0..3 {
                let w = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, s1[q], y), s2[q], z);
                _mm512_storeu_ps(o.add(3 * k + 16 * q) as *mut f32, w);
            }
            k += 16;
        }
        for a in 0..3 {
            lo[a] = lo[a].min(_mm512_reduce_min_epi32(vlo[a]));
            hi[a] = hi[a].max(_mm512_reduce_max_epi32(vhi[a]));
        }
        k
    }
}
