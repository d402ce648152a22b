//! Row-wise kernels of the backbone: bias and ReLU after a convolution (family `bias_relu`,
//! one source on every level), the residual join of a BasicBlock (`residual`) and the column
//! copy of a concatenation (`concat`), both AVX-512 or portable.

use super::Simd;

widest_vectors! {
    /// Adds `bias` to every row of `y` (rows are `bias.len()` wide), then ReLU when `relu`;
    /// vectorised on AVX-512/AVX2 where present (the same add and max on every path: the
    /// same bits).
    pub fn bias_relu / bias_relu_on(y: &mut [f32], bias: &[f32], relu: bool) = bias_relu_body;
}

widest_vectors! {
    /// [`bias_relu`] on the first `bias.len()` columns of rows `ldy` apart.
    pub fn bias_relu_strided / bias_relu_strided_on(y: &mut [f32], ldy: usize, bias: &[f32], relu: bool) =
        bias_relu_strided_body;
}

/// The body that runs [`bias_relu`] at level `simd`.
pub(crate) fn bias_relu_path(simd: Simd) -> &'static str {
    simd.name()
}

#[inline(always)]
fn bias_relu_strided_body(y: &mut [f32], ldy: usize, bias: &[f32], relu: bool) {
    for row in y.chunks_mut(ldy) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
            if relu {
                *v = v.max(0.0);
            }
        }
    }
}

#[inline(always)]
fn bias_relu_body(y: &mut [f32], bias: &[f32], relu: bool) {
    for row in y.chunks_exact_mut(bias.len()) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
            if relu {
                *v = v.max(0.0);
            }
        }
    }
}

/// The residual join of a BasicBlock, portably: `y = relu(y + r)`.
pub fn add_relu(y: &mut [f32], r: &[f32]) {
    for (v, &a) in y.iter_mut().zip(r) {
        *v = (*v + a).max(0.0);
    }
}

/// [`add_relu`] (`y = max(y + r, 0)`, same bits: `max` gives +0 for a sum that is ±0 or NaN
/// either way) at [`Simd::active`].
pub fn residual_relu(y: &mut [f32], r: &[f32]) {
    residual_relu_on(Simd::active(), y, r)
}

/// [`residual_relu`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it.
pub fn residual_relu_on(simd: Simd, y: &mut [f32], r: &[f32]) {
    simd.check();
    let n = y.len().min(r.len());
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            let py = y.as_mut_ptr();
            // SAFETY: the CPU has the feature (checked); both hold `n` floats.
            return unsafe { x86::residual_relu_avx512(py, py, r.as_ptr(), n) };
        }
    }
    let _ = n;
    add_relu(y, r)
}

/// [`residual_relu`] with the sum stored in `r`: `r = max(y + r, 0)`, the same operations in
/// the same order, hence the same bits.
pub fn residual_relu_into(y: &[f32], r: &mut [f32]) {
    residual_relu_into_on(Simd::active(), y, r)
}

/// [`residual_relu_into`] at level `simd`; panics if the CPU lacks it.
pub fn residual_relu_into_on(simd: Simd, y: &[f32], r: &mut [f32]) {
    simd.check();
    let n = y.len().min(r.len());
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            let pr = r.as_mut_ptr();
            // SAFETY: the CPU has the feature (checked); both hold `n` floats.
            return unsafe { x86::residual_relu_avx512(pr, y.as_ptr(), pr, n) };
        }
    }
    let _ = n;
    for (a, &v) in r.iter_mut().zip(y) {
        *a = (v + *a).max(0.0);
    }
}

/// The body that runs the `residual` and `concat` families at level `simd`.
pub(crate) fn avx512_or_portable(simd: Simd) -> &'static str {
    match simd {
        Simd::Avx512 => "avx512",
        _ => "portable",
    }
}

/// `dst[r][col..col + cb] = b[r]` for every row of `dst` (rows `w` floats apart, `b` rows `cb`
/// wide), in 64-byte moves on AVX-512 (a `memcpy` call per row costs about as much as the
/// bytes it moves).
pub fn copy_columns(dst: &mut [f32], w: usize, col: usize, b: &[f32], cb: usize) {
    copy_columns_on(Simd::active(), dst, w, col, b, cb)
}

/// [`copy_columns`] at level `simd`; panics if the CPU lacks it.
pub fn copy_columns_on(simd: Simd, dst: &mut [f32], w: usize, col: usize, b: &[f32], cb: usize) {
    simd.check();
    if cb == 0 {
        return;
    }
    assert!(
        col + cb <= w,
        "columns {col}..{} outside rows {w} wide",
        col + cb
    );
    let n = dst.len() / w;
    let b = &b[..n * cb];
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            // SAFETY: the CPU has the feature; `dst` holds `n` rows of `w`, `b` of `cb`.
            return unsafe { x86::copy_columns_avx512(dst, w, col, b, cb) };
        }
    }
    for (row, src) in dst.chunks_exact_mut(w).zip(b.chunks_exact(cb)) {
        row[col..col + cb].copy_from_slice(src);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// `dst[i] = max(y[i] + r[i], 0)` for `i < n`; `dst` may be `y` or `r` (each element is read
    /// before it is written).
    ///
    /// # Safety
    /// The CPU has AVX-512F; the pointers are valid for `n` floats.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn residual_relu_avx512(
        dst: *mut f32,
        py: *const f32,
        pr: *const f32,
        n: usize,
    ) {
        let zero = _mm512_setzero_ps();
        let mut i = 0;
        while i < n {
            let m = if n - i >= 16 {
                u16::MAX
            } else {
                ((1u32 << (n - i)) - 1) as u16
            };
            let v = _mm512_add_ps(
                _mm512_maskz_loadu_ps(m, py.add(i)),
                _mm512_maskz_loadu_ps(m, pr.add(i)),
            );
            // vmaxps(v, 0): v where v > 0, else the second operand (+0, also for NaN).
            _mm512_mask_storeu_ps(dst.add(i), m, _mm512_max_ps(v, zero));
            i += 16;
        }
    }

    /// The column copy on AVX-512: 16 floats a move, a masked move for the last < 16.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `b` holds `cb` floats for every whole row of `dst` (`w` floats),
    /// and `col + cb <= w`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn copy_columns_avx512(
        dst: &mut [f32],
        w: usize,
        col: usize,
        b: &[f32],
        cb: usize,
    ) {
        let n = dst.len() / w.max(1);
        debug_assert!(b.len() >= n * cb && col + cb <= w);
        let (o, pb) = (dst.as_mut_ptr(), b.as_ptr());
        for r in 0..n {
            let (d, s) = (o.add(r * w + col), pb.add(r * cb));
            let mut j = 0;
            while j + 16 <= cb {
                _mm512_storeu_ps(d.add(j), _mm512_loadu_ps(s.add(j)));
                j += 16;
            }
            if j < cb {
                let m = ((1u32 << (cb - j)) - 1) as u16;
                _mm512_mask_storeu_ps(d.add(j), m, _mm512_maskz_loadu_ps(m, s.add(j)));
            }
        }
    }
}
