//! Coordinate sets per tensor stride and the kernel maps of MinkowskiEngine's sparse convolutions
//! on them (spec §1.2), built once per frame and shared by every convolution on the same set.
//!
//! - Kernel offsets follow ME: weight index `ix + k·iy + k²·iz` (x fastest); odd `k` gives offsets
//!   `(i − k/2)·s`, even `k` gives `i·s`, with `s` the input's tensor stride.
//! - Submanifold (stride 1, odd k): output set = input set; a convolution adds
//!   `W[w] · x[o + offset_w]` to every output `o` whose neighbour exists. The centre offset is the
//!   identity and is left implicit (a plain GEMM); the map is symmetric, so only the offsets before
//!   the centre are searched and the others are their mirrors with roles swapped (as spconv does).
//! - Stride 2, k = 2 from stride `s`: output coordinates `floor(c / 2s)·2s` (floor also for
//!   negative coordinates); each input feeds exactly one output, at offset `delta = (c − o)/s` in
//!   {0,1}³. The transposed convolution (k = 2, s = 2) uses the same map backwards, onto the
//!   cached finer set: fine voxel `f` gets `W[delta] · x[parent(f)]`.
//!
//! Coordinate sets are sorted by packed key ([`voxel::pack`](crate::voxel::pack)). Neighbours are
//! looked up in a dense grid over the set's bounding box (one load per voxel and offset; only the
//! set's own cells are written and reset), or, when the box is too large for the grid (voxels far
//! apart), by a merge join of the sorted keys with the keys shifted by the offset. Both are exact
//! and give identical maps. Every buffer is sized at construction; building allocates nothing.

use crate::kernels::pool::SharedMut;
use crate::voxel::{in_range, pack, pack_offset, unpack, VoxelError};

/// Cells of the dense lookup grid (32 MB, committed only where touched): a 1 × 1 × 0.6 m
/// workspace at 5 mm is 4.8 M cells. Sets whose padded box is larger use merge joins.
const GRID_CELLS: usize = 1 << 23;

/// Largest kernel whose offsets the grid search keeps on the stack (half of 7³).
const MAX_HALF: usize = 7 * 7 * 7 / 2;

/// The offset of weight index `w` of a kernel of size `k` at tensor stride `s` (ME's order).
pub fn kernel_offset(w: usize, k: usize, s: i32) -> [i32; 3] {
    let i = [w % k, (w / k) % k, w / (k * k)];
    let shift = if k % 2 == 1 { (k / 2) as i32 } else { 0 };
    i.map(|v| (v as i32 - shift) * s)
}

/// Per-offset (input row, output row) pair lists, packed consecutively.
#[derive(Debug, Clone)]
pub struct KernelMap {
    kvol: usize,
    /// Pairs of offset `w` are `[start[w], start[w + 1])`.
    start: Vec<usize>,
    inp: Vec<u32>,
    out: Vec<u32>,
    /// Submanifold maps: the centre offset's identity pairs are implicit (its segment is empty).
    identity_centre: bool,
}

impl KernelMap {
    fn with_capacity(kvol: usize, pairs: usize) -> Self {
        KernelMap {
            kvol,
            start: Vec::with_capacity(kvol + 1),
            inp: Vec::with_capacity(pairs),
            out: Vec::with_capacity(pairs),
            identity_centre: false,
        }
    }

    fn reset(&mut self, identity_centre: bool) {
        self.start.clear();
        self.start.push(0);
        self.inp.clear();
        self.out.clear();
        self.identity_centre = identity_centre;
    }

    fn close_segment(&mut self) {
        self.start.push(self.inp.len());
    }

    /// Kernel volume (number of offsets).
    pub fn kvol(&self) -> usize {
        self.kvol
    }

    /// The centre offset when its pairs are the identity (submanifold maps).
    pub fn identity_centre(&self) -> Option<usize> {
        self.identity_centre.then_some(self.kvol / 2)
    }

    /// (input rows, output rows) of offset `w` (empty for an implicit identity centre).
    pub fn pairs(&self, w: usize) -> (&[u32], &[u32]) {
        let r = self.start[w]..self.start[w + 1];
        (&self.inp[r.clone()], &self.out[r])
    }

    /// Total explicit pairs.
    pub fn len(&self) -> usize {
        self.inp.len()
    }

    pub fn is_empty(&self) -> bool {
        self.inp.is_empty()
    }

    /// Largest pair count of one offset (sizes gather scratch).
    pub fn max_pairs(&self) -> usize {
        self.start
            .windows(2)
            .map(|w| w[1] - w[0])
            .max()
            .unwrap_or(0)
    }

    /// Builds the submanifold map of an odd kernel `k` at stride `s` on sorted `keys` by merge
    /// joins (no memory, any coordinate span).
    fn build_submanifold_merge(&mut self, keys: &[u64], k: usize, s: i32) {
        debug_assert!(k % 2 == 1 && self.kvol == k * k * k);
        self.reset(true);
        let n = keys.len();
        // Offsets before the centre are lexicographically negative: the shifted key precedes
        // the key, so one forward merge finds every (neighbour j, voxel i) with key j = key i + d.
        for w in 0..self.kvol / 2 {
            let dk = pack_offset(kernel_offset(w, k, s));
            let mut j = 0;
            for (i, &ki) in keys.iter().enumerate() {
                let t = ki.wrapping_add(dk);
                while j < n && keys[j] < t {
                    j += 1;
                }
                if j < n && keys[j] == t {
                    self.inp.push(j as u32);
                    self.out.push(i as u32);
                }
            }
            self.close_segment();
        }
        self.mirror();
    }

    /// The same map through a filled [`Grid`] of the set (one lookup per voxel and offset).
    /// Voxel-major, so one voxel's neighbourhood is a few cache lines that the next voxel
    /// reuses; each searched offset gets a region of `n` pairs written branch-free (the cursor
    /// advances only on a hit), then the regions are packed together. Within an offset the
    /// output rows ascend, as the merge join gives them.
    fn build_submanifold_grid(&mut self, grid: &Grid, k: usize) {
        debug_assert!(k % 2 == 1 && self.kvol == k * k * k);
        self.reset(true);
        let n = grid.cell.len();
        let half = self.kvol / 2;
        let mut off = [0i64; MAX_HALF];
        for (w, o) in off[..half].iter_mut().enumerate() {
            *o = grid.offset(kernel_offset(w, k, 1));
        }
        let off = &off[..half];
        // The regions are written into the reserved capacity without zeroing it first (the
        // whole `half · n` would be written twice otherwise); only written pairs become part
        // of the vectors.
        assert!(self.inp.capacity() >= half * n && self.out.capacity() >= half * n);
        let inp = SharedMut(self.inp.spare_capacity_mut().as_mut_ptr() as *mut u32);
        let out = SharedMut(self.out.spare_capacity_mut().as_mut_ptr() as *mut u32);
        let cells = &grid.cells[..];
        // Large sets split their voxels in two halves on the pool: the second half's hits of
        // offset w start mid-region (`w·n + split`), and packing puts them after the first's.
        let mut cur = [[0usize; MAX_HALF]; 2];
        let parallel = half * n >= PARALLEL_LOOKUPS;
        let split = if parallel { n / 2 / 16 * 16 } else { n };
        let [a, b] = &mut cur;
        for (w, (a, b)) in a.iter_mut().zip(b.iter_mut()).take(half).enumerate() {
            *a = w * n;
            *b = w * n + split;
        }
        let [c0, c1] = &mut cur;
        let (c0, c1) = (SharedMut(c0.as_mut_ptr()), SharedMut(c1.as_mut_ptr()));
        let task = |t: usize| {
            let (rows, cur) = if t == 0 {
                (0..split, c0)
            } else {
                (split..n, c1)
            };
            // SAFETY: each task has its own cursors and writes only inside its part of every
            // region (rows are disjoint; region w has room for n pairs).
            unsafe {
                let cur = std::slice::from_raw_parts_mut(cur.get(), half);
                crate::kernels::kernel_map::search(
                    &grid.cell,
                    rows,
                    cells,
                    off,
                    cur,
                    inp.get(),
                    out.get(),
                );
            }
        };
        if parallel {
            crate::kernels::run_tasks(2, &task);
        } else {
            task(0);
            task(1);
        }
        let (inp, out) = (inp.get(), out.get());
        let mut end = 0;
        for (w, (&a, &b)) in cur[0].iter().zip(&cur[1]).take(half).enumerate() {
            for (from, to) in [(w * n, a), (w * n + split, b)] {
                let len = to - from;
                // SAFETY: both ranges lie in the capacity; `end <= from`, `copy` allows overlap.
                unsafe {
                    std::ptr::copy(inp.add(from), inp.add(end), len);
                    std::ptr::copy(out.add(from), out.add(end), len);
                }
                end += len;
            }
            self.start.push(end);
        }
        // SAFETY: the first `end` elements were written above (the vectors were empty).
        unsafe {
            self.inp.set_len(end);
            self.out.set_len(end);
        }
        self.mirror();
    }

    /// The map of kernel `k` from the map `big` of a larger odd kernel on the same set: each
    /// offset of `k` is an offset of `big`, with the same pairs in the same order.
    fn build_submanifold_from(&mut self, big: &KernelMap, k: usize, kbig: usize) {
        debug_assert!(k % 2 == 1 && kbig > k && big.kvol == kbig * kbig * kbig);
        self.reset(true);
        let shift = (kbig - k) / 2;
        for w in 0..self.kvol {
            if w != self.kvol / 2 {
                let [x, y, z] = [w % k, (w / k) % k, w / (k * k)].map(|v| v + shift);
                let (i, o) = big.pairs(x + kbig * y + kbig * kbig * z);
                self.inp.extend_from_slice(i);
                self.out.extend_from_slice(o);
            }
            self.close_segment();
        }
    }

    /// A copy of `src` (same kernel) in this map's buffers.
    fn clone_from_map(&mut self, src: &KernelMap) {
        self.reset(src.identity_centre);
        self.start.clear();
        self.start.extend_from_slice(&src.start);
        self.inp.extend_from_slice(&src.inp);
        self.out.extend_from_slice(&src.out);
    }

    /// Closes the implicit identity centre and fills the offsets after it as mirrors of those
    /// before it (roles swapped): a submanifold map is symmetric.
    fn mirror(&mut self) {
        self.close_segment();
        for w in self.kvol / 2 + 1..self.kvol {
            let m = self.kvol - 1 - w;
            let r = self.start[m]..self.start[m + 1];
            self.inp.extend_from_slice(&self.out[r.clone()]);
            self.out.extend_from_slice(&self.inp[r]);
            self.close_segment();
        }
    }
}

/// Lookups (voxels × searched offsets) from which a grid search splits over the pool.
const PARALLEL_LOOKUPS: usize = 1 << 18;

/// Dense lookup over the padded bounding box of one coordinate set, in stride units: cell →
/// row + 1 (0: empty). Zero between uses: only the set's own cells are written, then reset.
#[derive(Debug, Clone)]
struct Grid {
    cells: Vec<u32>,
    /// Cell of each row of the set.
    cell: Vec<u32>,
    /// [`Grid::down`]'s occupancy bitmap of the coarse box (bit per cell) and the set bits
    /// before each word: at most `64·max_voxels + 4096` cells.
    occupied: Vec<u64>,
    before: Vec<u32>,
    /// Cells per step in y and in z.
    sy: i64,
    sz: i64,
}

impl Grid {
    fn new(cells: usize, max_voxels: usize) -> Self {
        Grid {
            // Zeroed allocation: pages the frames never touch are never committed.
            cells: vec![0; cells.min(u32::MAX as usize)],
            cell: Vec::with_capacity(max_voxels),
            occupied: Vec::with_capacity(max_voxels + 65),
            before: Vec::with_capacity(max_voxels + 65),
            sy: 0,
            sz: 0,
        }
    }

    /// Writes `set` into the grid with `pad` empty cells around its box; false (grid untouched)
    /// when the box does not fit.
    fn fill(&mut self, set: &CoordSet, pad: i32) -> bool {
        let Some((lo, dims)) = Self::frame(&set.coords, set.stride.trailing_zeros(), pad) else {
            return false;
        };
        if dims.iter().map(|&d| d as i128).product::<i128>() > self.cells.len() as i128 {
            return false;
        }
        let sh = set.stride.trailing_zeros();
        self.sy = dims[0];
        self.sz = dims[0] * dims[1];
        self.cell.clear();
        for (i, c) in set.coords.iter().enumerate() {
            let idx = self.index(*c, sh, lo, pad);
            self.cells[idx] = i as u32 + 1;
            self.cell.push(idx as u32);
        }
        true
    }

    /// Box corner and padded dimensions of `coords` in units of `1 << sh` (None when empty).
    fn frame(coords: &[[i32; 3]], sh: u32, pad: i32) -> Option<([i32; 3], [i64; 3])> {
        if coords.is_empty() {
            return None;
        }
        let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
        for c in coords {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] >> sh);
                hi[a] = hi[a].max(c[a] >> sh);
            }
        }
        Some((
            lo,
            [0, 1, 2].map(|a| (hi[a] as i64 - lo[a] as i64) + 1 + 2 * pad as i64),
        ))
    }

    #[inline]
    fn index(&self, c: [i32; 3], sh: u32, lo: [i32; 3], pad: i32) -> usize {
        let r = [0, 1, 2].map(|a| ((c[a] >> sh) - lo[a] + pad) as i64);
        (r[0] + r[1] * self.sy + r[2] * self.sz) as usize
    }

    /// The stride-2 coarse set of `fine` in key order, and each fine row's coarse row, by
    /// marking the coarse cells in a bitmap of the coarse box and reading it back in order
    /// (row-major is key order); a fine row's coarse row is the rank of its cell. False
    /// (nothing written) when the box is too large for a cheap scan. The bitmap (16 KB for
    /// 7 000 voxels) stays in L1/L2, where the same marks in the u32 grid missed the caches.
    fn down(&mut self, fine: &CoordSet, coarse: &mut CoordSet, parent: &mut [u32]) -> bool {
        let sh = fine.stride.trailing_zeros() + 1;
        let Some((lo, dims)) = Self::frame(&fine.coords, sh, 0) else {
            return false;
        };
        let cells = dims.iter().map(|&d| d as i128).product::<i128>();
        if cells > self.cells.len() as i128 || cells > 64 * fine.len() as i128 + 4096 {
            return false;
        }
        let cells = cells as usize;
        self.sy = dims[0];
        self.sz = dims[0] * dims[1];
        self.cell.clear();
        self.occupied.clear();
        self.occupied.resize(cells.div_ceil(64), 0);
        for c in &fine.coords {
            let idx = self.index(*c, sh, lo, 0);
            self.occupied[idx / 64] |= 1 << (idx % 64);
            self.cell.push(idx as u32);
        }
        let s2 = 1i32 << sh;
        let (nx, ny) = (dims[0] as usize, dims[1] as usize);
        // Cells ascend: the row (y, z) of the box is advanced, not divided out.
        let (mut row_start, mut y, mut z) = (0usize, 0i32, 0i32);
        self.before.clear();
        let mut count = 0u32;
        for (w, &word) in self.occupied.iter().enumerate() {
            self.before.push(count);
            let mut bits = word;
            while bits != 0 {
                let idx = w * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                while idx >= row_start + nx {
                    row_start += nx;
                    y += 1;
                    if y as usize == ny {
                        y = 0;
                        z += 1;
                    }
                }
                let c = [
                    (lo[0] + (idx - row_start) as i32) * s2,
                    (lo[1] + y) * s2,
                    (lo[2] + z) * s2,
                ];
                coarse.coords.push(c);
                coarse.keys.push(pack(c));
                count += 1;
            }
        }
        for (p, &idx) in parent.iter_mut().zip(&self.cell) {
            let (w, b) = (idx as usize / 64, idx % 64);
            *p = self.before[w] + (self.occupied[w] & ((1u64 << b) - 1)).count_ones();
        }
        self.cell.clear();
        true
    }

    /// Cell distance of an offset given in stride units.
    fn offset(&self, d: [i32; 3]) -> i64 {
        d[0] as i64 + d[1] as i64 * self.sy + d[2] as i64 * self.sz
    }

    fn clear(&mut self) {
        for &c in &self.cell {
            self.cells[c as usize] = 0;
        }
    }
}

/// One coordinate set at a tensor stride, sorted by key.
#[derive(Debug, Clone)]
pub struct CoordSet {
    stride: i32,
    coords: Vec<[i32; 3]>,
    keys: Vec<u64>,
}

impl CoordSet {
    fn with_capacity(stride: i32, cap: usize) -> Self {
        CoordSet {
            stride,
            coords: Vec::with_capacity(cap),
            keys: Vec::with_capacity(cap),
        }
    }
    /// Tensor stride (in input-voxel units).
    pub fn stride(&self) -> i32 {
        self.stride
    }
    /// Coordinates in input-voxel units (multiples of the stride), sorted by key.
    pub fn coords(&self) -> &[[i32; 3]] {
        &self.coords
    }
    pub fn keys(&self) -> &[u64] {
        &self.keys
    }
    pub fn len(&self) -> usize {
        self.coords.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

/// The coordinate sets of one frame at strides 1, 2, 4, … and their kernel maps.
#[derive(Debug, Clone)]
pub struct CoordHierarchy {
    max_voxels: usize,
    levels: Vec<CoordSet>,
    /// (level, k, map) for each requested submanifold kernel.
    subm: Vec<(usize, usize, KernelMap)>,
    /// `down[l]`: level l → l + 1, inputs fine rows, outputs coarse rows, 8 offsets.
    down: Vec<KernelMap>,
    /// Level-0 row r is input row `perm[r]`.
    perm: Vec<u32>,
    perm_is_identity: bool,
    tmp: Vec<(u64, u32)>,
    parent: Vec<u32>,
    grid: Grid,
}

impl CoordHierarchy {
    /// Buffers for `levels` strides (1, 2, …, 2^(levels−1)), `max_voxels` input voxels, and the
    /// submanifold maps `subm` = (level, odd k).
    pub fn new(levels: usize, max_voxels: usize, subm: &[(usize, usize)]) -> Self {
        Self::with_grid(levels, max_voxels, subm, GRID_CELLS)
    }

    /// [`new`](Self::new) with a lookup grid of `grid_cells` cells (0: merge joins only).
    pub fn with_grid(
        levels: usize,
        max_voxels: usize,
        subm: &[(usize, usize)],
        grid_cells: usize,
    ) -> Self {
        assert!(levels >= 1);
        CoordHierarchy {
            max_voxels,
            levels: (0..levels)
                .map(|l| CoordSet::with_capacity(1 << l, max_voxels))
                .collect(),
            subm: subm
                .iter()
                .map(|&(l, k)| {
                    assert!(l < levels && k % 2 == 1);
                    let kvol = k * k * k;
                    (
                        l,
                        k,
                        KernelMap::with_capacity(kvol, (kvol - 1) * max_voxels),
                    )
                })
                .collect(),
            down: (1..levels)
                .map(|_| KernelMap::with_capacity(8, max_voxels))
                .collect(),
            perm: Vec::with_capacity(max_voxels),
            perm_is_identity: true,
            tmp: Vec::with_capacity(max_voxels),
            parent: Vec::with_capacity(max_voxels),
            grid: Grid::new(grid_cells, max_voxels),
        }
    }

    /// Builds every level and map for the unique input voxels `coords` (any order).
    pub fn build(&mut self, coords: &[[i32; 3]]) -> Result<(), VoxelError> {
        if coords.len() > self.max_voxels {
            return Err(VoxelError::TooManyVoxels {
                n: coords.len(),
                cap: self.max_voxels,
            });
        }
        self.tmp.clear();
        for (i, &c) in coords.iter().enumerate() {
            if !in_range(c) {
                return Err(VoxelError::OutOfRange { index: i });
            }
            self.tmp.push((pack(c), i as u32));
        }
        if !self.tmp.windows(2).all(|w| w[0].0 < w[1].0) {
            self.tmp.sort_unstable();
            if let Some(w) = self.tmp.windows(2).find(|w| w[0].0 == w[1].0) {
                return Err(VoxelError::Duplicate {
                    index: w[0].1.max(w[1].1) as usize,
                });
            }
        }
        let l0 = &mut self.levels[0];
        l0.keys.clear();
        l0.coords.clear();
        self.perm.clear();
        for &(k, i) in &self.tmp {
            l0.keys.push(k);
            l0.coords.push(unpack(k));
            self.perm.push(i);
        }
        self.perm_is_identity = self.perm.iter().enumerate().all(|(r, &i)| r == i as usize);

        for l in 0..self.levels.len() - 1 {
            let (fine, coarse) = self.levels.split_at_mut(l + 1);
            build_down(
                &fine[l],
                &mut coarse[0],
                &mut self.down[l],
                &mut self.tmp,
                &mut self.parent,
                &mut self.grid,
            );
        }
        for l in 0..self.levels.len() {
            let set = &self.levels[l];
            // The largest kernel of the level is searched; smaller ones copy its offsets.
            let Some(big) = (0..self.subm.len())
                .filter(|&m| self.subm[m].0 == l)
                .max_by_key(|&m| self.subm[m].1)
            else {
                continue;
            };
            let kbig = self.subm[big].1;
            if kbig * kbig * kbig / 2 <= MAX_HALF && self.grid.fill(set, (kbig / 2) as i32) {
                self.subm[big].2.build_submanifold_grid(&self.grid, kbig);
                self.grid.clear();
            } else {
                self.subm[big]
                    .2
                    .build_submanifold_merge(&set.keys, kbig, set.stride);
            }
            for m in 0..self.subm.len() {
                let (ml, k) = (self.subm[m].0, self.subm[m].1);
                if m == big || ml != l {
                    continue;
                }
                let (a, b) = self.subm.split_at_mut(m.max(big));
                let (dst, src) = if m < big {
                    (&mut a[m].2, &b[0].2)
                } else {
                    (&mut b[0].2, &a[big].2)
                };
                if k == kbig {
                    dst.clone_from_map(src);
                } else {
                    dst.build_submanifold_from(src, k, kbig);
                }
            }
        }
        Ok(())
    }

    pub fn levels(&self) -> usize {
        self.levels.len()
    }
    pub fn level(&self, l: usize) -> &CoordSet {
        &self.levels[l]
    }
    /// The submanifold map of kernel `k` on level `l` (must have been requested in `new`).
    pub fn submanifold(&self, l: usize, k: usize) -> &KernelMap {
        &self
            .subm
            .iter()
            .find(|(ml, mk, _)| *ml == l && *mk == k)
            .unwrap_or_else(|| panic!("no k={k} map requested on level {l}"))
            .2
    }
    /// The stride-2 map from level `l` (inputs) to level `l + 1` (outputs).
    pub fn down(&self, l: usize) -> &KernelMap {
        &self.down[l]
    }
    /// Level-0 row r holds input row `perm()[r]`; `None` when that is the identity.
    pub fn perm(&self) -> Option<&[u32]> {
        (!self.perm_is_identity).then_some(&self.perm[..])
    }
}

/// Builds the stride-2 coarse set of `fine` and the map between them. The coarse set comes
/// from marking its cells in the dense grid and reading them back in key order, or, when its
/// box is too large for that to be cheap, from sorting the coarse keys.
fn build_down(
    fine: &CoordSet,
    coarse: &mut CoordSet,
    map: &mut KernelMap,
    tmp: &mut Vec<(u64, u32)>,
    parent: &mut Vec<u32>,
    grid: &mut Grid,
) {
    // Strides are powers of two and coordinates multiples of them: shifts floor exactly
    // (arithmetic shifts round towards −∞, as `div_euclid` does).
    let l = fine.stride.trailing_zeros();
    let floor = |c: [i32; 3]| c.map(|v| (v >> (l + 1)) << (l + 1));
    coarse.keys.clear();
    coarse.coords.clear();
    parent.clear();
    parent.resize(fine.len(), 0);
    if !grid.down(fine, coarse, parent) {
        tmp.clear();
        tmp.extend(
            fine.coords
                .iter()
                .enumerate()
                .map(|(i, &c)| (pack(floor(c)), i as u32)),
        );
        tmp.sort_unstable();
        for &(k, i) in tmp.iter() {
            if coarse.keys.last() != Some(&k) {
                coarse.keys.push(k);
                coarse.coords.push(unpack(k));
            }
            parent[i as usize] = (coarse.keys.len() - 1) as u32;
        }
    }
    // Counting sort of the fine rows by their offset index, fine rows ascending in each.
    let delta = |c: [i32; 3]| {
        let d = c.map(|v| ((v >> l) & 1) as usize);
        d[0] + 2 * d[1] + 4 * d[2]
    };
    let mut start = [0usize; 9];
    for &c in &fine.coords {
        start[delta(c) + 1] += 1;
    }
    for w in 0..8 {
        start[w + 1] += start[w];
    }
    map.reset(false);
    map.inp.resize(fine.len(), 0);
    map.out.resize(fine.len(), 0);
    let mut cursor = start;
    for (i, &c) in fine.coords.iter().enumerate() {
        let w = delta(c);
        map.inp[cursor[w]] = i as u32;
        map.out[cursor[w]] = parent[i];
        cursor[w] += 1;
    }
    map.start.clear();
    map.start.extend_from_slice(&start);
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::collections::HashMap;

    /// Deterministic small random sparse grid (with negative coordinates).
    pub(crate) fn random_coords(n: usize, span: i32, seed: u64) -> Vec<[i32; 3]> {
        let mut g = crate::rng::SplitMix64::new(seed);
        let mut next = || g.below(2 * span as usize) as i32 - span;
        let mut seen = std::collections::HashSet::new();
        let mut v = Vec::new();
        while v.len() < n {
            let c = [next(), next(), next()];
            if seen.insert(c) {
                v.push(c);
            }
        }
        v
    }

    #[test]
    fn offsets_follow_me_order() {
        assert_eq!(kernel_offset(0, 3, 1), [-1, -1, -1]);
        assert_eq!(kernel_offset(1, 3, 1), [0, -1, -1]);
        assert_eq!(kernel_offset(3, 3, 2), [-2, 0, -2]);
        assert_eq!(kernel_offset(13, 3, 4), [0, 0, 0]);
        assert_eq!(kernel_offset(124, 5, 1), [2, 2, 2]);
        assert_eq!(kernel_offset(5, 2, 4), [4, 0, 4]);
    }

    #[test]
    fn submanifold_map_matches_brute_force_and_is_symmetric() {
        let coords = random_coords(400, 6, 1);
        let mut h = CoordHierarchy::new(2, 500, &[(0, 3), (0, 5), (1, 3)]);
        h.build(&coords).unwrap();
        for (l, k) in [(0, 3), (0, 5), (1, 3)] {
            let set = h.level(l);
            let index: HashMap<[i32; 3], u32> = set
                .coords()
                .iter()
                .enumerate()
                .map(|(i, &c)| (c, i as u32))
                .collect();
            let map = h.submanifold(l, k);
            let kvol = k * k * k;
            assert_eq!(map.identity_centre(), Some(kvol / 2));
            for w in 0..kvol {
                let d = kernel_offset(w, k, set.stride());
                let mut want = Vec::new();
                if w != kvol / 2 {
                    for (o, c) in set.coords().iter().enumerate() {
                        let nb = [c[0] + d[0], c[1] + d[1], c[2] + d[2]];
                        if let Some(&i) = index.get(&nb) {
                            want.push((i, o as u32));
                        }
                    }
                }
                let (inp, out) = map.pairs(w);
                let mut got: Vec<_> = inp.iter().copied().zip(out.iter().copied()).collect();
                got.sort_by_key(|p| p.1);
                assert_eq!(got, want, "level {l} k {k} offset {w}");
                // Symmetry: the mirror offset has the same pairs, roles swapped.
                let (mi, mo) = map.pairs(kvol - 1 - w);
                assert_eq!((mi, mo), (out, inp));
            }
        }
    }

    #[test]
    fn grid_and_merge_join_give_identical_maps() {
        let coords = random_coords(600, 9, 2);
        let subm = [(0, 3), (0, 5), (1, 3), (2, 3)];
        let mut g = CoordHierarchy::new(3, 600, &subm);
        let mut m = CoordHierarchy::with_grid(3, 600, &subm, 0);
        g.build(&coords).unwrap();
        m.build(&coords).unwrap();
        for (l, k) in subm {
            let (a, b) = (g.submanifold(l, k), m.submanifold(l, k));
            assert!(!a.is_empty());
            assert_eq!((&a.start, &a.inp, &a.out), (&b.start, &b.inp, &b.out));
        }
        // The coarse sets and stride-2 maps too (marked in the grid / sorted).
        for l in 0..3 {
            assert_eq!(g.level(l).keys(), m.level(l).keys(), "level {l}");
        }
        for l in 0..2 {
            let (a, b) = (g.down(l), m.down(l));
            assert_eq!((&a.start, &a.inp, &a.out), (&b.start, &b.inp, &b.out));
        }
        // The grid is left clean for the next frame.
        assert!(g.grid.cells.iter().all(|&c| c == 0));
    }

    /// A set large enough for the search to split over the pool gives the merge join's maps.
    #[test]
    fn split_grid_search_matches_the_merge_join() {
        let coords = random_coords(6000, 14, 4);
        let subm = [(0, 5), (0, 3), (1, 3)];
        let mut g = CoordHierarchy::new(2, 6000, &subm);
        let mut m = CoordHierarchy::with_grid(2, 6000, &subm, 0);
        g.build(&coords).unwrap();
        m.build(&coords).unwrap();
        const { assert!(62 * 6000 >= PARALLEL_LOOKUPS) };
        for (l, k) in subm {
            let (a, b) = (g.submanifold(l, k), m.submanifold(l, k));
            assert_eq!(
                (&a.start, &a.inp, &a.out),
                (&b.start, &b.inp, &b.out),
                "{l} {k}"
            );
        }
    }

    #[test]
    fn stride2_floors_negative_coordinates() {
        let coords = [[-1, 0, 0], [-2, -3, 1], [0, 0, 0], [1, 1, 1], [-4, 5, -5]];
        let mut h = CoordHierarchy::new(3, 8, &[]);
        h.build(&coords).unwrap();
        let l1: Vec<_> = h.level(1).coords().to_vec();
        for c in [[-2, 0, 0], [-2, -4, 0], [0, 0, 0], [-4, 4, -6]] {
            assert!(l1.contains(&c), "{c:?} missing from {l1:?}");
        }
        assert_eq!(l1.len(), 4);
        let l2 = h.level(2).coords();
        for c in [[-4, 0, 0], [-4, -4, 0], [0, 0, 0], [-4, 4, -8]] {
            assert!(l2.contains(&c), "{c:?} missing from {l2:?}");
        }
        // Every fine voxel appears exactly once, at its delta, under its parent.
        for l in 0..2 {
            let (fine, coarse, map) = (h.level(l), h.level(l + 1), h.down(l));
            let mut seen = vec![false; fine.len()];
            for w in 0..8 {
                let d = kernel_offset(w, 2, fine.stride());
                let (inp, out) = map.pairs(w);
                for (&f, &c) in inp.iter().zip(out) {
                    let (f, c) = (fine.coords()[f as usize], coarse.coords()[c as usize]);
                    assert_eq!([c[0] + d[0], c[1] + d[1], c[2] + d[2]], f);
                }
                inp.iter().for_each(|&f| seen[f as usize] = true);
            }
            assert!(seen.iter().all(|&s| s));
            assert_eq!(map.len(), fine.len());
        }
    }

    #[test]
    fn unsorted_input_gets_a_permutation_and_duplicates_are_refused() {
        let mut h = CoordHierarchy::new(1, 4, &[(0, 3)]);
        h.build(&[[0, 0, 1], [0, 0, 0]]).unwrap();
        assert_eq!(h.perm(), Some(&[1u32, 0][..]));
        assert_eq!(h.level(0).coords(), &[[0, 0, 0], [0, 0, 1]]);
        h.build(&[[0, 0, 0], [0, 0, 1]]).unwrap();
        assert_eq!(h.perm(), None);
        assert_eq!(
            h.build(&[[0, 0, 1], [0, 0, 0], [0, 0, 1]]),
            Err(VoxelError::Duplicate { index: 2 })
        );
        assert!(h.build(&[[0; 3]; 5]).is_err());
        assert!(h.build(&[[1 << 21, 0, 0]]).is_err());
    }
}
