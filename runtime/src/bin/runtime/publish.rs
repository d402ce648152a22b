//! `runtime publish`: a camera stand-in that replays point-cloud or depth files as iceoryx2
//! frames at a fixed rate.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use econgrasp_runtime::input::{self, DepthParams, Intrinsics};
use econgrasp_runtime::ipc::{self, DepthFrame, PointCloudFrame};
use iceoryx2::service::port_factory::PortFactory as _;

#[derive(clap::Args)]
pub struct Args {
    /// A file (PLY, NPY, or depth PNG with --intrinsics) or a folder of them (sorted by name).
    #[arg(long)]
    input: PathBuf,
    /// Base service name: publishes NAME/cloud (clouds) or NAME/depth (depth PNGs).
    #[arg(long)]
    service: String,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Frames to send (cycling through the files); default: each file once.
    #[arg(long)]
    count: Option<u64>,
    /// Intrinsics fx,fy,cx,cy of depth PNGs.
    #[arg(long)]
    intrinsics: Option<Intrinsics>,
    /// Depth units per metre of depth PNGs.
    #[arg(long, default_value_t = 1000.0)]
    depth_scale: f32,
    /// Send depth PNGs as depth frames (default: convert them to clouds).
    #[arg(long)]
    as_depth: bool,
    /// Frame id written into each frame.
    #[arg(long, default_value = "camera")]
    frame_id: String,
    /// Seconds to wait for a subscriber before sending the first frame.
    #[arg(long, default_value_t = 5.0)]
    wait_subscriber: f64,
    /// Seconds to stay connected after the last frame, so that a subscriber still receives it
    /// (a departing publisher takes its unread samples with it).
    #[arg(long, default_value_t = 1.0)]
    linger: f64,
}

enum Item {
    Cloud(Vec<[f32; 3]>),
    Depth {
        pixels: Vec<u16>,
        width: usize,
        height: usize,
    },
}

fn load(path: &Path, a: &Args) -> Result<Item> {
    let is_png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if is_png && a.as_depth {
        let img = input::read_depth_png(path)?;
        let (pixels, width, height) = (img.data, img.width, img.height);
        if width > ipc::MAX_DEPTH_WIDTH || height > ipc::MAX_DEPTH_HEIGHT {
            bail!(
                "{}: {width}x{height} is larger than a depth frame (1280x720)",
                path.display()
            );
        }
        return Ok(Item::Depth {
            pixels,
            width,
            height,
        });
    }
    let depth = a.intrinsics.map(|k| DepthParams {
        intrinsics: k,
        depth_scale: a.depth_scale,
        mask: None,
    });
    let cloud = input::read_points(path, depth.as_ref())?;
    if cloud.len() > ipc::MAX_CLOUD_POINTS {
        bail!(
            "{}: {} points, a cloud frame holds at most {}",
            path.display(),
            cloud.len(),
            ipc::MAX_CLOUD_POINTS
        );
    }
    Ok(Item::Cloud(cloud))
}

pub fn run(a: Args) -> Result<()> {
    if a.as_depth && a.intrinsics.is_none() {
        bail!("--as-depth needs --intrinsics fx,fy,cx,cy");
    }
    if !(a.rate.is_finite() && a.rate > 0.0) {
        bail!("--rate must be positive");
    }
    let files: Vec<PathBuf> = if a.input.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&a.input)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        v.sort();
        v
    } else {
        vec![a.input.clone()]
    };
    let items: Vec<Item> = files
        .iter()
        .map(|p| load(p, &a).with_context(|| format!("reading {}", p.display())))
        .collect::<Result<_>>()?;
    if items.is_empty() {
        bail!("no input files in {}", a.input.display());
    }

    let node = ipc::node()?;
    let name = if a.as_depth {
        ipc::depth_service(&a.service)
    } else {
        ipc::cloud_service(&a.service)
    };
    let notifier = ipc::open_event(&node, &name)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;
    let count = a.count.unwrap_or(items.len() as u64);
    let period = Duration::from_secs_f64(1.0 / a.rate);
    let id = ipc::frame_id(&a.frame_id);

    macro_rules! send_all {
        ($ty:ty, $fill:expr) => {{
            let service = ipc::open_pubsub::<$ty>(&node, &name)?;
            let publisher = service
                .publisher_builder()
                .max_loaned_samples(2)
                .create()
                .map_err(|e| anyhow::anyhow!("publisher: {e:?}"))?;
            // Samples sent before a subscriber connects are lost (no history): wait for one.
            let deadline = Instant::now() + Duration::from_secs_f64(a.wait_subscriber);
            while service.dynamic_config().number_of_subscribers() == 0 && Instant::now() < deadline
            {
                if ipc::termination_requested(&node) {
                    return Ok(());
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let start = Instant::now();
            let mut sent = 0u64;
            for seq in 0..count {
                let item = &items[(seq % items.len() as u64) as usize];
                let mut sample = publisher
                    .loan_uninit()
                    .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
                // SAFETY: `$fill` writes every field of the payload before assume_init.
                let sample = unsafe {
                    let p = sample.payload_mut().as_mut_ptr();
                    $fill(p, item, seq);
                    sample.assume_init()
                };
                sample.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
                notifier
                    .notify()
                    .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
                sent += 1;
                if ipc::termination_requested(&node) {
                    break;
                }
                let next = start + period.mul_f64((seq + 1) as f64);
                if let Some(wait) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
            }
            let linger_until = Instant::now() + Duration::from_secs_f64(a.linger.max(0.0));
            while Instant::now() < linger_until && !ipc::termination_requested(&node) {
                std::thread::sleep(Duration::from_millis(10));
            }
            eprintln!("published {sent} frames on {name}");
        }};
    }

    if a.as_depth {
        let intr = a.intrinsics.expect("checked above");
        send_all!(DepthFrame, |p: *mut DepthFrame, item: &Item, seq: u64| {
            let Item::Depth {
                pixels,
                width,
                height,
            } = item
            else {
                unreachable!("depth items only")
            };
            (*p).seq = seq;
            (*p).frame_id = id;
            (*p).fx = intr.fx;
            (*p).fy = intr.fy;
            (*p).cx = intr.cx;
            (*p).cy = intr.cy;
            (*p).depth_scale = a.depth_scale;
            (*p).width = *width as u32;
            (*p).height = *height as u32;
            (*p)._pad = 0;
            let dst = &mut (*p).pixels;
            dst[..pixels.len()].copy_from_slice(pixels);
            dst[pixels.len()..].fill(0);
            (*p).stamp_ns = ipc::now_ns();
        });
    } else {
        send_all!(
            PointCloudFrame,
            |p: *mut PointCloudFrame, item: &Item, seq: u64| {
                let Item::Cloud(points) = item else {
                    unreachable!("cloud items only")
                };
                (*p).seq = seq;
                (*p).frame_id = id;
                (*p).count = points.len() as u32;
                (*p)._pad = 0;
                // Only `count` points are written: a reader must not look past them, and clearing the
                // rest (1.5 MiB) every frame would cost more than the copy. The bytes there are
                // shared memory the OS handed out zero-filled, or earlier frames' points.
                (*p).points
                    .as_mut_ptr()
                    .copy_from_nonoverlapping(points.as_ptr(), points.len());
                (*p).stamp_ns = ipc::now_ns();
            }
        );
    }
    Ok(())
}
