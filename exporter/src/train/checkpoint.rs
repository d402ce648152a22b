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
