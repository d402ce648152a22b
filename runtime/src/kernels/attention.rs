//! The attention of the heads' attention blocks (family `attention`): scores, softmax and
//! context within each sequence, over 16-lane vectors: one zmm (AVX-512), two ymm (AVX2) or an
//! array (portable), every lane a plain IEEE multiply or add, so every level gives the same
//! bits.

use super::Simd;

/// Longest sequence whose scores fit a task's stack buffer (the heads use 16 and 4).
pub const ATTEND_MAX_LEN: usize = 64;

/// The body that runs [`attend`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    simd.name()
}

widest_vectors! {
    /// `ctx_i = Σ_j softmax_j(s_i·x_j) vo_j` within each sequence of `len` rows, where `proj`
    /// rows are `[s, vo]` (`2d` wide, see `attention::Attention`) and `x` rows the sequence's
    /// inputs (`d`), at the active level (no FMA: bit-identical on every level).
    pub fn attend / attend_on(proj: &[f32], x: &[f32], d: usize, len: usize, scores: &mut [f32], ctx: &mut [f32])
        = avx512 attend_body::<x86::Zmm>,
          avx2 attend_body::<x86::Ymm2>,
          portable attend_body::<Scalar>;
}

/// The attention loops over 16-lane vectors `V` (one zmm, two ymm, or an array): every lane
/// is a plain IEEE multiply or add (no FMA), in the same order on every path, so every
/// instruction set gives the same bits. Queries go two at a time, so each
/// key or value vector loaded serves both (the rows are not 64-byte aligned, and the loads,
/// not the arithmetic, bound these loops); a query's sums are the same in either block.
#[inline(always)]
unsafe fn attend_body<V: Lanes>(
    proj: &[f32],
    x: &[f32],
    d: usize,
    len: usize,
    scores: &mut [f32],
    ctx: &mut [f32],
) {
    let w = 2 * d;
    let groups = ctx.len() / (len * d).max(1);
    assert!(proj.len() >= groups * len * w && x.len() >= groups * len * d && scores.len() >= len);
    let mut pair = [[0f32; ATTEND_MAX_LEN]; 2];
    let pairs = if len <= ATTEND_MAX_LEN { len / 2 } else { 0 };
    // Short sequences of rows up to ALIGNED_D wide are first copied to 64-byte aligned rows
    // (a row stride of whole vectors), so that no load of the loops splits a cache line.
    let aligned = len <= ALIGNED_LEN && d <= ALIGNED_D;
    let ld = d.div_ceil(LANES) * LANES;
    let (mut xa, mut va) = (
        Aligned([0.0; ALIGNED_LEN * ALIGNED_D]),
        Aligned([0.0; ALIGNED_LEN * ALIGNED_D]),
    );
    for g in 0..groups {
        let pg = proj.as_ptr().add(g * len * w);
        let xg = x.as_ptr().add(g * len * d);
        let cg = ctx.as_mut_ptr().add(g * len * d);
        let (keys, values) = if aligned {
            for j in 0..len {
                copy_row::<V>(xg.add(j * d), xa.0.as_mut_ptr().add(j * ld), d);
                copy_row::<V>(pg.add(j * w + d), va.0.as_mut_ptr().add(j * ld), d);
            }
            ((xa.0.as_ptr(), ld), (va.0.as_ptr(), ld))
        } else {
            ((xg, d), (pg.add(d), w))
        };
        for i in (0..2 * pairs).step_by(2) {
            let [a, b] = &mut pair;
            let sc = [&mut a[..len], &mut b[..len]];
            queries::<V, 2>(pg, keys, values, cg, d, len, [i, i + 1], sc);
        }
        for i in 2 * pairs..len {
            queries::<V, 1>(pg, keys, values, cg, d, len, [i], [&mut scores[..len]]);
        }
    }
}

/// Longest sequence and widest row [`attend_body`] copies to aligned rows (the heads use 16
/// and 4 rows, 259 and 64 wide); 32 KB of stack for each of the two copies.
const ALIGNED_LEN: usize = 16;
const ALIGNED_D: usize = 512;

#[repr(C, align(64))]
struct Aligned([f32; ALIGNED_LEN * ALIGNED_D]);

/// `dst[..d] = src[..d]` in whole vectors, then the tail.
///
/// # Safety
/// `src` valid for `d` reads, `dst` for `d` writes; CPU features of `V`.
#[inline(always)]
unsafe fn copy_row<V: Lanes>(src: *const f32, dst: *mut f32, d: usize) {
    let full = d / LANES * LANES;
    for c in (0..full).step_by(LANES) {
        V::load(src.add(c)).store(dst.add(c));
    }
    for c in full..d {
        *dst.add(c) = *src.add(c);
    }
}

/// Queries `rows` of one sequence (`pg`: its `[len, 2d]` projections, `keys`: its inputs and
/// their row stride, `values`: its `vo` rows and their stride, `cg`: its `[len, d]` context
/// rows): scores, softmax, context, each query's scores in its `sc` buffer (`len` each).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn queries<V: Lanes, const Q: usize>(
    pg: *const f32,
    keys: (*const f32, usize),
    values: (*const f32, usize),
    cg: *mut f32,
    d: usize,
    len: usize,
    rows: [usize; Q],
    mut sc: [&mut [f32]; Q],
) {
    let w = 2 * d;
    let (xg, xld) = keys;
    let (vg, vld) = values;
    let si = rows.map(|i| pg.add(i * w));
    // The scores in register blocks of keys (each score is summed the same way in every block
    // size, so the split does not change a bit).
    let mut j = 0;
    while j < len {
        let out: [*mut f32; Q] = std::array::from_fn(|q| sc[q].as_mut_ptr().add(j));
        let xs = xg.add(j * xld);
        j += match (len - j, Q) {
            (8.., _) if Q == 1 || V::WIDE => dots::<V, 8, Q>(si, xs, d, xld, out),
            (4.., _) => dots::<V, 4, Q>(si, xs, d, xld, out),
            _ => dots::<V, 1, Q>(si, xs, d, xld, out),
        };
    }
    for s in sc.iter_mut() {
        softmax(s);
    }
    // ctx_i = Σ_j p_j vo_j, one vector of lanes at a time held in a register (the sum over j
    // in order, from 0).
    let ci = rows.map(|i| cg.add(i * d));
    let p: [&[f32]; Q] = std::array::from_fn(|q| &*sc[q]);
    let full = d / LANES * LANES;
    let mut c0 = 0;
    while c0 < full {
        // Up to four vectors at once: independent sums, so the multiply-adds overlap.
        let out = ci.map(|c| c.add(c0));
        c0 += match (full - c0) / LANES {
            4.. => context::<V, 4, Q>(p, vg.add(c0), vld, out),
            2.. => context::<V, 2, Q>(p, vg.add(c0), vld, out),
            _ => context::<V, 1, Q>(p, vg.add(c0), vld, out),
        };
    }
    for c in full..d {
        for (q, &o) in ci.iter().enumerate() {
            let mut acc = 0f32;
            for (j, &a) in p[q].iter().enumerate() {
                acc += a * *vg.add(j * vld + c);
            }
            *o.add(c) = acc;
        }
    }
}

/// `out[q][c] = Σ_j p[q][j]·v_j[c]` for the `N·LANES` columns at `v` of rows `w` apart, each
/// sum over `j` in order from 0, for `Q` queries at once; returns the columns done.
///
/// # Safety
/// `v` valid for `p[q].len()` rows of `N·LANES` reads (all `p[q]` the same length), every
/// `out[q]` for that many writes; CPU features.
// Index loops: each index addresses several arrays at once.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn context<V: Lanes, const N: usize, const Q: usize>(
    p: [&[f32]; Q],
    v: *const f32,
    w: usize,
    out: [*mut f32; Q],
) -> usize {
    let mut acc = [[V::zero(); N]; Q];
    for j in 0..p[0].len() {
        let a: [V; Q] = std::array::from_fn(|q| V::splat(p[q][j]));
        for k in 0..N {
            let vv = V::load(v.add(j * w + k * LANES));
            for q in 0..Q {
                acc[q][k] = acc[q][k].mul_add(a[q], vv);
            }
        }
    }
    for (q, acc) in acc.iter().enumerate() {
        for (k, s) in acc.iter().enumerate() {
            s.store(out[q].add(k * LANES));
        }
    }
    N * LANES
}

/// Lanes of the attention vectors.
const LANES: usize = 16;

/// `out[q][j] = s[q] · x_j` for the `N` rows `x_j` (`d` wide, `ld` apart) at `x` and `Q` queries; returns
/// `N`. Each dot sums its lanes over the chunks in order, the tail lanes after them, then the
/// lanes pairwise ([`Lanes::sum`]).
///
/// # Safety
/// Every `s[q]` valid for `d` reads, `x` for `N` rows, every `out[q]` for `N` writes; CPU
/// features of `V`.
// Index loops: each index addresses several arrays at once.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn dots<V: Lanes, const N: usize, const Q: usize>(
    s: [*const f32; Q],
    x: *const f32,
    d: usize,
    ld: usize,
    out: [*mut f32; Q],
) -> usize {
    let mut acc = [[V::zero(); N]; Q];
    let full = d / LANES * LANES;
    for c in (0..full).step_by(LANES) {
        let sv: [V; Q] = std::array::from_fn(|q| V::load(s[q].add(c)));
        for j in 0..N {
            let xv = V::load(x.add(j * ld + c));
            for q in 0..Q {
                acc[q][j] = acc[q][j].mul_add(sv[q], xv);
            }
        }
    }
    for (q, acc) in acc.iter().enumerate() {
        for (j, a) in acc.iter().enumerate() {
            let mut h = [0f32; LANES];
            a.store(h.as_mut_ptr());
            for (l, c) in (full..d).enumerate() {
                h[l] += *s[q].add(c) * *x.add(j * ld + c);
            }
            *out[q].add(j) = V::from_array(h).sum();
        }
    }
    N
}

/// A vector of [`LANES`] floats.
trait Lanes: Copy {
    /// 32 registers: room for two queries' accumulators of eight keys.
    const WIDE: bool;
    unsafe fn zero() -> Self;
    unsafe fn splat(v: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    /// `self + a·b` in every lane: a multiply, then an add (two roundings; no FMA).
    unsafe fn mul_add(self, a: Self, b: Self) -> Self;
    unsafe fn from_array(h: [f32; LANES]) -> Self {
        Self::load(h.as_ptr())
    }
    /// Sum of the lanes, pairwise: lane `l` plus lane `l + 8`, then `+ 4`, `+ 2`, `+ 1`.
    unsafe fn sum(self) -> f32 {
        let mut h = [0f32; LANES];
        self.store(h.as_mut_ptr());
        let mut n = LANES / 2;
        while n > 0 {
            for l in 0..n {
                h[l] += h[l + n];
            }
            n /= 2;
        }
        h[0]
    }
}

/// The portable vector: an array (what the compiler makes of it).
#[derive(Clone, Copy)]
struct Scalar([f32; LANES]);

impl Lanes for Scalar {
    const WIDE: bool = false;
    unsafe fn zero() -> Self {
        Scalar([0.0; LANES])
    }
    unsafe fn splat(v: f32) -> Self {
        Scalar([v; LANES])
    }
    unsafe fn load(p: *const f32) -> Self {
        Scalar(std::ptr::read_unaligned(p as *const [f32; LANES]))
    }
    unsafe fn store(self, p: *mut f32) {
        std::ptr::write_unaligned(p as *mut [f32; LANES], self.0)
    }
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Scalar(std::array::from_fn(|l| self.0[l] + a.0[l] * b.0[l]))
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Lanes, LANES};
    use std::arch::x86_64::*;

    /// One zmm.
    #[derive(Clone, Copy)]
    pub(super) struct Zmm(__m512);

    impl Lanes for Zmm {
        const WIDE: bool = true;
        #[inline(always)]
        unsafe fn zero() -> Self {
            Zmm(_mm512_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            Zmm(_mm512_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Zmm(_mm512_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm512_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            Zmm(_mm512_add_ps(self.0, _mm512_mul_ps(a.0, b.0)))
        }
        #[inline(always)]
        unsafe fn sum(self) -> f32 {
            // The same pairwise order as the default: halves, quarters, then two lanes.
            let h8 = _mm256_add_ps(
                _mm512_castps512_ps256(self.0),
                _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(self.0), 1)),
            );
            let h4 = _mm_add_ps(_mm256_castps256_ps128(h8), _mm256_extractf128_ps(h8, 1));
            let h2 = _mm_add_ps(h4, _mm_movehl_ps(h4, h4));
            _mm_cvtss_f32(_mm_add_ss(h2, _mm_shuffle_ps(h2, h2, 1)))
        }
    }

    /// Two ymm: lanes 0..8 and 8..16.
    #[derive(Clone, Copy)]
    pub(super) struct Ymm2(__m256, __m256);

    impl Lanes for Ymm2 {
        const WIDE: bool = false;
        #[inline(always)]
        unsafe fn zero() -> Self {
            Ymm2(_mm256_setzero_ps(), _mm256_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            Ymm2(_mm256_set1_ps(v), _mm256_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Ymm2(_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(LANES / 2)))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm256_storeu_ps(p, self.0);
            _mm256_storeu_ps(p.add(LANES / 2), self.1)
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            Ymm2(
                _mm256_add_ps(self.0, _mm256_mul_ps(a.0, b.0)),
                _mm256_add_ps(self.1, _mm256_mul_ps(a.1, b.1)),
            )
        }
        #[inline(always)]
        unsafe fn sum(self) -> f32 {
            let h8 = _mm256_add_ps(self.0, self.1);
            let h4 = _mm_add_ps(_mm256_castps256_ps128(h8), _mm256_extractf128_ps(h8, 1));
            let h2 = _mm_add_ps(h4, _mm_movehl_ps(h4, h4));
            _mm_cvtss_f32(_mm_add_ss(h2, _mm_shuffle_ps(h2, h2, 1)))
        }
    }
}

#[inline(always)]
fn softmax(x: &mut [f32]) {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - m).exp();
        sum += *v;
    }
    x.iter_mut().for_each(|v| *v /= sum);
}
