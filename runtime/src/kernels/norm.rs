//! LayerNorm of the heads' attention blocks (family `layer_norm`): one source, vectorised by
//! the compiler for every level.

use super::Simd;

widest_vectors! {
    /// LayerNorm over the last dimension `d` of each row, in place (eps 1e-5, like PyTorch). The
    /// row sums run in 8 interleaved partial sums (vectorised, on AVX-512/AVX2 where present, no
    /// FMA), so every path gives the same bits; against a serial sum the difference is f32
    /// rounding.
    pub fn layer_norm / layer_norm_on(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32]) =
        layer_norm_body;
}

/// The body that runs [`layer_norm`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    simd.name()
}

/// `Σ f(v)` over `row` in 8 interleaved partial sums, then the tail.
#[inline(always)]
fn sum8(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let ch = row.chunks_exact(8);
    let tail: f32 = ch.remainder().iter().map(|&v| f(v)).sum();
    for c in ch {
        for l in 0..8 {
            acc[l] += f(c[l]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn layer_norm_body(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32]) {
    for row in x.chunks_exact_mut(d) {
        let mean = sum8(row, |v| v) / d as f32;
        let var = sum8(row, |v| (v - mean) * (v - mean)) / d as f32;
        let inv = 1.0 / (var + 1e-5).sqrt();
        for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
            *v = (*v - mean) * inv * g + b;
        }
    }
}
