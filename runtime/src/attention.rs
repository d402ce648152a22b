//! The heads' single-head self-attention (EconomicGrasp's `AttentionModule`, eval mode), over
//! each seed's 16 cylinder samples and each seed's 4 part tokens.

use crate::kernels::attention::{attend, ATTEND_MAX_LEN};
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
}
