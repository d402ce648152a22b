//! `runtime serve`: subscribe to camera frames over iceoryx2, detect, publish grasp frames.
//!
//! One input frame at a time, always the newest (older ones that arrived meanwhile are counted
//! as skipped). Woken by events; once the camera's period is known, also a spin of at most
//! `--spin-us` around the next frame's expected arrival (`ipc::Waiter`). Every buffer is
//! allocated at start-up: the engine's, the depth-to-points buffer, the workspace mask
//! (`--workspace-mask`, read once; a depth frame of another size is refused) and the
//! shared-memory samples themselves.
//!
//! Our code in the loop allocates nothing per frame: waiting, receiving, validating (a refused
//! frame is described by [`Refusal`], not a `String`), detecting into the engine's arena and
//! writing grasps in place in the loaned sample. iceoryx2 0.10 does allocate inside its calls:
//! counted with an `LD_PRELOAD` malloc counter, about 50 per served frame (`loan_uninit` boxes
//! an `Rc` per sample; path strings are formatted) and about 1,000 per second when idle (the
//! 100 ms wake-ups and the once-a-second dead-node cleanup); see benches/README.md.
//!
//! A camera or controller that crashes leaves its ports in the services; the cleanup frees them,
//! so a restarted one reconnects (the services themselves live as long as any node uses them).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::flags::{DetectFlags, MaskFlags};
use anyhow::{bail, Context, Result};
use econgrasp_runtime::engine::{Capacities, Engine};
use econgrasp_runtime::grasp::GRASP_LEN;
use econgrasp_runtime::input::{self, Intrinsics};
use econgrasp_runtime::ipc::validate::{validate_cloud, validate_depth, Refusal};
use econgrasp_runtime::ipc::{
    self, DepthFrame, GraspFrame, InputKind, PointCloudFrame, Wake, MAX_FRAME_GRASPS,
};
use econgrasp_runtime::memory_lock;
use econgrasp_runtime::model_format::Model;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (safetensors written by `exporter init` or training).
    #[arg(long)]
    model: PathBuf,
    /// Base service name: reads NAME/cloud or NAME/depth, publishes NAME/grasps.
    #[arg(long)]
    service: String,
    /// Which input service to subscribe to.
    #[arg(long, value_enum, default_value = "cloud")]
    input: InputKind,
    /// Intrinsics fx,fy,cx,cy overriding those carried by depth frames.
    #[arg(long)]
    intrinsics: Option<Intrinsics>,
    /// With `--input depth`: frames of another size than the mask's are refused.
    #[command(flatten)]
    mask: MaskFlags,
    #[command(flatten)]
    detect: DetectFlags,
    #[command(flatten)]
    wake: ipc::WakeFlags,
    /// Lock the process's memory in RAM (mlockall) before serving, so that no frame waits for a
    /// page the kernel swapped or reclaimed; needs CAP_IPC_LOCK or `ulimit -l` above the
    /// process's size.
    #[arg(long)]
    lock_memory: bool,
    /// Stop after this many frames (default: serve until SIGINT/SIGTERM).
    #[arg(long)]
    max_frames: Option<u64>,
}

/// Counters reported in every grasp frame and at shutdown.
#[derive(Default)]
struct Stats {
    frames: u64,
    published: u64,
    skipped: u64,
    rejected: u64,
    last_source_seq: Option<u64>,
}

pub fn run(a: Args) -> Result<()> {
    let mask = a.mask.read()?;
    if let Some(m) = &mask {
        if a.input != InputKind::Depth {
            bail!("--workspace-mask applies to depth frames: serve them with --input depth");
        }
        if m.width > ipc::MAX_DEPTH_WIDTH || m.height > ipc::MAX_DEPTH_HEIGHT {
            bail!(
                "the workspace mask is {}x{}, larger than any depth frame ({}x{})",
                m.width,
                m.height,
                ipc::MAX_DEPTH_WIDTH,
                ipc::MAX_DEPTH_HEIGHT
            );
        }
    }
    let model = Model::load(&a.model).with_context(|| format!("loading {}", a.model.display()))?;
    let mut opts = a.detect.options();
    // A grasp frame holds at most MAX_FRAME_GRASPS.
    opts.top_k = opts.top_k.min(MAX_FRAME_GRASPS);
    let mut engine = Engine::new(&model, Capacities::for_model(&model), opts)?;
    let mut depth_points = vec![[0f32; 3]; ipc::MAX_DEPTH_PIXELS];

    let node = ipc::node()?;
    let input_name = match a.input {
        InputKind::Cloud => ipc::cloud_service(&a.service),
        InputKind::Depth => ipc::depth_service(&a.service),
    };
    let input_event = ipc::open_event(&node, &input_name)?;
    let listener = input_event
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("listener: {e:?}"))?;
    let grasp_name = ipc::grasp_service(&a.service);
    let grasp_service = ipc::open_pubsub::<GraspFrame>(&node, &grasp_name)?;
    let publisher = grasp_service
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .map_err(|e| anyhow::anyhow!("publisher: {e:?}"))?;
    let notifier = ipc::open_event(&node, &grasp_name)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;

    let cloud_sub = match a.input {
        InputKind::Cloud => Some(
            ipc::open_pubsub::<PointCloudFrame>(&node, &input_name)?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("subscriber: {e:?}"))?,
        ),
        InputKind::Depth => None,
    };
    let depth_sub = match a.input {
        InputKind::Depth => Some(
            ipc::open_pubsub::<DepthFrame>(&node, &input_name)?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("subscriber: {e:?}"))?,
        ),
        InputKind::Cloud => None,
    };
    if a.lock_memory {
        // After the engine, the ports and their shared-memory samples exist: all of it is
        // faulted in and locked now, the pool's threads when they start.
        memory_lock::lock_all()?;
    }
    eprintln!("serving {input_name} -> {grasp_name}");

    let (mut waiter, _qos) = a.wake.start(&listener)?;
    let has_input = || {
        cloud_sub
            .as_ref()
            .map(|s| s.has_samples())
            .or_else(|| depth_sub.as_ref().map(|s| s.has_samples()))
            .is_some_and(|r| r.unwrap_or(false))
    };
    let mut stats = Stats::default();
    let mut last_cleanup = Instant::now();
    loop {
        if last_cleanup.elapsed() > Duration::from_secs(1) {
            // A crashed camera or controller leaves its ports behind; free them so that a restarted
            // one can connect (and so that dead subscribers do not fill `max_subscribers`). Done
            // here, after the last frame was answered, rather than between a wake-up and its frame.
            node.try_cleanup_dead_nodes();
            last_cleanup = Instant::now();
        }
        // Sleep until a camera frame is announced (spinning briefly around its expected arrival);
        // wake regularly for signals and housekeeping.
        if waiter.wait(&node, &listener, Duration::from_millis(100), has_input)? == Wake::Terminate
        {
            break;
        }

        let t0 = Instant::now();
        let handled = if let Some(sub) = &cloud_sub {
            let Some(sample) = newest(|| sub.receive(), &mut stats)? else {
                continue;
            };
            let f: &PointCloudFrame = sample.payload();
            let verdict =
                validate_cloud(f).and_then(|pts| engine.detect(pts).map_err(Refusal::Detect));
            publish(
                &publisher, &notifier, &mut stats, f.seq, f.stamp_ns, t0, verdict,
            )?
        } else if let Some(sub) = &depth_sub {
            let Some(sample) = newest(|| sub.receive(), &mut stats)? else {
                continue;
            };
            let f: &DepthFrame = sample.payload();
            let verdict = validate_depth(f, a.intrinsics, mask.as_ref()).and_then(|v| {
                let n = input::depth_to_points_into(
                    &f.pixels[..v.width * v.height],
                    v.width,
                    v.height,
                    &v.intrinsics,
                    f.depth_scale,
                    v.mask,
                    &mut depth_points,
                );
                engine.detect(&depth_points[..n]).map_err(Refusal::Detect)
            });
            publish(
                &publisher, &notifier, &mut stats, f.seq, f.stamp_ns, t0, verdict,
            )?
        } else {
            unreachable!("one input subscriber exists")
        };
        if handled {
            stats.frames += 1;
            if a.max_frames.is_some_and(|m| stats.frames >= m) {
                break;
            }
        }
    }
    eprintln!(
        "served {} frames, skipped {}, rejected {}; spun {:.1} ms for {} of {} frames caught spinning",
        stats.frames,
        stats.skipped,
        stats.rejected,
        waiter.spun.as_secs_f64() * 1e3,
        waiter.hits,
        waiter.spins
    );
    Ok(())
}

/// Drains the subscriber and returns only the newest sample; counts sequence gaps as skipped.
fn newest<S: SeqStamped, E: std::fmt::Debug>(
    mut receive: impl FnMut() -> Result<Option<S>, E>,
    stats: &mut Stats,
) -> Result<Option<S>> {
    let mut last = None;
    while let Some(s) = receive().map_err(|e| anyhow::anyhow!("receiving: {e:?}"))? {
        last = Some(s);
    }
    if let Some(s) = &last {
        let seq = s.seq();
        if let Some(prev) = stats.last_source_seq {
            stats.skipped += seq.saturating_sub(prev + 1);
        }
        stats.last_source_seq = Some(seq);
    }
    Ok(last)
}

trait SeqStamped {
    fn seq(&self) -> u64;
}
impl SeqStamped for iceoryx2::sample::Sample<iceoryx2::service::ipc::Service, PointCloudFrame, ()> {
    fn seq(&self) -> u64 {
        self.payload().seq
    }
}
impl SeqStamped for iceoryx2::sample::Sample<iceoryx2::service::ipc::Service, DepthFrame, ()> {
    fn seq(&self) -> u64 {
        self.payload().seq
    }
}

/// Publishes the grasps (or an empty refused frame) in place in shared memory.
fn publish(
    publisher: &iceoryx2::port::publisher::Publisher<
        iceoryx2::service::ipc::Service,
        GraspFrame,
        (),
    >,
    notifier: &iceoryx2::port::notifier::Notifier<iceoryx2::service::ipc::Service>,
    stats: &mut Stats,
    source_seq: u64,
    source_stamp_ns: u64,
    t0: Instant,
    verdict: Result<&[econgrasp_runtime::grasp::Grasp], Refusal>,
) -> Result<bool> {
    let (grasps, status) = match verdict {
        Ok(g) => (g, ipc::STATUS_OK),
        Err(msg) => {
            stats.rejected += 1;
            eprintln!("refused {msg} (refused so far: {})", stats.rejected);
            (&[][..], ipc::STATUS_REFUSED)
        }
    };
    let compute_ns = t0.elapsed().as_nanos() as u64;
    let mut sample = publisher
        .loan_uninit()
        .map_err(|e| anyhow::anyhow!("loaning a grasp sample: {e:?}"))?;
    let n = grasps.len().min(MAX_FRAME_GRASPS);
    // SAFETY: every field (and every grasp row, zeros past `count`) is written before assume_init.
    let sample = unsafe {
        let p = sample.payload_mut().as_mut_ptr();
        (*p).seq = stats.published;
        (*p).source_seq = source_seq;
        (*p).source_stamp_ns = source_stamp_ns;
        (*p).compute_ns = compute_ns;
        (*p).count = n as u32;
        (*p).skipped = stats.skipped as u32;
        (*p).rejected = stats.rejected as u32;
        (*p).status = status;
        for (i, row) in (*p).grasps.iter_mut().enumerate() {
            *row = if i < n {
                grasps[i].as_array()
            } else {
                [0.0; GRASP_LEN]
            };
        }
        (*p).publish_stamp_ns = ipc::now_ns();
        sample.assume_init()
    };
    sample
        .send()
        .map_err(|e| anyhow::anyhow!("sending grasps: {e:?}"))?;
    notifier
        .notify()
        .map_err(|e| anyhow::anyhow!("notifying: {e:?}"))?;
    stats.published += 1;
    Ok(status == ipc::STATUS_OK)
}
