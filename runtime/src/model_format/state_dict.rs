//! The reference code's PyTorch state dict as the runtime's layers: the one place that knows
//! the official module paths (spec/economicgrasp.md §1.3). `exporter import` reads the released
//! checkpoints through it, and the golden-fixture tests serve their formula weights through it.
//!
//! - Backbone (`backbone.*`, MinkowskiEngine): kernels `{conv}.kernel` are already in the
//!   format's layout, `[k³, in, out]`, and `[in, out]` for the 1×1 convolutions; the BatchNorm
//!   after a convolution is `bn{N}` / `bntr{N}` (stem and up-sampling), `{block}.norm{1,2}` and
//!   `{block}.downsample.1` (the 1×1 shortcut is `downsample.0`); `final` has a bias `[1, out]`.
//! - Heads: PyTorch's Conv1d, Conv2d and Linear weights `[out, in, 1…]` are transposed to
//!   `[in, out]`; a shared-MLP layer is `{layer}.conv.weight` with BatchNorm `{layer}.bn.bn`;
//!   LayerNorms are `{norm}.{weight,bias}`.
//!
//! BatchNorm (eps 1e-5, both libraries' default) is folded into the layer before it, so the
//! result is what a model file stores. Every key a layer reads is marked; [`StateDict::unused`]
//! lists the rest (an importer refuses a state dict with keys it does not understand).

use super::{tensor_err, FormatError, LayerKind, LayerSpec, WeightSource};
use crate::kernels::Weights;
use crate::nn::fold_batch_norm;
use std::collections::{BTreeSet, HashMap};

/// BatchNorm's epsilon in MinkowskiEngine and PyTorch (their default, used by the paper).
pub const BN_EPS: f64 = 1e-5;

/// The PyTorch key prefix of a model saved from `nn.DataParallel`; accepted and dropped.
pub const DATA_PARALLEL_PREFIX: &str = "module.";

/// Tensors by state-dict key: shape and values (f32, row-major).
#[derive(Debug, Default)]
pub struct StateDict {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    used: BTreeSet<String>,
}

/// How a layer's weight is stored in the state dict.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// MinkowskiEngine's kernel: the format's own layout.
    Kernel,
    /// PyTorch `[out, in, 1…]`: transposed.
    OutIn,
    /// A vector (LayerNorm gamma).
    Vector,
}

/// The state-dict keys of one layer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerKeys {
    pub weight: String,
    /// The layer's own bias (layers without BatchNorm).
    pub bias: Option<String>,
    /// The BatchNorm module after the layer: `{bn}.weight`, `.bias`, `.running_mean`,
    /// `.running_var` and (ignored) `.num_batches_tracked`.
    pub bn: Option<String>,
    layout: Layout,
}

/// The state-dict keys of layer `spec`.
pub fn layer_keys(spec: &LayerSpec) -> LayerKeys {
    let n = &spec.name;
    if let Some(name) = n.strip_prefix("backbone.") {
        let bn = if let Some(block) = name.strip_suffix(".downsample") {
            let w = format!("{n}.0.kernel");
            let bn = format!("backbone.{block}.downsample.1.bn");
            return LayerKeys {
                weight: w,
                bias: None,
                bn: Some(bn),
                layout: Layout::Kernel,
            };
        } else if let Some(block) = name.strip_suffix(".conv1") {
            format!("backbone.{block}.norm1.bn")
        } else if let Some(block) = name.strip_suffix(".conv2") {
            format!("backbone.{block}.norm2.bn")
        } else if let Some(rest) = name.strip_prefix("convtr") {
            format!("backbone.bntr{}.bn", &rest[..1])
        } else if let Some(rest) = name.strip_prefix("conv") {
            format!("backbone.bn{}.bn", &rest[..1])
        } else {
            String::new()
        };
        return LayerKeys {
            weight: format!("{n}.kernel"),
            bias: (!spec.bn).then(|| format!("{n}.bias")),
            bn: spec.bn.then_some(bn),
            layout: Layout::Kernel,
        };
    }
    if spec.kind == LayerKind::LayerNorm {
        return LayerKeys {
            weight: format!("{n}.weight"),
            bias: Some(format!("{n}.bias")),
            bn: None,
            layout: Layout::Vector,
        };
    }
    if spec.bn {
        return LayerKeys {
            weight: format!("{n}.conv.weight"),
            bias: None,
            bn: Some(format!("{n}.bn.bn")),
            layout: Layout::OutIn,
        };
    }
    LayerKeys {
        weight: format!("{n}.weight"),
        bias: Some(format!("{n}.bias")),
        bn: None,
        layout: Layout::OutIn,
    }
}

impl StateDict {
    /// Adds a tensor under its key (a `module.` prefix is dropped). Refuses non-finite values
    /// and a key given twice.
    pub fn insert(
        &mut self,
        key: &str,
        shape: Vec<usize>,
        values: Vec<f32>,
    ) -> Result<(), FormatError> {
        let key = key.strip_prefix(DATA_PARALLEL_PREFIX).unwrap_or(key);
        if shape.iter().product::<usize>() != values.len() {
            return Err(tensor_err(
                key,
                format!("shape {shape:?} but {} values", values.len()),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(tensor_err(
                key,
                format!("value {} at index {i} is not finite", values[i]),
            ));
        }
        if self
            .tensors
            .insert(key.to_string(), (shape, values))
            .is_some()
        {
            return Err(tensor_err(key, "given twice (with and without `module.`?)"));
        }
        Ok(())
    }

    /// A key that holds no values the network needs (`num_batches_tracked`): marked as known.
    pub fn insert_ignored(&mut self, key: &str) {
        let key = key.strip_prefix(DATA_PARALLEL_PREFIX).unwrap_or(key);
        self.used.insert(key.to_string());
    }

    /// Takes a tensor out (its key counts as never given).
    pub fn remove(&mut self, key: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        self.tensors.remove(key)
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Keys no layer read so far, sorted.
    pub fn unused(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self
            .tensors
            .keys()
            .filter(|k| !self.used.contains(*k))
            .map(String::as_str)
            .collect();
        v.sort_unstable();
        v
    }

    fn take(&mut self, key: &str, want: &[usize]) -> Result<Vec<f32>, FormatError> {
        let (shape, v) = self
            .tensors
            .get(key)
            .ok_or_else(|| tensor_err(key, "missing from the state dict"))?;
        if shape.as_slice() != want {
            return Err(tensor_err(
                key,
                format!("shape {shape:?}, expected {want:?}"),
            ));
        }
        self.used.insert(key.to_string());
        Ok(v.clone())
    }

    /// A weight of PyTorch layout `[out, in, 1…]` (Conv1d, Conv2d, Linear), transposed.
    fn take_out_in(&mut self, key: &str, cin: usize, cout: usize) -> Result<Vec<f32>, FormatError> {
        let ones = self
            .tensors
            .get(key)
            .map_or(0, |(s, _)| s.len().saturating_sub(2).min(2));
        let mut want = vec![cout, cin];
        want.extend(std::iter::repeat_n(1, ones));
        let w = self.take(key, &want)?;
        Ok((0..cin * cout)
            .map(|j| w[(j % cout) * cin + j / cout])
            .collect())
    }

    /// A bias `[cout]`; MinkowskiEngine's `[1, cout]` too.
    fn take_bias(&mut self, key: &str, cout: usize) -> Result<Vec<f32>, FormatError> {
        let row = self.tensors.get(key).is_some_and(|(s, _)| s.len() == 2);
        let want = if row { vec![1, cout] } else { vec![cout] };
        self.take(key, &want)
    }
}

impl WeightSource for StateDict {
    fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
        let k = layer_keys(spec);
        let (cin, cout) = (spec.cin, spec.cout);
        let mut w = match k.layout {
            Layout::Kernel => self.take(&k.weight, &spec.weight_shape())?,
            Layout::OutIn => self.take_out_in(&k.weight, cin, cout)?,
            Layout::Vector => self.take(&k.weight, &[cout])?,
        };
        let bias = match (&k.bias, &k.bn) {
            (_, Some(bn)) => {
                let mut p = |s: &str| self.take(&format!("{bn}.{s}"), &[cout]);
                let (g, b, m, v) = (
                    p("weight")?,
                    p("bias")?,
                    p("running_mean")?,
                    p("running_var")?,
                );
                if let Some(i) = v.iter().position(|&x| x < 0.0) {
                    return Err(tensor_err(
                        &format!("{bn}.running_var"),
                        format!("negative variance {} at channel {i}", v[i]),
                    ));
                }
                self.used.insert(format!("{bn}.num_batches_tracked"));
                fold_batch_norm(&mut w, None, &g, &b, &m, &v, BN_EPS)
            }
            (Some(b), None) => self.take_bias(b, cout)?,
            (None, None) => unreachable!("every layer has a bias or a BatchNorm"),
        };
        Ok((Weights::F32(w), bias))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model_format::{layer_spec, ArchConfig};

    #[test]
    fn keys_follow_the_official_module_paths() {
        let c = ArchConfig::paper();
        let k = |n: &str| layer_keys(&layer_spec(&c, n));
        assert_eq!(k("backbone.conv0p1s1").bn.unwrap(), "backbone.bn0.bn");
        assert_eq!(k("backbone.convtr4p16s2").bn.unwrap(), "backbone.bntr4.bn");
        assert_eq!(
            k("backbone.block2.0.downsample").weight,
            "backbone.block2.0.downsample.0.kernel"
        );
        assert_eq!(
            k("backbone.block2.0.conv2").bn.unwrap(),
            "backbone.block2.0.norm2.bn"
        );
        assert_eq!(k("backbone.final").bias.unwrap(), "backbone.final.bias");
        assert_eq!(
            k("cy_group.mlps.layer0").weight,
            "cy_group.mlps.layer0.conv.weight"
        );
        assert_eq!(k("view.conv2").bias.unwrap(), "view.conv2.bias");
    }

    #[test]
    fn transposes_folds_and_names_what_is_wrong() {
        let c = ArchConfig::edge();
        let spec = layer_spec(&c, "grasp_head.conv_width");
        let (cin, cout) = (spec.cin, spec.cout);
        let mut sd = StateDict::default();
        let w: Vec<f32> = (0..cin * cout).map(|i| i as f32).collect();
        sd.insert("module.grasp_head.conv_width.weight", vec![cout, cin, 1], w)
            .unwrap();
        sd.insert("grasp_head.conv_width.bias", vec![cout], vec![0.5; cout])
            .unwrap();
        sd.insert("extra", vec![1], vec![0.0]).unwrap();
        let (Weights::F32(got), b) = sd.layer(&spec).unwrap() else {
            panic!("f32 weights")
        };
        // [out=1, in] transposed to [in, out=1] is the same sequence.
        assert_eq!(got[3], 3.0);
        assert_eq!(b, vec![0.5]);
        assert_eq!(sd.unused(), vec!["extra"]);

        let mut sd = StateDict::default();
        sd.insert(
            "grasp_head.conv_width.weight",
            vec![cin, cout],
            vec![0.0; cin],
        )
        .unwrap();
        let e = sd.layer(&spec).unwrap_err().to_string();
        assert!(
            e.contains("grasp_head.conv_width.weight") && e.contains("expected"),
            "{e}"
        );
        let e = StateDict::default()
            .insert("x", vec![2], vec![1.0, f32::NAN])
            .unwrap_err()
            .to_string();
        assert!(e.contains("not finite"), "{e}");
    }
}
