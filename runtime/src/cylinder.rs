//! Cylinder grouping (`CylinderQueryAndGroup` with `query_cylinder_point_kernel`,
//! `libs/pointnet2`): for each seed, the first `nsample` seeds inside a cylinder along its
//! approach axis, and their coordinates in that seed's gripper frame.
//!
//! The candidates are the seeds themselves (EconomicGrasp groups seeds with seeds). The query
//! scans candidates in index order; on the first hit all slots are filled with it, so short lists
//! end padded with the first hit (the centre always hits itself, so every list has one).

use crate::model_format::ArchConfig;

/// Cylinder size in metres, in the gripper frame (x = approach axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    pub radius: f32,
    /// Kept if `hmin < x < hmax` along the approach axis.
    pub hmin: f32,
    pub hmax: f32,
    /// Samples per seed.
    pub nsample: usize,
}

impl Cylinder {
    pub fn from_arch(cfg: &ArchConfig) -> Self {
        Cylinder {
            radius: cfg.cylinder_radius,
            hmin: cfg.cylinder_hmin,
            hmax: cfg.cylinder_hmax,
            nsample: cfg.cylinder_samples,
        }
    }

    /// Fills `idx` (`[centres, nsample]`, indices into `points`) like the CUDA kernel: for centre
    /// `c` with row-major rotation `R`, `d = Rᵀ(p − c)`, keep `p` if `d.y² + d.z² < r²` and
    /// `hmin < d.x < hmax`. A centre without any hit gets index 0 (the reference's zeroed buffer).
    pub fn query(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        rots: &[[f32; 9]],
        idx: &mut [u32],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the feature.
                return unsafe { self.query_avx512(points, centres, rots, idx) };
            }
        }
        self.query_scalar(points, centres, rots, idx)
    }

    /// [`Self::query`] one point at a time (the reference of the vector path).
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
        use std::arch::x86_64::*;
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

    /// Grouped local coordinates `[centres, nsample, 3]`: `(p − c) / r`, then as a row vector
    /// times `R` (i.e. `Rᵀ d`), the gripper frame of the seed (`normalize_xyz`, `rotate_xyz`).
    pub fn local_xyz(
        &self,
        points: &[[f32; 3]],
        centres: &[[f32; 3]],
        rots: &[[f32; 9]],
        idx: &[u32],
        out: &mut [f32],
    ) {
        let ns = self.nsample;
        let rows = out.chunks_exact_mut(3 * ns);
        for (((c, r), slots), o) in centres.iter().zip(rots).zip(idx.chunks_exact(ns)).zip(rows) {
            for (&k, v) in slots.iter().zip(o.chunks_exact_mut(3)) {
                let p = points[k as usize];
                let d = [
                    (p[0] - c[0]) / self.radius,
                    (p[1] - c[1]) / self.radius,
                    (p[2] - c[2]) / self.radius,
                ];
                for (j, vj) in v.iter_mut().enumerate() {
                    *vj = d[0] * r[j] + d[1] * r[3 + j] + d[2] * r[6 + j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

    fn paper() -> Cylinder {
        Cylinder::from_arch(&ArchConfig::paper())
    }

    #[test]
    fn short_lists_are_padded_with_the_first_hit() {
        // With R = I the cylinder axis is x: keep -0.02 < dx < 0.04 and dy² + dz² < 0.05².
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],    // far away
            [0.03, 0.01, 0.0],  // hit
            [-0.03, 0.0, 0.0],  // behind hmin
            [0.01, 0.0, 0.049], // hit (just inside the radius)
        ];
        let c = paper();
        let mut idx = [9u32; 16];
        c.query(&pts, &[pts[1]], &[ID], &mut idx);
        assert_eq!(idx, [1; 16]);
        c.query(&pts, &[pts[0]], &[ID], &mut idx);
        let mut want = [0u32; 16];
        want[1] = 2;
        want[2] = 4;
        assert_eq!(idx, want);
    }

    /// The vector path gives the scalar lists on clouds of every length 0..70 and 1000 (tails,
    /// a full list in mid-step, lists that never fill), with NaN and infinite points.
    #[test]
    fn query_paths_agree() {
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut u = || rng.unit_f64() as f32;
        for (n, w) in (0..70).map(|n| (n, 0.1)).chain([(1000, 0.1), (1000, 1.0)]) {
            let mut pts: Vec<[f32; 3]> = (0..n)
                .map(|_| [w * (u() - 0.5), w * (u() - 0.5), w * (u() - 0.5)])
                .collect();
            if n > 5 {
                pts[3] = [f32::NAN, 0.0, 0.0];
                pts[n / 2] = [0.0, f32::INFINITY, 0.0];
                pts[n - 1][2] = -0.0;
            }
            let c = paper();
            let centres: Vec<[f32; 3]> = pts.iter().take(9).copied().chain([[0.0; 3]]).collect();
            let rots: Vec<[f32; 9]> = (0..centres.len())
                .map(|i| crate::views::view_rotation(i * 31 % 300, 0.0))
                .collect();
            let mut want = vec![7u32; centres.len() * 16];
            let mut got = want.clone();
            c.query_scalar(&pts, &centres, &rots, &mut want);
            c.query(&pts, &centres, &rots, &mut got);
            assert_eq!(got, want, "{n} points over {w} m");
        }
    }

    #[test]
    fn only_the_first_nsample_hits_are_kept() {
        let pts: Vec<[f32; 3]> = (0..40).map(|i| [0.0, 0.0, i as f32 * 1e-4]).collect();
        let mut idx = [0u32; 16];
        paper().query(&pts, &[pts[20]], &[ID], &mut idx);
        assert_eq!(idx.to_vec(), (0..16).collect::<Vec<u32>>());
    }

    #[test]
    fn local_coordinates_are_in_the_gripper_frame() {
        // R's columns are the gripper axes; approach along camera z: x_g = z, y_g = y, z_g = -x.
        let r = [0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0];
        let pts = [[0.1, 0.2, 0.3], [0.1, 0.21, 0.33]];
        let c = paper();
        let mut idx = [0u32; 16];
        c.query(&pts, &[pts[0]], &[r], &mut idx);
        assert_eq!(&idx[..3], &[0, 1, 0]);
        let mut out = [0f32; 48];
        c.local_xyz(&pts, &[pts[0]], &[r], &idx, &mut out);
        let want = [0.6, 0.2, 0.0];
        for (a, b) in out[3..6].iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{:?}", &out[3..6]);
        }
        assert_eq!(&out[..3], &[0.0, 0.0, 0.0]);
    }
}
