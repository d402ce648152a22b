//! The model file format: the contract between the exporter (which writes it) and the runtime
//! (which refuses anything that does not match it exactly).
//!
//! # Layout
//!
//! A model is one [safetensors](https://github.com/huggingface/safetensors) file
//! (`model.safetensors`):
//!
//! ```text
//! u64 LE   header length n
//! n bytes  JSON header: { "__metadata__": { "econgrasp": "<config JSON, as a string>" },
//!                         "<tensor>": { "dtype", "shape", "data_offsets" }, ... }
//! ...      tensor data, little endian, contiguous, 8-byte aligned header
//! ```
//!
//! ## Config (`__metadata__["econgrasp"]`)
//!
//! A JSON object, stored as a string (safetensors metadata values are strings):
//!
//! | key | value |
//! |---|---|
//! | `format_version` | `1` ([`FORMAT_VERSION`]); any other value is refused |
//! | `preset` | `"paper"`, `"edge"` or a custom name (informative only) |
//! | `arch` | every size of the network: an [`ArchConfig`] with all fields (channels, points, seeds, voxel size, views, angle/depth bins, score classes, cylinder grouping, head widths, graspness threshold) |
//! | `quantization` | `"f32"` or `"int8-per-channel-symmetric"` ([`Quantization`]) |
//! | `created_by`, `training`, … | provenance, optional, free-form (kept, printed by `runtime inspect`) |
//!
//! ## Tensors
//!
//! For every [`LayerSpec`] of [`layers`]`(arch)` (the single list of tensor names), exactly:
//!
//! - `{name}.weight`: the BN-folded weight, shape [`LayerSpec::weight_shape`]: `[k³, cin, cout]`
//!   for sparse (transposed) convolutions in MinkowskiEngine's kernel-offset order, `[cin, cout]`
//!   for dense layers (`y = x · W`), `[cout]` (gamma) for LayerNorm.
//!   - `f32` files: dtype `F32`.
//!   - `int8-per-channel-symmetric` files: dtype `I8` for every quantizable layer (all but
//!     LayerNorm), plus `{name}.weight_scale` `F32 [cout]`. Output channel `o` (the last, fastest
//!     axis) has `s_o = max_i |w[i][o]| / 127` (1 if the column is all zero) and
//!     `q[i][o] = clamp(round(w[i][o] / s_o), −127, 127)`; the runtime uses `w = q · s_o`.
//!     LayerNorm weights stay `F32` (no scale tensor).
//! - `{name}.bias`: `F32 [cout]` (beta for LayerNorm). BatchNorm is folded into the preceding
//!   layer at export (`nn::fold_batch_norm`), so every layer has a bias and no BN tensors exist.
//!
//! No other tensor may be present. Every F32 value must be finite, every scale positive, every
//! int8 value in ±127.
//!
//! # Loading
//!
//! [`Model::load`] reads the file once, a piece at a time, and validates everything (header,
//! version, config, every tensor's presence, dtype, shape and values) before returning; nothing
//! is computed from a file that was not fully checked. The file stays open but not in memory:
//! each layer is read again (and its values checked again) when the network is built from it,
//! so loading never holds the file's bytes next to the packed weights. Errors name the tensor and the
//! reason ([`FormatError::Tensor`]) or say what is wrong with the file as a whole
//! ([`FormatError::Invalid`]): empty, truncated, not safetensors, unknown version, bad config.

pub mod arch;
mod load;
mod quantize;
pub mod state_dict;
mod write;

pub use arch::{layers, ArchConfig, LayerKind, LayerSpec};
pub use load::Model;
pub use quantize::{quantize_per_channel, QuantError, Quantized};
pub use write::{model_bytes, new_header, test_weights, write_model, LayerWeights, WriteReport};

use crate::kernels::Weights;
use safetensors::Dtype;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The only format version this runtime reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// The `__metadata__` key that holds the config JSON.
pub const METADATA_KEY: &str = "econgrasp";

/// Why a model file (or a weight source) was refused. Always names the tensor.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{0}")]
    Invalid(String),
    #[error("tensor `{name}`: {reason}")]
    Tensor { name: String, reason: String },
}

fn invalid(msg: impl Into<String>) -> FormatError {
    FormatError::Invalid(msg.into())
}

fn tensor_err(name: &str, reason: impl Into<String>) -> FormatError {
    FormatError::Tensor {
        name: name.to_string(),
        reason: reason.into(),
    }
}

/// Where the backbone and heads get their (BN-folded) weights from: a model file, or a formula in
/// the golden-fixture tests. `layer` returns the `[kvol, cin, cout]` / `[cin, cout]` matrix and the
/// bias `[cout]` of layer `spec`; for LayerNorm it returns (gamma as `Weights::F32`, beta).
pub trait WeightSource {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError>;
}

/// Requests a layer and checks its weight and bias sizes against the spec.
pub(crate) fn load_checked(
    src: &mut dyn WeightSource,
    spec: &LayerSpec,
) -> Result<(Weights, Vec<f32>), FormatError> {
    let (w, b) = src.layer(spec)?;
    let want = spec.weight_shape().iter().product::<usize>();
    let bad = |reason: String| FormatError::Tensor {
        name: spec.name.clone(),
        reason,
    };
    match (&w, spec.kind) {
        (Weights::F32(v), _) if v.len() != want => {
            return Err(bad(format!(
                "weight has {} values, expected {want}",
                v.len()
            )))
        }
        (Weights::I8 { .. }, LayerKind::LayerNorm) => {
            return Err(bad("LayerNorm weight must be f32".into()))
        }
        (Weights::I8 { q, scale }, _) if q.len() != want || scale.len() != spec.cout => {
            return Err(bad(format!(
                "int8 weight has {} values and {} scales, expected {want} and {}",
                q.len(),
                scale.len(),
                spec.cout
            )))
        }
        _ => {}
    }
    if b.len() != spec.cout {
        return Err(bad(format!(
            "bias has {} values, expected {}",
            b.len(),
            spec.cout
        )));
    }
    Ok((w, b))
}

/// Requests a LayerNorm layer: (gamma, beta).
pub(crate) fn load_layer_norm(
    cfg: &ArchConfig,
    src: &mut dyn WeightSource,
    name: &str,
) -> Result<(Vec<f32>, Vec<f32>), FormatError> {
    let spec = layer_spec(cfg, name);
    match load_checked(src, &spec)? {
        (Weights::F32(g), b) => Ok((g, b)),
        _ => unreachable!("load_checked refuses int8 LayerNorm weights"),
    }
}

/// Looks a layer up by name in the list for `cfg` (panics on an unknown name: a programming error).
pub fn layer_spec(cfg: &ArchConfig, name: &str) -> LayerSpec {
    layers(cfg)
        .into_iter()
        .find(|l| l.name == name)
        .unwrap_or_else(|| panic!("no layer named {name}"))
}

/// How the weight matrices are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Quantization {
    #[serde(rename = "f32")]
    F32,
    /// Per-output-channel symmetric int8 with f32 scales (see the module doc).
    #[serde(rename = "int8-per-channel-symmetric")]
    Int8PerChannel,
}

impl Quantization {
    /// The name written in the file.
    pub fn as_str(self) -> &'static str {
        match self {
            Quantization::F32 => "f32",
            Quantization::Int8PerChannel => "int8-per-channel-symmetric",
        }
    }
}

impl std::fmt::Display for Quantization {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The config JSON of `__metadata__["econgrasp"]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelHeader {
    pub format_version: u32,
    pub preset: String,
    pub arch: ArchConfig,
    pub quantization: Quantization,
    /// Tool and version that wrote the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_by: Option<String>,
    /// How the weights came about (command, data, steps), free-form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<serde_json::Value>,
    /// Any other provenance keys, kept as they are.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Checks that every size of `c` is usable by the runtime (positive, finite, in range). The
/// decode uses the shared view/angle/depth constants, so those must match them.
pub fn validate_arch(c: &ArchConfig) -> Result<(), FormatError> {
    const MAX_CH: usize = 1 << 16;
    let channels = [
        ("in_channels", c.in_channels),
        ("init_dim", c.init_dim),
        ("feat_dim", c.feat_dim),
        ("group_mlp[0]", c.group_mlp[0]),
        ("group_mlp[1]", c.group_mlp[1]),
        ("group_mlp2[0]", c.group_mlp2[0]),
        ("group_mlp2[1]", c.group_mlp2[1]),
        ("token_dim", c.token_dim),
        ("num_score_classes", c.num_score_classes),
    ];
    for (k, v) in channels
        .into_iter()
        .chain(c.planes.iter().enumerate().map(|(i, &p)| {
            (
                [
                    "planes[0]",
                    "planes[1]",
                    "planes[2]",
                    "planes[3]",
                    "planes[4]",
                    "planes[5]",
                    "planes[6]",
                    "planes[7]",
                ][i],
                p,
            )
        }))
    {
        if v == 0 || v > MAX_CH {
            return Err(invalid(format!(
                "config: {k} = {v} (must be in 1..={MAX_CH})"
            )));
        }
    }
    if c.stem_kernel & 1 == 0 || c.stem_kernel > 9 {
        return Err(invalid(format!(
            "config: stem_kernel = {} (must be odd, 1..=9)",
            c.stem_kernel
        )));
    }
    if c.num_points == 0 || c.num_points > 10_000_000 {
        return Err(invalid(format!(
            "config: num_points = {} (must be in 1..=10000000)",
            c.num_points
        )));
    }
    if c.num_seeds == 0 || c.num_seeds > c.num_points {
        return Err(invalid(format!(
            "config: num_seeds = {} (must be in 1..=num_points = {})",
            c.num_seeds, c.num_points
        )));
    }
    if c.num_views != crate::views::NUM_VIEWS {
        return Err(invalid(format!(
            "config: num_views = {} (the runtime's view templates are {})",
            c.num_views,
            crate::views::NUM_VIEWS
        )));
    }
    if c.num_angles != crate::gripper::NUM_ANGLES || c.num_depths != crate::gripper::NUM_DEPTHS {
        return Err(invalid(format!(
            "config: num_angles = {}, num_depths = {} (the runtime decodes {} angles, {} depths)",
            c.num_angles,
            c.num_depths,
            crate::gripper::NUM_ANGLES,
            crate::gripper::NUM_DEPTHS
        )));
    }
    if c.cylinder_samples == 0 || c.cylinder_samples > 1024 {
        return Err(invalid(format!(
            "config: cylinder_samples = {} (must be in 1..=1024)",
            c.cylinder_samples
        )));
    }
    let pos = [
        ("voxel_size", c.voxel_size),
        ("cylinder_radius", c.cylinder_radius),
    ];
    for (k, v) in pos {
        if !(v.is_finite() && v > 0.0) {
            return Err(invalid(format!(
                "config: {k} = {v} (must be finite and > 0)"
            )));
        }
    }
    if !(c.cylinder_hmin.is_finite() && c.cylinder_hmax.is_finite())
        || c.cylinder_hmin >= c.cylinder_hmax
    {
        return Err(invalid(format!(
            "config: cylinder height range ({}, {}) (must be finite, hmin < hmax)",
            c.cylinder_hmin, c.cylinder_hmax
        )));
    }
    if !c.graspness_threshold.is_finite() {
        return Err(invalid("config: graspness_threshold is not finite"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::load::READ_CHUNK;
    use super::write::RawTensor;
    use super::*;

    fn edge_bytes(q: Quantization) -> (Vec<u8>, WriteReport) {
        model_bytes(
            &new_header("edge", &ArchConfig::edge(), q),
            &mut test_weights,
        )
        .unwrap()
    }

    /// A tensor as (dtype, shape, bytes).
    type Raw = (Dtype, Vec<usize>, Vec<u8>);
    /// Maps each tensor (name, dtype, shape, bytes) to its replacement, or `None` to drop it.
    type Edit<'a> = &'a mut dyn FnMut(&str, Dtype, Vec<usize>, Vec<u8>) -> Option<Raw>;

    /// Rewrites one tensor (or removes it) and re-serialises with the same header.
    fn rewrite(
        bytes: &[u8],
        edit: Edit<'_>,
        extra: Option<(&str, RawTensor)>,
        meta_edit: &dyn Fn(String) -> String,
    ) -> Vec<u8> {
        let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
        let (_, m) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
        let mut meta = m.metadata().clone().unwrap();
        let j = meta.remove(METADATA_KEY).unwrap();
        meta.insert(METADATA_KEY.into(), meta_edit(j));
        let mut raw: Vec<(String, RawTensor)> = Vec::new();
        for (name, t) in st.tensors() {
            if let Some((dtype, shape, data)) =
                edit(&name, t.dtype(), t.shape().to_vec(), t.data().to_vec())
            {
                raw.push((name, RawTensor { dtype, shape, data }));
            }
        }
        if let Some((n, t)) = extra {
            raw.push((n.to_string(), t));
        }
        safetensors::serialize(raw.iter().map(|(n, t)| (n.as_str(), t)), Some(meta)).unwrap()
    }

    fn err_of(bytes: &[u8]) -> String {
        Model::from_bytes(bytes).unwrap_err().to_string()
    }

    #[test]
    fn f32_round_trip_is_exact() {
        let (bytes, rep) = edge_bytes(Quantization::F32);
        let mut m = Model::from_bytes(&bytes).unwrap();
        assert_eq!(m.arch(), &ArchConfig::edge());
        assert_eq!(m.preset(), "edge");
        assert_eq!(m.quantization(), Quantization::F32);
        let specs = layers(&ArchConfig::edge());
        assert_eq!(m.tensor_count(), 2 * specs.len());
        assert_eq!(rep.tensors, 2 * specs.len());
        assert_eq!(m.file_bytes(), bytes.len());
        let stored: usize = specs
            .iter()
            .map(|s| s.weight_shape().iter().product::<usize>() + s.cout)
            .sum();
        assert_eq!(m.stored_parameters(), stored);
        assert_eq!(rep.stored_parameters, stored);
        assert!(rep.quant_errors.is_empty());
        for s in &specs {
            let (w, b) = m.layer(s).unwrap();
            let (w0, b0) = test_weights(s);
            match w {
                Weights::F32(v) => assert_eq!(v, w0, "{}", s.name),
                _ => panic!("f32 file gave int8 weights"),
            }
            assert_eq!(b, b0);
        }
    }

    #[test]
    fn int8_round_trip_within_half_a_step() {
        let (bytes, rep) = edge_bytes(Quantization::Int8PerChannel);
        let mut m = Model::from_bytes(&bytes).unwrap();
        assert_eq!(m.quantization(), Quantization::Int8PerChannel);
        let specs = layers(&ArchConfig::edge());
        let n_ln = specs.iter().filter(|s| !s.quantizable()).count();
        assert_eq!(n_ln, 2);
        assert_eq!(m.tensor_count(), 3 * specs.len() - n_ln);
        assert_eq!(rep.quant_errors.len(), specs.len() - n_ln);
        for e in &rep.quant_errors {
            // test_weights are in [-0.1, 0.1]: one step is ≤ 0.1/127.
            assert!(e.max_abs <= 0.5 * 0.1 / 127.0 + 1e-7, "{e:?}");
            assert!(e.max_rel > 0.0 && e.max_rel <= 0.5 / 127.0 + 1e-6, "{e:?}");
        }
        for s in &specs {
            let (w, _) = m.layer(s).unwrap();
            let (w0, _) = test_weights(s);
            match w {
                Weights::I8 { q, scale } => {
                    assert!(s.quantizable());
                    assert_eq!(scale.len(), s.cout);
                    for (i, (&qv, &wv)) in q.iter().zip(&w0).enumerate() {
                        let s_o = scale[i % s.cout];
                        assert!((qv as f32 * s_o - wv).abs() <= 0.5 * s_o * 1.0001);
                    }
                    // The largest |w| of a column maps to ±127.
                    assert!(q.iter().any(|&v| v.abs() == 127));
                }
                Weights::F32(v) => {
                    assert!(!s.quantizable());
                    assert_eq!(v, w0);
                }
            }
        }
        let (f32b, _) = edge_bytes(Quantization::F32);
        assert!(
            bytes.len() * 3 < f32b.len(),
            "{} vs {}",
            bytes.len(),
            f32b.len()
        );
    }

    #[test]
    fn quantize_per_channel_values() {
        // [2, 3]: columns (1, -0.5), (0, 0), (0.2, 0.254)
        let (q, s) = quantize_per_channel(&[1.0, 0.0, 0.2, -0.5, 0.0, 0.254], 3);
        assert_eq!(s, vec![1.0 / 127.0, 1.0, 0.254 / 127.0]);
        assert_eq!(q, vec![127, 0, 100, -64, 0, 127]);
    }

    #[test]
    fn refuses_empty_short_truncated_garbage() {
        assert!(err_of(&[]).contains("empty"));
        assert!(err_of(&[1, 2, 3]).contains("too short"));
        let (bytes, _) = edge_bytes(Quantization::F32);
        let e = err_of(&bytes[..bytes.len() / 2]);
        assert!(e.contains("truncated"), "{e}");
        let e = err_of(&bytes[..100]);
        assert!(e.contains("truncated"), "{e}");
        let garbage: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        let e = err_of(&garbage);
        assert!(e.contains("not a safetensors"), "{e}");
        let mut not_json = 16u64.to_le_bytes().to_vec();
        not_json.extend_from_slice(b"hello, world!!!!");
        assert!(err_of(&not_json).contains("not valid JSON"));
        let mut padded = bytes.clone();
        padded.extend_from_slice(&[0; 8]);
        assert!(err_of(&padded).contains("corrupt"));
    }

    #[test]
    fn refuses_missing_wrong_dtype_wrong_shape_extra_nonfinite() {
        let (bytes, _) = edge_bytes(Quantization::F32);
        let id = |j: String| j;
        let missing = rewrite(
            &bytes,
            &mut |n, d, s, b| (n != "view.conv2.bias").then_some((d, s, b)),
            None,
            &id,
        );
        assert_eq!(err_of(&missing), "tensor `view.conv2.bias`: missing");

        let shape = rewrite(
            &bytes,
            &mut |n, d, s, b| {
                if n == "grasp_head.conv_angle.weight" {
                    let (r, c) = (s[0], s[1]);
                    Some((d, vec![c, r], b))
                } else {
                    Some((d, s, b))
                }
            },
            None,
            &id,
        );
        assert_eq!(
            err_of(&shape),
            "tensor `grasp_head.conv_angle.weight`: shape [13, 32], expected [32, 13]"
        );

        let dtype = rewrite(
            &bytes,
            &mut |n, d, s, b| {
                if n == "backbone.final.bias" {
                    Some((Dtype::I32, s, b))
                } else {
                    Some((d, s, b))
                }
            },
            None,
            &id,
        );
        assert!(err_of(&dtype).starts_with("tensor `backbone.final.bias`: dtype I32, expected F32"));

        let extra = rewrite(
            &bytes,
            &mut |_, d, s, b| Some((d, s, b)),
            Some((
                "backbone.bn0.running_mean",
                RawTensor {
                    dtype: Dtype::F32,
                    shape: vec![16],
                    data: vec![0; 64],
                },
            )),
            &id,
        );
        assert!(err_of(&extra).starts_with("tensor `backbone.bn0.running_mean`: unexpected tensor"));

        let nan = rewrite(
            &bytes,
            &mut |n, d, s, mut b| {
                if n == "view.conv1.weight" {
                    b[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        assert_eq!(
            err_of(&nan),
            "tensor `view.conv1.weight`: value [10] = NaN is not finite"
        );
    }

    #[test]
    fn refuses_bad_int8_scales_and_values() {
        let (bytes, _) = edge_bytes(Quantization::Int8PerChannel);
        let id = |j: String| j;
        let zero_scale = rewrite(
            &bytes,
            &mut |n, d, s, mut b| {
                if n == "backbone.conv0p1s1.weight_scale" {
                    b[4..8].copy_from_slice(&0f32.to_le_bytes());
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        assert_eq!(
            err_of(&zero_scale),
            "tensor `backbone.conv0p1s1.weight_scale`: scale [1] = 0 (must be finite and > 0)"
        );
        let m128 = rewrite(
            &bytes,
            &mut |n, d, s, mut b| {
                if n == "view.conv1.weight" {
                    b[3] = 0x80;
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        assert!(err_of(&m128).contains("-128 outside"));
        // An f32 weight in an int8 file.
        let (f32b, _) = edge_bytes(Quantization::F32);
        let mixed = rewrite(&f32b, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"f32\"", "\"int8-per-channel-symmetric\"")
        });
        assert!(err_of(&mixed)
            .starts_with("tensor `backbone.conv0p1s1.weight`: dtype F32, expected I8"));
    }

    #[test]
    fn refuses_bad_header() {
        let (bytes, _) = edge_bytes(Quantization::F32);
        let v2 = rewrite(&bytes, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"format_version\":1", "\"format_version\":2")
        });
        assert!(err_of(&v2).contains("unknown format_version 2"));
        let voxel = rewrite(&bytes, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"voxel_size\":0.005", "\"voxel_size\":-0.005")
        });
        assert!(
            err_of(&voxel).contains("voxel_size = -0.005"),
            "{}",
            err_of(&voxel)
        );
        let zero = rewrite(&bytes, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"num_seeds\":256", "\"num_seeds\":0")
        });
        assert!(err_of(&zero).contains("num_seeds = 0"));
        let nokey = rewrite(&bytes, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"token_dim\":32,", "")
        });
        assert!(
            err_of(&nokey).contains("missing field `token_dim`"),
            "{}",
            err_of(&nokey)
        );
        let quant = rewrite(&bytes, &mut |_, d, s, b| Some((d, s, b)), None, &|j| {
            j.replace("\"f32\"", "\"int4\"")
        });
        assert!(err_of(&quant).contains("int4"));
    }

    /// A file in the temp dir, removed on drop.
    struct TempFile(PathBuf);
    impl TempFile {
        fn new(tag: &str, bytes: &[u8]) -> Self {
            let p = std::env::temp_dir().join(format!(
                "econgrasp-model-{}-{tag}.safetensors",
                std::process::id()
            ));
            std::fs::write(&p, bytes).unwrap();
            TempFile(p)
        }
    }
    impl Drop for TempFile {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }

    /// Loading from a file (read tensor by tensor, never held whole) refuses exactly what
    /// loading from memory refuses, with the same reason (after the path), and reads the same
    /// layers; a file changed after loading is refused when a layer is read, not mis-read.
    #[test]
    fn file_load_refuses_and_reads_what_memory_load_does() {
        let (f32b, _) = edge_bytes(Quantization::F32);
        let (i8b, _) = edge_bytes(Quantization::Int8PerChannel);
        let id = |j: String| j;
        let nan = rewrite(
            &f32b,
            &mut |n, d, s, mut b| {
                if n == "backbone.block4.0.conv2.weight" {
                    // 1.8 MB: past the first read chunk, the index counts across chunks.
                    assert!(b.len() > READ_CHUNK + 4);
                    b[1_200_000..1_200_004].copy_from_slice(&f32::INFINITY.to_le_bytes());
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        let scale = rewrite(
            &i8b,
            &mut |n, d, s, mut b| {
                if n == "view.conv1.weight_scale" {
                    b[8..12].copy_from_slice(&(-1f32).to_le_bytes());
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        let m128 = rewrite(
            &i8b,
            &mut |n, d, s, mut b| {
                if n == "backbone.block8.0.conv2.weight" {
                    let l = b.len();
                    b[l - 1] = 0x80;
                }
                Some((d, s, b))
            },
            None,
            &id,
        );
        let missing = rewrite(
            &f32b,
            &mut |n, d, s, b| (n != "view.conv2.bias").then_some((d, s, b)),
            None,
            &id,
        );
        let mut padded = f32b.clone();
        padded.extend_from_slice(&[0; 8]);
        let mut huge = f32b.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        let bad: Vec<(&str, Vec<u8>)> = vec![
            ("empty", vec![]),
            ("short", vec![1, 2, 3]),
            ("half", f32b[..f32b.len() / 2].to_vec()),
            ("hundred", f32b[..100].to_vec()),
            ("huge", huge),
            ("padded", padded),
            ("nan", nan),
            ("scale", scale),
            ("m128", m128),
            ("missing", missing),
        ];
        for (tag, bytes) in &bad {
            let mem = err_of(bytes);
            let f = TempFile::new(tag, bytes);
            let file = Model::load(&f.0).unwrap_err().to_string();
            let prefix = format!("{}: ", f.0.display());
            assert_eq!(file.strip_prefix(&prefix).unwrap_or(&file), mem, "{tag}");
        }
        assert_eq!(
            err_of(&bad[6].1),
            "tensor `backbone.block4.0.conv2.weight`: value [300000] = inf is not finite"
        );

        for bytes in [&f32b, &i8b] {
            let f = TempFile::new("good", bytes);
            let file = Model::load(&f.0).unwrap();
            let mem = Model::from_bytes(bytes).unwrap();
            assert_eq!(file.file_bytes(), bytes.len());
            assert_eq!(file.config(), mem.config());
            assert_eq!(file.bytes_by_dtype(), mem.bytes_by_dtype());
            for s in layers(&ArchConfig::edge()) {
                let (a, b) = (file.read_layer(&s).unwrap(), mem.read_layer(&s).unwrap());
                assert_eq!(a.1, b.1);
                match (a.0, b.0) {
                    (Weights::F32(x), Weights::F32(y)) => assert_eq!(x, y),
                    (Weights::I8 { q, scale }, Weights::I8 { q: q2, scale: s2 }) => {
                        assert_eq!((q, scale), (q2, s2))
                    }
                    _ => panic!("{}: dtypes differ", s.name),
                }
            }
            // Changed on disk after loading: rewritten in place (same size, valid values, a new
            // modification time), then shorter.
            let spec = layer_spec(&ArchConfig::edge(), "view.conv1");
            let e = &file.tensors["view.conv1.bias"];
            let mut changed = bytes.to_vec();
            changed[e.start..e.start + 4].copy_from_slice(&0.5f32.to_le_bytes());
            std::fs::write(&f.0, &changed).unwrap();
            let later = std::time::SystemTime::now() + std::time::Duration::from_secs(5);
            std::fs::File::options()
                .write(true)
                .open(&f.0)
                .unwrap()
                .set_modified(later)
                .unwrap();
            let err = file.read_layer(&spec).unwrap_err().to_string();
            assert!(err.contains("changed since it was loaded"), "{err}");
            std::fs::write(&f.0, &bytes[..bytes.len() - 1]).unwrap();
            let err = file.read_layer(&spec).unwrap_err().to_string();
            assert!(err.contains("changed since it was loaded"), "{err}");
            assert!(file.tensor_f32("view.conv1.bias").is_none());
        }
    }

    #[test]
    fn provenance_survives_and_layer_checks_spec() {
        let mut h = new_header("edge", &ArchConfig::edge(), Quantization::F32);
        h.training = Some(serde_json::json!({"steps": 3}));
        h.extra.insert("note".into(), "hello".into());
        let (bytes, _) = model_bytes(&h, &mut test_weights).unwrap();
        let mut m = Model::from_bytes(&bytes).unwrap();
        assert_eq!(m.config(), &h);
        // Asking for a paper-sized layer from an edge file is refused, not mis-read.
        let spec = layer_spec(&ArchConfig::paper(), "view.conv1");
        let e = m.layer(&spec).unwrap_err().to_string();
        assert_eq!(
            e,
            "tensor `view.conv1.weight`: shape [128, 128] in the file, the caller expects [512, 512]"
        );
    }
}
