//! BatchNorm over rows as one candle `CustomOp3` (x `[R, C]`, γ `[C]`, β `[C]`) with its
//! backward written out. Built from candle's elementary ops it took most of a training step:
//! each of its broadcasts allocates a `[R, C]` tensor and sums it back over the rows in the
//! backward, with a strided reduction.
//!
//! Train mode normalises with the batch's mean and biased variance; its backward includes their
//! dependence on x: `dx = γ·s/R · (R·dy − Σdy − x̂·Σ(dy·x̂))`, with `s = 1/√(σ² + ε)`. Eval mode
//! uses given statistics: `dx = γ·s·dy`. In both, `dγ = Σ dy·x̂`, `dβ = Σ dy`.

use super::cpu::{f32_slice, storage_f32};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Rows per parallel chunk of the channel sums.
const CHUNK_ROWS: usize = 2048;

pub struct BatchNormOp {
    /// Per-channel mean and 1/√(σ² + ε) used by the forward.
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
    /// Whether the statistics are the batch's own (their gradient then flows to x).
    pub batch_stats: bool,
}

/// Per-channel sums of `f(row, channel)` over the rows of `[rows, c]`, in f64. Chunks are
/// summed in parallel and then added in chunk order, so the result does not depend on how the
/// threads split the work (training runs are reproducible bit for bit).
fn channel_sums(rows: usize, c: usize, f: impl Fn(usize, usize) -> f64 + Sync) -> Vec<f64> {
    let parts: Vec<Vec<f64>> = (0..rows.div_ceil(CHUNK_ROWS))
        .into_par_iter()
        .map(|k| {
            let mut acc = vec![0f64; c];
            for r in k * CHUNK_ROWS..((k + 1) * CHUNK_ROWS).min(rows) {
                for (j, a) in acc.iter_mut().enumerate() {
                    *a += f(r, j);
                }
            }
            acc
        })
        .collect();
    let mut sum = vec![0f64; c];
    for p in parts {
        sum.iter_mut().zip(p).for_each(|(s, x)| *s += x);
    }
    sum
}

/// Batch mean and biased variance per channel of `x [rows, c]`.
pub fn batch_stats(x: &[f32], c: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = x.len() / c;
    let n = rows.max(1) as f64;
    let mean = channel_sums(rows, c, |r, j| x[r * c + j] as f64);
    let mean: Vec<f64> = mean.iter().map(|s| s / n).collect();
    let var = channel_sums(rows, c, |r, j| {
        let d = x[r * c + j] as f64 - mean[j];
        d * d
    });
    (
        mean.iter().map(|&m| m as f32).collect(),
        var.iter().map(|v| (v / n) as f32).collect(),
    )
}

/// Batch statistics of a `[rows, c]` tensor (see [`batch_stats`]).
pub fn tensor_batch_stats(x: &Tensor) -> Result<(Vec<f32>, Vec<f32>)> {
    let x = x.contiguous()?;
    let c = x.dim(1)?;
    let (s, l) = x.storage_and_layout();
    Ok(batch_stats(storage_f32(&s, l, "batch_norm: x")?, c))
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "batch-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, g, b) = (
            f32_slice(s1, l1, "batch_norm: x")?,
            f32_slice(s2, l2, "batch_norm: gamma")?,
            f32_slice(s3, l3, "batch_norm: beta")?,
        );
        let c = g.len();
        if l1.dims().len() != 2 || l1.dims()[1] != c || b.len() != c || self.mean.len() != c {
            bail!(
                "batch_norm: x {:?}, gamma [{c}], beta [{}]",
                l1.dims(),
                b.len()
            );
        }
        let scale: Vec<f32> = (0..c).map(|j| g[j] * self.inv_std[j]).collect();
        let shift: Vec<f32> = (0..c).map(|j| b[j] - self.mean[j] * scale[j]).collect();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(c * CHUNK_ROWS)
            .zip(x.par_chunks(c * CHUNK_ROWS))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(c).zip(xc.chunks_exact(c)) {
                    for j in 0..c {
                        yr[j] = xr[j] * scale[j] + shift[j];
                    }
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (xt, gt, dyt) = (x.contiguous()?, gamma.contiguous()?, grad.contiguous()?);
        let (xs, xl) = xt.storage_and_layout();
        let (gs, gl) = gt.storage_and_layout();
        let (ds, dl) = dyt.storage_and_layout();
        let x = storage_f32(&xs, xl, "batch_norm: x")?;
        let g = storage_f32(&gs, gl, "batch_norm: gamma")?;
        let dy = storage_f32(&ds, dl, "batch_norm: grad")?;
        let c = g.len();
        let rows = x.len() / c;
        let (mean, inv) = (&self.mean, &self.inv_std);
        let xhat = |r: usize, j: usize| (x[r * c + j] - mean[j]) * inv[j];
        let dbeta = channel_sums(rows, c, |r, j| dy[r * c + j] as f64);
        let dgamma = channel_sums(rows, c, |r, j| (dy[r * c + j] * xhat(r, j)) as f64);
        let n = rows.max(1) as f32;
        let k: Vec<f32> = (0..c).map(|j| g[j] * inv[j]).collect();
        let (mb, mg): (Vec<f32>, Vec<f32>) = if self.batch_stats {
            (
                dbeta.iter().map(|&s| s as f32 / n).collect(),
                dgamma.iter().map(|&s| s as f32 / n).collect(),
            )
        } else {
            (vec![0.0; c], vec![0.0; c])
        };
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(c * CHUNK_ROWS)
            .enumerate()
            .for_each(|(ci, dc)| {
                for (i, dr) in dc.chunks_exact_mut(c).enumerate() {
                    let r = ci * CHUNK_ROWS + i;
                    for j in 0..c {
                        dr[j] = k[j] * (dy[r * c + j] - mb[j] - xhat(r, j) * mg[j]);
                    }
                }
            });
        let to = |v: Vec<f64>| -> Result<Tensor> {
            Tensor::from_vec(
                v.into_iter().map(|s| s as f32).collect::<Vec<_>>(),
                c,
                gamma.device(),
            )
        };
        Ok((
            Some(Tensor::from_vec(dx, (rows, c), gamma.device())?),
            Some(to(dgamma)?),
            Some(to(dbeta)?),
        ))
    }
}
