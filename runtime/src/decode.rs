//! One grasp per seed from the head outputs, as EconomicGrasp's `pred_decode`
//! (`models/economicgrasp.py`, spec/economicgrasp.md §2.8, §6) writes it.
//!
//! The composite score is `Σ_c [0, .2, .4, .6, .8, 1][c] · logit_c` over the **raw** score
//! logits: the reference code applies no softmax (the paper describes a probability-weighted
//! score). We copy the code, because the published AP ranking comes from it and a trained model's
//! grasps must rank the same way; the values are therefore not probabilities.

use crate::grasp::Grasp;
use crate::gripper::{
    angle_of_class, depth_of_class, GRASP_HEIGHT, MAX_WIDTH, WIDTH_DECODE_ENLARGE,
    WIDTH_TARGET_SCALE,
};
use crate::heads::{argmax, HeadsWorkspace};
use crate::views;

/// Weight of score class `c` in the composite score (class `c` stands for score 0.2 c).
pub fn score_class_weight(c: usize) -> f32 {
    // The reference builds the weights as float32 [0, 0.2, 0.4, 0.6, 0.8, 1].
    [0.0f32, 0.2, 0.4, 0.6, 0.8, 1.0][c.min(5)]
}

/// Writes one grasp per seed of the last head run into `out`; returns how many were written
/// (`min(seeds, out.len())`). `seed_xyz` are the same seeds the heads ran on.
pub fn decode(ws: &HeadsWorkspace, seed_xyz: &[[f32; 3]], out: &mut [Grasp]) -> usize {
    let n = ws.seeds().min(seed_xyz.len()).min(out.len());
    let na = ws.angle.len() / ws.width.len();
    let nd = ws.depth.len() / ws.width.len();
    let nsc = ws.score.len() / ws.width.len();
    for (i, g) in out[..n].iter_mut().enumerate() {
        let score = ws.score[i * nsc..(i + 1) * nsc]
            .iter()
            .enumerate()
            .map(|(c, &l)| score_class_weight(c) * l)
            .sum();
        let angle = angle_of_class(argmax(&ws.angle[i * na..(i + 1) * na]));
        let depth = depth_of_class(argmax(&ws.depth[i * nd..(i + 1) * nd]));
        let width = (WIDTH_DECODE_ENLARGE * ws.width[i] / WIDTH_TARGET_SCALE).clamp(0.0, MAX_WIDTH);
        *g = Grasp {
            score,
            width,
            height: GRASP_HEIGHT,
            depth,
            rotation: views::view_rotation(ws.view[i] as usize, angle),
            translation: seed_xyz[i],
            object_id: -1.0,
        };
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model_format::ArchConfig;

    #[test]
    fn decodes_the_reference_formulas() {
        let cfg = ArchConfig::edge();
        let mut ws = HeadsWorkspace::new(&cfg, 1);
        // Pretend a run of one seed: view 0, angle class 3, depth class 4 (filler), width 0.5.
        ws.angle[3] = 1.0;
        ws.depth[4] = 1.0;
        ws.width[0] = 0.5;
        ws.score[..6].copy_from_slice(&[1.0, 1.0, 1.0, 1.0, 1.0, -2.0]);
        ws.view[0] = 0;
        let xyz = [[0.1, 0.2, 0.3]];
        let mut out = [Grasp::default()];
        // `seeds()` is 0 until a run, so decode writes nothing yet.
        assert_eq!(decode(&ws, &xyz, &mut out), 0);
        ws.set_seeds_for_test(1);
        assert_eq!(decode(&ws, &xyz, &mut out), 1);
        let g = out[0];
        assert!((g.score - 0.0).abs() < 1e-6, "{}", g.score); // 0+.2+.4+.6+.8-2
        assert!((g.width - 0.06).abs() < 1e-7);
        assert_eq!(g.depth, depth_of_class(4));
        assert_eq!(
            g.rotation,
            views::view_rotation(0, 3.0 * std::f32::consts::PI / 12.0)
        );
        assert_eq!(g.translation, [0.1, 0.2, 0.3]);
        assert_eq!(g.height, GRASP_HEIGHT);
        assert_eq!(g.object_id, -1.0);
    }
}
