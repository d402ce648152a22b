//! AVX2+FMA micro-kernels: f32 6×16 (12 ymm accumulators, the classic Haswell shape), int8
//! 6×16 with AVX-VNNI `vpdpbusd` on ymm where the CPU has it (Alder Lake and later: 32 MACs per
//! instruction on `u8 = i8 + 128` activations, the excess `128·Σq` subtracted at the end, as
//! on AVX-512 VNNI), else int8 4×16 with `pmaddubsw`+`pmaddwd`. `pmaddubsw` multiplies u8 by i8 and saturates pair sums in
//! i16, so it is fed `|w|` (u8, ≤ 128) and `sign(a, w)` (i8, |a| ≤ 127): each pair sum is at most
//! 2·128·127 = 32512 < 32767, hence exact for every int8 weight including −128.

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
unsafe fn i8_tile<const MR: usize, const NV: usize>(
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
            babs[v] = _mm256_abs_epi8(bv[v]);
        }
        for r in 0..MR {
            let av =
                _mm256_set1_epi32((a.add(r * STRIP_I8 + 4 * g) as *const i32).read_unaligned());
            for v in 0..NV {
                let s = _mm256_sign_epi8(av, bv[v]);
                let p16 = _mm256_maddubs_epi16(babs[v], s);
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
    ) {
        macro_rules! go {
            ($nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => i8_tile::<$m, $nv>(groups, a, b, c, nvalid, accumulate, sa, sw),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 16 {
            go!(2; 1 2 3 4)
        } else {
            go!(1; 1 2 3 4)
        }
    }
    unsafe fn absmax(x: *const f32, n: usize) -> f32 {
        absmax_avx2(x, n)
    }
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
        quantize_avx2(x, n, inv, 0, dst)
    }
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
    unsafe fn absmax(x: *const f32, n: usize) -> f32 {
        absmax_avx2(x, n)
    }
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
        quantize_avx2(x, n, inv, 0x80, dst)
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn absmax_avx2(x: *const f32, n: usize) -> f32 {
    super::int8::absmax(std::slice::from_raw_parts(x, n))
}

#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_avx2(x: *const f32, n: usize, inv: f32, xor: u8, dst: *mut u8) {
    super::int8::quantize(
        std::slice::from_raw_parts(x, n),
        inv,
        xor,
        std::slice::from_raw_parts_mut(dst, n),
    )
}
