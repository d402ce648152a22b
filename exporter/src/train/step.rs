//! One forward pass of a batch with the paper's training-time choices (spec §2.2-§2.5, §3):
//! graspable mask and FPS seeds from the network's own predictions, views sampled in proportion
//! to the normalised view scores, the cylinder grouped in the matched label frame, labels
//! assigned per seed, and the loss terms.

use super::assign::{assign, Assignment, ObjectLabels};
use super::batch::{purpose, stream, Sample, Voxelized};
use super::loss::{losses, LossInputs, LossTerms};
use super::net::{Net, ATTN_DROPOUT};
use crate::data::SceneRecord;
use candle_core::{Device, Result, Tensor};
use econgrasp_runtime::cylinder::Cylinder;
use econgrasp_runtime::fps::{Fps, Seeds};
use econgrasp_runtime::heads::argmax;
use econgrasp_runtime::views::view_rotation;
use std::time::{Duration, Instant};

/// Seeds of one scene: point indices within the sample, FPS over the graspable mask.
pub fn pick_seeds(
    fps: &mut Fps,
    points: &[[f32; 3]],
    logits: &[f32],
    threshold: f32,
    m: usize,
) -> Vec<u32> {
    let mut cand: Vec<u32> = (0..points.len() as u32)
        .filter(|&i| {
            let r = &logits[3 * i as usize..3 * i as usize + 3];
            r[1] > r[0] && r[2] > threshold
        })
        .collect();
    // An untrained network may mark no point graspable; the reference would crash there.
    // Falling back to every point keeps the heads training from the first step.
    if cand.is_empty() {
        cand = (0..points.len() as u32).collect();
    }
    let mut seeds = Seeds::new();
    fps.sample(points, &cand, m, &mut seeds);
    let mut v: Vec<u32> = seeds.iter().copied().collect();
    // FPS repeats picks once the candidates run out, so it returns m seeds (m ≤ MAX_SEEDS);
    // should it return fewer, repeat them in order, as it would.
    for i in 0..m.saturating_sub(v.len()) {
        v.push(v[i]);
    }
    v
}

/// A view per seed drawn in proportion to its min-max normalised scores (`torch.multinomial`
/// on `(s − min)/(max − min + 1e-8)`: the lowest view has probability 0).
pub fn sample_view(scores: &[f32], u: f64) -> usize {
    let (lo, hi) = scores
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let w: Vec<f64> = scores
        .iter()
        .map(|&s| ((s - lo) / (hi - lo + 1e-8)) as f64)
        .collect();
    let total: f64 = w.iter().sum();
    if total <= 0.0 || !total.is_finite() {
        return argmax(scores);
    }
    let mut t = u * total;
    for (i, &x) in w.iter().enumerate() {
        if t < x {
            return i;
        }
        t -= x;
    }
    w.iter().rposition(|&x| x > 0.0).unwrap_or(0)
}

/// Times of the parts of a step (loading is measured by the caller).
#[derive(Debug, Default, Clone, Copy)]
pub struct StepTimes {
    pub load: Duration,
    pub assign: Duration,
    pub forward: Duration,
    pub backward: Duration,
    pub optimizer: Duration,
}

/// The loss of one batch, and the time spent in label assignment inside the forward.
pub struct Forward {
    pub terms: LossTerms,
    pub assign: Duration,
    pub seeds_valid: usize,
    pub seeds: usize,
    /// How often the heads' argmax equals the label, over the valid seeds whose view has a
    /// grasp (score > 0): the seeds that decide the grasps at test time.
    pub accuracy: HeadAccuracy,
}

#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
pub struct HeadAccuracy {
    pub positive_seeds: usize,
    pub angle: usize,
    pub depth: usize,
    pub score: usize,
}

fn head_accuracy(
    heads: [&Tensor; 3],
    labels: [&[u32]; 2],
    score: &[f32],
    valid: &[f32],
) -> Result<HeadAccuracy> {
    let rows = |t: &Tensor| -> Result<(Vec<f32>, usize)> {
        Ok((t.flatten_all()?.to_vec1::<f32>()?, t.dim(1)?))
    };
    let ((a, na), (d, nd), (sc, ns)) = (rows(heads[0])?, rows(heads[1])?, rows(heads[2])?);
    let mut acc = HeadAccuracy::default();
    for i in (0..valid.len()).filter(|&i| valid[i] > 0.0 && score[i] > 0.0) {
        let class = |x: &[f32], k: usize| argmax(&x[i * k..(i + 1) * k]);
        acc.positive_seeds += 1;
        acc.angle += (class(&a, na) == labels[0][i] as usize) as usize;
        acc.depth += (class(&d, nd) == labels[1][i] as usize) as usize;
        acc.score += (class(&sc, ns) as u32 == super::loss::score_class(score[i] as f64)) as usize;
    }
    Ok(acc)
}

/// Forward of a training batch with its losses.
#[allow(clippy::too_many_arguments)]
pub fn forward_train(
    net: &Net,
    scenes: &[SceneRecord],
    samples: &[Sample],
    vox: &Voxelized,
    fps: &mut Fps,
    seed: u64,
    step: u64,
) -> Result<Forward> {
    let cfg = &net.cfg;
    let dev = Device::Cpu;
    let (n, m, ns, nv) = (
        cfg.num_points,
        cfg.num_seeds,
        cfg.cylinder_samples,
        cfg.num_views,
    );
    let b = samples.len();
    let stages = net.backbone(&vox.maps, true)?;
    let feats = stages.last().expect("final stage");
    let vox_logits = net.graspable(feats)?;
    let rows = Tensor::from_slice(&vox.point_rows, vox.point_rows.len(), &dev)?;
    let logits = vox_logits.index_select(&rows, 0)?;
    let lv = logits.flatten_all()?.to_vec1::<f32>()?;

    // Seeds per scene from the predicted graspable mask.
    let mut seed_rows = Vec::with_capacity(b * m);
    let mut seed_xyz = Vec::with_capacity(b * m);
    for (k, s) in samples.iter().enumerate() {
        let l = &lv[k * n * 3..(k + 1) * n * 3];
        for i in pick_seeds(fps, &s.points, l, cfg.graspness_threshold, m) {
            seed_rows.push(vox.point_rows[k * n + i as usize]);
            seed_xyz.push(s.points[i as usize]);
        }
    }
    let seed_rows_t = Tensor::from_slice(&seed_rows, seed_rows.len(), &dev)?;
    let seed_feat = feats.index_select(&seed_rows_t, 0)?;
    let (view_score, res) = net.view_head(&seed_feat)?;
    let vs = view_score.flatten_all()?.to_vec1::<f32>()?;

    // Views sampled from the scores, labels assigned in the matched label frames.
    let t_assign = Instant::now();
    let mut assigned: Vec<Assignment> = Vec::with_capacity(b);
    for (k, s) in samples.iter().enumerate() {
        let mut rng = stream(seed, step, k as u64, purpose::VIEWS);
        let picked: Vec<usize> = (0..m)
            .map(|i| {
                let r = (k * m + i) * nv;
                sample_view(&vs[r..r + nv], rng.unit_f64())
            })
            .collect();
        let rec = &scenes[s.scene];
        let xyz = &seed_xyz[k * m..(k + 1) * m];
        if rec.labels.points.is_empty() {
            // A scene without one graspable label point: every seed is unlabelled.
            assigned.push(unlabelled(xyz, &picked, nv));
            continue;
        }
        let objects = ObjectLabels::all_from_scene(&rec.labels, &s.poses)
            .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        assigned.push(assign(xyz, &picked, &objects));
    }
    let assign_time = t_assign.elapsed();

    let rots: Vec<[f32; 9]> = assigned
        .iter()
        .flat_map(|a| a.view_rot.iter().copied())
        .collect();
    let (group_idx, local) = group(cfg, &seed_xyz, &rots, b, m);
    let feat = (seed_feat + res)?;
    let mut drop = stream(seed, step, 0, purpose::DROPOUT);
    let keep = |len: usize, drop: &mut econgrasp_runtime::rng::SplitMix64| -> Result<Tensor> {
        let scale = 1.0 / (1.0 - ATTN_DROPOUT);
        let v: Vec<f32> = (0..b * m * len * len)
            .map(|_| {
                if (drop.unit_f64() as f32) < ATTN_DROPOUT {
                    0.0
                } else {
                    scale
                }
            })
            .collect();
        Tensor::from_vec(v, (b * m, len, len), &dev)
    };
    let (d16, d4) = (keep(ns, &mut drop)?, keep(4, &mut drop)?);
    let xyz_t = Tensor::from_slice(seed_xyz.as_flattened(), (b * m, 3), &dev)?;
    let (angle, depth, width, score) = net.grasp_heads(
        &feat,
        &Tensor::from_vec(local, (b * m * ns, 3), &dev)?,
        &Tensor::from_vec(group_idx, b * m * ns, &dev)?,
        &xyz_t,
        true,
        Some(&d16),
        Some(&d4),
    )?;

    // Labels of the batch.
    let cat_u32 = |f: &dyn Fn(&Sample) -> &[u32]| -> Vec<u32> {
        samples.iter().flat_map(|s| f(s).iter().copied()).collect()
    };
    let obj_label = cat_u32(&|s| &s.objectness);
    let g_label: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.graspness.iter().copied())
        .collect();
    let p = obj_label.len();
    let s_all = b * m;
    let cat_a =
        |f: &dyn Fn(&Assignment) -> Vec<f32>| -> Vec<f32> { assigned.iter().flat_map(f).collect() };
    let view_label = cat_a(&|a| a.view_graspness.clone());
    let angle_label: Vec<u32> = assigned.iter().flat_map(|a| a.angle.clone()).collect();
    let depth_label: Vec<u32> = assigned.iter().flat_map(|a| a.depth.clone()).collect();
    let score_label = cat_a(&|a| a.score.clone());
    let width_label = cat_a(&|a| a.width.clone());
    let valid = cat_a(&|a| a.valid.iter().map(|&v| v as u8 as f32).collect());
    let seeds_valid = valid.iter().filter(|&&v| v > 0.0).count();

    let accuracy = head_accuracy(
        [&angle, &depth, &score],
        [&angle_label, &depth_label],
        &score_label,
        &valid,
    )?;
    let t = |v: Vec<f32>, len: usize| Tensor::from_vec(v, len, &dev);
    let tu = |v: Vec<u32>, len: usize| Tensor::from_vec(v, len, &dev);
    let objectness = logits.narrow(1, 0, 2)?;
    let graspness = logits.narrow(1, 2, 1)?.squeeze(1)?;
    let (obj_l, g_l) = (tu(obj_label, p)?, t(g_label, p)?);
    let view_l = Tensor::from_vec(view_label, (s_all, nv), &dev)?;
    let (a_l, d_l) = (tu(angle_label, s_all)?, tu(depth_label, s_all)?);
    let (sc_l, w_l, v_l) = (
        t(score_label, s_all)?,
        t(width_label, s_all)?,
        t(valid, s_all)?,
    );
    let terms = losses(&LossInputs {
        objectness: &objectness,
        objectness_label: &obj_l,
        graspness: &graspness,
        graspness_label: &g_l,
        view_score: &view_score,
        view_label: &view_l,
        angle: &angle,
        depth: &depth,
        score: &score,
        width: &width,
        angle_label: &a_l,
        depth_label: &d_l,
        score_label: &sc_l,
        width_label: &w_l,
        valid: &v_l,
    })?;
    Ok(Forward {
        terms,
        assign: assign_time,
        seeds_valid,
        seeds: s_all,
        accuracy,
    })
}

/// The assignment of seeds with no label point anywhere in the scene: view graspness 0, the
/// filler classes, not valid; grouped in the template frame of the picked view.
fn unlabelled(xyz: &[[f32; 3]], picked: &[usize], nv: usize) -> Assignment {
    use super::assign::{DEFAULT_ANGLE, DEFAULT_DEPTH, DEFAULT_WIDTH};
    let m = xyz.len();
    Assignment {
        grasp_point: xyz.to_vec(),
        view_rot: picked.iter().map(|&v| view_rotation(v, 0.0)).collect(),
        angle: vec![DEFAULT_ANGLE; m],
        depth: vec![DEFAULT_DEPTH; m],
        score: vec![0.0; m],
        width: vec![DEFAULT_WIDTH; m],
        view_graspness: vec![0.0; m * nv],
        valid: vec![false; m],
    }
}

/// Cylinder neighbours of every seed among its own scene's seeds (`b` scenes of `m` seeds), as
/// rows of the batch, and their local coordinates `[b·m·ns, 3]` flattened.
pub fn group(
    cfg: &econgrasp_runtime::model_format::ArchConfig,
    seed_xyz: &[[f32; 3]],
    rots: &[[f32; 9]],
    b: usize,
    m: usize,
) -> (Vec<u32>, Vec<f32>) {
    let cyl = Cylinder::from_arch(cfg);
    let ns = cfg.cylinder_samples;
    let mut idx = vec![0u32; b * m * ns];
    let mut local = vec![0f32; b * m * ns * 3];
    for k in 0..b {
        let xyz = &seed_xyz[k * m..(k + 1) * m];
        let r = &rots[k * m..(k + 1) * m];
        let ix = &mut idx[k * m * ns..(k + 1) * m * ns];
        cyl.query(xyz, xyz, r, ix);
        cyl.local_xyz(
            xyz,
            xyz,
            r,
            ix,
            &mut local[k * m * ns * 3..(k + 1) * m * ns * 3],
        );
        for v in ix.iter_mut() {
            *v += (k * m) as u32;
        }
    }
    (idx, local)
}

/// Eval-mode forward of one scene's seeds, as the runtime runs it: argmax view, template
/// rotation at angle 0, BN running statistics, no dropout. Returns the view scores and heads.
pub fn heads_eval(
    net: &Net,
    seed_feat: &Tensor,
    seed_xyz: &[[f32; 3]],
) -> Result<(Tensor, Vec<usize>, [Tensor; 4])> {
    let dev = Device::Cpu;
    let m = seed_xyz.len();
    let nv = net.cfg.num_views;
    let ns = net.cfg.cylinder_samples;
    let (view_score, res) = net.view_head(seed_feat)?;
    let vs = view_score.flatten_all()?.to_vec1::<f32>()?;
    let views: Vec<usize> = (0..m).map(|i| argmax(&vs[i * nv..(i + 1) * nv])).collect();
    let rots: Vec<[f32; 9]> = views.iter().map(|&v| view_rotation(v, 0.0)).collect();
    let (gi, local) = group(&net.cfg, seed_xyz, &rots, 1, m);
    let feat = (seed_feat + res)?;
    let xyz_t = Tensor::from_slice(seed_xyz.as_flattened(), (m, 3), &dev)?;
    let (a, d, w, s) = net.grasp_heads(
        &feat,
        &Tensor::from_vec(local, (m * ns, 3), &dev)?,
        &Tensor::from_vec(gi, m * ns, &dev)?,
        &xyz_t,
        false,
        None,
        None,
    )?;
    Ok((view_score, views, [a, d, w, s]))
}
