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

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::prelude::*;

use crate::grasp::GRASP_LEN;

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
/// unique prefix each so that parallel runs never meet).
pub fn config() -> anyhow::Result<Config> {
    config_with_prefix(std::env::var("ECONGRASP_IPC_PREFIX").ok().as_deref())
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
    Ok(node)
}

/// Quality of service shared by every publish-subscribe service here: a small buffer that
/// overwrites the oldest sample (the consumer always wants the newest frame; a dead or slow
/// subscriber never blocks a publisher).
pub fn open_pubsub<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow::anyhow!("service name {name:?}: {e:?}"))?;
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .max_publishers(4)
        .max_subscribers(8)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("opening service {name:?}: {e:?}"))
}

/// The event service that wakes the subscribers of `name`.
pub fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow::anyhow!("service name {name:?}: {e:?}"))?;
    node.service_builder(&service_name)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("opening event service {name:?}: {e:?}"))
}

/// Returns true when SIGINT or SIGTERM was received (checked without sleeping). The request is
/// consumed: the caller must act on a `true`.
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

/// Percentile (0..=100) of sorted values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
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

    #[test]
    fn percentiles() {
        let v: Vec<f64> = (0..=100).map(|i| i as f64).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
    }
}
