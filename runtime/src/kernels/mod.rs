//! Every SIMD body of the runtime, behind one start-up dispatch: the matrix kernels (GEMM) and
//! the vector families of the geometry and the heads. Model and geometry code outside this
//! folder calls plain functions from here and never tests a CPU feature itself, so a new
//! instruction set touches only `kernels/`.
//!
//! **Matrix kernels.** Weights are packed once at load time into a [`PackedMatrix`]; every
//! layer of the backbone and the heads multiplies through it, so the kernel choice (portable,
//! AVX2+FMA, AVX-VNNI, AVX-512/VNNI, AMX; NEON with `smmla` or `sdot` on aarch64) is made in
//! one place.
//!
//! Convention everywhere: activations are row-major `[rows, cin]`, weights `[cin, cout]`
//! (MinkowskiEngine's kernel layout), outputs `[rows, cout]`: `y = x · W`.
//!
//! - The instruction set is detected once ([`default_path`], overridable with
//!   `ECONGRASP_KERNEL=portable|neon|avx2|avx-vnni|avx512|amx`); a matrix is packed for one [`Path`] and always runs
//!   on it, so tests and benches can build the same weights for several paths side by side.
//! - f32 matrices run the f32 micro-kernels; matrices built with [`PackedMatrix::from_i8`] run
//!   the int8 kernels (per-row activation quantisation, see [`int8`]), never a dequantised copy.
//! - Sparse convolution: [`PackedMatrix::gather_matmul_scatter_add`] reads the input rows
//!   through the gather index while packing and adds into the output rows through the scatter
//!   index, so it needs no scratch memory and copies nothing beyond a plain GEMM.
//! - Large products are split by rows over a persistent [`pool::ThreadPool`] ([`set_threads`]);
//!   every row is computed the same way whatever the split, so results are bit-identical to one
//!   thread. Nothing here allocates per call.
//!
//! **Vector families.** The other SIMD bodies run at the [`Simd`] level of the same
//! [`default_path`] (`ECONGRASP_KERNEL=portable` runs every family portably; `avx2` and
//! `avx-vnni` at AVX2; `avx512` and `amx` at AVX-512; `neon` portably, the baseline of aarch64
//! already being NEON), read per call as a cached enum. One
//! module per family, each with its AVX-512, AVX2 and portable bodies where they exist (a
//! family without a body for a level runs its portable one there; [`kernel_paths`] says which
//! body each family runs); every body gives the portable one's bits (`family_tests`):
//!
//! | module | family | bodies |
//! |---|---|---|
//! | [`rows`] | `bias_relu`: bias and ReLU after a convolution | one source on every level |
//! | [`rows`] | `residual`, `concat`: a BasicBlock's join, the column copy of a concatenation | AVX-512, portable |
//! | [`norm`] | `layer_norm` | one source on every level |
//! | [`attention`] | `attention`: scores, softmax, context of the heads' attention | zmm, 2×ymm, array |
//! | [`grouping`] | `grouping`: layer 0 of the grouping MLP | one source on every level |
//! | [`voxel`] | `voxel`: voxel coordinates and their box | AVX-512, portable |
//! | [`kernel_map`] | `kernel_map`: the grid search of the kernel maps | AVX-512, portable |
//! | [`fps`] | `fps`: furthest point sampling's update and pick | AVX-512, AVX2, portable |
//! | [`cylinder`] | `cylinder`: the cylinder query | AVX-512, portable |
//! | [`project`] | `project`: depth back-projection | AVX-512, portable |
//! | [`crop`] | `crop`: the workspace crop of a cloud or depth frame | AVX-512 (BW), portable |
//! | [`probe`] | `probe`: the bench's host probe | one source on every level |
//!
//! "One source on every level" is `widest_vectors!` (`simd.rs`): plain Rust compiled once per level
//! with `target_feature`. A NEON body is a new [`Simd`] variant in `simd.rs` and a body in the
//! family's module.

#[macro_use]
mod simd;
#[cfg(target_arch = "x86_64")]
mod amx;
pub mod attention;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod crop;
pub mod cylinder;
mod driver;
pub mod fps;
pub mod grouping;
pub mod int8;
pub mod kernel_map;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod norm;
mod pack;
pub mod pool;
pub mod portable;
pub mod probe;
pub mod project;
pub mod rows;
pub mod voxel;

pub use simd::Simd;

use driver::{F32Kernel, I8Kernel, Operands, QuantRows};
use pack::{AlignedBuf, PackedI8};
use pool::ThreadPool;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock, TryLockError};

/// Weight storage of one `[cin, cout]` matrix.
#[derive(Debug, Clone)]
pub enum Weights {
    F32(Vec<f32>),
    /// Per-output-channel symmetric int8: `w[i][o] = q[i][o] * scale[o]`.
    I8 {
        q: Vec<i8>,
        scale: Vec<f32>,
    },
}

/// An instruction-set family for the micro-kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Path {
    /// Plain Rust, vectorised by the compiler for the build target (any CPU, ARM included).
    Portable,
    /// aarch64 NEON: `fmla` (f32) and `sdot` (int8, FEAT_DotProd; widening `smull`/`sadalp`
    /// on cores without it).
    Neon,
    /// AVX2 + FMA (f32) and AVX2 `pmaddubsw` (int8).
    Avx2,
    /// AVX2 + FMA (f32) and AVX-VNNI `vpdpbusd` on ymm (int8): AVX2 CPUs from Alder Lake on.
    AvxVnni,
    /// AVX-512F (f32) and AVX-512 VNNI `vpdpbusd` (int8; AVX2 int8 where VNNI is missing).
    Avx512,
    /// AVX-512F (f32) and AMX `tdpbssd` tiles (int8), on CPUs whose OS grants AMX state.
    Amx,
}

impl Path {
    /// All paths, slowest first (a path the CPU lacks falls back to the best one before it,
    /// so NEON, which no x86 CPU has, comes right after the portable one).
    pub const ALL: [Path; 6] = [
        Path::Portable,
        Path::Neon,
        Path::Avx2,
        Path::AvxVnni,
        Path::Avx512,
        Path::Amx,
    ];

    /// Whether this CPU can run the path's f32 kernels.
    pub fn supported(self) -> bool {
        match self {
            Path::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => cpu().avx2_fma,
            #[cfg(target_arch = "x86_64")]
            Path::AvxVnni => cpu().avx2_fma && cpu().avxvnni,
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => cpu().avx512f && cpu().avx2_fma,
            #[cfg(target_arch = "x86_64")]
            Path::Amx => Path::Avx512.supported() && cpu().avx512vnni && amx::available(),
            Path::Neon => cpu().neon,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Short name as accepted by `ECONGRASP_KERNEL`.
    pub fn name(self) -> &'static str {
        match self {
            Path::Portable => "portable",
            Path::Neon => "neon",
            Path::Avx2 => "avx2",
            Path::AvxVnni => "avx-vnni",
            Path::Avx512 => "avx512",
            Path::Amx => "amx",
        }
    }

    /// Parses `portable`, `neon`, `avx2`, `avx-vnni`, `avx512` or `amx` (case-insensitive).
    pub fn parse(s: &str) -> Option<Path> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" | "scalar" | "generic" => Some(Path::Portable),
            "neon" | "neon-dotprod" | "aarch64" | "arm64" => Some(Path::Neon),
            "avx2" | "avx2-fma" => Some(Path::Avx2),
            "avx-vnni" | "avxvnni" | "avx2-vnni" => Some(Path::AvxVnni),
            "avx512" | "avx-512" | "avx512-vnni" | "avx512f" => Some(Path::Avx512),
            "amx" | "avx512-amx" | "amx-int8" => Some(Path::Amx),
            _ => None,
        }
    }

    /// The kernel that runs int8 matrices on this path (and this CPU).
    fn int8_kernel(self) -> Int8Kernel {
        match self {
            Path::Portable => Int8Kernel::Portable,
            Path::Neon if cpu().i8mm => Int8Kernel::NeonMmla,
            Path::Neon if cpu().dotprod => Int8Kernel::NeonDot,
            Path::Neon => Int8Kernel::NeonWide,
            Path::Avx2 => Int8Kernel::Avx2,
            Path::AvxVnni => Int8Kernel::AvxVnni,
            Path::Avx512 if cpu().avx512vnni => Int8Kernel::Avx512Vnni,
            Path::Avx512 if cpu().avxvnni => Int8Kernel::AvxVnni,
            Path::Avx512 => Int8Kernel::Avx2,
            Path::Amx => Int8Kernel::Amx,
        }
    }

    /// Descriptive name of the f32 and int8 kernels of this path on this CPU:
    /// `"avx512-amx"`, `"avx512-vnni"`, `"avx512"` (int8 on AVX2 or AVX-VNNI), `"avx2-vnni"`,
    /// `"avx2-fma"`, `"neon-i8mm"`, `"neon-dotprod"`, `"neon"` (int8 by widening multiplies) or
    /// `"portable"`.
    pub fn describe(self) -> &'static str {
        match (self, self.int8_kernel()) {
            (Path::Neon, Int8Kernel::NeonMmla) => "neon-i8mm",
            (Path::Neon, Int8Kernel::NeonDot) => "neon-dotprod",
            (Path::Neon, _) => "neon",
            (Path::Amx, _) => "avx512-amx",
            (Path::Avx512, Int8Kernel::Avx512Vnni) => "avx512-vnni",
            (Path::Avx512, _) => "avx512",
            (Path::Avx2, _) => "avx2-fma",
            (Path::AvxVnni, _) => "avx2-vnni",
            (Path::Portable, _) => "portable",
        }
    }

    /// The best path this CPU supports.
    pub fn best() -> Path {
        *Path::ALL
            .iter()
            .rev()
            .find(|p| p.supported())
            .unwrap_or(&Path::Portable)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Int8Kernel {
    Portable,
    /// NEON `smmla` (FEAT_I8MM).
    NeonMmla,
    /// NEON `sdot` (FEAT_DotProd).
    NeonDot,
    /// NEON widening multiplies (`smull`/`smlal`, `sadalp`): any aarch64 core.
    NeonWide,
    Avx2,
    AvxVnni,
    Avx512Vnni,
    Amx,
}

#[derive(Debug, Clone, Copy, Default)]
struct CpuFeatures {
    avx2_fma: bool,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    avx512f: bool,
    avx512vnni: bool,
    avx512bw: bool,
    avxvnni: bool,
    /// aarch64: Advanced SIMD (every aarch64 Linux CPU), FEAT_DotProd, FEAT_I8MM.
    neon: bool,
    dotprod: bool,
    i8mm: bool,
}

fn cpu() -> CpuFeatures {
    static CPU: OnceLock<CpuFeatures> = OnceLock::new();
    *CPU.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            CpuFeatures {
                avx2_fma: is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
                avx512f: is_x86_feature_detected!("avx512f"),
                avx512vnni: is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512vl")
                    && is_x86_feature_detected!("avx512vnni"),
                avx512bw: is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw"),
                avxvnni: is_x86_feature_detected!("avxvnni"),
                ..CpuFeatures::default()
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            use std::arch::is_aarch64_feature_detected as has;
            CpuFeatures {
                neon: has!("neon"),
                dotprod: has!("neon") && has!("dotprod"),
                i8mm: has!("neon") && has!("i8mm"),
                ..CpuFeatures::default()
            }
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            CpuFeatures::default()
        }
    })
}

/// The path new matrices are packed for: the best this CPU supports, or `ECONGRASP_KERNEL`
/// (`portable`, `neon`, `avx2`, `avx-vnni`, `avx512`, `amx`) when set; a request the CPU cannot run falls back to the best
/// supported path below it, with a warning on stderr. Decided once per process.
pub fn default_path() -> Path {
    static PATH: OnceLock<Path> = OnceLock::new();
    *PATH.get_or_init(|| {
        let best = Path::best();
        let Ok(req) = std::env::var("ECONGRASP_KERNEL") else {
            return best;
        };
        match Path::parse(&req) {
            None => {
                eprintln!(
                    "ECONGRASP_KERNEL={req:?} is not portable|neon|avx2|avx-vnni|avx512|amx; using {}",
                    best.name()
                );
                best
            }
            Some(p) if p.supported() => p,
            Some(p) => {
                let fb = *Path::ALL[..Path::ALL.iter().position(|&q| q == p).unwrap_or(0)]
                    .iter()
                    .rev()
                    .find(|q| q.supported())
                    .unwrap_or(&Path::Portable);
                eprintln!(
                    "ECONGRASP_KERNEL={}: this CPU lacks it; using {}",
                    p.name(),
                    fb.name()
                );
                fb
            }
        }
    })
}

/// Calls `f(r0, r1)` on ranges covering rows `0..rows` (`width` values each), over the kernels'
/// pool when there are enough values to pay for a dispatch; `f` must compute each row alone.
pub(crate) fn for_row_ranges(rows: usize, width: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let tasks = (threads() * 2).min(rows / 16);
    if tasks < 2 || rows * width < PAR_MIN_VALUES {
        return f(0, rows);
    }
    with_global_pool(|pool| match pool {
        Some(pool) => pool.run(tasks, &|t| f(t * rows / tasks, (t + 1) * rows / tasks)),
        None => f(0, rows),
    })
}

/// Values from which [`for_row_ranges`] splits over the pool (a pass over fewer costs less than
/// waking a busy second core).
pub(crate) const PAR_MIN_VALUES: usize = 1 << 18;

/// Name of the kernels new matrices use, e.g. `"avx512-amx"`, `"avx512-vnni"`, `"avx2-fma"`,
/// `"portable"`.
pub fn active_path() -> &'static str {
    default_path().describe()
}

/// Families of [`kernel_paths`], in its order.
pub const KERNEL_FAMILIES: [&str; 15] = [
    "gemm_f32",
    "gemm_int8",
    "bias_relu",
    "residual",
    "concat",
    "layer_norm",
    "attention",
    "grouping",
    "voxel",
    "kernel_map",
    "fps",
    "cylinder",
    "project",
    "crop",
    "probe",
];

/// Which body each kernel family runs in this process (`ECONGRASP_KERNEL` and the CPU), as
/// `(family, body)` in [`KERNEL_FAMILIES`] order: `gemm_f32` `"avx512"`, `"avx2-fma"`,
/// `"neon"` or `"portable"`; `gemm_int8` `"amx"`, `"avx512-vnni"`, `"avx-vnni"`, `"avx2"`,
/// `"neon-i8mm"`, `"neon-dotprod"`, `"neon"` or `"portable"`; the vector families `"avx512"`, `"avx2"` or `"portable"` (`crop`:
/// `"avx512bw"` where its depth marking has AVX-512BW). No allocation.
pub fn kernel_paths() -> [(&'static str, &'static str); 15] {
    kernel_paths_at(default_path())
}

/// [`kernel_paths`] for GEMM path `path` (and its [`Simd`] level).
pub fn kernel_paths_at(path: Path) -> [(&'static str, &'static str); 15] {
    let s = Simd::of(path);
    let gemm_f32 = match path {
        Path::Portable => "portable",
        Path::Neon => "neon",
        Path::Avx2 | Path::AvxVnni => "avx2-fma",
        Path::Avx512 | Path::Amx => "avx512",
    };
    let gemm_int8 = match path.int8_kernel() {
        Int8Kernel::Portable => "portable",
        Int8Kernel::NeonMmla => "neon-i8mm",
        Int8Kernel::NeonDot => "neon-dotprod",
        Int8Kernel::NeonWide => "neon",
        Int8Kernel::Avx2 => "avx2",
        Int8Kernel::AvxVnni => "avx-vnni",
        Int8Kernel::Avx512Vnni => "avx512-vnni",
        Int8Kernel::Amx => "amx",
    };
    let bodies = [
        gemm_f32,
        gemm_int8,
        rows::bias_relu_path(s),
        rows::avx512_or_portable(s),
        rows::avx512_or_portable(s),
        norm::path(s),
        attention::path(s),
        grouping::path(s),
        voxel::path(s),
        kernel_map::path(s),
        fps::path(s),
        cylinder::path(s),
        project::path(s),
        crop::path(s),
        probe::path(s),
    ];
    std::array::from_fn(|i| (KERNEL_FAMILIES[i], bodies[i]))
}

/// Whether this CPU runs a body named in [`kernel_paths`].
pub fn body_supported(body: &str) -> bool {
    match body {
        "portable" => true,
        "neon" => Path::Neon.supported(),
        "neon-dotprod" => Path::Neon.supported() && cpu().dotprod,
        "neon-i8mm" => Path::Neon.supported() && cpu().i8mm,
        "avx2" => Simd::Avx2.supported(),
        "avx2-fma" => Path::Avx2.supported(),
        "avx-vnni" => cpu().avx2_fma && cpu().avxvnni,
        "avx512" => Simd::Avx512.supported(),
        "avx512bw" => Simd::Avx512.supported() && cpu().avx512bw,
        "avx512-vnni" => Simd::Avx512.supported() && cpu().avx512vnni,
        "amx" => Path::Amx.supported(),
        _ => false,
    }
}

/// [`kernel_paths`] as one line: `gemm_f32 avx512, gemm_int8 avx512-vnni, …`.
pub fn kernel_paths_line() -> String {
    kernel_paths()
        .iter()
        .map(|(f, b)| format!("{f} {b}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Floating-point operations of one `[m, k] · [k, n]` product (a multiply-add counts 2).
pub fn gemm_flops(m: usize, k: usize, n: usize) -> u64 {
    2 * m as u64 * k as u64 * n as u64
}

// ---------------------------------------------------------------------------------------------
// Threads

/// 0 = not set: use `ECONGRASP_THREADS` or the available parallelism.
static THREADS: AtomicUsize = AtomicUsize::new(0);
static POOL: Mutex<Option<ThreadPool>> = Mutex::new(None);
/// Products (and sparse convolutions) below this many flops run on the calling thread (waking
/// a worker costs µs).
pub(crate) const PAR_MIN_FLOPS: u64 = 1 << 22;

/// Sets how many threads large products use (1 = single-threaded). The global pool is rebuilt
/// on the next large product.
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
    let mut p = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if p.as_ref().is_some_and(|p| p.threads() != n.max(1)) {
        *p = None;
    }
}

/// Threads large products use: [`set_threads`], else `ECONGRASP_THREADS`, else the available
/// parallelism.
pub fn threads() -> usize {
    match THREADS.load(Ordering::Relaxed) {
        0 => {
            static DEFAULT: OnceLock<usize> = OnceLock::new();
            *DEFAULT.get_or_init(|| {
                std::env::var("ECONGRASP_THREADS")
                    .ok()
                    .and_then(|s| s.trim().parse::<usize>().ok())
                    .filter(|&n| n > 0)
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            })
        }
        n => n,
    }
}

/// Runs `f` with the global pool (created on first use), or with `None` when one thread is
/// configured or the pool is busy (another thread's product, or a nested call).
pub(crate) fn with_global_pool<R>(f: impl FnOnce(Option<&ThreadPool>) -> R) -> R {
    let n = threads();
    if n <= 1 {
        return f(None);
    }
    let mut g = match POOL.try_lock() {
        Ok(g) => g,
        Err(TryLockError::Poisoned(e)) => e.into_inner(),
        Err(TryLockError::WouldBlock) => return f(None),
    };
    if g.as_ref().map(|p| p.threads()) != Some(n) {
        *g = Some(ThreadPool::new(n));
    }
    f(g.as_ref())
}

/// Runs `f(0)`, …, `f(tasks - 1)` on the global pool, or one after another on the calling thread
/// when there is none (one thread configured, or the pool busy).
pub(crate) fn run_tasks(tasks: usize, f: &(dyn Fn(usize) + Sync)) {
    with_global_pool(|pool| match pool {
        Some(pool) => pool.run(tasks, f),
        None => (0..tasks).for_each(f),
    })
}

// ---------------------------------------------------------------------------------------------
// Packed matrix

#[derive(Debug, Clone)]
enum Packed {
    F32(AlignedBuf<f32>),
    I8(Int8Kernel, PackedI8),
}

/// A `[cin, cout]` weight matrix packed for one kernel path.
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    cin: usize,
    cout: usize,
    path: Path,
    data: Packed,
}

/// Panel geometry `(MR, NR, VW)` of the f32 kernel of a path.
fn f32_geometry(path: Path) -> (usize, usize, usize) {
    macro_rules! g {
        ($k:ty) => {
            (<$k>::MR, <$k>::NR, <$k>::VW)
        };
    }
    match path {
        Path::Portable => g!(portable::PortableF32),
        #[cfg(target_arch = "aarch64")]
        Path::Neon => g!(neon::NeonF32),
        #[cfg(target_arch = "x86_64")]
        Path::Avx2 | Path::AvxVnni => g!(avx2::Avx2F32),
        #[cfg(target_arch = "x86_64")]
        Path::Avx512 | Path::Amx => g!(avx512::Avx512F32),
        #[allow(unreachable_patterns)]
        _ => unreachable!("path not compiled for this target"),
    }
}

/// Panel geometry `(MR, NR, VW, KPAD)` of an int8 kernel.
fn i8_geometry(k: Int8Kernel) -> (usize, usize, usize, usize) {
    macro_rules! g {
        ($k:ty) => {
            (<$k>::MR, <$k>::NR, <$k>::VW, <$k>::KPAD)
        };
    }
    match k {
        Int8Kernel::Portable => g!(portable::PortableI8),
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonMmla => g!(neon::NeonMmlaI8),
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonDot => g!(neon::NeonDotI8),
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonWide => g!(neon::NeonI8),
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx2 => g!(avx2::Avx2I8),
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::AvxVnni => g!(avx2::AvxVnniI8),
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx512Vnni => g!(avx512::Avx512Vnni),
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Amx => g!(amx::AmxI8),
        #[allow(unreachable_patterns)]
        _ => unreachable!("int8 kernel not compiled for this target"),
    }
}

/// Panel geometry `(MR, NR, VW)` of the kernel that runs a packed matrix.
fn geometry(p: &Packed, path: Path) -> (usize, usize, usize) {
    match p {
        Packed::F32(_) => f32_geometry(path),
        Packed::I8(k, _) => {
            let (mr, nr, vw, _) = i8_geometry(*k);
            (mr, nr, vw)
        }
    }
}

impl PackedMatrix {
    /// Packs a row-major `[cin, cout]` f32 matrix for [`default_path`].
    pub fn from_f32(cin: usize, cout: usize, w: &[f32]) -> Self {
        Self::from_f32_on(default_path(), cin, cout, w)
    }

    /// Packs a row-major `[cin, cout]` int8 matrix with per-output-channel scales `[cout]` for
    /// [`default_path`]; it runs on the int8 kernels.
    pub fn from_i8(cin: usize, cout: usize, q: &[i8], scale: &[f32]) -> Self {
        Self::from_i8_on(default_path(), cin, cout, q, scale)
    }

    pub fn from_weights(cin: usize, cout: usize, w: &Weights) -> Self {
        Self::from_weights_on(default_path(), cin, cout, w)
    }

    /// [`from_weights`](Self::from_weights) for an explicit path (tests, benches).
    pub fn from_weights_on(path: Path, cin: usize, cout: usize, w: &Weights) -> Self {
        match w {
            Weights::F32(v) => Self::from_f32_on(path, cin, cout, v),
            Weights::I8 { q, scale } => Self::from_i8_on(path, cin, cout, q, scale),
        }
    }

    /// [`from_f32`](Self::from_f32) for an explicit path. Panics if the CPU lacks it.
    pub fn from_f32_on(path: Path, cin: usize, cout: usize, w: &[f32]) -> Self {
        assert_eq!(w.len(), cin * cout, "weight length must be cin*cout");
        assert!(
            path.supported(),
            "kernel path {} is not supported by this CPU",
            path.name()
        );
        let (_, nr, vw) = f32_geometry(path);
        PackedMatrix {
            cin,
            cout,
            path,
            data: Packed::F32(pack::pack_f32(cin, cout, w, nr, vw)),
        }
    }

    /// [`from_i8`](Self::from_i8) for an explicit path. Panics if the CPU lacks it.
    pub fn from_i8_on(path: Path, cin: usize, cout: usize, q: &[i8], scale: &[f32]) -> Self {
        assert_eq!(q.len(), cin * cout, "int8 weight length must be cin*cout");
        assert_eq!(scale.len(), cout, "one scale per output channel");
        assert!(
            path.supported(),
            "kernel path {} is not supported by this CPU",
            path.name()
        );
        let k = path.int8_kernel();
        let (_, nr, vw, kpad) = i8_geometry(k);
        PackedMatrix {
            cin,
            cout,
            path,
            data: Packed::I8(k, pack::pack_i8(cin, cout, q, scale, (nr, vw, kpad))),
        }
    }

    pub fn cin(&self) -> usize {
        self.cin
    }
    pub fn cout(&self) -> usize {
        self.cout
    }
    pub fn is_quantized(&self) -> bool {
        matches!(self.data, Packed::I8(..))
    }
    /// The path this matrix was packed for.
    pub fn path(&self) -> Path {
        self.path
    }
    /// The kernel that runs this matrix: `"avx512-f32"`, `"amx-int8"`, `"avx512-vnni-int8"`,
    /// `"avx2-fma-f32"`, `"avx2-int8"`, `"neon-f32"`, `"neon-i8mm-int8"`, `"neon-dotprod-int8"`,
    /// `"neon-int8"`,
    /// `"portable-f32"` or `"portable-int8"`.
    pub fn kernel_name(&self) -> &'static str {
        match (&self.data, self.path) {
            (Packed::F32(_), Path::Portable) => "portable-f32",
            (Packed::F32(_), Path::Neon) => "neon-f32",
            (Packed::F32(_), Path::Avx2 | Path::AvxVnni) => "avx2-fma-f32",
            (Packed::F32(_), Path::Avx512 | Path::Amx) => "avx512-f32",
            (Packed::I8(Int8Kernel::Portable, _), _) => "portable-int8",
            (Packed::I8(Int8Kernel::NeonMmla, _), _) => "neon-i8mm-int8",
            (Packed::I8(Int8Kernel::NeonDot, _), _) => "neon-dotprod-int8",
            (Packed::I8(Int8Kernel::NeonWide, _), _) => "neon-int8",
            (Packed::I8(Int8Kernel::Avx2, _), _) => "avx2-int8",
            (Packed::I8(Int8Kernel::AvxVnni, _), _) => "avx-vnni-int8",
            (Packed::I8(Int8Kernel::Avx512Vnni, _), _) => "avx512-vnni-int8",
            (Packed::I8(Int8Kernel::Amx, _), _) => "amx-int8",
        }
    }
    /// Bytes held by the packed weights (scales included).
    pub fn packed_bytes(&self) -> usize {
        match &self.data {
            Packed::F32(b) => b.bytes(),
            Packed::I8(_, p) => p.q.bytes() + p.scale.bytes() + p.corr.bytes(),
        }
    }
    /// Flops of a product with `rows` rows (for GFLOP/s reports).
    pub fn flops(&self, rows: usize) -> u64 {
        gemm_flops(rows, self.cin, self.cout)
    }
    /// Scratch floats [`gather_matmul_scatter_add`](Self::gather_matmul_scatter_add) needs for
    /// `pairs` pairs: none, since the gather and scatter are fused into the kernel.
    pub fn scratch_len(&self, _pairs: usize) -> usize {
        0
    }

    /// `y[rows, cout] = x[rows, cin] · W` (or `+=` when `accumulate`), on the global pool when
    /// large (see [`set_threads`]).
    pub fn matmul(&self, x: &[f32], rows: usize, y: &mut [f32], accumulate: bool) {
        self.on_pool(rows, |p| self.matmul_with(p, x, rows, y, accumulate))
    }

    /// [`matmul`](Self::matmul) on an explicit pool (`None`: the calling thread only).
    pub fn matmul_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        accumulate: bool,
    ) {
        self.dense_with(pool, x, None, rows, (y, self.cout), accumulate)
    }

    /// The dense product behind [`matmul_with`](Self::matmul_with) and
    /// [`matmul_quantized_with`](Self::matmul_quantized_with): `xq`, when given, holds `x`'s
    /// rows quantised for this matrix (and how many); the rows of `y` are `ldy` floats apart.
    fn dense_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: Option<(QuantRows, usize)>,
        rows: usize,
        (y, ldy): (&mut [f32], usize),
        accumulate: bool,
    ) {
        if let Some((_, held)) = xq {
            assert!(rows <= held, "xq holds fewer rows than the product reads");
        }
        assert!(
            x.len() >= rows * self.cin,
            "x holds fewer than rows*cin values"
        );
        assert!(ldy >= self.cout, "ldy {ldy} is below cout {}", self.cout);
        assert!(
            rows == 0 || y.len() >= (rows - 1) * ldy + self.cout,
            "y holds fewer than rows rows of ldy floats"
        );
        let ops = Operands {
            x: x.as_ptr(),
            in_idx: None,
            y: y.as_mut_ptr(),
            ldy,
            out_idx: None,
            accumulate,
            xq: xq.map(|q| q.0),
        };
        self.run(pool, &ops, rows, true);
    }

    /// `y[i, cout] (+)= x[in_idx[i], cin] · W` for every `i`: the product of gathered rows into a
    /// dense output (e.g. an output-stationary convolution's per-offset term).
    pub fn gather_matmul(&self, x: &[f32], in_idx: &[u32], y: &mut [f32], accumulate: bool) {
        let n = in_idx.len();
        check_idx(in_idx, x.len(), self.cin, "in_idx");
        assert!(
            y.len() >= n * self.cout,
            "y holds fewer than in_idx.len()*cout values"
        );
        let ops = Operands {
            x: x.as_ptr(),
            in_idx: Some(in_idx),
            y: y.as_mut_ptr(),
            ldy: self.cout,
            out_idx: None,
            accumulate,
            xq: None,
        };
        self.on_pool(n, |p| self.run(p, &ops, n, true))
    }

    /// Sparse-convolution step for one kernel offset: for each pair `i`,
    /// `y[out_idx[i]] += x[in_idx[i]] · W` (rows of `x` are `cin` wide, rows of `y` `cout` wide).
    /// Repeated output indices are summed correctly. `scratch` is not used (see
    /// [`scratch_len`](Self::scratch_len)); it is kept so callers need not change.
    pub fn gather_matmul_scatter_add(
        &self,
        x: &[f32],
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
        _scratch: &mut [f32],
    ) {
        self.on_pool(in_idx.len(), |p| {
            self.gather_matmul_scatter_add_with(p, x, in_idx, out_idx, y)
        })
    }

    /// [`gather_matmul_scatter_add`](Self::gather_matmul_scatter_add) on an explicit pool. The
    /// pairs are split between threads only when `out_idx` is strictly increasing (so no two
    /// threads add into one row; kernel maps built in output order are); otherwise the output
    /// column panels are split, or it runs on the calling thread.
    pub fn gather_matmul_scatter_add_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
    ) {
        self.scatter_with(pool, x, None, in_idx, out_idx, (y, self.cout))
    }

    /// The scatter-add behind [`gather_matmul_scatter_add_with`](Self::gather_matmul_scatter_add_with)
    /// and its prequantised variant: `xq`, when given, holds `x`'s rows quantised for this
    /// matrix (and how many); the rows of `y` are `ldy` floats apart. The gather index is
    /// scanned once for both bounds.
    fn scatter_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: Option<(QuantRows, usize)>,
        in_idx: &[u32],
        out_idx: &[u32],
        (y, ldy): (&mut [f32], usize),
    ) {
        assert_eq!(
            in_idx.len(),
            out_idx.len(),
            "in_idx and out_idx differ in length"
        );
        let max_in = check_idx(in_idx, x.len(), self.cin, "in_idx");
        if let (Some((_, held)), Some(m)) = (xq, max_in) {
            assert!(
                (m as usize) < held,
                "in_idx (quantised rows) holds row {m} but the buffer has {held} rows"
            );
        }
        check_out_idx(out_idx, y.len(), (self.cout, ldy));
        let ops = Operands {
            x: x.as_ptr(),
            in_idx: Some(in_idx),
            y: y.as_mut_ptr(),
            ldy,
            out_idx: Some(out_idx),
            accumulate: true,
            xq: xq.map(|q| q.0),
        };
        self.run(pool, &ops, in_idx.len(), split_by_rows(pool, out_idx));
    }

    /// Runs the kernel of this matrix over `n` rows, split over `pool` by row blocks
    /// (`by_rows`) or by output panels.
    /// Calls `f` with the global pool when a product of `rows` rows is worth splitting
    /// ([`PAR_MIN_FLOPS`]), else with `None` (the calling thread only).
    fn on_pool<R>(&self, rows: usize, f: impl FnOnce(Option<&ThreadPool>) -> R) -> R {
        if self.flops(rows) < PAR_MIN_FLOPS {
            f(None)
        } else {
            with_global_pool(f)
        }
    }

    fn run(&self, pool: Option<&ThreadPool>, ops: &Operands, n: usize, by_rows: bool) {
        if n == 0 || self.cout == 0 {
            return;
        }
        let (mr, nr, _) = geometry(&self.data, self.path);
        let npanels = self.cout.div_ceil(nr);
        let nblocks = n.div_ceil(mr);
        let threads = pool.map_or(1, |p| p.threads());
        if threads <= 1 || self.flops(n) < PAR_MIN_FLOPS || (!by_rows && npanels < 2) || nblocks < 2
        {
            // SAFETY: single thread; bounds were checked by the public entry points.
            unsafe { self.kernel(ops, 0..n, 0..npanels) };
            return;
        }
        let pool = pool.expect("threads > 1 implies a pool");
        if by_rows {
            // A few tasks per thread so a descheduled thread does not stall the product.
            let tasks = nblocks.min(threads * 4);
            let per = nblocks.div_ceil(tasks);
            let tasks = nblocks.div_ceil(per);
            pool.run(tasks, &|t| {
                let r0 = t * per * mr;
                let r1 = ((t + 1) * per * mr).min(n);
                // SAFETY: tasks own disjoint rows of y (dense, or strictly increasing out_idx).
                unsafe { self.kernel(ops, r0..r1, 0..npanels) };
            });
        } else {
            let tasks = npanels.min(threads);
            pool.run(tasks, &|t| {
                let p0 = t * npanels / tasks;
                let p1 = (t + 1) * npanels / tasks;
                // SAFETY: tasks own disjoint column panels of y.
                unsafe { self.kernel(ops, 0..n, p0..p1) };
            });
        }
    }

    /// # Safety
    /// `ops` in bounds for `rows`; no concurrent writer to the same outputs.
    unsafe fn kernel(
        &self,
        ops: &Operands,
        rows: std::ops::Range<usize>,
        panels: std::ops::Range<usize>,
    ) {
        use driver::{gemm_f32, gemm_i8};
        let (ci, co) = (self.cin, self.cout);
        match (&self.data, self.path) {
            (Packed::F32(b), Path::Portable) => {
                gemm_f32::<portable::PortableF32>(b.as_slice(), ci, co, ops, rows, panels)
            }
            #[cfg(target_arch = "aarch64")]
            (Packed::F32(b), Path::Neon) => {
                gemm_f32::<neon::NeonF32>(b.as_slice(), ci, co, ops, rows, panels)
            }
            #[cfg(target_arch = "x86_64")]
            (Packed::F32(b), Path::Avx2 | Path::AvxVnni) => {
                gemm_f32::<avx2::Avx2F32>(b.as_slice(), ci, co, ops, rows, panels)
            }
            #[cfg(target_arch = "x86_64")]
            (Packed::F32(b), Path::Avx512 | Path::Amx) => {
                gemm_f32::<avx512::Avx512F32>(b.as_slice(), ci, co, ops, rows, panels)
            }
            (Packed::I8(k, p), _) => {
                let (q, s, c) = (p.q.as_slice(), p.scale.as_slice(), p.corr.as_slice());
                match k {
                    Int8Kernel::Portable => {
                        gemm_i8::<portable::PortableI8>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonMmla => {
                        gemm_i8::<neon::NeonMmlaI8>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonDot => {
                        gemm_i8::<neon::NeonDotI8>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonWide => {
                        gemm_i8::<neon::NeonI8>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Avx2 => gemm_i8::<avx2::Avx2I8>(q, s, c, ci, co, ops, rows, panels),
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::AvxVnni => {
                        gemm_i8::<avx2::AvxVnniI8>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Avx512Vnni => {
                        gemm_i8::<avx512::Avx512Vnni>(q, s, c, ci, co, ops, rows, panels)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Amx => gemm_i8::<amx::AmxI8>(q, s, c, ci, co, ops, rows, panels),
                    #[allow(unreachable_patterns)]
                    _ => unreachable!("int8 kernel not compiled for this target"),
                }
            }
            #[allow(unreachable_patterns)]
            _ => unreachable!("path not compiled for this target"),
        }
    }
}

/// Activation rows quantised once for the int8 matrices of one layer, so that a sparse
/// convolution quantises its input once instead of once per kernel offset (each row's scale is
/// taken over the whole row either way, so the results are bit-identical). Allocated once for
/// `max_rows × max_cin`; [`PackedMatrix::quantize_input`] fills it without allocating.
#[derive(Debug, Clone)]
pub struct QuantBuf {
    q: Vec<u8>,
    sa: Vec<f32>,
    rows: usize,
    cin: usize,
    kernel: Option<Int8Kernel>,
}

/// Raw pointers of one [`PackedMatrix::quantize_input`], shared by the pool's tasks.
struct QuantPtrs {
    x: *const f32,
    q: *mut u8,
    sa: *mut f32,
}
// SAFETY: the tasks write disjoint rows.
unsafe impl Sync for QuantPtrs {}

/// Values below which [`PackedMatrix::quantize_input`] stays on the calling thread.
const PAR_MIN_QUANT: usize = 1 << 18;

impl QuantBuf {
    pub fn new(max_rows: usize, max_cin: usize) -> Self {
        QuantBuf {
            q: vec![0; max_rows * max_cin.div_ceil(4) * 4],
            sa: vec![0.0; max_rows],
            rows: 0,
            cin: 0,
            kernel: None,
        }
    }

    /// Marks the buffer empty (the next product quantises on the fly).
    pub fn clear(&mut self) {
        self.kernel = None;
        self.rows = 0;
    }

    /// The quantised rows, and how many, when they were made for `m`'s kernel and `cin`.
    fn held_for(&self, m: &PackedMatrix) -> Option<(QuantRows, usize)> {
        match &m.data {
            Packed::I8(k, _) if self.kernel == Some(*k) && self.cin == m.cin => {
                let q = QuantRows {
                    q: self.q.as_ptr(),
                    sa: self.sa.as_ptr(),
                    stride: m.cin.div_ceil(4) * 4,
                };
                Some((q, self.rows))
            }
            _ => None,
        }
    }
}

impl PackedMatrix {
    /// Quantises `rows` rows of `x` for this matrix's int8 kernel into `buf`, for the `*_quantized`
    /// products of any matrix with the same kernel and `cin`. An f32 matrix, or a buffer too
    /// small, leaves `buf` empty (the products then read `x`). Returns whether `buf` was filled.
    pub fn quantize_input(&self, x: &[f32], rows: usize, buf: &mut QuantBuf) -> bool {
        buf.clear();
        let Packed::I8(k, _) = &self.data else {
            return false;
        };
        let stride = self.cin.div_ceil(4) * 4;
        if rows * stride > buf.q.len() || rows > buf.sa.len() {
            return false;
        }
        assert!(
            x.len() >= rows * self.cin,
            "x holds fewer than rows*cin values"
        );
        let ptrs = QuantPtrs {
            x: x.as_ptr(),
            q: buf.q.as_mut_ptr(),
            sa: buf.sa.as_mut_ptr(),
        };
        let (ci, k) = (self.cin, *k);
        // Rows `r0..r1`; each row is quantised alone, so any split gives the same bytes.
        let part = |r0: usize, r1: usize| {
            let p = &ptrs;
            // SAFETY: bounds checked above; disjoint rows per call; the kernel's CPU features
            // were checked at packing.
            unsafe {
                let (xp, qp, sp) = (p.x.add(r0 * ci), p.q.add(r0 * stride), p.sa.add(r0));
                let n = r1 - r0;
                match k {
                    Int8Kernel::Portable => {
                        driver::quantize_rows::<portable::PortableI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonMmla => {
                        driver::quantize_rows::<neon::NeonMmlaI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonDot => {
                        driver::quantize_rows::<neon::NeonDotI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "aarch64")]
                    Int8Kernel::NeonWide => {
                        driver::quantize_rows::<neon::NeonI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Avx2 => {
                        driver::quantize_rows::<avx2::Avx2I8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::AvxVnni => {
                        driver::quantize_rows::<avx2::AvxVnniI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Avx512Vnni => {
                        driver::quantize_rows::<avx512::Avx512Vnni>(xp, n, ci, qp, stride, sp)
                    }
                    #[cfg(target_arch = "x86_64")]
                    Int8Kernel::Amx => {
                        driver::quantize_rows::<amx::AmxI8>(xp, n, ci, qp, stride, sp)
                    }
                    #[allow(unreachable_patterns)]
                    _ => unreachable!("int8 kernel not compiled for this target"),
                }
            }
        };
        if (rows * ci) < PAR_MIN_QUANT {
            part(0, rows);
        } else {
            with_global_pool(|pool| match pool {
                None => part(0, rows),
                Some(pool) => {
                    let tasks = pool.threads() * 2;
                    pool.run(tasks, &|t| part(t * rows / tasks, (t + 1) * rows / tasks));
                }
            });
        }
        buf.kernel = Some(k);
        buf.cin = self.cin;
        buf.rows = rows;
        true
    }

    /// [`matmul`](Self::matmul) reading the int8 activations from `xq` when it holds `x`'s rows
    /// quantised for this matrix (see [`quantize_input`](Self::quantize_input)); same results.
    pub fn matmul_quantized(
        &self,
        x: &[f32],
        xq: &QuantBuf,
        rows: usize,
        y: &mut [f32],
        accumulate: bool,
    ) {
        self.on_pool(rows, |p| {
            self.matmul_quantized_with(p, x, xq, rows, y, accumulate)
        })
    }

    /// [`matmul_quantized`](Self::matmul_quantized) on an explicit pool (`None`: the calling
    /// thread only).
    pub fn matmul_quantized_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: &QuantBuf,
        rows: usize,
        y: &mut [f32],
        accumulate: bool,
    ) {
        self.dense_with(pool, x, xq.held_for(self), rows, (y, self.cout), accumulate)
    }

    /// [`matmul_quantized_with`](Self::matmul_quantized_with) into output rows `ldy >= cout`
    /// floats apart (columns `0..cout` of each; the others are left untouched), e.g. the first
    /// columns of a concatenation.
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_quantized_strided_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: &QuantBuf,
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        accumulate: bool,
    ) {
        self.dense_with(pool, x, xq.held_for(self), rows, (y, ldy), accumulate)
    }

    /// [`gather_matmul_scatter_add`](Self::gather_matmul_scatter_add) reading the int8
    /// activations from `xq` when it holds `x`'s rows quantised for this matrix; same results.
    pub fn gather_matmul_scatter_add_quantized(
        &self,
        x: &[f32],
        xq: &QuantBuf,
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
    ) {
        self.on_pool(in_idx.len(), |p| {
            self.gather_matmul_scatter_add_quantized_with(p, x, xq, in_idx, out_idx, y)
        })
    }

    /// [`gather_matmul_scatter_add_quantized`](Self::gather_matmul_scatter_add_quantized) on an
    /// explicit pool (`None`: the calling thread only), split like
    /// [`gather_matmul_scatter_add_with`](Self::gather_matmul_scatter_add_with).
    pub fn gather_matmul_scatter_add_quantized_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: &QuantBuf,
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
    ) {
        self.scatter_with(pool, x, xq.held_for(self), in_idx, out_idx, (y, self.cout))
    }

    /// [`gather_matmul_scatter_add_quantized_with`](Self::gather_matmul_scatter_add_quantized_with)
    /// into output rows `ldy >= cout` floats apart (columns `0..cout` of each; the others are
    /// left untouched).
    #[allow(clippy::too_many_arguments)]
    pub fn gather_matmul_scatter_add_quantized_strided_with(
        &self,
        pool: Option<&ThreadPool>,
        x: &[f32],
        xq: &QuantBuf,
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
        ldy: usize,
    ) {
        self.scatter_with(pool, x, xq.held_for(self), in_idx, out_idx, (y, ldy))
    }
}

/// Whether a scatter-add may split its pairs between threads: only when `out_idx` is strictly
/// increasing, so no two threads add into one output row (kernel maps built in output order are).
fn split_by_rows(pool: Option<&ThreadPool>, out_idx: &[u32]) -> bool {
    pool.is_some() && out_idx.windows(2).all(|w| w[0] < w[1])
}

/// [`check_idx`] for output rows `ldy >= cout` floats apart, of which the last needs only
/// `cout` floats.
fn check_out_idx(idx: &[u32], len: usize, (cout, ldy): (usize, usize)) {
    assert!(ldy >= cout, "ldy {ldy} is below cout {cout}");
    let rows = if cout == 0 {
        usize::MAX
    } else if len < cout {
        0
    } else {
        (len - cout) / ldy + 1
    };
    if let Some(&m) = idx.iter().max() {
        assert!(
            (m as usize) < rows,
            "out_idx holds row {m} but the buffer has {rows} rows"
        );
    }
}

/// Panics with a clear message when an index would read or write outside its buffer (the
/// kernels use raw pointers, so this check is what keeps them sound).
/// Returns the largest index (`None` for an empty list).
fn check_idx(idx: &[u32], len: usize, width: usize, what: &str) -> Option<u32> {
    let rows = len.checked_div(width).unwrap_or(usize::MAX);
    let m = idx.iter().max().copied();
    if let Some(m) = m {
        assert!(
            (m as usize) < rows,
            "{what} holds row {m} but the buffer has {rows} rows"
        );
    }
    m
}

#[cfg(test)]
mod family_tests;
#[cfg(test)]
mod tests;
