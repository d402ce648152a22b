//! econgrasp runtime: CPU inference for EconomicGrasp (ECCV 2024) 6-DoF grasp detection.
//!
//! Everything inference needs lives here and the exporter imports it: the model file format,
//! the geometry (voxels, kernel maps, views, cylinder grouping, gripper), the grasp record,
//! the kernels and the preallocated [`engine::Engine`].

/// `fn $name(args) -> ret` running `$body` (an `#[inline(always)]` function of the same
/// arguments) compiled for AVX-512F or AVX2 when the CPU has them, else for the baseline
/// target: one source, vectorised for the widest vectors present, chosen at run time. The body
/// must give the same bits on every path (no FMA contraction happens in Rust).
///
/// The second form names one body per path (`= avx512 A, avx2 B, portable C;`), for bodies
/// generic over a vector type (e.g. `attend_body::<x86::Zmm>`); these may be `unsafe fn`s
/// whose only requirement beyond their arguments is the path's CPU feature.
macro_rules! widest_vectors {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? = $body:path;) => {
        widest_vectors! {
            $(#[$m])* $vis fn $name($($a: $t),*) $(-> $r)? = avx512 $body, avx2 $body, portable $body;
        }
    };
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)?
        = avx512 $b512:path, avx2 $b2:path, portable $b0:path;) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($a: $t),*) $(-> $r)? {
                    $b512($($a),*)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($a: $t),*) $(-> $r)? {
                    $b2($($a),*)
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the feature.
                    return unsafe { avx512($($a),*) };
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has the feature.
                    return unsafe { avx2($($a),*) };
                }
            }
            #[allow(clippy::missing_safety_doc)]
            unsafe fn portable($($a: $t),*) $(-> $r)? {
                $b0($($a),*)
            }
            // SAFETY: the portable body needs no CPU feature.
            unsafe { portable($($a),*) }
        }
    };
}

pub mod attention;
pub mod backbone;
pub mod bench;
pub mod collision;
pub mod cpu_time;
pub mod cylinder;
pub mod decode;
pub mod engine;
pub mod fps;
#[doc(hidden)]
pub mod fuzz;
#[doc(hidden)]
pub mod golden;
pub mod grasp;
pub mod gripper;
pub mod heads;
pub mod input;
pub mod ipc;
pub mod kernel_map;
pub mod kernels;
pub mod memory_lock;
pub mod model_format;
pub mod nms;
pub mod nn;
pub mod output;
pub mod rng;
pub mod sparse_conv;
pub mod views;
pub mod voxel;
