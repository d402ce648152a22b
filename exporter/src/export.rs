//! `exporter export`: a training checkpoint to a model file. BatchNorm is folded into the layer
//! before it (`nn::fold_batch_norm`), and with `--int8` every matrix is stored per output channel
//! in int8 as the model format defines it (`model_format`). `exporter init` writes a fresh
//! initialisation through the same path.

use crate::train::checkpoint;
use crate::train::net::{Net, BN_EPS};
use anyhow::{Context, Result};
use econgrasp_runtime::model_format::{
    self, ArchConfig, LayerKind, LayerSpec, LayerWeights, ModelHeader, Quantization,
};
use econgrasp_runtime::nn::fold_batch_norm;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Training checkpoint (`exporter train --out RUN` writes RUN/last.ckpt.safetensors).
    #[arg(long)]
    pub ckpt: PathBuf,
    /// Output model file.
    #[arg(long)]
    pub out: PathBuf,
    /// Store the weights in int8 (per output channel) instead of f32.
    #[arg(long)]
    pub int8: bool,
    /// Seeds the heads run on per frame (default: the preset's, edge 256, paper 1024). The
    /// heads work seed by seed, so the same weights serve any count up to the points sampled;
    /// more seeds cover the objects more densely and cost heads time.
    #[arg(long)]
    pub seeds: Option<usize>,
    /// Print the writer's report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn f32s(t: &candle_core::Tensor) -> Vec<f32> {
    checkpoint::f32s(t).expect("parameters are f32")
}

/// The file weights of one layer: BN folded, or the layer's own bias.
pub fn layer_weights(net: &Net, spec: &LayerSpec) -> LayerWeights {
    let l = net.layer(&spec.name);
    let mut w = f32s(l.weight.as_tensor());
    let own_bias = l.bias.as_ref().map(|b| f32s(b.as_tensor()));
    match (&l.bn, spec.kind) {
        (_, LayerKind::LayerNorm) | (None, _) => {
            (w, own_bias.expect("layer without BN has a bias"))
        }
        (Some(bn), _) => {
            let s = bn.stats.borrow();
            let b = fold_batch_norm(
                &mut w,
                own_bias.as_deref(),
                &f32s(bn.gamma.as_tensor()),
                &f32s(bn.beta.as_tensor()),
                &s.mean,
                &s.var,
                BN_EPS,
            );
            (w, b)
        }
    }
}

/// A model file's header, with the exporter's command and where the weights came from.
pub fn header(
    preset: &str,
    cfg: &ArchConfig,
    quant: Quantization,
    training: serde_json::Value,
    created_by: &str,
) -> ModelHeader {
    let mut header = model_format::new_header(preset, cfg, quant);
    header.created_by = Some(format!(
        "econgrasp-exporter {} {created_by}",
        env!("CARGO_PKG_VERSION")
    ));
    header.training = Some(training);
    header
}

/// Writes `net` as a model file.
pub fn write_net(
    out: &Path,
    net: &Net,
    preset: &str,
    quant: Quantization,
    training: serde_json::Value,
    created_by: &str,
) -> Result<model_format::WriteReport> {
    let header = header(preset, &net.cfg, quant, training, created_by);
    let mut f = |s: &LayerSpec| layer_weights(net, s);
    model_format::write_model(out, &header, &mut f)
        .with_context(|| format!("writing {}", out.display()))
}

pub fn run(a: Args) -> Result<()> {
    let (mut net, _, meta) = checkpoint::load(&a.ckpt, 0.0)?;
    if let Some(seeds) = a.seeds {
        anyhow::ensure!(
            (1..=net.cfg.num_points).contains(&seeds),
            "--seeds {seeds}: must be in 1..={} (the points the preset samples)",
            net.cfg.num_points
        );
        net.cfg.num_seeds = seeds;
    }
    let quant = if a.int8 {
        Quantization::Int8PerChannel
    } else {
        Quantization::F32
    };
    let training = serde_json::json!({
        "kind": "trained",
        "checkpoint": a.ckpt.display().to_string(),
        "steps": meta.step,
        "epochs": meta.epochs,
        "batch": meta.batch,
        "seed": meta.seed,
        "frames": meta.frames,
        "data": meta.data,
        "train_seconds": meta.train_seconds,
        "init": meta.init,
    });
    let rep = write_net(&a.out, &net, &meta.preset, quant, training, "export")?;
    if a.json {
        let j = serde_json::json!({
            "path": a.out.display().to_string(),
            "quantization": quant.as_str(),
            "bytes": rep.bytes,
            "tensors": rep.tensors,
            "trainable_parameters": rep.trainable_parameters,
            "quant_errors": rep.quant_errors,
            "steps": meta.step,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "wrote {} ({} bytes, {} tensors, {quant}) from step {} of {}",
            a.out.display(),
            rep.bytes,
            rep.tensors,
            meta.step,
            a.ckpt.display()
        );
    }
    Ok(())
}
