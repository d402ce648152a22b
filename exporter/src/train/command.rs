//! `exporter train`: the training loop (spec §7: Adam 1e-3, cosine per epoch, batch 4, x-flip).
//!
//! The run folder holds `last.ckpt.safetensors` (every epoch and every `--checkpoint-secs`),
//! `log.jsonl` (one line per step: loss terms, learning rate, times of loading, label
//! assignment, forward, backward and optimizer) and `loss.png` (redrawn every epoch).
//! `--resume` continues from the last checkpoint and ends where an uninterrupted run with the
//! same seed ends: batches, flips, view samples and dropout are drawn from streams keyed by
//! (seed, step), so the checkpoint's step is the whole random state.

use super::adam::Adam;
use super::batch::{load_sample, purpose, stream, Voxelizing};
use super::checkpoint::{self, Meta};
use super::net::Net;
use super::plot;
use super::step::{forward_train, StepTimes};
use crate::data::{read_scene, split_scenes, SceneRecord};
use crate::init::Preset;
use anyhow::{bail, Context, Result};
use econgrasp_runtime::fps::Fps;
use econgrasp_runtime::model_format::ArchConfig;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(clap::Args, Clone)]
pub struct Args {
    /// Dataset folder written by `exporter synth`; repeatable: the split's frames of every
    /// folder are trained on together.
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Network preset.
    #[arg(long, value_enum, default_value = "edge")]
    pub preset: Preset,
    /// Epochs over the split's frames.
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Frames per step.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Run folder (checkpoint, log, loss curve).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the run folder's last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start from this checkpoint's weights and BatchNorm statistics, or from an f32 model file
    /// (`exporter export`, e.g. models/edge.f32.safetensors), for fine-tuning, e.g. on your own
    /// objects: the optimizer, the schedule and the step count start afresh.
    #[arg(long, value_name = "CKPT|MODEL", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Seed of the initialisation and of every random draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Split to train on.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Use only the first N frames of the split (quick runs, tests).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Stop after this many steps in total (the schedule is still that of --epochs).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Initial learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Also checkpoint when this many seconds passed since the last one.
    #[arg(long, default_value_t = 300)]
    pub checkpoint_secs: u64,
    /// No progress bar (the log is still written).
    #[arg(long)]
    pub quiet: bool,
}

pub const CHECKPOINT: &str = "last.ckpt.safetensors";

fn arch_of(p: Preset) -> (&'static str, ArchConfig) {
    match p {
        Preset::Paper => ("paper", ArchConfig::paper()),
        Preset::Edge => ("edge", ArchConfig::edge()),
    }
}

/// Learning rate of epoch `e` of `epochs`: `lr0 · (cos(π e / E) + 1) / 2`.
pub fn cosine_lr(lr0: f64, e: usize, epochs: usize) -> f64 {
    lr0 * ((std::f64::consts::PI * e as f64 / epochs as f64).cos() + 1.0) / 2.0
}

/// The frame order of epoch `e`: a permutation drawn from the seed.
fn epoch_order(n: usize, seed: u64, e: usize) -> Vec<usize> {
    let mut rng = stream(seed, e as u64, 0, purpose::ORDER);
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, rng.below(i + 1));
    }
    v
}

/// Summary of a finished (or stopped) run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub first_loss: Option<f32>,
    pub last_loss: Option<f32>,
    pub seconds: f64,
}

/// (scene index, frame index) of every training frame.
pub type FrameList = Vec<(usize, usize)>;

/// The scenes of a split in every dataset folder, and every (scene, frame) pair of them.
pub fn load_split(
    data: &[PathBuf],
    split: &str,
    max_frames: Option<usize>,
) -> Result<(Vec<SceneRecord>, FrameList)> {
    let mut scenes = Vec::new();
    let mut frames = Vec::new();
    for dir in data {
        for id in split_scenes(dir, split)? {
            let rec =
                read_scene(dir, id).with_context(|| format!("{}: scene {id}", dir.display()))?;
            let si = scenes.len();
            frames.extend((0..rec.frames.len()).map(|f| (si, f)));
            scenes.push(rec);
        }
    }
    if let Some(m) = max_frames {
        frames.truncate(m);
    }
    if frames.is_empty() {
        bail!("{}: split `{split}` has no frames", data_label(data));
    }
    Ok((scenes, frames))
}

/// The dataset folders as one string (logs, checkpoints).
fn data_label(data: &[PathBuf]) -> String {
    let v: Vec<String> = data.iter().map(|d| d.display().to_string()).collect();
    v.join(",")
}

/// Every op of a step allocates its output and the step frees them all; glibc would return
/// the large blocks to the OS and fault them in again, zeroed, next step (page faults were a
/// quarter of a step's time). Keep freed memory in the heap instead.
fn keep_freed_memory() {
    // SAFETY: mallopt only changes allocator parameters; called before the training threads.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

pub fn run(a: Args) -> Result<RunSummary> {
    keep_freed_memory();
    let (preset, cfg) = arch_of(a.preset);
    if a.batch == 0 || a.epochs == 0 {
        bail!("--batch and --epochs must be at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (scenes, frames) = load_split(&a.data, &a.split, a.max_frames)?;
    let per_epoch = (frames.len() / a.batch).max(1);
    let total = (per_epoch * a.epochs) as u64;
    let end = a.max_steps.map_or(total, |m| m.min(total));
    let ckpt = a.out.join(CHECKPOINT);
    let log_path = a.out.join("log.jsonl");

    let (net, mut opt, mut meta) = if a.resume && ckpt.exists() {
        let (net, opt, meta) = checkpoint::load(&ckpt, a.lr)?;
        if meta.arch != cfg
            || meta.seed != a.seed
            || meta.batch != a.batch
            || meta.frames != frames.len()
        {
            bail!(
                "{}: the checkpoint is of another run (preset, seed, batch or training frames \
                 differ); resume with the same arguments or use a new --out",
                ckpt.display()
            );
        }
        (net, opt, meta)
    } else {
        if a.resume {
            eprintln!("no checkpoint in {}: starting afresh", a.out.display());
        }
        let (net, init) = match &a.init {
            Some(path) if !checkpoint::is_checkpoint(path)? => {
                let (net, init) = checkpoint::init_from_model(path, &cfg)?;
                (net, Some(init))
            }
            Some(path) => {
                let (net, _, from) = checkpoint::load(path, a.lr)?;
                if from.arch != cfg {
                    bail!(
                        "{}: --init checkpoint is of preset `{}`, not `{preset}`",
                        path.display(),
                        from.preset
                    );
                }
                let init = checkpoint::InitFrom {
                    checkpoint: path.display().to_string(),
                    steps: from.step,
                    data: from.data,
                    train_seconds: from.train_seconds,
                };
                (net, Some(init))
            }
            None => (Net::new(&cfg, a.seed)?, None),
        };
        let opt = Adam::new(net.trainable(), a.lr)?;
        let meta = Meta {
            preset: preset.into(),
            arch: cfg.clone(),
            step: 0,
            seed: a.seed,
            batch: a.batch,
            epochs: a.epochs,
            frames: frames.len(),
            data: data_label(&a.data),
            train_seconds: 0.0,
            init,
        };
        (net, opt, meta)
    };
    meta.epochs = a.epochs;

    // The log keeps the steps up to the checkpoint (a stopped run may have logged further).
    let mut history: Vec<serde_json::Value> = match std::fs::read_to_string(&log_path) {
        Ok(s) if a.resume => s
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v["step"].as_u64().is_some_and(|s| s < meta.step))
            .collect(),
        _ => Vec::new(),
    };
    let mut log = std::fs::File::create(&log_path)?;
    for v in &history {
        writeln!(log, "{v}")?;
    }

    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(end)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps, {per_sec}, {eta} left  {msg}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    bar.set_position(meta.step);
    let mut vox = Voxelizing::new(&cfg);
    let mut fps = Fps::new(cfg.num_points);
    let mut order: Option<(usize, Vec<usize>)> = None;
    let started = Instant::now();
    let base_seconds = meta.train_seconds;
    let mut last_ckpt = Instant::now();
    let first_step = meta.step;
    while meta.step < end {
        let step = meta.step;
        let epoch = (step / per_epoch as u64) as usize;
        let pos = (step % per_epoch as u64) as usize;
        if order.as_ref().map(|o| o.0) != Some(epoch) {
            order = Some((epoch, epoch_order(frames.len(), a.seed, epoch)));
        }
        let ord = &order.as_ref().expect("set above").1;
        opt.lr = cosine_lr(a.lr, epoch, a.epochs);

        let mut times = StepTimes::default();
        let t0 = Instant::now();
        let samples = (0..a.batch)
            .map(|k| {
                let (s, f) = frames[ord[(pos * a.batch + k) % frames.len()]];
                load_sample(&scenes, s, f, &cfg, true, a.seed, step, k as u64)
            })
            .collect::<Result<Vec<_>>>()?;
        let v = vox.run(&samples)?;
        times.load = t0.elapsed();
        let t1 = Instant::now();
        let fwd = forward_train(&net, &scenes, &samples, &v, &mut fps, a.seed, step)?;
        times.assign = fwd.assign;
        times.forward = t1.elapsed().saturating_sub(fwd.assign);
        let t2 = Instant::now();
        let grads = fwd.terms.total.backward()?;
        times.backward = t2.elapsed();
        let t3 = Instant::now();
        opt.step(&grads)?;
        times.optimizer = t3.elapsed();
        drop(grads);

        let tm = &fwd.terms;
        let total_loss = tm.total.to_scalar::<f32>()?;
        if !total_loss.is_finite() {
            bail!("step {step}: the loss is {total_loss}; stopping (last checkpoint kept)");
        }
        let ms = |d: Duration| (d.as_secs_f64() * 1e4).round() / 10.0;
        let line = serde_json::json!({
            "step": step, "epoch": epoch, "lr": opt.lr,
            "loss": total_loss, "objectness": tm.objectness, "graspness": tm.graspness,
            "view": tm.view, "angle": tm.angle, "depth": tm.depth, "score": tm.score,
            "width": tm.width, "valid_seeds": fwd.seeds_valid, "seeds": fwd.seeds,
            "voxels": v.maps.rows[0], "accuracy": fwd.accuracy,
            "ms": {"load": ms(times.load), "assign": ms(times.assign), "forward": ms(times.forward),
                   "backward": ms(times.backward), "optimizer": ms(times.optimizer)},
        });
        writeln!(log, "{line}")?;
        history.push(line);
        meta.step += 1;
        meta.train_seconds = base_seconds + started.elapsed().as_secs_f64();
        bar.set_message(format!(
            "loss {total_loss:.3} (obj {:.3} g {:.4} view {:.4} a {:.2} d {:.2} s {:.2} w {:.3}) ep {epoch}",
            tm.objectness, tm.graspness, tm.view, tm.angle, tm.depth, tm.score, tm.width
        ));
        bar.inc(1);

        let epoch_done = meta.step % per_epoch as u64 == 0;
        if epoch_done
            || meta.step == end
            || last_ckpt.elapsed() >= Duration::from_secs(a.checkpoint_secs)
        {
            checkpoint::save(&ckpt, &net, &opt, &meta)?;
            last_ckpt = Instant::now();
            log.flush()?;
        }
        if epoch_done || meta.step == end {
            draw_curve(&a.out.join("loss.png"), &history, per_epoch)?;
        }
    }
    bar.finish();
    let loss_at = |i: usize| {
        history
            .get(i)
            .and_then(|v| v["loss"].as_f64())
            .map(|x| x as f32)
    };
    Ok(RunSummary {
        steps: meta.step - first_step,
        first_loss: loss_at(0),
        last_loss: history.len().checked_sub(1).and_then(loss_at),
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn draw_curve(path: &Path, history: &[serde_json::Value], per_epoch: usize) -> Result<()> {
    let get = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN) as f32;
    let series: Vec<Vec<f32>> = vec![
        history.iter().map(|v| get(v, "loss")).collect(),
        history.iter().map(|v| 100.0 * get(v, "view")).collect(),
        history.iter().map(|v| 10.0 * get(v, "graspness")).collect(),
        history.iter().map(|v| get(v, "objectness")).collect(),
        history
            .iter()
            .map(|v| get(v, "angle") + get(v, "depth") + get(v, "score"))
            .collect(),
        history.iter().map(|v| 10.0 * get(v, "width")).collect(),
    ];
    let epochs: Vec<usize> = (0..history.len()).step_by(per_epoch).collect();
    plot::draw(path, &series, &epochs)
}

/// `exporter train` as a command: runs and prints the summary.
pub fn command(a: Args) -> Result<()> {
    let s = run(a)?;
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}
