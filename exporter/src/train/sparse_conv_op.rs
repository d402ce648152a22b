//! Sparse 3-D convolution (MinkowskiEngine semantics) as a candle [`CustomOp2`] whose forward
//! and backward run on the runtime's packed f32 kernels.
//!
//! A convolution is given by its [`ConvMap`]: for every kernel offset `w`, the pairs
//! `(i, o)` of input and output rows it connects; `y[o] += x[i] · W[w]`. The runtime's
//! [`KernelMap`]s (submanifold 3³/5³, stride-2 2³ down, and the transposed 2³ as the down map
//! backwards) convert with [`ConvMap::from_kernel_map`]; a batch is the [`ConvMap::concat`] of
//! its scenes' maps.
//!
//! - Forward: per offset, `W[w]` is packed and
//!   [`PackedMatrix::gather_matmul_scatter_add`] adds `x[in] · W[w]` into `y[out]` (split over
//!   the kernels' thread pool by rows when the outputs of the offset are increasing, else by
//!   column panels).
//! - Backward: `dX[in] += dY[out] · W[w]ᵀ` the same way with the roles of the index lists
//!   swapped; `dW[w] = X[in]ᵀ · dY[out]` from the gathered, transposed input rows times the
//!   gathered output gradient rows packed as the right operand, one product per offset, the
//!   offsets spread over rayon's threads.
//!
//! [`sparse_conv_reference`] is the same convolution through candle's own ops (index_select,
//! matmul, index_add): slow, used to test this one.

use super::cpu::{f32_slice, storage_f32};
use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use econgrasp_runtime::kernel_map::KernelMap;
use econgrasp_runtime::kernels::PackedMatrix;
use rayon::prelude::*;
use std::sync::Arc;

/// Per-offset (input row, output row) pairs of one sparse convolution over a batch.
#[derive(Debug, Clone)]
pub struct ConvMap {
    pub kvol: usize,
    pub n_in: usize,
    pub n_out: usize,
    /// pairs[w] = (input rows, output rows) of kernel offset w; same length.
    pub pairs: Vec<(Vec<u32>, Vec<u32>)>,
}

impl ConvMap {
    /// The map of the transposed convolution: inputs and outputs swapped (n_in <-> n_out).
    pub fn transposed(&self) -> ConvMap {
        ConvMap {
            kvol: self.kvol,
            n_in: self.n_out,
            n_out: self.n_in,
            pairs: self
                .pairs
                .iter()
                .map(|(i, o)| (o.clone(), i.clone()))
                .collect(),
        }
    }

    /// From the runtime's KernelMap of one scene: for a submanifold map whose
    /// `identity_centre()` is Some(c), offset c gets the identity pairs 0..n explicitly.
    pub fn from_kernel_map(m: &KernelMap, n_in: usize, n_out: usize) -> ConvMap {
        let centre = m.identity_centre();
        if centre.is_some() {
            assert_eq!(
                n_in, n_out,
                "a submanifold map has as many outputs as inputs"
            );
        }
        let pairs = (0..m.kvol())
            .map(|w| {
                if Some(w) == centre {
                    let id: Vec<u32> = (0..n_in as u32).collect();
                    (id.clone(), id)
                } else {
                    let (i, o) = m.pairs(w);
                    (i.to_vec(), o.to_vec())
                }
            })
            .collect();
        ConvMap {
            kvol: m.kvol(),
            n_in,
            n_out,
            pairs,
        }
    }

    /// Concatenation of per-scene maps: scene b's input rows shifted by the sum of earlier n_in,
    /// outputs by earlier n_out.
    pub fn concat(maps: &[ConvMap]) -> ConvMap {
        let kvol = maps.first().map_or(0, |m| m.kvol);
        assert!(
            maps.iter().all(|m| m.kvol == kvol && m.pairs.len() == kvol),
            "concatenated maps must share one kernel volume"
        );
        let mut pairs: Vec<(Vec<u32>, Vec<u32>)> = (0..kvol)
            .map(|w| {
                let n: usize = maps.iter().map(|m| m.pairs[w].0.len()).sum();
                (Vec::with_capacity(n), Vec::with_capacity(n))
            })
            .collect();
        let (mut si, mut so) = (0u32, 0u32);
        for m in maps {
            for ((di, dout), (i, o)) in pairs.iter_mut().zip(&m.pairs) {
                di.extend(i.iter().map(|&r| r + si));
                dout.extend(o.iter().map(|&r| r + so));
            }
            si += m.n_in as u32;
            so += m.n_out as u32;
        }
        ConvMap {
            kvol,
            n_in: si as usize,
            n_out: so as usize,
            pairs,
        }
    }

    /// Checks that every offset's lists have one length and index rows of the map's sizes.
    fn validate(&self) -> candle_core::Result<()> {
        if self.pairs.len() != self.kvol {
            bail!(
                "sparse_conv: map has {} offsets, kvol {}",
                self.pairs.len(),
                self.kvol
            );
        }
        for (w, (i, o)) in self.pairs.iter().enumerate() {
            if i.len() != o.len() {
                bail!(
                    "sparse_conv: offset {w} has {} inputs and {} outputs",
                    i.len(),
                    o.len()
                );
            }
            let mi = i.iter().copied().max().map_or(0, |m| m as usize + 1);
            let mo = o.iter().copied().max().map_or(0, |m| m as usize + 1);
            if mi > self.n_in || mo > self.n_out {
                bail!(
                    "sparse_conv: offset {w} indexes input row {} / output row {} of {} / {}",
                    mi.saturating_sub(1),
                    mo.saturating_sub(1),
                    self.n_in,
                    self.n_out
                );
            }
        }
        Ok(())
    }
}

/// The candle op: `y = conv(x, w)` over `map`.
struct SparseConvOp {
    map: Arc<ConvMap>,
}

/// Shapes `(n_in, cin, cout)` of the operands, checked against the map.
fn dims(map: &ConvMap, xs: &Shape, ws: &Shape) -> candle_core::Result<(usize, usize, usize)> {
    let (n_in, cin) = xs.dims2()?;
    let (kvol, wcin, cout) = ws.dims3()?;
    if n_in != map.n_in || kvol != map.kvol || wcin != cin {
        bail!(
            "sparse_conv: x {:?} and w {:?} do not fit a map with n_in {} and kvol {}",
            xs.dims(),
            ws.dims(),
            map.n_in,
            map.kvol
        );
    }
    Ok((n_in, cin, cout))
}

/// `W` row-major `[r, c]` → `Wᵀ` row-major `[c, r]`.
fn transpose(w: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut t = vec![0f32; r * c];
    for (i, row) in w.chunks_exact(c).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            t[j * r + i] = v;
        }
    }
    t
}

/// Rows of the transposed gather handled per block (their cache lines stay in L1).
const GATHER_BLOCK: usize = 32;

/// `out[c, j] = x[idx[j], c]`: the rows `idx` of `x` (`cols` wide), transposed to `[cols, p]`.
fn gather_transposed(x: &[f32], cols: usize, idx: &[u32], out: &mut [f32]) {
    let p = idx.len();
    debug_assert_eq!(out.len(), cols * p);
    for (b, ib) in idx.chunks(GATHER_BLOCK).enumerate() {
        let j0 = b * GATHER_BLOCK;
        let rows: [&[f32]; GATHER_BLOCK] = std::array::from_fn(|k| {
            ib.get(k)
                .map_or(&[][..], |&i| &x[i as usize * cols..][..cols])
        });
        let rows = &rows[..ib.len()];
        for c in 0..cols {
            let dst = &mut out[c * p + j0..][..ib.len()];
            for (d, r) in dst.iter_mut().zip(rows) {
                *d = r[c];
            }
        }
    }
}

/// `out[j] = x[idx[j]]` for rows `cols` wide.
fn gather_rows(x: &[f32], cols: usize, idx: &[u32], out: &mut [f32]) {
    for (d, &i) in out.chunks_exact_mut(cols).zip(idx) {
        d.copy_from_slice(&x[i as usize * cols..][..cols]);
    }
}

/// `dW_w = X[in]ᵀ · dY[out]` into `dw` (`[cin, cout]`), on the calling thread (or the product on
/// the kernels' pool when `pooled`).
fn weight_grad(
    x: &[f32],
    dy: &[f32],
    (cin, cout): (usize, usize),
    pairs: &(Vec<u32>, Vec<u32>),
    dw: &mut [f32],
    pooled: bool,
) {
    let (inp, out) = pairs;
    let p = inp.len();
    if p == 0 {
        dw.fill(0.0);
        return;
    }
    let mut xt = vec![0f32; cin * p];
    gather_transposed(x, cin, inp, &mut xt);
    let mut g = vec![0f32; p * cout];
    gather_rows(dy, cout, out, &mut g);
    let pm = PackedMatrix::from_f32(p, cout, &g);
    drop(g);
    if pooled {
        pm.matmul(&xt, cin, dw, false);
    } else {
        pm.matmul_with(None, &xt, cin, dw, false);
    }
}

impl CustomOp2 for SparseConvOp {
    fn name(&self) -> &'static str {
        "sparse-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let map = &*self.map;
        let (_, cin, cout) = dims(map, l1.shape(), l2.shape())?;
        let x = f32_slice(s1, l1, "sparse_conv: x")?;
        let w = f32_slice(s2, l2, "sparse_conv: w")?;
        let mut y = vec![0f32; map.n_out * cout];
        if cin > 0 && cout > 0 {
            for (k, (inp, out)) in map.pairs.iter().enumerate() {
                if inp.is_empty() {
                    continue;
                }
                let pm = PackedMatrix::from_f32(cin, cout, &w[k * cin * cout..][..cin * cout]);
                pm.gather_matmul_scatter_add(x, inp, out, &mut y, &mut []);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((map.n_out, cout))))
    }

    fn bwd(
        &self,
        arg1: &Tensor,
        arg2: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let map = &*self.map;
        let (n_in, cin, cout) = dims(map, arg1.shape(), arg2.shape())?;
        let xt = arg1.contiguous()?;
        let wt = arg2.contiguous()?;
        let dyt = grad_res.contiguous()?;
        if dyt.dims() != [map.n_out, cout] {
            bail!(
                "sparse_conv: grad {:?} is not [{}, {cout}]",
                dyt.dims(),
                map.n_out
            );
        }
        let (xs, xl) = xt.storage_and_layout();
        let (ws, wl) = wt.storage_and_layout();
        let (dys, dyl) = dyt.storage_and_layout();
        let x = storage_f32(&xs, xl, "sparse_conv: x")?;
        let w = storage_f32(&ws, wl, "sparse_conv: w")?;
        let dy = storage_f32(&dys, dyl, "sparse_conv: grad")?;
        let dev = arg1.device();

        let dx = if arg1.track_op() {
            let mut dx = vec![0f32; n_in * cin];
            if cin > 0 && cout > 0 {
                for (k, (inp, out)) in map.pairs.iter().enumerate() {
                    if inp.is_empty() {
                        continue;
                    }
                    let wk = transpose(&w[k * cin * cout..][..cin * cout], cin, cout);
                    let pm = PackedMatrix::from_f32(cout, cin, &wk);
                    pm.gather_matmul_scatter_add(dy, out, inp, &mut dx, &mut []);
                }
            }
            Some(Tensor::from_vec(dx, (n_in, cin), dev)?)
        } else {
            None
        };

        let dw = if arg2.track_op() {
            let mut dw = vec![0f32; map.kvol * cin * cout];
            if cin > 0 && cout > 0 {
                dw.par_chunks_mut(cin * cout)
                    .zip(map.pairs.par_iter())
                    .for_each(|(dwk, pairs)| weight_grad(x, dy, (cin, cout), pairs, dwk, false));
            }
            Some(Tensor::from_vec(dw, (map.kvol, cin, cout), dev)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// y[n_out, cout] = sum over offsets w and pairs (i, o): y[o] += x[i] · w[w]   with x [n_in, cin]
/// f32, w [kvol, cin, cout] f32. Differentiable in x and w.
pub fn sparse_conv(x: &Tensor, w: &Tensor, map: &Arc<ConvMap>) -> candle_core::Result<Tensor> {
    if x.dtype() != DType::F32 || w.dtype() != DType::F32 {
        bail!("sparse_conv: x and w must be f32");
    }
    dims(map, x.shape(), w.shape())?;
    map.validate()?;
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    x.apply_op2(&w, SparseConvOp { map: map.clone() })
}

/// The same through candle's own ops only (index_select, matmul, index_add) — the slow
/// reference, also differentiable.
pub fn sparse_conv_reference(x: &Tensor, w: &Tensor, map: &ConvMap) -> candle_core::Result<Tensor> {
    let (_, _, cout) = dims(map, x.shape(), w.shape())?;
    map.validate()?;
    let dev = x.device();
    let mut y = Tensor::zeros((map.n_out, cout), x.dtype(), dev)?;
    for (k, (inp, out)) in map.pairs.iter().enumerate() {
        if inp.is_empty() {
            continue;
        }
        let it = Tensor::from_slice(inp, inp.len(), dev)?;
        let ot = Tensor::from_slice(out, out.len(), dev)?;
        let t = x.index_select(&it, 0)?.matmul(&w.get(k)?)?;
        y = y.index_add(&ot, &t, 0)?;
    }
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use econgrasp_runtime::kernel_map::CoordHierarchy;
    use econgrasp_runtime::rng::SplitMix64;

    fn uniform(rng: &mut SplitMix64, n: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| (rng.unit_f64() as f32 * 2.0 - 1.0) * scale)
            .collect()
    }

    /// ~`n` unique random voxels in a `side`³ box.
    fn random_coords(rng: &mut SplitMix64, n: usize, side: usize) -> Vec<[i32; 3]> {
        let mut seen = std::collections::HashSet::new();
        let mut c = Vec::new();
        while c.len() < n {
            let v = [0; 3].map(|_: i32| rng.below(side) as i32);
            if seen.insert(v) {
                c.push(v);
            }
        }
        c
    }

    /// The maps of one random scene: (name, map).
    fn scene_maps(seed: u64) -> Vec<(&'static str, ConvMap)> {
        let mut rng = SplitMix64::new(seed);
        let coords = random_coords(&mut rng, 300, 12);
        let mut h = CoordHierarchy::new(2, 1000, &[(0, 3), (0, 5), (1, 3)]);
        h.build(&coords).unwrap();
        let (n0, n1) = (h.level(0).len(), h.level(1).len());
        let down = ConvMap::from_kernel_map(h.down(0), n0, n1);
        let id: Vec<u32> = (0..n0 as u32).collect();
        vec![
            (
                "subm3",
                ConvMap::from_kernel_map(h.submanifold(0, 3), n0, n0),
            ),
            (
                "subm5",
                ConvMap::from_kernel_map(h.submanifold(0, 5), n0, n0),
            ),
            (
                "subm3-l1",
                ConvMap::from_kernel_map(h.submanifold(1, 3), n1, n1),
            ),
            ("up", down.transposed()),
            ("down", down),
            (
                "1x1",
                ConvMap {
                    kvol: 1,
                    n_in: n0,
                    n_out: n0,
                    pairs: vec![(id.clone(), id)],
                },
            ),
        ]
    }

    /// Random x, w and loss weights r for `map` with `cin → cout` channels.
    fn problem(map: &ConvMap, cin: usize, cout: usize, seed: u64) -> (Var, Var, Tensor) {
        let mut rng = SplitMix64::new(seed);
        let dev = Device::Cpu;
        let x = Var::from_slice(
            &uniform(&mut rng, map.n_in * cin, 1.0),
            (map.n_in, cin),
            &dev,
        )
        .unwrap();
        let w = Var::from_slice(
            &uniform(&mut rng, map.kvol * cin * cout, 0.3),
            (map.kvol, cin, cout),
            &dev,
        )
        .unwrap();
        let r = Tensor::from_vec(
            uniform(&mut rng, map.n_out * cout, 1.0),
            (map.n_out, cout),
            &dev,
        )
        .unwrap();
        (x, w, r)
    }

    fn to_vec(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn assert_close(a: &[f32], b: &[f32], rel: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= rel * scale,
                "{what}[{i}]: {x} vs {y} (scale {scale})"
            );
        }
    }

    /// Forward and gradients of `(y * r).sum()` through the op and the reference.
    fn check_against_reference(name: &str, map: ConvMap, cin: usize, cout: usize, seed: u64) {
        let (x, w, r) = problem(&map, cin, cout, seed);
        let map = Arc::new(map);
        let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
        let yr = sparse_conv_reference(x.as_tensor(), w.as_tensor(), &map).unwrap();
        assert_eq!(y.dims(), [map.n_out, cout]);
        assert_close(&to_vec(&y), &to_vec(&yr), 1e-5, &format!("{name} y"));
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (v, what) in [(&x, "dx"), (&w, "dw")] {
            let a = to_vec(g.get(v.as_tensor()).unwrap());
            let b = to_vec(gr.get(v.as_tensor()).unwrap());
            assert_close(&a, &b, 1e-5, &format!("{name} {what}"));
        }
    }

    #[test]
    fn matches_reference_every_kind() {
        for (k, (name, map)) in scene_maps(1).into_iter().enumerate() {
            assert!(map.pairs.iter().any(|p| !p.0.is_empty()), "{name} is empty");
            for (cin, cout) in [(5, 7), (16, 32), (33, 18)] {
                check_against_reference(name, map.clone(), cin, cout, 100 + k as u64);
            }
        }
    }

    #[test]
    fn matches_reference_concat() {
        let a = scene_maps(2);
        let b = scene_maps(3);
        for ((name, ma), (_, mb)) in a.into_iter().zip(b) {
            let cat = ConvMap::concat(&[ma.clone(), mb.clone()]);
            assert_eq!(
                (cat.n_in, cat.n_out),
                (ma.n_in + mb.n_in, ma.n_out + mb.n_out)
            );
            for (w, (i, o)) in cat.pairs.iter().enumerate() {
                assert_eq!(i.len(), ma.pairs[w].0.len() + mb.pairs[w].0.len());
                assert_eq!(o.len(), i.len());
            }
            check_against_reference(name, cat, 12, 20, 7);
        }
    }

    #[test]
    fn transposed_swaps_roles() {
        let (_, m) = scene_maps(4)
            .into_iter()
            .find(|(n, _)| *n == "down")
            .unwrap();
        let t = m.transposed();
        assert_eq!((t.n_in, t.n_out, t.kvol), (m.n_out, m.n_in, m.kvol));
        for (a, b) in t.pairs.iter().zip(&m.pairs) {
            assert_eq!((&a.0, &a.1), (&b.1, &b.0));
        }
        assert_eq!(t.transposed().pairs, m.pairs);
    }

    #[test]
    fn submanifold_centre_is_explicit_identity() {
        let (_, m) = scene_maps(5).into_iter().next().unwrap();
        let c = m.kvol / 2;
        let id: Vec<u32> = (0..m.n_in as u32).collect();
        assert_eq!(m.pairs[c].0, id);
        assert_eq!(m.pairs[c].1, id);
    }

    /// L = Σ y·r in f64 from the op's f32 output.
    fn loss(x: &Tensor, w: &Tensor, r: &[f32], map: &Arc<ConvMap>) -> f64 {
        let y = to_vec(&sparse_conv(x, w, map).unwrap());
        y.iter().zip(r).map(|(&a, &b)| a as f64 * b as f64).sum()
    }

    #[test]
    fn finite_differences() {
        let maps = scene_maps(6);
        let mut rng = SplitMix64::new(99);
        for (name, map) in maps {
            let (cin, cout) = (6, 5);
            let (x, w, r) = problem(&map, cin, cout, 11);
            let map = Arc::new(map);
            let rv = to_vec(&r);
            let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
            let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for (v, what) in [(&x, "x"), (&w, "w")] {
                let grad = to_vec(g.get(v.as_tensor()).unwrap());
                let base = to_vec(v.as_tensor());
                let shape = v.as_tensor().shape().clone();
                for _ in 0..6 {
                    let e = rng.below(base.len());
                    let eps = 1e-2f32;
                    let at = |d: f32| {
                        let mut p = base.clone();
                        p[e] += d;
                        Tensor::from_vec(p, shape.clone(), &Device::Cpu).unwrap()
                    };
                    let (xp, xm, wp, wm) = if what == "x" {
                        (
                            at(eps),
                            at(-eps),
                            w.as_tensor().clone(),
                            w.as_tensor().clone(),
                        )
                    } else {
                        (
                            x.as_tensor().clone(),
                            x.as_tensor().clone(),
                            at(eps),
                            at(-eps),
                        )
                    };
                    let fd = (loss(&xp, &wp, &rv, &map) - loss(&xm, &wm, &rv, &map))
                        / (2.0 * eps as f64);
                    let an = grad[e] as f64;
                    assert!(
                        (fd - an).abs() <= 2e-2 * an.abs().max(1e-1),
                        "{name} d{what}[{e}]: finite difference {fd} vs analytic {an}"
                    );
                }
            }
        }
    }

    #[test]
    fn empty_offsets_and_empty_map() {
        let dev = Device::Cpu;
        // One empty offset among filled ones.
        let map = ConvMap {
            kvol: 3,
            n_in: 4,
            n_out: 3,
            pairs: vec![
                (vec![0, 3], vec![0, 2]),
                (vec![], vec![]),
                (vec![1], vec![1]),
            ],
        };
        check_against_reference("one empty offset", map, 3, 2, 1);
        // No pairs at all: zeros, zero gradients.
        let map = Arc::new(ConvMap {
            kvol: 2,
            n_in: 5,
            n_out: 4,
            pairs: vec![(vec![], vec![]), (vec![], vec![])],
        });
        let (x, w, r) = problem(&map, 3, 2, 2);
        let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
        assert_eq!(y.dims(), [4, 2]);
        assert!(to_vec(&y).iter().all(|&v| v == 0.0));
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(to_vec(g.get(x.as_tensor()).unwrap())
            .iter()
            .all(|&v| v == 0.0));
        assert!(to_vec(g.get(w.as_tensor()).unwrap())
            .iter()
            .all(|&v| v == 0.0));
        // No output rows, and no rows at all.
        for (n_in, n_out) in [(5, 0), (0, 0)] {
            let map = Arc::new(ConvMap {
                kvol: 1,
                n_in,
                n_out,
                pairs: vec![(vec![], vec![])],
            });
            let x = Var::zeros((n_in, 3), DType::F32, &dev).unwrap();
            let w = Var::zeros((1, 3, 2), DType::F32, &dev).unwrap();
            let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
            assert_eq!(y.dims(), [n_out, 2]);
            let g = y.sum_all().unwrap().backward().unwrap();
            assert_eq!(g.get(w.as_tensor()).unwrap().dims(), [1, 3, 2]);
        }
    }

    #[test]
    fn bad_maps_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((4, 3), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((1, 3, 2), DType::F32, &dev).unwrap();
        let bad = |pairs| {
            Arc::new(ConvMap {
                kvol: 1,
                n_in: 4,
                n_out: 2,
                pairs,
            })
        };
        assert!(sparse_conv(&x, &w, &bad(vec![(vec![4], vec![0])])).is_err());
        assert!(sparse_conv(&x, &w, &bad(vec![(vec![0], vec![2])])).is_err());
        assert!(sparse_conv(&x, &w, &bad(vec![(vec![0, 1], vec![0])])).is_err());
        let w3 = Tensor::zeros((1, 4, 2), DType::F32, &dev).unwrap();
        assert!(sparse_conv(&x, &w3, &bad(vec![(vec![0], vec![0])])).is_err());
    }

    /// ~10k voxels of a sphere shell (radius 40, upper half, radius jittered per voxel).
    fn shell_coords() -> Vec<[i32; 3]> {
        let mut rng = SplitMix64::new(42);
        let mut c = Vec::new();
        for z in 0..=41i32 {
            for y in -41..=41i32 {
                for x in -41..=41i32 {
                    let r = ((x * x + y * y + z * z) as f64).sqrt();
                    if (r - 40.0).abs() < 0.5 + 0.1 * (rng.unit_f64() - 0.5) {
                        c.push([x + 64, y + 64, z + 64]);
                    }
                }
            }
        }
        c
    }

    fn median_ms(mut f: impl FnMut(), reps: usize) -> f64 {
        f();
        let mut t: Vec<f64> = (0..reps)
            .map(|_| {
                let s = std::time::Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        t[reps / 2]
    }

    #[test]
    #[ignore]
    fn timing_subm3_10k_64ch() {
        let coords = shell_coords();
        let mut h = CoordHierarchy::new(1, coords.len(), &[(0, 3)]);
        h.build(&coords).unwrap();
        let n = h.level(0).len();
        let map = ConvMap::from_kernel_map(h.submanifold(0, 3), n, n);
        let pairs: usize = map.pairs.iter().map(|p| p.0.len()).sum();
        println!(
            "voxels {n}, pairs {pairs} ({:.1} per voxel incl. centre), threads {}",
            pairs as f64 / n as f64,
            rayon::current_num_threads()
        );
        let (cin, cout) = (64, 64);
        let (x, w, r) = problem(&map, cin, cout, 5);
        let map = Arc::new(map);
        let reps = 9;
        let fwd = median_ms(|| drop(sparse_conv(&x, &w, &map).unwrap()), reps);
        let fwd_ref = median_ms(|| drop(sparse_conv_reference(&x, &w, &map).unwrap()), reps);
        let y = sparse_conv(&x, &w, &map).unwrap();
        let yr = sparse_conv_reference(&x, &w, &map).unwrap();
        let l = (y * &r).unwrap().sum_all().unwrap();
        let lr = (yr * &r).unwrap().sum_all().unwrap();
        let bwd = median_ms(|| drop(l.backward().unwrap()), reps);
        let bwd_ref = median_ms(|| drop(lr.backward().unwrap()), reps);
        println!("forward  op {fwd:.2} ms, reference {fwd_ref:.2} ms");
        println!("backward op {bwd:.2} ms, reference {bwd_ref:.2} ms");

        // Breakdown of the backward: dX, and dW by rayon over offsets or sequentially with
        // each product on the kernels' pool.
        let xs = to_vec(&x);
        let ws = to_vec(&w);
        let dy = to_vec(&r);
        let dx = median_ms(
            || {
                let mut dx = vec![0f32; n * cin];
                for (k, (inp, out)) in map.pairs.iter().enumerate() {
                    let wk = transpose(&ws[k * cin * cout..][..cin * cout], cin, cout);
                    let pm = PackedMatrix::from_f32(cout, cin, &wk);
                    pm.gather_matmul_scatter_add(&dy, out, inp, &mut dx, &mut []);
                }
            },
            reps,
        );
        let mut dw = vec![0f32; map.kvol * cin * cout];
        let dw_rayon = median_ms(
            || {
                dw.par_chunks_mut(cin * cout)
                    .zip(map.pairs.par_iter())
                    .for_each(|(d, p)| weight_grad(&xs, &dy, (cin, cout), p, d, false))
            },
            reps,
        );
        let dw_pool = median_ms(
            || {
                for (d, p) in dw.chunks_mut(cin * cout).zip(map.pairs.iter()) {
                    weight_grad(&xs, &dy, (cin, cout), p, d, true)
                }
            },
            reps,
        );
        let pmax = map.pairs.iter().map(|p| p.0.len()).max().unwrap();
        let mut xt = vec![0f32; cin * pmax];
        let mut g = vec![0f32; pmax * cout];
        let gathers = median_ms(
            || {
                for (inp, out) in &map.pairs {
                    let p = inp.len();
                    gather_transposed(&xs, cin, inp, &mut xt[..cin * p]);
                    gather_rows(&dy, cout, out, &mut g[..p * cout]);
                }
            },
            reps,
        );
        println!(
            "backward parts: dX {dx:.2} ms, dW rayon {dw_rayon:.2} ms, dW sequential+pool {dw_pool:.2} ms, gathers {gathers:.2} ms"
        );
    }
}
