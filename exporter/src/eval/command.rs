//! `exporter eval`: predictions for every test frame (the runtime's engine on an exported model,
//! or a baseline), then the GraspNet protocol; a table per split (AP, AP_0.8, AP_0.4 ×100 and the
//! failure count), optionally per-frame JSON and a report with pictures.

use super::baseline::{AntipodalBaseline, AntipodalParams};
use super::report::{self, DepthView, Row};
use super::{EvalObject, Evaluator, FrameEval, FrameInput, RigidPose, TableRef, NUM_MU};
use crate::graspnet::Camera;
use crate::mesh::Mesh;
use anyhow::{bail, Context, Result};
use econgrasp_runtime::engine::{stage_clock, Capacities, DetectOptions, Engine};
use econgrasp_runtime::grasp::{Grasp, GRASP_LEN};
use econgrasp_runtime::model_format::Model;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    Seen,
    Similar,
    Novel,
    /// The training split (sanity checks; a custom `synth` run has only this one).
    Train,
    /// Every `test_*` split the data has (every split when it has none).
    All,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    /// Analytic antipodal candidates from the point cloud (no learning).
    Antipodal,
    /// The ground-truth label grasps (the reference from above), or a fixture's given grasps.
    Labels,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Exported model file (safetensors); inference runs through the runtime's engine.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Dataset folder (`exporter synth` output), or a fixture folder like graspnet_eval_mini.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value = "all")]
    pub split: Split,
    #[arg(long, value_enum, default_value = "kinect")]
    pub camera: Camera,
    /// Evaluate a baseline instead of a model.
    #[arg(long, value_enum)]
    pub baseline: Option<Baseline>,
    /// Turn the engine's model-free collision filter off.
    #[arg(long)]
    pub no_collision: bool,
    /// Print per-frame results and the summary as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Write a markdown table and PNG pictures of the top-10 grasps into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Evaluate at most this many frames per split (quick runs).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Evaluate only this many views of each scene, evenly spaced over its trajectory.
    #[arg(long)]
    pub views_per_scene: Option<usize>,
    /// Mesh folders (repeatable), as given to `exporter synth --objects`: where the dataset's
    /// objects are looked up when the paths recorded in dataset.json are not there.
    #[arg(long = "objects")]
    pub objects: Vec<PathBuf>,
    /// `--baseline labels`: label widths are multiplied by this (clamped to 0.1 m) like the
    /// model's width decode does (1.2); 1 gives the stored widths (the bare contact opening).
    #[arg(long, default_value_t = econgrasp_runtime::gripper::WIDTH_DECODE_ENLARGE)]
    pub label_width_scale: f32,
    /// `--baseline antipodal` tuning: `key=value,...` over the defaults (keys: samples,
    /// max_grasps, voxel, normal_radius, run_gap, clearance, margin, tilt, down, power, seed).
    #[arg(long)]
    pub antipodal_params: Option<String>,
}

/// A frame's inputs, whatever the source.
pub struct FrameData {
    pub name: String,
    pub split: String,
    pub poses: Vec<RigidPose>,
    /// Camera → table, or table points in the camera frame.
    pub table: OwnedTable,
    /// The sensor's cloud (camera frame), empty when the source has none.
    pub cloud: Vec<[f32; 3]>,
    pub depth: Option<OwnedDepth>,
    /// Grasps the source itself provides (labels, or a fixture's inputs).
    pub given: Option<Vec<Grasp>>,
}

pub enum OwnedTable {
    None,
    CameraToTable(RigidPose),
    CameraPoints(Vec<[f32; 3]>),
}

pub struct OwnedDepth {
    pub width: u32,
    pub height: u32,
    pub depth_mm: Vec<u16>,
    pub k: [f32; 4],
}

/// One scene: its objects and frames.
pub struct SceneData {
    pub name: String,
    pub objects: Vec<EvalObject>,
    pub frames: Vec<FrameData>,
}

/// Reads a graspnet_eval_mini-style folder: objects `<name>.obj`, `eval_golden.safetensors` with
/// poses, model points, table points and per-frame `grasps_in`.
pub fn load_fixture(dir: &Path) -> Result<SceneData> {
    let path = dir.join("eval_golden.safetensors");
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("parsing {}", path.display()))?;
    let f32s = |name: &str| -> Result<Vec<f32>> {
        let t = st
            .tensor(name)
            .with_context(|| format!("{}: no tensor {name}", path.display()))?;
        if t.dtype() != safetensors::Dtype::F32 {
            bail!("{name}: expected F32, found {:?}", t.dtype());
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    };
    let pts = |v: Vec<f32>| {
        v.chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>()
    };
    let mut names: Vec<String> = st
        .names()
        .iter()
        .filter_map(|n| n.strip_suffix(".model_points_8mm").map(str::to_string))
        .collect();
    names.sort();
    let mut objects = Vec::new();
    let mut poses = Vec::new();
    for n in &names {
        objects.push(EvalObject {
            name: n.clone(),
            mesh: Mesh::load_obj(&dir.join(format!("{n}.obj")))?,
            model_points: pts(f32s(&format!("{n}.model_points_8mm"))?),
        });
        poses.push(RigidPose::from_row_major(&f32s(&format!("{n}.pose"))?)?);
    }
    let table = fixture_table(f32s("table_points")?);
    let cloud = view_cloud(&objects, &poses, &table)?;
    let depth = splat_depth(&cloud, 640, 360, [460.0, 460.0, 320.0, 180.0]);
    let mut frames = Vec::new();
    for f in 0.. {
        let key = format!("frame{f}.grasps_in");
        if st.tensor(&key).is_err() {
            break;
        }
        let g = f32s(&key)?;
        frames.push(FrameData {
            name: format!("frame{f}"),
            split: "fixture".into(),
            poses: poses.clone(),
            table: OwnedTable::CameraPoints(table.clone()),
            cloud: cloud.clone(),
            depth: Some(OwnedDepth {
                width: depth.width,
                height: depth.height,
                depth_mm: depth.depth_mm.clone(),
                k: depth.k,
            }),
            given: Some(
                g.chunks_exact(GRASP_LEN)
                    .map(|c| Grasp::from_array(c.try_into().expect("17 floats")))
                    .collect(),
            ),
        });
    }
    Ok(SceneData {
        name: dir
            .file_name()
            .map_or("fixture".into(), |s| s.to_string_lossy().into()),
        objects,
        frames,
    })
}

/// A single-view cloud for scenes given only as meshes and poses (the fixture): mesh surface
/// samples (about one per 4 mm²) and table-top points (the grid's top layer, densified 4× per
/// axis, within 25 cm of the optical axis) that a camera at the origin sees, by ray casts against
/// every mesh. No sensor noise; it lets the cloud-based baselines run on such scenes.
pub fn view_cloud(
    objects: &[EvalObject],
    poses: &[RigidPose],
    table_cam: &[[f32; 3]],
) -> Result<Vec<[f32; 3]>> {
    use super::{force_closure::first_crossing, protocol, Vec3};
    let shapes = objects
        .iter()
        .map(|o| o.mesh.to_trimesh())
        .collect::<Result<Vec<_>>>()?;
    let visible = |p: Vec3| {
        let dist = p.norm();
        let dir = p / dist;
        shapes.iter().zip(poses).all(|(sh, pose)| {
            let inv = pose.inverse();
            let o = inv.apply(&Vec3::zeros());
            first_crossing(sh, &o, &(inv.rotation * dir), dist - 1e-3).is_none()
        })
    };
    let mut cloud = Vec::new();
    for (o, pose) in objects.iter().zip(poses) {
        for q in protocol::sample_surface(&o.mesh, 2.5e5, 3) {
            let p = pose.apply(&Vec3::new(q[0] as f64, q[1] as f64, q[2] as f64));
            if visible(p) {
                cloud.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
    }
    // create_table_points order: z fastest (6 layers, the last is the top face), then x, then y.
    let top: Vec<Vec3> = table_cam
        .iter()
        .skip(5)
        .step_by(6)
        .map(|p| Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    if top.len() > 125 {
        let (ex, ey) = (top[1] - top[0], top[125] - top[0]);
        for base in &top {
            for i in 0..4 {
                for j in 0..4 {
                    let p = base + ex * (i as f64 / 4.0) + ey * (j as f64 / 4.0);
                    if p.x.abs() < 0.25 && p.y.abs() < 0.25 && p.z > 0.0 && visible(p) {
                        cloud.push([p.x as f32, p.y as f32, p.z as f32]);
                    }
                }
            }
        }
    }
    Ok(cloud)
}

/// A depth image of a cloud (nearest point per pixel, 2×2 splats) for pictures of scenes that
/// have no sensor image.
pub fn splat_depth(cloud: &[[f32; 3]], width: u32, height: u32, k: [f32; 4]) -> OwnedDepth {
    let mut d = vec![0u16; (width * height) as usize];
    for p in cloud {
        if p[2] <= 0.0 {
            continue;
        }
        let (u, v) = (k[0] * p[0] / p[2] + k[2], k[1] * p[1] / p[2] + k[3]);
        let mm = (p[2] * 1000.0).round().clamp(1.0, 65535.0) as u16;
        for (du, dv) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
            let (x, y) = ((u + du).floor(), (v + dv).floor());
            if x >= 0.0 && y >= 0.0 && x < width as f32 && y < height as f32 {
                let i = y as usize * width as usize + x as usize;
                if d[i] == 0 || mm < d[i] {
                    d[i] = mm;
                }
            }
        }
    }
    OwnedDepth {
        width,
        height,
        depth_mm: d,
        k,
    }
}

/// The fixture's `table_points` buffer holds a transposed view's memory: labelled [N, 3] but laid
/// out as [3, N] (all x, then all y, then all z). A table from `create_table_points` has its first
/// two points one z-layer (0.01 m) apart, so the layout whose rows do that is the right one.
fn fixture_table(v: Vec<f32>) -> Vec<[f32; 3]> {
    let n = v.len() / 3;
    let rows: Vec<[f32; 3]> = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let cols: Vec<[f32; 3]> = (0..n).map(|i| [v[i], v[n + i], v[2 * n + i]]).collect();
    let step = |p: &[[f32; 3]]| {
        if p.len() < 2 {
            return 0.0;
        }
        let d: f32 = (0..3).map(|c| (p[1][c] - p[0][c]).powi(2)).sum();
        (d.sqrt() - 0.01).abs()
    };
    if step(&cols) < step(&rows) {
        cols
    } else {
        rows
    }
}

fn load_scenes(a: &Args) -> Result<Vec<SceneData>> {
    if a.data.join("eval_golden.safetensors").exists() {
        return Ok(vec![load_fixture(&a.data)?]);
    }
    let opt = super::dataset_source::LoadOptions {
        objects: a.objects.clone(),
        max_frames: a.max_frames,
        views_per_scene: a.views_per_scene,
        labels: a.baseline == Some(Baseline::Labels),
        label_width_scale: a.label_width_scale,
    };
    super::dataset_source::load(&a.data, a.split, a.camera, &opt)
}

enum Method {
    Model(Box<Engine>),
    Antipodal(AntipodalBaseline),
    Given,
}

#[derive(serde::Serialize)]
struct FrameJson<'a> {
    scene: &'a str,
    frame: &'a str,
    split: &'a str,
    ap: f32,
    ap_mu: [f32; NUM_MU],
    failure: bool,
    predicted: usize,
    after_nms: usize,
    evaluated: usize,
    force_closure: usize,
    collided: usize,
    empty: usize,
    eval_ms: f64,
    detect_ms: f64,
}

pub fn run(a: Args) -> Result<()> {
    let (mut method, label) = match (&a.model, a.baseline) {
        (Some(_), Some(_)) => bail!("give either --model or --baseline, not both"),
        (Some(path), None) => {
            let model = Model::load(path).with_context(|| format!("loading {}", path.display()))?;
            let opts = DetectOptions {
                collision: !a.no_collision,
                ..DetectOptions::default()
            };
            let engine = Engine::new(&model, Capacities::for_model(&model), opts)?;
            let name = path
                .file_name()
                .map_or("model".into(), |s| s.to_string_lossy().to_string());
            let suffix = if a.no_collision {
                " (no collision filter)"
            } else {
                ""
            };
            (Method::Model(Box::new(engine)), format!("{name}{suffix}"))
        }
        (None, Some(Baseline::Antipodal)) => {
            let mut p = AntipodalParams::default();
            let mut label = "antipodal baseline".to_string();
            if let Some(kv) = &a.antipodal_params {
                for item in kv.split(',').map(str::trim).filter(|s| !s.is_empty()) {
                    let (k, v) = item.split_once('=').with_context(|| {
                        format!("--antipodal-params: `{item}` is not key=value")
                    })?;
                    p.set(k.trim(), v.trim())?;
                }
                label = format!("antipodal baseline ({kv})");
            }
            (Method::Antipodal(AntipodalBaseline::new(p)), label)
        }
        (None, Some(Baseline::Labels)) => {
            let is_fixture = a.data.join("eval_golden.safetensors").exists();
            let label = if is_fixture || a.label_width_scale == 1.0 {
                "label grasps".to_string()
            } else {
                format!("label grasps (width ×{})", a.label_width_scale)
            };
            (Method::Given, label)
        }
        (None, None) => bail!("give --model FILE or --baseline antipodal|labels"),
    };
    let scenes = load_scenes(&a)?;
    if let Some(dir) = &a.report {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut acc: Vec<SplitAcc> = Vec::new();
    let mut per_frame = Vec::new();
    let mut pictures = Vec::new();
    for scene in &scenes {
        let ev = Evaluator::new(&scene.objects).with_context(|| format!("scene {}", scene.name))?;
        for fr in &scene.frames {
            let t0 = Instant::now();
            let grasps: Vec<Grasp> = match &mut method {
                Method::Model(engine) => engine
                    .detect(&fr.cloud)
                    .map_err(|e| anyhow::anyhow!("{}/{}: {e}", scene.name, fr.name))?
                    .to_vec(),
                Method::Antipodal(b) => b.detect(&fr.cloud),
                Method::Given => fr.given.clone().with_context(|| {
                    format!("{}/{}: the data has no label grasps", scene.name, fr.name)
                })?,
            };
            let detect_s = t0.elapsed().as_secs_f64();
            // The evaluator is single-threaded: with ECONGRASP_BENCH_CLOCK=cpu this is the
            // thread's CPU time, which other processes on a shared machine do not inflate.
            let t1 = stage_clock();
            let table = match &fr.table {
                OwnedTable::None => TableRef::None,
                OwnedTable::CameraToTable(p) => TableRef::CameraToTable(*p),
                OwnedTable::CameraPoints(p) => TableRef::CameraPoints(p),
            };
            let out = ev.evaluate(&FrameInput {
                poses: &fr.poses,
                table,
                grasps: &grasps,
            })?;
            let eval_s = (stage_clock() - t1).as_secs_f64();
            let idx = match acc.iter().position(|e| e.split == fr.split) {
                Some(i) => i,
                None => {
                    acc.push(SplitAcc::new(&fr.split));
                    acc.len() - 1
                }
            };
            acc[idx].add(&out, eval_s, detect_s);
            if a.json {
                per_frame.push(frame_json(scene, fr, &out, grasps.len(), eval_s, detect_s));
            }
            if let (Some(dir), Some(d)) = (&a.report, &fr.depth) {
                if pictures.len() < 6 {
                    let file = format!("{}_{}.png", scene.name, fr.name);
                    let view = DepthView {
                        width: d.width,
                        height: d.height,
                        depth_mm: &d.depth_mm,
                        fx: d.k[0],
                        fy: d.k[1],
                        cx: d.k[2],
                        cy: d.k[3],
                    };
                    report::draw_grasps(&view, &out.ranked, &dir.join(&file))?;
                    pictures.push((file, out.ap));
                }
            }
        }
    }
    let mut rows: Vec<Row> = acc.iter().map(|e| e.row(&label)).collect();
    if acc.len() > 1 {
        let mut all = SplitAcc::new("all");
        for e in &acc {
            all.merge(e);
        }
        rows.push(all.row(&label));
    }
    let table = report::markdown_table(&rows);
    if a.json {
        let doc = serde_json::json!({ "method": label, "rows": rows, "frames": per_frame });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{table}");
    }
    if let Some(dir) = &a.report {
        let mut md = format!(
            "# GraspNet AP evaluation: {label}\n\nData: `{}`, camera {:?}, split {:?}.\n\n{table}\n\
             AP columns are ×100 (mean over frames of precision@k, k = 1..50, then over μ = \
             0.2..1.2); failures = frames without a successful grasp at μ = 0.2 in the top 50.\n\n",
            a.data.display(),
            a.camera,
            a.split
        );
        if !pictures.is_empty() {
            md += "## Top-10 grasps\n\nGreen: force closure at μ ≤ 0.4; yellow: at larger μ; \
                   blue: no force closure; red: collision; magenta: empty.\n\n";
            for (file, ap) in &pictures {
                md += &format!("![{file}]({file}) frame AP {:.1}\n\n", ap * 100.0);
            }
        }
        std::fs::write(dir.join("README.md"), md)?;
    }
    Ok(())
}

/// Per-split sums of the frames evaluated so far.
struct SplitAcc {
    split: String,
    frames: usize,
    sum_ap_mu: [f64; NUM_MU],
    failures: usize,
    eval_s: Vec<f64>,
    detect_s: f64,
}

impl SplitAcc {
    fn new(split: &str) -> Self {
        SplitAcc {
            split: split.to_string(),
            frames: 0,
            sum_ap_mu: [0.0; NUM_MU],
            failures: 0,
            eval_s: Vec::new(),
            detect_s: 0.0,
        }
    }

    fn add(&mut self, out: &FrameEval, eval_s: f64, detect_s: f64) {
        self.frames += 1;
        for (s, v) in self.sum_ap_mu.iter_mut().zip(&out.ap_mu) {
            *s += *v as f64;
        }
        self.failures += out.failure as usize;
        self.eval_s.push(eval_s);
        self.detect_s += detect_s;
    }

    fn merge(&mut self, o: &SplitAcc) {
        self.frames += o.frames;
        for (s, v) in self.sum_ap_mu.iter_mut().zip(&o.sum_ap_mu) {
            *s += v;
        }
        self.failures += o.failures;
        self.eval_s.extend(&o.eval_s);
        self.detect_s += o.detect_s;
    }

    fn row(&self, label: &str) -> Row {
        let nf = self.frames.max(1) as f64;
        let ap_mu: [f32; NUM_MU] = std::array::from_fn(|m| (100.0 * self.sum_ap_mu[m] / nf) as f32);
        let mut t = self.eval_s.clone();
        t.sort_by(f64::total_cmp);
        let median = match t.len() {
            0 => 0.0,
            n if n % 2 == 1 => t[n / 2],
            n => 0.5 * (t[n / 2 - 1] + t[n / 2]),
        };
        Row {
            method: label.to_string(),
            split: self.split.clone(),
            frames: self.frames,
            ap: ap_mu.iter().sum::<f32>() / NUM_MU as f32,
            ap08: ap_mu[3],
            ap04: ap_mu[1],
            ap_mu,
            failures: self.failures,
            eval_ms: 1e3 * t.iter().sum::<f64>() / nf,
            eval_ms_median: 1e3 * median,
            detect_ms: 1e3 * self.detect_s / nf,
        }
    }
}

fn frame_json(
    scene: &SceneData,
    fr: &FrameData,
    out: &FrameEval,
    predicted: usize,
    eval_s: f64,
    detect_s: f64,
) -> serde_json::Value {
    let j = FrameJson {
        scene: &scene.name,
        frame: &fr.name,
        split: &fr.split,
        ap: out.ap * 100.0,
        ap_mu: out.ap_mu.map(|v| v * 100.0),
        failure: out.failure,
        predicted,
        after_nms: out.num_after_nms,
        evaluated: out.ranked.len(),
        force_closure: out.ranked.iter().filter(|v| v.fc_score > 0.0).count(),
        collided: out.ranked.iter().filter(|v| v.collision).count(),
        empty: out.ranked.iter().filter(|v| v.empty).count(),
        eval_ms: eval_s * 1e3,
        detect_ms: detect_s * 1e3,
    };
    serde_json::to_value(j).expect("plain struct")
}
