//! Helpers of `runtime bench`: latency percentiles, the work (FLOPs) of one frame counted from
//! its actual kernel maps and seeds, a deterministic synthetic tabletop, and the int8-vs-f32
//! error report (per-layer output error and decoded-grasp agreement on the same weights).
//!
//! These live in the library (not the binary) so tests and other tools can use them; nothing
//! here is on the inference path.

use crate::decode;
use crate::engine::{Capacities, DetectOptions, Engine};
use crate::grasp::Grasp;
use crate::heads::argmax;
use crate::kernel_map::KernelMap;
use crate::model_format::{
    self, layer_spec, layers, ArchConfig, FormatError, LayerSpec, Model, Quantization, WeightSource,
};

/// p50/p90/p99 and friends of a set of samples (milliseconds).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Summary {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub mean: f64,
    pub min: f64,
    pub max: f64,
}

/// Nearest-rank percentile (0..=100) of sorted values: the smallest value with at least p % of
/// the values at or below it. The one rule of every latency figure (`bench`, the controller).
/// NaN for no values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    sorted[((p / 100.0 * n as f64).ceil() as usize).clamp(1, n) - 1]
}

/// The process's resident set (VmRSS) in bytes, read without touching the heap (a stack buffer),
/// so that a soak run can sample it between frames without disturbing the allocation count.
/// `None` where `/proc` is not there.
pub fn resident_bytes() -> Option<u64> {
    use std::io::Read;
    let mut buf = [0u8; 4096];
    let mut f = std::fs::File::open("/proc/self/status").ok()?;
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(_) => return None,
        }
    }
    let text = std::str::from_utf8(&buf[..n]).ok()?;
    let line = text.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

impl Summary {
    /// Nearest-rank percentiles; sorts `samples` in place. Empty input gives zeros.
    pub fn of(samples: &mut [f64]) -> Summary {
        if samples.is_empty() {
            return Summary::default();
        }
        samples.sort_unstable_by(|a, b| a.total_cmp(b));
        let n = samples.len();
        let pct = |p: f64| percentile(samples, p);
        Summary {
            p50: pct(50.0),
            p90: pct(90.0),
            p99: pct(99.0),
            mean: samples.iter().sum::<f64>() / n as f64,
            min: samples[0],
            max: samples[n - 1],
        }
    }
}

/// Floating-point operations of the last frame of an engine, per timed stage (a multiply-add
/// counts 2). Convolutions count their actual kernel-map pairs (the identity centre of a
/// submanifold map counts one pair per voxel); the stem, which sums weight-column sums for its
/// all-ones input, counts one add per pair and output channel; the heads count their dense
/// layers and attention products for the seeds actually used.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FrameFlops {
    /// Backbone, in `backbone::TIMED` order (kernel maps: 0).
    pub backbone: Vec<(&'static str, u64)>,
    /// The graspable head over every voxel.
    pub graspable: u64,
    /// Heads from the seeds on, in `heads::STAGES` order.
    pub heads: Vec<(&'static str, u64)>,
    pub total: u64,
}

/// Pairs of a map, the implicit identity centre included (`n_out` outputs).
fn pairs(map: &KernelMap, n_out: usize) -> u64 {
    map.len() as u64 + map.identity_centre().map_or(0, |_| n_out as u64)
}

/// Multiply-adds of layer `name` over `pairs` (input, output) pairs.
fn macs(cfg: &ArchConfig, name: &str, pairs: u64) -> u64 {
    let s = layer_spec(cfg, name);
    pairs * s.cin as u64 * s.cout as u64
}

/// Counts the work of the engine's last frame (see [`FrameFlops`]).
pub fn frame_flops(engine: &Engine) -> FrameFlops {
    let cfg = engine.arch();
    let maps = engine.backbone_workspace().maps();
    let stats = engine.stats();
    let n = |l: usize| maps.level(l).len();
    let block = |b: usize, l: usize| {
        let map = maps.submanifold(l, 3);
        let p = pairs(map, n(l));
        let pre = format!("backbone.block{b}.0");
        let mut m = macs(cfg, &format!("{pre}.conv1"), p) + macs(cfg, &format!("{pre}.conv2"), p);
        let ds = format!("{pre}.downsample");
        if layers(cfg).iter().any(|s| s.name == ds) {
            m += macs(cfg, &ds, n(l) as u64);
        }
        m
    };
    let mut bb: Vec<(&'static str, u64)> = Vec::with_capacity(crate::backbone::TIMED.len());
    let timed = crate::backbone::TIMED;
    bb.push((timed[0], 0));
    if stats.voxels > 0 {
        // Stem: one add per pair and output channel (no GEMM on all-ones input).
        let stem = maps.submanifold(0, cfg.stem_kernel);
        bb.push((timed[1], pairs(stem, n(0)) * cfg.init_dim as u64));
        let down = crate::backbone::topology::DOWN_LAYERS;
        for i in 0..4 {
            let d = macs(
                cfg,
                &format!("backbone.{}", down[i]),
                maps.down(i).len() as u64,
            );
            bb.push((timed[2 + i], 2 * (d + block(i + 1, i + 1))));
        }
        let up = crate::backbone::topology::UP_LAYERS;
        for i in 0..4 {
            let lf = 3 - i;
            let u = macs(
                cfg,
                &format!("backbone.{}", up[i]),
                maps.down(lf).len() as u64,
            );
            bb.push((timed[6 + i], 2 * (u + block(i + 5, lf))));
        }
        // The final layer runs for the seeds' voxels only (the engine's graspable fold).
        bb.push((
            timed[10],
            2 * macs(cfg, "backbone.final", stats.seeds as u64),
        ));
    } else {
        bb.extend(timed[1..].iter().map(|&t| (t, 0)));
    }
    // Per voxel, the graspable layer composed with the final one (trunk width → logits).
    let trunk = layer_spec(cfg, "backbone.final").cin as u64;
    let graspable = 2 * stats.voxels as u64 * trunk * crate::heads::GRASPABLE_LOGITS as u64;
    let heads = head_flops(cfg, stats.seeds);
    let total = bb.iter().chain(&heads).map(|s| s.1).sum::<u64>() + graspable;
    FrameFlops {
        backbone: bb,
        graspable,
        heads,
        total,
    }
}

/// Flops of the heads for `m` seeds, per `heads::STAGES` stage.
pub fn head_flops(cfg: &ArchConfig, m: usize) -> Vec<(&'static str, u64)> {
    let m = m as u64;
    let (f, nv, ns) = (
        cfg.feat_dim as u64,
        cfg.num_views as u64,
        cfg.cylinder_samples as u64,
    );
    let (g0, g1, d) = (
        cfg.group_mlp[0] as u64,
        cfg.group_mlp[1] as u64,
        cfg.attn16_dim() as u64,
    );
    let (p0, p1, t) = (
        cfg.group_mlp2[0] as u64,
        cfg.group_mlp2[1] as u64,
        cfg.token_dim as u64,
    );
    let rows = m * ns;
    // The two folded products (`heads::Attention`) plus the scores and A·v within each sequence.
    let attn = |seqs: u64, len: u64, d: u64| 2 * seqs * len * d * d + 2 * seqs * len * len * d;
    let out_classes =
        (cfg.angle_classes() + cfg.depth_classes() + 1 + cfg.num_score_classes) as u64;
    let macs = [
        m * f * f + m * f * nv,
        0,
        m * f * g0 + rows * 3 * g0 + rows * g0 * g1,
        attn(m, ns, d),
        rows * d * p0 + rows * p0 * p1,
        m * p1 * 4 * t,
        attn(m, 4, t),
        m * t * out_classes,
    ];
    crate::heads::STAGES
        .iter()
        .zip(macs)
        .map(|(&s, x)| (s, 2 * x))
        .collect()
}

/// A deterministic tabletop seen from 0.6 m: a 0.6 × 0.6 m table plane with a box, a cylinder and
/// a sphere standing on it, `n` points with 1 mm noise (camera frame, z forward).
pub fn synthetic_tabletop(n: usize) -> Vec<[f32; 3]> {
    let mut rng = crate::rng::SplitMix64::new(0x0DDB_1A5E_5BAD_5EED);
    let mut rnd = move || rng.unit_f64() as f32;
    let table = 0.65f32;
    (0..n)
        .map(|i| {
            let (u, v, w) = (rnd(), rnd(), rnd());
            let noise = 0.001 * (rnd() - 0.5);
            let p = match i % 5 {
                // Box 8 × 6 × 10 cm: its top face and the face towards the camera's left.
                0 => [-0.12 + 0.08 * u, -0.05 + 0.06 * v, table - 0.10],
                1 => [-0.12, -0.05 + 0.06 * v, table - 0.10 * w],
                // Cylinder r 3 cm, 12 cm tall: its top disk and its wall.
                2 => {
                    let a = 2.0 * std::f32::consts::PI * u;
                    if w < 0.5 {
                        let r = 0.03 * v.sqrt();
                        [0.10 + r * a.cos(), r * a.sin(), table - 0.12]
                    } else {
                        [0.10 + 0.03 * a.cos(), 0.03 * a.sin(), table - 0.12 * v]
                    }
                }
                // Sphere r 4 cm resting on the table: the cap facing the camera.
                3 => {
                    let (th, ph) = (
                        2.0 * std::f32::consts::PI * u,
                        0.5 * std::f32::consts::PI * v,
                    );
                    [
                        0.02 + 0.04 * ph.sin() * th.cos(),
                        0.12 + 0.04 * ph.sin() * th.sin(),
                        table - 0.04 - 0.04 * ph.cos(),
                    ]
                }
                _ => [0.6 * (u - 0.5), 0.6 * (v - 0.5), table],
            };
            [p[0], p[1], p[2] + noise]
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// int8 against f32

/// Every layer of `model` as f32 (int8 layers dequantised: `w = q · s`).
pub fn f32_layer(
    model: &Model,
    spec: &LayerSpec,
) -> Result<model_format::LayerWeights, FormatError> {
    let mut src = model;
    let (w, b) = src.layer(spec)?;
    let w = crate::nn::dequantized(&w, spec.cout);
    Ok((w, b))
}

/// The same weights as `model` stored as `quant` (int8 layers are dequantised first, so an int8
/// file round-trips to itself).
pub fn with_quantization(model: &Model, quant: Quantization) -> Result<Model, FormatError> {
    let header = model_format::new_header(model.preset(), model.arch(), quant);
    let mut err = None;
    let (bytes, _) = model_format::model_bytes(&header, &mut |spec| {
        f32_layer(model, spec).unwrap_or_else(|e| {
            err.get_or_insert(e);
            let n = spec.weight_shape().iter().product();
            (vec![0.0; n], vec![0.0; spec.cout])
        })
    })?;
    if let Some(e) = err {
        return Err(e);
    }
    Model::from_bytes(&bytes)
}

/// Output error of one layer (or stage): `max |int8 − f32|` and that over `max |f32|`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerError {
    pub layer: String,
    pub values: usize,
    pub max_abs: f32,
    pub max_ref: f32,
    pub rel_max_abs: f32,
}

fn layer_error(layer: &str, reference: &[f32], quant: &[f32]) -> LayerError {
    let max_ref = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    let max_abs = reference
        .iter()
        .zip(quant)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    LayerError {
        layer: layer.to_string(),
        values: reference.len(),
        max_abs,
        max_ref,
        rel_max_abs: if max_ref > 0.0 {
            max_abs / max_ref
        } else {
            max_abs
        },
    }
}

/// Agreement of the decoded grasps of the same seeds (int8 against f32).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GraspAgreement {
    pub seeds: usize,
    pub same_view: f64,
    pub same_angle: f64,
    pub same_depth: f64,
    /// Same view, angle and depth class.
    pub same_all: f64,
    pub score_max_abs: f32,
    pub score_mean_abs: f32,
    /// Largest |f32 score|, for scale.
    pub score_max_ref: f32,
    /// Metres.
    pub width_max_abs: f32,
    pub width_mean_abs: f32,
    /// Fraction of the f32 top-50 grasps (by seed) also in the int8 top 50.
    pub top50_overlap: f64,
}

/// The int8-vs-f32 report of one frame.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Int8Report {
    pub layers: Vec<LayerError>,
    pub grasps: GraspAgreement,
    /// Per-layer weight error of the quantisation itself (from the writer).
    pub weight_errors: Vec<model_format::QuantError>,
}

/// Runs `cloud` through the same weights as f32 and as int8, seeds from every point (so both
/// runs use the same seeds), and compares every stage's output and the decoded grasps. Stages
/// after the view head inherit the effect of any seed whose view class differs.
pub fn compare_int8(model: &Model, cloud: &[[f32; 3]]) -> Result<Int8Report, anyhow::Error> {
    let f32m = with_quantization(model, Quantization::F32)?;
    let int8_header =
        model_format::new_header(model.preset(), model.arch(), Quantization::Int8PerChannel);
    let (bytes, write) = model_format::model_bytes(&int8_header, &mut |s| {
        f32_layer(&f32m, s).expect("f32 model layers are readable")
    })?;
    let i8m = Model::from_bytes(&bytes)?;
    let opts = DetectOptions {
        all_seeds: true,
        ..Default::default()
    };
    let caps = Capacities {
        max_input_points: cloud.len().max(1),
    };
    let mut ef = Engine::new(&f32m, caps, opts)?;
    let mut eq = Engine::new(&i8m, caps, opts)?;
    // The report reads every seed's grouping intermediates (the engine keeps one chunk).
    ef.keep_intermediates(true);
    eq.keep_intermediates(true);
    ef.detect(cloud)?;
    eq.detect(cloud)?;
    let (sf, sq) = (ef.stats(), eq.stats());
    anyhow::ensure!(
        sf.seeds == sq.seeds && sf.voxels == sq.voxels,
        "f32 and int8 runs saw different seeds or voxels"
    );
    let mut out = Vec::new();
    let (bf, bq) = (ef.backbone_workspace(), eq.backbone_workspace());
    for s in crate::backbone::STAGES {
        if let (Some((_, a)), Some((_, b))) = (bf.stage(s), bq.stage(s)) {
            out.push(layer_error(&format!("backbone.{s}"), a, b));
        }
    }
    let cfg = model.arch();
    let (hf, hq) = (ef.heads_workspace(), eq.heads_workspace());
    let m = sf.seeds;
    let rows = m * cfg.cylinder_samples;
    let d = cfg.attn16_dim();
    let t = cfg.token_dim;
    let v = sf.voxels;
    let heads: [(&str, &[f32], &[f32]); 12] = [
        ("graspable", &hf.graspable[..v * 3], &hq.graspable[..v * 3]),
        (
            "view.score",
            &hf.view_score[..m * cfg.num_views],
            &hq.view_score[..m * cfg.num_views],
        ),
        (
            "view.features",
            &hf.features[..m * cfg.feat_dim],
            &hq.features[..m * cfg.feat_dim],
        ),
        (
            "cy_group.mlps",
            &hf.grouped[..rows * d],
            &hq.grouped[..rows * d],
        ),
        (
            "cy_group.attn16",
            &hf.attn16[..rows * d],
            &hq.attn16[..rows * d],
        ),
        (
            "cy_group.mlps2_maxpool",
            &hf.vp_features[..m * cfg.group_mlp2[1]],
            &hq.vp_features[..m * cfg.group_mlp2[1]],
        ),
        (
            "grasp_head.tokens",
            &hf.tokens[..m * 4 * t],
            &hq.tokens[..m * 4 * t],
        ),
        (
            "grasp_head.attn4",
            &hf.tokens_attn[..m * 4 * t],
            &hq.tokens_attn[..m * 4 * t],
        ),
        (
            "grasp_head.angle",
            &hf.angle[..m * cfg.angle_classes()],
            &hq.angle[..m * cfg.angle_classes()],
        ),
        (
            "grasp_head.depth",
            &hf.depth[..m * cfg.depth_classes()],
            &hq.depth[..m * cfg.depth_classes()],
        ),
        ("grasp_head.width", &hf.width[..m], &hq.width[..m]),
        (
            "grasp_head.score",
            &hf.score[..m * cfg.num_score_classes],
            &hq.score[..m * cfg.num_score_classes],
        ),
    ];
    for (name, a, b) in heads {
        out.push(layer_error(name, a, b));
    }

    // Decoded grasps per seed (decode writes them in seed order; translation is not compared).
    let xyz = vec![[0f32; 3]; m];
    let mut gf = vec![Grasp::default(); m];
    let mut gq = vec![Grasp::default(); m];
    decode::decode(hf, &xyz, &mut gf);
    decode::decode(hq, &xyz, &mut gq);
    let (na, nd) = (cfg.angle_classes(), cfg.depth_classes());
    let cls = |x: &[f32], i: usize, n: usize| argmax(&x[i * n..(i + 1) * n]);
    let mut agree = GraspAgreement {
        seeds: m,
        ..Default::default()
    };
    let frac = |c: usize| if m == 0 { 0.0 } else { c as f64 / m as f64 };
    let (mut sv, mut sa, mut sd, mut sall) = (0, 0, 0, 0);
    for i in 0..m {
        let v = hf.view[i] == hq.view[i];
        let a = cls(&hf.angle, i, na) == cls(&hq.angle, i, na);
        let dd = cls(&hf.depth, i, nd) == cls(&hq.depth, i, nd);
        sv += v as usize;
        sa += a as usize;
        sd += dd as usize;
        sall += (v && a && dd) as usize;
        let se = (gf[i].score - gq[i].score).abs();
        let we = (gf[i].width - gq[i].width).abs();
        agree.score_max_abs = agree.score_max_abs.max(se);
        agree.score_mean_abs += se / m as f32;
        agree.width_max_abs = agree.width_max_abs.max(we);
        agree.width_mean_abs += we / m as f32;
        agree.score_max_ref = agree.score_max_ref.max(gf[i].score.abs());
    }
    agree.same_view = frac(sv);
    agree.same_angle = frac(sa);
    agree.same_depth = frac(sd);
    agree.same_all = frac(sall);
    let top = |g: &[Grasp]| {
        let mut idx: Vec<usize> = (0..g.len()).collect();
        idx.sort_by(|&a, &b| g[b].score.total_cmp(&g[a].score));
        idx.truncate(50);
        idx
    };
    let (tf, tq) = (top(&gf), top(&gq));
    let common = tf.iter().filter(|i| tq.contains(i)).count();
    agree.top50_overlap = if tf.is_empty() {
        0.0
    } else {
        common as f64 / tf.len() as f64
    };
    Ok(Int8Report {
        layers: out,
        grasps: agree,
        weight_errors: write.quant_errors,
    })
}

// ---------------------------------------------------------------------------------------------
// The backbone alone, for the side-by-side comparison with MinkowskiEngine and spconv
// (`runtime bench --dump-backbone`, benches/peer/).

/// Timings and output of the backbone alone on fixed voxels, all-ones input features.
#[derive(Debug, Clone)]
pub struct BackboneRun {
    /// Output features `[voxels, feat_dim]`, rows in the input voxel order (last frame).
    pub features: Vec<f32>,
    pub feat_dim: usize,
    /// Wall time of each measured forward pass (kernel maps included), milliseconds.
    pub total_ms: Vec<f64>,
    /// CPU time of the whole process (all threads) per measured pass, milliseconds; empty where
    /// the process CPU clock is unavailable.
    pub cpu_ms: Vec<f64>,
    /// The same per timed part (`backbone::TIMED`), milliseconds.
    pub stages_ms: Vec<(&'static str, Vec<f64>)>,
}

/// Runs `model`'s backbone alone (its own workspace, nothing else of the engine) on the unique
/// voxels `coords`: `warmup` unmeasured passes, then `frames` timed ones.
pub fn time_backbone(
    model: &Model,
    coords: &[[i32; 3]],
    warmup: usize,
    frames: usize,
) -> Result<BackboneRun, anyhow::Error> {
    use crate::backbone::{Backbone, BackboneWorkspace, TIMED};
    let cfg = model.arch();
    let mut src = model;
    let backbone = Backbone::new(cfg, &mut src)?;
    let mut ws = BackboneWorkspace::new(cfg, coords.len().max(1));
    let mut total_ms = Vec::with_capacity(frames);
    let mut cpu_ms = Vec::with_capacity(frames);
    let mut stages_ms: Vec<(&'static str, Vec<f64>)> = TIMED
        .iter()
        .map(|&t| (t, Vec::with_capacity(frames)))
        .collect();
    for i in 0..warmup + frames {
        let c0 = crate::cpu_time::process_ns();
        let t0 = std::time::Instant::now();
        backbone.forward(&mut ws, coords)?;
        let dt = t0.elapsed().as_secs_f64() * 1e3;
        let c1 = crate::cpu_time::process_ns();
        if i >= warmup {
            total_ms.push(dt);
            if let (Some(c0), Some(c1)) = (c0, c1) {
                cpu_ms.push((c1 - c0) as f64 / 1e6);
            }
            for (s, (_, d)) in stages_ms.iter_mut().zip(ws.timings()) {
                s.1.push(d.as_secs_f64() * 1e3);
            }
        }
    }
    let features = backbone.forward(&mut ws, coords)?.to_vec();
    Ok(BackboneRun {
        features,
        feat_dim: backbone.feat_dim(),
        total_ms,
        cpu_ms,
        stages_ms,
    })
}

/// Multiply-add steps of one [`host_probe`] task: about 1 ms on one AVX-512 core of the
/// development machine.
pub const PROBE_STEPS: u32 = 200_000;
/// Steps of its scalar chain: about 1 ms there too.
pub const PROBE_SCALAR_STEPS: u32 = 500_000;

/// `steps` xorshift steps, each depending on the last: latency-bound scalar work, which a
/// sibling hyperthread's vector load barely slows but a stolen or slowed-down CPU does.
fn probe_scalar(steps: u32, seed: u64) -> u64 {
    let mut x = seed | 1;
    for _ in 0..steps {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
    }
    x
}

/// One [`host_probe`]: the slowest thread's time of each part, milliseconds.
#[derive(Debug, Clone, Copy)]
pub struct HostProbe {
    /// Vector multiply-adds ([`PROBE_STEPS`]).
    pub vector_ms: f64,
    /// The scalar chain ([`PROBE_SCALAR_STEPS`]).
    pub scalar_ms: f64,
}

/// The host's own jitter, for reading a benchmark's tail: two fixed workloads run at once on
/// every configured thread, a vector one that keeps the vector units busy and a scalar
/// dependency chain. Both touch only their stack and allocate nothing, so their times vary
/// only with the CPU under them. A virtual CPU that the host takes away, or a lower clock,
/// slows both; a sibling hyperthread busy with another tenant's vector work slows the vector
/// part only. Run between frames, a slow probe next to a slow frame says the host, not the
/// engine, was slow.
pub fn host_probe() -> HostProbe {
    use std::sync::atomic::{AtomicU64, Ordering};
    let (vector, scalar) = (AtomicU64::new(0), AtomicU64::new(0));
    crate::kernels::run_tasks(crate::kernels::threads(), &|t| {
        let t0 = std::time::Instant::now();
        std::hint::black_box(crate::kernels::probe::probe(
            PROBE_STEPS,
            std::hint::black_box(1.0 + t as f32),
        ));
        let t1 = std::time::Instant::now();
        std::hint::black_box(probe_scalar(
            PROBE_SCALAR_STEPS,
            std::hint::black_box(t as u64),
        ));
        vector.fetch_max((t1 - t0).as_nanos() as u64, Ordering::Relaxed);
        scalar.fetch_max(t1.elapsed().as_nanos() as u64, Ordering::Relaxed);
    });
    HostProbe {
        vector_ms: vector.into_inner() as f64 / 1e6,
        scalar_ms: scalar.into_inner() as f64 / 1e6,
    }
}

/// The frames slower than [`SLOW_FRAME`] × the p50 of a run with `--host-probe`, and how many
/// of them had a slow probe part (over [`SLOW_PROBE`] × its median) right before or right after
/// them: frames that the CPU under the process slowed, not their own work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct SlowFrames {
    pub frames: usize,
    pub next_to_slow_vector_probe: usize,
    pub next_to_slow_scalar_probe: usize,
}

/// A frame slower than this × the run's p50 is slow (the tail ratio).
pub const SLOW_FRAME: f64 = 1.3;
/// A probe slower than this × its median is slow.
pub const SLOW_PROBE: f64 = 1.15;

/// [`SlowFrames`] of frame times `frame_ms` (in order, p50 `p50`) and the probe parts timed
/// before each frame (`vector_ms[i]`, `scalar_ms[i]` just before frame `i`).
pub fn slow_frames(frame_ms: &[f64], p50: f64, vector_ms: &[f64], scalar_ms: &[f64]) -> SlowFrames {
    let slow: Vec<usize> = (0..frame_ms.len())
        .filter(|&i| frame_ms[i] > SLOW_FRAME * p50)
        .collect();
    let next_to_slow = |probe: &[f64]| {
        if probe.is_empty() {
            return 0;
        }
        let median = Summary::of(&mut probe.to_vec()).p50;
        let at = |i: usize| probe[i.min(probe.len() - 1)];
        slow.iter()
            .filter(|&&i| at(i).max(at(i + 1)) > SLOW_PROBE * median)
            .count()
    };
    SlowFrames {
        frames: slow.len(),
        next_to_slow_vector_probe: next_to_slow(vector_ms),
        next_to_slow_scalar_probe: next_to_slow(scalar_ms),
    }
}

/// `.npy` v1.0 bytes of a C-order little-endian int32 `[n, 3]` array (voxel coordinates).
pub fn npy_coords_bytes(coords: &[[i32; 3]]) -> Vec<u8> {
    let bytes: Vec<u8> = coords
        .iter()
        .flatten()
        .flat_map(|c| c.to_le_bytes())
        .collect();
    crate::output::npy_bytes("<i4", &[coords.len(), 3], &bytes)
}

#[cfg(test)]
mod tests {
    #[test]
    fn slow_frames_count_the_probes_on_either_side() {
        // Frames 2 and 5 are slow; the vector probe is slow before frame 2, the scalar one only
        // after frame 5 (the last frame: its "after" is its own probe).
        let frames = [10.0, 10.0, 20.0, 10.0, 10.0, 14.0];
        let vector = [1.0, 1.0, 2.0, 1.0, 1.0, 1.0];
        let scalar = [1.0, 1.0, 1.0, 1.0, 1.0, 1.5];
        let s = super::slow_frames(&frames, 10.0, &vector, &scalar);
        assert_eq!(
            s,
            super::SlowFrames {
                frames: 2,
                next_to_slow_vector_probe: 1,
                next_to_slow_scalar_probe: 1
            }
        );
        assert_eq!(
            super::slow_frames(&frames, 10.0, &[], &[]).next_to_slow_vector_probe,
            0
        );
    }

    use super::*;

    #[test]
    fn time_backbone_times_every_pass_and_returns_the_backbone_output() {
        let cfg = ArchConfig::edge();
        let header = model_format::new_header("edge", &cfg, Quantization::F32);
        let (bytes, _) =
            model_format::model_bytes(&header, &mut model_format::test_weights).unwrap();
        let model = Model::from_bytes(&bytes).unwrap();
        let coords = crate::kernel_map::tests::random_coords(120, 6, 7);
        let run = time_backbone(&model, &coords, 1, 2).unwrap();
        assert_eq!(run.total_ms.len(), 2);
        assert_eq!(run.stages_ms.len(), crate::backbone::TIMED.len());
        assert!(run.stages_ms.iter().all(|(_, v)| v.len() == 2));
        if cfg!(target_os = "linux") {
            assert_eq!(run.cpu_ms.len(), 2);
        }
        let mut src = &model;
        let b = crate::backbone::Backbone::new(&cfg, &mut src).unwrap();
        let mut ws = crate::backbone::BackboneWorkspace::new(&cfg, coords.len());
        let want = b.forward(&mut ws, &coords).unwrap();
        assert_eq!(run.feat_dim, cfg.feat_dim);
        assert_eq!(run.features, want);
    }

    #[test]
    fn coords_npy_header_is_aligned_and_holds_the_values() {
        let b = npy_coords_bytes(&[[1, -2, 3], [4, 5, -6]]);
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(h.contains("'<i4'") && h.contains("(2, 3)"), "{h}");
        let v: Vec<i32> = b[10 + hl..]
            .chunks(4)
            .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(v, [1, -2, 3, 4, 5, -6]);
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(|x| x as f64).collect();
        let s = Summary::of(&mut v);
        assert_eq!(
            (s.p50, s.p90, s.p99, s.min, s.max),
            (50.0, 90.0, 99.0, 1.0, 100.0)
        );
        assert_eq!(Summary::of(&mut [3.0]).p99, 3.0);
        assert_eq!(Summary::of(&mut []).p50, 0.0);
    }

    #[test]
    fn head_flops_scale_with_seeds() {
        let cfg = ArchConfig::edge();
        let a: u64 = head_flops(&cfg, 10).iter().map(|s| s.1).sum();
        let b: u64 = head_flops(&cfg, 20).iter().map(|s| s.1).sum();
        assert_eq!(2 * a, b);
        assert!(a > 0);
    }

    #[test]
    fn tabletop_is_deterministic_and_finite() {
        let a = synthetic_tabletop(1000);
        assert_eq!(a, synthetic_tabletop(1000));
        assert!(a
            .iter()
            .all(|p| p.iter().all(|v| v.is_finite()) && p[2] > 0.4));
    }
}
