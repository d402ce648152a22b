//! `runtime bench`: per-stage latency percentiles, allocations per frame, peak memory, the work
//! per frame and the achieved GFLOP/s of one model on one frame (a file, or a synthetic
//! tabletop), plus `--compare-int8`, the int8-vs-f32 error report on the same weights.
//!
//! Allocations are counted by this binary's global allocator: a relaxed flag test per
//! allocation when not benchmarking, a relaxed counter increment while `bench` runs.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use crate::flags::{DepthFlags, DetectFlags};
use anyhow::{bail, Context, Result};
use econgrasp_runtime::bench::{self, Summary};
use econgrasp_runtime::engine::{Capacities, Engine};
use econgrasp_runtime::input::{self, DepthImage, Intrinsics};
use econgrasp_runtime::kernels;
use econgrasp_runtime::model_format::Model;
use serde_json::json;

/// The system allocator, counting allocations (and reallocations) while [`COUNTING`] is set.
struct CountingAlloc;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn allocs() -> u64 {
    ALLOCS.load(Ordering::SeqCst)
}

#[derive(clap::Args)]
pub struct Args {
    /// Model file (safetensors from `exporter init` or training).
    #[arg(long)]
    pub model: PathBuf,
    /// Point cloud (PLY, NPY) or depth PNG (with --intrinsics); default: a synthetic tabletop.
    #[arg(long)]
    pub input: Option<PathBuf>,
    #[command(flatten)]
    pub depth: DepthFlags,
    /// Measured frames (with --seconds: the most measured).
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Soak: measure until this many seconds have passed (or --frames frames, whichever comes
    /// first), e.g. `--seconds 600 --frames 100000 --rss-every 100`.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Sample the resident set (VmRSS) every N measured frames (`rss_samples` in the JSON: frame,
    /// seconds since the first measured frame, bytes). The sample buffers are touched before
    /// the first frame, so any growth is the engine's, not the bench's own records.
    #[arg(long, value_name = "N")]
    pub rss_every: Option<usize>,
    /// Unmeasured frames first (allocations are counted after these).
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Threads for the large products (default: ECONGRASP_THREADS or all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    #[command(flatten)]
    pub detect: DetectFlags,
    /// Instead of timing: run the same weights as f32 and int8 on the frame (all seeds) and
    /// report each layer's output error and the decoded grasps' agreement.
    #[arg(long)]
    pub compare_int8: bool,
    /// Before each measured frame, time two fixed workloads on every thread, vector multiply-adds
    /// and a scalar dependency chain (about 1 ms each, outside the frame's time): the host's own
    /// jitter, so that a slow frame next to a slow probe reads as a slow host (`probe_ms`,
    /// `probe_scalar_ms` in the JSON).
    #[arg(long)]
    pub host_probe: bool,
    /// Lock the process's memory in RAM (mlockall) once the engine is built, as `serve
    /// --lock-memory` does (`locked_mappings_bytes` in the JSON).
    #[arg(long)]
    pub lock_memory: bool,
    /// Print JSON (for scripts) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Instead of the pipeline: voxelize the frame once, then time the backbone alone on those
    /// voxels (`--warmup`, `--frames`) and write `coords.npy` (int32 [N,3]), `features.npy`
    /// (f32 [N,feat_dim], same rows) and `timings.json` into DIR (benches/peer/).
    #[arg(long, value_name = "DIR")]
    pub dump_backbone: Option<PathBuf>,
}

/// The frame as the engine receives it: a fixed cloud, or a depth image converted every frame.
enum Frame {
    Cloud(Vec<[f32; 3]>),
    Depth {
        image: DepthImage,
        mask: Option<Vec<u8>>,
        k: Intrinsics,
        scale: f32,
        /// Preallocated `w·h` points.
        points: Vec<[f32; 3]>,
    },
}

impl Frame {
    fn load(a: &Args, model: &Model) -> Result<(Frame, String)> {
        let Some(path) = &a.input else {
            let n = (3 * model.arch().num_points).max(30_000);
            return Ok((
                Frame::Cloud(bench::synthetic_tabletop(n)),
                format!("synthetic tabletop ({n} points)"),
            ));
        };
        let is_png = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        let name = path.display().to_string();
        if !is_png {
            return Ok((Frame::Cloud(input::read_points(path, None)?), name));
        }
        let Some(k) = a.depth.intrinsics else {
            bail!("{name} is a depth PNG: give --intrinsics fx,fy,cx,cy");
        };
        if !(a.depth.depth_scale.is_finite() && a.depth.depth_scale > 0.0) {
            bail!("--depth-scale must be finite and > 0");
        }
        let image = input::read_depth_png(path)?;
        let mask = a
            .depth
            .mask
            .read_for(image.width, image.height)?
            .map(|m| m.data);
        let points = vec![[0f32; 3]; image.width * image.height];
        Ok((
            Frame::Depth {
                image,
                mask,
                k,
                scale: a.depth.depth_scale,
                points,
            },
            name,
        ))
    }

    /// A depth frame as the engine takes it ([`Engine::detect_depth`]).
    fn depth_frame(&self) -> Option<input::DepthFrame<'_>> {
        match self {
            Frame::Cloud(_) => None,
            Frame::Depth {
                image,
                mask,
                k,
                scale,
                ..
            } => Some(input::DepthFrame {
                depth: &image.data,
                width: image.width,
                height: image.height,
                intrinsics: *k,
                depth_scale: *scale,
                mask: mask.as_deref(),
            }),
        }
    }

    /// The frame's points (a depth frame is converted again, in place).
    fn points(&mut self) -> &[[f32; 3]] {
        match self {
            Frame::Cloud(c) => c,
            Frame::Depth {
                image,
                mask,
                k,
                scale,
                points,
            } => {
                let n = input::depth_to_points_into(
                    &image.data,
                    image.width,
                    image.height,
                    k,
                    *scale,
                    mask.as_deref(),
                    points,
                );
                &points[..n]
            }
        }
    }
}

/// Which body each kernel family runs (`kernels::kernel_paths`), as a JSON object.
fn kernel_paths_json() -> serde_json::Value {
    let m: serde_json::Map<String, serde_json::Value> = kernels::kernel_paths()
        .iter()
        .map(|&(f, b)| (f.to_string(), json!(b)))
        .collect();
    serde_json::Value::Object(m)
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// Peak resident set (VmHWM) in bytes.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = l.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn loadavg() -> Option<[f64; 3]> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    let v: Vec<f64> = s
        .split_whitespace()
        .take(3)
        .filter_map(|t| t.parse().ok())
        .collect();
    v.try_into().ok()
}

/// The measured frames' samples, preallocated.
struct Record {
    /// Per stage (the bench's stage names, total last), in frame order until summarised.
    stages: Vec<Vec<f64>>,
    /// Each frame's wall time, and the process's CPU time (all threads), in frame order: on
    /// one thread, wall − CPU is the time the process waited for a CPU (a VM's stolen time
    /// shows up as CPU time, though).
    wall: Vec<f64>,
    cpu: Vec<f64>,
    /// `--host-probe`: the probe's vector and scalar times before each frame, in frame order.
    probe: Vec<f64>,
    probe_scalar: Vec<f64>,
    /// `--rss-every`: (measured frame, seconds since the first, resident bytes).
    rss: Vec<(usize, f64, u64)>,
}

impl Record {
    /// Writes every preallocated buffer once (and empties it again), so that its pages are
    /// resident before the first frame and do not show up as growth in a soak.
    fn touch(&mut self) {
        let all = self.stages.iter_mut().chain([
            &mut self.wall,
            &mut self.cpu,
            &mut self.probe,
            &mut self.probe_scalar,
        ]);
        for v in all {
            v.resize(v.capacity(), 0.0);
            v.clear();
        }
        self.rss.resize(self.rss.capacity(), (0, 0.0, 0));
        self.rss.clear();
    }
}

pub fn run(a: Args) -> Result<()> {
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    if a.seconds.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
        bail!("--seconds must be finite and > 0");
    }
    if a.rss_every == Some(0) {
        bail!("--rss-every must be at least 1");
    }
    if let Some(t) = a.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        kernels::set_threads(t);
    }
    let model = Model::load(&a.model).with_context(|| format!("loading {}", a.model.display()))?;
    let (mut frame, source) = Frame::load(&a, &model).context("reading the input")?;
    if a.compare_int8 {
        return compare(&a, &model, frame.points().to_vec(), &source);
    }
    if let Some(dir) = &a.dump_backbone {
        return dump_backbone(&a, &model, frame.points(), &source, dir);
    }
    let opts = a.detect.options();
    let mut engine = Engine::new(&model, Capacities::for_model(&model), opts)?;
    if a.lock_memory {
        econgrasp_runtime::memory_lock::lock_all()?;
    }
    // A depth frame goes to the engine as it is (its conversion is part of the engine's input
    // stage) unless it has more pixels than the engine takes; then it is converted first, timed
    // on its own.
    let fused = frame
        .depth_frame()
        .is_some_and(|f| f.pixels() <= engine.capacities().max_input_points);
    let depth_input = matches!(frame, Frame::Depth { .. }) && !fused;

    // Stage names, in pipeline order; timings are copied into preallocated sample vectors.
    let mut names: Vec<String> = Vec::new();
    if depth_input {
        names.push("depth to points".into());
    }
    for (e, _) in engine.timings() {
        match *e {
            "input" if fused => names.push("depth+crop+sample".into()),
            "input" => names.push("crop+sample".into()),
            "backbone" => names.extend(
                engine
                    .backbone_timings()
                    .iter()
                    .map(|(s, _)| format!("backbone/{s}")),
            ),
            "heads" => names.extend(
                engine
                    .head_timings()
                    .iter()
                    .map(|(s, _)| format!("heads/{s}")),
            ),
            e => names.push(e.to_string()),
        }
    }
    names.push("total".into());
    let mut rec = Record {
        stages: names.iter().map(|_| Vec::with_capacity(a.frames)).collect(),
        wall: Vec::with_capacity(a.frames),
        cpu: Vec::with_capacity(a.frames),
        probe: Vec::with_capacity(if a.host_probe { a.frames } else { 0 }),
        probe_scalar: Vec::with_capacity(if a.host_probe { a.frames } else { 0 }),
        rss: Vec::with_capacity(a.rss_every.map_or(0, |n| a.frames / n + 1)),
    };
    if a.rss_every.is_some() {
        rec.touch();
    }
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;

    let mut one = |engine: &mut Engine, record: Option<&mut Record>| -> Result<()> {
        let cpu0 = econgrasp_runtime::cpu_time::process_ns();
        let t0 = Instant::now();
        // The conversion on the stages' clock (thread CPU time under ECONGRASP_BENCH_CLOCK=cpu),
        // the total always on the wall clock.
        let mut t_conv = std::time::Duration::ZERO;
        match frame.depth_frame().filter(|_| fused) {
            Some(f) => {
                engine.detect_depth(&f)?;
            }
            None => {
                let c0 = econgrasp_runtime::engine::stage_clock();
                let pts = frame.points();
                t_conv = econgrasp_runtime::engine::stage_clock() - c0;
                engine.detect(pts)?;
            }
        }
        let total = t0.elapsed();
        let cpu = econgrasp_runtime::cpu_time::process_ns()
            .zip(cpu0)
            .map_or(f64::NAN, |(c1, c0)| (c1 - c0) as f64 / 1e6);
        let Some(rec) = record else { return Ok(()) };
        rec.wall.push(ms(total));
        rec.cpu.push(cpu);
        let rec = &mut rec.stages;
        let st = engine.stats();
        let mut i = 0;
        let mut put = |v: f64| {
            rec[i].push(v);
            i += 1;
        };
        if depth_input {
            put(ms(t_conv));
        }
        for (e, d) in engine.timings() {
            match *e {
                "backbone" => {
                    for (_, d) in engine.backbone_timings() {
                        put(if st.voxels > 0 { ms(*d) } else { 0.0 });
                    }
                }
                "heads" => {
                    for (_, d) in engine.head_timings() {
                        put(if st.seeds > 0 { ms(*d) } else { 0.0 });
                    }
                }
                _ => put(ms(*d)),
            }
        }
        put(ms(total));
        Ok(())
    };

    for _ in 0..a.warmup {
        one(&mut engine, None)?;
    }
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let start = Instant::now();
    for i in 0..a.frames {
        if a.seconds
            .is_some_and(|s| start.elapsed().as_secs_f64() >= s)
        {
            break;
        }
        if a.rss_every.is_some_and(|n| i % n == 0) {
            // Not counted: reading /proc is the bench's, not the engine's (it allocates nothing
            // anyway, see `resident_bytes`).
            COUNTING.store(false, Ordering::SeqCst);
            let t = start.elapsed().as_secs_f64();
            rec.rss.push((i, t, bench::resident_bytes().unwrap_or(0)));
            COUNTING.store(true, Ordering::SeqCst);
        }
        if a.host_probe {
            let p = bench::host_probe();
            rec.probe.push(p.vector_ms);
            rec.probe_scalar.push(p.scalar_ms);
        }
        one(&mut engine, Some(&mut rec))?;
    }
    COUNTING.store(false, Ordering::SeqCst);
    let n_alloc = allocs();
    let measured = rec.wall.len();
    let soak_s = start.elapsed().as_secs_f64();
    // Growth of the resident set from the first sample (after warm-up) to the largest later one.
    let rss_growth = rec
        .rss
        .iter()
        .map(|s| s.2)
        .max()
        .zip(rec.rss.first())
        .map(|(max, first)| max.saturating_sub(first.2));

    let stats = engine.stats();
    let flops = bench::frame_flops(&engine);
    let summaries: Vec<Summary> = rec.stages.iter_mut().map(|s| Summary::of(s)).collect();
    let total = *summaries.last().expect("total is always recorded");
    let gflop = flops.total as f64 / 1e9;
    let gflops = if total.p50 > 0.0 {
        gflop / (total.p50 / 1e3)
    } else {
        0.0
    };
    let rss = peak_rss().unwrap_or(0);
    let model_bytes = model.file_bytes() as u64;
    let rss_limit = 2 * model_bytes + 64 * 1024 * 1024;
    let ratio = if total.p50 > 0.0 {
        total.p99 / total.p50
    } else {
        0.0
    };
    let per_frame = n_alloc as f64 / measured as f64;
    let probe = a.host_probe.then(|| Summary::of(&mut rec.probe.clone()));
    let probe_scalar = a
        .host_probe
        .then(|| Summary::of(&mut rec.probe_scalar.clone()));
    let slow = a
        .host_probe
        .then(|| bench::slow_frames(&rec.wall, total.p50, &rec.probe, &rec.probe_scalar));

    if a.json {
        let stages: Vec<_> = names
            .iter()
            .zip(&summaries)
            .map(|(n, s)| {
                json!({"name": n, "p50_ms": s.p50, "p90_ms": s.p90, "p99_ms": s.p99,
                                 "mean_ms": s.mean, "min_ms": s.min, "max_ms": s.max})
            })
            .collect();
        let v = json!({
            "model": a.model.display().to_string(),
            "preset": model.preset(),
            "quantization": model.quantization().as_str(),
            "model_bytes": model_bytes,
            "input": source,
            "frames": measured,
            "warmup": a.warmup,
            "measured_seconds": soak_s,
            "threads": kernels::threads(),
            "kernel_path": kernels::active_path(),
            "kernel_paths": kernel_paths_json(),
            "cpu": cpu_model(),
            "loadavg": loadavg(),
            "options": {"all_seeds": a.detect.all_seeds, "nms": a.detect.nms, "collision": a.detect.collision, "top": a.detect.top},
            "stats": {
                "input_points": stats.input_points, "sampled_points": stats.sampled_points,
                "voxels": stats.voxels, "graspable_points": stats.graspable_points,
                "seeds": stats.seeds, "max_seeds": model.arch().num_seeds, "grasps": stats.grasps,
            },
            "stages": stages,
            "total_ms": total,
            "p99_over_p50": ratio,
            "frame_ms": rec.wall,
            "frame_cpu_ms": rec.cpu,
            "probe_ms": rec.probe,
            "probe_summary_ms": probe,
            "probe_scalar_ms": rec.probe_scalar,
            "probe_scalar_summary_ms": probe_scalar,
            "slow_frames": slow,
            "allocations_total": n_alloc,
            "allocations_per_frame": per_frame,
            "peak_rss_bytes": rss,
            "rss_samples": rec.rss,
            "rss_growth_bytes": rss_growth,
            "locked_mappings_bytes": econgrasp_runtime::memory_lock::locked_bytes(),
            "rss_limit_bytes": rss_limit,
            "rss_within_limit": rss <= rss_limit,
            "gflop_per_frame": gflop,
            "gflops_achieved": gflops,
            "flops": flops,
        });
        println!("{v}");
        return Ok(());
    }

    println!(
        "model     {} ({}, {}, {:.1} MB)",
        a.model.display(),
        model.preset(),
        model.quantization(),
        model_bytes as f64 / 1e6
    );
    println!("input     {source}");
    println!(
        "cpu       {} | kernels {} | {} threads | load {}",
        cpu_model(),
        kernels::active_path(),
        kernels::threads(),
        loadavg().map_or("?".into(), |l| format!(
            "{:.2} {:.2} {:.2}",
            l[0], l[1], l[2]
        ))
    );
    println!("paths     {}", kernels::kernel_paths_line());
    println!(
        "frame     {} points → {} sampled, {} voxels, {} graspable points, {} / {} seeds{}, {} grasps",
        stats.input_points,
        stats.sampled_points,
        stats.voxels,
        stats.graspable_points,
        stats.seeds,
        model.arch().num_seeds,
        if a.detect.all_seeds { " (--all-seeds)" } else { "" },
        stats.grasps
    );
    println!(
        "frames    {measured} measured in {soak_s:.1} s after {} warm-up\n",
        a.warmup
    );
    println!(
        "{:<28} {:>9} {:>9} {:>9}",
        "stage (ms)", "p50", "p90", "p99"
    );
    for (n, s) in names.iter().zip(&summaries) {
        if n == "total" {
            println!("{}", "-".repeat(58));
        }
        println!("{n:<28} {:>9.3} {:>9.3} {:>9.3}", s.p50, s.p90, s.p99);
    }
    println!();
    // Nearest-rank p99 of fewer than 100 frames is the slowest frame.
    let p99_note = if measured < 100 {
        format!(" (p99 of {measured} frames is the slowest; --frames 100 or more for a p99)")
    } else {
        String::new()
    };
    println!("p99 / p50            {ratio:.3}{p99_note}");
    if let (Some(v), Some(s), Some(slow)) = (probe, probe_scalar, slow) {
        println!(
            "host probe           vector p50 {:.3} ms, p99 / p50 {:.3}; scalar p50 {:.3} ms, p99 / p50 {:.3} \
             (the CPU's own jitter between frames)",
            v.p50,
            v.p99 / v.p50,
            s.p50,
            s.p99 / s.p50
        );
        println!(
            "slow frames          {} over {} × p50; next to a slow probe (over {} × its median): \
             vector {}, scalar {}",
            slow.frames,
            bench::SLOW_FRAME,
            bench::SLOW_PROBE,
            slow.next_to_slow_vector_probe,
            slow.next_to_slow_scalar_probe
        );
    }
    println!("allocations / frame  {per_frame} ({n_alloc} in {measured} frames)");
    println!(
        "peak RSS             {:.1} MB (limit 2 × model + 64 MB = {:.1} MB: {})",
        rss as f64 / 1e6,
        rss_limit as f64 / 1e6,
        if rss <= rss_limit { "ok" } else { "over" }
    );
    if let (Some(g), Some(first), Some(last)) = (rss_growth, rec.rss.first(), rec.rss.last()) {
        println!(
            "resident set         {:.1} MB after warm-up, {:.1} MB at the end ({} samples over {:.0} s), \
             largest growth {:.2} MB",
            first.2 as f64 / 1e6,
            last.2 as f64 / 1e6,
            rec.rss.len(),
            last.1,
            g as f64 / 1e6
        );
    }
    if a.lock_memory {
        println!("memory locked        yes (mlockall: each page stays in RAM once touched)");
    }
    println!("work                 {gflop:.3} GFLOP / frame, {gflops:.1} GFLOP/s at p50");
    Ok(())
}

fn compare(a: &Args, model: &Model, cloud: Vec<[f32; 3]>, source: &str) -> Result<()> {
    let r = bench::compare_int8(model, &cloud)?;
    if a.json {
        let v = json!({
            "model": a.model.display().to_string(),
            "preset": model.preset(),
            "source_quantization": model.quantization().as_str(),
            "input": source,
            "kernel_path": kernels::active_path(),
            "kernel_paths": kernel_paths_json(),
            "report": r,
        });
        println!("{v}");
        return Ok(());
    }
    println!(
        "int8 vs f32: {} ({}, weights from a {} file), {source}, kernels {}, all {} seeds",
        a.model.display(),
        model.preset(),
        model.quantization(),
        kernels::active_path(),
        r.grasps.seeds
    );
    println!(
        "\n{:<28} {:>11} {:>11} {:>11}",
        "layer output", "max |err|", "max |f32|", "relative"
    );
    for l in &r.layers {
        println!(
            "{:<28} {:>11.3e} {:>11.3e} {:>11.3e}",
            l.layer, l.max_abs, l.max_ref, l.rel_max_abs
        );
    }
    let g = &r.grasps;
    println!("\ndecoded grasps ({} seeds)", g.seeds);
    println!(
        "same view {:.3}  angle {:.3}  depth {:.3}  all three {:.3}  top-50 overlap {:.3}",
        g.same_view, g.same_angle, g.same_depth, g.same_all, g.top50_overlap
    );
    println!(
        "score |err| max {:.3e} mean {:.3e} (max |f32 score| {:.3e}); width |err| max {:.2} mm mean {:.2} mm",
        g.score_max_abs,
        g.score_mean_abs,
        g.score_max_ref,
        g.width_max_abs * 1e3,
        g.width_mean_abs * 1e3
    );
    let worst = r
        .weight_errors
        .iter()
        .max_by(|x, y| x.max_rel.total_cmp(&y.max_rel));
    if let Some(w) = worst {
        println!(
            "weights: worst per-layer int8 rounding {} relative {:.2e}",
            w.layer, w.max_rel
        );
    }
    Ok(())
}

/// `--dump-backbone`: the frame's voxels (as the engine makes them), the backbone alone timed on
/// them, and its output features, for the peer comparison in benches/peer/.
fn dump_backbone(
    a: &Args,
    model: &Model,
    cloud: &[[f32; 3]],
    source: &str,
    dir: &std::path::Path,
) -> Result<()> {
    let mut engine = Engine::new(model, Capacities::for_model(model), a.detect.options())?;
    engine.detect(cloud)?;
    let coords = match engine.backbone_workspace().stage("final") {
        Some((c, _)) if !c.is_empty() => c.to_vec(),
        _ => bail!("the frame has no voxels"),
    };
    drop(engine);
    let run = bench::time_backbone(model, &coords, a.warmup, a.frames)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join("coords.npy"), bench::npy_coords_bytes(&coords))?;
    std::fs::write(
        dir.join("features.npy"),
        econgrasp_runtime::output::npy_f32_bytes(&[coords.len(), run.feat_dim], &run.features),
    )?;
    let mut total = run.total_ms.clone();
    let summary = Summary::of(&mut total);
    let stages: serde_json::Map<String, serde_json::Value> = run
        .stages_ms
        .iter()
        .map(|(n, v)| (n.to_string(), json!(v)))
        .collect();
    let v = json!({
        "model": a.model.display().to_string(),
        "preset": model.preset(),
        "quantization": model.quantization().as_str(),
        "input": source,
        "voxels": coords.len(),
        "feat_dim": run.feat_dim,
        "warmup": a.warmup,
        "frames": a.frames,
        "threads": kernels::threads(),
        "kernel_path": kernels::active_path(),
        "kernel_paths": kernel_paths_json(),
        "cpu": cpu_model(),
        "loadavg": loadavg(),
        "backbone_ms": run.total_ms,
        "backbone_summary_ms": summary,
        "backbone_cpu_ms": run.cpu_ms,
        "stages_ms": stages,
    });
    std::fs::write(dir.join("timings.json"), format!("{v}\n"))?;
    if a.json {
        println!("{v}");
    } else {
        println!(
            "backbone alone: {} voxels, {} frames after {} warm-up, {} threads, kernels {}: \
             p50 {:.2} ms, min {:.2} ms; wrote {}",
            coords.len(),
            a.frames,
            a.warmup,
            kernels::threads(),
            kernels::active_path(),
            summary.p50,
            summary.min,
            dir.display()
        );
    }
    Ok(())
}
