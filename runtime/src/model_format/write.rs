//! The writer: model files from per-layer weights (every file it writes is loaded back and
//! checked before it is returned).

use super::*;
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

pub(super) struct RawTensor {
    pub(super) dtype: Dtype,
    pub(super) shape: Vec<usize>,
    pub(super) data: Vec<u8>,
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
