//! Training checkpoints: one safetensors file with the weights (`param.{path}`), the BatchNorm
//! statistics (`bn.{layer}.running_mean|running_var`), Adam's moments (`adam.m.{path}`,
//! `adam.v.{path}`) and, in the metadata, the architecture, the step and the run's settings.
//! Written to a temporary file and renamed, so a crash never leaves a half-written checkpoint.
//! Random draws are keyed by (seed, step), so the step is the whole RNG state.

use super::adam::Adam;
use super::net::Net;
use crate::dataset::{write_tensors, OwnedTensor, TensorFile};
use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use econgrasp_runtime::model_format::ArchConfig;
use std::collections::HashMap;
use std::path::Path;

pub const FORMAT: &str = "econgrasp-checkpoint-v1";

/// What a checkpoint records besides the tensors.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Meta {
    pub preset: String,
    pub arch: ArchConfig,
    /// Optimizer steps done.
    pub step: u64,
    pub seed: u64,
    pub batch: usize,
    pub epochs: usize,
    /// Training frames (for the schedule).
    pub frames: usize,
    pub data: String,
    /// Wall time spent training so far, seconds (over every resumed part).
    pub train_seconds: f64,
    /// The checkpoint this run started from (`exporter train --init`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitFrom>,
}

/// Where a fine-tuning run's starting weights came from.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct InitFrom {
    pub checkpoint: String,
    /// Steps, data and wall time of the run that wrote it.
    pub steps: u64,
    pub data: String,
    pub train_seconds: f64,
}

/// A tensor's values, flattened.
pub fn f32s(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

pub fn save(path: &Path, net: &Net, opt: &Adam, meta: &Meta) -> Result<()> {
    let mut ts = Vec::new();
    for (name, v) in net.trainable() {
        ts.push(OwnedTensor::f32(
            &format!("param.{name}"),
            v.dims().to_vec(),
            &f32s(v.as_tensor())?,
        ));
    }
    for (layer, bn) in net.batch_norms() {
        let s = bn.stats.borrow();
        let c = s.mean.len();
        ts.push(OwnedTensor::f32(
            &format!("bn.{layer}.running_mean"),
            vec![c],
            &s.mean,
        ));
        ts.push(OwnedTensor::f32(
            &format!("bn.{layer}.running_var"),
            vec![c],
            &s.var,
        ));
    }
    for (i, (name, _)) in opt.params.iter().enumerate() {
        let dims = opt.m[i].dims().to_vec();
        ts.push(OwnedTensor::f32(
            &format!("adam.m.{name}"),
            dims.clone(),
            &f32s(&opt.m[i])?,
        ));
        ts.push(OwnedTensor::f32(
            &format!("adam.v.{name}"),
            dims,
            &f32s(&opt.v[i])?,
        ));
    }
    let mut md = HashMap::new();
    md.insert("format".to_string(), FORMAT.to_string());
    md.insert("meta".to_string(), serde_json::to_string(meta)?);
    md.insert("adam_t".to_string(), opt.t.to_string());
    let tmp = path.with_extension("tmp");
    write_tensors(&tmp, &ts, md)?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Whether `path` is a training checkpoint (rather than, say, a model file).
pub fn is_checkpoint(path: &Path) -> Result<bool> {
    let f = TensorFile::open(path)?;
    Ok(f.metadata().get("format").map(String::as_str) == Some(FORMAT))
}

/// A checkpoint's network, optimizer (at learning rate `lr`, reset by the caller per epoch) and
/// metadata.
pub fn load(path: &Path, lr: f64) -> Result<(Net, Adam, Meta)> {
    let f = TensorFile::open(path)?;
    let md = f.metadata();
    ensure!(
        md.get("format").map(String::as_str) == Some(FORMAT),
        "{}: not an econgrasp training checkpoint (format {:?})",
        path.display(),
        md.get("format")
    );
    let meta: Meta = serde_json::from_str(md.get("meta").context("checkpoint without meta")?)?;
    let net = Net::new(&meta.arch, 0)?;
    let dev = Device::Cpu;
    let read = |name: &str, dims: &[usize]| -> Result<Tensor> {
        let (shape, v) = f.f32(name).with_context(|| format!("{}", path.display()))?;
        if shape != dims {
            bail!(
                "{}: {name} has shape {shape:?}, expected {dims:?}",
                path.display()
            );
        }
        Ok(Tensor::from_vec(v, dims, &dev)?)
    };
    let params = net.trainable();
    for (name, v) in &params {
        v.set(&read(&format!("param.{name}"), v.dims())?)?;
    }
    for (layer, bn) in net.batch_norms() {
        let mut s = bn.stats.borrow_mut();
        let c = s.mean.len();
        s.mean = f32s(&read(&format!("bn.{layer}.running_mean"), &[c])?)?;
        s.var = f32s(&read(&format!("bn.{layer}.running_var"), &[c])?)?;
    }
    let mut opt = Adam::new(params, lr)?;
    opt.t = md
        .get("adam_t")
        .and_then(|t| t.parse().ok())
        .context("checkpoint without adam_t")?;
    for i in 0..opt.params.len() {
        let (name, v) = (&opt.params[i].0, opt.params[i].1.dims().to_vec());
        opt.m[i] = read(&format!("adam.m.{name}"), &v)?;
        opt.v[i] = read(&format!("adam.v.{name}"), &v)?;
    }
    Ok((net, opt, meta))
}

/// Starting weights from an exported **f32** model file (`exporter export`, e.g. the shipped
/// `models/edge.f32.safetensors`) when its checkpoint is not at hand. Each BatchNorm is
/// unfolded ([`super::net::Bn::unfold`]): the network computes what the file computes, and the
/// first training step gives the BatchNorms that batch's statistics.
/// The file may differ from `cfg` in its seed count only (a run-time choice).
pub fn init_from_model(path: &Path, cfg: &ArchConfig) -> Result<(Net, InitFrom)> {
    use econgrasp_runtime::kernels::Weights;
    use econgrasp_runtime::model_format::{LayerKind, Model, Quantization};
    let model = Model::load(path).with_context(|| format!("loading {}", path.display()))?;
    ensure!(
        model.quantization() == Quantization::F32,
        "{}: is {}; start from the f32 export (int8 weights are rounded)",
        path.display(),
        model.quantization().as_str()
    );
    let mut arch = model.arch().clone();
    arch.num_seeds = cfg.num_seeds;
    ensure!(
        arch == *cfg,
        "{}: the model is of preset `{}`, whose architecture is not this run's",
        path.display(),
        model.preset()
    );
    let net = Net::new(cfg, 0)?;
    let dev = Device::Cpu;
    for l in net.layers() {
        let (w, b) = model
            .read_layer(&l.spec)
            .with_context(|| format!("reading {}", path.display()))?;
        let Weights::F32(w) = w else {
            bail!("{}: layer {} is not f32", path.display(), l.spec.name)
        };
        l.weight
            .set(&Tensor::from_vec(w, l.spec.weight_shape(), &dev)?)?;
        let c = b.len();
        match (&l.bn, &l.bias) {
            (Some(bn), own) if l.spec.kind != LayerKind::LayerNorm => {
                if let Some(own) = own {
                    own.set(&Tensor::zeros(c, candle_core::DType::F32, &dev)?)?;
                }
                bn.unfold(b)?;
            }
            (_, Some(own)) => own.set(&Tensor::from_vec(b, c, &dev)?)?,
            (_, None) => bail!("layer {} has neither BatchNorm nor bias", l.spec.name),
        }
    }
    let training = model.config().training.clone().unwrap_or_default();
    let init = InitFrom {
        checkpoint: path.display().to_string(),
        steps: training["steps"].as_u64().unwrap_or(0),
        data: training["data"].as_str().unwrap_or("").to_string(),
        train_seconds: training["train_seconds"].as_f64().unwrap_or(0.0),
    };
    Ok((net, init))
}
