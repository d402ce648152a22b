//! The cylinder query of the grouping (family `cylinder`): for each seed, the first `nsample`
//! points inside a cylinder along its approach axis, AVX-512 (16 points a step) or portable;
//! both test each point with the same IEEE operations in the same order (no FMA).

use super::Simd;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// A cylinder in the gripper frame (x = approach axis): kept if `y² + z² < radius²` and
/// `hmin < x < hmax`; `nsample` slots per centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    pub radius: f32,
    pub hmin: f32,
    pub hmax: f32,
    pub nsample: usize,
}

/// Fills `idx` (`[centres, nsample]`, indices into `points`) like the CUDA kernel
/// `query_cylinder_point_kernel`: for centre `c` with row-major rotation `R`, `d = Rᵀ(p − c)`,
/// keep `p` if `d.y² + d.z² < r²` and `hmin < d.x < hmax`; the first hit fills every slot, a
/// centre without any hit gets index 0. At [`Simd::active`].
pub fn query(
    shape: &Shape,
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    rots: &[[f32; 9]],
    idx: &mut [u32],
) {
    query_on(Simd::active(), shape, points, centres, rots, idx)
}

/// [`query`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn query_on(
    simd: Simd,
    shape: &Shape,
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    rots: &[[f32; 9]],
    idx: &mut [u32],
) {
    simd.check();
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            // SAFETY: the CPU has the feature (checked).
            return unsafe { shape.query_avx512(points, centres, rots, idx) };
        }
    }
    shape.query_scalar(points, centres, rots, idx)
}

/// The body that runs [`query`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    super::rows::avx512_or_portable(simd)
}

impl Shape {
    /// [`query`] one point at a time (the reference of the vector path).
    fn query_scalar(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        rots: &[[f32; 9]],
        idx: &mut [u32],
    ) {
        let ns = self.nsample;
        for ((c, r), slots) in centres.iter().zip(rots).zip(idx.chunks_exact_mut(ns)) {
            slots.fill(0);
            let mut cnt = 0;
            for (k, p) in points.iter().enumerate() {
                if self.inside(c, r, p) && Self::keep(slots, &mut cnt, k) {
                    break;
                }
            }
        }
    }

    /// Whether `p` lies in the cylinder of centre `c` and rotation `r` (the CUDA kernel's test).
    #[inline(always)]
    fn inside(&self, c: &[f32; 3], r: &[f32; 9], p: &[f32; 3]) -> bool {
        let r2 = self.radius * self.radius;
        let (x, y, z) = (p[0] - c[0], p[1] - c[1], p[2] - c[2]);
        let x_rot = r[0] * x + r[3] * y + r[6] * z;
        let y_rot = r[1] * x + r[4] * y + r[7] * z;
        let z_rot = r[2] * x + r[5] * y + r[8] * z;
        y_rot * y_rot + z_rot * z_rot < r2 && x_rot > self.hmin && x_rot < self.hmax
    }

    /// Records hit `k` in `slots` (the first hit fills them all); true once they are full.
    #[inline(always)]
    fn keep(slots: &mut [u32], cnt: &mut usize, k: usize) -> bool {
        if *cnt == 0 {
            slots.fill(k as u32);
        }
        slots[*cnt] = k as u32;
        *cnt += 1;
        *cnt == slots.len()
    }

    /// [`Self::query_scalar`] 16 points a step: the points' coordinates deinterleaved from
    /// three loads by two-source permutes, the test in the same IEEE operations in the same
    /// order (no FMA; ordered compares are false for NaN, as the scalar `<`/`>`), the hits of
    /// the step taken in index order from the mask. The last < 16 points go the scalar way.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn query_avx512(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        rots: &[[f32; 9]],
        idx: &mut [u32],
    ) {
        let ns = self.nsample;
        let n = points.len();
        let full = n / 16 * 16;
        let base = points.as_ptr() as *const f32;
        // Lane j of the first permute takes element 3j + a of (v0, v1) (j < 11 − (a == 2)); the
        // second keeps those lanes and takes the rest, 3j + a − 32, from v2 (index 16 + that).
        let perm = |a: i32| {
            let first: [i32; 16] = std::array::from_fn(|j| (3 * j as i32 + a).min(31));
            let second: [i32; 16] = std::array::from_fn(|j| {
                let e = 3 * j as i32 + a;
                if e < 32 {
                    j as i32
                } else {
                    16 + e - 32
                }
            });
            (
                _mm512_loadu_si512(first.as_ptr() as *const _),
                _mm512_loadu_si512(second.as_ptr() as *const _),
            )
        };
        let (px0, px1) = perm(0);
        let (py0, py1) = perm(1);
        let (pz0, pz1) = perm(2);
        let r2 = _mm512_set1_ps(self.radius * self.radius);
        let (hmin, hmax) = (_mm512_set1_ps(self.hmin), _mm512_set1_ps(self.hmax));
        for ((c, r), slots) in centres.iter().zip(rots).zip(idx.chunks_exact_mut(ns)) {
            slots.fill(0);
            let mut cnt = 0;
            let cv = c.map(|v| _mm512_set1_ps(v));
            let rv = r.map(|v| _mm512_set1_ps(v));
            let mut k0 = 0;
            let mut done = false;
            while k0 < full && !done {
                let p = base.add(3 * k0);
                let (v0, v1, v2) = (
                    _mm512_loadu_ps(p),
                    _mm512_loadu_ps(p.add(16)),
                    _mm512_loadu_ps(p.add(32)),
                );
                let de = |a: __m512i, b: __m512i| {
                    _mm512_permutex2var_ps(_mm512_permutex2var_ps(v0, a, v1), b, v2)
                };
                let x = _mm512_sub_ps(de(px0, px1), cv[0]);
                let y = _mm512_sub_ps(de(py0, py1), cv[1]);
                let z = _mm512_sub_ps(de(pz0, pz1), cv[2]);
                let rot = |a: usize, b: usize, c: usize| {
                    _mm512_add_ps(
                        _mm512_add_ps(_mm512_mul_ps(rv[a], x), _mm512_mul_ps(rv[b], y)),
                        _mm512_mul_ps(rv[c], z),
                    )
                };
                let (xr, yr, zr) = (rot(0, 3, 6), rot(1, 4, 7), rot(2, 5, 8));
                let d2 = _mm512_add_ps(_mm512_mul_ps(yr, yr), _mm512_mul_ps(zr, zr));
                let mut hits = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d2, r2)
                    & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(xr, hmin)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(xr, hmax);
                while hits != 0 {
                    let k = k0 + hits.trailing_zeros() as usize;
                    hits &= hits - 1;
                    if Self::keep(slots, &mut cnt, k) {
                        done = true;
                        break;
                    }
                }
                k0 += 16;
            }
            if !done {
                for (k, p) in points.iter().enumerate().skip(full) {
                    if self.inside(c, r, p) && Self::keep(slots, &mut cnt, k) {
                        break;
                    }
                }
            }
        }
    }
}
