//! The EconomicGrasp network in candle, layer for layer the runtime's (spec/economicgrasp.md
//! §1-§2), with BatchNorm unfolded so that it trains. Parameter paths are the model format's layer
//! names (`model_format::arch`): `{layer}.weight`, `{layer}.bias` (layers without BN), and
//! `{layer}.bn.{weight,bias,running_mean,running_var}` for the BatchNorm after a layer, so export
//! is folding BatchNorm and writing.
//!
//! Index work comes from the runtime: kernel maps ([`super::batch`]), FPS, the cylinder query and
//! the view rotations. candle does only the differentiable arithmetic.

use super::batch_norm::{tensor_batch_stats, BatchNormOp};
use super::sparse_conv_op::{sparse_conv, ConvMap};
use crate::init::init_unfolded;
use candle_core::{DType, Device, Result, Tensor, Var, D};
use econgrasp_runtime::backbone::topology::{DOWN_LAYERS, LEVELS, UP_LAYERS};
use econgrasp_runtime::model_format::{arch, ArchConfig, LayerKind, LayerSpec};
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::Arc;

/// BatchNorm's epsilon (one fact with the importer's folding) and running-statistics momentum
/// (PyTorch's defaults, as the paper's).
pub use econgrasp_runtime::model_format::state_dict::BN_EPS;
pub const BN_MOMENTUM: f32 = 0.1;
/// LayerNorm's epsilon.
pub const LN_EPS: f64 = 1e-5;
/// Dropout on the attention weights at train time (`AttentionModule`'s `msa_dropout`).
pub const ATTN_DROPOUT: f32 = 0.05;

/// Running statistics of one BatchNorm (not trained; updated by train-mode forwards).
#[derive(Debug, Clone)]
pub struct BnStats {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// BatchNorm over rows (`[rows, C]`: voxels, or seeds × samples): γ, β trained, statistics kept.
pub struct Bn {
    pub gamma: Var,
    pub beta: Var,
    pub stats: RefCell<BnStats>,
    /// A folded bias waiting for its first train-mode batch ([`Bn::unfold`]).
    unfold_pending: RefCell<Option<Vec<f32>>>,
}

impl Bn {
    fn new(c: usize) -> Result<Bn> {
        let dev = Device::Cpu;
        Ok(Bn {
            gamma: Var::from_tensor(&Tensor::ones(c, DType::F32, &dev)?)?,
            beta: Var::from_tensor(&Tensor::zeros(c, DType::F32, &dev)?)?,
            stats: RefCell::new(BnStats {
                mean: vec![0.0; c],
                var: vec![1.0; c],
            }),
            unfold_pending: RefCell::new(None),
        })
    }

    /// Turns this BatchNorm into the folded bias `b` of an exported model: at once exact in eval
    /// mode (γ = 1, β = b, statistics 0 and 1 − ε), and on the first train-mode batch γ, β and
    /// the statistics are set from that batch's statistics (m, v) so that the layer still
    /// computes `z + b` there: γ = √(v + ε), β = m + b. Training then goes on from the export.
    pub fn unfold(&self, b: Vec<f32>) -> Result<()> {
        let c = b.len();
        self.gamma
            .set(&Tensor::ones(c, DType::F32, &Device::Cpu)?)?;
        self.beta
            .set(&Tensor::from_vec(b.clone(), c, &Device::Cpu)?)?;
        *self.stats.borrow_mut() = BnStats {
            mean: vec![0.0; c],
            var: vec![(1.0 - BN_EPS) as f32; c],
        };
        *self.unfold_pending.borrow_mut() = Some(b);
        Ok(())
    }

    /// Train mode normalises with the batch's statistics (biased variance) and moves the running
    /// ones towards them (unbiased variance), as `torch.nn.BatchNorm1d` does; eval mode uses the
    /// running statistics. One fused op ([`super::batch_norm`]).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = x.contiguous()?;
        let n = x.dim(0)?;
        let pending = if train && n > 1 {
            self.unfold_pending.borrow_mut().take()
        } else {
            None
        };
        let (mean, var, batch_stats) = if let Some(b) = pending {
            let (m, v) = tensor_batch_stats(&x)?;
            let gamma: Vec<f32> = v
                .iter()
                .map(|&v| (v as f64 + BN_EPS).sqrt() as f32)
                .collect();
            let beta: Vec<f32> = m.iter().zip(&b).map(|(m, b)| m + b).collect();
            let c = m.len();
            self.gamma.set(&Tensor::from_vec(gamma, c, &Device::Cpu)?)?;
            self.beta.set(&Tensor::from_vec(beta, c, &Device::Cpu)?)?;
            *self.stats.borrow_mut() = BnStats {
                mean: m.clone(),
                var: v.clone(),
            };
            (m, v, true)
        } else if train && n > 1 {
            let (m, v) = tensor_batch_stats(&x)?;
            let mut s = self.stats.borrow_mut();
            let unbias = n as f32 / (n as f32 - 1.0);
            for c in 0..m.len() {
                s.mean[c] = (1.0 - BN_MOMENTUM) * s.mean[c] + BN_MOMENTUM * m[c];
                s.var[c] = (1.0 - BN_MOMENTUM) * s.var[c] + BN_MOMENTUM * v[c] * unbias;
            }
            (m, v, true)
        } else {
            let s = self.stats.borrow();
            (s.mean.clone(), s.var.clone(), false)
        };
        let inv_std = var
            .iter()
            .map(|&v| (1.0 / (v as f64 + BN_EPS).sqrt()) as f32)
            .collect();
        let op = BatchNormOp {
            mean,
            inv_std,
            batch_stats,
        };
        x.apply_op3(self.gamma.as_tensor(), self.beta.as_tensor(), op)
    }
}

/// One layer of `model_format::arch::layers`: its weight (in the file's shape), its own bias or
/// the BatchNorm after it.
pub struct Layer {
    pub spec: LayerSpec,
    pub weight: Var,
    pub bias: Option<Var>,
    pub bn: Option<Bn>,
}

impl Layer {
    fn new(spec: &LayerSpec, index: usize, seed: u64) -> Result<Layer> {
        let (w, b) = init_unfolded(spec, index, seed);
        let dev = Device::Cpu;
        let weight = Var::from_tensor(&Tensor::from_vec(w, spec.weight_shape(), &dev)?)?;
        let bias = match b {
            Some(b) => Some(Var::from_tensor(&Tensor::from_vec(b, spec.cout, &dev)?)?),
            None => None,
        };
        let bn = if spec.bn {
            Some(Bn::new(spec.cout)?)
        } else {
            None
        };
        Ok(Layer {
            spec: spec.clone(),
            weight,
            bias,
            bn,
        })
    }

    fn finish(&self, y: Tensor, relu: bool, train: bool) -> Result<Tensor> {
        let y = match (&self.bias, &self.bn) {
            (_, Some(bn)) => bn.forward(&y, train)?,
            (Some(b), None) => y.broadcast_add(b.as_tensor())?,
            (None, None) => y,
        };
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }

    /// Dense layer on rows `[rows, cin]`.
    pub fn dense(&self, x: &Tensor, relu: bool, train: bool) -> Result<Tensor> {
        debug_assert_eq!(self.spec.kind, LayerKind::Dense);
        self.finish(x.matmul(self.weight.as_tensor())?, relu, train)
    }

    /// Sparse (or transposed) convolution over `map`.
    pub fn conv(&self, x: &Tensor, map: &Arc<ConvMap>, relu: bool, train: bool) -> Result<Tensor> {
        self.finish(sparse_conv(x, self.weight.as_tensor(), map)?, relu, train)
    }

    /// LayerNorm over the last dimension, from elementary ops (candle-nn's fused LayerNorm drops
    /// gradients).
    pub fn layer_norm(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let c = x.broadcast_sub(&mean)?;
        let var = c.sqr()?.mean_keepdim(D::Minus1)?;
        let beta = self.bias.as_ref().expect("LayerNorm beta");
        c.broadcast_div(&(var + LN_EPS)?.sqrt()?)?
            .broadcast_mul(self.weight.as_tensor())?
            .broadcast_add(beta.as_tensor())
    }
}

/// Softmax over the last dimension from elementary ops (candle-nn's `softmax_last_dim` has no
/// backward).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let e = x.broadcast_sub(&x.max_keepdim(D::Minus1)?)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// The kernel maps of one batch ([`super::batch`] builds them from the runtime's).
pub struct BatchMaps {
    /// Rows per level (strides 1, 2, 4, 8, 16).
    pub rows: [usize; LEVELS],
    /// The stem's 5³ (or `stem_kernel`³) map on level 0.
    pub stem: Arc<ConvMap>,
    /// 3³ submanifold maps per level.
    pub subm: [Arc<ConvMap>; LEVELS],
    /// Stride-2 maps level l → l + 1, and their transposes (l + 1 → l).
    pub down: [Arc<ConvMap>; LEVELS - 1],
    pub up: [Arc<ConvMap>; LEVELS - 1],
}

/// Head outputs of every seed of a batch (`S = scenes × num_seeds` rows).
pub struct HeadOut {
    pub view_score: Tensor,
    pub angle: Tensor,
    pub depth: Tensor,
    pub width: Tensor,
    pub score: Tensor,
}

/// The whole network.
pub struct Net {
    pub cfg: ArchConfig,
    layers: Vec<Layer>,
    index: BTreeMap<String, usize>,
}

impl Net {
    /// A fresh network initialised as the paper does (`init::init_unfolded`, BN at identity).
    pub fn new(cfg: &ArchConfig, seed: u64) -> Result<Net> {
        let specs = arch::layers(cfg);
        let mut layers = Vec::with_capacity(specs.len());
        let mut index = BTreeMap::new();
        for (i, s) in specs.iter().enumerate() {
            index.insert(s.name.clone(), i);
            layers.push(Layer::new(s, i, seed)?);
        }
        Ok(Net {
            cfg: cfg.clone(),
            layers,
            index,
        })
    }

    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    pub fn layer(&self, name: &str) -> &Layer {
        &self.layers[*self
            .index
            .get(name)
            .unwrap_or_else(|| panic!("no layer {name}"))]
    }

    /// Every trained tensor with its parameter path, in file order.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        let mut v = Vec::new();
        for l in &self.layers {
            let n = &l.spec.name;
            v.push((format!("{n}.weight"), l.weight.clone()));
            if let Some(b) = &l.bias {
                v.push((format!("{n}.bias"), b.clone()));
            }
            if let Some(bn) = &l.bn {
                v.push((format!("{n}.bn.weight"), bn.gamma.clone()));
                v.push((format!("{n}.bn.bias"), bn.beta.clone()));
            }
        }
        v
    }

    /// Every BatchNorm with its layer name.
    pub fn batch_norms(&self) -> Vec<(&str, &Bn)> {
        self.layers
            .iter()
            .filter_map(|l| l.bn.as_ref().map(|b| (l.spec.name.as_str(), b)))
            .collect()
    }

    fn block(&self, name: &str, x: &Tensor, map: &Arc<ConvMap>, train: bool) -> Result<Tensor> {
        let b = format!("backbone.{name}.0");
        let h = self
            .layer(&format!("{b}.conv1"))
            .conv(x, map, true, train)?;
        let h = self
            .layer(&format!("{b}.conv2"))
            .conv(&h, map, false, train)?;
        let res = match self.index.get(&format!("{b}.downsample")) {
            Some(&i) => self.layers[i].dense(x, false, train)?,
            None => x.clone(),
        };
        (h + res)?.relu()
    }

    /// Backbone stages `stem, block1..block8` and the final features `[rows[0], feat_dim]` of the
    /// level-0 voxels (input features all ones). Same topology as `runtime::backbone`.
    pub fn backbone(&self, maps: &BatchMaps, train: bool) -> Result<Vec<Tensor>> {
        let ones = Tensor::ones(
            (maps.rows[0], self.cfg.in_channels),
            DType::F32,
            &Device::Cpu,
        )?;
        let mut stages = Vec::with_capacity(10);
        stages.push(
            self.layer("backbone.conv0p1s1")
                .conv(&ones, &maps.stem, true, train)?,
        );
        for (i, name) in DOWN_LAYERS.iter().enumerate() {
            let t = self.layer(&format!("backbone.{name}")).conv(
                &stages[i],
                &maps.down[i],
                true,
                train,
            )?;
            let b = self.block(&format!("block{}", i + 1), &t, &maps.subm[i + 1], train)?;
            stages.push(b);
        }
        for (i, name) in UP_LAYERS.iter().enumerate() {
            let lf = LEVELS - 2 - i;
            let u = self.layer(&format!("backbone.{name}")).conv(
                stages.last().unwrap(),
                &maps.up[lf],
                true,
                train,
            )?;
            let cat = Tensor::cat(&[&u, &stages[lf]], 1)?;
            let b = self.block(&format!("block{}", i + 5), &cat, &maps.subm[lf], train)?;
            stages.push(b);
        }
        let fin = self
            .layer("backbone.final")
            .dense(stages.last().unwrap(), false, train)?;
        stages.push(fin);
        Ok(stages)
    }

    /// Graspable logits `[rows, 3]` (objectness 0-1, graspness 2) of feature rows.
    pub fn graspable(&self, feat: &Tensor) -> Result<Tensor> {
        self.layer("graspable.conv_graspable")
            .dense(feat, false, false)
    }

    /// View head: `(view_score [S, 300], residual [S, F])`.
    pub fn view_head(&self, seed_feat: &Tensor) -> Result<(Tensor, Tensor)> {
        let res = self.layer("view.conv1").dense(seed_feat, true, false)?;
        let score = self.layer("view.conv2").dense(&res, false, false)?;
        Ok((score, res))
    }

    /// Single-head attention block over `x [G, L, d]`: `LayerNorm(x + o(softmax(q kᵀ/√d) v))`,
    /// with dropout on the attention weights when `dropout` holds a mask `[G, L, L]` (already
    /// scaled by 1/(1−p)).
    pub fn attention(&self, prefix: &str, x: &Tensor, dropout: Option<&Tensor>) -> Result<Tensor> {
        let (g, l, d) = x.dims3()?;
        let rows = x.reshape((g * l, d))?;
        let lin = |i: usize| -> Result<Tensor> {
            self.layer(&format!("{prefix}.msa.linears.{i}"))
                .dense(&rows, false, false)?
                .reshape((g, l, d))
        };
        let (q, k, v) = (lin(0)?, lin(1)?, lin(2)?);
        let s = (q.matmul(&k.transpose(1, 2)?.contiguous()?)? / (d as f64).sqrt())?;
        let mut a = softmax_last(&s)?;
        if let Some(m) = dropout {
            a = a.mul(m)?;
        }
        let ctx = a.matmul(&v)?.reshape((g * l, d))?;
        let out = self
            .layer(&format!("{prefix}.msa.linears.3"))
            .dense(&ctx, false, false)?;
        let y = (rows + out)?;
        self.layer(&format!("{prefix}.norm1"))
            .layer_norm(&y)?
            .reshape((g, l, d))
    }

    /// Cylinder grouping and the grasp head for `S` seeds: `feat [S, F]` (seed features plus the
    /// view residual), `local_xyz [S·ns, 3]` (grouped coordinates in each seed's frame),
    /// `group_idx [S·ns]` (rows of `feat` grouped per seed), `seed_xyz [S, 3]`.
    #[allow(clippy::too_many_arguments)]
    pub fn grasp_heads(
        &self,
        feat: &Tensor,
        local_xyz: &Tensor,
        group_idx: &Tensor,
        seed_xyz: &Tensor,
        train: bool,
        dropout16: Option<&Tensor>,
        dropout4: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let cfg = &self.cfg;
        let (s, f) = feat.dims2()?;
        let ns = cfg.cylinder_samples;
        // Layer 0 of the grouping MLP on [local_xyz(3), feature(F)]: its feature part depends
        // only on the grouped seed, so it is computed per seed and gathered (as the runtime does).
        let l0 = self.layer("cy_group.mlps.layer0");
        let w = l0.weight.as_tensor();
        let w_xyz = w.narrow(0, 0, 3)?;
        let w_feat = w.narrow(0, 3, f)?;
        let per_seed = feat.matmul(&w_feat)?;
        let h = (local_xyz.matmul(&w_xyz)? + per_seed.index_select(group_idx, 0)?)?;
        let h = l0.finish(h, true, train)?;
        let h = self.layer("cy_group.mlps.layer1").dense(&h, true, train)?;
        let centre = seed_xyz
            .unsqueeze(1)?
            .broadcast_as((s, ns, 3))?
            .reshape((s * ns, 3))?;
        let x = Tensor::cat(&[&h, &centre], 1)?;
        let d = x.dim(1)?;
        let x = self.attention(
            "cy_group.local_interaction_module",
            &x.reshape((s, ns, d))?,
            dropout16,
        )?;
        let x = x.reshape((s * ns, d))?;
        let x = self.layer("cy_group.mlps2.layer0").dense(&x, true, train)?;
        let x = self.layer("cy_group.mlps2.layer1").dense(&x, true, train)?;
        let c = x.dim(1)?;
        let vp = x.reshape((s, ns, c))?.max(1)?;
        let tokens: Vec<Tensor> = ["angle", "depth", "width", "score"]
            .iter()
            .map(|p| {
                self.layer(&format!("grasp_head.conv_{p}_feature"))
                    .dense(&vp, false, false)
            })
            .collect::<Result<_>>()?;
        let t = Tensor::stack(&tokens, 1)?;
        let t = self.attention("grasp_head.global_interaction_module", &t, dropout4)?;
        let out = |p: usize, name: &str| -> Result<Tensor> {
            let tok = t.narrow(1, p, 1)?.squeeze(1)?;
            self.layer(&format!("grasp_head.conv_{name}"))
                .dense(&tok, false, false)
        };
        Ok((
            out(0, "angle")?,
            out(1, "depth")?,
            out(2, "width")?.squeeze(1)?,
            out(3, "score")?,
        ))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use econgrasp_runtime::rng::SplitMix64;

    /// A small configuration of the same architecture, for tests.
    pub(crate) fn tiny() -> ArchConfig {
        ArchConfig {
            init_dim: 4,
            planes: [4, 6, 8, 8, 6, 6, 4, 4],
            feat_dim: 8,
            num_points: 400,
            num_seeds: 24,
            group_mlp: [8, 8],
            group_mlp2: [8, 8],
            token_dim: 4,
            ..ArchConfig::edge()
        }
    }

    pub(crate) fn rand_tensor(rng: &mut SplitMix64, shape: &[usize], scale: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| (rng.unit_f64() as f32 * 2.0 - 1.0) * scale)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Finite differences of the scalar `f` against its backprop gradient w.r.t. `var`, at a
    /// few elements; f32 throughout, so the tolerance is relative to the gradient's scale. The
    /// gradient must match the central difference, or, where a ReLU or a max switches right at
    /// the point (train-mode BatchNorm couples every row, so kinks are common), the one-sided
    /// difference on its side.
    pub(crate) fn check_grad(f: &dyn Fn() -> Result<Tensor>, var: &Var, what: &str) {
        check_grad_eps(f, var, what, 1e-2)
    }

    /// [`check_grad`] with step `eps` (smaller where ReLU kinks and the max over samples sit
    /// close to the evaluation point).
    pub(crate) fn check_grad_eps(f: &dyn Fn() -> Result<Tensor>, var: &Var, what: &str, eps: f32) {
        let grads = f().unwrap().backward().unwrap();
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient"))
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let base = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let dims = var.dims().to_vec();
        let scale = g.iter().fold(0f32, |a, &x| a.max(x.abs())).max(1e-3);
        let n = base.len();
        for k in 0..n.min(12) {
            let i = (k * 7919) % n;
            let at = |d: f32| {
                let mut v = base.clone();
                v[i] += d;
                var.set(&Tensor::from_vec(v, dims.as_slice(), &Device::Cpu).unwrap())
                    .unwrap();
                f().unwrap().to_scalar::<f32>().unwrap()
            };
            let (f0, fp, fm) = (at(0.0), at(eps), at(-eps));
            let (c, r, l) = ((fp - fm) / (2.0 * eps), (fp - f0) / eps, (f0 - fm) / eps);
            var.set(&Tensor::from_vec(base.clone(), dims.as_slice(), &Device::Cpu).unwrap())
                .unwrap();
            let tol = 2e-2 * scale + 1e-3;
            assert!(
                [c, r, l].iter().any(|fd| (fd - g[i]).abs() <= tol),
                "{what}[{i}]: finite differences {c} (left {l}, right {r}), backprop {}",
                g[i]
            );
        }
    }

    /// `sum(y · r)` for a fixed random `r` shaped like `y`.
    pub(crate) fn probe(y: &Tensor, seed: u64) -> Result<Tensor> {
        let mut rng = SplitMix64::new(seed);
        let r = rand_tensor(&mut rng, y.dims(), 1.0);
        (y * r)?.sum_all()
    }

    #[test]
    fn batch_norm_gradients_in_train_mode() {
        let mut rng = SplitMix64::new(1);
        let bn = Bn::new(3).unwrap();
        bn.gamma
            .set(&rand_tensor(&mut rng, &[3], 1.0).affine(1.0, 1.5).unwrap())
            .unwrap();
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[9, 3], 2.0)).unwrap();
        let f = || probe(&bn.forward(x.as_tensor(), true)?, 5);
        check_grad(&f, &x, "bn x");
        check_grad(&f, &bn.gamma, "bn gamma");
        check_grad(&f, &bn.beta, "bn beta");
        // The running statistics moved towards the batch's.
        assert!(bn.stats.borrow().mean.iter().any(|&m| m != 0.0));
    }

    #[test]
    fn layer_norm_and_softmax_gradients() {
        let cfg = tiny();
        let net = Net::new(&cfg, 3).unwrap();
        let ln = net.layer("grasp_head.global_interaction_module.norm1");
        let mut rng = SplitMix64::new(2);
        ln.weight
            .set(&rand_tensor(&mut rng, &[4], 1.0).affine(1.0, 1.0).unwrap())
            .unwrap();
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[5, 4], 1.0)).unwrap();
        let f = || probe(&ln.layer_norm(x.as_tensor())?, 7);
        check_grad(&f, &x, "layer norm x");
        check_grad(&f, &ln.weight, "layer norm gamma");
        let f = || probe(&softmax_last(&(x.as_tensor() * 3.0)?)?, 8);
        check_grad(&f, &x, "softmax x");
    }

    #[test]
    fn attention_gradients() {
        let cfg = tiny();
        let net = Net::new(&cfg, 4).unwrap();
        let mut rng = SplitMix64::new(3);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[3, 4, cfg.token_dim], 1.0)).unwrap();
        let p = "grasp_head.global_interaction_module";
        let f = || probe(&net.attention(p, x.as_tensor(), None)?, 9);
        check_grad(&f, &x, "attention x");
        for i in 0..4 {
            let l = net.layer(&format!("{p}.msa.linears.{i}"));
            check_grad(&f, &l.weight, &format!("attention linear {i} weight"));
            check_grad(
                &f,
                l.bias.as_ref().unwrap(),
                &format!("attention linear {i} bias"),
            );
        }
    }

    /// The whole grouping and grasp head, in train mode (BN on batch statistics), w.r.t. the
    /// seed features and a few weights of every kind.
    #[test]
    fn grasp_head_gradients() {
        let cfg = tiny();
        let net = Net::new(&cfg, 5).unwrap();
        let (s, ns) = (6usize, cfg.cylinder_samples);
        let mut rng = SplitMix64::new(4);
        let feat = Var::from_tensor(&rand_tensor(&mut rng, &[s, cfg.feat_dim], 1.0)).unwrap();
        let local = rand_tensor(&mut rng, &[s * ns, 3], 1.0);
        let idx: Vec<u32> = (0..s * ns).map(|_| rng.below(s) as u32).collect();
        let idx = Tensor::from_vec(idx, s * ns, &Device::Cpu).unwrap();
        let xyz = rand_tensor(&mut rng, &[s, 3], 0.3);
        let f = || {
            let (a, d, w, sc) =
                net.grasp_heads(feat.as_tensor(), &local, &idx, &xyz, true, None, None)?;
            let t = Tensor::cat(&[&a, &d, &w.unsqueeze(1)?, &sc], 1)?;
            probe(&t, 10)
        };
        check_grad_eps(&f, &feat, "heads seed features", 1e-3);
        for name in [
            "cy_group.mlps.layer0",
            "cy_group.mlps2.layer1",
            "cy_group.local_interaction_module.msa.linears.2",
            "grasp_head.conv_score_feature",
            "grasp_head.conv_angle",
        ] {
            check_grad_eps(&f, &net.layer(name).weight, name, 1e-3);
        }
        let bn = net.layer("cy_group.mlps.layer1").bn.as_ref().unwrap();
        check_grad_eps(&f, &bn.gamma, "grouping bn gamma", 1e-3);
    }
}
