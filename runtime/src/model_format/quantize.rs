//! Per-output-channel symmetric int8 quantization, as the writer stores it.

use super::*;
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
