//! `controller`: the reference motion-controller side. Subscribes to grasp frames from
//! `runtime serve`, picks the best grasp, transforms it from the camera frame into the robot base
//! frame with a hand-eye calibration, and reports a silent or stale runtime.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use econgrasp_runtime::grasp::{Grasp, GRASP_LEN};
use econgrasp_runtime::ipc::{self, GraspFrame, Wake};
use econgrasp_runtime::{bench, output};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

#[derive(Parser)]
#[command(
    name = "controller",
    version,
    about = "Receive grasps from `runtime serve` and turn the best into a robot-frame command"
)]
struct Args {
    /// Base service name (subscribes to NAME/grasps).
    #[arg(long)]
    service: String,
    /// Camera pose in the robot base frame (JSON: {"translation":[x,y,z], "rotation":[[3x3 row-major]]}
    /// or {"translation":..., "quaternion_xyzw":[x,y,z,w]}). Default: identity.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Report the runtime as silent after this many seconds without a grasp frame.
    #[arg(long, default_value_t = 1.0)]
    timeout: f64,
    /// Grasp frames whose camera frame is older than this (ms) are reported stale and not executed.
    #[arg(long, default_value_t = 500.0)]
    max_age_ms: f64,
    /// Print one received frame and exit (with --json: the whole frame as JSON).
    #[arg(long)]
    once: bool,
    /// Machine-readable output.
    #[arg(long)]
    json: bool,
    /// Exit after this many frames and print latency statistics.
    #[arg(long)]
    frames: Option<usize>,
    /// Give up (exit code 3) when nothing arrives for this many seconds with --once or --frames.
    #[arg(long, default_value_t = 30.0)]
    give_up: f64,
    /// Append one JSON line per received frame to FILE (receipt time, sequence numbers, ages,
    /// the runtime's skipped and rejected counts) for soak runs; on exit (SIGINT/SIGTERM too)
    /// print the latency statistics as with --frames.
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    #[command(flatten)]
    wake: ipc::WakeFlags,
}

#[derive(Deserialize)]
struct Calibration {
    translation: [f64; 3],
    rotation: Option<[[f64; 3]; 3]>,
    quaternion_xyzw: Option<[f64; 4]>,
}

fn load_calibration(path: &PathBuf) -> Result<Isometry3<f64>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let c: Calibration =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let rot = match (c.rotation, c.quaternion_xyzw) {
        (Some(r), None) => {
            let m = Matrix3::from_fn(|i, j| r[i][j]);
            if (m.transpose() * m - Matrix3::identity()).norm() > 1e-3 || m.determinant() < 0.0 {
                bail!(
                    "{}: rotation is not a proper rotation matrix",
                    path.display()
                );
            }
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
        }
        (None, Some(q)) => {
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]))
        }
        _ => bail!(
            "{}: give exactly one of rotation or quaternion_xyzw",
            path.display()
        ),
    };
    Ok(Isometry3::from_parts(
        Translation3::from(Vector3::from(c.translation)),
        rot,
    ))
}

/// The best grasp of a frame in the base frame.
struct Command {
    position: Vector3<f64>,
    rotation: Matrix3<f64>,
    width: f64,
    depth: f64,
    score: f64,
}

fn command(base_from_camera: &Isometry3<f64>, g: &Grasp) -> Command {
    let r = Matrix3::from_fn(|i, j| g.r(i, j) as f64);
    let t = Vector3::new(
        g.translation[0] as f64,
        g.translation[1] as f64,
        g.translation[2] as f64,
    );
    Command {
        position: base_from_camera.transform_point(&t.into()).coords,
        rotation: base_from_camera.rotation.to_rotation_matrix().matrix() * r,
        width: g.width as f64,
        depth: g.depth as f64,
        score: g.score as f64,
    }
}

/// One frame as JSON; each grasp in `runtime detect --json`'s form (the same numbers print the
/// same), so scripts and tests can compare the two.
fn frame_json(
    f: &GraspFrame,
    cmd: Option<&Command>,
    age_ms: f64,
    stale: bool,
) -> serde_json::Value {
    let grasps: Vec<serde_json::Value> = f.grasps[..f.count as usize]
        .iter()
        .map(|row| output::grasp_json(&Grasp::from_array(row)))
        .collect();
    serde_json::json!({
        "seq": f.seq, "source_seq": f.source_seq, "status": f.status,
        "compute_ms": f.compute_ns as f64 * 1e-6, "age_ms": age_ms, "stale": stale,
        "skipped": f.skipped, "rejected": f.rejected,
        "grasps": grasps,
        "command": cmd.map(|c| serde_json::json!({
            "position": [c.position.x, c.position.y, c.position.z],
            "rotation": (0..3).map(|i| (0..3).map(|j| c.rotation[(i, j)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
            "width": c.width, "depth": c.depth, "score": c.score})),
    })
}

/// FNV-1a over the grasps' bits: equal grasps give equal hashes, so a log shows whether every
/// answer to the same camera frame (across restarts too) was the same.
fn grasps_hash(rows: &[[f32; GRASP_LEN]]) -> u64 {
    rows.iter()
        .flatten()
        .flat_map(|v| v.to_bits().to_le_bytes())
        .fold(0xcbf2_9ce4_8422_2325, |h, b| {
            (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
        })
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(a: Args) -> Result<()> {
    let base_from_camera = match &a.calibration {
        Some(p) => load_calibration(p)?,
        None => Isometry3::identity(),
    };
    let node = ipc::node()?;
    let name = ipc::grasp_service(&a.service);
    let sub = ipc::open_pubsub::<GraspFrame>(&node, &name)?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("subscriber: {e:?}"))?;
    let listener = ipc::open_event(&node, &name)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("listener: {e:?}"))?;
    let timeout = Duration::from_secs_f64(a.timeout);
    let limit = if a.once { Some(1) } else { a.frames };
    // Latency statistics at the end: with --frames, or for a --log soak run.
    let keep_stats = !a.once && (limit.is_some() || a.log.is_some());
    let mut log = match &a.log {
        // Line-buffered: a killed controller (the crash soak) loses at most the line in flight.
        Some(p) => Some(std::io::LineWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let mut ipc_us = Vec::with_capacity(limit.unwrap_or(0));
    let mut e2e_ms = Vec::with_capacity(limit.unwrap_or(0));
    let mut received = 0usize;
    let mut last_frame = Instant::now();
    let mut silent_reported = false;
    let mut last_seq: Option<u64> = None;
    let mut missed = 0u64;
    let (mut waiter, _qos) = a.wake.start(&listener)?;

    'outer: loop {
        // Event-driven: sleeps until `runtime serve` notifies (spinning briefly around the
        // expected arrival; a short timeout for the silence check and signals).
        let wake = waiter.wait(
            &node,
            &listener,
            timeout.min(Duration::from_millis(200)),
            || sub.has_samples().unwrap_or(false),
        )?;
        if wake == Wake::Terminate {
            break;
        }
        while let Some(sample) = sub
            .receive()
            .map_err(|e| anyhow::anyhow!("receiving: {e:?}"))?
        {
            let now = ipc::now_ns();
            let f: &GraspFrame = sample.payload();
            if f.count as usize > ipc::MAX_FRAME_GRASPS
                || f.grasps[..f.count as usize]
                    .iter()
                    .any(|r| r.iter().any(|v| !v.is_finite()))
            {
                eprintln!("controller: malformed grasp frame {} ignored", f.seq);
                continue;
            }
            received += 1;
            // Grasp frames are numbered by the runtime; a gap means this controller was too slow
            // (the buffer keeps the newest) or the runtime restarted (seq back to 0).
            if let Some(prev) = last_seq {
                missed += f.seq.saturating_sub(prev + 1);
            }
            last_seq = Some(f.seq);
            last_frame = Instant::now();
            if silent_reported {
                eprintln!("controller: runtime is back");
                silent_reported = false;
            }
            let ipc_lat = now.saturating_sub(f.publish_stamp_ns) as f64 * 1e-3;
            let age_ms = now.saturating_sub(f.source_stamp_ns) as f64 * 1e-6;
            if keep_stats {
                ipc_us.push(ipc_lat);
                e2e_ms.push(age_ms);
            }
            if let Some(w) = log.as_mut() {
                use std::io::Write;
                writeln!(
                    w,
                    "{}",
                    serde_json::json!({
                        "t_ns": now, "seq": f.seq, "source_seq": f.source_seq,
                        "end_to_end_ms": age_ms, "ipc_us": ipc_lat,
                        "compute_ms": f.compute_ns as f64 * 1e-6, "grasps": f.count,
                        "skipped": f.skipped, "rejected": f.rejected,
                        "grasps_hash": format!("{:016x}", grasps_hash(&f.grasps[..f.count as usize])),
                    })
                )
                .context("writing the log")?;
            }
            // Grasps arrive best first.
            let best =
                (f.count > 0).then(|| command(&base_from_camera, &Grasp::from_array(&f.grasps[0])));
            let stale = age_ms > a.max_age_ms;
            if a.once || (limit.is_none() && log.is_none()) {
                if a.json {
                    println!("{}", frame_json(f, best.as_ref(), age_ms, stale));
                } else if stale {
                    println!(
                        "frame {}: STALE (camera frame {:.1} ms old), not executed",
                        f.seq, age_ms
                    );
                } else if let Some(c) = &best {
                    println!(
                        "frame {}: grasp at base ({:.3}, {:.3}, {:.3}) m, width {:.3} m, score {:.3}, age {:.1} ms",
                        f.seq, c.position.x, c.position.y, c.position.z, c.width, c.score, age_ms
                    );
                } else {
                    println!(
                        "frame {}: no grasp (status {}), age {:.1} ms",
                        f.seq, f.status, age_ms
                    );
                }
            }
            if limit.is_some_and(|l| received >= l) {
                break 'outer;
            }
        }
        let quiet = last_frame.elapsed();
        if quiet > timeout && !silent_reported {
            eprintln!(
                "controller: runtime silent for {:.1} s",
                quiet.as_secs_f64()
            );
            silent_reported = true;
        }
        if limit.is_some() && quiet.as_secs_f64() > a.give_up {
            eprintln!(
                "controller: giving up after {:.0} s without grasp frames",
                a.give_up
            );
            std::process::exit(3);
        }
    }

    if let Some(mut w) = log {
        use std::io::Write;
        w.flush().context("writing the log")?;
    }
    if keep_stats {
        ipc_us.sort_by(f64::total_cmp);
        e2e_ms.sort_by(f64::total_cmp);
        let stats = serde_json::json!({
            "frames": received, "missed": missed,
            "ipc_us": {"p50": bench::percentile(&ipc_us, 50.0), "p99": bench::percentile(&ipc_us, 99.0), "max": ipc_us.last()},
            "end_to_end_ms": {"p50": bench::percentile(&e2e_ms, 50.0), "p99": bench::percentile(&e2e_ms, 99.0), "max": e2e_ms.last()},
            "spin": {"spin_us": a.wake.spin_us, "spins": waiter.spins, "hits": waiter.hits,
                     "spun_ms": waiter.spun.as_secs_f64() * 1e3,
                     "period_us": waiter.estimates_us().0, "jitter_us": waiter.estimates_us().1},
        });
        println!("{stats}");
    }
    Ok(())
}
