//! The heads' single-head self-attention (EconomicGrasp's `AttentionModule`, eval mode), over
//! each seed's 16 cylinder samples and each seed's 4 part tokens.

use crate::kernels::pool::SharedMut;
use crate::kernels::{for_row_ranges, Weights};
use crate::model_format::{
    layer_spec, load_checked, load_layer_norm, ArchConfig, FormatError, WeightSource,
};
use crate::nn::{dequantized, fold_product, layer_norm, Dense};

/// Single-head self-attention block (`AttentionModule`, eval mode):
/// `y = LayerNorm(x + o(softmax(q kᵀ / √d) v))` with `q, k, v = Linear(x)`; no FFN.
///
/// Folded at load into two `[d, d]` products instead of four (the same function; the
/// arithmetic order differs, as from any other summation order):
/// - `q_i·k_j = x_i Wq Wkᵀ x_jᵀ + bq Wkᵀ x_jᵀ + (terms constant in j)`, and the softmax over `j`
///   ignores what is constant in `j`, so the score is `s_i · x_j` with `s_i = x_i Wqk + bqk`,
///   `Wqk = Wq Wkᵀ/√d`, `bqk = bq Wkᵀ/√d`;
/// - the softmax weights sum to 1, so `o(Σ_j p_ij v_j) = Σ_j p_ij (x_j Wv Wo) + (bv Wo + bo)`.
///
/// Both products run as one `[d, 2d]` layer (one pass over `x`, one quantisation for int8).
#[derive(Debug, Clone)]
pub struct Attention {
    /// `Wqk | Wvo` side by side, bias `bqk | 0`: output row `[s(d), vo(d)]`.
    pub proj: Dense,
    /// `bv Wo + bo`, added to every context row.
    pub ctx_bias: Vec<f32>,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

/// Caller-owned buffers of one [`Attention::forward`]: `proj` at least `rows × 2d`, and `len`
/// scores.
pub struct AttnScratch<'a> {
    pub proj: &'a mut [f32],
    pub scores: &'a mut [f32],
}

impl Attention {
    pub(crate) fn load(
        cfg: &ArchConfig,
        src: &mut dyn WeightSource,
        prefix: &str,
    ) -> Result<Self, FormatError> {
        // q, k, v, o as f32 `[d, d]` (all four are `[d, d]` in every preset's layer list).
        let mut w = Vec::new();
        let mut b = Vec::new();
        let mut d = 0;
        let mut int8 = false;
        for i in 0..4 {
            let spec = layer_spec(cfg, &format!("{prefix}.msa.linears.{i}"));
            let (wi, bi) = load_checked(src, &spec)?;
            d = spec.cin;
            int8 |= matches!(wi, Weights::I8 { .. });
            w.push(dequantized(&wi, spec.cout));
            b.push(bi);
        }
        let (gamma, beta) = load_layer_norm(cfg, src, &format!("{prefix}.norm1"))?;
        let inv = 1.0 / (d as f64).sqrt();
        let kt: Vec<f32> = (0..d * d).map(|i| w[1][(i % d) * d + i / d]).collect();
        let (qk, bqk) = (
            fold_product(&w[0], &kt, d, d, d),
            fold_product(&b[0], &kt, 1, d, d),
        );
        let (vo, bvo) = (
            fold_product(&w[2], &w[3], d, d, d),
            fold_product(&b[2], &w[3], 1, d, d),
        );
        // `[d, 2d]` rows: `Wqk[i] | Wvo[i]`.
        let mut proj = Vec::with_capacity(2 * d * d);
        for i in 0..d {
            proj.extend(qk[i * d..(i + 1) * d].iter().map(|v| v * inv));
            proj.extend_from_slice(&vo[i * d..(i + 1) * d]);
        }
        let mut bias: Vec<f64> = bqk.iter().map(|v| v * inv).collect();
        bias.resize(2 * d, 0.0);
        Ok(Attention {
            proj: Dense::folded(d, 2 * d, &proj, &bias, int8),
            ctx_bias: bvo
                .iter()
                .zip(&b[3])
                .map(|(v, &o)| (v + o as f64) as f32)
                .collect(),
            gamma,
            beta,
        })
    }

    pub fn dim(&self) -> usize {
        self.ctx_bias.len()
    }

    /// `x` holds `groups` sequences of `len` rows of width `d`; attention runs within each
    /// sequence; the result goes to `y` (`groups·len × d`).
    pub fn forward(&self, x: &[f32], groups: usize, len: usize, s: AttnScratch<'_>, y: &mut [f32]) {
        let d = self.dim();
        let rows = groups * len;
        let (x, y) = (&x[..rows * d], &mut y[..rows * d]);
        self.proj.forward(x, rows, s.proj, false);
        attend_parallel(&s.proj[..rows * 2 * d], x, d, len, &mut s.scores[..len], y);
        // Context bias, residual and LayerNorm, row ranges over the pool.
        let yp = SharedMut(y.as_mut_ptr());
        for_row_ranges(rows, d, &|r0, r1| {
            // SAFETY: each range's rows of `y` are written by its call alone; `y` outlives it.
            let ys = unsafe { yp.slice(r0 * d, (r1 - r0) * d) };
            for (yr, xr) in ys
                .chunks_exact_mut(d)
                .zip(x[r0 * d..r1 * d].chunks_exact(d))
            {
                for ((yv, &xv), &cb) in yr.iter_mut().zip(xr).zip(&self.ctx_bias) {
                    *yv += xv + cb;
                }
            }
            layer_norm(ys, d, &self.gamma, &self.beta);
        });
    }
}

/// Sequences per task when [`attend`] is split over the kernels' worker pool.
const ATTEND_TASK_GROUPS: usize = 16;
/// Multiply-adds of the scores (as many again for the context) from which [`attend_parallel`]
/// splits over the pool: below, about 0.2 ms on one core, waking a busy second core costs more
/// (the edge preset's attn4, 0.13 M, ran 1.5× slower split; its attn16, 8.6 M, gains).
const ATTEND_PAR_MIN: usize = 1 << 21;
/// Longest sequence whose scores fit a task's stack buffer (the heads use 16 and 4).
const ATTEND_MAX_LEN: usize = 64;

/// [`attend`] with the sequences spread over the kernels' worker pool: every sequence is
/// computed exactly as on one thread (same results), nothing is allocated.
fn attend_parallel(
    proj: &[f32],
    x: &[f32],
    d: usize,
    len: usize,
    scores: &mut [f32],
    ctx: &mut [f32],
) {
    let groups = ctx.len() / (len * d).max(1);
    let tasks = groups.div_ceil(ATTEND_TASK_GROUPS);
    if len > ATTEND_MAX_LEN || tasks < 2 || groups * len * len * d < ATTEND_PAR_MIN {
        return attend(proj, x, d, len, scores, ctx);
    }

    // Tasks write disjoint sequences of `ctx` through it (below).
    let out = SharedMut(ctx.as_mut_ptr());
    crate::kernels::with_global_pool(|pool| {
        let Some(pool) = pool else {
            return attend(proj, x, d, len, scores, ctx);
        };
        let out = &out;
        pool.run(tasks, &|t| {
            let g0 = t * ATTEND_TASK_GROUPS;
            let g1 = (g0 + ATTEND_TASK_GROUPS).min(groups);
            let mut sc = [0f32; ATTEND_MAX_LEN];
            // SAFETY: task `t` alone writes sequences g0..g1 of `ctx`, which outlives `run`.
            let c = unsafe { out.slice(g0 * len * d, (g1 - g0) * len * d) };
            let rows = g0 * len..g1 * len;
            let p = &proj[rows.start * 2 * d..rows.end * 2 * d];
            attend(
                p,
                &x[rows.start * d..rows.end * d],
                d,
                len,
                &mut sc[..len],
                c,
            );
        });
    })
}

widest_vectors! {
    /// `ctx_i = Σ_j softmax_j(s_i·x_j) vo_j` within each sequence of `len` rows, where `proj`
    /// rows are `[s, vo]` (`2d` wide, see [`Attention`]) and `x` rows the sequence's inputs
    /// (`d`), on the widest vectors the CPU has (no FMA: bit-identical on every path).
    fn attend(proj: &[f32], x: &[f32], d: usize, len: usize, scores: &mut [f32], ctx: &mut [f32])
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The pooled attention gives the single-threaded result bit for bit, also on a number of
    /// sequences that does not fill the last task.
    #[test]
    fn attend_parallel_equals_attend() {
        let (d, len, groups) = (24, 16, 3 * ATTEND_TASK_GROUPS + 5);
        let groups = groups.max(ATTEND_PAR_MIN.div_ceil(len * len * d));
        let mut r = crate::rng::SplitMix64::new(7);
        let mut u =
            |n: usize| -> Vec<f32> { (0..n).map(|_| r.unit_f64() as f32 * 2.0 - 1.0).collect() };
        let (proj, x) = (u(groups * len * 2 * d), u(groups * len * d));
        let (mut one, mut many) = (vec![0f32; groups * len * d], vec![0f32; groups * len * d]);
        attend(&proj, &x, d, len, &mut [0f32; 16], &mut one);
        let threads = crate::kernels::threads();
        crate::kernels::set_threads(2);
        attend_parallel(&proj, &x, d, len, &mut [0f32; 16], &mut many);
        crate::kernels::set_threads(threads);
        assert_eq!(one, many);
    }

    /// The grouping chunks and the cylinder query spread over two threads give the one-thread
    /// results bit for bit, f32 and int8, in a chunked workspace and in one that keeps every seed.
    type AttendFn = unsafe fn(&[f32], &[f32], usize, usize, &mut [f32], &mut [f32]);

    /// Every vector path gives the portable result bit for bit, on widths with and without a
    /// tail and on sequence lengths that use each key block.
    #[test]
    fn attend_paths_are_bit_identical() {
        let mut r = crate::rng::SplitMix64::new(3);
        for (d, len) in [(24, 16), (259, 16), (131, 4), (19, 5), (7, 13), (9, 70)] {
            let groups = 3;
            let mut u = |n: usize| -> Vec<f32> {
                (0..n).map(|_| r.unit_f64() as f32 * 2.0 - 1.0).collect()
            };
            let (proj, x) = (u(groups * len * 2 * d), u(groups * len * d));
            let run = |f: AttendFn| {
                let mut c = vec![0f32; groups * len * d];
                // SAFETY: only called for paths the CPU has (checked below).
                unsafe { f(&proj, &x, d, len, &mut vec![0f32; len], &mut c) };
                c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let want = run(attend_body::<Scalar>);
            #[cfg(target_arch = "x86_64")]
            {
                // The bodies `attend` dispatches to, compiled for their instruction sets.
                #[target_feature(enable = "avx2")]
                unsafe fn on_avx2(
                    p: &[f32],
                    x: &[f32],
                    d: usize,
                    l: usize,
                    s: &mut [f32],
                    c: &mut [f32],
                ) {
                    attend_body::<x86::Ymm2>(p, x, d, l, s, c)
                }
                #[target_feature(enable = "avx512f")]
                unsafe fn on_avx512(
                    p: &[f32],
                    x: &[f32],
                    d: usize,
                    l: usize,
                    s: &mut [f32],
                    c: &mut [f32],
                ) {
                    attend_body::<x86::Zmm>(p, x, d, l, s, c)
                }
                if std::is_x86_feature_detected!("avx2") {
                    assert_eq!(run(on_avx2), want, "avx2 d {d} len {len}");
                }
                if std::is_x86_feature_detected!("avx512f") {
                    assert_eq!(run(on_avx512), want, "avx512 d {d} len {len}");
                }
            }
        }
    }
}
