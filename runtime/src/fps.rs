//! Furthest point sampling of the seeds, exactly as `furthest_point_sampling_kernel`
//! (`libs/pointnet2/_ext_src/src/sampling_gpu.cu`) computes it, run serially:
//! - the first pick is index 0 of the candidate subset (the input order is already random);
//! - every candidate's min distance starts at 1e10, distances are squared Euclidean in f32,
//!   summed as `dx² + dy² + dz²`;
//! - candidates with `|p|² <= 1e-3` are skipped (never picked after the first, never updated);
//! - each pick is the candidate with the largest min distance, the first index on ties;
//! - with fewer usable candidates than `m` it still returns `m` indices: once every candidate is
//!   picked all distances are 0 and the first usable candidate is repeated, as the kernel does.
//!
//! The reference crashes on an empty candidate set; here it returns zero seeds.

/// Most seeds any preset samples (the paper's 1024).
pub const MAX_SEEDS: usize = 1024;

/// Seed indices into the point array (not into the candidate list).
pub type Seeds = heapless::Vec<u32, MAX_SEEDS>;

/// Scratch of the sampler, allocated once for `max_points` candidates.
#[derive(Debug, Clone)]
pub struct Fps {
    /// Candidate coordinates, gathered contiguously.
    xyz: Vec<[f32; 3]>,
    /// Min squared distance of each candidate to the picked set.
    dist: Vec<f32>,
}

impl Fps {
    pub fn new(max_points: usize) -> Self {
        Fps {
            xyz: Vec::with_capacity(max_points),
            dist: Vec::with_capacity(max_points),
        }
    }

    /// Largest candidate count this sampler takes without reallocating.
    pub fn capacity(&self) -> usize {
        self.xyz.capacity()
    }

    /// Samples `min(m, MAX_SEEDS)` seeds among `points[candidates[..]]` into `out` (cleared first).
    /// Candidates beyond the capacity are ignored (the caller subsamples; nothing reallocates).
    pub fn sample(&mut self, points: &[[f32; 3]], candidates: &[u32], m: usize, out: &mut Seeds) {
        out.clear();
        let n = candidates.len().min(self.capacity());
        if n == 0 || m == 0 {
            return;
        }
        self.xyz.clear();
        self.xyz
            .extend(candidates[..n].iter().map(|&i| points[i as usize]));
        self.dist.clear();
        self.dist.resize(n, 1e10);

        let mut old = 0usize;
        // `out` has room for MAX_SEEDS, so the pushes below cannot fail.
        let _ = out.push(candidates[0]);
        for _ in 1..m.min(MAX_SEEDS) {
            let [x1, y1, z1] = self.xyz[old];
            let mut best = -1f32;
            let mut besti = 0usize;
            for (k, (p, d)) in self.xyz.iter().zip(self.dist.iter_mut()).enumerate() {
                let [x2, y2, z2] = *p;
                if x2 * x2 + y2 * y2 + z2 * z2 <= 1e-3 {
                    continue;
                }
                let dk = (x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1) + (z2 - z1) * (z2 - z1);
                let d2 = dk.min(*d);
                *d = d2;
                if d2 > best {
                    best = d2;
                    besti = k;
                }
            }
            old = besti;
            let _ = out.push(candidates[old]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(n: usize) -> Vec<u32> {
        (0..n as u32).collect()
    }

    #[test]
    fn empty_candidates_give_no_seeds() {
        let mut f = Fps::new(10);
        let mut out = Seeds::new();
        f.sample(&[[1.0, 0.0, 0.0]], &[], 4, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn picks_furthest_first_index_on_ties() {
        // 0 at x=1; 1 and 2 equally far (x=3, x=-1): first index wins; then 3 (x=1.5) is nearest.
        let p = [
            [1.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [1.5, 0.0, 0.0],
        ];
        let mut f = Fps::new(4);
        let mut out = Seeds::new();
        f.sample(&p, &all(4), 4, &mut out);
        assert_eq!(out.as_slice(), &[0, 1, 2, 3]);
    }

    #[test]
    fn fewer_candidates_than_seeds_repeat_like_the_kernel() {
        // Point 1 is at the origin (skipped); candidates map to point indices.
        let p = [
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
        ];
        let mut f = Fps::new(4);
        let mut out = Seeds::new();
        f.sample(&p, &[3, 1, 2, 0], 6, &mut out);
        // Start at candidate 0 (point 3); furthest is point 2 (d²=2) before point 0 (d²=1);
        // then point 0; then every distance is 0 and the first usable candidate (point 3) repeats.
        assert_eq!(out.as_slice(), &[3, 2, 0, 3, 3, 3]);
    }

    #[test]
    fn a_single_candidate_is_repeated() {
        let mut f = Fps::new(1);
        let mut out = Seeds::new();
        f.sample(&[[0.5, 0.5, 0.5]], &[0], 3, &mut out);
        assert_eq!(out.as_slice(), &[0, 0, 0]);
    }
}
