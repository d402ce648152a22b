//! The weight formula of the golden fixtures in `shared/fixtures` (README there): a splitmix64 hash
//! of the tensor number and element index, scaled per kind of tensor. Used by the parity tests of
//! the backbone and the heads; hidden from the documented API.

use std::collections::HashMap;

use crate::rng::mix64 as splitmix64;

/// `uniform(t, n)[j]` in [-1, 1), in f64.
pub fn uniform(t: u64, n: usize) -> Vec<f64> {
    (0..n as u64)
        .map(|j| {
            ((splitmix64((t << 32).wrapping_add(j)) >> 11) as f64 * (2f64).powi(-53)) * 2.0 - 1.0
        })
        .collect()
}

/// One tensor of a fixture's `tensors` listing.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct TensorRule {
    pub name: String,
    pub shape: Vec<usize>,
    pub t: u64,
    pub rule: String,
}

/// Builds the tensor's values (f32, row-major) from its rule. `phase` offsets `t` by 1000·phase.
pub fn build(r: &TensorRule, phase: f64) -> Vec<f32> {
    let n: usize = r.shape.iter().product();
    let t = r.t + (1000.0 * phase) as u64;
    let u = uniform(t, n);
    let s3s2 = 3f64.sqrt() * 2f64.sqrt();
    let scale: Box<dyn Fn(f64) -> f64> = match r.rule.as_str() {
        "sparse_kernel" => {
            let (k, cin) = if r.shape.len() == 3 {
                (r.shape[0] as f64, r.shape[1] as f64)
            } else {
                (1.0, r.shape[0] as f64)
            };
            let d = (cin * k.powf(2.0 / 3.0)).sqrt();
            Box::new(move |u| u * s3s2 / d)
        }
        "dense_weight" => {
            let fan_in: usize = r.shape[1..].iter().product();
            let d = (fan_in as f64).sqrt();
            Box::new(move |u| u * s3s2 / d)
        }
        "bias" => Box::new(|u| 0.01 * u),
        "norm_weight" => Box::new(|u| 1.0 + 0.1 * u),
        "norm_bias" => Box::new(|u| 0.05 * u),
        "running_mean" => Box::new(|u| 0.02 * u),
        "running_var" => Box::new(|u| 1.0 + 0.2 * u.abs()),
        other => panic!("unknown golden rule {other}"),
    };
    u.into_iter().map(|v| scale(v) as f32).collect()
}

/// Every tensor of a fixture's metadata (`golden` JSON: `tensors`, optional `phase`), by name.
pub fn build_all(golden_json: &str) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let v: serde_json::Value = serde_json::from_str(golden_json).expect("golden metadata is JSON");
    let phase = v.get("phase").and_then(|p| p.as_f64()).unwrap_or(0.0);
    let rules: Vec<TensorRule> =
        serde_json::from_value(v["tensors"].clone()).expect("tensors listing");
    rules
        .iter()
        .map(|r| (r.name.clone(), (r.shape.clone(), build(r, phase))))
        .collect()
}

/// Every tensor of a fixture's metadata as a state dict, under `prefix` + its name (the
/// backbone fixture names its tensors relative to the `backbone` module).
pub fn state_dict(golden_json: &str, prefix: &str) -> crate::model_format::state_dict::StateDict {
    let mut sd = crate::model_format::state_dict::StateDict::default();
    for (name, (shape, v)) in build_all(golden_json) {
        sd.insert(&format!("{prefix}{name}"), shape, v)
            .expect("golden tensors are finite");
    }
    sd
}

#[cfg(test)]
mod tests {
    #[test]
    fn uniform_is_in_range_and_deterministic() {
        let a = super::uniform(7, 1000);
        assert!(a.iter().all(|v| (-1.0..1.0).contains(v)));
        assert_eq!(a, super::uniform(7, 1000));
    }
}
