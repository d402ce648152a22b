//! The model file format (exporter → runtime contract).
//!
//! (File layout documentation, loader and writer: to be written. See `arch` for the layer list.)

pub mod arch;

pub use arch::{layers, ArchConfig, LayerKind, LayerSpec};

use crate::kernels::Weights;

/// Why a model file (or a weight source) was refused. Always names the tensor.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{0}")]
    Invalid(String),
    #[error("tensor `{name}`: {reason}")]
    Tensor { name: String, reason: String },
}

/// Where the backbone and heads get their (BN-folded) weights from: a model file, or a formula in
/// the golden-fixture tests. `layer` returns the `[kvol, cin, cout]` / `[cin, cout]` matrix and the
/// bias `[cout]` of layer `spec`; for LayerNorm it returns (gamma as `Weights::F32`, beta).
pub trait WeightSource {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError>;
}

/// Looks a layer up by name in the list for `cfg` (panics on an unknown name: a programming error).
pub fn layer_spec(cfg: &ArchConfig, name: &str) -> LayerSpec {
    layers(cfg)
        .into_iter()
        .find(|l| l.name == name)
        .unwrap_or_else(|| panic!("no layer named {name}"))
}

/// A loaded, validated model file. (Placeholder: the loader is being written; keep these names.)
pub struct Model {
    pub arch: ArchConfig,
}

impl Model {
    pub fn load(_path: &std::path::Path) -> Result<Model, FormatError> {
        Err(FormatError::Invalid(
            "model loading is not implemented yet".into(),
        ))
    }
    pub fn arch(&self) -> &ArchConfig {
        &self.arch
    }
}
