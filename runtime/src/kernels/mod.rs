//! Matrix kernels. Weights are packed once at load time into a [`PackedMatrix`]; every layer of the
//! backbone and the heads multiplies through it, so the kernel choice (portable, AVX2+FMA,
//! AVX-512/VNNI) is made in one place.
//!
//! Convention everywhere: activations are row-major `[rows, cin]`, weights `[cin, cout]`
//! (MinkowskiEngine's kernel layout), outputs `[rows, cout]`: `y = x · W`.

pub mod portable;

/// Weight storage of one `[cin, cout]` matrix.
#[derive(Debug, Clone)]
pub enum Weights {
    F32(Vec<f32>),
    /// Per-output-channel symmetric int8: `w[i][o] = q[i][o] * scale[o]`.
    I8 {
        q: Vec<i8>,
        scale: Vec<f32>,
    },
}

/// A `[cin, cout]` weight matrix ready for the kernels.
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    cin: usize,
    cout: usize,
    /// Row-major `[cin, cout]` f32 (int8 weights are dequantised here until the int8 kernels land).
    w: Vec<f32>,
    quantized: bool,
}

impl PackedMatrix {
    /// Packs a row-major `[cin, cout]` f32 matrix.
    pub fn from_f32(cin: usize, cout: usize, w: &[f32]) -> Self {
        assert_eq!(w.len(), cin * cout, "weight length must be cin*cout");
        PackedMatrix {
            cin,
            cout,
            w: w.to_vec(),
            quantized: false,
        }
    }

    /// Packs a row-major `[cin, cout]` int8 matrix with per-output-channel scales `[cout]`.
    pub fn from_i8(cin: usize, cout: usize, q: &[i8], scale: &[f32]) -> Self {
        assert_eq!(q.len(), cin * cout);
        assert_eq!(scale.len(), cout);
        let w = q
            .iter()
            .enumerate()
            .map(|(i, &v)| v as f32 * scale[i % cout])
            .collect();
        PackedMatrix {
            cin,
            cout,
            w,
            quantized: true,
        }
    }

    pub fn from_weights(cin: usize, cout: usize, w: &Weights) -> Self {
        match w {
            Weights::F32(v) => Self::from_f32(cin, cout, v),
            Weights::I8 { q, scale } => Self::from_i8(cin, cout, q, scale),
        }
    }

    pub fn cin(&self) -> usize {
        self.cin
    }
    pub fn cout(&self) -> usize {
        self.cout
    }
    pub fn is_quantized(&self) -> bool {
        self.quantized
    }

    /// `y[rows, cout] = x[rows, cin] · W` (or `+=` when `accumulate`).
    pub fn matmul(&self, x: &[f32], rows: usize, y: &mut [f32], accumulate: bool) {
        debug_assert!(x.len() >= rows * self.cin);
        debug_assert!(y.len() >= rows * self.cout);
        portable::gemm_f32(
            rows, self.cout, self.cin, x, self.cin, &self.w, self.cout, y, self.cout, accumulate,
        );
    }

    /// Sparse-convolution step for one kernel offset: for each pair `i`,
    /// `y[out_idx[i]] += x[in_idx[i]] · W` (rows of `x` are `cin` wide, rows of `y` `cout` wide).
    /// `scratch` must hold at least `in_idx.len() * (cin + cout)` floats.
    pub fn gather_matmul_scatter_add(
        &self,
        x: &[f32],
        in_idx: &[u32],
        out_idx: &[u32],
        y: &mut [f32],
        scratch: &mut [f32],
    ) {
        let (cin, cout, n) = (self.cin, self.cout, in_idx.len());
        debug_assert_eq!(n, out_idx.len());
        let (a, c) = scratch[..n * (cin + cout)].split_at_mut(n * cin);
        for (row, &i) in a.chunks_exact_mut(cin).zip(in_idx) {
            row.copy_from_slice(&x[i as usize * cin..(i as usize + 1) * cin]);
        }
        self.matmul(a, n, c, false);
        for (row, &o) in c.chunks_exact(cout).zip(out_idx) {
            for (yv, &cv) in y[o as usize * cout..(o as usize + 1) * cout]
                .iter_mut()
                .zip(row)
            {
                *yv += cv;
            }
        }
    }
}
