//! The training losses of EconomicGrasp (`models/loss_economicgrasp.py`, spec/economicgrasp.md §4)
//! in candle, built from elementary differentiable ops only (candle 0.11's fused softmax and
//! `scatter_add`'s init gradient are avoided): cross-entropy is a log-softmax with the detached
//! row maximum times a one-hot target, SmoothL1 (β = 1) is `0.5·min(d,1)² + (d − min(d,1))` with
//! `d = |x − y|`.
//!
//! `total = 1·objectness + 10·graspness + 100·view + angle + depth + score + 10·width`. The angle,
//! depth, score and width terms are means over the valid seeds; with no valid seed they are
//! `0·sum(loss)` (zero, graph intact), like the reference. Every input may be f32 or f64 (the
//! labels and mask are cast to the prediction's dtype).

use candle_core::{bail, DType, Result, Tensor};
use econgrasp_runtime::gripper::WIDTH_TARGET_SCALE;

/// Loss weights (`utils/arguments.py`).
pub const W_OBJECTNESS: f64 = 1.0;
pub const W_GRASPNESS: f64 = 10.0;
pub const W_VIEW: f64 = 100.0;
pub const W_ANGLE: f64 = 1.0;
pub const W_DEPTH: f64 = 1.0;
pub const W_SCORE: f64 = 1.0;
pub const W_WIDTH: f64 = 10.0;

/// Number of score classes (class c stands for score 0.2·c).
pub const NUM_SCORE_CLASSES: usize = 6;

pub struct LossInputs<'a> {
    /// `[P, 2]` logits, all points of the batch.
    pub objectness: &'a Tensor,
    /// `[P]` u32 (seg > 0).
    pub objectness_label: &'a Tensor,
    /// `[P]` predicted.
    pub graspness: &'a Tensor,
    /// `[P]` float.
    pub graspness_label: &'a Tensor,
    /// `[S, 300]` predicted (S = all seeds of the batch).
    pub view_score: &'a Tensor,
    /// `[S, 300]` float.
    pub view_label: &'a Tensor,
    /// `[S, 13]` logits.
    pub angle: &'a Tensor,
    /// `[S, 5]` logits.
    pub depth: &'a Tensor,
    /// `[S, 6]` logits.
    pub score: &'a Tensor,
    /// `[S]` predicted (the target is `width_m · 10`).
    pub width: &'a Tensor,
    /// `[S]` u32.
    pub angle_label: &'a Tensor,
    /// `[S]` u32.
    pub depth_label: &'a Tensor,
    /// `[S]` float score in 0..1 as the assignment gives it (`k / 10` of the stored integer k).
    /// The class is the reference's `floor(score·10/2)`, computed as `round(10·score) / 2` on the
    /// integer so that float rounding of `k / 10` cannot move it.
    pub score_label: &'a Tensor,
    /// `[S]` float, metres.
    pub width_label: &'a Tensor,
    /// `[S]` float 0/1.
    pub valid: &'a Tensor,
}

/// The weighted total (with its graph) and each unweighted term.
pub struct LossTerms {
    pub total: Tensor,
    pub objectness: f32,
    pub graspness: f32,
    pub view: f32,
    pub angle: f32,
    pub depth: f32,
    pub score: f32,
    pub width: f32,
}

/// `log_softmax` over the last dimension of `[N, C]`, from elementary ops (the maximum is detached;
/// its gradient cancels exactly anyway).
fn log_softmax(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(1)?.detach();
    let d = x.broadcast_sub(&m)?;
    let lse = d.exp()?.sum_keepdim(1)?.log()?;
    d.broadcast_sub(&lse)
}

/// One-hot `[N, C]` of classes `[N]` in `dtype`; a class outside 0..C is an error.
fn one_hot(classes: &[u32], c: usize, dtype: DType, like: &Tensor) -> Result<Tensor> {
    let mut v = vec![0f32; classes.len() * c];
    for (i, &k) in classes.iter().enumerate() {
        if k as usize >= c {
            bail!("class {k} out of range 0..{c}");
        }
        v[i * c + k as usize] = 1.0;
    }
    Tensor::from_vec(v, (classes.len(), c), like.device())?.to_dtype(dtype)
}

/// Per-row cross-entropy `[N]` of logits `[N, C]` and classes `[N]`.
fn cross_entropy(logits: &Tensor, classes: &[u32]) -> Result<Tensor> {
    let (n, c) = logits.dims2()?;
    if classes.len() != n {
        bail!("cross-entropy: {n} rows but {} labels", classes.len());
    }
    let oh = one_hot(classes, c, logits.dtype(), logits)?;
    (log_softmax(logits)? * oh)?.sum(1)?.neg()
}

/// Elementwise SmoothL1 with β = 1.
fn smooth_l1(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let d = (x - y)?.abs()?;
    let m = d.minimum(1.0)?;
    (m.sqr()? * 0.5)? + (d - m)?
}

/// Mean of `l` over the entries where `mask` is 1; `0·sum(l)` when the mask is empty (zero value,
/// zero gradients, every input still in the graph).
fn masked_mean(l: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let count: f64 = mask.to_dtype(DType::F64)?.sum_all()?.to_scalar()?;
    if count == 0.0 {
        // A tensor zero, not `affine(0, 0)`: candle's backprop prunes an affine with mul 0, and the
        // heads would get no gradient entry at all.
        let s = l.sum_all()?;
        s.mul(&s.zeros_like()?.detach())
    } else {
        (l * mask)?.sum_all()? / count
    }
}

/// Score class of a score in 0..1 (`k / 10` of the stored integer k): the reference's
/// `floor(score·10/2)`, as `round(10·score) / 2` so that `k / 10` in f32 cannot slip below a class
/// edge; clamped to 0..5.
pub fn score_class(score: f64) -> u32 {
    ((score * 10.0).round().max(0.0) as u32 / 2).min(NUM_SCORE_CLASSES as u32 - 1)
}

fn u32s(t: &Tensor) -> Result<Vec<u32>> {
    t.to_dtype(DType::U32)?.to_vec1()
}

fn scalar(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?.to_scalar()
}

/// All loss terms and the weighted total.
pub fn losses(x: &LossInputs) -> Result<LossTerms> {
    let dt = x.view_score.dtype();
    let s = x.view_score.dim(0)?;
    for (name, t) in [
        ("angle", x.angle),
        ("depth", x.depth),
        ("score", x.score),
        ("width", x.width),
        ("angle_label", x.angle_label),
        ("depth_label", x.depth_label),
        ("score_label", x.score_label),
        ("width_label", x.width_label),
        ("valid", x.valid),
        ("view_label", x.view_label),
    ] {
        if t.dim(0)? != s {
            bail!("losses: {name} has {} rows, the view scores {s}", t.dim(0)?);
        }
    }
    if x.score.dim(1)? != NUM_SCORE_CLASSES {
        bail!("losses: score logits need {NUM_SCORE_CLASSES} classes");
    }

    // Objectness: CE over all points, mean.
    let obj_label = u32s(x.objectness_label)?;
    let objectness = cross_entropy(x.objectness, &obj_label)?.mean_all()?;

    // Graspness: SmoothL1 over the points labelled as object.
    let gl = x.graspness_label.to_dtype(x.graspness.dtype())?;
    let obj_mask: Vec<f32> = obj_label.iter().map(|&k| (k == 1) as u8 as f32).collect();
    let obj_mask = Tensor::from_vec(obj_mask, obj_label.len(), x.graspness.device())?
        .to_dtype(x.graspness.dtype())?;
    let graspness = masked_mean(&smooth_l1(x.graspness, &gl)?, &obj_mask)?;

    // View: SmoothL1 over every seed and view.
    let view = smooth_l1(x.view_score, &x.view_label.to_dtype(dt)?)?.mean_all()?;

    // Selective terms over the valid seeds.
    let valid = x.valid.to_dtype(dt)?;
    let angle = masked_mean(&cross_entropy(x.angle, &u32s(x.angle_label)?)?, &valid)?;
    let depth = masked_mean(&cross_entropy(x.depth, &u32s(x.depth_label)?)?, &valid)?;
    let score_class: Vec<u32> = x
        .score_label
        .to_dtype(DType::F64)?
        .to_vec1::<f64>()?
        .iter()
        .map(|&v| score_class(v))
        .collect();
    let score = masked_mean(&cross_entropy(x.score, &score_class)?, &valid)?;
    let width_target = (x.width_label.to_dtype(x.width.dtype())? * WIDTH_TARGET_SCALE as f64)?;
    let width = masked_mean(&smooth_l1(x.width, &width_target)?, &valid)?;

    let total = ((&objectness * W_OBJECTNESS)?
        + (&graspness * W_GRASPNESS)?
        + (&view * W_VIEW)?
        + (&angle * W_ANGLE)?
        + (&depth * W_DEPTH)?
        + (&score * W_SCORE)?
        + (&width * W_WIDTH)?)?;
    Ok(LossTerms {
        objectness: scalar(&objectness)?,
        graspness: scalar(&graspness)?,
        view: scalar(&view)?,
        angle: scalar(&angle)?,
        depth: scalar(&depth)?,
        score: scalar(&score)?,
        width: scalar(&width)?,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::assign::golden::Golden;
    use candle_core::{Device, Var};

    fn t_f32(v: Vec<f32>, shape: &[usize]) -> Tensor {
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn t_u32(v: Vec<i32>, shape: &[usize]) -> Tensor {
        let v: Vec<u32> = v.into_iter().map(|x| x as u32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// `[B, C, M]` head output → `[B·M, C]`.
    fn heads(g: &Golden, name: &str) -> Tensor {
        let (s, v) = g.f32(name);
        let t = t_f32(v, &s).transpose(1, 2).unwrap().contiguous().unwrap();
        t.reshape((s[0] * s[2], s[1])).unwrap()
    }

    fn flat(g: &Golden, name: &str) -> Tensor {
        let (s, v) = g.f32(name);
        let n = v.len();
        t_f32(v, &s).reshape(n).unwrap()
    }

    /// The paper's `get_loss` on the fixture's random predictions and its own labels.
    #[test]
    fn golden_losses() {
        let Some(g) = Golden::open() else { return };
        let objectness = heads(&g, "pred.objectness_score");
        let (s, v) = g.i32("label.objectness_label");
        let objectness_label = t_u32(v, &[s[0] * s[1]]);
        let graspness = flat(&g, "pred.graspness_score");
        let graspness_label = flat(&g, "label.graspness_label");
        let (s, v) = g.f32("pred.view_score");
        let view_score = t_f32(v, &[s[0] * s[1], s[2]]);
        let (s, v) = g.f32("batch_grasp_view_graspness");
        let view_label = t_f32(v, &[s[0] * s[1], s[2]]);
        let angle = heads(&g, "pred.grasp_angle_pred");
        let depth = heads(&g, "pred.grasp_depth_pred");
        let score = heads(&g, "pred.grasp_score_pred");
        let width = flat(&g, "pred.grasp_width_pred");
        let (s, v) = g.i32("batch_grasp_rotations");
        let angle_label = t_u32(v, &[s[0] * s[1]]);
        let (_, v) = g.i32("batch_grasp_depth");
        let depth_label = t_u32(v, &[s[0] * s[1]]);
        let score_label = flat(&g, "batch_grasp_score");
        let width_label = flat(&g, "batch_grasp_width");
        let (_, v) = g.u8("batch_valid_mask");
        let valid = t_f32(v.iter().map(|&x| x as f32).collect(), &[v.len()]);
        let l = losses(&LossInputs {
            objectness: &objectness,
            objectness_label: &objectness_label,
            graspness: &graspness,
            graspness_label: &graspness_label,
            view_score: &view_score,
            view_label: &view_label,
            angle: &angle,
            depth: &depth,
            score: &score,
            width: &width,
            angle_label: &angle_label,
            depth_label: &depth_label,
            score_label: &score_label,
            width_label: &width_label,
            valid: &valid,
        })
        .unwrap();
        let meta = g.meta();
        let want = |k: &str| meta["losses"][k].as_f64().unwrap();
        let total: f32 = l.total.to_scalar().unwrap();
        for (name, got, key) in [
            ("objectness", l.objectness, "B: Objectness Loss"),
            ("graspness", l.graspness, "B: Graspness Loss"),
            ("view", l.view, "B: View Loss"),
            ("angle", l.angle, "B: Angle Loss"),
            ("depth", l.depth, "B: Depth Loss"),
            ("score", l.score, "B: Score Loss"),
            ("width", l.width, "B: Width Loss"),
            ("total", total, "A: Overall Loss"),
        ] {
            let w = want(key);
            let rel = (got as f64 - w).abs() / w.abs();
            println!("{name}: {got} vs {w} (rel {rel:.2e})");
            assert!(rel < 1e-5, "{name}: {got} vs {w} (rel {rel:.2e})");
        }
    }

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
            (0..n).map(|_| (self.next() * 2.0 - 1.0) * scale).collect()
        }
    }

    /// Random predictions (as variables) and labels of a small batch.
    struct Case {
        preds: Vec<Var>,
        labels: Vec<Tensor>,
    }

    const P: usize = 40;
    const S: usize = 12;

    fn case(seed: u64, all_invalid: bool) -> Case {
        let mut r = Rng(seed);
        let d = &Device::Cpu;
        let var = |v: Vec<f64>, shape: &[usize]| {
            Var::from_tensor(&Tensor::from_vec(v, shape, d).unwrap()).unwrap()
        };
        // Scales chosen so that the SmoothL1 terms see both branches.
        let preds = vec![
            var(r.vec(P * 2, 2.0), &[P, 2]),
            var(r.vec(P, 1.5), &[P]),
            var(r.vec(S * 300, 1.5), &[S, 300]),
            var(r.vec(S * 13, 2.0), &[S, 13]),
            var(r.vec(S * 5, 2.0), &[S, 5]),
            var(r.vec(S * 6, 2.0), &[S, 6]),
            var(r.vec(S, 1.5), &[S]),
        ];
        let u = |v: Vec<u32>| {
            let n = v.len();
            Tensor::from_vec(v, n, d).unwrap()
        };
        let f = |v: Vec<f64>| {
            let n = v.len();
            Tensor::from_vec(v, n, d).unwrap()
        };
        let obj: Vec<u32> = (0..P).map(|_| (r.next() < 0.6) as u32).collect();
        let gl: Vec<f64> = (0..P).map(|_| r.next()).collect();
        let vl = Tensor::from_vec(
            (0..S * 300).map(|_| r.next()).collect::<Vec<f64>>(),
            (S, 300),
            d,
        )
        .unwrap();
        let al: Vec<u32> = (0..S).map(|_| (r.next() * 13.0) as u32 % 13).collect();
        let dl: Vec<u32> = (0..S).map(|_| (r.next() * 5.0) as u32 % 5).collect();
        let sl: Vec<f64> = (0..S)
            .map(|_| ((r.next() * 11.0) as u32 % 11) as f64 / 10.0)
            .collect();
        let wl: Vec<f64> = (0..S).map(|_| r.next() * 0.1).collect();
        let valid: Vec<f64> = (0..S)
            .map(|_| {
                if all_invalid {
                    0.0
                } else {
                    (r.next() < 0.6) as u8 as f64
                }
            })
            .collect();
        let labels = vec![u(obj), f(gl), vl, u(al), u(dl), f(sl), f(wl), f(valid)];
        Case { preds, labels }
    }

    fn run(c: &Case) -> LossTerms {
        let (p, l) = (&c.preds, &c.labels);
        losses(&LossInputs {
            objectness: p[0].as_tensor(),
            objectness_label: &l[0],
            graspness: p[1].as_tensor(),
            graspness_label: &l[1],
            view_score: p[2].as_tensor(),
            view_label: &l[2],
            angle: p[3].as_tensor(),
            depth: p[4].as_tensor(),
            score: p[5].as_tensor(),
            width: p[6].as_tensor(),
            angle_label: &l[3],
            depth_label: &l[4],
            score_label: &l[5],
            width_label: &l[6],
            valid: &l[7],
        })
        .unwrap()
    }

    fn total(c: &Case) -> f64 {
        run(c).total.to_scalar::<f64>().unwrap()
    }

    /// Backprop against central finite differences (f64, ε = 1e-6) on a few elements of every
    /// prediction.
    #[test]
    fn gradients_match_finite_differences() {
        let c = case(7, false);
        let l = run(&c);
        let grads = l.total.backward().unwrap();
        let eps = 1e-6;
        let mut r = Rng(99);
        for (k, v) in c.preds.iter().enumerate() {
            let g = grads
                .get(v.as_tensor())
                .expect("a gradient for every prediction");
            let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let shape = v.as_tensor().shape().clone();
            let mut nonzero = 0;
            for _ in 0..6 {
                let i = (r.next() * base.len() as f64) as usize % base.len();
                let at = |x: f64| {
                    let mut b = base.clone();
                    b[i] = x;
                    v.set(&Tensor::from_vec(b, shape.clone(), &Device::Cpu).unwrap())
                        .unwrap();
                    total(&c)
                };
                let fd = (at(base[i] + eps) - at(base[i] - eps)) / (2.0 * eps);
                at(base[i]);
                let tol = 1e-6 + 1e-5 * fd.abs();
                assert!(
                    (fd - g[i]).abs() < tol,
                    "pred {k} elem {i}: backprop {} vs fd {fd}",
                    g[i]
                );
                nonzero += (g[i] != 0.0) as usize;
            }
            assert!(nonzero > 0, "pred {k}: all sampled gradients are zero");
        }
    }

    /// No valid seed: the selective terms are 0, the total and every gradient finite, and the
    /// selective heads get zero gradient.
    #[test]
    fn all_invalid_mask_is_finite() {
        let c = case(11, true);
        let l = run(&c);
        assert_eq!((l.angle, l.depth, l.score, l.width), (0.0, 0.0, 0.0, 0.0));
        let t: f64 = l.total.to_scalar().unwrap();
        assert!(t.is_finite() && t > 0.0);
        let grads = l.total.backward().unwrap();
        for (k, v) in c.preds.iter().enumerate() {
            let g: Vec<f64> = grads
                .get(v.as_tensor())
                .expect("graph intact")
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert!(g.iter().all(|x| x.is_finite()), "pred {k}");
            if k >= 3 {
                assert!(g.iter().all(|&x| x == 0.0), "pred {k}");
            }
        }
    }

    /// The score class is taken from the stored integer: k/10 in f32 never slips below a class edge.
    #[test]
    fn score_class_edges() {
        let classes: Vec<u32> = (0..=10u8)
            .map(|k| score_class((k as f32 / 10.0) as f64))
            .collect();
        assert_eq!(classes, [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5]);
    }
}
