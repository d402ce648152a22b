//! The validating loader: [`Model::load`] checks header, version, config and every tensor's
//! presence, dtype, shape and values before anything is built from the file.

use super::*;
/// Where one tensor's bytes are in the file.
#[derive(Debug, Clone)]
pub(super) struct TensorEntry {
    dtype: Dtype,
    shape: Vec<usize>,
    /// Byte range in the whole file.
    pub(super) start: usize,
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
    pub(super) tensors: HashMap<String, TensorEntry>,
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
pub(super) const READ_CHUNK: usize = 1 << 20;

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
