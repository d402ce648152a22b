//! `exporter tabletop`: the best grasps of a model on one tabletop depth frame, and which of them
//! lie on objects. A frame without object models (such as the real GraspNet Kinect frame in
//! `../shared/data/graspnet_example`) has no AP; what can be checked is whether the grasps sit on
//! the objects or on the table. The table plane is fitted to the workspace cloud (RANSAC, 5 mm
//! inliers); a grasp counts as on an object when its centre is at least 1 cm above the plane and
//! within 1 cm of a cloud point that is itself at least 1 cm above it. The PNG draws the grasps
//! over the depth image: green on an object, red off.

use crate::eval::report::{draw_coloured_grasps, DepthView};
use anyhow::{Context, Result};
use econgrasp_runtime::engine::{Capacities, DetectOptions, Engine};
use econgrasp_runtime::input::{read_depth_png, read_depth_points, DepthParams, Intrinsics};
use econgrasp_runtime::model_format::Model;
use econgrasp_runtime::rng::SplitMix64;
use std::path::PathBuf;

/// Height above the table plane from which a point belongs to an object.
pub const ABOVE_TABLE: f32 = 0.01;
/// RANSAC inlier distance of the table plane.
const PLANE_TOL: f32 = 0.005;

#[derive(clap::Args)]
pub struct Args {
    /// Model file.
    #[arg(long)]
    pub model: PathBuf,
    /// Depth PNG (uint16).
    #[arg(long)]
    pub depth: PathBuf,
    /// fx,fy,cx,cy in pixels.
    #[arg(long)]
    pub intrinsics: Intrinsics,
    /// Workspace mask PNG (nonzero = keep).
    #[arg(long)]
    pub workspace_mask: Option<PathBuf>,
    /// Depth units per metre.
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f32,
    /// Grasps kept after NMS.
    #[arg(long, default_value_t = 10)]
    pub top: usize,
    /// Also run the model-free collision filter.
    #[arg(long)]
    pub collision: bool,
    /// Picture of the grasps over the depth image.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// A plane `n·p + d = 0` with `|n| = 1`, oriented so that the camera (the origin) is above it.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Plane {
    pub normal: [f32; 3],
    pub d: f32,
    pub inliers: usize,
}

impl Plane {
    pub fn height(&self, p: [f32; 3]) -> f32 {
        self.normal[0] * p[0] + self.normal[1] * p[1] + self.normal[2] * p[2] + self.d
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The plane with the most points within 5 mm (deterministic RANSAC, 400 tries).
pub fn fit_table(cloud: &[[f32; 3]]) -> Option<Plane> {
    if cloud.len() < 3 {
        return None;
    }
    let mut rng = SplitMix64::new(7);
    // Count inliers on a subsample; the best plane is counted on every point.
    let step = (cloud.len() / 20_000).max(1);
    let mut best: Option<Plane> = None;
    for _ in 0..400 {
        let [a, b, c] = [0; 3].map(|_| cloud[rng.below(cloud.len())]);
        let (u, v) = (sub(b, a), sub(c, a));
        let n = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if len.is_nan() || len <= 1e-9 {
            continue;
        }
        let mut n = n.map(|x| x / len);
        let mut d = -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2]);
        if d < 0.0 {
            n = n.map(|x| -x);
            d = -d;
        }
        let p = Plane {
            normal: n,
            d,
            inliers: 0,
        };
        let count = cloud
            .iter()
            .step_by(step)
            .filter(|&&q| p.height(q).abs() < PLANE_TOL)
            .count();
        if best.is_none_or(|b| count > b.inliers) {
            best = Some(Plane {
                inliers: count,
                ..p
            });
        }
    }
    best.map(|p| Plane {
        inliers: cloud
            .iter()
            .filter(|&&q| p.height(q).abs() < PLANE_TOL)
            .count(),
        ..p
    })
}

/// One grasp's place relative to the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Placed {
    pub score: f32,
    pub translation: [f32; 3],
    /// Height of the grasp centre above the table plane (m).
    pub height: f32,
    pub on_object: bool,
}

/// Where each grasp lies relative to the table plane of `cloud`.
pub fn place(
    cloud: &[[f32; 3]],
    plane: &Plane,
    grasps: &[econgrasp_runtime::grasp::Grasp],
) -> Vec<Placed> {
    grasps
        .iter()
        .map(|g| {
            let t = g.translation;
            let height = plane.height(t);
            let near_object = cloud.iter().any(|&q| {
                let e = sub(q, t);
                e[0] * e[0] + e[1] * e[1] + e[2] * e[2] < 1e-4 && plane.height(q) >= ABOVE_TABLE
            });
            Placed {
                score: g.score,
                translation: t,
                height,
                on_object: height >= ABOVE_TABLE && near_object,
            }
        })
        .collect()
}

pub fn run(a: Args) -> Result<()> {
    let model = Model::load(&a.model).with_context(|| format!("loading {}", a.model.display()))?;
    let params = DepthParams {
        intrinsics: a.intrinsics,
        depth_scale: a.depth_scale,
        mask: a.workspace_mask.clone(),
    };
    let cloud = read_depth_points(&a.depth, &params)
        .with_context(|| format!("reading {}", a.depth.display()))?;
    let opts = DetectOptions {
        top_k: a.top,
        nms: true,
        collision: a.collision,
        ..DetectOptions::default()
    };
    let mut engine = Engine::new(&model, Capacities::for_model(&model), opts)?;
    let grasps = engine.detect(&cloud)?.to_vec();
    let plane = fit_table(&cloud).context("too few points to fit the table plane")?;
    let placed = place(&cloud, &plane, &grasps);
    let on = placed.iter().filter(|p| p.on_object).count();
    if let Some(png) = &a.png {
        let img = read_depth_png(&a.depth)?;
        let view = DepthView {
            width: img.width as u32,
            height: img.height as u32,
            depth_mm: &img.data,
            fx: a.intrinsics.fx,
            fy: a.intrinsics.fy,
            cx: a.intrinsics.cx,
            cy: a.intrinsics.cy,
        };
        let coloured: Vec<_> = grasps
            .iter()
            .zip(&placed)
            .map(|(g, p)| {
                (
                    *g,
                    if p.on_object {
                        [40, 220, 60]
                    } else {
                        [230, 40, 40]
                    },
                )
            })
            .collect();
        draw_coloured_grasps(&view, &coloured, png)?;
    }
    if a.json {
        let j = serde_json::json!({
            "model": a.model.display().to_string(),
            "grasps": grasps.len(),
            "on_objects": on,
            "table_plane": plane,
            "cloud_points": cloud.len(),
            "placed": placed,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "{on} of {} grasps on objects (centre >= {ABOVE_TABLE} m above the table plane, {} \
             of {} points within {PLANE_TOL} m of it)",
            grasps.len(),
            plane.inliers,
            cloud.len()
        );
        for (i, p) in placed.iter().enumerate() {
            println!(
                "{i:3}: score {:7.3} height {:6.3} m {}",
                p.score,
                p.height,
                if p.on_object { "object" } else { "off" }
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use econgrasp_runtime::grasp::Grasp;

    /// A tilted table seen from 0.6 m with a 4 cm box on it: the plane is found, a grasp on the
    /// box's top is on an object, one on the table and one in the air above it are not.
    #[test]
    fn table_plane_and_grasps_on_objects() {
        let mut rng = SplitMix64::new(1);
        let tilt = 0.3f32;
        let table = |x: f32, y: f32| [x, y, 0.6 + tilt * y];
        let mut cloud: Vec<[f32; 3]> = (0..20_000)
            .map(|_| table(rng.unit_f64() as f32 - 0.5, rng.unit_f64() as f32 - 0.5))
            .collect();
        // The box's top face, 4 cm towards the camera along the table normal.
        let n = [0.0, -tilt, 1.0].map(|v: f32| v / (1.0 + tilt * tilt).sqrt());
        let lift = |p: [f32; 3], h: f32| [p[0] - n[0] * h, p[1] - n[1] * h, p[2] - n[2] * h];
        cloud.extend((0..2000).map(|_| {
            let p = table(rng.unit_f64() as f32 * 0.05, rng.unit_f64() as f32 * 0.05);
            lift(p, 0.04)
        }));
        let plane = fit_table(&cloud).unwrap();
        assert!(plane.inliers >= 19_000, "{plane:?}");
        let at = |t: [f32; 3]| Grasp {
            translation: t,
            ..Grasp::default()
        };
        let on_box = lift(table(0.02, 0.02), 0.04);
        let on_table = table(-0.2, 0.1);
        let in_air = lift(table(-0.2, 0.1), 0.05);
        let p = place(&cloud, &plane, &[at(on_box), at(on_table), at(in_air)]);
        assert!((p[0].height - 0.04).abs() < 0.003, "{:?}", p[0]);
        assert_eq!(
            p.iter().map(|p| p.on_object).collect::<Vec<_>>(),
            [true, false, false]
        );
        assert!(fit_table(&cloud[..2]).is_none());
    }
}
