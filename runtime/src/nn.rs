//! Small dense building blocks shared by the backbone and the heads: a dense layer (1×1 conv or
//! linear, BatchNorm already folded in), ReLU and LayerNorm. All operate on caller-owned buffers.

#![allow(clippy::needless_range_loop)]

use crate::kernels::pool::SharedMut;
use crate::kernels::{PackedMatrix, QuantBuf, Weights};

/// A dense layer `y = x · W + b` over rows (points, seeds, tokens), `W` is `[cin, cout]`.
#[derive(Debug, Clone)]
pub struct Dense {
    pub w: PackedMatrix,
    pub b: Vec<f32>,
}

impl Dense {
    pub fn new(cin: usize, cout: usize, w: &Weights, b: Vec<f32>) -> Self {
        assert_eq!(b.len(), cout);
        Dense {
            w: PackedMatrix::from_weights(cin, cout, w),
            b,
        }
    }
    pub fn cin(&self) -> usize {
        self.w.cin()
    }
    pub fn cout(&self) -> usize {
        self.w.cout()
    }

    /// `y[rows, cout] = x[rows, cin] · W + b`, then ReLU when `relu`.
    pub fn forward(&self, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
        let ci = self.cin();
        assert!(x.len() >= rows * ci, "x holds fewer than rows*cin values");
        self.by_rows(rows, y, relu, &|r0, r1, ys| {
            self.w
                .matmul_with(None, &x[r0 * ci..r1 * ci], r1 - r0, ys, false)
        });
    }

    /// Rows `0..rows` of `y` from `part(r0, r1, y rows r0..r1)`, a product on the calling thread,
    /// then bias and ReLU: large layers split the rows over the kernels' pool, so that each
    /// thread adds the bias to its rows while they are in cache (one dispatch instead of a
    /// split product followed by a single-threaded pass over the output). Each row is computed
    /// the same way whatever the split: bit-identical results.
    fn by_rows(
        &self,
        rows: usize,
        y: &mut [f32],
        relu: bool,
        part: &(dyn Fn(usize, usize, &mut [f32]) + Sync),
    ) {
        let n = self.cout();
        let y = &mut y[..rows * n];
        let whole = |y: &mut [f32]| {
            part(0, rows, y);
            add_bias(y, &self.b, relu);
        };
        if self.w.flops(rows) < PAR_MIN_FLOPS {
            return whole(y);
        }
        crate::kernels::with_global_pool(|pool| {
            let Some(pool) = pool else {
                return whole(y);
            };
            // A few tasks per thread, on whole row blocks of the micro-kernels.
            let tasks = (pool.threads() * 4).min(rows.div_ceil(ROW_ALIGN));
            let per = rows.div_ceil(tasks).div_ceil(ROW_ALIGN) * ROW_ALIGN;
            let tasks = rows.div_ceil(per);
            let out = SharedMut(y.as_mut_ptr());
            pool.run(tasks, &|t| {
                let (r0, r1) = (t * per, ((t + 1) * per).min(rows));
                // SAFETY: task `t` alone writes rows r0..r1 of `y`, which outlives `run`.
                let ys =
                    unsafe { std::slice::from_raw_parts_mut(out.get().add(r0 * n), (r1 - r0) * n) };
                part(r0, r1, ys);
                add_bias(ys, &self.b, relu);
            });
        })
    }
}

/// Layers below this many flops (about 0.25 ms on one core) run on the calling thread: a
/// dispatch costs a few µs on an idle machine, and far more when the other core is busy (the
/// edge preset's heads layers, 4–20 MFLOP, ran 2–3× slower on two threads of a loaded VM).
const PAR_MIN_FLOPS: u64 = 1 << 25;
/// Row ranges of a split layer start at multiples of this (the micro-kernels' row blocks).
const ROW_ALIGN: usize = 48;

impl Dense {
    /// [`forward`](Self::forward) with the int8 activations read from `xq` when it holds `x`'s
    /// rows quantised for this layer (e.g. by a convolution on the same input); same results.
    pub fn forward_quantized(
        &self,
        x: &[f32],
        xq: &QuantBuf,
        rows: usize,
        y: &mut [f32],
        relu: bool,
    ) {
        self.w.matmul_quantized(x, xq, rows, y, false);
        add_bias(&mut y[..rows * self.cout()], &self.b, relu);
    }

    /// `y[i] = x[idx[i]] · W + b` (then ReLU when `relu`): the layer on gathered rows.
    pub fn forward_gather(&self, x: &[f32], idx: &[u32], y: &mut [f32], relu: bool) {
        // Inside a pool task the product finds the pool busy and stays on the calling thread.
        self.by_rows(idx.len(), y, relu, &|r0, r1, ys| {
            self.w.gather_matmul(x, &idx[r0..r1], ys, false)
        });
    }
}

fn add_bias(y: &mut [f32], b: &[f32], relu: bool) {
    for row in y.chunks_exact_mut(b.len()) {
        for (v, &bb) in row.iter_mut().zip(b) {
            *v += bb;
            if relu && *v < 0.0 {
                *v = 0.0;
            }
        }
    }
}

/// In-place ReLU.
pub fn relu(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = v.max(0.0));
}

/// LayerNorm over the last dimension of each row, in place: the kernels' (`kernels::norm`).
pub use crate::kernels::norm::layer_norm;

/// Folds an eval-mode BatchNorm into the preceding layer, whose weight has `cout` as its last
/// (fastest) dimension: `w' = w·γ/√(σ²+ε)`, returns `b' = β − μ·γ/√(σ²+ε)` (+ the layer's own
/// bias scaled, if it had one). Computed in f64 so folding adds no visible error.
pub fn fold_batch_norm(
    w: &mut [f32],
    bias: Option<&[f32]>,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
) -> Vec<f32> {
    let cout = gamma.len();
    let scale: Vec<f64> = (0..cout)
        .map(|o| gamma[o] as f64 / (var[o] as f64 + eps).sqrt())
        .collect();
    for (i, v) in w.iter_mut().enumerate() {
        *v = (*v as f64 * scale[i % cout]) as f32;
    }
    (0..cout)
        .map(|o| {
            let b0 = bias.map_or(0.0, |b| b[o] as f64);
            ((b0 - mean[o] as f64) * scale[o] + beta[o] as f64) as f32
        })
        .collect()
}

/// A weight whose last dimension is `cout` as f32 (`w = q · s` for int8): a `[cin, cout]` matrix,
/// or `[kvol, cin, cout]` with scales `[cout]` shared by every offset or `[kvol, cout]`.
pub fn dequantized(w: &Weights, cout: usize) -> Vec<f32> {
    match w {
        Weights::F32(v) => v.clone(),
        Weights::I8 { q, scale } => {
            let cout = cout.max(1);
            // Weights per scale row: the whole tensor, or one offset's `[cin, cout]`.
            let block = q.len() / (scale.len() / cout).max(1);
            q.iter()
                .enumerate()
                .map(|(i, &v)| v as f32 * scale[i / block.max(1) * cout + i % cout])
                .collect()
        }
    }
}

/// `a · b` for row-major `a [n, k]` and `b [k, m]`, summed in f64: weights of two linear layers
/// folded into one at load time (no visible error added).
pub fn fold_product(a: &[f32], b: &[f32], n: usize, k: usize, m: usize) -> Vec<f64> {
    assert!(a.len() == n * k && b.len() == k * m, "fold_product shapes");
    let mut out = vec![0f64; n * m];
    for (i, row) in out.chunks_exact_mut(m).enumerate() {
        for (c, bc) in b.chunks_exact(m).enumerate() {
            let av = a[i * k + c] as f64;
            for (o, &bv) in row.iter_mut().zip(bc) {
                *o += av * bv as f64;
            }
        }
    }
    out
}

impl Dense {
    /// A layer built from folded f64 weights `[cin, cout]` and bias: int8 per output column
    /// (as the exporter quantises) when `int8`, so a folded layer keeps its model's precision.
    pub fn folded(cin: usize, cout: usize, w: &[f64], bias: &[f64], int8: bool) -> Dense {
        let w: Vec<f32> = w.iter().map(|&v| v as f32).collect();
        let w = if int8 {
            let (q, scale) = crate::model_format::quantize_per_channel(&w, cout);
            Weights::I8 { q, scale }
        } else {
            Weights::F32(w)
        };
        Dense::new(cin, cout, &w, bias.iter().map(|&v| v as f32).collect())
    }

    /// Two linear layers with nothing between, `(x·W1 + b1)·W2 + b2`, as one:
    /// `x·(W1 W2) + (b1 W2 + b2)` (int8 when either is).
    pub fn composed(
        (w1, b1, cin): (&Weights, &[f32], usize),
        (w2, b2, cout): (&Weights, &[f32], usize),
    ) -> Dense {
        let mid = b1.len();
        let (a, b) = (dequantized(w1, mid), dequantized(w2, cout));
        let w = fold_product(&a, &b, cin, mid, cout);
        let mut bias = fold_product(b1, &b, 1, mid, cout);
        for (o, &v) in bias.iter_mut().zip(b2) {
            *o += v as f64;
        }
        let int8 = [w1, w2].iter().any(|w| matches!(w, Weights::I8 { .. }));
        Dense::folded(cin, cout, &w, &bias, int8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` golden-uniform values from `seed`, as f32.
    fn u(seed: u64, n: usize) -> Vec<f32> {
        crate::golden::uniform(seed, n)
            .into_iter()
            .map(|v| v as f32)
            .collect()
    }

    /// int8 weights dequantise with per-column scales, shared or one row per offset.
    #[test]
    fn dequantized_reads_shared_and_per_offset_scales() {
        let q = vec![1i8, -2, 3, 4, 5, -6, 7, 8];
        let shared = Weights::I8 {
            q: q.clone(),
            scale: vec![0.5, 2.0],
        };
        assert_eq!(
            dequantized(&shared, 2),
            [0.5, -4.0, 1.5, 8.0, 2.5, -12.0, 3.5, 16.0]
        );
        // [kvol 2, cin 2, cout 2] with [kvol, cout] scales.
        let per_offset = Weights::I8 {
            q,
            scale: vec![0.5, 2.0, 1.0, 0.25],
        };
        assert_eq!(
            dequantized(&per_offset, 2),
            [0.5, -4.0, 1.5, 8.0, 5.0, -1.5, 7.0, 2.0]
        );
    }

    /// `Dense::composed` is the two layers applied one after the other (f32 to rounding; int8
    /// when either layer is, to its quantisation step).
    #[test]
    fn composed_layer_is_the_two_layers_in_turn() {
        let (rows, cin, mid, cout) = (37, 19, 45, 3);
        let x = u(1, rows * cin);
        let (w1, b1, w2, b2) = (u(2, cin * mid), u(3, mid), u(4, mid * cout), u(5, cout));
        let (l1, l2) = (
            Dense::new(cin, mid, &Weights::F32(w1.clone()), b1.clone()),
            Dense::new(mid, cout, &Weights::F32(w2.clone()), b2.clone()),
        );
        let (mut h, mut want) = (vec![0f32; rows * mid], vec![0f32; rows * cout]);
        l1.forward(&x, rows, &mut h, false);
        l2.forward(&h, rows, &mut want, false);
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let (q, s) = crate::model_format::quantize_per_channel(&w2, cout);
        let cases = [
            (Weights::F32(w2.clone()), 1e-6, false),
            (Weights::I8 { q, scale: s }, 0.05, true),
        ];
        for (w2q, tol, int8) in cases {
            let c = Dense::composed((&Weights::F32(w1.clone()), &b1, cin), (&w2q, &b2, cout));
            assert_eq!((c.cin(), c.cout(), c.w.is_quantized()), (cin, cout, int8));
            let mut got = vec![0f32; rows * cout];
            c.forward(&x, rows, &mut got, false);
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= tol * scale,
                "int8 {int8}: error {err} vs largest {scale}"
            );
        }
    }

    /// A layer split over two threads (bias added per task) gives the one-thread result bit
    /// for bit, f32 and int8, dense and gathered rows.
    #[test]
    fn dense_on_two_threads_equals_one_thread() {
        let (rows, cin, cout) = (1001, 67, 131);
        let x = u(1, rows * cin);
        let w = u(2, cin * cout);
        let q = Weights::I8 {
            q: w.iter().map(|v| (v * 127.0) as i8).collect(),
            scale: u(3, cout).iter().map(|v| 0.01 + 0.01 * v.abs()).collect(),
        };
        let idx: Vec<u32> = (0..rows as u32).map(|i| (i * 7919) % rows as u32).collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let threads = crate::kernels::threads();
        for weights in [Weights::F32(w.clone()), q] {
            let d = Dense::new(cin, cout, &weights, u(4, cout));
            let mut outs = Vec::new();
            for t in [1, 2] {
                crate::kernels::set_threads(t);
                let (mut a, mut b) = (vec![f32::NAN; rows * cout], vec![f32::NAN; rows * cout]);
                d.forward(&x, rows, &mut a, true);
                d.forward_gather(&x, &idx, &mut b, false);
                outs.push((bits(&a), bits(&b)));
            }
            assert_eq!(outs[0], outs[1]);
        }
        crate::kernels::set_threads(threads);
    }
}
