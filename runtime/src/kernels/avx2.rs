//! AVX2+FMA micro-kernels: f32 6×16 (12 ymm accumulators, the classic Haswell shape), int8
//! 6×16 with AVX-VNNI `vpdpbusd` on ymm where the CPU has it (Alder Lake and later: 32 MACs per
//! instruction on `u8 = i8 + 128` activations, the excess `128·Σq` subtracted at the end, as
//! on AVX-512 VNNI), else int8 4×16 with `pmaddubsw`+`pmaddwd`. `pmaddubsw` multiplies u8 by
//! i8 and saturates pair sums in i16. A strip whose activations are all in 0..=127 (after a
//! ReLU: most layers) goes in as the u8 operand as it is; any other strip is fed as `|w|` (u8,
//! ≤ 128) and `sign(a, w)` (i8, |a| ≤ 127), one `psignb` more per product. Either way each pair
//! sum is at most 2·128·127 = 32512 < 32767, hence exact for every int8 weight including −128.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

use super::driver::{F32Kernel, I8Kernel, MAX_MR, STRIP_I8};
use std::arch::x86_64::*;

pub(crate) struct Avx2F32;
pub(crate) struct AvxVnniI8;
pub(crate) struct Avx2I8;

/// `MASKS[8 - n..][..8]` selects the first `n` lanes.
static MASKS: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

#[inline(always)]
unsafe fn mask8(cols: usize) -> __m256i {
    _mm256_loadu_si256(MASKS.as_ptr().add(8 - cols.min(8)) as *const __m256i)
}

#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn store8(cp: *mut f32, cols: usize, out: __m256, accumulate: bool) {
    if cols >= 8 {
        let o = if accumulate {
            _mm256_add_ps(_mm256_loadu_ps(cp), out)
        } else {
            out
        };
        _mm256_storeu_ps(cp, o);
    } else {
        let m = mask8(cols);
        let o = if accumulate {
            _mm256_add_ps(_mm256_maskload_ps(cp, m), out)
        } else {
            out
        };
        _mm256_maskstore_ps(cp, m, o);
    }
}

/// `k` steps ahead at which [`f32_tile`] prefetches its weight panel.
const PF_K: usize = 8;

#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn f32_tile<const MR: usize, const NV: usize>(
    kc: usize,
    a: &[*const f32; MAX_MR],
    b: *const f32,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm256_setzero_ps(); NV]; MR];
    let mut bp = b;
    for p in 0..kc {
        let mut bv = [_mm256_setzero_ps(); NV];
        for v in 0..NV {
            bv[v] = _mm256_loadu_ps(bp.add(8 * v));
        }
        // The weight panel PF_K steps ahead into L1, as in the AVX-512 tile (a hint).
        _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(8 * NV * PF_K) as *const i8);
        for r in 0..MR {
            let av = _mm256_broadcast_ss(&*a[r].add(p));
            for v in 0..NV {
                acc[r][v] = _mm256_fmadd_ps(av, bv[v], acc[r][v]);
            }
        }
        bp = bp.add(8 * NV);
    }
    for r in 0..MR {
        for v in 0..NV {
            store8(c[r].add(8 * v), nvalid - 8 * v, acc[r][v], accumulate);
        }
    }
}

impl F32Kernel for Avx2F32 {
    const MR: usize = 6;
    const NR: usize = 16;
    const VW: usize = 8;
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
        if stride == 16 {
            go!(2; 1 2 3 4 5 6)
        } else {
            go!(1; 1 2 3 4 5 6)
        }
    }
}

/// The float epilogue of both AVX2 int8 kernels: `c (+)= (d as f32) · (sa · sw)` on the first
/// `cols` lanes, the same operations as every other int8 path.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn store_dequantized(
    d: __m256i,
    sa: f32,
    swv: __m256,
    cp: *mut f32,
    cols: usize,
    accumulate: bool,
) {
    let sc = _mm256_mul_ps(_mm256_set1_ps(sa), swv);
    store8(
        cp,
        cols,
        _mm256_mul_ps(_mm256_cvtepi32_ps(d), sc),
        accumulate,
    );
}

#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn i8_tile<const MR: usize, const NV: usize, const NONNEG: bool>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    let ones = _mm256_set1_epi16(1);
    let mut acc = [[_mm256_setzero_si256(); NV]; MR];
    let mut bp = b;
    for g in 0..groups {
        let mut bv = [_mm256_setzero_si256(); NV];
        let mut babs = [_mm256_setzero_si256(); NV];
        for v in 0..NV {
            bv[v] = _mm256_loadu_si256(bp.add(32 * v) as *const __m256i);
            if !NONNEG {
                babs[v] = _mm256_abs_epi8(bv[v]);
            }
        }
        for r in 0..MR {
            let av =
                _mm256_set1_epi32((a.add(r * STRIP_I8 + 4 * g) as *const i32).read_unaligned());
            for v in 0..NV {
                let p16 = if NONNEG {
                    _mm256_maddubs_epi16(av, bv[v])
                } else {
                    _mm256_maddubs_epi16(babs[v], _mm256_sign_epi8(av, bv[v]))
                };
                acc[r][v] = _mm256_add_epi32(acc[r][v], _mm256_madd_epi16(p16, ones));
            }
        }
        bp = bp.add(32 * NV);
    }
    for v in 0..NV {
        let swv = _mm256_loadu_ps(sw.add(8 * v));
        for r in 0..MR {
            store_dequantized(
                acc[r][v],
                sa[r],
                swv,
                c[r].add(8 * v),
                nvalid - 8 * v,
                accumulate,
            );
        }
    }
}

impl I8Kernel for Avx2I8 {
    const MR: usize = 4;
    const NR: usize = 16;
    const VW: usize = 8;
    const XOR: u8 = 0;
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
        _corr: *const i32,
        nonneg: bool,
    ) {
        macro_rules! go {
            ($nn:literal, $nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => i8_tile::<$m, $nv, $nn>(groups, a, b, c, nvalid, accumulate, sa, sw),)*
                    _ => unreachable!(),
                }
            };
        }
        match (nonneg, stride == 16) {
            (true, true) => go!(true, 2; 1 2 3 4),
            (true, false) => go!(true, 1; 1 2 3 4),
            (false, true) => go!(false, 2; 1 2 3 4),
            (false, false) => go!(false, 1; 1 2 3 4),
        }
    }
    unsafe fn strip_nonneg(a: *const u8, mr: usize, bytes: usize) -> bool {
        strip_nonneg_avx2(a, mr, bytes)
    }
    avx2_row_passes!();
}

#[inline]
#[target_feature(enable = "avx2,fma,avxvnni")]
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
    let mut acc = [[_mm256_setzero_si256(); NV]; MR];
    let mut bp = b;
    for g in 0..groups {
        let mut bv = [_mm256_setzero_si256(); NV];
        for v in 0..NV {
            bv[v] = _mm256_loadu_si256(bp.add(32 * v) as *const __m256i);
        }
        for r in 0..MR {
            let av =
                _mm256_set1_epi32((a.add(r * STRIP_I8 + 4 * g) as *const i32).read_unaligned());
            for v in 0..NV {
                acc[r][v] = _mm256_dpbusd_avx_epi32(acc[r][v], av, bv[v]);
            }
        }
        bp = bp.add(32 * NV);
    }
    for v in 0..NV {
        let swv = _mm256_loadu_ps(sw.add(8 * v));
        let cv = _mm256_loadu_si256(corr.add(8 * v) as *const __m256i);
        for r in 0..MR {
            let d = _mm256_sub_epi32(acc[r][v], cv);
            store_dequantized(d, sa[r], swv, c[r].add(8 * v), nvalid - 8 * v, accumulate);
        }
    }
}

impl I8Kernel for AvxVnniI8 {
    const MR: usize = 6;
    const NR: usize = 16;
    const VW: usize = 8;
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
        if stride == 16 {
            go!(2; 1 2 3 4 5 6)
        } else {
            go!(1; 1 2 3 4 5 6)
        }
    }
    avx2_row_passes!();
}

/// The AVX2 row passes of an int8 kernel (strip loads, absmax, quantisation) with its own
/// `XOR` byte: one definition for the `pmaddubsw` and the AVX-VNNI kernels.
macro_rules! avx2_row_passes {
    () => {
        unsafe fn load_rows(
            src: &[*const u8; MAX_MR],
            mr: usize,
            k0: usize,
            n: usize,
            dst: *mut u8,
            padded: usize,
        ) {
            load_rows_avx2(src, mr, k0, n, dst, padded, Self::XOR)
        }
        unsafe fn absmax(x: *const f32, n: usize) -> f32 {
            absmax_avx2(x, n)
        }
        unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
            quantize_avx2(x, n, inv, Self::XOR, dst)
        }
    };
}
use avx2_row_passes;

/// [`I8Kernel::load_rows`] in 32-byte dword-masked loads (`n` is a multiple of 4) instead of a
/// `memcpy` call per row, which cost more than the products on rows of 32 bytes.
#[target_feature(enable = "avx2,fma")]
unsafe fn load_rows_avx2(
    src: &[*const u8; MAX_MR],
    mr: usize,
    k0: usize,
    n: usize,
    dst: *mut u8,
    padded: usize,
    xor: u8,
) {
    debug_assert_eq!(n % 4, 0);
    let fill = _mm256_set1_epi8(xor as i8);
    for r in 0..mr {
        let s = src[r].add(k0);
        let d = dst.add(r * STRIP_I8);
        let mut i = 0;
        while i < padded {
            let m = mask8(n.saturating_sub(i) / 4);
            let v = _mm256_maskload_epi32(s.add(i) as *const i32, m);
            let v = _mm256_blendv_epi8(fill, v, m);
            _mm256_storeu_si256(d.add(i) as *mut __m256i, v);
            i += 32;
        }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn absmax_avx2(x: *const f32, n: usize) -> f32 {
    super::int8::absmax(std::slice::from_raw_parts(x, n))
}

/// Same values as [`super::int8::quantize`] (and `avx512::quantize512`): clamp, round to
/// nearest even, then `xor`. 32 floats per step through two saturating packs (exact: the
/// values are already in −127..=127) and one dword permute back into order; the tail goes
/// through the same step on a zero-padded copy. (The compiler's version of the scalar loop
/// was 13 % of an int8 frame.)
#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_avx2(x: *const f32, n: usize, inv: f32, xor: u8, dst: *mut u8) {
    let s = _mm256_set1_ps(inv);
    let lo = _mm256_set1_ps(-127.0);
    let hi = _mm256_set1_ps(127.0);
    let fill = _mm256_set1_epi8(xor as i8);
    // After the packs, 128-bit lane L holds dwords [a_L, b_L, c_L, d_L] (4 bytes each).
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let step = |src: *const f32| {
        let q32 = |v: __m256| {
            _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(v, s), lo), hi))
        };
        let a = q32(_mm256_loadu_ps(src));
        let b = q32(_mm256_loadu_ps(src.add(8)));
        let c = q32(_mm256_loadu_ps(src.add(16)));
        let d = q32(_mm256_loadu_ps(src.add(24)));
        let abcd = _mm256_packs_epi16(_mm256_packs_epi32(a, b), _mm256_packs_epi32(c, d));
        _mm256_xor_si256(_mm256_permutevar8x32_epi32(abcd, order), fill)
    };
    let mut i = 0;
    while i + 32 <= n {
        _mm256_storeu_si256(dst.add(i) as *mut __m256i, step(x.add(i)));
        i += 32;
    }
    if i < n {
        let mut tail = [0f32; 32];
        std::ptr::copy_nonoverlapping(x.add(i), tail.as_mut_ptr(), n - i);
        let mut out = [0u8; 32];
        _mm256_storeu_si256(out.as_mut_ptr() as *mut __m256i, step(tail.as_ptr()));
        std::ptr::copy_nonoverlapping(out.as_ptr(), dst.add(i), n - i);
    }
}

/// No byte of the strip's first `mr` rows (`bytes` each, a multiple of 4) has its sign bit set.
#[target_feature(enable = "avx2,fma")]
unsafe fn strip_nonneg_avx2(a: *const u8, mr: usize, bytes: usize) -> bool {
    let mut any = _mm256_setzero_si256();
    let mut tail = 0u32;
    for r in 0..mr {
        let row = a.add(r * STRIP_I8);
        let mut t = 0;
        while t + 32 <= bytes {
            any = _mm256_or_si256(any, _mm256_loadu_si256(row.add(t) as *const __m256i));
            t += 32;
        }
        while t < bytes {
            tail |= (row.add(t) as *const u32).read_unaligned();
            t += 4;
        }
    }
    _mm256_movemask_epi8(any) == 0 && tail & 0x8080_8080 == 0
}
