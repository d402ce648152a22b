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
//!
//! Work is cut by blocks (as bucket-based FPS does): the candidates are put in Morton order and
//! cut into blocks of [`BLOCK`] points with their bounding box and largest min distance. A new
//! pick cannot lower any distance of a block whose box is at least that largest distance away
//! (the lower bound is computed with the same f32 operations as the distances, and rounding is
//! monotone, so every point's distance is at least the bound): such a block is skipped whole.
//! The distances, and so the picks, are exactly those of the serial kernel; ties go to the
//! smallest candidate index as there.

use crate::kernels::fps::{Blocks, BLOCK, BLOCK_LANES};
use crate::kernels::Simd;

/// Most seeds any preset samples (the paper's 1024).
pub const MAX_SEEDS: usize = 1024;

/// Seed indices into the point array (not into the candidate list).
pub type Seeds = heapless::Vec<u32, MAX_SEEDS>;

/// Cells per axis of the Morton order (an 18-bit code, sorted in two 9-bit radix passes):
/// about 2 cm on a table-top frame, fine enough for compact blocks.
const CELL_BITS: u32 = 6;
const DIGIT_BITS: u32 = 9;
const RADIX: usize = 1 << DIGIT_BITS;

/// Scratch of the sampler, allocated once for `max_points` candidates.
#[derive(Debug, Clone)]
pub struct Fps {
    cap: usize,
    /// Candidate coordinates in Morton order, per axis, padded to whole blocks.
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// Min squared distance of each slot to the picked set; −1 marks a skipped candidate
    /// (`|p|² <= 1e-3`) or a padding slot: it stays −1 under `min` and never matches a max ≥ 0.
    d: Vec<f32>,
    /// Candidate position of each slot (`u32::MAX` for padding).
    orig: Vec<u32>,
    /// Per block: bounding box of its usable points (empty: +∞/−∞) and its largest `d`.
    lo: [Vec<f32>; 3],
    hi: [Vec<f32>; 3],
    bmax: Vec<f32>,
    /// Per block: the portable step's lower bound of the distance to the pick.
    lb: Vec<f32>,
    /// Usable candidates in candidate order, gathered once: x, y, z and the candidate
    /// position (as f32 bits).
    cand: Vec<[f32; 4]>,
    /// Skipped candidates' positions, in order (they go after the usable ones).
    skipped: Vec<u32>,
    /// Radix sort scratch: Morton codes and ranks, and their second buffers.
    code: Vec<u32>,
    code2: Vec<u32>,
    pos2: Vec<u32>,
    hist: Vec<u32>,
}

impl Fps {
    pub fn new(max_points: usize) -> Self {
        let slots = max_points.div_ceil(BLOCK) * BLOCK;
        let blocks = (slots / BLOCK).div_ceil(BLOCK_LANES) * BLOCK_LANES;
        let v = |n: usize| Vec::with_capacity(n);
        Fps {
            cap: max_points,
            x: v(slots),
            y: v(slots),
            z: v(slots),
            d: v(slots),
            orig: Vec::with_capacity(slots),
            lo: [v(blocks), v(blocks), v(blocks)],
            hi: [v(blocks), v(blocks), v(blocks)],
            bmax: v(blocks),
            lb: vec![0.0; blocks],
            cand: Vec::with_capacity(max_points),
            skipped: Vec::with_capacity(max_points),
            code: Vec::with_capacity(max_points),
            code2: Vec::with_capacity(max_points),
            pos2: Vec::with_capacity(max_points),
            hist: vec![0; 2 * RADIX],
        }
    }

    /// Largest candidate count this sampler takes without reallocating.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Samples `min(m, MAX_SEEDS)` seeds among `points[candidates[..]]` into `out` (cleared first).
    /// Candidates beyond the capacity are ignored (the caller subsamples; nothing reallocates).
    pub fn sample(&mut self, points: &[[f32; 3]], candidates: &[u32], m: usize, out: &mut Seeds) {
        self.sample_on(points, candidates, m, out, Simd::active());
    }

    fn sample_on(
        &mut self,
        points: &[[f32; 3]],
        candidates: &[u32],
        m: usize,
        out: &mut Seeds,
        simd: Simd,
    ) {
        out.clear();
        let n = candidates.len().min(self.capacity());
        if n == 0 || m == 0 {
            return;
        }
        let candidates = &candidates[..n];
        self.layout(points, candidates);
        // `out` has room for MAX_SEEDS, so the pushes below cannot fail.
        let _ = out.push(candidates[0]);
        let mut old = 0usize;
        let mut blocks = Blocks {
            x: &self.x,
            y: &self.y,
            z: &self.z,
            d: &mut self.d,
            orig: &self.orig,
            lo: [self.lo[0].as_slice(), &self.lo[1], &self.lo[2]],
            hi: [self.hi[0].as_slice(), &self.hi[1], &self.hi[2]],
            bmax: &mut self.bmax,
            lb: &mut self.lb,
        };
        for _ in 1..m.min(MAX_SEEDS) {
            let c = points[candidates[old] as usize];
            let best = crate::kernels::fps::update_on(simd, &mut blocks, c);
            old = crate::kernels::fps::argmax_on(simd, &blocks, best);
            let _ = out.push(candidates[old]);
        }
    }

    /// Puts the usable candidates in Morton order of their coordinates, then the skipped ones,
    /// cut into blocks. Skipped and padding slots (distance −1, never updated, never picked)
    /// copy the coordinates of the last usable slot, so every block's box is a plain min/max
    /// (a block with no usable slot has a max of −1 and is never reached).
    fn layout(&mut self, points: &[[f32; 3]], candidates: &[u32]) {
        let n = candidates.len();
        // One gather in candidate order: (x, y, z, candidate position) of the usable ones.
        self.cand.clear();
        self.cand.resize(n, [0.0; 4]);
        self.skipped.clear();
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        let mut usable = 0;
        for (k, &i) in candidates.iter().enumerate() {
            let p = points[i as usize];
            if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= 1e-3 {
                self.skipped.push(k as u32);
                continue;
            }
            for a in 0..3 {
                lo[a] = if p[a] < lo[a] { p[a] } else { lo[a] };
                hi[a] = if p[a] > hi[a] { p[a] } else { hi[a] };
            }
            self.cand[usable] = [p[0], p[1], p[2], f32::from_bits(k as u32)];
            usable += 1;
        }
        let top = (1i32 << CELL_BITS) - 1;
        let scale = [0, 1, 2].map(|a| {
            let s = top as f32 / (hi[a] - lo[a]);
            if s.is_finite() {
                s
            } else {
                0.0
            }
        });
        self.code.clear();
        self.code.resize(usable, 0);
        // `as` saturates (NaN → 0), so any coordinate gives a cell in range.
        let cell =
            |v: f32, a: usize| SPREAD[(((v - lo[a]) * scale[a]) as i32).clamp(0, top) as usize];
        for (c, p) in self.code.iter_mut().zip(&self.cand[..usable]) {
            *c = cell(p[0], 0) | (cell(p[1], 1) << 1) | (cell(p[2], 2) << 2);
        }
        self.radix_sort();

        let slots = n.div_ceil(BLOCK) * BLOCK;
        let blocks = slots / BLOCK;
        let padded = blocks.div_ceil(BLOCK_LANES) * BLOCK_LANES;
        for v in [&mut self.x, &mut self.y, &mut self.z, &mut self.d] {
            v.clear();
            v.resize(padded * BLOCK, 0.0);
        }
        self.orig.clear();
        self.orig.resize(padded * BLOCK, u32::MAX);
        // After the sort `code` holds, per slot, the rank of its candidate among the usable ones.
        let (x, y, z) = (
            &mut self.x[..usable],
            &mut self.y[..usable],
            &mut self.z[..usable],
        );
        let orig = &mut self.orig[..usable];
        for (s, &r) in self.code.iter().enumerate() {
            let p = self.cand[r as usize];
            x[s] = p[0];
            y[s] = p[1];
            z[s] = p[2];
            orig[s] = p[3].to_bits();
        }
        let last = if usable > 0 {
            [self.x[usable - 1], self.y[usable - 1], self.z[usable - 1]]
        } else {
            [0.0; 3]
        };
        self.x[usable..].fill(last[0]);
        self.y[usable..].fill(last[1]);
        self.z[usable..].fill(last[2]);
        self.d[..usable].fill(1e10);
        self.d[usable..].fill(-1.0);
        self.orig[usable..usable + self.skipped.len()].copy_from_slice(&self.skipped);

        for a in 0..3 {
            self.lo[a].clear();
            self.hi[a].clear();
        }
        self.bmax.clear();
        for b in 0..padded {
            let r = b * BLOCK..(b + 1) * BLOCK;
            for (a, v) in [&self.x, &self.y, &self.z].into_iter().enumerate() {
                let v = &v[r.clone()];
                let l = v
                    .iter()
                    .fold(f32::INFINITY, |m, &x| if x < m { x } else { m });
                let h = v
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
                self.lo[a].push(l);
                self.hi[a].push(h);
            }
            self.bmax.push(if b * BLOCK < usable { 1e10 } else { -1.0 });
        }
    }

    /// Sorts the usable candidates by Morton code (stable, two 9-bit passes, both histograms
    /// from one read) and leaves in `code`, per sorted slot, the candidate's rank (its index
    /// into `cand`).
    fn radix_sort(&mut self) {
        let n = self.code.len();
        self.code2.clear();
        self.code2.resize(n, 0);
        self.pos2.clear();
        self.pos2.resize(n, 0);
        let (h0, h1) = self.hist.split_at_mut(RADIX);
        h0.fill(0);
        h1.fill(0);
        let mask = RADIX as u32 - 1;
        for &c in &self.code {
            h0[(c & mask) as usize] += 1;
            h1[((c >> DIGIT_BITS) & mask) as usize] += 1;
        }
        for h in [&mut *h0, &mut *h1] {
            let mut sum = 0;
            for v in h.iter_mut() {
                let c = *v;
                *v = sum;
                sum += c;
            }
        }
        // Pass 1 by the low digit: (code, rank) into `code2`/`pos2`.
        for (r, &c) in self.code.iter().enumerate() {
            let at = &mut h0[(c & mask) as usize];
            self.code2[*at as usize] = c;
            self.pos2[*at as usize] = r as u32;
            *at += 1;
        }
        // Pass 2 by the high digit: only the ranks are kept, in `code`.
        for (&c, &r) in self.code2.iter().zip(&self.pos2) {
            let at = &mut h1[((c >> DIGIT_BITS) & mask) as usize];
            self.code[*at as usize] = r;
            *at += 1;
        }
    }
}

/// `SPREAD[v]`: the bits of a cell index moved to every third bit (Morton interleave).
const SPREAD: [u32; 1 << CELL_BITS] = {
    let mut t = [0u32; 1 << CELL_BITS];
    let mut v = 0;
    while v < t.len() {
        let mut b = 0;
        while b < CELL_BITS {
            t[v] |= ((v as u32 >> b) & 1) << (3 * b);
            b += 1;
        }
        v += 1;
    }
    t
};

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

    /// The serial scan as the CUDA kernel runs it, for comparison.
    fn serial(points: &[[f32; 3]], cand: &[u32], m: usize) -> Vec<u32> {
        let xyz: Vec<[f32; 3]> = cand.iter().map(|&i| points[i as usize]).collect();
        let mut dist = vec![1e10f32; xyz.len()];
        let mut out = vec![cand[0]];
        let mut old = 0;
        for _ in 1..m {
            let [x1, y1, z1] = xyz[old];
            let (mut best, mut besti) = (-1f32, 0);
            for (k, (p, d)) in xyz.iter().zip(dist.iter_mut()).enumerate() {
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
            out.push(cand[old]);
        }
        out
    }

    #[test]
    fn vectorised_scan_matches_the_serial_kernel() {
        // Coarse coordinates give many exact ties; some points sit at the origin (skipped).
        for (n, m, seed) in [
            (1000usize, 200usize, 1u64),
            (37, 60, 2),
            (16, 16, 3),
            (5000, 1024, 4),
        ] {
            let u = crate::golden::uniform(seed, n * 3);
            let pts: Vec<[f32; 3]> = u
                .chunks_exact(3)
                .enumerate()
                .map(|(i, c)| {
                    if i % 13 == 5 {
                        [0.0, 0.0, 0.0]
                    } else {
                        [
                            (c[0] * 8.0).round() as f32 * 0.05,
                            (c[1] * 8.0).round() as f32 * 0.05,
                            0.5,
                        ]
                    }
                })
                .collect();
            let cand: Vec<u32> = (0..n as u32).rev().collect();
            let mut f = Fps::new(n);
            let mut out = Seeds::new();
            f.sample(&pts, &cand, m, &mut out);
            assert_eq!(
                out.as_slice(),
                serial(&pts, &cand, m.min(MAX_SEEDS)).as_slice(),
                "n={n}"
            );
        }
    }

    /// Every update path (blocked, pruned) against the serial kernel on 3-D clouds with
    /// duplicates (exact ties), points at the origin, candidate subsets and partial blocks.
    #[test]
    fn every_path_matches_the_serial_kernel_on_3d_clouds() {
        let paths: Vec<Simd> = Simd::available().collect();
        let mut f = Fps::new(6000);
        for (n, m, seed) in [
            (6000usize, 1024usize, 7u64),
            (517, 300, 8),
            (33, 50, 9),
            (1, 4, 10),
        ] {
            let u = crate::golden::uniform(seed, n * 3);
            let mut pts: Vec<[f32; 3]> = u
                .chunks_exact(3)
                .map(|c| {
                    // A tilted plane with a bump, like a table with objects.
                    let (x, y) = (0.3 * c[0] as f32, 0.3 * c[1] as f32);
                    let z = 0.6
                        + 0.1 * x
                        + if x * x + y * y < 0.01 {
                            0.05 * c[2] as f32
                        } else {
                            0.0
                        };
                    [x, y, z]
                })
                .collect();
            for i in (0..n).step_by(11) {
                pts[i] = pts[(i * 7) % n];
            }
            for i in (3..n).step_by(97) {
                pts[i] = [0.0, 0.0, 0.01];
            }
            let cand: Vec<u32> = (0..n as u32).filter(|i| i % 5 != 2 || n < 40).collect();
            let want = serial(&pts, &cand, m.min(MAX_SEEDS));
            for &path in &paths {
                let mut out = Seeds::new();
                f.sample_on(&pts, &cand, m, &mut out, path);
                assert_eq!(out.as_slice(), want.as_slice(), "n={n} {path:?}");
            }
        }
    }

    /// Timing of the layout and the picks on the example frame (`--ignored`, prints only).
    #[test]
    #[ignore]
    fn time_on_the_example_frame() {
        let shared = std::env::var("ECONGRASP_SHARED")
            .unwrap_or(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").into());
        let d = std::path::Path::new(&shared).join("data/graspnet_example/depth.png");
        if !d.exists() {
            eprintln!("skipped: {} not found", d.display());
            return;
        }
        let params = crate::input::DepthParams {
            intrinsics: "631.54864502,631.20751953,638.43517329,366.49904066"
                .parse()
                .unwrap(),
            depth_scale: 1000.0,
            mask: Some(d.with_file_name("workspace_mask.png")),
        };
        let all = crate::input::read_points(&d, Some(&params)).unwrap();
        for (n, m) in [(20000usize, 1024usize), (10000, 256)] {
            let step = all.len() / n;
            let pts: Vec<[f32; 3]> = (0..n).map(|i| all[(i * 7919 % n) * step]).collect();
            let cand: Vec<u32> = (0..n as u32).collect();
            let mut f = Fps::new(n);
            let mut out = Seeds::new();
            let ns = || crate::cpu_time::thread_ns().unwrap_or(0);
            let t0 = ns();
            for _ in 0..10 {
                f.layout(&pts, &cand);
            }
            eprint!("n={n} m={m} cpu µs: layout {}", (ns() - t0) / 10_000);
            for path in [Simd::Portable, Simd::active()] {
                let t0 = ns();
                for _ in 0..10 {
                    f.sample_on(&pts, &cand, m, &mut out, path);
                }
                eprint!(", {path:?} {}", (ns() - t0) / 10_000);
            }
            eprintln!();
        }
    }

    #[test]
    fn a_single_candidate_is_repeated() {
        let mut f = Fps::new(1);
        let mut out = Seeds::new();
        f.sample(&[[0.5, 0.5, 0.5]], &[0], 3, &mut out);
        assert_eq!(out.as_slice(), &[0, 0, 0]);
    }
}
