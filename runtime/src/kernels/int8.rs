//! int8 GEMM arithmetic shared by every path: symmetric per-row activation quantisation.
//!
//! Scheme: weights are per-output-channel symmetric int8 (`w[k][o] = q[k][o]·sw[o]`, from the
//! model file); each activation row is quantised on the fly with `sa = max|x|/127`,
//! `a = rne(x·127/max|x|) ∈ [−127, 127]`. The integer dot `Σ_k a·q` is exact in i32 on every
//! path (VNNI computes it on `a + 128` and subtracts `128·Σ_k q`, precomputed at packing), and the
//! output is `(dot as f32)·(sa·sw[o])`, evaluated identically everywhere, so all int8 paths give
//! the same bits. Error against f32 with the dequantised weights: at most
//! `sa/2 · Σ_k |q[k][o]|·sw[o]` per output (activation rounding), plus f32 rounding.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

/// `max |x|`, in 16 independent lanes so that it vectorises.
#[inline(always)]
pub(crate) fn absmax(x: &[f32]) -> f32 {
    let mut m = [0f32; 16];
    let mut it = x.chunks_exact(16);
    for ch in &mut it {
        for j in 0..16 {
            let v = ch[j].abs();
            m[j] = if v > m[j] { v } else { m[j] };
        }
    }
    for (j, &v) in it.remainder().iter().enumerate() {
        let v = v.abs();
        m[j] = if v > m[j] { v } else { m[j] };
    }
    m.iter().fold(0f32, |a, &b| if b > a { b } else { a })
}

/// Rounds to nearest, ties to even, for `|v| < 2^22` (the magic-number trick vectorises on
/// every target, unlike `round_ties_even` without SSE4.1).
#[inline(always)]
fn rne(v: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23
    (v + MAGIC) - MAGIC
}

/// `dst[i] = (clamp(rne(x[i]·inv), −127, 127) as i8 as u8) ^ xor`.
#[inline(always)]
pub(crate) fn quantize(x: &[f32], inv: f32, xor: u8, dst: &mut [u8]) {
    for (d, &v) in dst.iter_mut().zip(x) {
        let q = rne((v * inv).clamp(-127.0, 127.0));
        *d = (q as i32 as i8 as u8) ^ xor;
    }
}

/// Per-row quantisation scale `max|x|/127` of one activation row (0 for an all-zero row), as
/// every int8 path computes it; exposed so tests and error reports can bound the error.
pub fn row_scale(x: &[f32]) -> f32 {
    let m = absmax(x);
    if m > 0.0 && m.is_finite() {
        m / 127.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_quantize_rounds_and_clamps() {
        let x = [0.0, 0.5, 1.5, 2.5, -2.5, 127.4, 200.0, -300.0, 1e-30];
        let mut d = [0u8; 9];
        quantize(&x, 1.0, 0, &mut d);
        let q: Vec<i8> = d.iter().map(|&v| v as i8).collect();
        assert_eq!(q, [0, 0, 2, 2, -2, 127, 127, -127, 0]);
        quantize(&x, 1.0, 0x80, &mut d);
        assert_eq!(d[0], 128);
        assert_eq!(d[7], 1);
    }

    #[test]
    fn int8_absmax_matches_scalar() {
        let x: Vec<f32> = (0..37).map(|i| ((i * 7919) % 101) as f32 - 50.5).collect();
        let want = x.iter().fold(0f32, |a, v| a.max(v.abs()));
        assert_eq!(absmax(&x), want);
        assert_eq!(absmax(&[]), 0.0);
    }
}
