//! Point-cloud readers: PLY (ascii, binary little/big endian), NPY (N×3 float32/float64), and
//! depth PNG (16-bit) with pinhole intrinsics and an optional workspace mask. Every reader gives
//! camera-frame points `[x, y, z]` in metres and refuses a malformed file with the reason.
//!
//! Depth to points follows EconomicGrasp's `create_point_cloud_from_depth_image`:
//! `z = d / scale`, `x = (u − cx)·z / fx`, `y = (v − cy)·z / fy`, pixels with `d = 0` (and, with
//! a mask, mask = 0) skipped, row-major pixel order.

use std::path::Path;

use crate::kernels::pool::SharedMut;

/// Why an input file was refused.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// The cause is in the message and not also a `source()`, so error chains (`{:#}`) name it
    /// once.
    #[error("cannot read {path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    #[error("{path}: {reason}")]
    Malformed { path: String, reason: String },
    #[error("{0}")]
    Invalid(String),
}

fn malformed(path: &Path, reason: impl Into<String>) -> InputError {
    InputError::Malformed {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, InputError> {
    std::fs::read(path).map_err(|cause| InputError::Io {
        path: path.display().to_string(),
        cause,
    })
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl std::str::FromStr for Intrinsics {
    type Err = InputError;
    /// Parses `fx,fy,cx,cy`.
    fn from_str(s: &str) -> Result<Self, InputError> {
        let v: Vec<f32> = s
            .split(',')
            .map(|t| t.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| {
                InputError::Invalid(format!("intrinsics `{s}`: {e} (want fx,fy,cx,cy)"))
            })?;
        if v.len() != 4 {
            return Err(InputError::Invalid(format!(
                "intrinsics `{s}`: {} numbers, want 4 (fx,fy,cx,cy)",
                v.len()
            )));
        }
        let k = Intrinsics {
            fx: v[0],
            fy: v[1],
            cx: v[2],
            cy: v[3],
        };
        k.validate()?;
        Ok(k)
    }
}

impl Intrinsics {
    pub fn validate(&self) -> Result<(), InputError> {
        let ok = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0;
        if ok {
            Ok(())
        } else {
            Err(InputError::Invalid(format!(
                "intrinsics {self:?}: must be finite with fx, fy > 0"
            )))
        }
    }
}

/// How to turn a depth image into points.
#[derive(Debug, Clone)]
pub struct DepthParams {
    pub intrinsics: Intrinsics,
    /// Depth units per metre (1000 for millimetres).
    pub depth_scale: f32,
    /// Optional workspace mask PNG of the same size (nonzero = keep).
    pub mask: Option<std::path::PathBuf>,
}

/// A 16-bit depth image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u16>,
}

/// Converts a depth image into camera-frame points, writing into `out` (no allocation); returns
/// how many were written. Pixels with zero depth or a zero mask are skipped; points beyond
/// `out.len()` are dropped (size `out` to `w·h` to keep all).
pub fn depth_to_points_into(
    depth: &[u16],
    width: usize,
    height: usize,
    k: &Intrinsics,
    depth_scale: f32,
    mask: Option<&[u8]>,
    out: &mut [[f32; 3]],
) -> usize {
    debug_assert!(depth.len() >= width * height);
    let inv_s = 1.0 / depth_scale;
    let (ifx, ify) = (1.0 / k.fx, 1.0 / k.fy);
    let mut n = 0;
    for v in 0..height {
        let row = &depth[v * width..(v + 1) * width];
        let yf = (v as f32 - k.cy) * ify;
        let mrow = mask.map(|m| &m[v * width..(v + 1) * width]);
        let mut u0 = 0;
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the feature.
                (u0, n) = unsafe { depth_row_avx512(row, mrow, k.cx, yf, ifx, inv_s, out, n) };
            }
        }
        for (u, &d) in row.iter().enumerate().skip(u0) {
            if d == 0 || mask.is_some_and(|m| m[v * width + u] == 0) {
                continue;
            }
            if n == out.len() {
                return n;
            }
            let z = d as f32 * inv_s;
            out[n] = [(u as f32 - k.cx) * z * ifx, yf * z, z];
            n += 1;
        }
    }
    n
}

/// The start of one row of [`depth_to_points_into`] on AVX-512, 16 pixels at a time while
/// `out` has room for 16 more points: valid pixels compressed, then interleaved to xyz by two
/// permutes per output vector. The arithmetic is the scalar loop's (`z = d·(1/s)`,
/// `x = (u − cx)·z·(1/fx)`, `y = yf·z`). Returns (pixels done, points written so far).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn depth_row_avx512(
    row: &[u16],
    mask: Option<&[u8]>,
    cx: f32,
    yf: f32,
    ifx: f32,
    inv_s: f32,
    out: &mut [[f32; 3]],
    mut n: usize,
) -> (usize, usize) {
    use std::arch::x86_64::*;
    // Output float 3j + a is axis a of point j: vector q of the interleaved 48 floats takes
    // floats 16q..16q+16; the first permute picks from (x, y), the second adds z.
    let idx = |q: usize| -> (__m512i, __m512i) {
        let (mut i1, mut i2) = ([0i32; 16], [0i32; 16]);
        for l in 0..16 {
            let g = 16 * q + l;
            let (j, a) = ((g / 3) as i32, g % 3);
            i1[l] = if a == 1 { 16 + j } else { j };
            i2[l] = if a == 2 { 16 + j } else { l as i32 };
        }
        (
            _mm512_loadu_si512(i1.as_ptr() as *const _),
            _mm512_loadu_si512(i2.as_ptr() as *const _),
        )
    };
    let (p0, q0) = idx(0);
    let (p1, q1) = idx(1);
    let (p2, q2) = idx(2);
    let vcx = _mm512_set1_ps(cx);
    let (vyf, vifx, vs) = (
        _mm512_set1_ps(yf),
        _mm512_set1_ps(ifx),
        _mm512_set1_ps(inv_s),
    );
    let lanes = _mm512_setr_ps(
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    );
    let full = row.len() / 16 * 16;
    let mut u = 0;
    while u < full && n + 16 <= out.len() {
        let d = _mm512_cvtepu16_epi32(_mm256_loadu_si256(row.as_ptr().add(u) as *const _));
        let mut valid = _mm512_test_epi32_mask(d, d);
        if let Some(m) = mask {
            let mv = _mm512_cvtepu8_epi32(_mm_loadu_si128(m.as_ptr().add(u) as *const _));
            valid &= _mm512_test_epi32_mask(mv, mv);
        }
        if valid != 0 {
            let z = _mm512_mul_ps(_mm512_cvtepi32_ps(d), vs);
            let uf = _mm512_add_ps(_mm512_set1_ps(u as f32), lanes);
            let x = _mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(uf, vcx), z), vifx);
            let y = _mm512_mul_ps(vyf, z);
            let (x, y, z) = (
                _mm512_maskz_compress_ps(valid, x),
                _mm512_maskz_compress_ps(valid, y),
                _mm512_maskz_compress_ps(valid, z),
            );
            let o = out.as_mut_ptr().add(n) as *mut f32;
            let c = valid.count_ones() as usize;
            let v0 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p0, y), q0, z);
            let v1 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p1, y), q1, z);
            let v2 = _mm512_permutex2var_ps(_mm512_permutex2var_ps(x, p2, y), q2, z);
            // Only the 3c floats of the c points are stored.
            let m = |q: usize| -> u16 {
                let left = (3 * c).saturating_sub(16 * q).min(16);
                ((1u32 << left) - 1) as u16
            };
            _mm512_mask_storeu_ps(o, m(0), v0);
            _mm512_mask_storeu_ps(o.add(16), m(1), v1);
            _mm512_mask_storeu_ps(o.add(32), m(2), v2);
            n += c;
        }
        u += 16;
    }
    (u, n)
}

/// A depth frame handed to the engine as it is (no point cloud made first):
/// [`CropMask::build_depth`] marks the pixels that become kept points in one pass over the
/// image, and only the sampled ones are back-projected, with exactly the arithmetic of
/// [`depth_to_points_into`] (same points, same order as its cloud).
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Row-major depth in sensor units (`width·height` values; 0 = no depth).
    pub depth: &'a [u16],
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    /// Depth units per metre.
    pub depth_scale: f32,
    /// Optional workspace mask, one byte per pixel (0 = drop).
    pub mask: Option<&'a [u8]>,
}

impl DepthFrame<'_> {
    /// Pixels of the frame.
    pub fn pixels(&self) -> usize {
        self.width.saturating_mul(self.height)
    }

    /// Checks the sizes, the intrinsics and the scale.
    pub fn validate(&self) -> Result<(), InputError> {
        let n = self.pixels();
        if self.width.checked_mul(self.height).is_none() || self.depth.len() < n {
            return Err(InputError::Invalid(format!(
                "depth frame {}×{} holds {} values",
                self.width,
                self.height,
                self.depth.len()
            )));
        }
        if let Some(m) = self.mask {
            if m.len() < n {
                return Err(InputError::Invalid(format!(
                    "mask of {} values for a {}×{} depth frame",
                    m.len(),
                    self.width,
                    self.height
                )));
            }
        }
        self.intrinsics.validate()?;
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Err(InputError::Invalid(format!(
                "depth scale {} must be finite and > 0",
                self.depth_scale
            )));
        }
        Ok(())
    }

    /// Whether pixel `i` becomes a point (nonzero depth, inside the mask).
    #[inline]
    fn valid(&self, i: usize) -> bool {
        self.depth[i] != 0 && self.mask.is_none_or(|m| m[i] != 0)
    }

    fn projector(&self) -> Projector {
        let k = &self.intrinsics;
        Projector {
            width: self.width.max(1),
            cx: k.cx,
            cy: k.cy,
            ifx: 1.0 / k.fx,
            ify: 1.0 / k.fy,
            inv_s: 1.0 / self.depth_scale,
        }
    }
}

/// The constants of [`depth_to_points_into`]'s arithmetic for one frame.
#[derive(Debug, Clone, Copy)]
struct Projector {
    width: usize,
    cx: f32,
    cy: f32,
    ifx: f32,
    ify: f32,
    inv_s: f32,
}

impl Projector {
    /// Row factor `(v − cy)/fy`, as [`depth_to_points_into`] computes it per row.
    #[inline]
    fn row(&self, v: usize) -> f32 {
        (v as f32 - self.cy) * self.ify
    }

    /// The point of pixel `(u, row factor yf)` with depth `d`.
    #[inline]
    fn point(&self, u: usize, yf: f32, d: u16) -> [f32; 3] {
        let z = d as f32 * self.inv_s;
        [(u as f32 - self.cx) * z * self.ifx, yf * z, z]
    }

    /// Whether the point of every valid pixel of a `width × height` frame is finite and not at
    /// the origin, so the crop without a box keeps them all. Rounding is monotone, so bounds
    /// computed with the same operations bound every point: `z ≤ 65535·(1/s)`, `|x| ≤
    /// max|u − cx|·z_max·(1/fx)`, `|y| ≤ max|yf|·z_max`, and `r² ≥ z_min²` with `z_min = 1/s`.
    fn always_kept(&self, width: usize, height: usize) -> bool {
        let zmax = 65535.0 * self.inv_s;
        let zmin = self.inv_s;
        let last = (width.max(1) - 1) as f32;
        let du = (0.0 - self.cx).abs().max((last - self.cx).abs());
        let yf = self.row(0).abs().max(self.row(height.max(1) - 1).abs());
        let xmax = du * zmax * self.ifx;
        let ymax = yf * zmax;
        zmax.is_finite() && xmax.is_finite() && ymax.is_finite() && zmin * zmin > 0.0
    }

    /// The point of pixel `i` (row-major) of `depth`.
    #[inline]
    fn at(&self, depth: &[u16], i: usize) -> [f32; 3] {
        let (v, u) = (i / self.width, i % self.width);
        self.point(u, self.row(v), depth[i])
    }
}

/// Which points of a cloud the engine keeps (inside the workspace box, not at the camera
/// origin), as one bit per point, so the sampled points can be taken from the cloud without
/// copying the cropped cloud: [`build`](Self::build) is one pass over the cloud (which also
/// checks that every point is finite), [`nth`](Self::nth) finds the c-th kept point from
/// per-word prefix counts. Allocated once for `max_points` (strided) points.
#[derive(Debug, Clone)]
pub struct CropMask {
    /// Bit k of word k/64: strided point k is kept.
    bits: Vec<u64>,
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
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a prefetch of any address has no effect on memory (SSE is baseline).
            unsafe {
                use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
                _mm_prefetch::<_MM_HINT_T0>(addr(i));
            }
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

#[inline]
fn finite(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

#[inline]
fn keep(p: &[f32; 3], b: &[f32; 6]) -> bool {
    p[0] >= b[0]
        && p[0] <= b[1]
        && p[1] >= b[2]
        && p[1] <= b[3]
        && p[2] >= b[4]
        && p[2] <= b[5]
        && p[0] * p[0] + p[1] * p[1] + p[2] * p[2] > 0.0
}

/// Marks `keep` of every `stride`-th point of `cloud` into `bits` (one per strided point);
/// with stride 1 also checks finiteness (`Err` of the first bad index).
fn mark(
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
const NO_WORKSPACE: [f32; 6] = [
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
];

/// Clouds from which the marking splits in two halves over the pool.
const PARALLEL_POINTS: usize = 1 << 16;

/// [`mark`] with stride 1 on the widest vectors the CPU has; a large cloud in two halves
/// (split on a word boundary) on the pool. `Err` is the first non-finite index either way.
fn mark_split(cloud: &[[f32; 3]], b: &[f32; 6], bits: &mut [u64]) -> Result<(), usize> {
    let n = cloud.len();
    let one = |c: &[[f32; 3]], bits: &mut [u64]| -> Result<(), usize> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the feature.
                return unsafe { mark_avx512(c, b, bits) };
            }
        }
        mark(c, 1, c.len(), b, bits)
    };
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
fn mark_depth_split(
    frame: &DepthFrame,
    n: usize,
    b: &[f32; 6],
    bits: &mut [u64],
) -> Result<usize, usize> {
    let p = frame.projector();
    let plain = *b == NO_WORKSPACE && p.always_kept(frame.width, frame.height);
    let mark = |range: std::ops::Range<usize>, bits: &mut [u64]| match plain {
        true => Ok(mark_valid(frame, range, bits, true)),
        false => mark_depth(frame, &p, range, b, bits, true),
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
/// workspace box): the bits are the valid pixels. Returns their number.
/// `simd`: on AVX-512 where the CPU has it (false: the portable loop, for tests).
fn mark_valid(
    f: &DepthFrame,
    range: std::ops::Range<usize>,
    bits: &mut [u64],
    simd: bool,
) -> usize {
    debug_assert!(range.start.is_multiple_of(64));
    let mut i = range.start;
    #[cfg(target_arch = "x86_64")]
    {
        if simd && std::is_x86_feature_detected!("avx512bw") {
            // SAFETY: the CPU has the feature; the range lies in the (valid) frame.
            i = unsafe { mark_valid_avx512(f, range.clone(), bits) };
        }
    }
    for k in i..range.end {
        let j = k - range.start;
        bits[j / 64] |= (f.valid(k) as u64) << (j % 64);
    }
    bits.iter().map(|w| w.count_ones() as usize).sum()
}

/// [`mark_valid`] on AVX-512 (BW), one word (64 pixels) at a time; returns the first pixel it
/// did not handle.
///
/// # Safety
/// The CPU has AVX-512BW; `range` lies in the frame and `bits` covers it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn mark_valid_avx512(
    f: &DepthFrame,
    range: std::ops::Range<usize>,
    bits: &mut [u64],
) -> usize {
    use std::arch::x86_64::*;
    let d = f.depth.as_ptr();
    let mut i = range.start;
    let mut w = 0;
    while i + 64 <= range.end {
        let lo = _mm512_loadu_si512(d.add(i) as *const _);
        let hi = _mm512_loadu_si512(d.add(i + 32) as *const _);
        let mut m = (_mm512_test_epi16_mask(lo, lo) as u64)
            | ((_mm512_test_epi16_mask(hi, hi) as u64) << 32);
        if let Some(mask) = f.mask {
            let mv = _mm512_loadu_si512(mask.as_ptr().add(i) as *const _);
            m &= _mm512_test_epi8_mask(mv, mv);
        }
        bits[w] = m;
        w += 1;
        i += 64;
    }
    i
}

/// Ors a 16-bit mask into `bits` at bit `at`.
#[inline]
fn or16(bits: &mut [u64], at: usize, m: u16) {
    let (w, s) = (at / 64, at % 64);
    bits[w] |= (m as u64) << s;
    if s > 48 {
        bits[w + 1] |= (m as u64) >> (64 - s);
    }
}

/// [`mark_depth_split`] for pixels `range` (starting on a word boundary; `bits` starts at its
/// first pixel), row by row on the widest vectors the CPU has (`simd`; false: the portable
/// loop, for tests), the rest pixel by pixel.
fn mark_depth(
    f: &DepthFrame,
    p: &Projector,
    range: std::ops::Range<usize>,
    b: &[f32; 6],
    bits: &mut [u64],
    simd: bool,
) -> Result<usize, usize> {
    debug_assert!(range.start.is_multiple_of(64));
    let base = range.start;
    let w = p.width;
    let mut valid = 0;
    let mut i = range.start;
    #[cfg(target_arch = "x86_64")]
    let avx512 = simd && std::is_x86_feature_detected!("avx512f");
    while i < range.end {
        let (v, u0) = (i / w, i % w);
        let row = i - u0;
        let u1 = w.min(u0 + (range.end - i));
        let yf = p.row(v);
        let mut u = u0;
        #[cfg(target_arch = "x86_64")]
        {
            if avx512 {
                // SAFETY: the CPU has the feature; pixels row+u0..row+u1 are in the frame.
                (u, valid) = unsafe { mark_depth_avx512(f, p, row, u0, u1, yf, b, bits, base) }
                    .map(|(u, c)| (u, valid + c))?;
            }
        }
        for u in u..u1 {
            let k = row + u;
            if !f.valid(k) {
                continue;
            }
            valid += 1;
            let q = p.point(u, yf, f.depth[k]);
            if !finite(&q) {
                return Err(k);
            }
            bits[(k - base) / 64] |= (keep(&q, b) as u64) << ((k - base) % 64);
        }
        i = row + u1;
    }
    Ok(valid)
}

/// Pixels `row + u0 .. row + u1` of [`mark_depth`] on AVX-512, 16 at a time: the points of
/// [`depth_row_avx512`] (same arithmetic), the finiteness check and the comparisons of
/// [`mark_avx512`]. Returns (the first pixel it did not handle, valid pixels seen), or `Err`
/// of the first pixel whose point is not finite.
///
/// # Safety
/// The CPU has AVX-512F; the pixels lie in the (valid) frame and `bits` covers them from `base`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn mark_depth_avx512(
    f: &DepthFrame,
    p: &Projector,
    row: usize,
    u0: usize,
    u1: usize,
    yf: f32,
    b: &[f32; 6],
    bits: &mut [u64],
    base: usize,
) -> Result<(usize, usize), usize> {
    use std::arch::x86_64::*;
    let (vcx, vyf, vifx, vs) = (
        _mm512_set1_ps(p.cx),
        _mm512_set1_ps(yf),
        _mm512_set1_ps(p.ifx),
        _mm512_set1_ps(p.inv_s),
    );
    let lanes = _mm512_setr_ps(
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    );
    let exp = _mm512_set1_epi32(0x7f80_0000);
    let bv = b.map(|v| _mm512_set1_ps(v));
    let zero = _mm512_setzero_ps();
    let (dp, mp) = (
        f.depth.as_ptr().add(row),
        f.mask.map(|m| m.as_ptr().add(row)),
    );
    let mut valid = 0;
    let mut u = u0;
    while u + 16 <= u1 {
        let d = _mm512_cvtepu16_epi32(_mm256_loadu_si256(dp.add(u) as *const _));
        let mut m = _mm512_test_epi32_mask(d, d);
        if let Some(mp) = mp {
            let mv = _mm512_cvtepu8_epi32(_mm_loadu_si128(mp.add(u) as *const _));
            m &= _mm512_test_epi32_mask(mv, mv);
        }
        if m != 0 {
            valid += m.count_ones() as usize;
            let z = _mm512_mul_ps(_mm512_cvtepi32_ps(d), vs);
            let uf = _mm512_add_ps(_mm512_set1_ps(u as f32), lanes);
            let x = _mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(uf, vcx), z), vifx);
            let y = _mm512_mul_ps(vyf, z);
            let bad = |v: __m512| {
                let e = _mm512_and_si512(_mm512_castps_si512(v), exp);
                _mm512_mask_cmpeq_epi32_mask(m, e, exp)
            };
            let bad = bad(x) | bad(y) | bad(z);
            if bad != 0 {
                return Err(row + u + bad.trailing_zeros() as usize);
            }
            let r2 = _mm512_add_ps(
                _mm512_add_ps(_mm512_mul_ps(x, x), _mm512_mul_ps(y, y)),
                _mm512_mul_ps(z, z),
            );
            m &= _mm512_cmp_ps_mask::<_CMP_GT_OQ>(r2, zero);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, bv[0])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(x, bv[1]);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, bv[2])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, bv[3]);
            m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, bv[4])
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, bv[5]);
            or16(bits, row + u - base, m);
        }
        u += 16;
    }
    Ok((u, valid))
}

/// [`mark`] for stride 1 on AVX-512: 16 points (three vectors) at a time, deinterleaved by
/// two permutes per axis; the same comparisons and the same `x·x + y·y + z·z` (no FMA).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mark_avx512(cloud: &[[f32; 3]], b: &[f32; 6], bits: &mut [u64]) -> Result<(), usize> {
    use std::arch::x86_64::*;
    let full = cloud.len() / 16 * 16;
    let f = cloud.as_ptr() as *const f32;
    // Axis a of point j is float 3j + a: the first permute takes what lies in the first two
    // vectors (indices < 32), the second fills the rest from the third vector.
    let idx = |a: i32| -> (__m512i, __m512i, u16) {
        let mut i1 = [0i32; 16];
        let mut i2 = [0i32; 16];
        let mut from_third = 0u16;
        for j in 0..16 {
            let g = 3 * j as i32 + a;
            if g < 32 {
                i1[j] = g;
                i2[j] = j as i32;
            } else {
                i2[j] = 16 + (g - 32);
                from_third |= 1 << j;
            }
        }
        (
            _mm512_loadu_si512(i1.as_ptr() as *const _),
            _mm512_loadu_si512(i2.as_ptr() as *const _),
            from_third,
        )
    };
    let (x1, x2, _) = idx(0);
    let (y1, y2, _) = idx(1);
    let (z1, z2, _) = idx(2);
    let exp = _mm512_set1_epi32(0x7f80_0000);
    let bv = b.map(|v| _mm512_set1_ps(v));
    let zero = _mm512_setzero_ps();
    let mut k = 0;
    while k < full {
        let a0 = _mm512_loadu_ps(f.add(3 * k));
        let a1 = _mm512_loadu_ps(f.add(3 * k + 16));
        let a2 = _mm512_loadu_ps(f.add(3 * k + 32));
        // Not finite: all exponent bits set.
        let bad = |v: __m512| {
            let e = _mm512_and_si512(_mm512_castps_si512(v), exp);
            _mm512_cmpeq_epi32_mask(e, exp)
        };
        if (bad(a0) | bad(a1) | bad(a2)) != 0 {
            let i = cloud[k..k + 16]
                .iter()
                .position(|p| !finite(p))
                .unwrap_or(0);
            return Err(k + i);
        }
        let x = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, x1, a1), x2, a2);
        let y = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, y1, a1), y2, a2);
        let z = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a0, z1, a1), z2, a2);
        let r2 = _mm512_add_ps(
            _mm512_add_ps(_mm512_mul_ps(x, x), _mm512_mul_ps(y, y)),
            _mm512_mul_ps(z, z),
        );
        let mut m = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(r2, zero);
        m &=
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, bv[0]) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(x, bv[1]);
        m &=
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, bv[2]) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, bv[3]);
        m &=
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, bv[4]) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, bv[5]);
        bits[k / 64] |= (m as u64) << (k % 64);
        k += 16;
    }
    for (j, p) in cloud[full..].iter().enumerate() {
        let k = full + j;
        if !finite(p) {
            return Err(k);
        }
        bits[k / 64] |= (keep(p, b) as u64) << (k % 64);
    }
    Ok(())
}

/// `SELECT_IN_BYTE[b + 256·r]`: position of the `r`-th set bit of byte `b` (8 if none).
static SELECT_IN_BYTE: [u8; 2048] = {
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
fn select(x: u64, r: u32) -> u32 {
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
fn select_loop(x: u64, r: u32) -> u32 {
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

/// Reads a point cloud, choosing the reader by extension (`.ply`, `.npy`, `.png`; a PNG needs
/// `depth`).
pub fn read_points(path: &Path, depth: Option<&DepthParams>) -> Result<Vec<[f32; 3]>, InputError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "ply" => read_ply(path),
        "npy" => read_npy_points(path),
        "png" => {
            let p = depth.ok_or_else(|| {
                InputError::Invalid(format!(
                    "{}: a depth PNG needs --intrinsics fx,fy,cx,cy",
                    path.display()
                ))
            })?;
            read_depth_points(path, p)
        }
        _ => Err(InputError::Invalid(format!(
            "{}: unknown input type (want .ply, .npy or a depth .png)",
            path.display()
        ))),
    }
}

/// Reads a depth PNG (+ optional mask) into points.
pub fn read_depth_points(path: &Path, p: &DepthParams) -> Result<Vec<[f32; 3]>, InputError> {
    p.intrinsics.validate()?;
    if !(p.depth_scale.is_finite() && p.depth_scale > 0.0) {
        return Err(InputError::Invalid(format!(
            "depth scale {} must be finite and > 0",
            p.depth_scale
        )));
    }
    let d = read_depth_png(path)?;
    let mask = match &p.mask {
        Some(m) => Some((m, WorkspaceMask::read(m)?)),
        None => None,
    };
    let mask = match &mask {
        Some((m, w)) => Some(w.fit(m, d.width, d.height)?),
        None => None,
    };
    let mut out = vec![[0f32; 3]; d.width * d.height];
    let n = depth_to_points_into(
        &d.data,
        d.width,
        d.height,
        &p.intrinsics,
        p.depth_scale,
        mask,
        &mut out,
    );
    out.truncate(n);
    Ok(out)
}

fn decode_png(bytes: &[u8]) -> Result<(png::OutputInfo, Vec<u8>), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec
        .read_info()
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("corrupt PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

/// Reads a single-channel 16-bit PNG (depth in sensor units).
pub fn read_depth_png(path: &Path) -> Result<DepthImage, InputError> {
    parse_depth_png(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// [`read_depth_png`] of a file's bytes.
pub fn parse_depth_png(bytes: &[u8]) -> Result<DepthImage, String> {
    let (info, buf) = decode_png(bytes)?;
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(format!(
            "depth PNG must be 16-bit grayscale, this one is {:?} {:?}",
            info.color_type, info.bit_depth
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let data: Vec<u16> = buf
        .chunks_exact(2)
        .take(w * h)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    if data.len() != w * h {
        return Err("PNG data shorter than its size".into());
    }
    Ok(DepthImage {
        width: w,
        height: h,
        data,
    })
}

/// A workspace mask (`--workspace-mask`): one byte per pixel of a depth image of its size,
/// nonzero = keep. Read once; a depth image of another size cannot use it.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkspaceMask {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl WorkspaceMask {
    /// Reads a mask PNG ([`read_mask_png`]).
    pub fn read(path: &Path) -> Result<WorkspaceMask, InputError> {
        let (width, height, data) = read_mask_png(path)?;
        Ok(WorkspaceMask {
            width,
            height,
            data,
        })
    }

    /// The mask for a depth image of `width × height`, or `None` when the sizes differ.
    /// Allocates nothing (for frames that arrive while serving).
    pub fn for_size(&self, width: usize, height: usize) -> Option<&[u8]> {
        ((width, height) == (self.width, self.height)).then_some(&self.data[..])
    }

    /// [`WorkspaceMask::for_size`] for a depth file: a size mismatch is an error naming both
    /// sizes and the mask's `path`.
    pub fn fit(&self, path: &Path, width: usize, height: usize) -> Result<&[u8], InputError> {
        self.for_size(width, height).ok_or_else(|| {
            malformed(
                path,
                format!(
                    "mask is {}×{}, the depth image is {width}×{height}",
                    self.width, self.height
                ),
            )
        })
    }
}

/// Reads a mask PNG of any type: a pixel is kept when any of its channels (alpha excluded) is
/// nonzero. Returns (width, height, one byte per pixel, 0 or 1).
pub fn read_mask_png(path: &Path) -> Result<(usize, usize, Vec<u8>), InputError> {
    parse_mask_png(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// [`read_mask_png`] of a file's bytes.
pub fn parse_mask_png(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let (info, buf) = decode_png(bytes)?;
    let (w, h) = (info.width as usize, info.height as usize);
    if info.bit_depth != png::BitDepth::Eight && info.bit_depth != png::BitDepth::Sixteen {
        // Sub-byte depths: the row stride is packed; handle grayscale 1/2/4-bit.
        if info.color_type != png::ColorType::Grayscale {
            return Err(format!(
                "unsupported mask PNG {:?} {:?}",
                info.color_type, info.bit_depth
            ));
        }
        let bits = info.bit_depth as usize;
        let stride = info.line_size;
        let mut out = vec![0u8; w * h];
        for v in 0..h {
            for u in 0..w {
                let bit = u * bits;
                let byte = buf[v * stride + bit / 8];
                let val = (byte >> (8 - bits - bit % 8)) & ((1 << bits) - 1) as u8;
                out[v * w + u] = (val != 0) as u8;
            }
        }
        return Ok((w, h, out));
    }
    let bytes_per_sample = if info.bit_depth == png::BitDepth::Sixteen {
        2
    } else {
        1
    };
    let (channels, colour) = match info.color_type {
        png::ColorType::Grayscale => (1, 1),
        png::ColorType::GrayscaleAlpha => (2, 1),
        png::ColorType::Rgb => (3, 3),
        png::ColorType::Rgba => (4, 3),
        png::ColorType::Indexed => (1, 1),
    };
    let px = channels * bytes_per_sample;
    if buf.len() < w * h * px {
        return Err("PNG data shorter than its size".into());
    }
    let out = buf
        .chunks_exact(px)
        .take(w * h)
        .map(|p| p[..colour * bytes_per_sample].iter().any(|&b| b != 0) as u8)
        .collect();
    Ok((w, h, out))
}

/// An n-dimensional array read from a `.npy` file, converted to f32.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Parses `.npy` bytes holding float32 or float64 (either byte order), C order.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (hlen, hstart) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes
        .get(hstart..hstart + hlen)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let field = |key: &str| -> Result<&str, String> {
        let i = header
            .find(&format!("'{key}'"))
            .ok_or(format!("header has no '{key}'"))?;
        let rest = &header[i + key.len() + 2..];
        let rest = rest.trim_start().strip_prefix(':').ok_or("bad header")?;
        Ok(rest.trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or("bad descr")?;
    let (big, size) = match descr {
        "<f4" | "|f4" | "=f4" => (false, 4),
        ">f4" => (true, 4),
        "<f8" | "|f8" | "=f8" => (false, 8),
        ">f8" => (true, 8),
        d => return Err(format!("dtype '{d}' (want float32 or float64)")),
    };
    if field("fortran_order")?.starts_with("True") {
        return Err("Fortran-order arrays are not supported (save with C order)".into());
    }
    let shape_s = field("shape")?;
    let shape_s = shape_s
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("bad shape")?;
    let shape: Vec<usize> = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry '{s}'"))
        })
        .collect::<Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &b| a.checked_mul(b))
        .ok_or("shape overflows")?;
    let data = &bytes[hstart + hlen..];
    let need = n.checked_mul(size).ok_or("shape overflows")?;
    if data.len() < need {
        return Err(format!(
            "truncated: shape {shape:?} needs {need} data bytes, file has {}",
            data.len()
        ));
    }
    let data = &data[..need];
    let values = if size == 4 {
        data.chunks_exact(4)
            .map(|c| {
                let a = [c[0], c[1], c[2], c[3]];
                if big {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }
            })
            .collect()
    } else {
        data.chunks_exact(8)
            .map(|c| {
                let a: [u8; 8] = c.try_into().unwrap();
                (if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                }) as f32
            })
            .collect()
    };
    Ok(NpyArray {
        shape,
        data: values,
    })
}

/// Reads an (N, 3) float32/float64 `.npy` point cloud.
pub fn read_npy_points(path: &Path) -> Result<Vec<[f32; 3]>, InputError> {
    let a = parse_npy(&read_file(path)?).map_err(|r| malformed(path, r))?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(malformed(
            path,
            format!("array shape {:?}, want (N, 3)", a.shape),
        ));
    }
    Ok(a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => PlyType::I8,
            "uchar" | "uint8" => PlyType::U8,
            "short" | "int16" => PlyType::I16,
            "ushort" | "uint16" => PlyType::U16,
            "int" | "int32" => PlyType::I32,
            "uint" | "uint32" => PlyType::U32,
            "float" | "float32" => PlyType::F32,
            "double" | "float64" => PlyType::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            PlyType::I8 | PlyType::U8 => 1,
            PlyType::I16 | PlyType::U16 => 2,
            PlyType::I32 | PlyType::U32 | PlyType::F32 => 4,
            PlyType::F64 => 8,
        }
    }
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            PlyType::I8 => b[0] as i8 as f64,
            PlyType::U8 => b[0] as f64,
            PlyType::I16 => rd!(i16, 2),
            PlyType::U16 => rd!(u16, 2),
            PlyType::I32 => rd!(i32, 4),
            PlyType::U32 => rd!(u32, 4),
            PlyType::F32 => rd!(f32, 4),
            PlyType::F64 => rd!(f64, 8),
        }
    }
}

#[derive(Debug, Clone)]
enum PlyProp {
    Scalar(String, PlyType),
    /// Name, count type, item type.
    List(String, PlyType, PlyType),
}

#[derive(Debug, Clone)]
struct PlyElement {
    name: String,
    count: usize,
    props: Vec<PlyProp>,
}

/// Reads the vertices (x, y, z) of a PLY file; other properties and elements are skipped.
pub fn read_ply(path: &Path) -> Result<Vec<[f32; 3]>, InputError> {
    parse_ply(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// Parses PLY bytes (ascii, binary_little_endian or binary_big_endian) into vertex positions.
pub fn parse_ply(bytes: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    parse_ply_elements(bytes, false).map(|(v, _)| v)
}

/// Vertex positions and face index lists of a PLY file.
pub type PlyMesh = (Vec<[f32; 3]>, Vec<Vec<u32>>);

/// A PLY mesh: vertex positions and the `face` element's index lists (`vertex_indices` or
/// `vertex_index`), polygons as given. The exporter's mesh loader builds on this.
pub fn parse_ply_mesh(bytes: &[u8]) -> Result<PlyMesh, String> {
    parse_ply_elements(bytes, true)
}

/// Where the reader stores what it keeps: the vertex element's xyz columns and, when faces are
/// wanted, the face element and its index-list property.
struct PlyTargets {
    vertex: usize,
    xyz: [usize; 3],
    face: Option<(usize, usize)>,
}

impl PlyTargets {
    /// Elements past this one are not read.
    fn last(&self) -> usize {
        self.face.map_or(self.vertex, |(f, _)| f.max(self.vertex))
    }
}

fn parse_ply_elements(bytes: &[u8], want_faces: bool) -> Result<PlyMesh, String> {
    if !bytes.starts_with(b"ply") {
        return Err("not a PLY file (no `ply` magic)".into());
    }
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or("no `end_header` line")?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "header is not text")?;
    let mut body = end + 10;
    // The header ends with "end_header\n" (or "\r\n").
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for line in header.lines().skip(1) {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.first().copied() {
            Some("format") => format = t.get(1).map(|s| s.to_string()),
            Some("element") => {
                if t.len() != 3 {
                    return Err(format!("bad element line `{line}`"));
                }
                let count = t[2]
                    .parse()
                    .map_err(|_| format!("bad element count in `{line}`"))?;
                elements.push(PlyElement {
                    name: t[1].to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let bad = || format!("bad property line `{line}`");
                if t.get(1) == Some(&"list") {
                    if t.len() != 5 {
                        return Err(bad());
                    }
                    el.props.push(PlyProp::List(
                        t[4].to_string(),
                        PlyType::parse(t[2]).ok_or_else(bad)?,
                        PlyType::parse(t[3]).ok_or_else(bad)?,
                    ));
                } else {
                    if t.len() != 3 {
                        return Err(bad());
                    }
                    el.props.push(PlyProp::Scalar(
                        t[2].to_string(),
                        PlyType::parse(t[1]).ok_or_else(bad)?,
                    ));
                }
            }
            _ => {} // comment, obj_info, blank
        }
    }
    let format = format.ok_or("no `format` line")?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or("no `vertex` element")?;
    let pos = |name: &str| {
        elements[vi]
            .props
            .iter()
            .position(|p| matches!(p, PlyProp::Scalar(n, _) if n == name))
            .ok_or(format!("vertex has no `{name}` property"))
    };
    let face = if want_faces {
        let fi = elements
            .iter()
            .position(|e| e.name == "face")
            .ok_or("no `face` element")?;
        let pi = elements[fi]
            .props
            .iter()
            .position(|p| matches!(p, PlyProp::List(n, ..) if n == "vertex_indices" || n == "vertex_index"))
            .ok_or("face has no `vertex_indices` list")?;
        Some((fi, pi))
    } else {
        None
    };
    let targets = PlyTargets {
        vertex: vi,
        xyz: [pos("x")?, pos("y")?, pos("z")?],
        face,
    };
    let data = &bytes[body..];
    match format.as_str() {
        "ascii" => ply_ascii(data, &elements, &targets),
        "binary_little_endian" => ply_binary(data, &elements, &targets, false),
        "binary_big_endian" => ply_binary(data, &elements, &targets, true),
        f => Err(format!("unknown PLY format `{f}`")),
    }
}

fn ply_ascii(data: &[u8], elements: &[PlyElement], t: &PlyTargets) -> Result<PlyMesh, String> {
    let (vi, xyz) = (t.vertex, t.xyz);
    let text = std::str::from_utf8(data).map_err(|_| "ascii body is not text")?;
    let mut tokens = text.split_ascii_whitespace();
    let mut next = |what: &str| -> Result<f64, String> {
        let t = tokens
            .next()
            .ok_or(format!("truncated: body ends inside {what}"))?;
        t.parse::<f64>()
            .map_err(|_| format!("bad number `{t}` in {what}"))
    };
    let mut out = Vec::new();
    let mut faces = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        if ei > t.last() {
            break;
        }
        if ei == vi {
            out.reserve(el.count);
        }
        for r in 0..el.count {
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                let keep_list = t.face == Some((ei, pi));
                match prop {
                    PlyProp::Scalar(..) => {
                        let v = next(&format!("{} {r}", el.name))?;
                        if ei == vi {
                            if let Some(k) = xyz.iter().position(|&x| x == pi) {
                                p[k] = v as f32;
                            }
                        }
                    }
                    PlyProp::List(..) => {
                        let n = next(&format!("{} {r}", el.name))?;
                        if !(n >= 0.0 && n.fract() == 0.0) {
                            return Err(format!("bad list count {n} in {} {r}", el.name));
                        }
                        let mut f = Vec::with_capacity(if keep_list { n as usize } else { 0 });
                        for _ in 0..n as usize {
                            let i = next(&format!("{} {r}", el.name))?;
                            if keep_list {
                                f.push(i as u32);
                            }
                        }
                        if keep_list {
                            faces.push(f);
                        }
                    }
                }
            }
            if ei == vi {
                out.push(p);
            }
        }
    }
    Ok((out, faces))
}

fn ply_binary(
    data: &[u8],
    elements: &[PlyElement],
    t: &PlyTargets,
    big: bool,
) -> Result<PlyMesh, String> {
    let (vi, xyz) = (t.vertex, t.xyz);
    let mut at = 0usize;
    let mut out = Vec::new();
    let mut faces = Vec::new();
    let trunc = |el: &PlyElement, r: usize| format!("truncated: data ends inside {} {r}", el.name);
    for (ei, el) in elements.iter().enumerate() {
        if ei > t.last() {
            break;
        }
        let fixed: Option<usize> = el
            .props
            .iter()
            .map(|p| match p {
                PlyProp::Scalar(_, t) => Some(t.size()),
                PlyProp::List(..) => None,
            })
            .sum();
        if ei < vi && t.face.is_none_or(|(f, _)| ei != f) {
            if let Some(sz) = fixed {
                at = el
                    .count
                    .checked_mul(sz)
                    .and_then(|n| n.checked_add(at))
                    .filter(|&e| e <= data.len())
                    .ok_or_else(|| trunc(el, el.count))?;
                continue;
            }
        }
        if ei == vi {
            let need = fixed
                .map(|s| s.saturating_mul(el.count))
                .unwrap_or(el.count);
            if need > data.len() - at {
                return Err(format!(
                    "truncated: {} vertices need at least {need} bytes, {} left",
                    el.count,
                    data.len() - at
                ));
            }
            out.reserve(el.count);
        }
        for r in 0..el.count {
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                match prop {
                    PlyProp::Scalar(_, t) => {
                        let b = data.get(at..at + t.size()).ok_or_else(|| trunc(el, r))?;
                        if ei == vi {
                            if let Some(k) = xyz.iter().position(|&x| x == pi) {
                                p[k] = t.read(b, big) as f32;
                            }
                        }
                        at += t.size();
                    }
                    PlyProp::List(_, ct, vt) => {
                        let b = data.get(at..at + ct.size()).ok_or_else(|| trunc(el, r))?;
                        let n = ct.read(b, big);
                        if n < 0.0 {
                            return Err(format!("negative list count in {} {r}", el.name));
                        }
                        let start = at + ct.size();
                        at = start + n as usize * vt.size();
                        if at > data.len() {
                            return Err(trunc(el, r));
                        }
                        if t.face == Some((ei, pi)) {
                            faces.push(
                                data[start..at]
                                    .chunks_exact(vt.size())
                                    .map(|c| vt.read(c, big) as u32)
                                    .collect(),
                            );
                        }
                    }
                }
            }
            if ei == vi {
                out.push(p);
            }
        }
    }
    Ok((out, faces))
}

#[cfg(test)]
mod tests {
    /// A missing file's error chain (as the binaries print it, `{:#}`) names the cause once.
    #[test]
    fn missing_file_error_names_its_cause_once() {
        let e = read_points(std::path::Path::new("/nonexistent/x.ply"), None).unwrap_err();
        let chain = format!("{:#}", anyhow::Error::new(e));
        assert_eq!(chain.matches("No such file").count(), 1, "{chain}");
        assert!(chain.contains("/nonexistent/x.ply"), "{chain}");
    }

    use super::*;

    use crate::output::npy_bytes;

    #[test]
    fn npy_f32_f64_and_errors() {
        let f: Vec<u8> = [1f32, 2., 3., 4., 5., 6.]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse_npy(&npy_bytes("<f4", &[2, 3], &f)).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, vec![1., 2., 3., 4., 5., 6.]);
        let d: Vec<u8> = [0.5f64, -1.25, 3.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let a = parse_npy(&npy_bytes(">f8", &[1, 3], &d)).unwrap();
        assert_eq!(a.data, vec![0.5, -1.25, 3.0]);
        assert!(parse_npy(&npy_bytes("<i4", &[2, 3], &f))
            .unwrap_err()
            .contains("'<i4'"));
        assert!(parse_npy(&npy_bytes("<f4", &[3, 3], &f))
            .unwrap_err()
            .contains("truncated"));
        assert!(parse_npy(b"hello world").unwrap_err().contains("magic"));
        let mut fortran = npy_bytes("<f4", &[2, 3], &f);
        let i = fortran.windows(5).position(|w| w == b"False").unwrap();
        fortran[i..i + 5].copy_from_slice(b"True ");
        assert!(parse_npy(&fortran).unwrap_err().contains("Fortran"));
    }

    #[test]
    fn npy_file_shape_checked() {
        let dir = std::env::temp_dir().join(format!("econgrasp-input-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let f: Vec<u8> = [1f32, 2., 3., 4.]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        std::fs::write(&p, npy_bytes("<f4", &[4], &f)).unwrap();
        let e = read_npy_points(&p).unwrap_err().to_string();
        assert!(e.contains("shape [4], want (N, 3)"), "{e}");
        std::fs::write(&p, npy_bytes("<f4", &[0, 3], &[])).unwrap();
        assert_eq!(read_npy_points(&p).unwrap(), Vec::<[f32; 3]>::new());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn ply_ascii_with_extra_properties_and_faces() {
        let s = "ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float y\n\
                 property uchar red\nproperty float x\nproperty double z\n\
                 element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                 1.5 255 2.5 3.5\n-1 0 -2 -3\n3 0 1 1\n";
        let p = parse_ply(s.as_bytes()).unwrap();
        assert_eq!(p, vec![[2.5, 1.5, 3.5], [-2.0, -1.0, -3.0]]);
        let trunc = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                     property float z\nend_header\n1 2 3\n4 5\n";
        assert!(parse_ply(trunc.as_bytes())
            .unwrap_err()
            .contains("truncated"));
        assert!(parse_ply(b"plx").unwrap_err().contains("magic"));
        let noz = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        assert!(parse_ply(noz.as_bytes()).unwrap_err().contains("`z`"));
    }

    #[test]
    fn ply_binary_skips_leading_elements() {
        let mut v = b"ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float a\n\
                      element meta 1\nproperty list uchar int ids\n\
                      element vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
                      property uchar alpha\nend_header\n"
            .to_vec();
        v.extend(7f32.to_le_bytes());
        v.push(2);
        v.extend(1i32.to_le_bytes());
        v.extend(2i32.to_le_bytes());
        for p in [[0.1f64, 0.2, 0.3], [1.0, -2.0, 4.0]] {
            for c in p {
                v.extend(c.to_le_bytes());
            }
            v.push(9);
        }
        assert_eq!(
            parse_ply(&v).unwrap(),
            vec![[0.1, 0.2, 0.3], [1.0, -2.0, 4.0]]
        );
        let e = parse_ply(&v[..v.len() - 5]).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
    }

    fn close(a: &[[f32; 3]], b: &[[f32; 3]]) {
        assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
        for (p, q) in a.iter().zip(b) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn depth_to_points_formula_and_mask() {
        // 3×2 image, depth in mm.
        let depth = [0u16, 1000, 2000, 500, 0, 1500];
        let k = Intrinsics {
            fx: 100.0,
            fy: 200.0,
            cx: 1.0,
            cy: 0.5,
        };
        let mut out = [[0f32; 3]; 6];
        let n = depth_to_points_into(&depth, 3, 2, &k, 1000.0, None, &mut out);
        assert_eq!(n, 4);
        // (u=1, v=0, d=1000): z=1, x=0, y=(0−0.5)·1/200; (u=2, v=0, d=2000): x=(2−1)·2/100;
        // (u=0, v=1, d=500): x=(0−1)·0.5/100, y=0.5·0.5/200; (u=2, v=1, d=1500).
        close(
            &out[..4],
            &[
                [0.0, -0.0025, 1.0],
                [0.02, -0.005, 2.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        let mask = [1u8, 1, 0, 1, 1, 1];
        let n = depth_to_points_into(&depth, 3, 2, &k, 1000.0, Some(&mask), &mut out);
        assert_eq!(n, 3);
        close(
            &out[..3],
            &[
                [0.0, -0.0025, 1.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        // A short output buffer truncates, never overflows.
        let mut small = [[0f32; 3]; 2];
        assert_eq!(
            depth_to_points_into(&depth, 3, 2, &k, 1000.0, None, &mut small),
            2
        );
        assert!("1,2,3".parse::<Intrinsics>().is_err());
        assert!("1,2,3,x".parse::<Intrinsics>().is_err());
        assert!("0,2,3,4".parse::<Intrinsics>().is_err());
        assert_eq!(
            "631.5, 631.2,638.4,366.5".parse::<Intrinsics>().unwrap(),
            Intrinsics {
                fx: 631.5,
                fy: 631.2,
                cx: 638.4,
                cy: 366.5
            }
        );
    }

    /// The crop mask keeps exactly the points the plain filter keeps, finds the c-th one, and
    /// reports the first non-finite point, on every path (AVX-512 or not, strided or not).
    #[test]
    fn crop_mask_matches_the_plain_filter() {
        let u = crate::golden::uniform(5, 3 * 5000);
        let mut cloud: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, 0.5 + c[2] as f32])
            .collect();
        for i in (0..cloud.len()).step_by(37) {
            cloud[i] = [0.0; 3];
        }
        cloud[100] = [0.25, -0.5, 0.75]; // on the box's bounds: kept
        let ws = [-0.5, 0.25, -0.5, 0.5, 0.0, 0.75];
        let mut m = CropMask::new(5000);
        for n in [5000usize, 4999, 63, 64, 65, 17, 1, 0] {
            let cloud = &cloud[..n];
            for (stride, box_) in [(1, None), (1, Some(ws)), (3, Some(ws)), (2, None)] {
                let want: Vec<usize> = (0..n)
                    .step_by(stride)
                    .filter(|&i| keep(&cloud[i], &box_.unwrap_or(NO_WORKSPACE)))
                    .collect();
                assert_eq!(
                    m.build(cloud, stride, box_),
                    Ok(want.len()),
                    "n={n} stride={stride}"
                );
                assert_eq!(m.iter().collect::<Vec<_>>(), want);
                if stride == 1 {
                    // The portable marking gives the same bits as the one `build` chose.
                    let b = box_.unwrap_or(NO_WORKSPACE);
                    let mut bits = vec![0u64; n.div_ceil(64)];
                    mark(cloud, 1, n, &b, &mut bits).unwrap();
                    assert_eq!(bits, m.bits);
                }
                for (c, &i) in want.iter().enumerate() {
                    assert_eq!(m.nth(c), i, "n={n} c={c}");
                }
            }
        }
        let mut bad = cloud.clone();
        bad[4000][2] = f32::NAN;
        bad[4500][0] = f32::INFINITY;
        assert_eq!(m.build(&bad, 1, None), Err(4000));
        assert_eq!(m.build(&bad, 7, Some(ws)), Err(4000));
        bad[3][1] = f32::NEG_INFINITY;
        assert_eq!(m.build(&bad, 1, None), Err(3));
        assert_eq!(
            mark(&bad, 1, bad.len(), &NO_WORKSPACE, &mut vec![0; 100]),
            Err(3)
        );
        assert!(cloud.iter().any(|p| !keep(p, &ws)) && cloud.iter().any(|p| keep(p, &ws)));
    }

    /// A cloud large enough to be marked in two halves on the pool.
    #[test]
    fn crop_mask_split_over_the_pool() {
        let n = PARALLEL_POINTS * 2 + 77;
        let u = crate::golden::uniform(6, 3 * n);
        let mut cloud: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect();
        for i in (0..n).step_by(101) {
            cloud[i] = [0.0; 3];
        }
        let ws = [-0.5, 0.25, -0.5, 0.5, -0.2, 0.75];
        let want: Vec<usize> = (0..n).filter(|&i| keep(&cloud[i], &ws)).collect();
        let mut m = CropMask::new(n);
        assert_eq!(m.build(&cloud, 1, Some(ws)), Ok(want.len()));
        assert!(m.iter().eq(want.iter().copied()));
        for c in (0..want.len()).step_by(97) {
            assert_eq!(m.nth(c), want[c]);
        }
        let picks: Vec<u32> = (0..want.len() as u32).rev().step_by(13).collect();
        let mut got = Vec::new();
        m.gather(&cloud, &picks, &mut got);
        assert!(got
            .iter()
            .eq(picks.iter().map(|&c| &cloud[want[c as usize]])));
        cloud[n - 5][1] = f32::NAN;
        assert_eq!(m.build(&cloud, 1, None), Err(n - 5));
        cloud[n / 2 - 1][0] = f32::INFINITY;
        assert_eq!(m.build(&cloud, 1, None), Err(n / 2 - 1));
        cloud[3][2] = f32::NAN;
        assert_eq!(m.build(&cloud, 1, None), Err(3));
    }

    /// A `w × h` depth image with holes (zero depth), depths over the whole u16 range in a few
    /// pixels, and a mask with holes.
    fn depth_scene(w: usize, h: usize, seed: u64) -> (Vec<u16>, Vec<u8>) {
        let u = crate::golden::uniform(seed, w * h);
        let depth = u
            .iter()
            .enumerate()
            .map(|(i, &r)| match i % 29 {
                0 => 0,
                1 => 65535,
                2 => 1,
                _ => (600.0 + 400.0 * r) as u16,
            })
            .collect();
        let mask = (0..w * h).map(|i| ((i / 7) % 5 != 0) as u8).collect();
        (depth, mask)
    }

    /// The crop of a depth frame from the image keeps, counts, finds and back-projects exactly
    /// what the crop of its cloud (`depth_to_points_into`) does, with and without a mask and a
    /// box, on odd sizes, on both marking paths (AVX-512 or not), split over the pool or not.
    #[test]
    fn depth_crop_matches_the_crop_of_its_cloud() {
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 20.4,
            cy: 11.5,
        };
        let ws = [-0.02, 0.03, -0.5, 0.01, 0.0, 0.9];
        for (w, h) in [
            (37usize, 23usize),
            (64, 2),
            (1, 5),
            (300, 251),
            (16, 1),
            (0, 3),
        ] {
            let (depth, mask) = depth_scene(w, h, (w * h) as u64);
            let mut cloud = vec![[0f32; 3]; w * h];
            let mut mc = CropMask::new(w * h + 1);
            let mut md = CropMask::new(w * h + 1);
            for m in [None, Some(&mask[..])] {
                let frame = DepthFrame {
                    depth: &depth,
                    width: w,
                    height: h,
                    intrinsics: k,
                    depth_scale: 1000.0,
                    mask: m,
                };
                frame.validate().unwrap();
                let n = depth_to_points_into(&depth, w, h, &k, 1000.0, m, &mut cloud);
                let cloud = &cloud[..n];
                for box_ in [None, Some(ws)] {
                    let kept = mc.build(cloud, 1, box_).unwrap();
                    assert_eq!(md.build_depth(&frame, box_), Ok((n, kept)), "{w}×{h}");
                    let pts: Vec<[f32; 3]> = md.depth_points(&frame).collect();
                    let want: Vec<[f32; 3]> = mc.iter().map(|i| cloud[i]).collect();
                    assert_eq!(bits(&pts), bits(&want), "{w}×{h} {box_:?}");
                    let picks: Vec<u32> = (0..kept as u32).rev().step_by(3).collect();
                    let (mut a, mut b) = (Vec::new(), Vec::new());
                    md.gather_depth(&frame, &picks, &mut a);
                    mc.gather(cloud, &picks, &mut b);
                    assert_eq!(bits(&a), bits(&b));
                    // Both marking paths, plain and with the box, give the same bits.
                    let p = frame.projector();
                    let b6 = box_.unwrap_or(NO_WORKSPACE);
                    let words = (w * h).div_ceil(64);
                    let mut runs = Vec::new();
                    for simd in [false, true] {
                        let mut bits = vec![0u64; words];
                        let c = mark_depth(&frame, &p, 0..w * h, &b6, &mut bits, simd);
                        runs.push((c, bits));
                        if box_.is_none() {
                            let mut bits = vec![0u64; words];
                            let c = mark_valid(&frame, 0..w * h, &mut bits, simd);
                            runs.push((Ok(c), bits));
                        }
                    }
                    assert!(runs.iter().all(|r| *r == runs[0]), "{w}×{h} {box_:?}");
                    assert_eq!(runs[0].1, md.bits);
                }
            }
        }
    }

    fn bits(p: &[[f32; 3]]) -> Vec<u32> {
        p.iter().flatten().map(|v| v.to_bits()).collect()
    }

    /// Points that are not finite (a depth scale so small that far pixels overflow) or at the
    /// origin (so large that z² underflows) are refused or dropped as the cloud's crop does.
    #[test]
    fn depth_crop_of_extreme_scales() {
        let (w, h) = (45usize, 31usize);
        let (depth, mask) = depth_scene(w, h, 3);
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 20.4,
            cy: 11.5,
        };
        let mut cloud = vec![[0f32; 3]; w * h];
        let (mut mc, mut md) = (CropMask::new(w * h), CropMask::new(w * h));
        for scale in [1e-35f32, 2e-34, 1e20, 3e38, 1e-3] {
            for m in [None, Some(&mask[..])] {
                let frame = DepthFrame {
                    depth: &depth,
                    width: w,
                    height: h,
                    intrinsics: k,
                    depth_scale: scale,
                    mask: m,
                };
                let n = depth_to_points_into(&depth, w, h, &k, scale, m, &mut cloud);
                let want = mc.build(&cloud[..n], 1, None).map(|kept| (n, kept));
                assert_eq!(md.build_depth(&frame, None), want, "scale {scale}");
                if want.is_ok() {
                    assert!(md.iter().eq(mc.iter().map(|i| {
                        let mut c = 0;
                        (0..w * h)
                            .find(|&p| {
                                frame.valid(p) && {
                                    c += 1;
                                    c == i + 1
                                }
                            })
                            .unwrap()
                    })));
                }
            }
        }
        let bad = DepthFrame {
            depth: &depth[..10],
            width: w,
            height: h,
            intrinsics: k,
            depth_scale: 1000.0,
            mask: None,
        };
        assert!(bad.validate().is_err());
        let bad = DepthFrame {
            depth: &depth,
            mask: Some(&mask[..3]),
            ..bad
        };
        assert!(bad.validate().is_err());
        let bad = DepthFrame {
            mask: None,
            depth_scale: f32::NAN,
            ..bad
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn select_finds_the_rth_set_bit() {
        let x =
            0b1011_0000_0000_0000_0000_0001_0000_0000_1000_0000_0000_0000_0000_0000_1001_0110u64;
        let ones: Vec<u32> = (0..64).filter(|b| x >> b & 1 == 1).collect();
        for (r, &b) in ones.iter().enumerate() {
            assert_eq!(select(x, r as u32), b);
        }
        assert_eq!(select(u64::MAX, 63), 63);
        let u = crate::golden::uniform(9, 4000);
        for (i, c) in u.chunks_exact(2).enumerate() {
            let x = (c[0].to_bits() ^ c[1].to_bits().rotate_left(29)) >> (i % 64);
            let x = (if i % 5 == 0 { x & x >> 1 & x >> 2 } else { x }) | 1 << (i % 64);
            for r in 0..x.count_ones() {
                assert_eq!(select(x, r), select_loop(x, r), "{x:#x} {r}");
            }
        }
    }

    /// The vectorised rows give exactly the scalar formula's points, in order, with odd
    /// widths, zero depths, a mask and an output buffer that runs out mid-row.
    #[test]
    fn depth_to_points_vector_rows_match_the_formula() {
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 638.4,
            cy: 366.5,
        };
        let mut g = crate::rng::SplitMix64::new(11);
        for (w, h) in [(1280usize, 3usize), (37, 5), (16, 2), (7, 1)] {
            let depth: Vec<u16> = (0..w * h)
                .map(|_| {
                    if g.below(4) == 0 {
                        0
                    } else {
                        300 + g.below(1500) as u16
                    }
                })
                .collect();
            let mask: Vec<u8> = (0..w * h).map(|_| (g.below(5) != 0) as u8).collect();
            for m in [None, Some(&mask[..])] {
                let mut want = Vec::new();
                for v in 0..h {
                    for u in 0..w {
                        let d = depth[v * w + u];
                        if d == 0 || m.is_some_and(|m| m[v * w + u] == 0) {
                            continue;
                        }
                        let z = d as f32 * (1.0 / 1000.0);
                        want.push([
                            (u as f32 - k.cx) * z * (1.0 / k.fx),
                            (v as f32 - k.cy) * (1.0 / k.fy) * z,
                            z,
                        ]);
                    }
                }
                for cap in [w * h, want.len(), want.len() / 2 + 3, 20] {
                    let mut out = vec![[f32::NAN; 3]; cap];
                    let n = depth_to_points_into(&depth, w, h, &k, 1000.0, m, &mut out);
                    let keep = want.len().min(cap);
                    assert_eq!(n, keep, "{w}x{h} cap {cap}");
                    let bits = |p: &[[f32; 3]]| {
                        p.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
                    };
                    assert_eq!(bits(&out[..n]), bits(&want[..keep]), "{w}x{h} cap {cap}");
                    assert!(
                        out[n..].iter().flatten().all(|v| v.is_nan()),
                        "wrote past the points"
                    );
                }
            }
        }
    }

    fn write_png(path: &Path, w: u32, h: u32, ct: png::ColorType, bd: png::BitDepth, data: &[u8]) {
        let f = std::fs::File::create(path).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
        e.set_color(ct);
        e.set_depth(bd);
        e.write_header().unwrap().write_image_data(data).unwrap();
    }

    #[test]
    fn depth_png_and_mask_png() {
        let dir = std::env::temp_dir().join(format!("econgrasp-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let d = dir.join("d.png");
        let vals = [0u16, 1000, 2000, 500, 0, 1500];
        let be: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        write_png(
            &d,
            3,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &be,
        );
        assert_eq!(read_depth_png(&d).unwrap().data, vals);
        let m = dir.join("m.png");
        write_png(
            &m,
            3,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[1, 1, 0, 255, 0, 7],
        );
        let params = DepthParams {
            intrinsics: "100,200,1,0.5".parse().unwrap(),
            depth_scale: 1000.0,
            mask: Some(m.clone()),
        };
        let pts = read_points(&d, Some(&params)).unwrap();
        close(
            &pts,
            &[
                [0.0, -0.0025, 1.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        // Wrong-size mask, 8-bit depth, not a PNG, PNG without intrinsics.
        let m2 = dir.join("m2.png");
        write_png(
            &m2,
            2,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[1, 1, 1, 1],
        );
        let e = read_points(
            &d,
            Some(&DepthParams {
                mask: Some(m2),
                ..params.clone()
            }),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("mask is 2×2"), "{e}");
        let e = read_depth_png(&m).unwrap_err().to_string();
        assert!(e.contains("16-bit grayscale"), "{e}");
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"not a png at all").unwrap();
        assert!(read_depth_png(&junk)
            .unwrap_err()
            .to_string()
            .contains("not a readable PNG"));
        assert!(read_points(&d, None)
            .unwrap_err()
            .to_string()
            .contains("--intrinsics"));
        assert!(read_points(&dir.join("x.txt"), None).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn graspnet_example_frame() {
        let shared = std::env::var("ECONGRASP_SHARED")
            .unwrap_or(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").into());
        let dir = Path::new(&shared).join("data/graspnet_example");
        if !dir.join("depth.png").exists() {
            eprintln!("skipped: {} not found", dir.display());
            return;
        }
        let params = DepthParams {
            intrinsics: "631.54864502,631.20751953,638.43517329,366.49904066"
                .parse()
                .unwrap(),
            depth_scale: 1000.0,
            mask: Some(dir.join("workspace_mask.png")),
        };
        let d = read_depth_png(&dir.join("depth.png")).unwrap();
        assert_eq!((d.width, d.height), (1280, 720));
        let all = read_points(
            &dir.join("depth.png"),
            Some(&DepthParams {
                mask: None,
                ..params.clone()
            }),
        )
        .unwrap();
        let masked = read_points(&dir.join("depth.png"), Some(&params)).unwrap();
        assert_eq!(all.len(), d.data.iter().filter(|&&v| v > 0).count());
        assert!(
            masked.len() > 10_000 && masked.len() < all.len(),
            "{}",
            masked.len()
        );
        let (zmin, zmax) = masked
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p[2]), b.max(p[2])));
        // Counted independently with a plain-Python PNG decoder (depth > 0; the mask is a 1-bit PNG).
        assert_eq!((masked.len(), all.len()), (513_688, 825_160));
        assert!(
            (zmin - 0.302).abs() < 1e-6 && (zmax - 1.59).abs() < 1e-6,
            "z {zmin}..{zmax}"
        );
    }
}
