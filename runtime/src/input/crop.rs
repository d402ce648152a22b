//! The hot path's crop: which points of a cloud or a depth frame are kept (finite, inside the
//! workspace box and mask), as bits, with SIMD bodies where the CPU has them.

use super::*;
pub(super) use crate::kernels::crop::{finite, keep};
use crate::kernels::project::DepthRow;
use crate::kernels::Simd;

/// Which points of a cloud the engine keeps (inside the workspace box, not at the camera
/// origin), as one bit per point, so the sampled points can be taken from the cloud without
/// copying the cropped cloud: [`build`](Self::build) is one pass over the cloud (which also
/// checks that every point is finite), [`nth`](Self::nth) finds the c-th kept point from
/// per-word prefix counts. Allocated once for `max_points` (strided) points.
#[derive(Debug, Clone)]
pub struct CropMask {
    /// Bit k of word k/64: strided point k is kept.
    pub(super) bits: Vec<u64>,
    /// Kept points before each word (one entry more than `bits`).
    prefix: Vec<u32>,
    /// `first[b]`: the word holding kept point `64·b`.
    first: Vec<u32>,
    stride: usize,
    kept: usize,
    cap: usize,
}

impl CropMask {
    pub fn new(max_points: usize) -> Self {
        let words = max_points.div_ceil(64) + 1;
        CropMask {
            bits: Vec::with_capacity(words),
            prefix: Vec::with_capacity(words + 1),
            first: Vec::with_capacity(words + 1),
            stride: 1,
            kept: 0,
            cap: max_points,
        }
    }

    /// Marks the kept points among every `stride`-th point of `cloud` (at most the capacity of
    /// them) and returns how many there are; `Err(index)` of the first point that is not finite
    /// (every point is checked, strided or not). A point is kept when it lies in `workspace`
    /// (xmin,xmax,ymin,ymax,zmin,zmax, bounds included) and `x² + y² + z² > 0`.
    pub fn build(
        &mut self,
        cloud: &[[f32; 3]],
        stride: usize,
        workspace: Option<[f32; 6]>,
    ) -> Result<usize, usize> {
        let stride = stride.max(1);
        let n = cloud.len().div_ceil(stride).min(self.cap);
        let words = n.div_ceil(64);
        self.stride = stride;
        self.bits.clear();
        self.bits.resize(words, 0);
        let b = workspace.unwrap_or(NO_WORKSPACE);
        if stride == 1 {
            mark_split(&cloud[..n], &b, &mut self.bits)?;
            if let Some(i) = cloud[n..].iter().position(|p| !finite(p)) {
                return Err(n + i);
            }
        } else {
            if let Some(i) = cloud.iter().position(|p| !finite(p)) {
                return Err(i);
            }
            mark(cloud, stride, n, &b, &mut self.bits)?;
        }
        self.index();
        Ok(self.kept)
    }

    /// [`build`](Self::build) for the cloud [`depth_to_points_into`] would make of `frame`
    /// (stride 1), from the image itself: one bit per pixel, set for the pixels whose points
    /// are kept; [`nth`](Self::nth) and [`iter`](Self::iter) then give pixel indices. Returns
    /// (the cloud's size, the kept points), or `Err(index)` of the first point of that cloud that
    /// is not finite. The frame must be valid ([`DepthFrame::validate`]); pixels past the
    /// capacity are ignored (the engine refuses such frames first).
    pub fn build_depth(
        &mut self,
        frame: &DepthFrame,
        workspace: Option<[f32; 6]>,
    ) -> Result<(usize, usize), usize> {
        let n = frame.pixels().min(self.cap);
        self.stride = 1;
        self.bits.clear();
        self.bits.resize(n.div_ceil(64), 0);
        let b = workspace.unwrap_or(NO_WORKSPACE);
        let valid = match mark_depth_split(frame, n, &b, &mut self.bits) {
            Ok(v) => v,
            // Its index in the cloud: the points before it.
            Err(p) => return Err((0..p).filter(|&i| frame.valid(i)).count()),
        };
        self.index();
        Ok((valid, self.kept))
    }

    /// The per-word prefix counts and block starts of the marked bits.
    fn index(&mut self) {
        self.prefix.clear();
        let mut sum = 0u32;
        for &w in &self.bits {
            self.prefix.push(sum);
            sum += w.count_ones();
        }
        self.prefix.push(sum);
        self.kept = sum as usize;
        self.first.clear();
        for (w, pair) in self.prefix.windows(2).enumerate() {
            // Blocks of 64 kept points whose first point lies in word w.
            let (a, b) = (
                (pair[0] as usize).div_ceil(64),
                (pair[1] as usize).div_ceil(64),
            );
            for _ in a..b {
                self.first.push(w as u32);
            }
        }
    }

    /// Kept points of the last [`build`](Self::build).
    pub fn kept(&self) -> usize {
        self.kept
    }

    /// Cloud index of the `c`-th kept point (`c < kept()`).
    pub fn nth(&self, c: usize) -> usize {
        debug_assert!(c < self.kept);
        let mut w = self.first[c / 64] as usize;
        while self.prefix[w + 1] as usize <= c {
            w += 1;
        }
        let r = (c - self.prefix[w] as usize) as u32;
        (w * 64 + select(self.bits[w], r) as usize) * self.stride
    }

    /// Appends `cloud[nth(c)]` for every `c` of `picks` to `out`, prefetching the points a few
    /// picks ahead (the picks are random, so each is a cache miss on a large cloud).
    pub fn gather(&self, cloud: &[[f32; 3]], picks: &[u32], out: &mut Vec<[f32; 3]>) {
        self.gather_by(picks, |i| cloud[i].as_ptr() as *const i8, |i| cloud[i], out);
    }

    /// [`gather`](Self::gather) after [`build_depth`](Self::build_depth): the picked pixels'
    /// points, back-projected as [`depth_to_points_into`] does.
    pub fn gather_depth(&self, frame: &DepthFrame, picks: &[u32], out: &mut Vec<[f32; 3]>) {
        let p = frame.projector();
        let d = frame.depth;
        self.gather_by(picks, |i| d[i..].as_ptr() as *const i8, |i| p.at(d, i), out);
    }

    /// Appends `point(nth(c))` for every `c` of `picks`, prefetching `addr(nth(c))` 16 picks
    /// ahead.
    fn gather_by(
        &self,
        picks: &[u32],
        addr: impl Fn(usize) -> *const i8,
        point: impl Fn(usize) -> [f32; 3],
        out: &mut Vec<[f32; 3]>,
    ) {
        const AHEAD: usize = 16;
        let fetch = |c: u32| {
            let i = self.nth(c as usize);
            crate::kernels::crop::prefetch(addr(i));
            i
        };
        let mut ring = [0usize; AHEAD];
        for (r, &c) in ring.iter_mut().zip(picks) {
            *r = fetch(c);
        }
        for s in 0..picks.len() {
            let i = ring[s % AHEAD];
            if let Some(&c) = picks.get(s + AHEAD) {
                ring[s % AHEAD] = fetch(c);
            }
            out.push(point(i));
        }
    }

    /// The points of the kept pixels after [`build_depth`](Self::build_depth), in order.
    pub fn depth_points<'a>(
        &'a self,
        frame: &'a DepthFrame,
    ) -> impl Iterator<Item = [f32; 3]> + 'a {
        let p = frame.projector();
        self.iter().map(move |i| p.at(frame.depth, i))
    }

    /// Cloud indices of the kept points, in order.
    pub fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        self.bits.iter().enumerate().flat_map(move |(w, &bits)| {
            let mut x = bits;
            std::iter::from_fn(move || {
                (x != 0).then(|| {
                    let k = x.trailing_zeros() as usize;
                    x &= x - 1;
                    (w * 64 + k) * self.stride
                })
            })
        })
    }
}

/// Marks `keep` of every `stride`-th point of `cloud` into `bits` (one per strided point);
/// with stride 1 also checks finiteness (`Err` of the first bad index).
pub(super) fn mark(
    cloud: &[[f32; 3]],
    stride: usize,
    n: usize,
    b: &[f32; 6],
    bits: &mut [u64],
) -> Result<(), usize> {
    for (k, p) in cloud.iter().step_by(stride).enumerate().take(n) {
        if stride == 1 && !finite(p) {
            return Err(k);
        }
        bits[k / 64] |= (keep(p, b) as u64) << (k % 64);
    }
    Ok(())
}

/// The workspace box `[x0, x1, y0, y1, z0, z1]` that keeps every finite point.
pub(super) const NO_WORKSPACE: [f32; 6] = [
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
];

/// Clouds from which the marking splits in two halves over the pool.
pub(super) const PARALLEL_POINTS: usize = 1 << 16;

/// [`mark`] with stride 1 on the kernels' active level (`kernels::crop`); a large cloud in two halves
/// (split on a word boundary) on the pool. `Err` is the first non-finite index either way.
pub(super) fn mark_split(cloud: &[[f32; 3]], b: &[f32; 6], bits: &mut [u64]) -> Result<(), usize> {
    let n = cloud.len();
    let one = |c: &[[f32; 3]], bits: &mut [u64]| crate::kernels::crop::mark_points(c, b, bits);
    if n < PARALLEL_POINTS {
        return one(cloud, bits);
    }
    let split = n / 2 / 64 * 64;
    let (lo, hi) = bits.split_at_mut(split / 64);
    let bad = std::sync::atomic::AtomicUsize::new(usize::MAX);
    let (wl, wh) = (SharedMut(lo.as_mut_ptr()), SharedMut(hi.as_mut_ptr()));
    let (nl, nh) = (lo.len(), hi.len());
    let task = |t: usize| {
        let (at, w, len) = if t == 0 { (0, wl, nl) } else { (split, wh, nh) };
        let end = if t == 0 { split } else { n };
        // SAFETY: the two tasks write the two disjoint halves of `bits`.
        let words = unsafe { std::slice::from_raw_parts_mut(w.get(), len) };
        if let Err(i) = one(&cloud[at..end], words) {
            bad.fetch_min(at + i, std::sync::atomic::Ordering::Relaxed);
        }
    };
    crate::kernels::run_tasks(2, &task);
    match bad.into_inner() {
        usize::MAX => Ok(()),
        i => Err(i),
    }
}

/// Marks the kept points of pixels `0..n` of a valid `frame` into `bits` (bit i: pixel i), a
/// large frame in two halves (split on a word boundary) on the pool. `Ok(valid pixels)`, or
/// `Err` of the first pixel whose point is not finite.
pub(super) fn mark_depth_split(
    frame: &DepthFrame,
    n: usize,
    b: &[f32; 6],
    bits: &mut [u64],
) -> Result<usize, usize> {
    let p = frame.projector();
    let plain = *b == NO_WORKSPACE && p.always_kept(frame.width, frame.height);
    let mark = |range: std::ops::Range<usize>, bits: &mut [u64]| match plain {
        true => Ok(mark_valid(frame, range, bits, Simd::active())),
        false => mark_depth(frame, &p, range, b, bits, Simd::active()),
    };
    if n < PARALLEL_POINTS {
        return mark(0..n, bits);
    }
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
    let split = n / 2 / 64 * 64;
    let (lo, hi) = bits.split_at_mut(split / 64);
    let bad = AtomicUsize::new(usize::MAX);
    let valid = [AtomicUsize::new(0), AtomicUsize::new(0)];
    let (wl, wh) = (SharedMut(lo.as_mut_ptr()), SharedMut(hi.as_mut_ptr()));
    let (nl, nh) = (lo.len(), hi.len());
    let task = |t: usize| {
        let (range, w, len) = match t {
            0 => (0..split, wl, nl),
            _ => (split..n, wh, nh),
        };
        // SAFETY: the two tasks write the two disjoint halves of `bits`.
        let words = unsafe { w.slice(0, len) };
        match mark(range, words) {
            Ok(v) => valid[t].store(v, Relaxed),
            Err(i) => {
                bad.fetch_min(i, Relaxed);
            }
        }
    };
    crate::kernels::run_tasks(2, &task);
    match bad.into_inner() {
        usize::MAX => Ok(valid.iter().map(|v| v.load(Relaxed)).sum()),
        i => Err(i),
    }
}

/// [`mark_depth`] when every valid pixel's point is kept ([`Projector::always_kept`], no
/// workspace box): the bits are the valid pixels. Returns their number. At level `simd`
/// (`kernels::crop::mark_valid`).
pub(super) fn mark_valid(
    f: &DepthFrame,
    range: std::ops::Range<usize>,
    bits: &mut [u64],
    simd: Simd,
) -> usize {
    debug_assert!(range.start.is_multiple_of(64));
    crate::kernels::crop::mark_valid_on(simd, f.depth, f.mask, range, bits)
}

/// [`mark_depth_split`] for pixels `range` (starting on a word boundary; `bits` starts at its
/// first pixel), row by row at level `simd` (`kernels::crop::mark_depth_row`).
pub(super) fn mark_depth(
    f: &DepthFrame,
    p: &Projector,
    range: std::ops::Range<usize>,
    b: &[f32; 6],
    bits: &mut [u64],
    simd: Simd,
) -> Result<usize, usize> {
    debug_assert!(range.start.is_multiple_of(64));
    let base = range.start;
    let w = p.width;
    let mut valid = 0;
    let mut i = range.start;
    while i < range.end {
        let (v, u0) = (i / w, i % w);
        let row = i - u0;
        let u1 = w.min(u0 + (range.end - i));
        let px = DepthRow {
            depth: &f.depth[row..row + u1],
            mask: f.mask.map(|m| &m[row..row + u1]),
            cx: p.cx,
            yf: p.row(v),
            ifx: p.ifx,
            inv_s: p.inv_s,
        };
        valid += crate::kernels::crop::mark_depth_row_on(simd, &px, u0..u1, b, bits, i - base)
            .map_err(|u| row + u)?;
        i = row + u1;
    }
    Ok(valid)
}

/// `SELECT_IN_BYTE[b + 256·r]`: position of the `r`-th set bit of byte `b` (8 if none).
pub(super) static SELECT_IN_BYTE: [u8; 2048] = {
    let mut t = [8u8; 2048];
    let mut b = 0;
    while b < 256 {
        let (mut r, mut i) = (0, 0);
        while i < 8 {
            if b >> i & 1 == 1 {
                t[b + 256 * r] = i as u8;
                r += 1;
            }
            i += 1;
        }
        b += 1;
    }
    t
};

/// Position of the `r`-th set bit of `x` (r < popcount), branch-free (Vigna's broadword
/// select): the bytes' running popcounts by one multiply, the byte holding the bit by a
/// comparison in every byte at once, the bit within it from a table.
#[inline]
pub(super) fn select(x: u64, r: u32) -> u32 {
    const ONES: u64 = 0x0101_0101_0101_0101;
    const MSBS: u64 = 0x80 * ONES;
    let mut s = x - ((x >> 1) & 0x5555_5555_5555_5555);
    s = (s & 0x3333_3333_3333_3333) + ((s >> 2) & 0x3333_3333_3333_3333);
    s = (s + (s >> 4)) & 0x0f0f_0f0f_0f0f_0f0f;
    // Byte i: set bits in bytes 0..=i (at most 64: no carry between bytes).
    let sums = s.wrapping_mul(ONES);
    // Bytes whose running count is at most r: the bytes wholly before the bit.
    let before = (((r as u64 * ONES) | MSBS) - sums) & MSBS;
    let place = (((before >> 7).wrapping_mul(ONES) >> 56) * 8) as u32;
    let rank = r - (((sums << 8) >> place) & 0xff) as u32;
    place + SELECT_IN_BYTE[(((x >> place) & 0xff) as usize) | (rank as usize) << 8] as u32
}

/// [`select`] bit by bit (the reference of its test).
#[cfg(test)]
pub(super) fn select_loop(x: u64, r: u32) -> u32 {
    let (mut x, mut r, mut base) = (x, r, 0);
    // Whole bytes first, then bits.
    loop {
        let c = ((x & 0xff) as u8).count_ones();
        if r < c {
            break;
        }
        r -= c;
        x >>= 8;
        base += 8;
    }
    for _ in 0..r {
        x &= x - 1;
    }
    base + x.trailing_zeros()
}
