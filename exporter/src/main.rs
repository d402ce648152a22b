//! `exporter`: data, labels, evaluation and model files for econgrasp.

use clap::{Parser, Subcommand};
use econgrasp_exporter::{
    dataset, eval, export, graspnet, import, init, show, synth, tabletop, train,
};

#[derive(Parser)]
#[command(
    name = "exporter",
    version,
    about = "EconomicGrasp data, labels, evaluation and model export"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write a randomly initialised model file (preset paper or edge).
    Init(init::Args),
    /// Build synthetic GraspNet-style scenes with dense and economic labels.
    Synth(synth::Args),
    /// Report the bytes of dense and economic labels of a dataset.
    Labels(dataset::LabelsArgs),
    /// Draw a frame's depth, segmentation and label graspness to a PNG.
    Show(show::Args),
    /// Convert a GraspNet-1Billion folder's labels into economic labels.
    Graspnet(graspnet::Args),
    /// Evaluate a model (or a baseline) with the GraspNet AP protocol.
    Eval(eval::Args),
    /// Train the network in candle on a dataset's split (checkpoints, log, loss curve).
    Train(train::command::Args),
    /// Write a model file from a training checkpoint (BatchNorm folded; f32 or int8).
    Export(export::Args),
    /// Convert a PyTorch checkpoint of EconomicGrasp (the authors' released weights) to a model file.
    Import(import::Args),
    /// Detect on a tabletop depth frame and tell which grasps lie on objects (with a picture).
    Tabletop(tabletop::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Init(a) => init::run(a),
        Cmd::Synth(a) => synth::run(a),
        Cmd::Labels(a) => dataset::run_labels(a),
        Cmd::Show(a) => show::run(a),
        Cmd::Graspnet(a) => graspnet::run(a),
        Cmd::Eval(a) => eval::run(a),
        Cmd::Train(a) => train::command::command(a),
        Cmd::Export(a) => export::run(a),
        Cmd::Import(a) => import::run(a),
        Cmd::Tabletop(a) => tabletop::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
