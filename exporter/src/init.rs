//! `exporter init`: writes a randomly initialised model file with the paper's initialisation
//! (spec/economicgrasp.md §1.2), deterministic given the seed. Used by tests and benchmarks
//! until a trained model exists.
//!
//! - Sparse convolutions (`MinkowskiConvolution`, incl. 1×1 downsample and `final`):
//!   `ME.utils.kaiming_normal_(mode='fan_out', nonlinearity='relu')`, std = √2 / √fan_out, where
//!   ME takes fan_out = cout·k³ for `[k³, cin, cout]` kernels but fan_out = cin for 2-D `[cin,
//!   cout]` kernels (its `_calculate_fan_in_and_fan_out` reads `size(0)`).
//!   `final`'s bias keeps ME's default `uniform(±1/√(cin·k³))`.
//! - Transposed convolutions keep ME's default `uniform(±1/√(cout·k³))`.
//! - BatchNorm: weight 1, bias 0, running mean 0, var 1, folded with `nn::fold_batch_norm`.
//! - Conv1d / Conv2d 1×1 / Linear of the heads: PyTorch's default, weight and bias
//!   `uniform(±1/√fan_in)` (fan_in = cin); layers followed by BN have no own bias.
//! - LayerNorm: gamma 1, beta 0.

use econgrasp_runtime::model_format::{
    self, ArchConfig, LayerKind, LayerSpec, LayerWeights, Quantization,
};
use econgrasp_runtime::nn::fold_batch_norm;
use econgrasp_runtime::rng::SplitMix64;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    Paper,
    Edge,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Quant {
    F32,
    Int8,
}

#[derive(clap::Args)]
pub struct Args {
    /// Network preset.
    #[arg(long, value_enum)]
    pub preset: Preset,
    /// Output model file.
    #[arg(long)]
    pub out: PathBuf,
    /// Weight storage.
    #[arg(long, value_enum, default_value = "f32")]
    pub quant: Quant,
    /// Shorthand for `--quant int8`.
    #[arg(long)]
    pub int8: bool,
    /// Random seed (same seed, same file).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print a JSON report (with the per-layer int8 error).
    #[arg(long)]
    pub json: bool,
}

/// A small deterministic generator: splitmix64 for uniforms, Box-Muller for normals.
pub struct Rng {
    stream: SplitMix64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng {
            stream: SplitMix64::new(seed),
            spare: None,
        }
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        self.stream.unit_f64()
    }
    /// Uniform in [-b, b).
    pub fn uniform(&mut self, b: f64) -> f64 {
        (2.0 * self.unit() - 1.0) * b
    }
    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = 1.0 - self.unit(); // (0, 1]
        let u2 = self.unit();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * t.sin());
        r * t.cos()
    }
}

/// Initialised weight of one layer before BN folding, and its own bias (`None` for layers
/// followed by BN; LayerNorm gives gamma and beta). Each layer has its own stream (seed and
/// layer index), so a layer's values do not depend on the others. The trainer starts from this.
pub fn init_unfolded(spec: &LayerSpec, index: usize, seed: u64) -> (Vec<f32>, Option<Vec<f32>>) {
    let mut rng = Rng::new(seed ^ (index as u64 + 1).wrapping_mul(0xD1B54A32D192ED03));
    let n: usize = spec.weight_shape().iter().product();
    let backbone = spec.name.starts_with("backbone.");
    match spec.kind {
        LayerKind::LayerNorm => (vec![1.0; spec.cout], Some(vec![0.0; spec.cout])),
        LayerKind::SparseTransposed => {
            let b = 1.0 / ((spec.cout * spec.kvol()) as f64).sqrt();
            ((0..n).map(|_| rng.uniform(b) as f32).collect(), None)
        }
        LayerKind::Sparse { .. } => {
            let fan_out = spec.cout * spec.kvol();
            let std = 2f64.sqrt() / (fan_out as f64).sqrt();
            ((0..n).map(|_| (rng.normal() * std) as f32).collect(), None)
        }
        LayerKind::Dense if backbone => {
            // A 1×1 MinkowskiConvolution: 2-D kernel, ME's fan_out is cin.
            let std = 2f64.sqrt() / (spec.cin as f64).sqrt();
            let w = (0..n).map(|_| (rng.normal() * std) as f32).collect();
            let bias = (!spec.bn).then(|| {
                let b = 1.0 / (spec.cin as f64).sqrt();
                (0..spec.cout).map(|_| rng.uniform(b) as f32).collect()
            });
            (w, bias)
        }
        LayerKind::Dense => {
            let b = 1.0 / (spec.cin as f64).sqrt();
            let w = (0..n).map(|_| rng.uniform(b) as f32).collect();
            let bias = (!spec.bn).then(|| (0..spec.cout).map(|_| rng.uniform(b) as f32).collect());
            (w, bias)
        }
    }
}

/// Initialised, BN-folded weight and bias of one layer (BN at its initial identity).
pub fn init_layer(spec: &LayerSpec, index: usize, seed: u64) -> LayerWeights {
    let (mut w, bias) = init_unfolded(spec, index, seed);
    if spec.kind == LayerKind::LayerNorm {
        return (w, bias.expect("LayerNorm beta"));
    }
    let b = if spec.bn {
        let c = spec.cout;
        fold_batch_norm(
            &mut w,
            bias.as_deref(),
            &vec![1.0; c],
            &vec![0.0; c],
            &vec![0.0; c],
            &vec![1.0; c],
            1e-5,
        )
    } else {
        bias.expect("a layer without BN has its own bias")
    };
    (w, b)
}

/// Writes an initialised model through the same path as a trained one: a fresh candle network
/// ([`crate::train::net::Net::new`], BatchNorm at identity) exported with BN folded.
pub fn write_init(
    out: &std::path::Path,
    preset: Preset,
    quant: Quantization,
    seed: u64,
) -> anyhow::Result<model_format::WriteReport> {
    let (name, cfg) = match preset {
        Preset::Paper => ("paper", ArchConfig::paper()),
        Preset::Edge => ("edge", ArchConfig::edge()),
    };
    let net = crate::train::net::Net::new(&cfg, seed)?;
    let training = serde_json::json!({
        "kind": "random-init",
        "seed": seed,
        "init": "paper (ME kaiming_normal fan_out on sparse convs, ME uniform on transposed, PyTorch default on heads, BN folded)",
    });
    crate::export::write_net(out, &net, name, quant, training, "init")
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let quant = if a.int8 || a.quant == Quant::Int8 {
        Quantization::Int8PerChannel
    } else {
        Quantization::F32
    };
    let rep = write_init(&a.out, a.preset, quant, a.seed)?;
    if a.json {
        let j = serde_json::json!({
            "path": a.out.display().to_string(),
            "preset": format!("{:?}", a.preset).to_lowercase(),
            "quantization": quant.as_str(),
            "seed": a.seed,
            "bytes": rep.bytes,
            "tensors": rep.tensors,
            "stored_parameters": rep.stored_parameters,
            "trainable_parameters": rep.trainable_parameters,
            "quant_errors": rep.quant_errors,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    println!(
        "wrote {} ({} bytes, {} tensors, {} parameters stored, {} trainable, {})",
        a.out.display(),
        rep.bytes,
        rep.tensors,
        rep.stored_parameters,
        rep.trainable_parameters,
        quant
    );
    if let Some(worst) = rep
        .quant_errors
        .iter()
        .max_by(|x, y| x.max_rel.total_cmp(&y.max_rel))
    {
        println!(
            "int8 error: worst layer {} max |Δw| {:.3e} ({:.3}% of its max |w|); --json lists every layer",
            worst.layer,
            worst.max_abs,
            100.0 * worst.max_rel
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use econgrasp_runtime::model_format::layer_spec;

    fn std_of(v: &[f32]) -> f64 {
        let n = v.len() as f64;
        let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n).sqrt()
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut r = Rng::new(3);
        let v: Vec<f32> = (0..200_000).map(|_| r.normal() as f32).collect();
        assert!((std_of(&v) - 1.0).abs() < 0.01);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 0.01);
    }

    #[test]
    fn init_statistics_follow_the_paper() {
        let c = ArchConfig::paper();
        let fold = 1.0 / (1.0f64 + 1e-5).sqrt();
        // block2 conv1: [27, 32, 64], kaiming fan_out = 64·27, BN folded.
        let s = layer_spec(&c, "backbone.block2.0.conv1");
        let (w, b) = init_layer(&s, 5, 1);
        let want = 2f64.sqrt() / (64.0f64 * 27.0).sqrt() * fold;
        assert!(
            (std_of(&w) / want - 1.0).abs() < 0.02,
            "{} vs {want}",
            std_of(&w)
        );
        assert!(b.iter().all(|&x| x == 0.0));
        // Transposed: uniform ±1/√(192·8), std = bound/√3.
        let s = layer_spec(&c, "backbone.convtr5p8s2");
        let (w, _) = init_layer(&s, 9, 1);
        let bound = 1.0 / (192.0f64 * 8.0).sqrt() * fold;
        assert!(w.iter().all(|&x| (x as f64).abs() <= bound));
        assert!((std_of(&w) / (bound / 3f64.sqrt()) - 1.0).abs() < 0.02);
        // final: 2-D ME kernel, fan_out = cin = 192; own bias uniform ±1/√192.
        let s = layer_spec(&c, "backbone.final");
        let (w, b) = init_layer(&s, 30, 1);
        assert!((std_of(&w) / (2f64.sqrt() / 192f64.sqrt()) - 1.0).abs() < 0.02);
        assert!(b.iter().all(|&x| (x as f64).abs() <= 1.0 / 192f64.sqrt()));
        assert!(b.iter().any(|&x| x != 0.0));
        // Head Conv1d: PyTorch default uniform ±1/√512.
        let s = layer_spec(&c, "view.conv1");
        let (w, b) = init_layer(&s, 33, 1);
        let bound = 1.0 / 512f64.sqrt();
        assert!(w.iter().chain(&b).all(|&x| (x as f64).abs() <= bound));
        assert!((std_of(&w) / (bound / 3f64.sqrt()) - 1.0).abs() < 0.02);
        let s = layer_spec(&c, "grasp_head.global_interaction_module.norm1");
        assert_eq!(init_layer(&s, 40, 1), (vec![1.0; 64], vec![0.0; 64]));
        // Deterministic per seed, different across seeds.
        let s = layer_spec(&c, "view.conv2");
        assert_eq!(init_layer(&s, 34, 7), init_layer(&s, 34, 7));
        assert_ne!(init_layer(&s, 34, 7).0, init_layer(&s, 34, 8).0);
    }
}
