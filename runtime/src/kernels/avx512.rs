//! AVX-512 micro-kernels: f32 12×32 (24 zmm accumulators, one broadcast FMA per 16 MACs) and
//! int8 12×32 with VNNI `vpdpbusd` (64 MACs per instruction on `u8 = i8 + 128` activations, the
//! excess `128·Σq` subtracted at the end). Narrow last panels use one vector and masked stores.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

use super::driver::{F32Kernel, I8Kernel, MAX_MR, STRIP_I8};
use std::arch::x86_64::*;

pub(crate) struct Avx512F32;
pub(crate) struct Avx512Vnni;

/// Lane mask of the first `cols` (clamped to 16) lanes.
#[inline(always)]
pub(crate) fn mask16(cols: usize) -> __mmask16 {
    if cols >= 16 {
        0xFFFF
    } else {
        ((1u32 << cols) - 1) as __mmask16
    }
}

/// `k` steps ahead at which [`f32_tile`] prefetches its weight panel (4 to 32 measured alike).
const PF_K: usize = 8;

#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn f32_tile<const MR: usize, const NV: usize>(
    kc: usize,
    a: &[*const f32; MAX_MR],
    b: *const f32,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    let mut bp = b;
    for p in 0..kc {
        let mut bv = [_mm512_setzero_ps(); NV];
        for v in 0..NV {
            bv[v] = _mm512_loadu_ps(bp.add(16 * v));
        }
        // The panel row PF_K steps ahead into L1 (past the end: the next panel's start, which
        // follows in memory). The panel streams from L2 for every row block and the hardware
        // prefetcher alone leaves its loads waiting (tile probe, K = 192, panels in L2: 156 ->
        // 170 GFLOP/s). A hint: never faults, results unchanged.
        for v in 0..NV {
            _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(16 * (NV * PF_K + v)) as *const i8);
        }
        for r in 0..MR {
            let av = _mm512_set1_ps(*a[r].add(p));
            for v in 0..NV {
                acc[r][v] = _mm512_fmadd_ps(av, bv[v], acc[r][v]);
            }
        }
        bp = bp.add(16 * NV);
    }
    for r in 0..MR {
        for v in 0..NV {
            let cp = c[r].add(16 * v);
            let m = mask16(nvalid - 16 * v);
            let mut out = acc[r][v];
            if accumulate {
                out = _mm512_add_ps(_mm512_maskz_loadu_ps(m, cp), out);
            }
            _mm512_mask_storeu_ps(cp, m, out);
        }
    }
}

impl F32Kernel for Avx512F32 {
    const MR: usize = 12;
    const NR: usize = 32;
    const VW: usize = 16;
    unsafe fn tile(
        mr: usize,
        kc: usize,
        a: &[*const f32; MAX_MR],
        b: *const f32,
        stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
    ) {
        macro_rules! go {
            ($nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => f32_tile::<$m, $nv>(kc, a, b, c, nvalid, accumulate),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 32 {
            go!(2; 1 2 3 4 5 6 7 8 9 10 11 12)
        } else {
            go!(1; 1 2 3 4 5 6 7 8 9 10 11 12)
        }
    }
}

#[inline]
#[target_feature(enable = "avx512f,avx512vnni")]
#[allow(clippy::too_many_arguments)]
unsafe fn vnni_tile<const MR: usize, const NV: usize>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
    corr: *const i32,
) {
    let mut acc = [[_mm512_setzero_si512(); NV]; MR];
    let mut bp = b;
    for g in 0..groups {
        let mut bv = [_mm512_setzero_si512(); NV];
        for v in 0..NV {
            bv[v] = _mm512_loadu_si512(bp.add(64 * v) as *const _);
        }
        for r in 0..MR {
            let av =
                _mm512_set1_epi32((a.add(r * STRIP_I8 + 4 * g) as *const i32).read_unaligned());
            for v in 0..NV {
                acc[r][v] = _mm512_dpbusd_epi32(acc[r][v], av, bv[v]);
            }
        }
        bp = bp.add(64 * NV);
    }
    for v in 0..NV {
        let m = mask16(nvalid - 16 * v);
        let swv = _mm512_loadu_ps(sw.add(16 * v));
        let cv = if corr.is_null() {
            _mm512_setzero_si512()
        } else {
            _mm512_loadu_si512(corr.add(16 * v) as *const _)
        };
        for r in 0..MR {
            let d = _mm512_sub_epi32(acc[r][v], cv);
            store_dequantized(d, sa[r], swv, c[r].add(16 * v), m, accumulate);
        }
    }
}

/// The float epilogue of every AVX-512 int8 kernel (VNNI and AMX): `c (+)= (d as f32) · (sa ·
/// sw)` on the lanes of `m`, the same operations in the same order as every other int8 path,
/// hence the same bits.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn store_dequantized(
    d: __m512i,
    sa: f32,
    swv: __m512,
    cp: *mut f32,
    m: __mmask16,
    accumulate: bool,
) {
    let sc = _mm512_mul_ps(_mm512_set1_ps(sa), swv);
    let mut out = _mm512_mul_ps(_mm512_cvtepi32_ps(d), sc);
    if accumulate {
        out = _mm512_add_ps(_mm512_maskz_loadu_ps(m, cp), out);
    }
    _mm512_mask_storeu_ps(cp, m, out);
}

impl I8Kernel for Avx512Vnni {
    const MR: usize = 12;
    const NR: usize = 32;
    const VW: usize = 16;
    const XOR: u8 = 0x80;
    unsafe fn tile(
        mr: usize,
        groups: usize,
        a: *const u8,
        b: *const i8,
        stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
        sa: &[f32; MAX_MR],
        sw: *const f32,
        corr: *const i32,
        _nonneg: bool,
    ) {
        macro_rules! go {
            ($nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => vnni_tile::<$m, $nv>(groups, a, b, c, nvalid, accumulate, sa, sw, corr),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 32 {
            go!(2; 1 2 3 4 5 6 7 8 9 10 11 12)
        } else {
            go!(1; 1 2 3 4 5 6 7 8 9 10 11 12)
        }
    }
    avx512_row_passes!();
}

/// The AVX-512 row passes of an int8 kernel (absmax, quantisation, strip loads) with its own
/// `XOR` byte: one definition for the AVX-512 VNNI and the AMX kernels.
macro_rules! avx512_row_passes {
    () => {
        unsafe fn absmax(x: *const f32, n: usize) -> f32 {
            $crate::kernels::avx512::absmax512(x, n)
        }
        unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
            $crate::kernels::avx512::quantize512(x, n, inv, Self::XOR, dst, n)
        }
        unsafe fn quantize_padded(x: *const f32, n: usize, inv: f32, dst: *mut u8, padded: usize) {
            $crate::kernels::avx512::quantize512(x, n, inv, Self::XOR, dst, padded)
        }
        unsafe fn load_rows(
            src: &[*const u8; $crate::kernels::driver::MAX_MR],
            mr: usize,
            k0: usize,
            n: usize,
            dst: *mut u8,
            padded: usize,
        ) {
            $crate::kernels::avx512::load_rows512(src, mr, k0, n, dst, padded, Self::XOR)
        }
    };
}
pub(crate) use avx512_row_passes;

/// [`I8Kernel::load_rows`] with [`load_row512`]'s loads and stores: the masks computed once
/// for the block, the row loop inside this instruction set.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn load_rows512(
    src: &[*const u8; MAX_MR],
    mr: usize,
    k0: usize,
    n: usize,
    dst: *mut u8,
    padded: usize,
    xor: u8,
) {
    let fill = _mm512_set1_epi8(xor as i8);
    let chunks = padded.div_ceil(64);
    if chunks == 2 && n > 64 {
        // The common row of 65..=128 bytes: one full and one masked load.
        let m1: __mmask64 = if n >= 128 { !0 } else { (1u64 << (n - 64)) - 1 };
        for r in 0..mr {
            let s = src[r].add(k0);
            let d = dst.add(r * STRIP_I8);
            let v0 = _mm512_loadu_si512(s as *const _);
            let v1 = _mm512_mask_loadu_epi8(fill, m1, s.add(64) as *const i8);
            _mm512_storeu_si512(d as *mut _, v0);
            _mm512_storeu_si512(d.add(64) as *mut _, v1);
        }
        return;
    }
    for r in 0..mr {
        load_row512(src[r].add(k0), n, dst.add(r * STRIP_I8), padded, xor);
    }
}

/// [`I8Kernel::load_row`] in 64-byte masked loads (no `memcpy` call per row).
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn load_row512(src: *const u8, n: usize, dst: *mut u8, padded: usize, xor: u8) {
    let fill = _mm512_set1_epi8(xor as i8);
    let mut i = 0;
    while i < padded {
        let left = n.saturating_sub(i);
        let m: __mmask64 = if left >= 64 { !0 } else { (1u64 << left) - 1 };
        let v = _mm512_mask_loadu_epi8(fill, m, src.add(i) as *const i8);
        _mm512_storeu_si512(dst.add(i) as *mut _, v);
        i += 64;
    }
}

/// `max |x[i]|` in four independent accumulators (one `vmaxps` chain would cost its latency
/// per 16 floats); max is exact, so the order does not change the result.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn absmax512(x: *const f32, n: usize) -> f32 {
    let mut m = [_mm512_setzero_ps(); 4];
    let mut i = 0;
    while i + 64 <= n {
        for (j, mj) in m.iter_mut().enumerate() {
            *mj = _mm512_max_ps(*mj, _mm512_abs_ps(_mm512_loadu_ps(x.add(i + 16 * j))));
        }
        i += 64;
    }
    while i < n {
        let v = _mm512_maskz_loadu_ps(mask16(n - i), x.add(i));
        m[0] = _mm512_max_ps(m[0], _mm512_abs_ps(v));
        i += 16;
    }
    let m = _mm512_max_ps(_mm512_max_ps(m[0], m[1]), _mm512_max_ps(m[2], m[3]));
    _mm512_reduce_max_ps(m)
}

/// Same values as [`super::int8::quantize`]: clamp, round to nearest even, saturate to i8,
/// then `xor` bytes up to `padded`. 64 floats per step through two saturating packs (exact:
/// the values are already in −127..=127) and one dword permute back into order.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub(crate) unsafe fn quantize512(
    x: *const f32,
    n: usize,
    inv: f32,
    xor: u8,
    dst: *mut u8,
    padded: usize,
) {
    let s = _mm512_set1_ps(inv);
    let lo = _mm512_set1_ps(-127.0);
    let hi = _mm512_set1_ps(127.0);
    let fill = _mm512_set1_epi8(xor as i8);
    let q32 =
        |v: __m512| _mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(v, s), lo), hi));
    // After the packs, 128-bit lane L holds dwords [a_L, b_L, c_L, d_L] (4 bytes each).
    let order = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
    let mut i = 0;
    while i + 64 <= n {
        let a = q32(_mm512_loadu_ps(x.add(i)));
        let b = q32(_mm512_loadu_ps(x.add(i + 16)));
        let c = q32(_mm512_loadu_ps(x.add(i + 32)));
        let d = q32(_mm512_loadu_ps(x.add(i + 48)));
        let abcd = _mm512_packs_epi16(_mm512_packs_epi32(a, b), _mm512_packs_epi32(c, d));
        let out = _mm512_xor_si512(_mm512_permutexvar_epi32(order, abcd), fill);
        _mm512_storeu_si512(dst.add(i) as *mut _, out);
        i += 64;
    }
    let flip = _mm_set1_epi8(xor as i8);
    while i < n {
        let m = mask16(n - i);
        let q = _mm512_cvtsepi32_epi8(q32(_mm512_maskz_loadu_ps(m, x.add(i))));
        _mm_mask_storeu_epi8(dst.add(i) as *mut i8, m, _mm_xor_si128(q, flip));
        i += 16;
    }
    let mut t = n;
    while t < padded {
        let left = padded - t;
        let m: __mmask64 = if left >= 64 { !0 } else { (1u64 << left) - 1 };
        _mm512_mask_storeu_epi8(dst.add(t) as *mut i8, m, fill);
        t += 64;
    }
}
