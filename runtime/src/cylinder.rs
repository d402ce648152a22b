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
        crate::kernels::cylinder::query(&self.shape(), points, centres, rots, idx)
    }

    /// The cylinder as the query kernels take it.
    pub(crate) fn shape(&self) -> crate::kernels::cylinder::Shape {
        crate::kernels::cylinder::Shape {
            radius: self.radius,
            hmin: self.hmin,
            hmax: self.hmax,
            nsample: self.nsample,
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

    /// Every vector level gives the portable lists on clouds of every length 0..70 and 1000 (tails,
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
            use crate::kernels::{cylinder::query_on, Simd};
            query_on(Simd::Portable, &c.shape(), &pts, &centres, &rots, &mut want);
            for simd in Simd::available() {
                query_on(simd, &c.shape(), &pts, &centres, &rots, &mut got);
                assert_eq!(got, want, "{n} points over {w} m, {simd:?}");
            }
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
