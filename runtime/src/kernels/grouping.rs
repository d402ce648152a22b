//! Layer 0 of the grouping MLP (family `grouping`): a three-deep product per sample, fused
//! with the gathered per-seed feature part and the ReLU; one source, vectorised by the
//! compiler for every level.

use super::{Simd, Weights};

/// The body that runs [`group0_rows`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    simd.name()
}

/// The xyz rows `[3, g0]` of the grouping MLP's layer 0, as the model stores them.
#[derive(Debug, Clone)]
pub enum XyzWeights {
    F32(Vec<f32>),
    /// int8 weights (widened) and their per-column scales.
    I8 {
        q: Vec<i32>,
        scale: Vec<f32>,
    },
}

impl XyzWeights {
    pub fn new(w: &Weights) -> Self {
        match w {
            Weights::F32(v) => XyzWeights::F32(v.clone()),
            Weights::I8 { q, scale } => XyzWeights::I8 {
                q: q.iter().map(|&v| v as i32).collect(),
                scale: scale.clone(),
            },
        }
    }
}

widest_vectors! {
    /// `h_r = relu(local_r · Wxyz + fproj[idx_r])` for every sample row `r`: a three-deep product
    /// is all overhead as a GEMM, so it runs as three multiply-adds per output, fused with the
    /// gathered feature part and the ReLU. f32 weights: plain multiplies and adds (no FMA: the same
    /// bits on every path); int8: exactly the int8 kernels' arithmetic (the row quantised with its
    /// own scale, an integer dot, `d · (sa · s)`), so int8 results are those of the GEMM.
    pub fn group0_rows / group0_rows_on(
        w: &XyzWeights,
        local: &[f32],
        idx: &[u32],
        fproj: &[f32],
        hidden: &mut [f32],
    ) = group0_body;
}

#[inline(always)]
fn group0_body(w: &XyzWeights, local: &[f32], idx: &[u32], fproj: &[f32], hidden: &mut [f32]) {
    let g0 = match w {
        XyzWeights::F32(v) => v.len() / 3,
        XyzWeights::I8 { scale, .. } => scale.len(),
    };
    let rows = hidden
        .chunks_exact_mut(g0)
        .zip(local.chunks_exact(3))
        .zip(idx);
    match w {
        XyzWeights::F32(v) => {
            let (w0, w1, w2) = (&v[..g0], &v[g0..2 * g0], &v[2 * g0..3 * g0]);
            for ((h, l), &k) in rows {
                let fp = &fproj[k as usize * g0..(k as usize + 1) * g0];
                let (l0, l1, l2) = (l[0], l[1], l[2]);
                for ((((hv, &a), &b), &c), &f) in h.iter_mut().zip(w0).zip(w1).zip(w2).zip(fp) {
                    *hv = (l0 * a + l1 * b + l2 * c + f).max(0.0);
                }
            }
        }
        XyzWeights::I8 { q, scale } => {
            let (q0, q1, q2) = (&q[..g0], &q[g0..2 * g0], &q[2 * g0..3 * g0]);
            for ((h, l), &k) in rows {
                let fp = &fproj[k as usize * g0..(k as usize + 1) * g0];
                // The row's scale and its inverse as the int8 GEMM computes them.
                let m = super::int8::absmax(l);
                let (sa, inv) = if m > 0.0 && m.is_finite() {
                    (m / 127.0, 127.0 / m)
                } else {
                    (0.0, 0.0)
                };
                let mut qx = [0u8; 3];
                super::int8::quantize(l, inv, 0, &mut qx);
                let [a, b, c] = qx.map(|v| v as i8 as i32);
                for ((((hv, (&w0, &s)), &w1), &w2), &f) in h
                    .iter_mut()
                    .zip(q0.iter().zip(scale))
                    .zip(q1)
                    .zip(q2)
                    .zip(fp)
                {
                    let d = a * w0 + b * w1 + c * w2;
                    *hv = (d as f32 * (sa * s) + f).max(0.0);
                }
            }
        }
    }
}
