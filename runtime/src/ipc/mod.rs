//! Shared-memory messages between the camera, `runtime serve` and the controller (iceoryx2 0.10,
//! publish-subscribe plus an event service of the same name for wake-ups; no daemon).
//!
//! Services for a base name `NAME` (`--service NAME`):
//! - `NAME/cloud`  [`PointCloudFrame`] (camera → runtime)
//! - `NAME/depth`  [`DepthFrame`] (camera → runtime)
//! - `NAME/grasps` [`GraspFrame`] (runtime → controller)
//!
//! Every payload is `#[repr(C)]`, fixed size (array plus count) and versioned by its
//! `#[type_name]`: opening a service with another version fails instead of misreading bytes.
//! Only processes of the user that created a service can reach it; a service that another user
//! could have planted or could write is refused when it is opened ([`access`]).
//!
//! ## Byte layout of a grasp frame (for C, C++ or Python clients)
//! Little-endian, no padding, 17,464 bytes:
//!
//! | offset | type | field |
//! |---|---|---|
//! | 0 | u64 | `seq`: grasp frame number (0, 1, …) |
//! | 8 | u64 | `source_seq`: `seq` of the input frame it answers |
//! | 16 | u64 | `source_stamp_ns`: the input frame's `stamp_ns` |
//! | 24 | u64 | `publish_stamp_ns`: when the runtime published this frame (ns since the Unix epoch) |
//! | 32 | u64 | `compute_ns`: time spent in detection |
//! | 40 | u32 | `count`: valid grasps (≤ 256) |
//! | 44 | u32 | `skipped`: input frames skipped so far (newer ones arrived first) |
//! | 48 | u32 | `rejected`: malformed input frames refused so far |
//! | 52 | u32 | `status`: 0 ok, 1 the input frame was refused (count is 0) |
//! | 56 | f32 × 17 × 256 | `grasps`: rows in GraspNet order (score, width, height, depth, rotation 3×3 row-major, translation 3, object id), best first |
//!
//! In Python: `np.frombuffer(buf, np.float32, count * 17, offset=56).reshape(count, 17)` is the
//! same array `runtime detect --out grasps.npy` writes and graspnetAPI's `GraspGroup` loads.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::prelude::*;
use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
use iceoryx2_bb_posix::file_descriptor_set::{
    FileDescriptorSet, FileDescriptorSetWaitError, FileEvent,
};

use crate::grasp::GRASP_LEN;

pub mod access;
pub mod validate;

/// Most points in one cloud frame (1.5 MiB of xyz).
pub const MAX_CLOUD_POINTS: usize = 131_072;
/// Largest depth image (Kinect / RealSense in GraspNet: 1280×720).
pub const MAX_DEPTH_WIDTH: usize = 1280;
pub const MAX_DEPTH_HEIGHT: usize = 720;
pub const MAX_DEPTH_PIXELS: usize = MAX_DEPTH_WIDTH * MAX_DEPTH_HEIGHT;
/// Most grasps in one grasp frame.
pub const MAX_FRAME_GRASPS: usize = 256;

/// Frame id bytes (UTF-8, zero padded), like a ROS `frame_id`.
pub type FrameId = [u8; 32];

/// A point cloud in the camera frame, metres.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("econgrasp::PointCloudFrame/v1")]
#[repr(C)]
pub struct PointCloudFrame {
    pub seq: u64,
    /// Capture time, ns since the Unix epoch.
    pub stamp_ns: u64,
    pub frame_id: FrameId,
    pub count: u32,
    pub _pad: u32,
    /// The first `count` are valid; the bytes after them are unspecified (publishers need not
    /// clear 1.5 MiB per frame) and must not be read.
    pub points: [[f32; 3]; MAX_CLOUD_POINTS],
}

/// A depth image with its pinhole intrinsics.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("econgrasp::DepthFrame/v1")]
#[repr(C)]
pub struct DepthFrame {
    pub seq: u64,
    pub stamp_ns: u64,
    pub frame_id: FrameId,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Depth units per metre (1000 for millimetres).
    pub depth_scale: f32,
    pub width: u32,
    pub height: u32,
    pub _pad: u32,
    /// Row-major, `width × height` valid; 0 = no measurement.
    pub pixels: [u16; MAX_DEPTH_PIXELS],
}

/// Grasps found in one input frame (layout in the module doc).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("econgrasp::GraspFrame/v1")]
#[repr(C)]
pub struct GraspFrame {
    pub seq: u64,
    pub source_seq: u64,
    pub source_stamp_ns: u64,
    pub publish_stamp_ns: u64,
    pub compute_ns: u64,
    pub count: u32,
    pub skipped: u32,
    pub rejected: u32,
    pub status: u32,
    pub grasps: [[f32; GRASP_LEN]; MAX_FRAME_GRASPS],
}

const _: () = {
    assert!(std::mem::offset_of!(GraspFrame, grasps) == 56);
    assert!(std::mem::size_of::<GraspFrame>() == 56 + 17 * 4 * MAX_FRAME_GRASPS);
};

/// `GraspFrame::status` values.
pub const STATUS_OK: u32 = 0;
pub const STATUS_REFUSED: u32 = 1;

/// Wall-clock nanoseconds since the Unix epoch (comparable across processes on one machine).
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Age of a stamp, saturating at zero.
pub fn age(stamp_ns: u64) -> Duration {
    Duration::from_nanos(now_ns().saturating_sub(stamp_ns))
}

/// Writes `s` into a frame id (truncated to 32 bytes).
pub fn frame_id(s: &str) -> FrameId {
    let mut id = [0u8; 32];
    let n = s.len().min(32);
    id[..n].copy_from_slice(&s.as_bytes()[..n]);
    id
}

/// Reads a frame id back as text.
pub fn frame_id_str(id: &FrameId) -> &str {
    let n = id.iter().position(|&b| b == 0).unwrap_or(id.len());
    std::str::from_utf8(&id[..n]).unwrap_or("")
}

/// Which input the runtime subscribes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InputKind {
    Cloud,
    Depth,
}

/// Service names for a base name.
pub fn cloud_service(base: &str) -> String {
    format!("{base}/cloud")
}
pub fn depth_service(base: &str) -> String {
    format!("{base}/depth")
}
pub fn grasp_service(base: &str) -> String {
    format!("{base}/grasps")
}

/// The iceoryx2 configuration: `ECONGRASP_IPC_PREFIX` isolates a set of processes (tests use a
/// unique prefix each so that parallel runs never meet); `ECONGRASP_IPC_ROOT` moves iceoryx2's
/// folder (default `/tmp/iceoryx2/`), e.g. into one only the serving user can enter
/// (README.md, "Who can reach the services"). iceoryx2's own config file is not read.
pub fn config() -> anyhow::Result<Config> {
    let mut config = config_with_prefix(std::env::var("ECONGRASP_IPC_PREFIX").ok().as_deref())?;
    if let Ok(root) = std::env::var("ECONGRASP_IPC_ROOT") {
        let dir = if root.ends_with('/') {
            root
        } else {
            format!("{root}/")
        };
        let path = Path::new(dir.as_bytes())
            .map_err(|e| anyhow::anyhow!("bad ECONGRASP_IPC_ROOT {dir:?}: {e:?}"))?;
        config.global.set_root_path(&path);
    }
    Ok(config)
}

/// The iceoryx2 configuration with an explicit prefix (`None`: iceoryx2's default), for
/// processes that host several isolated sets, e.g. tests running in parallel threads.
pub fn config_with_prefix(prefix: Option<&str>) -> anyhow::Result<Config> {
    let mut config = Config::default();
    if let Some(prefix) = prefix {
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| anyhow::anyhow!("bad IPC prefix {prefix:?}: {e:?}"))?;
    }
    Ok(config)
}

/// A node with an explicit prefix; unlike [`node`] it leaves the process's signal handling alone.
pub fn node_with_prefix(prefix: &str) -> anyhow::Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .config(&config_with_prefix(Some(prefix))?)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))
}

/// Creates this process's node and installs iceoryx2's SIGINT/SIGTERM handlers at once (they
/// are otherwise installed lazily by the first check, and a signal before it would kill the
/// process without cleaning up its shared memory).
pub fn node() -> anyhow::Result<Node<ipc::Service>> {
    let config = config()?;
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))?;
    let _ = termination_requested(&node);
    // A process killed before (this one's predecessor, say) left its node and ports behind:
    // free them now, so that a restarted process never meets its dead self's ports.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

/// Quality of service shared by every publish-subscribe service here: a small buffer that
/// overwrites the oldest sample (the consumer always wants the newest frame; a dead or slow
/// subscriber never blocks a publisher). A service that another user could write is refused
/// ([`access::check`]).
pub fn open_pubsub<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow::anyhow!("service name {name:?}: {e:?}"))?;
    let service = node
        .service_builder(&service_name)
        .publish_subscribe::<T>()
        .max_publishers(4)
        .max_subscribers(8)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("opening service {name:?}: {e:?}"))?;
    access::check(node.config(), &service)?;
    Ok(service)
}

/// The event service that wakes the subscribers of `name` (checked as [`open_pubsub`]'s).
pub fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow::anyhow!("service name {name:?}: {e:?}"))?;
    let service = node
        .service_builder(&service_name)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("opening event service {name:?}: {e:?}"))?;
    access::check(node.config(), &service)?;
    Ok(service)
}

/// Returns true when SIGINT or SIGTERM was received (checked without sleeping: iceoryx2's
/// `nanosleep` returns at once for a zero duration). The request is consumed: the caller must
/// act on a `true`.
pub fn termination_requested(node: &Node<ipc::Service>) -> bool {
    node.wait(Duration::ZERO).is_err()
}

/// Why [`wait`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one notification arrived (all pending ones were drained).
    Event,
    /// `timeout` passed without one (time for housekeeping, or a publisher that never notifies).
    Timeout,
    /// SIGINT or SIGTERM: shut down.
    Terminate,
}

/// Sleeps on `listener` until a notification or `timeout` (event-driven, never busy-waiting;
/// busy-waiting on 2 cores costs 16 ms spikes). A signal interrupts the wait; SIGINT/SIGTERM
/// give [`Wake::Terminate`], any other signal a spurious [`Wake::Timeout`]. Allocates nothing.
pub fn wait(
    node: &Node<ipc::Service>,
    listener: &Listener<ipc::Service>,
    timeout: Duration,
) -> anyhow::Result<Wake> {
    let wake = match listener.timed_wait(|_| {}, timeout) {
        Ok(0) => Wake::Timeout,
        Ok(_) => Wake::Event,
        Err(ListenerWaitError::InterruptSignal) => Wake::Timeout,
        Err(e) => anyhow::bail!("waiting for notifications: {e:?}"),
    };
    Ok(if termination_requested(node) {
        Wake::Terminate
    } else {
        wake
    })
}

/// Default spin budget of a [`Waiter`] per sample (`--spin-us`): at most 2% of a core at
/// 100 Hz, 0.4% at 20 Hz.
pub const SPIN_DEFAULT: Duration = Duration::from_micros(200);

/// Waits for the next sample of a steady stream, spinning briefly around its expected arrival.
///
/// Why: on the dev VM a receiver asleep in the listener runs again 40–150 µs (p50) after the
/// sample is sent. Most of that is the wake-up itself: an IPI through the hypervisor, paid in
/// the sender's `notify`, plus getting the vCPU scheduled (a halted one when the machine is
/// idle). A receiver that is already running
/// sees the sample about 5 µs after `send` (benches/README.md, "IPC latency").
/// Spinning all the time would take one of the robot's 2 cores. Camera frames, and the grasp
/// frames answering them, come at a steady rate, so the waiter learns the period from the
/// arrivals, sleeps until just before the next one is due and polls `ready` from there for at
/// most `spin`. The sleep before the window is a `select` on the listener's socket, which both
/// ends on a notification and keeps its timeout to ~50 µs (`Listener::timed_wait`'s socket
/// timeout counts in 4 ms ticks here, CONFIG_HZ=250): a sample that comes earlier, later or at
/// an irregular rate still wakes it, as [`wait`] does. Allocates nothing per call.
pub struct Waiter {
    spin: Duration,
    last: Option<Instant>,
    /// Smoothed gap between arrivals and its mean deviation, ns (0 = not known yet).
    period_ns: f64,
    jitter_ns: f64,
    /// How late the sleep before a spin ends, smoothed, ns.
    lateness_ns: f64,
    /// Spins started, spins that caught the sample, total time spent spinning.
    pub spins: u64,
    pub hits: u64,
    pub spun: Duration,
    /// The listener's socket, for `select` with a µs timeout.
    set: FileDescriptorSet,
    /// Never sleep: poll `ready` until the timeout ([`Waiter::busy_poll`]).
    busy: bool,
}

impl Waiter {
    /// A waiter for `listener` (pass the same one to [`Waiter::wait`]); `spin` is the most time
    /// spent polling per sample, zero makes this [`wait`].
    pub fn new(spin: Duration, listener: &Listener<ipc::Service>) -> anyhow::Result<Waiter> {
        let set = FileDescriptorSet::new();
        // `select` takes descriptors below FD_SETSIZE only; past that the waiter never spins.
        // SAFETY: reads the number of a descriptor that the listener keeps open.
        let fd = unsafe { listener.file_descriptor().native_handle() };
        let spin = if fd < 1024 { spin } else { Duration::ZERO };
        if !spin.is_zero() {
            let guard = set
                .add(listener)
                .map_err(|e| anyhow::anyhow!("watching the listener's socket: {e:?}"))?;
            // The guard would detach the socket when dropped and borrows the set; the listener
            // outlives the waiter in every caller, so the socket stays attached for good.
            std::mem::forget(guard);
        }
        Ok(Waiter {
            spin,
            last: None,
            period_ns: 0.0,
            jitter_ns: 0.0,
            lateness_ns: 100_000.0,
            spins: 0,
            hits: 0,
            spun: Duration::ZERO,
            set,
            busy: false,
        })
    }

    /// Makes the waiter poll without ever sleeping (`--busy-poll`): a sample is seen within a few
    /// µs, but the process takes a whole core, so give it one of its own (`taskset`, a cpuset).
    /// The only configuration that met the 50 µs p99 target on the dev VM (benches/README.md).
    pub fn busy_poll(mut self) -> Waiter {
        self.busy = true;
        self
    }

    /// Like [`wait`]: returns [`Wake::Event`] when `ready()` (e.g. `Subscriber::has_samples`)
    /// may be true, [`Wake::Timeout`] after `timeout`, [`Wake::Terminate`] on SIGINT/SIGTERM.
    pub fn wait(
        &mut self,
        node: &Node<ipc::Service>,
        listener: &Listener<ipc::Service>,
        timeout: Duration,
        mut ready: impl FnMut() -> bool,
    ) -> anyhow::Result<Wake> {
        // Notifications of samples already taken (caught by spinning) would end the next sleep at
        // once; drop them, then look for a sample that arrived after the caller's last receive.
        drain(listener)?;
        if termination_requested(node) {
            return Ok(Wake::Terminate);
        }
        if ready() {
            return Ok(self.arrived());
        }
        let start = Instant::now();
        let end = start + timeout;
        if self.busy {
            let mut n = 0u32;
            loop {
                if ready() {
                    return Ok(self.arrived());
                }
                n = n.wrapping_add(1);
                if n & 4095 == 0 {
                    if termination_requested(node) {
                        return Ok(Wake::Terminate);
                    }
                    if Instant::now() >= end {
                        return Ok(Wake::Timeout);
                    }
                }
                std::hint::spin_loop();
            }
        }
        if let Some((from, until)) = self.window() {
            if from < end {
                if let Some(nap) = from.checked_duration_since(start) {
                    let notified = match self.set.timed_wait(nap, FileEvent::Read, |_| {}) {
                        Ok(n) => n > 0,
                        Err(FileDescriptorSetWaitError::Interrupt) => false,
                        Err(e) => anyhow::bail!("waiting on the listener's socket: {e:?}"),
                    };
                    if termination_requested(node) {
                        return Ok(Wake::Terminate);
                    }
                    if notified {
                        return Ok(self.arrived());
                    }
                    let late = Instant::now()
                        .saturating_duration_since(from)
                        .min(self.spin * 4);
                    self.lateness_ns += (late.as_nanos() as f64 - self.lateness_ns) / 8.0;
                }
                let woke = Instant::now();
                self.spins += 1;
                let stop = until.min(woke + self.spin).min(end);
                loop {
                    if ready() {
                        self.hits += 1;
                        self.spun += woke.elapsed();
                        return Ok(self.arrived());
                    }
                    if Instant::now() >= stop {
                        break;
                    }
                    std::hint::spin_loop();
                }
                self.spun += woke.elapsed();
            }
        }
        let rest = end.saturating_duration_since(Instant::now());
        match wait(node, listener, rest)? {
            Wake::Event => Ok(self.arrived()),
            w => Ok(w),
        }
    }

    /// The learnt period, its mean deviation and how late a sleep ends (µs), for reports.
    pub fn estimates_us(&self) -> (f64, f64, f64) {
        (
            self.period_ns * 1e-3,
            self.jitter_ns * 1e-3,
            self.lateness_ns * 1e-3,
        )
    }

    /// When to spin for the next sample: a window of `spin` centred on when it is due, opened
    /// earlier by how late a sleep usually ends. None until the period is known, or when it is
    /// too short for spinning to save anything.
    fn window(&self) -> Option<(Instant, Instant)> {
        let last = self.last?;
        let spin = self.spin.as_nanos() as f64;
        if spin <= 0.0 || self.period_ns < 4.0 * spin {
            return None;
        }
        let due = last + Duration::from_nanos(self.period_ns as u64);
        let from = due.checked_sub(Duration::from_nanos((spin / 2.0 + self.lateness_ns) as u64))?;
        Some((from, due + self.spin / 2))
    }

    /// Records an arrival (now) and updates the period estimate.
    fn arrived(&mut self) -> Wake {
        let now = Instant::now();
        if let Some(last) = self.last {
            let gap = now.duration_since(last).as_nanos() as f64;
            if self.period_ns <= 0.0 || gap > 3.0 * self.period_ns {
                // First gap, or a pause (restart, frames dropped): start over from this one.
                self.period_ns = gap;
                self.jitter_ns = gap / 4.0;
            } else {
                let dev = gap - self.period_ns;
                self.period_ns += dev / 8.0;
                self.jitter_ns += (dev.abs() - self.jitter_ns) / 8.0;
            }
        }
        self.last = Some(now);
        Wake::Event
    }
}

/// Drops pending notifications without waiting.
fn drain(listener: &Listener<ipc::Service>) -> anyhow::Result<()> {
    listener
        .try_wait(|_| {})
        .map(|_| ())
        .map_err(|e| anyhow::anyhow!("draining notifications: {e:?}"))
}

/// How a receiving process waits (`runtime serve`, `controller`); defined once here.
#[derive(clap::Args, Debug, Clone)]
pub struct WakeFlags {
    /// Spin at most this many µs per frame around its expected arrival ([`Waiter`]); 0 never
    /// spins.
    #[arg(long, default_value_t = SPIN_DEFAULT.as_micros() as u64)]
    pub spin_us: u64,
    /// Hold a PM QoS request for this CPU wake-up latency (µs; 0: idle CPUs poll instead of
    /// halting) while running ([`CpuWakeLatency`]; needs write access to /dev/cpu_dma_latency).
    #[arg(long)]
    pub cpu_wake_us: Option<u64>,
    /// Never sleep: poll for the next frame all the time (takes a whole core; for a process
    /// pinned to a core of its own).
    #[arg(long)]
    pub busy_poll: bool,
}

impl WakeFlags {
    /// The waiter for `listener`, and the PM QoS request to hold while serving (if asked for).
    pub fn start(
        &self,
        listener: &Listener<ipc::Service>,
    ) -> anyhow::Result<(Waiter, Option<CpuWakeLatency>)> {
        let qos = self
            .cpu_wake_us
            .map(|us| CpuWakeLatency::request(Duration::from_micros(us)))
            .transpose()?;
        let waiter = Waiter::new(Duration::from_micros(self.spin_us), listener)?;
        Ok((
            if self.busy_poll {
                waiter.busy_poll()
            } else {
                waiter
            },
            qos,
        ))
    }
}

/// A PM QoS request on `/dev/cpu_dma_latency`, held while this value lives (`--cpu-wake-us`).
///
/// Asks the kernel to keep every CPU's wake-up latency under `max`: with 0, idle CPUs poll
/// instead of entering an idle state, which saves the C-state exit on bare metal. Idle cores then
/// draw more power (on a VM the host sees the vCPU busy), but no task loses CPU time: the polling
/// idle loop yields to any task at once. On the idle dev VM it took the halted vCPU's wake-up
/// off the p50 (listener 141 → 21 µs); under load, when the vCPUs are never idle, it changes
/// nothing (benches/README.md). Needs write access to the device (root, or a udev rule); the
/// request ends when the process exits.
pub struct CpuWakeLatency {
    _request: std::fs::File,
}

impl CpuWakeLatency {
    pub fn request(max: Duration) -> anyhow::Result<CpuWakeLatency> {
        use std::io::Write;
        let path = "/dev/cpu_dma_latency";
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(|e| anyhow::anyhow!("opening {path} (needs root or a udev rule): {e}"))?;
        let us = i32::try_from(max.as_micros()).unwrap_or(i32::MAX);
        f.write_all(&us.to_ne_bytes())
            .map_err(|e| anyhow::anyhow!("writing {path}: {e}"))?;
        Ok(CpuWakeLatency { _request: f })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ids_round_trip() {
        assert_eq!(
            frame_id_str(&frame_id("camera_color_optical")),
            "camera_color_optical"
        );
        assert_eq!(frame_id_str(&frame_id(&"x".repeat(40))).len(), 32);
    }

    /// A steady 200 Hz stream: every notification wakes the waiter (none is lost or reported as a
    /// timeout), and once the period is learnt it spins around each arrival.
    #[test]
    fn waiter_wakes_for_every_sample_and_learns_to_spin() {
        use std::sync::atomic::{AtomicU64, Ordering};
        use std::sync::Arc;
        let prefix = format!("egu{}w_", std::process::id());
        let name = "econgrasp_unit/waiter";
        let node = node_with_prefix(&prefix).unwrap();
        let listener = open_event(&node, name)
            .unwrap()
            .listener_builder()
            .create()
            .unwrap();
        let sent = Arc::new(AtomicU64::new(0));
        let (n, period) = (40u64, Duration::from_millis(5));
        let sender = {
            let (sent, prefix) = (sent.clone(), prefix.clone());
            std::thread::spawn(move || {
                let node = node_with_prefix(&prefix).unwrap();
                let notifier = open_event(&node, name)
                    .unwrap()
                    .notifier_builder()
                    .create()
                    .unwrap();
                std::thread::sleep(Duration::from_millis(20));
                let start = Instant::now();
                for i in 0..n {
                    sent.fetch_add(1, Ordering::SeqCst); // the "sample", then its notification
                    notifier.notify().unwrap();
                    if let Some(w) =
                        (start + period * (i as u32 + 1)).checked_duration_since(Instant::now())
                    {
                        std::thread::sleep(w);
                    }
                }
            })
        };
        let mut waiter = Waiter::new(Duration::from_micros(500), &listener).unwrap();
        let mut seen = 0;
        let deadline = Instant::now() + Duration::from_secs(20);
        while seen < n && Instant::now() < deadline {
            let wake = waiter
                .wait(&node, &listener, Duration::from_secs(2), || {
                    sent.load(Ordering::SeqCst) > seen
                })
                .unwrap();
            assert_ne!(wake, Wake::Terminate);
            seen = sent.load(Ordering::SeqCst);
        }
        sender.join().unwrap();
        assert_eq!(seen, n, "samples not seen");
        assert!(waiter.spins > 0, "never spun");
        let (p, _, _) = waiter.estimates_us();
        assert!(p > 1000.0 && p < 100_000.0, "period {p} µs");
        drop((listener, node));
        for e in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
