//! NEON micro-kernels (aarch64): f32 8×12 with `fmla` (24 accumulators of NEON's 32 registers,
//! three for the weight row, one broadcast); int8 8×8 with `smmla` (FEAT_I8MM: a 2×8 by 8×2
//! product, 32 MACs per instruction), else 8×12 with `sdot` (FEAT_DotProd: 16 MACs per
//! instruction), both i8 × i8 straight into i32 (no zero-point correction); and on cores without
//! either (Cortex-A53/A55 class without the extensions) int8 4×8 with widening multiplies:
//! `smull`/`smlal` multiply 8 bytes into i16 (the products of two groups summed there: at most
//! 2·127·128 = 32,512, exact) and `sadalp` adds pairs into i32. Narrow last panels use one vector.
//!
//! f32: `fmla` rounds once per multiply-add where the portable tile rounds twice, so results agree
//! with the portable path to the tests' tolerance, not bit for bit (as for AVX2 and AVX-512); each
//! output is the same sequence of operations whatever the row block, panel or thread split, so
//! results are bit-identical across thread counts. int8: integer dots are exact and the epilogue
//! `c (+)= (d as f32)·(sa·sw)` is the portable one's, so every int8 kernel gives the same bits.
//!
//! `sdot` and `smmla` are written as inline assembly: their intrinsics (`vdotq_s32`,
//! `vmmlaq_s32`) are not stable Rust yet.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

use super::driver::{F32Kernel, I8Kernel, MAX_MR, STRIP_I8};
use std::arch::aarch64::*;

pub(crate) struct NeonF32;
pub(crate) struct NeonDotI8;
pub(crate) struct NeonMmlaI8;
pub(crate) struct NeonI8;

/// `c[0..cols] (+)= out[0..cols]` for `cols` up to 4 (nothing for 0).
#[inline(always)]
unsafe fn store4(cp: *mut f32, cols: usize, out: float32x4_t, accumulate: bool) {
    if cols >= 4 {
        let o = if accumulate {
            vaddq_f32(vld1q_f32(cp), out)
        } else {
            out
        };
        vst1q_f32(cp, o);
    } else if cols > 0 {
        let mut t = [0f32; 4];
        vst1q_f32(t.as_mut_ptr(), out);
        for j in 0..cols {
            let v = cp.add(j);
            *v = if accumulate { *v + t[j] } else { t[j] };
        }
    }
}

#[inline]
#[target_feature(enable = "neon")]
unsafe fn f32_tile<const MR: usize, const NV: usize>(
    kc: usize,
    a: &[*const f32; MAX_MR],
    b: *const f32,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
) {
    let mut acc = [[vdupq_n_f32(0.0); NV]; MR];
    let mut ar = [std::ptr::null::<f32>(); MR];
    ar.copy_from_slice(&a[..MR]);
    let mut bp = b;
    for p in 0..kc {
        let mut bv = [vdupq_n_f32(0.0); NV];
        for v in 0..NV {
            bv[v] = vld1q_f32(bp.add(4 * v));
        }
        for r in 0..MR {
            let av = *ar[r].add(p);
            for v in 0..NV {
                // `fmla v.4s, v.4s, v.s[0]`: acc + b·a, one rounding.
                acc[r][v] = vfmaq_n_f32(acc[r][v], bv[v], av);
            }
        }
        bp = bp.add(4 * NV);
    }
    for r in 0..MR {
        for v in 0..NV {
            store4(
                c[r].add(4 * v),
                nvalid.saturating_sub(4 * v),
                acc[r][v],
                accumulate,
            );
        }
    }
}

impl F32Kernel for NeonF32 {
    const MR: usize = 8;
    const NR: usize = 12;
    const VW: usize = 4;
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
        if stride == 12 {
            go!(3; 1 2 3 4 5 6 7 8)
        } else {
            go!(1; 1 2 3 4 5 6 7 8)
        }
    }
}

/// `acc[i] += Σ_{t<4} b[4i + t] · a[4i + t]` (i8 × i8 into i32): one `sdot`.
#[inline(always)]
unsafe fn sdot(mut acc: int32x4_t, b: int8x16_t, a: int8x16_t) -> int32x4_t {
    std::arch::asm!(
        "sdot {acc:v}.4s, {b:v}.16b, {a:v}.16b",
        acc = inout(vreg) acc,
        b = in(vreg) b,
        a = in(vreg) a,
        options(pure, nomem, nostack, preserves_flags)
    );
    acc
}

/// The float epilogue of both int8 kernels: `c (+)= (d as f32)·(sa·sw)` on the first `cols`
/// lanes, the same operations as every other int8 path.
#[inline(always)]
unsafe fn store_dequantized(
    d: int32x4_t,
    sa: f32,
    swv: float32x4_t,
    cp: *mut f32,
    cols: usize,
    accumulate: bool,
) {
    let sc = vmulq_f32(vdupq_n_f32(sa), swv);
    store4(cp, cols, vmulq_f32(vcvtq_f32_s32(d), sc), accumulate);
}

#[inline]
#[target_feature(enable = "neon,dotprod")]
#[allow(clippy::too_many_arguments)]
unsafe fn dot_tile<const MR: usize, const NV: usize>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    let mut acc = [[vdupq_n_s32(0); NV]; MR];
    let mut bp = b;
    for g in 0..groups {
        // One group: 4 `k` of 4 columns per vector, `[col][4]`, the operand shape of `sdot`.
        let mut bv = [vdupq_n_s8(0); NV];
        for v in 0..NV {
            bv[v] = vld1q_s8(bp.add(16 * v));
        }
        for r in 0..MR {
            // The row's 4 bytes of this group in every lane (strip rows are 4-byte aligned).
            let av = vreinterpretq_s8_s32(vld1q_dup_s32(a.add(r * STRIP_I8 + 4 * g) as *const i32));
            for v in 0..NV {
                acc[r][v] = sdot(acc[r][v], bv[v], av);
            }
        }
        bp = bp.add(16 * NV);
    }
    for v in 0..NV {
        let cols = nvalid.saturating_sub(4 * v);
        let swv = vld1q_f32(sw.add(4 * v));
        for r in 0..MR {
            store_dequantized(acc[r][v], sa[r], swv, c[r].add(4 * v), cols, accumulate);
        }
    }
}

impl I8Kernel for NeonDotI8 {
    const MR: usize = 8;
    const NR: usize = 12;
    const VW: usize = 4;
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
        _nonneg: bool,
    ) {
        macro_rules! go {
            ($nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => dot_tile::<$m, $nv>(groups, a, b, c, nvalid, accumulate, sa, sw),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 12 {
            go!(3; 1 2 3 4 5 6 7 8)
        } else {
            go!(1; 1 2 3 4 5 6 7 8)
        }
    }
    unsafe fn absmax(x: *const f32, n: usize) -> f32 {
        super::int8::absmax(std::slice::from_raw_parts(x, n))
    }
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
        super::int8::quantize(
            std::slice::from_raw_parts(x, n),
            inv,
            0,
            std::slice::from_raw_parts_mut(dst, n),
        )
    }
}

#[inline]
#[target_feature(enable = "neon")]
#[allow(clippy::too_many_arguments)]
unsafe fn wide_tile<const MR: usize, const NV: usize>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    // lo[r][v]: columns 4v, 4v + 1 of row r, two partial sums each (k pairs 0-1 and 2-3 of a
    // group); hi[r][v]: columns 4v + 2, 4v + 3.
    let mut lo = [[vdupq_n_s32(0); NV]; MR];
    let mut hi = [[vdupq_n_s32(0); NV]; MR];
    let mut bp = b;
    let mut g = 0;
    while g < groups {
        let two = g + 1 < groups;
        let mut b0 = [vdupq_n_s8(0); NV];
        let mut b1 = [vdupq_n_s8(0); NV];
        for v in 0..NV {
            b0[v] = vld1q_s8(bp.add(16 * v));
            if two {
                b1[v] = vld1q_s8(bp.add(16 * (NV + v)));
            }
        }
        for r in 0..MR {
            let ap = a.add(r * STRIP_I8 + 4 * g);
            // The row's 4 bytes of group g (a1: of g + 1, or zeros) twice: one per column.
            let a0 = vreinterpret_s8_s32(vld1_dup_s32(ap as *const i32));
            let a1 = if two {
                vreinterpret_s8_s32(vld1_dup_s32(ap.add(4) as *const i32))
            } else {
                vdup_n_s8(0)
            };
            for v in 0..NV {
                let pl = vmlal_s8(vmull_s8(vget_low_s8(b0[v]), a0), vget_low_s8(b1[v]), a1);
                let ph = vmlal_s8(vmull_s8(vget_high_s8(b0[v]), a0), vget_high_s8(b1[v]), a1);
                lo[r][v] = vpadalq_s16(lo[r][v], pl);
                hi[r][v] = vpadalq_s16(hi[r][v], ph);
            }
        }
        bp = bp.add(16 * NV * if two { 2 } else { 1 });
        g += 2;
    }
    for v in 0..NV {
        let cols = nvalid.saturating_sub(4 * v);
        let swv = vld1q_f32(sw.add(4 * v));
        for r in 0..MR {
            let d = vpaddq_s32(lo[r][v], hi[r][v]);
            store_dequantized(d, sa[r], swv, c[r].add(4 * v), cols, accumulate);
        }
    }
}

impl I8Kernel for NeonI8 {
    const MR: usize = 4;
    const NR: usize = 8;
    const VW: usize = 4;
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
        _nonneg: bool,
    ) {
        macro_rules! go {
            ($nv:literal; $($m:literal)*) => {
                match mr {
                    $($m => wide_tile::<$m, $nv>(groups, a, b, c, nvalid, accumulate, sa, sw),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 8 {
            go!(2; 1 2 3 4)
        } else {
            go!(1; 1 2 3 4)
        }
    }
    unsafe fn absmax(x: *const f32, n: usize) -> f32 {
        super::int8::absmax(std::slice::from_raw_parts(x, n))
    }
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
        super::int8::quantize(
            std::slice::from_raw_parts(x, n),
            inv,
            0,
            std::slice::from_raw_parts_mut(dst, n),
        )
    }
}

/// `acc += A·Bᵀ` for `a` = rows `A[2][8]` and `b` = columns `B[2][8]` (i8, row-major bytes):
/// `acc = [a0·b0, a0·b1, a1·b0, a1·b1]`, one `smmla`.
#[inline(always)]
unsafe fn smmla(mut acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    std::arch::asm!(
        "smmla {acc:v}.4s, {a:v}.16b, {b:v}.16b",
        acc = inout(vreg) acc,
        a = in(vreg) a,
        b = in(vreg) b,
        options(pure, nomem, nostack, preserves_flags)
    );
    acc
}

/// `smmla` tile: rows in pairs, columns in pairs, 8 `k` (two packed groups) per step. The
/// panel's `[col][4]` groups `g`, `g + 1` are interleaved by 32-bit words (`zip1`/`zip2`) into
/// the `[2 cols][8 k]` operands, so the int8 packing is the same as for every other kernel.
#[inline]
#[target_feature(enable = "neon,i8mm")]
#[allow(clippy::too_many_arguments)]
unsafe fn mmla_tile<const MR: usize, const NV: usize, const RP: usize, const CP: usize>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    // acc[p][q]: rows 2p, 2p + 1 by columns 2q, 2q + 1.
    let mut acc = [[vdupq_n_s32(0); CP]; RP];
    let mut bp = b;
    // `groups` is even: KPAD is 8.
    for s in 0..groups / 2 {
        let mut bz = [vdupq_n_s8(0); CP];
        for v in 0..NV {
            let b0 = vreinterpretq_s32_s8(vld1q_s8(bp.add(16 * v)));
            let b1 = vreinterpretq_s32_s8(vld1q_s8(bp.add(16 * (NV + v))));
            bz[2 * v] = vreinterpretq_s8_s32(vzip1q_s32(b0, b1));
            bz[2 * v + 1] = vreinterpretq_s8_s32(vzip2q_s32(b0, b1));
        }
        for p in 0..RP {
            let r = 2 * p;
            let lo = vld1_s8(a.add(r * STRIP_I8 + 8 * s) as *const i8);
            // An odd last row pairs with zeros (strip rows past `mr` are not written).
            let hi = if r + 1 < MR {
                vld1_s8(a.add((r + 1) * STRIP_I8 + 8 * s) as *const i8)
            } else {
                vdup_n_s8(0)
            };
            let av = vcombine_s8(lo, hi);
            for q in 0..CP {
                acc[p][q] = smmla(acc[p][q], av, bz[q]);
            }
        }
        bp = bp.add(32 * NV);
    }
    for v in 0..NV {
        let cols = nvalid.saturating_sub(4 * v);
        let swv = vld1q_f32(sw.add(4 * v));
        for p in 0..RP {
            let (x, y) = (
                vreinterpretq_s64_s32(acc[p][2 * v]),
                vreinterpretq_s64_s32(acc[p][2 * v + 1]),
            );
            let r = 2 * p;
            let d0 = vreinterpretq_s32_s64(vzip1q_s64(x, y));
            store_dequantized(d0, sa[r], swv, c[r].add(4 * v), cols, accumulate);
            if r + 1 < MR {
                let d1 = vreinterpretq_s32_s64(vzip2q_s64(x, y));
                store_dequantized(d1, sa[r + 1], swv, c[r + 1].add(4 * v), cols, accumulate);
            }
        }
    }
}

impl I8Kernel for NeonMmlaI8 {
    const MR: usize = 8;
    const NR: usize = 8;
    const VW: usize = 4;
    const XOR: u8 = 0;
    const KPAD: usize = 8;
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
        _nonneg: bool,
    ) {
        macro_rules! go {
            ($nv:literal, $cp:literal; $($m:literal $rp:literal)*) => {
                match mr {
                    $($m => mmla_tile::<$m, $nv, $rp, $cp>(
                        groups, a, b, c, nvalid, accumulate, sa, sw,
                    ),)*
                    _ => unreachable!(),
                }
            };
        }
        if stride == 8 {
            go!(2, 4; 1 1 2 1 3 2 4 2 5 3 6 3 7 4 8 4)
        } else {
            go!(1, 2; 1 1 2 1 3 2 4 2 5 3 6 3 7 4 8 4)
        }
    }
    unsafe fn absmax(x: *const f32, n: usize) -> f32 {
        super::int8::absmax(std::slice::from_raw_parts(x, n))
    }
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8) {
        super::int8::quantize(
            std::slice::from_raw_parts(x, n),
            inv,
            0,
            std::slice::from_raw_parts_mut(dst, n),
        )
    }
}
