//! Portable GEMM: plain Rust loops that the compiler vectorises for the baseline target. It is the
//! reference every SIMD kernel is tested against and the path on CPUs without AVX2.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

/// `C[m×n] (+)= A[m×k] · B[k×n]`, all row-major with leading dimensions `lda`, `ldb`, `ldc`.
#[allow(clippy::too_many_arguments)]
pub fn gemm_f32(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    for i in 0..m {
        let crow = &mut c[i * ldc..i * ldc + n];
        if !accumulate {
            crow.iter_mut().for_each(|v| *v = 0.0);
        }
        let arow = &a[i * lda..i * lda + k];
        for (p, &av) in arow.iter().enumerate() {
            if av == 0.0 {
                continue;
            }
            let brow = &b[p * ldb..p * ldb + n];
            for (cv, &bv) in crow.iter_mut().zip(brow) {
                *cv += av * bv;
            }
        }
    }
}

use super::driver::{F32Kernel, I8Kernel, MAX_MR, STRIP_I8};

/// Lanes of the narrowest common SIMD register (SSE2 on x86-64, NEON on aarch64): the tiles
/// below are written as operations on `[T; LANES]` rows, which LLVM's SLP vectoriser maps one to
/// one onto vector registers on either target.
const LANES: usize = 4;

/// `acc[i] += a · b[i]` over one vector of lanes (separate multiply and add: a fused
/// `mul_add` would be a libm call on x86-64 without FMA).
#[inline(always)]
fn madd4(acc: &mut [f32; LANES], a: f32, b: &[f32; LANES]) {
    for i in 0..LANES {
        acc[i] += a * b[i];
    }
}

/// Portable f32 micro-kernel: a 6×8 register tile (12 accumulator vectors of 4 lanes, plus two
/// for the weight row and one broadcast: 15 of SSE2's 16 registers, half of NEON's 32).
pub(crate) struct PortableF32;

const F32_NV: usize = PortableF32::NR / LANES;

// Not inlined into the `mr` dispatch: merged, the tiles spill.
#[inline(never)]
unsafe fn f32_tile<const MR: usize>(
    kc: usize,
    a: &[*const f32; MAX_MR],
    b: *const f32,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
) {
    const NR: usize = PortableF32::NR;
    let mut s = [[[0f32; LANES]; F32_NV]; MR];
    let mut ar = [std::ptr::null::<f32>(); MR];
    ar.copy_from_slice(&a[..MR]);
    for p in 0..kc {
        // SAFETY: the panel holds `kc` rows of `NR` floats.
        let bp = &*(b.add(p * NR) as *const [[f32; LANES]; F32_NV]);
        for r in 0..MR {
            let av = *ar[r].add(p);
            for v in 0..F32_NV {
                madd4(&mut s[r][v], av, &bp[v]);
            }
        }
    }
    for r in 0..MR {
        // Copy the row out first: indexing `s` by a dynamic column would force the whole tile
        // out of registers.
        let t: [f32; NR] = std::mem::transmute::<[[f32; LANES]; F32_NV], [f32; NR]>(s[r]);
        if nvalid == NR {
            let cr = &mut *(c[r] as *mut [f32; NR]);
            for j in 0..NR {
                cr[j] = if accumulate { cr[j] + t[j] } else { t[j] };
            }
        } else {
            let cr = std::slice::from_raw_parts_mut(c[r], nvalid);
            for (j, v) in cr.iter_mut().enumerate() {
                *v = if accumulate { *v + t[j] } else { t[j] };
            }
        }
    }
}

impl F32Kernel for PortableF32 {
    const MR: usize = 6;
    const NR: usize = 8;
    const VW: usize = 8;
    unsafe fn tile(
        mr: usize,
        kc: usize,
        a: &[*const f32; MAX_MR],
        b: *const f32,
        _stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
    ) {
        match mr {
            6 => f32_tile::<6>(kc, a, b, c, nvalid, accumulate),
            5 => f32_tile::<5>(kc, a, b, c, nvalid, accumulate),
            4 => f32_tile::<4>(kc, a, b, c, nvalid, accumulate),
            3 => f32_tile::<3>(kc, a, b, c, nvalid, accumulate),
            2 => f32_tile::<2>(kc, a, b, c, nvalid, accumulate),
            _ => f32_tile::<1>(kc, a, b, c, nvalid, accumulate),
        }
    }
}

/// Portable int8 micro-kernel: a 4×8 tile of i32 dots, in i16 arithmetic that every SIMD
/// baseline has (SSE2 `pmullw`, NEON `mul`). Per group of 4 `k`, the panel's `[col][4]` bytes
/// and the row's 4 bytes (repeated) are widened to i16 and multiplied lane by lane; each 32-bit
/// lane then holds the two products of one `k` pair of one column, summed into i32 by
/// sign-extending either half (the same sum on either byte order). The accumulators keep two
/// partial sums per column, added at the end; two groups' products are added in i16 before that
/// widening. Exact (activations in [−127, 127], weights in [−128, 127]: a product and the sum of
/// two fit i16, at most 32,512), and the dots are integers, so every path gives the same bits.
/// 4 rows measured best on SSE2 (edge int8 frame: 2 rows 522 ms, 3 rows 448, 4 rows 399, 6 rows
/// 392 CPU ms).
pub(crate) struct PortableI8;

/// Columns per accumulator vector (two partial sums each).
const I8_COLS_PER_VEC: usize = LANES / 2;
const I8_NV: usize = PortableI8::NR / I8_COLS_PER_VEC;

#[inline(never)]
#[allow(clippy::too_many_arguments)]
unsafe fn i8_tile<const MR: usize>(
    groups: usize,
    a: *const u8,
    b: *const i8,
    c: &[*mut f32; MAX_MR],
    nvalid: usize,
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    const NR: usize = PortableI8::NR;
    // s[r][v][l]: row r, column 2v + l/2, partial l%2 (k pair 0-1 or 2-3 of each group).
    let mut s = [[[0i32; LANES]; I8_NV]; MR];
    // Two groups per step: their products are summed in i16 (exact: at most 2·127·128 =
    // 32,512) before the widening, which halves the widening work; an odd last group pairs
    // with zeros.
    let mut g = 0;
    while g < groups {
        // Keeps the loop vectoriser off this loop: it would vectorise across groups, gathering
        // each byte of 4 groups with scalar inserts (measured slower); the work within a group
        // is what maps onto vector registers.
        std::hint::black_box(g);
        let two = g + 1 < groups;
        let mut bw = [[[0i16; 2 * LANES]; I8_NV]; 2];
        for h in 0..2 {
            if h == 1 && !two {
                break;
            }
            // SAFETY: the panel holds `groups` groups of `NR·4` bytes.
            let bg = &*(b.add((g + h) * NR * 4) as *const [[i8; 2 * LANES]; I8_NV]);
            for v in 0..I8_NV {
                for e in 0..2 * LANES {
                    bw[h][v][e] = bg[v][e] as i16;
                }
            }
        }
        for r in 0..MR {
            let mut aw = [[0i16; 2 * LANES]; 2];
            for h in 0..2 {
                if h == 1 && !two {
                    break;
                }
                let ar = &*(a.add(r * STRIP_I8 + (g + h) * 4) as *const [i8; 4]);
                for e in 0..2 * LANES {
                    aw[h][e] = ar[e % 4] as i16;
                }
            }
            for v in 0..I8_NV {
                let mut pr = [0i16; 2 * LANES];
                for e in 0..2 * LANES {
                    pr[e] = aw[0][e]
                        .wrapping_mul(bw[0][v][e])
                        .wrapping_add(aw[1][e].wrapping_mul(bw[1][v][e]));
                }
                let q = std::mem::transmute::<[i16; 2 * LANES], [i32; LANES]>(pr);
                for l in 0..LANES {
                    s[r][v][l] = s[r][v][l]
                        .wrapping_add(q[l].wrapping_shl(16) >> 16)
                        .wrapping_add(q[l] >> 16);
                }
            }
        }
        g += 2;
    }
    for r in 0..MR {
        let mut t = [0i32; NR];
        for v in 0..I8_NV {
            for h in 0..I8_COLS_PER_VEC {
                t[v * I8_COLS_PER_VEC + h] = s[r][v][2 * h].wrapping_add(s[r][v][2 * h + 1]);
            }
        }
        if nvalid == NR {
            let cr = &mut *(c[r] as *mut [f32; NR]);
            let swr = &*(sw as *const [f32; NR]);
            for j in 0..NR {
                let v = t[j] as f32 * (sa[r] * swr[j]);
                cr[j] = if accumulate { cr[j] + v } else { v };
            }
        } else {
            let cr = std::slice::from_raw_parts_mut(c[r], nvalid);
            for (j, y) in cr.iter_mut().enumerate() {
                let v = t[j] as f32 * (sa[r] * *sw.add(j));
                *y = if accumulate { *y + v } else { v };
            }
        }
    }
}

impl I8Kernel for PortableI8 {
    const MR: usize = 4;
    const NR: usize = 8;
    const VW: usize = 8;
    const XOR: u8 = 0;
    unsafe fn tile(
        mr: usize,
        groups: usize,
        a: *const u8,
        b: *const i8,
        _stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
        sa: &[f32; MAX_MR],
        sw: *const f32,
        _corr: *const i32,
        _nonneg: bool,
    ) {
        match mr {
            4 => i8_tile::<4>(groups, a, b, c, nvalid, accumulate, sa, sw),
            3 => i8_tile::<3>(groups, a, b, c, nvalid, accumulate, sa, sw),
            2 => i8_tile::<2>(groups, a, b, c, nvalid, accumulate, sa, sw),
            _ => i8_tile::<1>(groups, a, b, c, nvalid, accumulate, sa, sw),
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
