//! `exporter import`: a PyTorch checkpoint of the reference code (the authors' released
//! `economicgrasp_kinect.tar` / `economicgrasp_realsense.tar`) to a model file of the paper
//! preset, f32 or int8, that `runtime detect` and `serve` run on a CPU.
//!
//! The checkpoint is `torch.save`'s zip format. Only `model_state_dict` is read (through
//! `candle_core::pickle`, which parses the pickle and reads a tensor's bytes only when asked):
//! `optimizer_state_dict`, with Adam's two moments per parameter, is never loaded. The module
//! paths map to the format's layer names in one place, the runtime's
//! `model_format::state_dict`. Nothing is written unless every tensor was found, had its shape
//! and dtype and finite values, and no key was left over.

use crate::export::header;
use crate::graspnet::Camera;
use anyhow::{bail, Context, Result};
use candle_core::pickle::PthTensors;
use candle_core::DType;
use econgrasp_runtime::kernels::Weights;
use econgrasp_runtime::model_format::state_dict::StateDict;
use econgrasp_runtime::model_format::{
    self, layers, ArchConfig, LayerWeights, Quantization, WeightSource,
};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// PyTorch checkpoint (`torch.save` zip format, PyTorch >= 1.6), e.g. economicgrasp_kinect.tar.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output model file.
    #[arg(long)]
    pub out: PathBuf,
    /// Store the weights in int8 (per output channel) instead of f32.
    #[arg(long)]
    pub int8: bool,
    /// The camera the checkpoint was trained on (recorded in the file; the authors release one
    /// checkpoint per camera).
    #[arg(long, value_enum)]
    pub camera: Option<Camera>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The key of the weights in the authors' checkpoints.
const MODEL_KEY: &str = "model_state_dict";

/// Refuses a file that is not `torch.save`'s zip format, saying what it is instead.
fn check_container(path: &Path) -> Result<()> {
    let mut head = [0u8; 4];
    let n = std::fs::File::open(path)
        .with_context(|| format!("opening {}", path.display()))?
        .read(&mut head)?;
    match &head[..n] {
        [b'P', b'K', 3, 4] => Ok(()),
        // Pickle protocol 2 and up begin with PROTO (0x80): the format before PyTorch 1.6.
        [0x80, ..] => bail!(
            "{}: a checkpoint in PyTorch's legacy (pre-1.6) format; re-save it in the zip \
             format with PyTorch >= 1.6: python -c \"import torch; \
             torch.save(torch.load('OLD.tar', map_location='cpu'), 'NEW.tar')\"",
            path.display()
        ),
        _ => bail!(
            "{}: not a PyTorch checkpoint (torch.save writes a zip file starting with `PK`)",
            path.display()
        ),
    }
}

/// The state dict of a checkpoint: `model_state_dict` of a training checkpoint, or the file
/// itself when it is a bare state dict.
pub fn read_state_dict(path: &Path) -> Result<StateDict> {
    check_container(path)?;
    let open = |key| {
        PthTensors::new(path, key).map_err(|e| {
            anyhow::anyhow!(
                "{}: not a readable PyTorch checkpoint (truncated or damaged?): {e}",
                path.display()
            )
        })
    };
    let pth = match open(Some(MODEL_KEY)) {
        Ok(p) => p,
        Err(e) if e.to_string().contains("not found") => open(None)?,
        Err(e) => return Err(e),
    };
    let mut names: Vec<&String> = pth.tensor_infos().keys().collect();
    names.sort_unstable();
    if names.is_empty() {
        bail!(
            "{}: no `{MODEL_KEY}` and no tensors at the top level",
            path.display()
        );
    }
    let mut sd = StateDict::default();
    for name in names {
        let info = &pth.tensor_infos()[name];
        let shape = info.layout.dims().to_vec();
        if name.ends_with("num_batches_tracked") {
            sd.insert_ignored(name);
            continue;
        }
        if info.dtype != DType::F32 {
            bail!(
                "{}: tensor `{name}` {shape:?} has dtype {:?}, expected F32",
                path.display(),
                info.dtype
            );
        }
        let t = pth
            .get(name)
            .with_context(|| format!("{}: reading `{name}`", path.display()))?
            .context("listed tensor vanished")?;
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        sd.insert(name, shape, v)
            .with_context(|| path.display().to_string())?;
    }
    Ok(sd)
}

/// Every layer of `cfg`, BN folded, from the state dict; refuses keys no layer reads.
pub fn layers_from(sd: &mut StateDict, cfg: &ArchConfig) -> Result<HashMap<String, LayerWeights>> {
    let mut out = HashMap::new();
    for spec in layers(cfg) {
        let (w, b) = sd.layer(&spec)?;
        let Weights::F32(w) = w else {
            unreachable!("a state dict holds f32 weights")
        };
        out.insert(spec.name.clone(), (w, b));
    }
    let extra = sd.unused();
    if !extra.is_empty() {
        let shown: Vec<&str> = extra.iter().take(8).copied().collect();
        bail!(
            "{} key(s) of the state dict belong to no layer of the paper's network: {}{}",
            extra.len(),
            shown.join(", "),
            if extra.len() > shown.len() {
                ", …"
            } else {
                ""
            }
        );
    }
    Ok(out)
}

/// What an import did.
#[derive(Debug, serde::Serialize)]
pub struct ImportReport {
    pub path: String,
    pub quantization: &'static str,
    pub bytes: usize,
    pub tensors_read: usize,
    pub trainable_parameters: usize,
    pub seconds: f64,
}

pub fn import(a: &Args) -> Result<ImportReport> {
    let t0 = Instant::now();
    let cfg = ArchConfig::paper();
    let mut sd = read_state_dict(&a.checkpoint)?;
    let tensors_read = sd.len();
    let mut weights = layers_from(&mut sd, &cfg)?;
    drop(sd);
    let quant = if a.int8 {
        Quantization::Int8PerChannel
    } else {
        Quantization::F32
    };
    let source = serde_json::json!({
        "kind": "imported",
        "checkpoint": a.checkpoint.display().to_string(),
        "state_dict": MODEL_KEY,
        "camera": a.camera.map(Camera::name),
        "note": "a PyTorch checkpoint of the reference EconomicGrasp code (paper preset), \
                 imported by `exporter import`; BatchNorm folded",
    });
    let header = header("paper", &cfg, quant, source, "import");
    let mut f = |s: &model_format::LayerSpec| weights.remove(&s.name).expect("every layer read");
    let rep = model_format::write_model(&a.out, &header, &mut f)
        .with_context(|| format!("writing {}", a.out.display()))?;
    Ok(ImportReport {
        path: a.out.display().to_string(),
        quantization: quant.as_str(),
        bytes: rep.bytes,
        tensors_read,
        trainable_parameters: rep.trainable_parameters,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

pub fn run(a: Args) -> Result<()> {
    let r = import(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "wrote {} ({} bytes, {}, {} trainable parameters) from {} tensors of {} in {:.1} s",
            r.path,
            r.bytes,
            r.quantization,
            r.trainable_parameters,
            r.tensors_read,
            a.checkpoint.display(),
            r.seconds
        );
    }
    Ok(())
}
