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
pub mod state_dict;

pub use arch::{layers, ArchConfig, LayerKind, LayerSpec};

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

/// Where one tensor's bytes are in the file.
#[derive(Debug, Clone)]
struct TensorEntry {
    dtype: Dtype,
    shape: Vec<usize>,
    /// Byte range in the whole file.
    start: usize,
    end: usize,
}

/// Where a model's tensor bytes come from.
enum Storage {
    /// A model validated from memory ([`Model::from_bytes`]): the bytes, held.
    Memory(Vec<u8>),
    /// A model file ([`Model::load`]): read again, tensor by tensor, when a layer is asked for,
    /// so a process never holds the whole file next to the packed weights built from it.
    File {
        file: Mutex<File>,
        path: PathBuf,
        /// Modification time at loading: a file rewritten since is refused when read.
        modified: Option<std::time::SystemTime>,
    },
}

/// A loaded, validated model file: the config and the location of every tensor;
/// [`WeightSource::layer`] reads and decodes a layer on request (from the file for
/// [`Model::load`], which keeps it open but not in memory; from the held bytes for
/// [`Model::from_bytes`]).
pub struct Model {
    header: ModelHeader,
    data: Storage,
    len: usize,
    tensors: HashMap<String, TensorEntry>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("header", &self.header)
            .field("bytes", &self.len)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

/// Bytes read at a time when a file's tensors are validated (a multiple of 4: f32 values never
/// straddle two reads).
const READ_CHUNK: usize = 1 << 20;

/// The largest header safetensors accepts (its `MAX_HEADER_SIZE`).
const MAX_HEADER_SIZE: usize = 100_000_000;

/// What a tensor's values must satisfy.
#[derive(Debug, Clone, Copy)]
enum Values {
    /// F32, every value finite.
    Finite,
    /// F32 per-channel scales, finite and > 0.
    Scale,
    /// I8 in ±127.
    Int8,
}

/// Checks `b`, the part of tensor `name` that starts at element `first`.
fn check_values(name: &str, kind: Values, first: usize, b: &[u8]) -> Result<(), FormatError> {
    match kind {
        Values::Int8 => {
            if let Some(bad) = b.iter().find(|&&v| v as i8 == i8::MIN) {
                return Err(tensor_err(
                    name,
                    format!("int8 value {} outside the symmetric range ±127", *bad as i8),
                ));
            }
        }
        Values::Finite => {
            if let Some((i, v)) = f32s(b).enumerate().find(|(_, v)| !v.is_finite()) {
                let i = first + i;
                return Err(tensor_err(name, format!("value [{i}] = {v} is not finite")));
            }
        }
        Values::Scale => {
            if let Some((i, v)) = f32s(b)
                .enumerate()
                .find(|(_, v)| !(v.is_finite() && *v > 0.0))
            {
                let i = first + i;
                return Err(tensor_err(
                    name,
                    format!("scale [{i}] = {v} (must be finite and > 0)"),
                ));
            }
        }
    }
    Ok(())
}

/// Turns a safetensors header failure into a message that says what is wrong with the file:
/// `len` bytes in all, header length field `n`, `header` the header bytes when they were read.
fn describe_parse_error(
    len: usize,
    n: u64,
    header: Option<&[u8]>,
    e: safetensors::SafeTensorError,
) -> FormatError {
    use safetensors::SafeTensorError as E;
    match e {
        E::HeaderTooLarge | E::InvalidHeaderLength => {
            if n > (len as u64).saturating_sub(8) && n <= MAX_HEADER_SIZE as u64 {
                invalid(format!(
                    "truncated file: the header declares {n} bytes but only {} follow",
                    len - 8
                ))
            } else {
                invalid(format!(
                    "not a safetensors model file: header length field is {n} (file is {len} bytes; garbage or wrong format?)"
                ))
            }
        }
        E::InvalidHeader(_) | E::InvalidHeaderDeserialization(_) | E::JsonError(_) => invalid(
            format!("not a safetensors model file: the header is not valid JSON ({e})"),
        ),
        E::MetadataIncompleteBuffer => {
            // Find how many bytes the header says the tensors need.
            let need = header
                .and_then(|h| std::str::from_utf8(h).ok())
                .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok())
                .and_then(|v| {
                    v.as_object().map(|o| {
                        o.iter()
                            .filter(|(k, _)| k.as_str() != "__metadata__")
                            .filter_map(|(_, t)| t["data_offsets"][1].as_u64())
                            .max()
                            .unwrap_or(0)
                    })
                });
            let have = len as u64 - 8 - n;
            match need {
                Some(need) if need > have => invalid(format!(
                    "truncated file: the tensors need {need} data bytes but only {have} are present"
                )),
                Some(need) => invalid(format!(
                    "corrupt file: {have} data bytes but the tensors cover only {need}"
                )),
                None => invalid(format!("corrupt file: {e}")),
            }
        }
        other => invalid(format!("corrupt safetensors file: {other}")),
    }
}

/// The safetensors header as its reader parses it (`HashMetadata`, private there).
#[derive(Deserialize)]
struct RawHeader {
    #[serde(rename = "__metadata__")]
    metadata: Option<HashMap<String, String>>,
    #[serde(flatten)]
    tensors: HashMap<String, safetensors::tensor::TensorInfo>,
}

/// The header length `n` of a file of `len ≥ 8` bytes that starts with `first8`: the checks of
/// `SafeTensors::read_metadata` that need only the length.
fn header_size(len: usize, first8: [u8; 8]) -> Result<usize, FormatError> {
    use safetensors::SafeTensorError as E;
    let n64 = u64::from_le_bytes(first8);
    let fail = |e| describe_parse_error(len, n64, None, e);
    let n: usize = n64.try_into().map_err(|_| fail(E::HeaderTooLarge))?;
    if n > MAX_HEADER_SIZE {
        return Err(fail(E::HeaderTooLarge));
    }
    match n.checked_add(8) {
        Some(stop) if stop <= len => Ok(n),
        _ => Err(fail(E::InvalidHeaderLength)),
    }
}

/// The rest of `SafeTensors::read_metadata` on the `n` header bytes of a `len`-byte file: valid
/// JSON, contiguous offsets, sizes matching the shapes, and data filling the file exactly.
fn parse_metadata(
    len: usize,
    n: usize,
    header: &[u8],
) -> Result<safetensors::tensor::Metadata, FormatError> {
    use safetensors::SafeTensorError as E;
    let fail = |e| describe_parse_error(len, n as u64, Some(header), e);
    let s = std::str::from_utf8(header).map_err(|e| fail(E::InvalidHeader(e)))?;
    let raw: RawHeader =
        serde_json::from_str(s).map_err(|e| fail(E::InvalidHeaderDeserialization(e)))?;
    let mut tensors: Vec<_> = raw.tensors.into_iter().collect();
    tensors.sort_by_key(|(_, t)| t.data_offsets);
    let meta = safetensors::tensor::Metadata::new(raw.metadata, tensors).map_err(fail)?;
    if meta.data_len() + 8 + n != len {
        return Err(fail(E::MetadataIncompleteBuffer));
    }
    Ok(meta)
}

/// The refusals of files too short to hold the header length.
fn check_length(len: usize) -> Result<(), FormatError> {
    if len == 0 {
        return Err(invalid("empty file (0 bytes): not a model"));
    }
    if len < 8 {
        return Err(invalid(format!(
            "file too short ({len} bytes) for a safetensors header"
        )));
    }
    Ok(())
}

impl Model {
    /// Reads and validates a model file. The file is read once, a piece at a time, to check
    /// everything; it stays open, and each layer is read again when it is asked for, so the
    /// whole file is never held in memory. A file changed since (size or modification time)
    /// is refused then, and the values read are checked again.
    pub fn load(path: &Path) -> Result<Model, FormatError> {
        let with_path = |e: FormatError| match e {
            FormatError::Invalid(m) => invalid(format!("{}: {m}", path.display())),
            t => t,
        };
        let io = |what: &str, e: std::io::Error| {
            invalid(format!("cannot {what} {}: {e}", path.display()))
        };
        let mut file = File::open(path).map_err(|e| io("open", e))?;
        let stat = file.metadata().map_err(|e| io("stat", e))?;
        let len = stat.len() as usize;
        check_length(len).map_err(with_path)?;
        let mut first8 = [0u8; 8];
        file.read_exact(&mut first8).map_err(|e| io("read", e))?;
        let n = header_size(len, first8).map_err(with_path)?;
        let mut header = vec![0u8; n];
        file.read_exact(&mut header).map_err(|e| io("read", e))?;
        let meta = parse_metadata(len, n, &header).map_err(with_path)?;
        drop(header);
        let data = Storage::File {
            file: Mutex::new(file),
            path: path.to_path_buf(),
            modified: stat.modified().ok(),
        };
        Self::from_metadata(meta, n, len, data).map_err(with_path)
    }

    /// Validates a model held in memory (copied once).
    pub fn from_bytes(bytes: &[u8]) -> Result<Model, FormatError> {
        let len = bytes.len();
        check_length(len)?;
        let n = header_size(len, bytes[..8].try_into().expect("8 bytes"))?;
        let meta = parse_metadata(len, n, &bytes[8..8 + n])?;
        Self::from_metadata(meta, n, len, Storage::Memory(bytes.to_vec()))
    }

    /// Checks the config and every tensor of a parsed header (`n` bytes) of a `len`-byte model.
    fn from_metadata(
        meta: safetensors::tensor::Metadata,
        n: usize,
        len: usize,
        data: Storage,
    ) -> Result<Model, FormatError> {
        let data_start = 8 + n;
        let header = parse_header(meta.metadata())?;
        validate_arch(&header.arch)?;

        let mut tensors = HashMap::new();
        for (name, info) in meta.tensors() {
            tensors.insert(
                name.clone(),
                TensorEntry {
                    dtype: info.dtype,
                    shape: info.shape.clone(),
                    start: data_start + info.data_offsets.0,
                    end: data_start + info.data_offsets.1,
                },
            );
        }
        let model = Model {
            header,
            data,
            len,
            tensors,
        };
        model.validate_tensors()?;
        Ok(model)
    }

    /// Every expected tensor present with the right dtype, shape and values; nothing else.
    fn validate_tensors(&self) -> Result<(), FormatError> {
        let int8 = self.header.quantization == Quantization::Int8PerChannel;
        let mut expected = std::collections::HashSet::new();
        let mut buf = Vec::new();
        for spec in layers(&self.header.arch) {
            let wname = format!("{}.weight", spec.name);
            let wshape = spec.weight_shape();
            if int8 && spec.quantizable() {
                let w = self.entry(&wname, Dtype::I8, &wshape)?;
                self.check_tensor(&wname, w, Values::Int8, &mut buf)?;
                let sname = format!("{}.weight_scale", spec.name);
                let s = self.entry(&sname, Dtype::F32, &[spec.cout])?;
                self.check_tensor(&sname, s, Values::Scale, &mut buf)?;
                expected.insert(wname);
                expected.insert(sname);
            } else {
                let w = self.entry(&wname, Dtype::F32, &wshape)?;
                self.check_tensor(&wname, w, Values::Finite, &mut buf)?;
                expected.insert(wname);
            }
            let bname = format!("{}.bias", spec.name);
            let b = self.entry(&bname, Dtype::F32, &[spec.cout])?;
            self.check_tensor(&bname, b, Values::Finite, &mut buf)?;
            expected.insert(bname);
        }
        if self.tensors.len() != expected.len() {
            let mut extra: Vec<&String> = self
                .tensors
                .keys()
                .filter(|k| !expected.contains(k.as_str()))
                .collect();
            extra.sort();
            if let Some(name) = extra.first() {
                return Err(tensor_err(
                    name,
                    format!(
                        "unexpected tensor (not in the layer list of this config with quantization {})",
                        self.header.quantization
                    ),
                ));
            }
        }
        Ok(())
    }

    fn entry(
        &self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<&TensorEntry, FormatError> {
        let e = self
            .tensors
            .get(name)
            .ok_or_else(|| tensor_err(name, "missing"))?;
        if e.dtype != dtype {
            return Err(tensor_err(
                name,
                format!(
                    "dtype {:?}, expected {:?} (quantization {})",
                    e.dtype, dtype, self.header.quantization
                ),
            ));
        }
        if e.shape != shape {
            return Err(tensor_err(
                name,
                format!("shape {:?}, expected {:?}", e.shape, shape),
            ));
        }
        Ok(e)
    }

    /// Checks every value of tensor `name` (read `READ_CHUNK` bytes at a time from a file).
    fn check_tensor(
        &self,
        name: &str,
        e: &TensorEntry,
        kind: Values,
        buf: &mut Vec<u8>,
    ) -> Result<(), FormatError> {
        let size = match kind {
            Values::Int8 => 1,
            Values::Finite | Values::Scale => 4,
        };
        let mut at = e.start;
        while at < e.end {
            let to = e.end.min(at + READ_CHUNK);
            let b = self.read(name, at, to, buf)?;
            check_values(name, kind, (at - e.start) / size, b)?;
            at = to;
        }
        Ok(())
    }

    /// Bytes `start..end` of the file: borrowed from the held bytes, or read into `buf`.
    fn read<'a>(
        &'a self,
        name: &str,
        start: usize,
        end: usize,
        buf: &'a mut Vec<u8>,
    ) -> Result<&'a [u8], FormatError> {
        use std::io::{Seek, SeekFrom};
        match &self.data {
            Storage::Memory(b) => Ok(&b[start..end]),
            Storage::File {
                file,
                path,
                modified,
            } => {
                let io = |e: std::io::Error| {
                    tensor_err(name, format!("cannot read {}: {e}", path.display()))
                };
                let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
                let stat = f.metadata().map_err(io)?;
                let now = stat.len();
                if now != self.len as u64 || stat.modified().ok() != *modified {
                    return Err(tensor_err(
                        name,
                        format!(
                            "{} changed since it was loaded ({} bytes, now {now})",
                            path.display(),
                            self.len
                        ),
                    ));
                }
                buf.clear();
                buf.resize(end - start, 0);
                f.seek(SeekFrom::Start(start as u64)).map_err(io)?;
                f.read_exact(buf).map_err(io)?;
                Ok(&buf[..])
            }
        }
    }

    /// A whole tensor's bytes; values checked again when they come from the file (it may have
    /// changed since it was validated).
    fn tensor_bytes<'a>(
        &'a self,
        name: &str,
        e: &TensorEntry,
        kind: Values,
        buf: &'a mut Vec<u8>,
    ) -> Result<&'a [u8], FormatError> {
        let b = self.read(name, e.start, e.end, buf)?;
        if matches!(self.data, Storage::File { .. }) {
            check_values(name, kind, 0, b)?;
        }
        Ok(b)
    }

    /// An F32 tensor's values.
    fn read_f32(&self, name: &str, kind: Values) -> Result<Vec<f32>, FormatError> {
        let e = self
            .tensors
            .get(name)
            .ok_or_else(|| tensor_err(name, "missing"))?;
        if e.dtype != Dtype::F32 {
            return Err(tensor_err(
                name,
                format!("dtype {:?}, expected F32", e.dtype),
            ));
        }
        let mut buf = Vec::new();
        Ok(f32s(self.tensor_bytes(name, e, kind, &mut buf)?).collect())
    }

    /// The architecture of this model.
    pub fn arch(&self) -> &ArchConfig {
        &self.header.arch
    }

    /// The whole config header (preset, quantization, provenance).
    pub fn config(&self) -> &ModelHeader {
        &self.header
    }

    pub fn preset(&self) -> &str {
        &self.header.preset
    }

    pub fn quantization(&self) -> Quantization {
        self.header.quantization
    }

    /// Size of the file in bytes.
    pub fn file_bytes(&self) -> usize {
        self.len
    }

    /// Number of tensors in the file.
    pub fn tensor_count(&self) -> usize {
        self.tensors.len()
    }

    /// Values stored in the file (weights and biases after BN folding; scales not counted).
    pub fn stored_parameters(&self) -> usize {
        self.tensors
            .iter()
            .filter(|(k, _)| !k.ends_with(".weight_scale"))
            .map(|(_, e)| e.shape.iter().product::<usize>())
            .sum()
    }

    /// Trainable parameters of the unfolded network this file came from.
    pub fn trainable_parameters(&self) -> usize {
        arch::unfolded_params(&self.header.arch)
    }

    /// Tensor data bytes per dtype name (`"F32"`, `"I8"`), sorted by name.
    pub fn bytes_by_dtype(&self) -> Vec<(String, usize)> {
        let mut m: std::collections::BTreeMap<String, usize> = Default::default();
        for e in self.tensors.values() {
            *m.entry(format!("{:?}", e.dtype)).or_default() += e.end - e.start;
        }
        m.into_iter().collect()
    }

    /// One tensor's f32 values (for tools and tests), `None` if absent, not F32, or no longer
    /// readable from the file.
    pub fn tensor_f32(&self, name: &str) -> Option<Vec<f32>> {
        let kind = match name.ends_with(".weight_scale") {
            true => Values::Scale,
            false => Values::Finite,
        };
        self.read_f32(name, kind).ok()
    }

    fn spec_matches(&self, spec: &LayerSpec) -> Result<(), FormatError> {
        let wname = format!("{}.weight", spec.name);
        let e = self
            .tensors
            .get(&wname)
            .ok_or_else(|| tensor_err(&wname, "missing (layer not in this model)"))?;
        if e.shape != spec.weight_shape() {
            return Err(tensor_err(
                &wname,
                format!(
                    "shape {:?} in the file, the caller expects {:?}",
                    e.shape,
                    spec.weight_shape()
                ),
            ));
        }
        Ok(())
    }
}

impl Model {
    /// Decodes one layer's weight and bias (the spec must match the file's shape).
    pub fn read_layer(&self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
        self.spec_matches(spec)?;
        let wname = format!("{}.weight", spec.name);
        let we = &self.tensors[&wname];
        let mut buf = Vec::new();
        let w = match we.dtype {
            Dtype::F32 => Weights::F32(
                f32s(self.tensor_bytes(&wname, we, Values::Finite, &mut buf)?).collect(),
            ),
            Dtype::I8 => {
                let q = self
                    .tensor_bytes(&wname, we, Values::Int8, &mut buf)?
                    .iter()
                    .map(|&b| b as i8)
                    .collect();
                let sname = format!("{}.weight_scale", spec.name);
                Weights::I8 {
                    q,
                    scale: self.read_f32(&sname, Values::Scale)?,
                }
            }
            d => return Err(tensor_err(&wname, format!("unsupported dtype {d:?}"))),
        };
        drop(buf);
        let bias = self.read_f32(&format!("{}.bias", spec.name), Values::Finite)?;
        Ok((w, bias))
    }
}

// Implemented on a shared reference: building the network only reads the file.
impl WeightSource for &Model {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
        Model::read_layer(self, spec)
    }
}

impl WeightSource for Model {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
        self.read_layer(spec)
    }
}

/// Little-endian f32 values of a byte slice.
fn f32s(b: &[u8]) -> impl Iterator<Item = f32> + '_ {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

fn parse_header(meta: &Option<HashMap<String, String>>) -> Result<ModelHeader, FormatError> {
    let s = meta
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .ok_or_else(|| {
            invalid(format!(
                "not an econgrasp model: no `{METADATA_KEY}` entry in the safetensors metadata"
            ))
        })?;
    let v: serde_json::Value = serde_json::from_str(s)
        .map_err(|e| invalid(format!("config `{METADATA_KEY}` is not valid JSON: {e}")))?;
    match v.get("format_version").and_then(|x| x.as_u64()) {
        Some(ver) if ver == FORMAT_VERSION as u64 => {}
        Some(ver) => {
            return Err(invalid(format!(
                "unknown format_version {ver} (this runtime reads version {FORMAT_VERSION})"
            )))
        }
        None => return Err(invalid("config: missing or non-integer `format_version`")),
    }
    serde_json::from_value(v).map_err(|e| invalid(format!("config: {e}")))
}

/// A [`WeightSource`] that hands out `S`'s f32 matrices quantized per output channel, as the
/// int8 writer stores them (LayerNorm vectors stay f32): the int8 network of any f32 source,
/// without a file in between.
pub struct Quantized<S>(pub S);

impl<S: WeightSource> WeightSource for Quantized<S> {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
        let (w, b) = self.0.layer(spec)?;
        Ok(match w {
            Weights::F32(v) if spec.quantizable() => {
                let (q, scale) = quantize_per_channel(&v, spec.cout);
                (Weights::I8 { q, scale }, b)
            }
            w => (w, b),
        })
    }
}

/// Quantizes a `[.., cout]` row-major matrix per output channel (the last axis):
/// `s_o = max|w_o| / 127` (1 for an all-zero column), `q = clamp(round(w / s_o), ±127)`.
pub fn quantize_per_channel(w: &[f32], cout: usize) -> (Vec<i8>, Vec<f32>) {
    assert!(
        w.len().checked_rem(cout) == Some(0),
        "length is not a multiple of cout"
    );
    let mut amax = vec![0f32; cout];
    for row in w.chunks_exact(cout) {
        for (m, &v) in amax.iter_mut().zip(row) {
            *m = m.max(v.abs());
        }
    }
    let scale: Vec<f32> = amax
        .iter()
        .map(|&m| if m > 0.0 { m / 127.0 } else { 1.0 })
        .collect();
    let q = w
        .chunks_exact(cout)
        .flat_map(|row| {
            row.iter()
                .zip(&scale)
                .map(|(&v, &s)| (v / s).round().clamp(-127.0, 127.0) as i8)
        })
        .collect();
    (q, scale)
}

/// Int8 error of one layer: largest |w − q·s| and that divided by the largest |w|.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QuantError {
    pub layer: String,
    pub max_abs: f32,
    pub max_rel: f32,
}

/// What [`write_model`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct WriteReport {
    pub bytes: usize,
    pub tensors: usize,
    /// Weights and biases stored (after BN folding).
    pub stored_parameters: usize,
    /// Trainable parameters of the unfolded network.
    pub trainable_parameters: usize,
    /// Per-layer int8 error (empty for f32 files).
    pub quant_errors: Vec<QuantError>,
}

struct RawTensor {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl safetensors::View for &RawTensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The weights of one layer, BN folded: `weight` in [`LayerSpec::weight_shape`] order, `bias [cout]`.
pub type LayerWeights = (Vec<f32>, Vec<f32>);

/// Serialises a model into the bytes of a file. `layer_weights` gives every layer's BN-folded
/// f32 weight and bias; `header.quantization` decides how they are stored. The result is
/// validated by the loader before it is returned, so a writer bug cannot produce a bad file.
pub fn model_bytes(
    header: &ModelHeader,
    layer_weights: &mut dyn FnMut(&LayerSpec) -> LayerWeights,
) -> Result<(Vec<u8>, WriteReport), FormatError> {
    if header.format_version != FORMAT_VERSION {
        return Err(invalid(format!(
            "cannot write format_version {}",
            header.format_version
        )));
    }
    validate_arch(&header.arch)?;
    let int8 = header.quantization == Quantization::Int8PerChannel;
    let mut raw: Vec<(String, RawTensor)> = Vec::new();
    let mut quant_errors = Vec::new();
    let mut stored = 0usize;
    for spec in layers(&header.arch) {
        let (w, b) = layer_weights(&spec);
        let shape = spec.weight_shape();
        let wname = format!("{}.weight", spec.name);
        let bname = format!("{}.bias", spec.name);
        if w.len() != shape.iter().product::<usize>() {
            return Err(tensor_err(
                &wname,
                format!(
                    "{} values given, shape {shape:?} needs {}",
                    w.len(),
                    shape.iter().product::<usize>()
                ),
            ));
        }
        if b.len() != spec.cout {
            return Err(tensor_err(
                &bname,
                format!("{} values given, expected {}", b.len(), spec.cout),
            ));
        }
        if let Some(v) = w.iter().chain(&b).find(|v| !v.is_finite()) {
            return Err(tensor_err(&spec.name, format!("non-finite value {v}")));
        }
        stored += w.len() + b.len();
        if int8 && spec.quantizable() {
            let (q, scale) = quantize_per_channel(&w, spec.cout);
            let (mut max_abs, mut wmax) = (0f32, 0f32);
            for (i, (&wv, &qv)) in w.iter().zip(&q).enumerate() {
                max_abs = max_abs.max((wv - qv as f32 * scale[i % spec.cout]).abs());
                wmax = wmax.max(wv.abs());
            }
            quant_errors.push(QuantError {
                layer: spec.name.clone(),
                max_abs,
                max_rel: if wmax > 0.0 { max_abs / wmax } else { 0.0 },
            });
            raw.push((
                wname,
                RawTensor {
                    dtype: Dtype::I8,
                    shape,
                    data: q.iter().map(|&v| v as u8).collect(),
                },
            ));
            raw.push((
                format!("{}.weight_scale", spec.name),
                RawTensor {
                    dtype: Dtype::F32,
                    shape: vec![spec.cout],
                    data: f32_bytes(&scale),
                },
            ));
        } else {
            raw.push((
                wname,
                RawTensor {
                    dtype: Dtype::F32,
                    shape,
                    data: f32_bytes(&w),
                },
            ));
        }
        raw.push((
            bname,
            RawTensor {
                dtype: Dtype::F32,
                shape: vec![spec.cout],
                data: f32_bytes(&b),
            },
        ));
    }
    let json = serde_json::to_string(header).map_err(|e| invalid(format!("config: {e}")))?;
    let meta = HashMap::from([(METADATA_KEY.to_string(), json)]);
    let tensors = raw.len();
    let bytes = safetensors::serialize(raw.iter().map(|(n, t)| (n.as_str(), t)), Some(meta))
        .map_err(|e| invalid(format!("serialising: {e}")))?;
    drop(raw);
    let check = Model::from_bytes(&bytes)?;
    let report = WriteReport {
        bytes: bytes.len(),
        tensors,
        stored_parameters: stored,
        trainable_parameters: check.trainable_parameters(),
        quant_errors,
    };
    Ok((bytes, report))
}

/// Builds the header for a new file.
pub fn new_header(preset: &str, arch: &ArchConfig, quantization: Quantization) -> ModelHeader {
    ModelHeader {
        format_version: FORMAT_VERSION,
        preset: preset.to_string(),
        arch: arch.clone(),
        quantization,
        created_by: Some(format!("econgrasp {}", env!("CARGO_PKG_VERSION"))),
        training: None,
        extra: Default::default(),
    }
}

/// Writes a model file (see [`model_bytes`]); used by `exporter init`, `export` and `import`.
pub fn write_model(
    path: &Path,
    header: &ModelHeader,
    layer_weights: &mut dyn FnMut(&LayerSpec) -> LayerWeights,
) -> Result<WriteReport, FormatError> {
    let (bytes, report) = model_bytes(header, layer_weights)?;
    // Written beside and renamed: the file appears whole or not at all.
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, &bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            invalid(format!("cannot write {}: {e}", path.display()))
        })?;
    Ok(report)
}

/// A deterministic weight formula for tests: small values that differ per layer and element.
#[doc(hidden)]
pub fn test_weights(spec: &LayerSpec) -> LayerWeights {
    let n: usize = spec.weight_shape().iter().product();
    let seed = spec
        .name
        .bytes()
        .fold(17u32, |h, b| h.wrapping_mul(31).wrapping_add(b as u32));
    let w = (0..n)
        .map(|i| {
            let h = (i as u32).wrapping_mul(2654435761).wrapping_add(seed);
            ((h >> 8) % 2001) as f32 / 1000.0 - 1.0
        })
        .map(|v| v * 0.1)
        .collect();
    let b = (0..spec.cout).map(|o| 0.001 * o as f32).collect();
    (w, b)
}

#[cfg(test)]
mod tests {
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
