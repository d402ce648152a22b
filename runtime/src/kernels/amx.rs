//! AMX int8 micro-kernel (Sapphire Rapids and later): `tdpbssd` multiplies a 16×64 tile of
//! signed activations by a 64×16 tile of signed weights into a 16×16 i32 tile, 16,384 MACs per
//! instruction. A call covers up to 32 rows × 32 columns with four accumulator tiles.
//!
//! The operands are the ones the VNNI kernel reads: the strip of quantised rows (`STRIP_I8`
//! bytes apart) and the packed panels `[group][NR][4]`, whose 16 rows of one group-block are a B tile
//! with a stride of `NR·4` bytes. The activations stay signed (`XOR = 0`, no zero-point
//! correction), the integer dot is exact either way, and the float epilogue is the VNNI one,
//! so this path gives the same bits as every other int8 path.
//!
//! The instructions are written with `asm!` (the AMX intrinsics are not stable Rust). Tile
//! registers are invisible to the compiler and nothing else in the process uses them; each
//! thread loads the tile configuration once, before its first GEMM ([`I8Kernel::begin`]). Linux hands AMX state to a
//! process only after `arch_prctl(ARCH_REQ_XCOMP_PERM)`, which [`available`] requests.

// Register tiles are indexed on purpose: fixed-count loops the compiler fully unrolls.
#![allow(clippy::needless_range_loop)]

use super::avx512::{mask16, store_dequantized};
use super::driver::{I8Kernel, MAX_MR, STRIP_I8};
use std::arch::asm;
use std::arch::x86_64::*;
use std::sync::OnceLock;

pub(crate) struct AmxI8;

/// Whether this CPU has AMX-TILE and AMX-INT8 and the kernel lets this process use them.
pub(crate) fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if __cpuid(0).eax < 7 {
            return false;
        }
        let leaf7 = __cpuid_count(7, 0);
        let (tile, int8) = (leaf7.edx >> 24 & 1 == 1, leaf7.edx >> 25 & 1 == 1);
        tile && int8 && request_tile_permission()
    })
}

#[cfg(target_os = "linux")]
fn request_tile_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    extern "C" {
        fn syscall(n: i64, ...) -> i64;
    }
    // SAFETY: a plain system call with integer arguments; it only changes this process's
    // permitted XSAVE features (process-wide, for every thread).
    unsafe { syscall(SYS_ARCH_PRCTL, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(not(target_os = "linux"))]
fn request_tile_permission() -> bool {
    false
}

/// `ldtilecfg` operand: palette 1, tiles 0..8 all 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    _reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
    _tail: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    _reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    _tail: [0; 16],
};

/// One 16×16 i32 accumulator tile as stored by `tilestored`.
#[repr(C, align(64))]
struct CTile([[i32; 16]; 16]);

/// The int8 epilogue ([`store_dequantized`]) on a stored tile: `c[r][j] (+)= (d as f32) ·
/// (sa[r] · sw[j])` for rows `r0..r0 + rows` of the call and the 16 columns at `col` (first
/// `cols` valid).
#[inline]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn epilogue(
    t: &CTile,
    r0: usize,
    rows: usize,
    col: usize,
    cols: usize,
    c: &[*mut f32; MAX_MR],
    accumulate: bool,
    sa: &[f32; MAX_MR],
    sw: *const f32,
) {
    let m = mask16(cols);
    let swv = _mm512_loadu_ps(sw.add(col));
    for r in 0..rows {
        let d = _mm512_load_si512(t.0[r].as_ptr() as *const _);
        store_dequantized(d, sa[r0 + r], swv, c[r0 + r].add(col), m, accumulate);
    }
}

impl I8Kernel for AmxI8 {
    const MR: usize = 32;
    const NR: usize = 32;
    const VW: usize = 16;
    const XOR: u8 = 0;
    /// A tile's `K` extent: 64 bytes (16 groups of 4).
    const KPAD: usize = 64;

    unsafe fn begin() {
        // `ldtilecfg` costs a few hundred cycles and the configuration is per-thread state
        // that nothing else changes: load it once per thread.
        thread_local!(static CONFIGURED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) });
        CONFIGURED.with(|c| {
            if !c.get() {
                asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
                c.set(true);
            }
        });
    }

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
        debug_assert!(groups.is_multiple_of(16) && mr <= 32);
        let two_rows = mr > 16;
        let two_cols = stride == 32;
        let bstride = stride * 4;
        let astride = STRIP_I8;
        // tmm0..3: C (rows 0–15 × cols 0–15, rows 0–15 × 16–31, rows 16–31 × 0–15, 16–31 × 16–31);
        // tmm4, tmm5: A rows 0–15, 16–31; tmm6, tmm7: B cols 0–15, 16–31.
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
        let a1 = a.add(16 * astride);
        for s in 0..groups / 16 {
            let ak = a.add(64 * s);
            let bk = b.add(16 * bstride * s);
            asm!(
                "tileloadd tmm4, [{a} + {sa}*1]",
                "tileloadd tmm6, [{b} + {sb}*1]",
                "tdpbssd tmm0, tmm4, tmm6",
                a = in(reg) ak,
                sa = in(reg) astride,
                b = in(reg) bk,
                sb = in(reg) bstride,
                options(nostack, readonly)
            );
            if two_cols {
                asm!(
                    "tileloadd tmm7, [{b} + {sb}*1]",
                    "tdpbssd tmm1, tmm4, tmm7",
                    b = in(reg) bk.add(64),
                    sb = in(reg) bstride,
                    options(nostack, readonly)
                );
            }
            if two_rows {
                asm!(
                    "tileloadd tmm5, [{a} + {sa}*1]",
                    "tdpbssd tmm2, tmm5, tmm6",
                    a = in(reg) a1.add(64 * s),
                    sa = in(reg) astride,
                    options(nostack, readonly)
                );
                if two_cols {
                    asm!("tdpbssd tmm3, tmm5, tmm7", options(nostack, nomem));
                }
            }
        }
        let mut t = std::mem::MaybeUninit::<CTile>::uninit();
        let tp = t.as_mut_ptr() as *mut u8;
        let rows0 = mr.min(16);
        let cols0 = nvalid.min(16);
        macro_rules! store {
            ($tmm:literal) => {
                asm!(
                    concat!("tilestored [{p} + {s}*1], ", $tmm),
                    p = in(reg) tp,
                    s = in(reg) 64usize,
                    options(nostack)
                )
            };
        }
        store!("tmm0");
        epilogue(
            t.assume_init_ref(),
            0,
            rows0,
            0,
            cols0,
            c,
            accumulate,
            sa,
            sw,
        );
        if two_cols {
            store!("tmm1");
            epilogue(
                t.assume_init_ref(),
                0,
                rows0,
                16,
                nvalid - 16,
                c,
                accumulate,
                sa,
                sw,
            );
        }
        if two_rows {
            store!("tmm2");
            epilogue(
                t.assume_init_ref(),
                16,
                mr - 16,
                0,
                cols0,
                c,
                accumulate,
                sa,
                sw,
            );
            if two_cols {
                store!("tmm3");
                epilogue(
                    t.assume_init_ref(),
                    16,
                    mr - 16,
                    16,
                    nvalid - 16,
                    c,
                    accumulate,
                    sa,
                    sw,
                );
            }
        }
    }

    super::avx512::avx512_row_passes!();
}
