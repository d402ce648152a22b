//! The bookkeeping of graspnetAPI's `eval_grasp` / `eval_scene` (spec/graspnet.md §2): width clip,
//! object assignment, the per-object and global caps, precision@k and AP; and the point sets the
//! evaluator works on (Open3D voxel down-sampling, `create_table_points`, mesh surface samples).

use super::{Vec3, NUM_MU, PER_OBJECT, TOP_K};
use crate::mesh::Mesh;
use econgrasp_runtime::grasp::Grasp;
use econgrasp_runtime::gripper::{self, eval::FRICTION_COEFS};
use econgrasp_runtime::nms;
use econgrasp_runtime::rng::SplitMix64;
use std::collections::HashMap;

/// Width clip to [0, 0.1] (`eval_scene`, in place).
pub fn clip_widths(grasps: &mut [Grasp]) {
    for g in grasps {
        g.width = g.width.clamp(0.0, gripper::MAX_WIDTH);
    }
}

/// GraspNet NMS (0.03 m, 30°), best first (the runtime's `graspnms.cpp` port).
pub fn nms(grasps: &[Grasp]) -> Vec<Grasp> {
    let mut v = grasps.to_vec();
    let n = nms::nms_in_place(&mut v, nms::NmsParams::default(), usize::MAX);
    v.truncate(n);
    v
}

/// Each grasp goes to the object owning the model point nearest to its translation (camera frame;
/// no distance threshold). Exact argmin like numpy's (the first of equal minima in concatenated
/// model order wins), with objects visited nearest-box-first and skipped when their bounding box is
/// farther than the best point found.
pub fn assign(grasps: &[Grasp], models_cam: &[Vec<Vec3>]) -> Vec<usize> {
    let boxes: Vec<(Vec3, Vec3, usize)> = {
        let mut start = 0;
        models_cam
            .iter()
            .map(|m| {
                let mut lo = Vec3::repeat(f64::INFINITY);
                let mut hi = Vec3::repeat(f64::NEG_INFINITY);
                for p in m {
                    lo = lo.inf(p);
                    hi = hi.sup(p);
                }
                let b = (lo, hi, start);
                start += m.len();
                b
            })
            .collect()
    };
    let mut order: Vec<(f64, usize)> = Vec::with_capacity(models_cam.len());
    grasps
        .iter()
        .map(|g| {
            let t = Vec3::from(g.translation.map(|v| v as f64));
            order.clear();
            for (i, (lo, hi, _)) in boxes.iter().enumerate() {
                let d = (lo - t).sup(&(t - hi)).sup(&Vec3::zeros());
                order.push((d.norm_squared(), i));
            }
            order.sort_by(|a, b| a.0.total_cmp(&b.0));
            // (squared distance, global point index, object)
            let mut best = (f64::INFINITY, usize::MAX, 0usize);
            for &(bound, i) in &order {
                if bound > best.0 {
                    break;
                }
                for (j, p) in models_cam[i].iter().enumerate() {
                    let d = (p - t).norm_squared();
                    let k = boxes[i].2 + j;
                    if d < best.0 || (d == best.0 && k < best.1) {
                        best = (d, k, i);
                    }
                }
            }
            best.2
        })
        .collect()
}

/// Top 10 per object by score, then per object only those scoring at least the 50th best overall
/// (ties at the cut are all kept). Each object's list stays score-descending.
pub fn select(grasps: &[Grasp], owner: &[usize], num_objects: usize) -> Vec<Vec<Grasp>> {
    let mut per: Vec<Vec<Grasp>> = vec![Vec::new(); num_objects];
    for (g, &o) in grasps.iter().zip(owner) {
        per[o].push(*g);
    }
    for list in &mut per {
        list.sort_by(|a, b| b.score.total_cmp(&a.score));
        list.truncate(PER_OBJECT);
    }
    let mut all: Vec<f32> = per.iter().flatten().map(|g| g.score).collect();
    if all.is_empty() {
        return per;
    }
    all.sort_by(|a, b| b.total_cmp(a));
    let min_score = all[(TOP_K - 1).min(all.len() - 1)];
    for list in &mut per {
        list.retain(|g| g.score >= min_score);
    }
    per
}

/// precision@k for k = 1..50 and each μ, from the force-closure scores in ranked order; the
/// denominator is always k.
pub fn precision_table(ranked_fc: &[f32]) -> [[f32; NUM_MU]; TOP_K] {
    let mut table = [[0f32; NUM_MU]; TOP_K];
    for (m, &mu) in FRICTION_COEFS.iter().enumerate() {
        let mut hits = 0usize;
        for (k, row) in table.iter_mut().enumerate() {
            if let Some(&s) = ranked_fc.get(k) {
                if s > 0.0 && s <= mu {
                    hits += 1;
                }
            }
            row[m] = hits as f32 / (k + 1) as f32;
        }
    }
    table
}

/// AP_μ = mean over k of precision@k; AP = mean over μ.
pub fn average_precision(table: &[[f32; NUM_MU]; TOP_K]) -> ([f32; NUM_MU], f32) {
    let mut ap_mu = [0f32; NUM_MU];
    for (m, a) in ap_mu.iter_mut().enumerate() {
        *a = (table.iter().map(|r| r[m] as f64).sum::<f64>() / TOP_K as f64) as f32;
    }
    let ap = (ap_mu.iter().map(|&a| a as f64).sum::<f64>() / NUM_MU as f64) as f32;
    (ap_mu, ap)
}

/// Open3D `voxel_down_sample`: voxel index = floor((p − (min − v/2)) / v), one centroid per occupied
/// voxel (f64 sums). Output sorted by voxel index (Open3D's own order is a hash map's).
pub fn voxel_down_sample(points: &[[f32; 3]], voxel: f64) -> Vec<Vec3> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut min = [f64::INFINITY; 3];
    for p in points {
        for c in 0..3 {
            min[c] = min[c].min(p[c] as f64);
        }
    }
    let origin = min.map(|m| m - voxel * 0.5);
    let mut cells: HashMap<[i64; 3], (Vec3, u32)> = HashMap::new();
    for p in points {
        let q = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let key = [0, 1, 2].map(|c| ((q[c] - origin[c]) / voxel).floor() as i64);
        let e = cells.entry(key).or_insert((Vec3::zeros(), 0));
        e.0 += q;
        e.1 += 1;
    }
    let mut out: Vec<([i64; 3], Vec3)> = cells
        .into_iter()
        .map(|(k, (s, n))| (k, s / n as f64))
        .collect();
    out.sort_by_key(|e| e.0);
    out.into_iter().map(|e| e.1).collect()
}

/// numpy `linspace(0, l, n)`.
fn linspace(l: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => {
            let step = l / (n - 1) as f64;
            let mut v: Vec<f64> = (0..n).map(|i| i as f64 * step).collect();
            v[n - 1] = l;
            v
        }
    }
}

/// graspnetAPI `create_table_points(lx, ly, lz, dx, dy, dz, grid_size)`: a box of grid points in the
/// table frame (`int(l / grid)` samples per axis, `linspace` spacing); with (1, 1, 0.05, −0.5, −0.5,
/// −0.05, 0.008) that is 125 × 125 × 6 = 93,750 points, top face z = 0.
pub fn create_table_points(
    lx: f64,
    ly: f64,
    lz: f64,
    dx: f64,
    dy: f64,
    dz: f64,
    grid: f64,
) -> Vec<Vec3> {
    let (xs, ys, zs) = (
        linspace(lx, (lx / grid) as usize),
        linspace(ly, (ly / grid) as usize),
        linspace(lz, (lz / grid) as usize),
    );
    let mut out = Vec::with_capacity(xs.len() * ys.len() * zs.len());
    for &y in &ys {
        for &x in &xs {
            for &z in &zs {
                out.push(Vec3::new(x + dx, y + dy, z + dz));
            }
        }
    }
    out
}

/// Area-uniform surface samples, about `per_m2` per square metre (at least 2,000, at most
/// 200,000), deterministic in `seed`: the dense point set our meshes stand in for GraspNet's
/// `nontextured.ply` with.
pub fn sample_surface(mesh: &Mesh, per_m2: f64, seed: u64) -> Vec<[f32; 3]> {
    let v = |i: u32| Vec3::from(mesh.vertices[i as usize].map(|c| c as f64));
    let mut cum = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in &mesh.triangles {
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        total += 0.5 * (b - a).cross(&(c - a)).norm();
        cum.push(total);
    }
    if total <= 0.0 {
        return mesh.vertices.clone();
    }
    let n = ((total * per_m2) as usize).clamp(2_000, 200_000);
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let r = rng.unit_f64() * total;
        let ti = cum.partition_point(|&c| c < r).min(cum.len() - 1);
        let t = mesh.triangles[ti];
        let (mut u, mut w) = (rng.unit_f64(), rng.unit_f64());
        if u + w > 1.0 {
            u = 1.0 - u;
            w = 1.0 - w;
        }
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        let p = a + (b - a) * u + (c - a) * w;
        out.push([p.x as f32, p.y as f32, p.z as f32]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_points_match_graspnet_api() {
        let t = create_table_points(1.0, 1.0, 0.05, -0.5, -0.5, -0.05, 0.008);
        assert_eq!(t.len(), 93_750);
        let zmax = t.iter().map(|p| p.z).fold(f64::MIN, f64::max);
        let xmin = t.iter().map(|p| p.x).fold(f64::MAX, f64::min);
        assert!(zmax.abs() < 1e-12 && (xmin + 0.5).abs() < 1e-12);
    }

    #[test]
    fn voxel_centroids() {
        // min = 0 → origin −0.004: points 0.0 and 0.003 share voxel 0, 0.005 is voxel 1.
        let pts = [[0.0, 0.0, 0.0], [0.003, 0.0, 0.0], [0.005, 0.0, 0.0]];
        let v = voxel_down_sample(&pts, 0.008);
        assert_eq!(v.len(), 2);
        assert!((v[0].x - 0.0015).abs() < 1e-9 && (v[1].x - 0.005).abs() < 1e-9);
    }

    #[test]
    fn precision_denominator_is_k() {
        let t = precision_table(&[0.2, -1.0, 0.8]);
        assert_eq!(t[0][0], 1.0);
        assert_eq!(t[1][0], 0.5);
        assert!((t[2][3] - 2.0 / 3.0).abs() < 1e-6);
        assert!((t[49][5] - 2.0 / 50.0).abs() < 1e-6);
    }

    #[test]
    fn global_cut_keeps_ties() {
        let g = |s: f32| Grasp {
            score: s,
            ..Default::default()
        };
        let grasps: Vec<Grasp> = (0..12).map(|i| g(i as f32)).collect();
        let owner: Vec<usize> = (0..12).map(|i| i % 2).collect();
        let sel = select(&grasps, &owner, 2);
        assert_eq!(sel[0].len(), 6);
        assert_eq!(sel[0][0].score, 10.0);
    }
}
