//! `runtime`: grasp detection on the CPU from a model file.

use clap::{Parser, Subcommand};

mod bench;
mod detect;
mod flags;
mod inspect;
mod probe;
mod publish;
mod serve;

#[derive(Parser)]
#[command(
    name = "runtime",
    version,
    about = "EconomicGrasp 6-DoF grasp detection on the CPU"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Detect grasps in one point cloud or depth image.
    Detect(detect::Args),
    /// Validate a model file and print its configuration.
    Inspect(inspect::Args),
    /// Measure per-stage latency, allocations and memory.
    Bench(bench::Args),
    /// Serve grasps over iceoryx2 shared memory.
    Serve(serve::Args),
    /// Replay point-cloud or depth files as iceoryx2 frames (a camera stand-in).
    Publish(publish::Args),
    /// Measure the host's own jitter with fixed vector and scalar workloads (no model).
    Probe(probe::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Detect(a) => detect::run(a),
        Cmd::Inspect(a) => inspect::run(a),
        Cmd::Bench(a) => bench::run(a),
        Cmd::Serve(a) => serve::run(a),
        Cmd::Publish(a) => publish::run(a),
        Cmd::Probe(a) => probe::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        // 2: the input (model file, cloud, arguments) was refused.
        std::process::exit(2);
    }
}
