//! The two steps of furthest point sampling over blocks of candidates (family `fps`, see
//! `crate::fps` for the layout): lowering every reachable block's distances to a new pick, and
//! finding the pick, AVX-512, AVX2 (the portable step compiled for it) or portable. Every level
//! computes the same distances with the same f32 operations (no FMA), so the picks are the same.

use super::Simd;

/// Points per block (two AVX-512 vectors).
pub const BLOCK: usize = 32;
/// Blocks are tested 16 at a time: the block arrays are padded to a multiple of this.
pub const BLOCK_LANES: usize = 16;

/// The sampler's blocks: candidate coordinates per axis in block order, their min squared
/// distances `d` (−1: skipped or padding), candidate positions, and per block the bounding box,
/// the largest `d` and the portable step's lower-bound scratch `lb`. `bmax.len()` blocks, a
/// multiple of [`BLOCK_LANES`]; the point arrays hold `BLOCK` slots per block.
pub struct Blocks<'a> {
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub z: &'a [f32],
    pub d: &'a mut [f32],
    pub orig: &'a [u32],
    pub lo: [&'a [f32]; 3],
    pub hi: [&'a [f32]; 3],
    pub bmax: &'a mut [f32],
    pub lb: &'a mut [f32],
}

/// Lowers the distances to the pick `c` in every block it can reach and returns the largest
/// distance left (−1 when every candidate is skipped), at [`Simd::active`].
pub fn update(b: &mut Blocks<'_>, c: [f32; 3]) -> f32 {
    update_on(Simd::active(), b, c)
}

/// [`update`] at level `simd`; panics if the CPU lacks it.
pub fn update_on(simd: Simd, b: &mut Blocks<'_>, c: [f32; 3]) -> f32 {
    simd.check();
    b.check();
    match simd {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has the feature (checked); the sizes were checked.
        Simd::Avx512 => unsafe { b.update_avx512(c) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Simd::Avx2 => unsafe { b.update_avx2(c) },
        _ => b.update(c),
    }
}

/// The candidate position of the pick after an [`update`] whose largest distance is `best`:
/// the smallest position among the slots holding `best` (0 when every candidate is skipped),
/// at [`Simd::active`].
pub fn argmax(b: &Blocks<'_>, best: f32) -> usize {
    argmax_on(Simd::active(), b, best)
}

/// [`argmax`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn argmax_on(simd: Simd, b: &Blocks<'_>, best: f32) -> usize {
    simd.check();
    b.check();
    match simd {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has the feature (checked); the sizes were checked.
        Simd::Avx512 => unsafe { b.argmax_avx512(best) },
        _ => b.argmax(best),
    }
}

/// The body that runs the `fps` family at level `simd` (AVX2: the update step; the pick is
/// portable there).
pub(crate) fn path(simd: Simd) -> &'static str {
    simd.name()
}

impl Blocks<'_> {
    /// Panics unless the arrays hold the blocks (the vector steps read them through pointers).
    fn check(&self) {
        let nb = self.bmax.len();
        let slots = nb * BLOCK;
        assert!(
            nb.is_multiple_of(BLOCK_LANES),
            "blocks not padded to BLOCK_LANES"
        );
        assert!(self.lb.len() >= nb, "lb holds fewer than the blocks");
        for v in [self.x, self.y, self.z, &*self.d] {
            assert!(v.len() >= slots, "a point array holds fewer than the slots");
        }
        assert!(self.orig.len() >= slots, "orig holds fewer than the slots");
        for v in self.lo.iter().chain(&self.hi) {
            assert!(v.len() >= nb, "a box array holds fewer than the blocks");
        }
    }

    /// The candidate position of the pick after an update whose largest distance is `best`:
    /// the smallest position among the slots holding `best` (0 when every candidate is skipped).
    fn argmax(&self, best: f32) -> usize {
        if best < 0.0 {
            return 0;
        }
        let mut pick = u32::MAX;
        for (b, _) in self.bmax.iter().enumerate().filter(|(_, &m)| m == best) {
            let r = b * BLOCK..(b + 1) * BLOCK;
            for (&d, &o) in self.d[r.clone()].iter().zip(&self.orig[r]) {
                if d == best && o < pick {
                    pick = o;
                }
            }
        }
        pick as usize
    }

    /// One FPS step without SIMD intrinsics: lowers the distances to the pick `c` in every
    /// block it can reach and returns the largest distance left (−1 when every candidate is
    /// skipped). The box bounds of all blocks are computed first, in a loop that vectorises.
    #[inline(always)]
    fn update(&mut self, c: [f32; 3]) -> f32 {
        let nb = self.bmax.len();
        let lbv = &mut self.lb[..nb];
        let ([lx, ly, lz], [hx, hy, hz]) = (&self.lo, &self.hi);
        let (lx, ly, lz, hx, hy, hz) = (
            &lx[..nb],
            &ly[..nb],
            &lz[..nb],
            &hx[..nb],
            &hy[..nb],
            &hz[..nb],
        );
        let gap = |l: f32, h: f32, c: f32| {
            let (l, h) = (l - c, c - h);
            let g = if l > h { l } else { h };
            if g > 0.0 {
                g
            } else {
                0.0
            }
        };
        for (b, lb) in lbv.iter_mut().enumerate() {
            let (gx, gy, gz) = (
                gap(lx[b], hx[b], c[0]),
                gap(ly[b], hy[b], c[1]),
                gap(lz[b], hz[b], c[2]),
            );
            *lb = gx * gx + gy * gy + gz * gz;
        }
        let mut best = -1f32;
        for (b, &lb) in lbv.iter().enumerate() {
            if lb < self.bmax[b] {
                let r = b * BLOCK..(b + 1) * BLOCK;
                let (x, y, z) = (&self.x[r.clone()], &self.y[r.clone()], &self.z[r.clone()]);
                let d = &mut self.d[r];
                let mut m = [-1f32; 16];
                for k0 in (0..BLOCK).step_by(16) {
                    for (l, ml) in m.iter_mut().enumerate() {
                        let k = k0 + l;
                        let (dx, dy, dz) = (x[k] - c[0], y[k] - c[1], z[k] - c[2]);
                        let dk = dx * dx + dy * dy + dz * dz;
                        let d2 = if dk < d[k] { dk } else { d[k] };
                        d[k] = d2;
                        *ml = if d2 > *ml { d2 } else { *ml };
                    }
                }
                self.bmax[b] = m.iter().fold(-1f32, |a, &v| if v > a { v } else { a });
            }
            best = if self.bmax[b] > best {
                self.bmax[b]
            } else {
                best
            };
        }
        best
    }

    /// [`update`](Self::update) compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn update_avx2(&mut self, c: [f32; 3]) -> f32 {
        // The portable step compiled for AVX2 (no FMA contraction happens without `mul_add`).
        self.update(c)
    }

    /// [`update`](Self::update) on AVX-512: 16 blocks' boxes tested at once, a block's 32
    /// points in two vectors.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn update_avx512(&mut self, c: [f32; 3]) -> f32 {
        use std::arch::x86_64::*;
        let (cx, cy, cz) = (
            _mm512_set1_ps(c[0]),
            _mm512_set1_ps(c[1]),
            _mm512_set1_ps(c[2]),
        );
        let zero = _mm512_setzero_ps();
        let nb = self.bmax.len();
        debug_assert!(nb.is_multiple_of(BLOCK_LANES) && self.d.len() >= nb * BLOCK);
        let (xp, yp, zp, dp) = (
            self.x.as_ptr(),
            self.y.as_ptr(),
            self.z.as_ptr(),
            self.d.as_mut_ptr(),
        );
        let bp = self.bmax.as_mut_ptr();
        let mut best = _mm512_set1_ps(-1.0);
        let gap = |lo: *const f32, hi: *const f32, c: __m512| {
            let l = _mm512_sub_ps(_mm512_loadu_ps(lo), c);
            let h = _mm512_sub_ps(c, _mm512_loadu_ps(hi));
            _mm512_max_ps(_mm512_max_ps(l, h), zero)
        };
        let mut b0 = 0;
        while b0 < nb {
            let gx = gap(self.lo[0].as_ptr().add(b0), self.hi[0].as_ptr().add(b0), cx);
            let gy = gap(self.lo[1].as_ptr().add(b0), self.hi[1].as_ptr().add(b0), cy);
            let gz = gap(self.lo[2].as_ptr().add(b0), self.hi[2].as_ptr().add(b0), cz);
            let lb = _mm512_add_ps(
                _mm512_add_ps(_mm512_mul_ps(gx, gx), _mm512_mul_ps(gy, gy)),
                _mm512_mul_ps(gz, gz),
            );
            let mut reach = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(lb, _mm512_loadu_ps(bp.add(b0)));
            while reach != 0 {
                let b = b0 + reach.trailing_zeros() as usize;
                reach &= reach - 1;
                let mut m = _mm512_set1_ps(-1.0);
                for s in (b * BLOCK..(b + 1) * BLOCK).step_by(16) {
                    let dx = _mm512_sub_ps(_mm512_loadu_ps(xp.add(s)), cx);
                    let dy = _mm512_sub_ps(_mm512_loadu_ps(yp.add(s)), cy);
                    let dz = _mm512_sub_ps(_mm512_loadu_ps(zp.add(s)), cz);
                    let dk = _mm512_add_ps(
                        _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
                        _mm512_mul_ps(dz, dz),
                    );
                    // min_ps(a, b) is `a < b ? a : b`, the kernel's `min`.
                    let d2 = _mm512_min_ps(dk, _mm512_loadu_ps(dp.add(s)));
                    _mm512_storeu_ps(dp.add(s), d2);
                    m = _mm512_max_ps(m, d2);
                }
                *bp.add(b) = _mm512_reduce_max_ps(m);
            }
            best = _mm512_max_ps(best, _mm512_loadu_ps(bp.add(b0)));
            b0 += BLOCK_LANES;
        }
        _mm512_reduce_max_ps(best)
    }

    /// [`argmax`](Self::argmax) on AVX-512.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn argmax_avx512(&self, best: f32) -> usize {
        use std::arch::x86_64::*;
        if best < 0.0 {
            return 0;
        }
        let bv = _mm512_set1_ps(best);
        let (bp, dp) = (self.bmax.as_ptr(), self.d.as_ptr());
        let mut pick = u32::MAX;
        for b0 in (0..self.bmax.len()).step_by(BLOCK_LANES) {
            let mut hit = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_loadu_ps(bp.add(b0)), bv);
            while hit != 0 {
                let b = b0 + hit.trailing_zeros() as usize;
                hit &= hit - 1;
                for s in (b * BLOCK..(b + 1) * BLOCK).step_by(16) {
                    let mut eq = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_loadu_ps(dp.add(s)), bv);
                    while eq != 0 {
                        pick = pick.min(self.orig[s + eq.trailing_zeros() as usize]);
                        eq &= eq - 1;
                    }
                }
            }
        }
        pick as usize
    }
}
