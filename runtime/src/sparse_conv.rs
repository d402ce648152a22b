//! Sparse convolution layers on a [`KernelMap`]: per kernel offset, gather the input rows, multiply
//! by that offset's weight matrix and scatter-add into the output rows; the identity centre of a
//! submanifold map is a plain GEMM over all rows. Every multiplication goes through
//! [`PackedMatrix`], so the kernel choice is made there. BatchNorm is already folded into the
//! weights and bias; 1×1 convolutions are [`crate::nn::Dense`].

use crate::kernel_map::KernelMap;
use crate::kernels::pool::{SharedMut, ThreadPool};
use crate::kernels::rows::{bias_relu_strided, copy_columns};
use crate::kernels::{PackedMatrix, QuantBuf, Weights, PAR_MIN_FLOPS};
use crate::model_format::{FormatError, LayerKind, LayerSpec};

/// Bias and ReLU after a convolution, and the residual join: the kernels' (`kernels::rows`).
pub use crate::kernels::rows::{add_relu, bias_relu};

/// Pairs per kernel call (keeps each call's output rows in cache).
const CHUNK: usize = 2048;

/// A sparse convolution (stride 1 odd k, stride 2 k = 2, or transposed k = 2) with bias.
#[derive(Debug, Clone)]
pub struct SparseConv {
    cin: usize,
    cout: usize,
    /// One `[cin, cout]` matrix per kernel offset, in ME's offset order.
    w: Vec<PackedMatrix>,
    bias: Vec<f32>,
}

impl SparseConv {
    /// From a `[kvol, cin, cout]` weight (int8 scales per output channel, `[cout]` shared by
    /// all offsets or `[kvol, cout]`) and its bias `[cout]`.
    pub fn new(spec: &LayerSpec, w: &Weights, bias: Vec<f32>) -> Result<Self, FormatError> {
        check(spec, w, &bias)?;
        let (kvol, cin, cout) = (spec.kvol(), spec.cin, spec.cout);
        let m = cin * cout;
        let w = match w {
            Weights::F32(v) => v
                .chunks_exact(m)
                .map(|c| PackedMatrix::from_f32(cin, cout, c))
                .collect(),
            Weights::I8 { q, scale } => (0..kvol)
                .map(|k| {
                    let s = &scale[offset_scales(scale.len(), k, cout)];
                    PackedMatrix::from_i8(cin, cout, &q[k * m..(k + 1) * m], s)
                })
                .collect(),
        };
        Ok(SparseConv { cin, cout, w, bias })
    }

    pub fn cin(&self) -> usize {
        self.cin
    }
    pub fn cout(&self) -> usize {
        self.cout
    }
    pub fn kvol(&self) -> usize {
        self.w.len()
    }

    /// `y[n_out, cout] = Σ_w W[w] · x[in] over the map's pairs + bias`, then ReLU when `relu`.
    /// `x` holds exactly the map's input rows (`cin` wide); int8 layers quantise them once into
    /// `xq` (see [`QuantBuf`]) and every offset reads them from there.
    pub fn forward(
        &self,
        map: &KernelMap,
        x: &[f32],
        y: &mut [f32],
        n_out: usize,
        relu: bool,
        xq: &mut QuantBuf,
    ) {
        debug_assert_eq!(map.kvol(), self.w.len());
        self.w[0].quantize_input(x, x.len() / self.cin, xq);
        let pairs = |w: usize| map.pairs(w);
        let flops = self.flops(map.len() + map.identity_centre().map_or(0, |_| n_out));
        with_pool(flops, |pool| {
            let c = map.identity_centre();
            self.by_output(pool, &pairs, c, x, xq, (y, self.cout, &[]), n_out, relu)
        })
    }

    /// Transposed convolution along a stride-2 map, from its outputs (coarse rows of `x`, exactly
    /// the coarse set) back to its inputs (`n_fine` fine rows of `y`):
    /// `y[f] = W[delta(f)] · x[parent(f)] + bias`.
    pub fn forward_transposed(
        &self,
        down: &KernelMap,
        x: &[f32],
        y: &mut [f32],
        n_fine: usize,
        relu: bool,
        xq: &mut QuantBuf,
    ) {
        self.transposed(down, x, (y, self.cout, &[]), n_fine, relu, xq)
    }

    /// The decoder's concatenation with [`Self::forward_transposed`] written in place:
    /// `cat[f] = [y[f], skip[f]]` for the `n_fine` fine rows, `cat` rows `cout + cs` wide and
    /// `skip` rows `cs` wide. The result goes straight into the first columns of `cat` and each
    /// task copies its rows' skip while they are in cache (no `[n_fine, cout]` buffer to copy
    /// from). Same bits as the convolution and a copy.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_transposed_concat(
        &self,
        down: &KernelMap,
        x: &[f32],
        (skip, cs): (&[f32], usize),
        cat: &mut [f32],
        n_fine: usize,
        relu: bool,
        xq: &mut QuantBuf,
    ) {
        let skip = &skip[..n_fine * cs];
        self.transposed(down, x, (cat, self.cout + cs, skip), n_fine, relu, xq)
    }

    /// [`Self::forward_transposed`] into rows `ldy` apart, filled past `cout` from `tail`
    /// (see [`Self::by_output`]).
    fn transposed(
        &self,
        down: &KernelMap,
        x: &[f32],
        y: (&mut [f32], usize, &[f32]),
        n_fine: usize,
        relu: bool,
        xq: &mut QuantBuf,
    ) {
        debug_assert_eq!(down.kvol(), self.w.len());
        self.w[0].quantize_input(x, x.len() / self.cin, xq);
        let pairs = |w: usize| {
            let (fine, coarse) = down.pairs(w);
            (coarse, fine)
        };
        with_pool(self.flops(down.len()), |pool| {
            self.by_output(pool, &pairs, None, x, xq, y, n_fine, relu)
        })
    }

    /// Flops of a convolution over `pairs` (input row, output row) pairs.
    fn flops(&self, pairs: usize) -> u64 {
        crate::kernels::gemm_flops(pairs, self.cin, self.cout)
    }

    /// The convolution over `pairs(w)` = (input rows, output rows) of every offset `w` (plus the
    /// identity at offset `centre`), bias and ReLU, in one dispatch of `pool`: the output rows
    /// are split into ranges and each task runs every offset for its range, so the threads meet
    /// once per convolution instead of once per offset. Each offset's output rows are sorted
    /// (kernel maps are built in output order), so its pairs for a range are one binary-searched
    /// run. Every output row gets the same terms in the same order as on one thread
    /// (centre, then offsets `0..kvol`): results are bit-identical whatever the split. A map
    /// whose output rows are not sorted runs offset by offset instead (same results).
    ///
    /// Output row `r` is `y[r·ldy..][..cout]` (`ldy >= cout`); when `ldy > cout` the rest of the
    /// row is filled from `tail` (rows `ldy − cout` wide), so `y` receives the concatenation
    /// `[conv, tail]`.
    #[allow(clippy::too_many_arguments)]
    fn by_output<'m>(
        &self,
        pool: Option<&ThreadPool>,
        pairs: &(dyn Fn(usize) -> (&'m [u32], &'m [u32]) + Sync),
        centre: Option<usize>,
        x: &[f32],
        xq: &QuantBuf,
        (y, ldy, tail): (&mut [f32], usize, &[f32]),
        n_out: usize,
        relu: bool,
    ) {
        let c = self.cout;
        assert!(
            ldy >= c,
            "output rows {ldy} apart are narrower than cout {c}"
        );
        let ct = ldy - c;
        let (y, tail) = (&mut y[..n_out * ldy], &tail[..n_out * ct]);
        let kvol = self.w.len();
        if !(0..kvol).all(|w| is_sorted(pairs(w).1)) {
            return self.by_offset(pool, pairs, centre, x, xq, (y, ldy, tail), n_out, relu);
        }
        let mut block = block_rows(ldy);
        if let Some(p) = pool {
            block = block.min(n_out.div_ceil(p.threads() * TASKS_PER_THREAD).max(1));
        }
        let tasks = n_out.div_ceil(block);
        let out = SharedMut(y.as_mut_ptr());
        let task = |t: usize| {
            let (o0, o1) = (t * block, ((t + 1) * block).min(n_out));
            // SAFETY: task `t` alone writes rows o0..o1 of `y`, which outlives the dispatch.
            let ys = unsafe { out.slice(o0 * ldy, (o1 - o0) * ldy) };
            let ts = &tail[o0 * ct..o1 * ct];
            self.rows(pairs, centre, x, xq, (ys, ldy, ts), (o0, o1, n_out), relu);
        };
        match pool {
            Some(p) if tasks > 1 => p.run(tasks, &task),
            _ => (0..tasks).for_each(task),
        }
    }

    /// Output rows `o0..o1` (in `ys`, which starts at row `o0`, and `tail`, their tails) of
    /// [`Self::by_output`], on the calling thread.
    #[allow(clippy::too_many_arguments)]
    fn rows<'m>(
        &self,
        pairs: &(dyn Fn(usize) -> (&'m [u32], &'m [u32]) + Sync),
        centre: Option<usize>,
        x: &[f32],
        xq: &QuantBuf,
        (ys, ldy, tail): (&mut [f32], usize, &[f32]),
        (o0, o1, n_out): (usize, usize, usize),
        relu: bool,
    ) {
        let mut ib = [0u32; CHUNK];
        let mut ob = [0u32; CHUNK];
        // The identity centre, as the plain GEMM `y = x · W` of these rows (a gather through
        // the identity, so that the prequantised rows of `xq` are read at their own index).
        // Added to zeros rather than written: the zero fill (`rep stosb`) claims the block's
        // lines without reading them, and writing the centre straight away measured 10–15 %
        // slower on AMX. Whole rows, tails included: one fill of the block.
        ys.fill(0.0);
        if let Some(w) = centre {
            for a in (o0..o1).step_by(CHUNK) {
                let n = CHUNK.min(o1 - a);
                for (i, (iv, ov)) in ib[..n].iter_mut().zip(&mut ob[..n]).enumerate() {
                    *iv = (a + i) as u32;
                    *ov = (a - o0 + i) as u32;
                }
                self.w[w].gather_matmul_scatter_add_quantized_strided_with(
                    None,
                    x,
                    xq,
                    &ib[..n],
                    &ob[..n],
                    ys,
                    ldy,
                );
            }
        }
        for w in 0..self.w.len() {
            let (inp, out) = pairs(w);
            // Outputs spread evenly over the rows: start each search where the row fraction
            // points (a few probes instead of a binary search over the whole offset).
            let guess = |o: usize| (out.len() as u64 * o as u64 / n_out.max(1) as u64) as usize;
            let lo = lower_bound_from(out, o0, guess(o0));
            let hi = lower_bound_from(out, o1, guess(o1).max(lo));
            for (i, o) in inp[lo..hi].chunks(CHUNK).zip(out[lo..hi].chunks(CHUNK)) {
                for (b, &v) in ob.iter_mut().zip(o) {
                    *b = v - o0 as u32;
                }
                self.w[w].gather_matmul_scatter_add_quantized_strided_with(
                    None,
                    x,
                    xq,
                    i,
                    &ob[..o.len()],
                    ys,
                    ldy,
                );
            }
        }
        bias_relu_rows(ys, ldy, &self.bias, relu);
        copy_columns(ys, ldy, self.cout, tail, ldy - self.cout);
    }

    /// The convolution one offset at a time, each product split over `pool` by itself (the
    /// kernels split a scatter by rows only where its output rows are strictly increasing).
    #[allow(clippy::too_many_arguments)]
    fn by_offset<'m>(
        &self,
        pool: Option<&ThreadPool>,
        pairs: &(dyn Fn(usize) -> (&'m [u32], &'m [u32]) + Sync),
        centre: Option<usize>,
        x: &[f32],
        xq: &QuantBuf,
        (y, ldy, tail): (&mut [f32], usize, &[f32]),
        n: usize,
        relu: bool,
    ) {
        let y = &mut y[..n * ldy];
        match centre {
            Some(c) => self.w[c].matmul_quantized_strided_with(pool, x, xq, n, y, ldy, false),
            None => y.fill(0.0),
        }
        for w in 0..self.w.len() {
            let (inp, out) = pairs(w);
            for (i, o) in inp.chunks(CHUNK).zip(out.chunks(CHUNK)) {
                let m = &self.w[w];
                m.gather_matmul_scatter_add_quantized_strided_with(pool, x, xq, i, o, y, ldy);
            }
        }
        bias_relu_rows(y, ldy, &self.bias, relu);
        copy_columns(y, ldy, self.cout, tail, ldy - self.cout);
    }
}

/// The first index `i` of the sorted `v` with `v[i] >= x` (`v.len()` if none), as
/// `partition_point` finds it, searched outwards from `guess`: `O(log d)` probes for a guess
/// `d` entries off.
fn lower_bound_from(v: &[u32], x: usize, guess: usize) -> usize {
    let below = |i: usize| (v[i] as usize) < x;
    let n = v.len();
    let g = guess.min(n);
    // Bracket [lo, hi): every index before lo is below x, none from hi on.
    let (mut lo, mut hi);
    if g < n && below(g) {
        lo = g + 1;
        let mut step = 1;
        hi = lo;
        while hi < n && below(hi) {
            lo = hi + 1;
            hi = (hi + step).min(n);
            step *= 2;
        }
        if hi < n {
            hi += 1;
        }
    } else {
        hi = g;
        let mut step = 1;
        lo = g;
        while lo > 0 && !below(lo - 1) {
            hi = lo - 1;
            lo = lo.saturating_sub(step);
            step *= 2;
        }
    }
    lo + v[lo..hi].partition_point(|&o| (o as usize) < x)
}

/// Whether `v` never decreases; branch-free over blocks, so the compiler vectorises it (it
/// runs over every pair of a map before each convolution).
fn is_sorted(v: &[u32]) -> bool {
    if v.len() < 2 {
        return true;
    }
    let (a, b) = (&v[..v.len() - 1], &v[1..]);
    a.chunks(256)
        .zip(b.chunks(256))
        .all(|(a, b)| a.iter().zip(b).fold(0u32, |d, (x, y)| d | (x > y) as u32) == 0)
}

/// [`bias_relu`] on rows `ldy` apart (columns `0..bias.len()` of each); the same operations,
/// hence the same bits.
fn bias_relu_rows(y: &mut [f32], ldy: usize, bias: &[f32], relu: bool) {
    if ldy == bias.len() {
        bias_relu(y, bias, relu)
    } else {
        bias_relu_strided(y, ldy, bias, relu)
    }
}

/// Output-row tasks per thread of one convolution (a few, so that a thread descheduled on a
/// busy machine does not hold up the whole layer).
const TASKS_PER_THREAD: usize = 4;

/// Output rows per task: at most 256 KB of output (`cout` floats a row), so a task's rows stay
/// in L2 while it runs every offset over them.
fn block_rows(cout: usize) -> usize {
    ((256 << 10) / (4 * cout.max(1))).max(64)
}

/// Runs `f` on the kernels' global pool when a convolution of `flops` is worth splitting
/// ([`PAR_MIN_FLOPS`], the kernels' own threshold), else on the calling thread alone.
fn with_pool<R>(flops: u64, f: impl FnOnce(Option<&ThreadPool>) -> R) -> R {
    if flops < PAR_MIN_FLOPS {
        f(None)
    } else {
        crate::kernels::with_global_pool(f)
    }
}

/// Checks a sparse layer's weight `[kvol, cin, cout]` (int8 scales `[cout]` shared by all
/// offsets, or `[kvol, cout]`) and bias `[cout]`.
fn check(spec: &LayerSpec, w: &Weights, bias: &[f32]) -> Result<(), FormatError> {
    let bad = |reason: String| FormatError::Tensor {
        name: format!("{}.weight", spec.name),
        reason,
    };
    if !matches!(
        spec.kind,
        LayerKind::Sparse { .. } | LayerKind::SparseTransposed
    ) {
        return Err(bad(format!("{:?} is not a sparse convolution", spec.kind)));
    }
    let (kvol, cout) = (spec.kvol(), spec.cout);
    let n = kvol * spec.cin * cout;
    let ok = match w {
        Weights::F32(v) => v.len() == n,
        Weights::I8 { q, scale } => {
            q.len() == n && (scale.len() == cout || scale.len() == kvol * cout)
        }
    };
    if !ok {
        return Err(bad(format!(
            "expected {kvol}×{}×{cout} values (and {cout} or {} scales for int8)",
            spec.cin,
            kvol * cout
        )));
    }
    if bias.len() != cout {
        return Err(FormatError::Tensor {
            name: format!("{}.bias", spec.name),
            reason: format!("expected {cout} values, got {}", bias.len()),
        });
    }
    Ok(())
}

/// The int8 scales of offset `k` within a scale vector of length `len`.
fn offset_scales(len: usize, k: usize, cout: usize) -> std::ops::Range<usize> {
    if len == cout {
        0..cout
    } else {
        k * cout..(k + 1) * cout
    }
}

/// A sparse convolution fed all-ones features (the stem: only occupancy goes in). `1·W[w]` is
/// the column sum of `W[w]`, so each output is the sum of one row per present neighbour: no
/// gather and no GEMM, whatever `cin` is.
#[derive(Debug, Clone)]
pub struct OnesInputConv {
    cout: usize,
    /// `[kvol, cout]`: column sums of each offset's matrix.
    rows: Vec<f32>,
    bias: Vec<f32>,
}

impl OnesInputConv {
    pub fn new(spec: &LayerSpec, w: &Weights, bias: Vec<f32>) -> Result<Self, FormatError> {
        check(spec, w, &bias)?;
        let (kvol, cin, cout) = (spec.kvol(), spec.cin, spec.cout);
        let mut rows = vec![0f32; kvol * cout];
        for k in 0..kvol {
            for i in 0..cin {
                for o in 0..cout {
                    let at = (k * cin + i) * cout + o;
                    rows[k * cout + o] += match w {
                        Weights::F32(v) => v[at],
                        Weights::I8 { q, scale } => {
                            q[at] as f32 * scale[offset_scales(scale.len(), k, cout)][o]
                        }
                    };
                }
            }
        }
        Ok(OnesInputConv { cout, rows, bias })
    }

    pub fn cout(&self) -> usize {
        self.cout
    }

    /// `y[n_out, cout] = Σ_w colsum(W[w]) over each output's present neighbours + bias`.
    pub fn forward(&self, map: &KernelMap, y: &mut [f32], n_out: usize, relu: bool) {
        let c = self.cout;
        let y = &mut y[..n_out * c];
        // Each output row costs about one add of `cout` floats per pair.
        let work = (map.len() + n_out) as u64 * c as u64;
        if crate::kernels::threads() < 2
            || work < PAR_MIN_FLOPS
            || !(0..map.kvol()).all(|w| is_sorted(map.pairs(w).1))
        {
            return self.range(map, y, None, relu);
        }
        crate::kernels::with_global_pool(|pool| {
            let Some(pool) = pool else {
                return self.range(map, y, None, relu);
            };
            let tasks = pool.threads() * TASKS_PER_THREAD;
            let out = SharedMut(y.as_mut_ptr());
            pool.run(tasks, &|t| {
                let (o0, o1) = (t * n_out / tasks, (t + 1) * n_out / tasks);
                // SAFETY: task `t` alone writes rows o0..o1 of `y`, which outlives `run`.
                let ys =
                    unsafe { std::slice::from_raw_parts_mut(out.get().add(o0 * c), (o1 - o0) * c) };
                self.range(map, ys, Some((o0, o1)), relu);
            });
        })
    }

    /// Output rows `o0..o1` (in `ys`, which starts at row `o0`; `None`: every row): the centre's
    /// row, then every offset's in order, then bias and ReLU, whatever the split (bit-identical
    /// results). A range needs each offset's output rows sorted.
    fn range(&self, map: &KernelMap, ys: &mut [f32], range: Option<(usize, usize)>, relu: bool) {
        let c = self.cout;
        match map.identity_centre() {
            Some(w) => ys
                .chunks_exact_mut(c)
                .for_each(|r| r.copy_from_slice(&self.rows[w * c..(w + 1) * c])),
            None => ys.fill(0.0),
        }
        for w in 0..map.kvol() {
            let row = &self.rows[w * c..(w + 1) * c];
            let mut out = map.pairs(w).1;
            let o0 = range.map_or(0, |(o0, o1)| {
                let lo = out.partition_point(|&o| (o as usize) < o0);
                let hi = lo + out[lo..].partition_point(|&o| (o as usize) < o1);
                out = &out[lo..hi];
                o0
            });
            for &o in out {
                let o = o as usize - o0;
                ys[o * c..(o + 1) * c]
                    .iter_mut()
                    .zip(row)
                    .for_each(|(v, r)| *v += r);
            }
        }
        bias_relu(ys, &self.bias, relu);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel_map::{kernel_offset, CoordHierarchy};
    use std::collections::HashMap;

    fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
        crate::golden::uniform(seed, n)
            .into_iter()
            .map(|v| v as f32)
            .collect()
    }

    fn spec(kind: LayerKind, cin: usize, cout: usize) -> LayerSpec {
        LayerSpec {
            name: "test".into(),
            kind,
            cin,
            cout,
            bn: false,
        }
    }

    /// A convolution of `kvol` offsets with random weights (int8 with random per-column scales,
    /// or f32) and bias.
    fn random_conv(
        kind: LayerKind,
        kvol: usize,
        cin: usize,
        cout: usize,
        int8: bool,
        seed: u64,
    ) -> SparseConv {
        let v = rand_vec(kvol * cin * cout, seed);
        let w = if int8 {
            Weights::I8 {
                q: v.iter().map(|a| (a * 127.0) as i8).collect(),
                scale: rand_vec(cout, seed + 1)
                    .iter()
                    .map(|a| 0.01 + a.abs() * 0.01)
                    .collect(),
            }
        } else {
            Weights::F32(v)
        };
        SparseConv::new(&spec(kind, cin, cout), &w, rand_vec(cout, seed + 2)).unwrap()
    }

    fn coords() -> Vec<[i32; 3]> {
        let mut state = 7u64;
        let mut set = std::collections::BTreeSet::new();
        while set.len() < 300 {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
            let r = (state >> 20) as i64;
            set.insert([
                (r % 13 - 6) as i32,
                ((r >> 8) % 11 - 5) as i32,
                ((r >> 16) % 9 - 4) as i32,
            ]);
        }
        // Deliberately not in key order.
        set.into_iter().collect()
    }

    fn index(c: &[[i32; 3]]) -> HashMap<[i32; 3], usize> {
        c.iter().enumerate().map(|(i, &c)| (c, i)).collect()
    }

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() < 1e-4, "element {i}: {x} vs {y}");
        }
    }

    /// Dense brute force: out[o] = Σ_w W[w] x[o + off_w] over existing neighbours.
    #[allow(clippy::too_many_arguments)]
    fn reference_conv(
        out_coords: &[[i32; 3]],
        in_coords: &[[i32; 3]],
        x: &[f32],
        w: &[f32],
        k: usize,
        s: i32,
        (cin, cout): (usize, usize),
        bias: &[f32],
    ) -> Vec<f32> {
        let idx = index(in_coords);
        let mut y = vec![0f32; out_coords.len() * cout];
        for (o, c) in out_coords.iter().enumerate() {
            for kw in 0..k * k * k {
                let d = kernel_offset(kw, k, s);
                if let Some(&i) = idx.get(&[c[0] + d[0], c[1] + d[1], c[2] + d[2]]) {
                    for a in 0..cin {
                        for b in 0..cout {
                            y[o * cout + b] += x[i * cin + a] * w[(kw * cin + a) * cout + b];
                        }
                    }
                }
            }
            for b in 0..cout {
                y[o * cout + b] += bias[b];
            }
        }
        y
    }

    #[test]
    fn submanifold_and_stride2_match_dense_reference() {
        let input = coords();
        let (cin, cout) = (5, 7);
        let mut h = CoordHierarchy::new(3, 400, &[(0, 3), (0, 5), (1, 3)]);
        h.build(&input).unwrap();
        let x0 = rand_vec(h.level(0).len() * cin, 1);
        let mut scratch = QuantBuf::new(400, cin);
        let bias = rand_vec(cout, 2);
        for (l, k) in [(0, 3), (0, 5), (1, 3)] {
            let set = h.level(l);
            let kvol = k * k * k;
            let w = rand_vec(kvol * cin * cout, 3 + k as u64);
            let conv = SparseConv::new(
                &spec(LayerKind::Sparse { k, stride: 1 }, cin, cout),
                &Weights::F32(w.clone()),
                bias.clone(),
            )
            .unwrap();
            let x = &x0[..set.len() * cin];
            let mut y = vec![0f32; set.len() * cout];
            conv.forward(
                h.submanifold(l, k),
                x,
                &mut y,
                set.len(),
                false,
                &mut scratch,
            );
            let want = reference_conv(
                set.coords(),
                set.coords(),
                x,
                &w,
                k,
                set.stride(),
                (cin, cout),
                &bias,
            );
            close(&y, &want);
        }
        // Stride 2 from level 0 and level 1.
        for l in 0..2 {
            let (fine, coarse) = (h.level(l), h.level(l + 1));
            let w = rand_vec(8 * cin * cout, 20 + l as u64);
            let conv = SparseConv::new(
                &spec(LayerKind::Sparse { k: 2, stride: 2 }, cin, cout),
                &Weights::F32(w.clone()),
                bias.clone(),
            )
            .unwrap();
            let x = &x0[..fine.len() * cin];
            let mut y = vec![0f32; coarse.len() * cout];
            conv.forward(h.down(l), x, &mut y, coarse.len(), false, &mut scratch);
            let want = reference_conv(
                coarse.coords(),
                fine.coords(),
                x,
                &w,
                2,
                fine.stride(),
                (cin, cout),
                &bias,
            );
            close(&y, &want);
        }
    }

    #[test]
    fn transposed_maps_each_fine_voxel_from_its_parent() {
        let input = coords();
        let (cin, cout) = (4, 3);
        let mut h = CoordHierarchy::new(3, 400, &[]);
        h.build(&input).unwrap();
        let bias = rand_vec(cout, 5);
        let mut scratch = QuantBuf::new(400, cin);
        for l in 0..2 {
            let (fine, coarse) = (h.level(l), h.level(l + 1));
            let s = fine.stride();
            let w = rand_vec(8 * cin * cout, 30 + l as u64);
            let conv = SparseConv::new(
                &spec(LayerKind::SparseTransposed, cin, cout),
                &Weights::F32(w.clone()),
                bias.clone(),
            )
            .unwrap();
            let x = rand_vec(coarse.len() * cin, 9);
            let mut y = vec![0f32; fine.len() * cout];
            conv.forward_transposed(h.down(l), &x, &mut y, fine.len(), true, &mut scratch);
            let cidx = index(coarse.coords());
            let mut want = vec![0f32; fine.len() * cout];
            for (f, c) in fine.coords().iter().enumerate() {
                let p = c.map(|v| v.div_euclid(2 * s) * 2 * s);
                let d = [0, 1, 2].map(|a| ((c[a] - p[a]) / s) as usize);
                let kw = d[0] + 2 * d[1] + 4 * d[2];
                let i = cidx[&p];
                for b in 0..cout {
                    let mut v = bias[b];
                    for a in 0..cin {
                        v += x[i * cin + a] * w[(kw * cin + a) * cout + b];
                    }
                    want[f * cout + b] = v.max(0.0);
                }
            }
            close(&y, &want);
        }
    }

    #[test]
    fn ones_input_conv_equals_the_general_one() {
        let mut h = CoordHierarchy::new(1, 400, &[(0, 5)]);
        h.build(&coords()).unwrap();
        let (n, cin, cout) = (h.level(0).len(), 3, 8);
        let s = spec(LayerKind::Sparse { k: 5, stride: 1 }, cin, cout);
        let w = rand_vec(125 * cin * cout, 40);
        let bias = rand_vec(cout, 41);
        let general = SparseConv::new(&s, &Weights::F32(w.clone()), bias.clone()).unwrap();
        let ones = OnesInputConv::new(&s, &Weights::F32(w), bias).unwrap();
        let mut scratch = QuantBuf::new(n, cin);
        let (mut a, mut b) = (vec![0f32; n * cout], vec![0f32; n * cout]);
        let map = h.submanifold(0, 5);
        general.forward(map, &vec![1.0; n * cin], &mut a, n, true, &mut scratch);
        ones.forward(map, &mut b, n, true);
        close(&a, &b);
    }

    /// The galloping search finds what `partition_point` finds from any guess, duplicates and
    /// values outside the array included.
    #[test]
    fn lower_bound_from_equals_partition_point() {
        let mut s = 7u64;
        for len in [0usize, 1, 2, 3, 17, 100, 1000] {
            let mut v: Vec<u32> = (0..len)
                .map(|_| {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (s >> 58) as u32 * 3
                })
                .collect();
            v.sort();
            for x in 0..200usize {
                let want = v.partition_point(|&o| (o as usize) < x);
                for guess in [0, 1, len / 3, len / 2, len.saturating_sub(1), len, len + 5] {
                    assert_eq!(
                        lower_bound_from(&v, x, guess),
                        want,
                        "len {len} x {x} guess {guess}"
                    );
                }
            }
        }
    }

    #[test]
    fn is_sorted_finds_any_descent() {
        assert!(is_sorted(&[]) && is_sorted(&[5]) && is_sorted(&[1, 1, 2]));
        let mut v: Vec<u32> = (0..1000).collect();
        assert!(is_sorted(&v));
        for i in [1, 255, 256, 257, 999] {
            v.swap(i - 1, i);
            assert!(!is_sorted(&v), "swap at {i}");
            v.swap(i - 1, i);
        }
    }

    /// The stem's convolution split into output-row ranges gives the whole-range result bit
    /// for bit.
    #[test]
    fn ones_input_conv_row_ranges_are_bit_identical() {
        let mut h = CoordHierarchy::new(1, 400, &[(0, 3)]);
        h.build(&coords()).unwrap();
        let (n, cout) = (h.level(0).len(), 19);
        let s = spec(LayerKind::Sparse { k: 3, stride: 1 }, 1, cout);
        let conv = OnesInputConv::new(
            &s,
            &Weights::F32(rand_vec(27 * cout, 42)),
            rand_vec(cout, 43),
        )
        .unwrap();
        let map = h.submanifold(0, 3);
        let mut whole = vec![0f32; n * cout];
        conv.range(map, &mut whole, None, true);
        let mut split = vec![f32::NAN; n * cout];
        let cuts = [0, 1, 57, 58, 200, n];
        for r in cuts.windows(2) {
            let ys = &mut split[r[0] * cout..r[1] * cout];
            conv.range(map, ys, Some((r[0], r[1])), true);
        }
        assert_eq!(bits(&whole), bits(&split));
    }

    /// int8 layers quantise their input once; the result is bit-identical to quantising the
    /// gathered rows at every offset (each offset's product run alone, on the fly).
    #[test]
    fn int8_prequantised_input_is_bit_identical() {
        let input = coords();
        let (cin, cout) = (21, 13);
        let mut h = CoordHierarchy::new(2, 400, &[(0, 3)]);
        h.build(&input).unwrap();
        let n = h.level(0).len();
        let x = rand_vec(n * cin, 50);
        let kvol = 27;
        let q: Vec<i8> = rand_vec(kvol * cin * cout, 51)
            .iter()
            .map(|v| (v * 127.0) as i8)
            .collect();
        let scale = rand_vec(cout, 52)
            .iter()
            .map(|v| 0.01 + v.abs() * 0.01)
            .collect();
        let w = Weights::I8 { q, scale };
        let bias = rand_vec(cout, 53);
        let conv = SparseConv::new(
            &spec(LayerKind::Sparse { k: 3, stride: 1 }, cin, cout),
            &w,
            bias,
        )
        .unwrap();
        let map = h.submanifold(0, 3);
        let mut y = vec![0f32; n * cout];
        let mut xq = QuantBuf::new(n, cin);
        conv.forward(map, &x, &mut y, n, false, &mut xq);
        let mut want = vec![0f32; n * cout];
        conv.w[kvol / 2].matmul(&x, n, &mut want, false);
        for k in 0..kvol {
            let (i, o) = map.pairs(k);
            conv.w[k].gather_matmul_scatter_add(&x, i, o, &mut want, &mut []);
        }
        bias_relu(&mut want, &conv.bias, false);
        assert_eq!(y, want);
        // A buffer too small falls back to quantising on the fly: same bits.
        let mut small = QuantBuf::new(1, cin);
        let mut y2 = vec![0f32; n * cout];
        conv.forward(map, &x, &mut y2, n, false, &mut small);
        assert_eq!(y2, want);
    }

    /// The reference order of the convolution: centre GEMM, then every offset's scatter-add
    /// over all rows (what `forward` computed before it split the output rows).
    fn per_offset(conv: &SparseConv, map: &KernelMap, x: &[f32], n_out: usize) -> Vec<f32> {
        let mut y = vec![0f32; n_out * conv.cout];
        if let Some(c) = map.identity_centre() {
            conv.w[c].matmul(x, n_out, &mut y, false);
        }
        for w in 0..map.kvol() {
            let (i, o) = map.pairs(w);
            conv.w[w].gather_matmul_scatter_add(x, i, o, &mut y, &mut []);
        }
        bias_relu(&mut y, &conv.bias, true);
        y
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// One dispatch per convolution over output-row ranges gives the per-offset result bit for
    /// bit, on one thread and on two, for f32 and int8, submanifold, stride-2 and transposed maps.
    #[test]
    fn output_row_split_is_bit_identical_to_per_offset() {
        let input = coords();
        let mut h = CoordHierarchy::new(3, 400, &[(0, 3), (1, 3)]);
        h.build(&input).unwrap();
        let pool = ThreadPool::new(2);
        // Wide enough that 64-row blocks give several tasks on 300 rows.
        let (cin, cout) = (9, 1100);
        for int8 in [false, true] {
            let make = |kind, kvol, seed| random_conv(kind, kvol, cin, cout, int8, seed);
            let sub = make(LayerKind::Sparse { k: 3, stride: 1 }, 27, 60);
            let down = make(LayerKind::Sparse { k: 2, stride: 2 }, 8, 70);
            let up = make(LayerKind::SparseTransposed, 8, 80);
            let mut xq = QuantBuf::new(400, cin);
            for l in 0..2 {
                let (fine, coarse) = (h.level(l).len(), h.level(l + 1).len());
                let x = rand_vec(fine * cin, 90 + l as u64);
                let xc = rand_vec(coarse * cin, 95 + l as u64);
                let cases: [(&SparseConv, &KernelMap, &[f32], usize, bool); 3] = [
                    (&sub, h.submanifold(l, 3), &x, fine, false),
                    (&down, h.down(l), &x, coarse, false),
                    (&up, h.down(l), &xc, fine, true),
                ];
                for (conv, map, x, n, transposed) in cases {
                    let want = if transposed {
                        // The transposed map is the down map with roles swapped.
                        let mut y = vec![0f32; n * cout];
                        for w in 0..8 {
                            let (f, c) = map.pairs(w);
                            conv.w[w].gather_matmul_scatter_add(x, c, f, &mut y, &mut []);
                        }
                        bias_relu(&mut y, &conv.bias, true);
                        y
                    } else {
                        per_offset(conv, map, x, n)
                    };
                    let outs = |w| {
                        if transposed {
                            map.pairs(w).0
                        } else {
                            map.pairs(w).1
                        }
                    };
                    assert!(
                        (0..map.kvol()).all(|w| is_sorted(outs(w))),
                        "not the split path"
                    );
                    for p in [None, Some(&pool)] {
                        conv.w[0].quantize_input(x, x.len() / cin, &mut xq);
                        let mut y = vec![f32::NAN; n * cout];
                        if transposed {
                            let pairs = |w: usize| {
                                let (f, c) = map.pairs(w);
                                (c, f)
                            };
                            conv.by_output(p, &pairs, None, x, &xq, (&mut y, cout, &[]), n, true);
                        } else {
                            let pairs = |w: usize| map.pairs(w);
                            let c = map.identity_centre();
                            conv.by_output(p, &pairs, c, x, &xq, (&mut y, cout, &[]), n, true);
                        }
                        assert_eq!(
                            bits(&y),
                            bits(&want),
                            "int8 {int8} level {l} pool {}",
                            p.is_some()
                        );
                    }
                }
            }
        }
    }

    /// The concatenation written in place (`[conv, tail]` rows `ldy` wide): the transposed
    /// convolution through `forward_transposed_concat`, and the split and per-offset orders of
    /// a submanifold one, give the dense result's bits followed by the tail rows, f32 and int8,
    /// one thread or two, and write nothing past the rows.
    #[test]
    fn concatenated_output_is_the_dense_result_then_the_tail() {
        let input = coords();
        let mut h = CoordHierarchy::new(3, 400, &[(0, 3)]);
        h.build(&input).unwrap();
        let pool = ThreadPool::new(2);
        const MARK: u32 = 0x7FC0_0F0F;
        let (cin, cout) = (9, 37);
        for int8 in [false, true] {
            let make = |kind, kvol, seed| random_conv(kind, kvol, cin, cout, int8, seed);
            let up = make(LayerKind::SparseTransposed, 8, 100);
            let sub = make(LayerKind::Sparse { k: 3, stride: 1 }, 27, 110);
            let mut xq = QuantBuf::new(400, cin);
            for ct in [0, 1, 16, 19, 40] {
                let ldy = cout + ct;
                let n = h.level(0).len();
                // more skip rows than the level has, as the backbone's stage buffers do
                let tail = rand_vec((n + 3) * ct, 140 + ct as u64);
                let check = |got: &[f32], dense: &[f32], what: &str| {
                    assert_eq!(got.len(), n * ldy + 5);
                    for (k, g) in got.iter().enumerate() {
                        let (r, j) = (k / ldy, k % ldy);
                        let want = match (r < n, j < cout) {
                            (true, true) => dense[r * cout + j].to_bits(),
                            (true, false) => tail[r * ct + j - cout].to_bits(),
                            _ => MARK,
                        };
                        assert_eq!(g.to_bits(), want, "{what} ct {ct} int8 {int8}: {r} {j}");
                    }
                };
                let marked = || vec![f32::from_bits(MARK); n * ldy + 5];
                // The transposed convolution, level 1 -> 0, as the backbone calls it.
                let coarse = h.level(1).len();
                let xc = rand_vec(coarse * cin, 120);
                let mut dense = vec![0f32; n * cout];
                up.forward_transposed(h.down(0), &xc, &mut dense, n, true, &mut xq);
                let mut st = marked();
                let skip = (&tail[..], ct);
                up.forward_transposed_concat(h.down(0), &xc, skip, &mut st, n, true, &mut xq);
                check(&st, &dense, "transposed");
                // A submanifold map, split (one thread and two) and offset by offset.
                let x = rand_vec(n * cin, 130);
                let map = h.submanifold(0, 3);
                let mut dense = vec![0f32; n * cout];
                sub.forward(map, &x, &mut dense, n, true, &mut xq);
                sub.w[0].quantize_input(&x, n, &mut xq);
                let pairs = |w: usize| map.pairs(w);
                let c = map.identity_centre();
                let t = &tail[..n * ct];
                for p in [None, Some(&pool)] {
                    let mut st = marked();
                    sub.by_output(p, &pairs, c, &x, &xq, (&mut st, ldy, t), n, true);
                    check(&st, &dense, "by_output");
                    let mut st = marked();
                    sub.by_offset(p, &pairs, c, &x, &xq, (&mut st, ldy, t), n, true);
                    check(&st, &dense, "by_offset");
                }
            }
        }
    }

    #[test]
    fn refuses_wrong_shapes() {
        let s = spec(LayerKind::Sparse { k: 3, stride: 1 }, 2, 2);
        assert!(SparseConv::new(&s, &Weights::F32(vec![0.0; 10]), vec![0.0; 2]).is_err());
        assert!(SparseConv::new(&s, &Weights::F32(vec![0.0; 108]), vec![0.0; 3]).is_err());
        assert!(SparseConv::new(&s, &Weights::F32(vec![0.0; 108]), vec![0.0; 2]).is_ok());
        let d = spec(LayerKind::Dense, 2, 2);
        assert!(SparseConv::new(&d, &Weights::F32(vec![0.0; 4]), vec![0.0; 2]).is_err());
    }
}
