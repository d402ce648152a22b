//! The vector level of the kernel families outside the GEMM (voxels, kernel maps, FPS, the
//! crop, attention, LayerNorm, …): chosen once, from the same [`default_path`] as the GEMM
//! (so `ECONGRASP_KERNEL` sets both), and read on every call as a plain enum (no allocation,
//! no feature test per call).
//!
//! A family is a module of `kernels/` with one body per level it has; its public functions
//! take [`Simd::active`] and its `*_on` twins an explicit level (tests compare every level the
//! CPU has with the portable one bit for bit). A new instruction set is a new [`Simd`] variant
//! here and a body in each family that gains from it; callers outside `kernels/` never change.

use super::{cpu, default_path, Path};

/// A vector level of the non-GEMM kernel families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Simd {
    /// Plain Rust for the build target (any CPU, ARM included).
    Portable,
    /// AVX2 (and FMA, which no family uses for arithmetic: results stay bit-identical).
    Avx2,
    /// AVX-512F (AVX-512BW where a family says so, when the CPU has it).
    Avx512,
}

impl Simd {
    /// All levels, slowest first.
    pub const ALL: [Simd; 3] = [Simd::Portable, Simd::Avx2, Simd::Avx512];

    /// The level of a GEMM path: the same instruction set, so one setting picks both.
    pub fn of(path: Path) -> Simd {
        match path {
            // aarch64's baseline is NEON, so the portable bodies are NEON code already.
            Path::Portable | Path::Neon => Simd::Portable,
            Path::Avx2 | Path::AvxVnni => Simd::Avx2,
            Path::Avx512 | Path::Amx => Simd::Avx512,
        }
    }

    /// The level every family runs at: that of [`default_path`] (decided once per process).
    #[inline]
    pub fn active() -> Simd {
        Simd::of(default_path())
    }

    /// Whether this CPU runs the level.
    pub fn supported(self) -> bool {
        match self {
            Simd::Portable => true,
            Simd::Avx2 => Path::Avx2.supported(),
            Simd::Avx512 => Path::Avx512.supported(),
        }
    }

    /// The levels this CPU runs, slowest first.
    pub fn available() -> impl Iterator<Item = Simd> {
        Simd::ALL.into_iter().filter(|s| s.supported())
    }

    /// `"portable"`, `"avx2"` or `"avx512"`.
    pub fn name(self) -> &'static str {
        match self {
            Simd::Portable => "portable",
            Simd::Avx2 => "avx2",
            Simd::Avx512 => "avx512",
        }
    }

    /// Panics unless the CPU runs the level (the `*_on` functions' check).
    #[inline]
    #[track_caller]
    pub(crate) fn check(self) {
        assert!(
            self.supported(),
            "vector level {} is not supported by this CPU",
            self.name()
        );
    }
}

/// Whether the CPU has AVX-512BW (besides [`Simd::Avx512`]): the depth crop's 16-bit tests.
pub(crate) fn has_avx512bw() -> bool {
    cpu().avx512bw
}

/// `fn $name(args) -> ret` and `fn $on(simd, args) -> ret` running `$body` (an
/// `#[inline(always)]` function of the same arguments) compiled for AVX-512F, AVX2 or the
/// baseline target by the [`Simd`] level: one source, vectorised by the compiler for each
/// level. `$name` runs at [`Simd::active`]; `$on` at the level given (panics if the CPU lacks
/// it). The body must give the same bits on every level (no FMA contraction happens in Rust).
///
/// The second form names one body per level (`= avx512 A, avx2 B, portable C;`), for bodies
/// generic over a vector type (e.g. `attend_body::<x86::Zmm>`); these may be `unsafe fn`s
/// whose only requirement beyond their arguments is the level's CPU feature.
macro_rules! widest_vectors {
    ($(#[$m:meta])* $vis:vis fn $name:ident / $on:ident ($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)?
        = $body:path;) => {
        widest_vectors! {
            $(#[$m])* $vis fn $name / $on($($a: $t),*) $(-> $r)?
                = avx512 $body, avx2 $body, portable $body;
        }
    };
    ($(#[$m:meta])* $vis:vis fn $name:ident / $on:ident ($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)?
        = avx512 $b512:path, avx2 $b2:path, portable $b0:path;) => {
        $(#[$m])*
        #[inline]
        #[allow(dead_code)]
        $vis fn $name($($a: $t),*) $(-> $r)? {
            $on($crate::kernels::Simd::active(), $($a),*)
        }

        #[doc = concat!("[`", stringify!($name), "`] at an explicit level; panics if the CPU lacks it.")]
        #[allow(dead_code)]
        $vis fn $on(simd: $crate::kernels::Simd, $($a: $t),*) $(-> $r)? {
            simd.check();
            match simd {
                #[cfg(target_arch = "x86_64")]
                $crate::kernels::Simd::Avx512 => {
                    #[target_feature(enable = "avx512f")]
                    unsafe fn avx512($($a: $t),*) $(-> $r)? {
                        $b512($($a),*)
                    }
                    // SAFETY: checked above: the CPU has the feature.
                    unsafe { avx512($($a),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::kernels::Simd::Avx2 => {
                    #[target_feature(enable = "avx2")]
                    unsafe fn avx2($($a: $t),*) $(-> $r)? {
                        $b2($($a),*)
                    }
                    // SAFETY: checked above: the CPU has the feature.
                    unsafe { avx2($($a),*) }
                }
                _ => {
                    #[allow(clippy::missing_safety_doc, unused_unsafe)]
                    unsafe fn portable($($a: $t),*) $(-> $r)? {
                        $b0($($a),*)
                    }
                    // SAFETY: the portable body needs no CPU feature.
                    unsafe { portable($($a),*) }
                }
            }
        }
    };
}
