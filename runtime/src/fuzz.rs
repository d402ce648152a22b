//! The bodies of the fuzz targets (`runtime/fuzz`, cargo-fuzz): each takes arbitrary bytes and
//! must return without panicking, whatever they are. The regression tests replay every input the
//! fuzzers ever crashed on (`runtime/fuzz/regressions/<target>/`) through the same functions.

use crate::engine::{Capacities, DetectOptions, Engine};
use crate::input::{self, Intrinsics};
use crate::ipc::validate::{validate_cloud, validate_depth};
use crate::ipc::{DepthFrame, PointCloudFrame, MAX_CLOUD_POINTS, MAX_DEPTH_PIXELS};
use crate::model_format::Model;
use std::cell::RefCell;
use std::path::Path;

/// A fuzz target's body.
pub type Target = fn(&[u8]);

/// Every target by name, for the regression replay.
pub const TARGETS: [(&str, Target); 6] = [
    ("model_file", model_file),
    ("ply", ply),
    ("npy", npy),
    ("png", png),
    ("ipc_frame", ipc_frame),
    ("detect_cloud", detect_cloud),
];

/// Replays through `targets` every saved crash (`<fuzz_dir>/regressions/<target>/*`) and every
/// seed (`<fuzz_dir>/corpus/<target>/seed-*`); returns how many inputs ran. Shared by both
/// crates' regression tests (the exporter's targets are its own).
pub fn replay(fuzz_dir: &Path, targets: &[(&str, Target)]) -> usize {
    let mut replayed = 0;
    for &(target, body) in targets {
        for dir in ["regressions", "corpus"] {
            let Ok(entries) = std::fs::read_dir(fuzz_dir.join(dir).join(target)) else {
                continue;
            };
            for e in entries.flatten() {
                let path = e.path();
                let name = path.file_name().unwrap_or_default().to_string_lossy();
                if dir == "corpus" && !name.starts_with("seed-") {
                    continue;
                }
                println!("{target}: {dir}/{name}");
                let bytes = std::fs::read(&path)
                    .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
                body(&bytes);
                replayed += 1;
            }
        }
    }
    replayed
}

/// A model file: refused with a reason, or loaded, and then an engine builds from it.
pub fn model_file(data: &[u8]) {
    if let Ok(m) = Model::from_bytes(data) {
        let _ = Engine::new(&m, Capacities::for_model(&m), DetectOptions::default());
    }
}

pub fn ply(data: &[u8]) {
    let _ = input::parse_ply(data);
    let _ = input::parse_ply_mesh(data);
}

pub fn npy(data: &[u8]) {
    let _ = input::parse_npy(data);
}

/// Depth and mask PNGs.
pub fn png(data: &[u8]) {
    let _ = input::parse_depth_png(data);
    let _ = input::parse_mask_png(data);
}

struct Shared {
    engine: Engine,
    cloud: Box<PointCloudFrame>,
    depth: Box<DepthFrame>,
    points: Vec<[f32; 3]>,
}

thread_local! {
    /// The shipped default model's engine and frame buffers, built once per fuzzing process.
    static SHARED: RefCell<Option<Shared>> = const { RefCell::new(None) };
}

fn with_shared(f: impl FnOnce(&mut Shared)) {
    SHARED.with(|s| {
        let mut s = s.borrow_mut();
        let sh = s.get_or_insert_with(|| {
            let path = concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../models/edge.int8.safetensors"
            );
            let m = Model::load(std::path::Path::new(path)).expect("the shipped model loads");
            let opts = DetectOptions {
                collision: true,
                nms: true,
                top_k: 50,
                ..DetectOptions::default()
            };
            Shared {
                engine: Engine::new(&m, Capacities::for_model(&m), opts).expect("engine"),
                // SAFETY: the IPC frames are `repr(C)` integers and floats: all-zero is valid.
                cloud: unsafe { zeroed_box() },
                depth: unsafe { zeroed_box() },
                points: Vec::new(),
            }
        });
        f(sh)
    })
}

/// A heap value of `T` with every byte zero, without a `T` on the stack (the frames are MBs).
///
/// # Safety
/// All-zero bytes must be a valid `T`.
unsafe fn zeroed_box<T>() -> Box<T> {
    let layout = std::alloc::Layout::new::<T>();
    // SAFETY: the pointer comes from the global allocator with `T`'s layout, as `Box` requires,
    // and holds a valid `T` by the caller's promise.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout) as *mut T;
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(p)
    }
}

/// Little-endian reads that run off the end as zeros.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        let n = N.min(self.0.len());
        out[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        out
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
}

/// An input frame as `serve` receives it from another process: byte 0 picks a cloud or a depth
/// frame, then come its header fields (counts and sizes may lie about the payload, floats may be
/// NaN) and its payload. `serve`'s checks run, and what passes is detected.
pub fn ipc_frame(data: &[u8]) {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let mut b = Bytes(rest);
    with_shared(|sh| {
        if kind & 1 == 0 {
            let f = &mut *sh.cloud;
            f.seq = 1;
            f.count = b.u32();
            let n = (f.count as usize).min(MAX_CLOUD_POINTS);
            for p in f.points[..n].iter_mut() {
                *p = [b.f32(), b.f32(), b.f32()];
            }
            if let Ok(pts) = validate_cloud(f) {
                let _ = sh.engine.detect(pts);
            }
        } else {
            let f = &mut *sh.depth;
            f.seq = 1;
            (f.fx, f.fy, f.cx, f.cy, f.depth_scale) = (b.f32(), b.f32(), b.f32(), b.f32(), b.f32());
            // Small sizes, so that a frame fits the fuzzer's inputs.
            (f.width, f.height) = (b.u32() % 2048, b.u32() % 1024);
            let px = (f.width as usize * f.height as usize).min(MAX_DEPTH_PIXELS);
            for v in f.pixels[..px].iter_mut() {
                *v = u16::from_le_bytes(b.take());
            }
            let over = (kind & 2 != 0).then_some(Intrinsics {
                fx: 600.0,
                fy: 600.0,
                cx: f.width as f32 / 2.0,
                cy: f.height as f32 / 2.0,
            });
            if let Ok(v) = validate_depth(f, over, None) {
                sh.points.resize(v.width * v.height, [0.0; 3]);
                let n = input::depth_to_points_into(
                    &f.pixels,
                    v.width,
                    v.height,
                    &v.intrinsics,
                    f.depth_scale,
                    v.mask,
                    &mut sh.points,
                );
                let _ = sh.engine.detect(&sh.points[..n]);
            }
        }
    });
}

/// `Engine::detect` on an arbitrary cloud (any floats: NaN, infinities, huge, all equal).
pub fn detect_cloud(data: &[u8]) {
    let cloud: Vec<[f32; 3]> = data
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i..i + 4].try_into().expect("4 bytes"));
            [f(0), f(4), f(8)]
        })
        .collect();
    with_shared(|sh| {
        let _ = sh.engine.detect(&cloud);
    });
}
