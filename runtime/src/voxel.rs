//! Voxelization (spec §1.1): `coords = floor(xyz / s)` (f32 division, as the paper's numpy code
//! does it), unique voxels, and the inverse map from each point to its voxel row, so per-voxel
//! features can be taken back to the points.
//!
//! Voxels come out sorted by their packed key ([`pack`]: z, then y, then x), which is the order
//! the kernel maps want (neighbours in x are adjacent rows), so the backbone needs no reordering.

/// Bias added to every axis before packing, so that packed keys of valid coordinates are
/// non-negative and order like `(z, y, x)` lexicographically.
const BIAS: i64 = 1 << 20;
/// Largest |coordinate| accepted: leaves room for the largest kernel offset (±32 at stride 16)
/// and the stride-16 floor without leaving the 21 bits of an axis.
pub const MAX_ABS_COORD: i32 = (1 << 20) - 64;

/// Packs a voxel coordinate into a u64 key, 21 bits per axis, z most significant. Adding the
/// packed form of a small offset ([`pack_offset`]) to a key gives the key of the shifted voxel,
/// and the order of keys is the lexicographic (z, y, x) order of coordinates.
#[inline]
pub fn pack(c: [i32; 3]) -> u64 {
    (((c[2] as i64 + BIAS) << 42) | ((c[1] as i64 + BIAS) << 21) | (c[0] as i64 + BIAS)) as u64
}

/// The inverse of [`pack`].
#[inline]
pub fn unpack(k: u64) -> [i32; 3] {
    let m = (1u64 << 21) - 1;
    [
        ((k & m) as i64 - BIAS) as i32,
        (((k >> 21) & m) as i64 - BIAS) as i32,
        ((k >> 42) as i64 - BIAS) as i32,
    ]
}

/// The key difference of an offset `d`: `pack(c + d) == pack(c).wrapping_add(pack_offset(d))`
/// whenever both coordinates are in range.
#[inline]
pub fn pack_offset(d: [i32; 3]) -> u64 {
    (((d[2] as i64) << 42) + ((d[1] as i64) << 21) + d[0] as i64) as u64
}

/// Whether a coordinate is inside the range the keys can hold.
#[inline]
pub fn in_range(c: [i32; 3]) -> bool {
    c.iter().all(|v| v.abs() <= MAX_ABS_COORD)
}

/// Why a frame could not be voxelized.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VoxelError {
    #[error("{n} points exceed the capacity of {cap}")]
    TooManyPoints { n: usize, cap: usize },
    #[error("{n} voxels exceed the capacity of {cap}")]
    TooManyVoxels { n: usize, cap: usize },
    #[error("point or voxel {index} is not finite or lies beyond ±{MAX_ABS_COORD} voxels")]
    OutOfRange { index: usize },
    #[error("voxel size {0} must be positive and finite")]
    BadVoxelSize(f32),
    #[error("voxel {index} is a duplicate: the input voxels must be unique")]
    Duplicate { index: usize },
}

/// Voxelization workspace, allocated once for `max_points` points and `max_voxels` voxels.
#[derive(Debug)]
pub struct Voxelizer {
    max_points: usize,
    max_voxels: usize,
    /// (key, point index), sorted per frame (when the box is too large for the radix sort).
    sorted: Vec<(u64, u32)>,
    coords: Vec<[i32; 3]>,
    inverse: Vec<u32>,
    /// Each point's voxel coordinate.
    point_coords: Vec<[i32; 3]>,
    /// Radix sort: each point's row-major cell in the voxels' box, point indices, second
    /// buffers, digit histogram.
    cells: Vec<u32>,
    order: Vec<u32>,
    cells2: Vec<u32>,
    order2: Vec<u32>,
    hist: Vec<u32>,
}

/// Bits per radix digit of the cell sort (up to three passes, a 33-bit box).
const DIGIT: u32 = 11;

impl Voxelizer {
    pub fn new(max_points: usize, max_voxels: usize) -> Self {
        Voxelizer {
            max_points,
            max_voxels,
            sorted: Vec::with_capacity(max_points),
            coords: Vec::with_capacity(max_voxels),
            inverse: Vec::with_capacity(max_points),
            point_coords: Vec::with_capacity(max_points),
            cells: Vec::with_capacity(max_points),
            order: Vec::with_capacity(max_points),
            cells2: Vec::with_capacity(max_points),
            order2: Vec::with_capacity(max_points),
            hist: vec![0; 1 << DIGIT],
        }
    }

    /// Voxelizes `points` with edge `voxel_size`; results in [`coords`](Self::coords) and
    /// [`inverse`](Self::inverse). No allocation.
    pub fn voxelize(&mut self, points: &[[f32; 3]], voxel_size: f32) -> Result<(), VoxelError> {
        if !(voxel_size > 0.0 && voxel_size.is_finite()) {
            return Err(VoxelError::BadVoxelSize(voxel_size));
        }
        if points.len() > self.max_points {
            return Err(VoxelError::TooManyPoints {
                n: points.len(),
                cap: self.max_points,
            });
        }
        self.sorted.clear();
        self.coords.clear();
        self.inverse.clear();
        self.point_coords.clear();
        let lim = MAX_ABS_COORD as f32;
        let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
        self.point_coords.resize(points.len(), [0; 3]);
        let done = crate::kernels::voxel::point_coords(
            points,
            voxel_size,
            lim,
            &mut self.point_coords,
            &mut lo,
            &mut hi,
        );
        if done < points.len() {
            return Err(VoxelError::OutOfRange { index: done });
        }
        self.inverse.resize(points.len(), 0);
        if points.is_empty() {
            return Ok(());
        }
        // Row-major cells of the box order like the packed keys (z, then y, then x), so a
        // radix sort of the cells sorts the voxels; a box past 33 bits takes the key sort.
        let dims = [0, 1, 2].map(|a| (hi[a] as i64 - lo[a] as i64 + 1) as u64);
        let span = dims[0] as u128 * dims[1] as u128 * dims[2] as u128;
        let bits = 128 - (span - 1).leading_zeros();
        if bits > 3 * DIGIT || span > u32::MAX as u128 {
            return self.voxelize_by_keys();
        }
        self.cells.clear();
        self.cells.extend(self.point_coords.iter().map(|c| {
            let r = [0, 1, 2].map(|a| (c[a] - lo[a]) as u32);
            // Below `span` ≤ u32::MAX: the u32 products cannot wrap.
            r[0] + dims[0] as u32 * (r[1] + dims[1] as u32 * r[2])
        }));
        self.order.clear();
        self.order.extend(0..points.len() as u32);
        self.radix_sort(bits);
        let mut last = u32::MAX;
        let mut first = true;
        for (&cell, &i) in self.cells.iter().zip(&self.order) {
            if first || cell != last {
                if self.coords.len() == self.max_voxels {
                    let n = self.cells.windows(2).filter(|w| w[0] != w[1]).count() + 1;
                    self.coords.clear();
                    return Err(VoxelError::TooManyVoxels {
                        n,
                        cap: self.max_voxels,
                    });
                }
                self.coords.push(self.point_coords[i as usize]);
                last = cell;
                first = false;
            }
            self.inverse[i as usize] = (self.coords.len() - 1) as u32;
        }
        Ok(())
    }

    /// Stable LSD radix sort of (`cells`, `order`) on the low `bits` bits; ends in those two.
    fn radix_sort(&mut self, bits: u32) {
        let n = self.cells.len();
        self.cells2.clear();
        self.cells2.resize(n, 0);
        self.order2.clear();
        self.order2.resize(n, 0);
        let mask = (1u32 << DIGIT) - 1;
        let mut shift = 0;
        while shift < bits {
            self.hist.fill(0);
            for &c in &self.cells {
                self.hist[((c >> shift) & mask) as usize] += 1;
            }
            let mut sum = 0;
            for h in self.hist.iter_mut() {
                let c = *h;
                *h = sum;
                sum += c;
            }
            for (&c, &o) in self.cells.iter().zip(&self.order) {
                let at = &mut self.hist[((c >> shift) & mask) as usize];
                self.cells2[*at as usize] = c;
                self.order2[*at as usize] = o;
                *at += 1;
            }
            std::mem::swap(&mut self.cells, &mut self.cells2);
            std::mem::swap(&mut self.order, &mut self.order2);
            shift += DIGIT;
        }
    }

    /// The voxels from a sort of packed keys (any box); `point_coords` and `inverse` are sized.
    fn voxelize_by_keys(&mut self) -> Result<(), VoxelError> {
        self.sorted.extend(
            self.point_coords
                .iter()
                .enumerate()
                .map(|(i, &c)| (pack(c), i as u32)),
        );
        self.sorted.sort_unstable();
        let mut last = None;
        for &(k, i) in &self.sorted {
            if last != Some(k) {
                if self.coords.len() == self.max_voxels {
                    let n = count_unique(&self.sorted);
                    self.coords.clear();
                    return Err(VoxelError::TooManyVoxels {
                        n,
                        cap: self.max_voxels,
                    });
                }
                self.coords.push(unpack(k));
                last = Some(k);
            }
            self.inverse[i as usize] = (self.coords.len() - 1) as u32;
        }
        Ok(())
    }

    /// Unique voxel coordinates of the last frame, sorted by key.
    pub fn coords(&self) -> &[[i32; 3]] {
        &self.coords
    }

    /// For each point of the last frame, its row in [`coords`](Self::coords).
    pub fn inverse(&self) -> &[u32] {
        &self.inverse
    }
}

fn count_unique(sorted: &[(u64, u32)]) -> usize {
    sorted.windows(2).filter(|w| w[0].0 != w[1].0).count() + usize::from(!sorted.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_roundtrip_and_offsets() {
        for c in [[0, 0, 0], [-1, 5, -7], [MAX_ABS_COORD, -MAX_ABS_COORD, 3]] {
            assert_eq!(unpack(pack(c)), c);
            for d in [[-2, 1, 0], [32, -32, 16], [-1, -1, -1]] {
                let s = [c[0] + d[0], c[1] + d[1], c[2] + d[2]];
                assert_eq!(pack(c).wrapping_add(pack_offset(d)), pack(s));
            }
        }
        // Key order is (z, y, x) lexicographic.
        assert!(pack([5, 0, 0]) < pack([0, 1, 0]));
        assert!(pack([0, 5, 0]) < pack([0, 0, 1]));
        assert!(pack([-1, 0, 0]) < pack([0, 0, 0]));
    }

    #[test]
    fn voxelize_floors_dedups_and_inverts() {
        let mut v = Voxelizer::new(8, 8);
        let pts = [
            [0.001, 0.002, 0.003],
            [-0.001, 0.0, 0.0],
            [0.004, 0.0049, 0.0],
            [0.012, -0.011, 0.02],
        ];
        v.voxelize(&pts, 0.005).unwrap();
        assert_eq!(v.coords().len(), 3);
        let c = |i: usize| v.coords()[v.inverse()[i] as usize];
        assert_eq!(c(0), [0, 0, 0]);
        assert_eq!(c(1), [-1, 0, 0]);
        assert_eq!(c(2), [0, 0, 0]);
        assert_eq!(c(3), [2, -3, 4]);
        let keys: Vec<u64> = v.coords().iter().map(|&c| pack(c)).collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
    }

    /// The radix path (compact box) and the key sort (a box past 33 bits) give the same voxels.
    #[test]
    fn radix_and_key_sort_agree() {
        let u = crate::golden::uniform(3, 3 * 3000);
        let mut pts: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| {
                [
                    0.3 * c[0] as f32,
                    0.2 * c[1] as f32,
                    0.6 + 0.1 * c[2] as f32,
                ]
            })
            .collect();
        let mut a = Voxelizer::new(3001, 3001);
        a.voxelize(&pts, 0.005).unwrap();
        let mut b = Voxelizer::new(3001, 3001);
        b.point_coords = a.point_coords.clone();
        b.inverse.resize(pts.len(), 0);
        b.voxelize_by_keys().unwrap();
        assert_eq!((a.coords(), a.inverse()), (b.coords(), b.inverse()));
        assert!(a.coords().len() > 1000);
        // A far point makes the box too large for the radix sort: still sorted and unique.
        pts.push([4000.0, -4000.0, 4000.0]);
        a.voxelize(&pts, 0.005).unwrap();
        let keys: Vec<u64> = a.coords().iter().map(|&c| pack(c)).collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(
            a.coords()[a.inverse()[3000] as usize],
            [800000, -800000, 800000]
        );
    }

    /// Each point's voxel coordinate (every path) is the scalar `floor(p / s)`, on lengths
    /// around the vector width, with negative zeros, exact multiples and bad points anywhere.
    #[test]
    fn point_coords_are_the_scalar_floor() {
        let u = crate::golden::uniform(8, 3 * 1000);
        let s = 0.005f32;
        let mut pts: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| [0.3 * c[0] as f32, 0.2 * c[1] as f32, 0.1 * c[2] as f32])
            .collect();
        pts[5] = [-0.0, 0.0, -0.0];
        pts[6] = [3.0 * s, -7.0 * s, 0.015];
        pts[7] = [-1e-30, 1e-30, -s];
        let floor = |p: &[f32; 3]| p.map(|v| (v / s).floor() as i32);
        let mut v = Voxelizer::new(1000, 1000);
        for n in [0usize, 1, 15, 16, 17, 33, 1000] {
            v.voxelize(&pts[..n], s).unwrap();
            let want: Vec<[i32; 3]> = pts[..n].iter().map(floor).collect();
            assert_eq!(v.point_coords, want, "n={n}");
            for (i, p) in pts[..n].iter().enumerate() {
                assert_eq!(v.coords()[v.inverse()[i] as usize], floor(p));
            }
        }
        for bad in [0usize, 3, 16, 17, 40, 999] {
            for x in [f32::NAN, f32::INFINITY, 1e5] {
                let mut p = pts.clone();
                p[bad][bad % 3] = x;
                p[bad.max(1) * 2 % 1000][1] = f32::NAN; // a later or earlier one
                let first = bad.min(bad.max(1) * 2 % 1000);
                assert_eq!(
                    v.voxelize(&p, s),
                    Err(VoxelError::OutOfRange { index: first })
                );
            }
        }
    }

    #[test]
    fn voxelize_refuses_bad_input() {
        let mut v = Voxelizer::new(4, 1);
        assert_eq!(
            v.voxelize(&[[f32::NAN, 0.0, 0.0]], 0.005),
            Err(VoxelError::OutOfRange { index: 0 })
        );
        assert_eq!(
            v.voxelize(&[[0.0; 3], [1.0, 0.0, 0.0]], 0.005),
            Err(VoxelError::TooManyVoxels { n: 2, cap: 1 })
        );
        assert!(v.voxelize(&[[0.0; 3]; 5], 0.005).is_err());
        assert!(v.voxelize(&[[0.0; 3]], 0.0).is_err());
        assert!(v.voxelize(&[[1e5, 0.0, 0.0]], 0.005).is_err());
    }
}
