//! `exporter synth`: GraspNet-style synthetic datasets with dense and economic labels, and the
//! `synth-v1` benchmark preset (documented in exporter/README.md).
//!
//! Pipeline per split: choose each scene's objects and poses (scene module), label every object
//! that appears (dense labels, cached per object: `dense` module), then per scene the lazy
//! collision pass gives the economic labels and the label points' graspness, and per view the
//! rendered frame with its point graspness (E1's `economic` functions). Output: our own format
//! (`dataset` module), and with `--graspnet` also the GraspNet-1Billion layout (E1's writer).

use crate::dataset::{self, OwnedTensor};
use crate::dense::{self, DenseParams, LabelObject, Placed, SceneCollider};
use crate::economic;
use crate::labels::{DenseLabels, EconomicLabels};
use crate::mesh::{Family, Object, ObjectSet};
use crate::scene::{pose_to_rows, Intrinsics, NoiseModel, Scene, SceneConfig};
use anyhow::{bail, ensure, Context, Result};
use indicatif::MultiProgress;
use rayon::prelude::*;
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A named benchmark (`synth-v1`); `--objects` is then the shared data folder holding
    /// `ycb/`, `kit/` and `dexnet_adversarial/`.
    #[arg(long)]
    pub preset: Option<String>,
    /// Folder of meshes (.obj/.ply); repeatable. With a preset: the data root.
    #[arg(long = "objects")]
    pub objects: Vec<PathBuf>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (without a preset; with one, overrides every split's count).
    #[arg(long)]
    pub scenes: Option<usize>,
    /// Camera views per scene.
    #[arg(long)]
    pub views: Option<usize>,
    /// Seed of everything.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Procedural objects added to the object list; with a preset, extra training objects
    /// (seeded by `--seed`, never the preset's own).
    #[arg(long, default_value_t = 0)]
    pub procedural: usize,
    /// Families the `--procedural` objects cycle through (comma-separated; default all:
    /// box,cylinder,ellipsoid,cone,capsule,torus,mug,bottle,bowl,polytope,prism).
    #[arg(long, value_delimiter = ',')]
    pub families: Vec<String>,
    /// Use only the first N meshes of each `--objects` folder.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Grasp point spacing on object surfaces (m).
    #[arg(long)]
    pub spacing: Option<f32>,
    /// Image downscale factor of the Kinect intrinsics (1 = 1280×720).
    #[arg(long)]
    pub downscale: Option<u32>,
    /// Most objects per scene.
    #[arg(long)]
    pub max_objects: Option<usize>,
    /// Build only these splits of a preset (comma-separated: train,test_seen,test_similar,test_novel).
    #[arg(long)]
    pub splits: Option<String>,
    /// Also write dense labels (per object) and dense scene collision (per scene).
    #[arg(long)]
    pub dense: bool,
    /// Also write the scenes in the GraspNet-1Billion layout under OUT/graspnet.
    #[arg(long)]
    pub graspnet: bool,
    /// Dense label cache folder (default OUT/cache).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// One split: which objects its scenes draw from, how many scenes, views and the seed.
#[derive(Debug, Clone)]
pub struct SplitPlan {
    pub name: String,
    /// Indices into the object set.
    pub objects: Vec<usize>,
    pub scenes: usize,
    pub views: usize,
    pub seed: u64,
    /// Scene id of the first scene (ids are unique over the dataset).
    pub first_scene: u32,
}

/// Everything a run builds.
#[derive(Debug, Clone)]
pub struct Plan {
    pub preset: Option<String>,
    pub splits: Vec<SplitPlan>,
    pub params: DenseParams,
    pub downscale: u32,
    pub objects_per_scene: (usize, usize),
}

/// synth-v1 constants (see exporter/README.md).
pub mod synth_v1 {
    pub const SPACING: f32 = 0.01;
    pub const DOWNSCALE: u32 = 2;
    pub const OBJECTS_PER_SCENE: (usize, usize) = (3, 8);
    pub const PROCEDURAL: usize = 18;
    pub const PROCEDURAL_SEED: u64 = 1000;
    pub const TRAIN: (usize, usize, u64) = (60, 16, 1);
    pub const TEST_SEEN: (usize, usize, u64) = (10, 16, 2);
    pub const TEST_SIMILAR: (usize, usize, u64) = (10, 16, 3);
    pub const TEST_NOVEL: (usize, usize, u64) = (10, 16, 4);
}

/// Loads the objects of a run and makes its plan.
pub fn plan(a: &Args) -> Result<(ObjectSet, Plan)> {
    match a.preset.as_deref() {
        Some("synth-v1") => plan_synth_v1(a),
        Some(p) => bail!("unknown preset `{p}` (known: synth-v1)"),
        None => plan_custom(a),
    }
}

/// The families `--families` names (all when empty).
fn families(a: &Args) -> Result<Vec<Family>> {
    if a.families.is_empty() {
        return Ok(Family::ALL.to_vec());
    }
    a.families
        .iter()
        .map(|n| {
            Family::parse(n.trim()).with_context(|| {
                let known: Vec<_> = Family::ALL.iter().map(|f| f.name()).collect();
                format!("unknown family `{n}` (known: {})", known.join(", "))
            })
        })
        .collect()
}

fn plan_custom(a: &Args) -> Result<(ObjectSet, Plan)> {
    let mut set = ObjectSet::default();
    for d in &a.objects {
        let files = ObjectSet::mesh_files(d, a.limit)?;
        ensure!(!files.is_empty(), "no .obj/.ply meshes in {}", d.display());
        set.extend(ObjectSet::load_files(&files)?);
    }
    set.extend(ObjectSet::procedural(
        &families(a)?,
        a.procedural,
        a.seed.wrapping_add(1000),
    )?);
    ensure!(
        !set.is_empty(),
        "no objects: give --objects DIR or --procedural N"
    );
    let split = SplitPlan {
        name: "train".into(),
        objects: (0..set.len()).collect(),
        scenes: a.scenes.unwrap_or(1),
        views: a.views.unwrap_or(4),
        seed: a.seed,
        first_scene: 0,
    };
    let plan = Plan {
        preset: None,
        splits: vec![split],
        params: DenseParams {
            spacing: a.spacing.unwrap_or(synth_v1::SPACING),
            seed: a.seed,
        },
        downscale: a.downscale.unwrap_or(synth_v1::DOWNSCALE),
        objects_per_scene: (1, a.max_objects.unwrap_or(synth_v1::OBJECTS_PER_SCENE.1)),
    };
    Ok((set, plan))
}

fn plan_synth_v1(a: &Args) -> Result<(ObjectSet, Plan)> {
    use synth_v1::*;
    ensure!(
        a.objects.len() == 1,
        "--preset synth-v1 needs one --objects DIR (the data root)"
    );
    let root = &a.objects[0];
    let ycb = ObjectSet::mesh_files(&root.join("ycb"), None)?;
    let kit = ObjectSet::mesh_files(&root.join("kit"), None)?;
    let dex = ObjectSet::mesh_files(&root.join("dexnet_adversarial"), None)?;
    ensure!(
        !ycb.is_empty() && !kit.is_empty() && !dex.is_empty(),
        "synth-v1 needs ycb/, kit/ and dexnet_adversarial/ under {}",
        root.display()
    );
    // Fixed halves of YCB by sorted file name: even positions train, odd positions "similar".
    let (ycb_a, ycb_b): (Vec<_>, Vec<_>) = ycb
        .iter()
        .cloned()
        .enumerate()
        .partition(|(i, _)| i % 2 == 0);
    let ycb_a: Vec<PathBuf> = ycb_a.into_iter().map(|x| x.1).collect();
    let ycb_b: Vec<PathBuf> = ycb_b.into_iter().map(|x| x.1).collect();
    let wanted: Vec<&str> = match &a.splits {
        Some(s) => s.split(',').map(str::trim).collect(),
        None => vec!["train", "test_seen", "test_similar", "test_novel"],
    };
    let mut set = ObjectSet::default();
    let add = |set: &mut ObjectSet, files: &[PathBuf]| -> Result<Vec<usize>> {
        let start = set.len();
        set.extend(ObjectSet::load_files(files)?);
        Ok((start..set.len()).collect())
    };
    let train_objs = {
        let mut v = add(&mut set, &ycb_a)?;
        let start = set.len();
        for k in 0..PROCEDURAL {
            let fam = Family::SYNTH_V1[k % Family::SYNTH_V1.len()];
            set.push(Object::procedural(fam, PROCEDURAL_SEED + k as u64)?);
        }
        v.extend(start..set.len());
        // Extra objects never share a seed with the preset's (1000..1018) or another --seed's.
        let extra_seed = 100_000 + 10_000 * a.seed;
        let start = set.len();
        set.extend(ObjectSet::procedural(
            &families(a)?,
            a.procedural,
            extra_seed,
        )?);
        v.extend(start..set.len());
        v
    };
    let need_similar = wanted.contains(&"test_similar");
    let need_novel = wanted.contains(&"test_novel");
    let similar_objs = if need_similar {
        let mut v = add(&mut set, &ycb_b)?;
        v.extend(add(&mut set, &kit)?);
        v
    } else {
        Vec::new()
    };
    let novel_objs = if need_novel {
        add(&mut set, &dex)?
    } else {
        Vec::new()
    };
    let views = a.views;
    let mk =
        |name: &str, objs: &[usize], (s, v, seed): (usize, usize, u64), first: u32| SplitPlan {
            name: name.into(),
            objects: objs.to_vec(),
            scenes: a.scenes.unwrap_or(s),
            views: views.unwrap_or(v),
            seed: seed.wrapping_add(a.seed),
            first_scene: first,
        };
    let mut splits = Vec::new();
    for w in &wanted {
        splits.push(match *w {
            "train" => mk("train", &train_objs, TRAIN, 0),
            "test_seen" => mk("test_seen", &train_objs, TEST_SEEN, 1000),
            "test_similar" => mk("test_similar", &similar_objs, TEST_SIMILAR, 2000),
            "test_novel" => mk("test_novel", &novel_objs, TEST_NOVEL, 3000),
            other => bail!("unknown split `{other}`"),
        });
    }
    let plan = Plan {
        preset: Some("synth-v1".into()),
        splits,
        params: DenseParams {
            spacing: a.spacing.unwrap_or(SPACING),
            seed: a.seed,
        },
        downscale: a.downscale.unwrap_or(DOWNSCALE),
        objects_per_scene: (
            OBJECTS_PER_SCENE.0,
            a.max_objects.unwrap_or(OBJECTS_PER_SCENE.1),
        ),
    };
    Ok((set, plan))
}

/// What a run made, for the summary and `dataset.json`.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Summary {
    pub preset: Option<String>,
    pub out: String,
    pub objects_labelled: usize,
    pub label_points: usize,
    pub scenes: usize,
    pub frames: usize,
    pub economic_points: usize,
    pub collision_tests: u64,
    pub label_grasps_positive: u64,
    pub dense_seconds: f64,
    pub scene_seconds: f64,
    pub total_seconds: f64,
    pub splits: Vec<SplitSummary>,
    pub objects: Vec<ObjectSummary>,
    pub spacing: f32,
    pub image_size: [u32; 2],
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SplitSummary {
    pub name: String,
    pub scenes: Vec<u32>,
    pub views: usize,
    pub seed: u64,
    pub objects: Vec<String>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ObjectSummary {
    pub id: usize,
    pub name: String,
    pub label_points: usize,
    pub seconds: f64,
    /// The mesh file (absolute when it can be resolved); `None` for a procedural object, whose
    /// name `<family>_<seed>` regenerates it. `exporter eval` rebuilds the object from this.
    pub path: Option<String>,
    /// [`dense::mesh_hash`] of the mesh as labelled (hex), so a reader can check it has the same.
    pub mesh_hash: String,
}

pub fn run(a: Args) -> Result<()> {
    let t0 = Instant::now();
    let (set, plan) = plan(&a)?;
    let s = build(&set, &plan, &a.out, &Options::from_args(&a), t0)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "{}: {} scenes, {} frames, {} objects labelled ({} label points) in {:.1} s \
             (dense labels {:.1} s, scenes {:.1} s); {} economic points",
            a.out.display(),
            s.scenes,
            s.frames,
            s.objects_labelled,
            s.label_points,
            s.total_seconds,
            s.dense_seconds,
            s.scene_seconds,
            s.economic_points
        );
    }
    Ok(())
}

/// Output options.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub dense: bool,
    pub graspnet: bool,
    pub cache: Option<PathBuf>,
    pub progress: bool,
}

impl Options {
    fn from_args(a: &Args) -> Self {
        Options {
            dense: a.dense,
            graspnet: a.graspnet,
            cache: Some(a.cache.clone().unwrap_or_else(|| a.out.join("cache"))),
            progress: !a.quiet,
        }
    }
}

/// Builds the dataset of `plan` into `out`.
pub fn build(
    set: &ObjectSet,
    plan: &Plan,
    out: &Path,
    opt: &Options,
    t0: Instant,
) -> Result<Summary> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mp = if opt.progress {
        MultiProgress::new()
    } else {
        MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
    };
    let intrinsics = Intrinsics::KINECT.downscaled(plan.downscale.max(1));
    let noise = NoiseModel::kinect();

    // 1. Scenes (placement only; cheap) to know which objects need labels.
    let mut scenes: Vec<(usize, u32, Scene)> = Vec::new();
    for (si, sp) in plan.splits.iter().enumerate() {
        ensure!(!sp.objects.is_empty(), "split {} has no objects", sp.name);
        let mut cfg = SceneConfig {
            intrinsics,
            ..Default::default()
        };
        cfg.num_objects = plan.objects_per_scene;
        cfg.trajectory.num_views = sp.views;
        for k in 0..sp.scenes {
            let id = sp.first_scene + k as u32;
            let seed = sp.seed.wrapping_mul(1_000_003).wrapping_add(k as u64);
            let scene = Scene::generate(set, &sp.objects, &cfg, seed)
                .with_context(|| format!("split {} scene {k}", sp.name))?;
            scenes.push((si, id, scene));
        }
    }
    let mut used: Vec<usize> = scenes
        .iter()
        .flat_map(|(_, _, s)| s.objects.iter().map(|o| o.object))
        .collect();
    used.sort_unstable();
    used.dedup();

    // 2. Dense labels of every used object (parallel inside each object).
    let td = Instant::now();
    let obar = mp.add(dense::progress_bar(
        used.len() as u64,
        "objects",
        opt.progress,
    ));
    let mut labels: HashMap<usize, Arc<DenseLabels>> = HashMap::new();
    let mut geo: HashMap<usize, LabelObject> = HashMap::new();
    let mut obj_summ = Vec::new();
    for &i in &used {
        let o = &set[i];
        let t = Instant::now();
        let l = dense_labels_of(o, &plan.params, opt.cache.as_deref(), &mp, opt.progress)?;
        if opt.graspnet {
            crate::graspnet::write_object_labels(&out.join("graspnet"), i as u32, &l)?;
        }
        if opt.dense {
            let d = out.join("objects");
            std::fs::create_dir_all(&d)?;
            dataset::write_dense(&d.join(format!("{}.dense.safetensors", o.name)), &l)?;
        }
        let lo = LabelObject::new(&o.mesh)?;
        obj_summ.push(ObjectSummary {
            id: i,
            name: o.name.clone(),
            label_points: l.num_points(),
            seconds: t.elapsed().as_secs_f64(),
            path: o.path.as_ref().map(|p| {
                std::fs::canonicalize(p)
                    .unwrap_or_else(|_| p.clone())
                    .display()
                    .to_string()
            }),
            mesh_hash: format!("{:016x}", lo.hash),
        });
        labels.insert(i, Arc::new(l));
        geo.insert(i, lo);
        obar.inc(1);
    }
    obar.finish_and_clear();
    let dense_seconds = td.elapsed().as_secs_f64();

    // 3. Scenes: lazy collision → economic labels; frames with point graspness.
    let ts = Instant::now();
    let sbar = mp.add(dense::progress_bar(
        scenes.len() as u64,
        "scenes",
        opt.progress,
    ));
    let mut summ = Summary {
        preset: plan.preset.clone(),
        out: out.display().to_string(),
        spacing: plan.params.spacing,
        image_size: [intrinsics.width, intrinsics.height],
        ..Default::default()
    };
    for (_, id, scene) in &scenes {
        let r = build_scene(set, &labels, &geo, scene, *id, out, &noise, opt)
            .with_context(|| format!("scene {id}"))?;
        summ.frames += scene.num_views();
        summ.economic_points += r.economic_points;
        summ.collision_tests += r.collision_tests;
        summ.label_grasps_positive += r.positive;
        sbar.inc(1);
    }
    sbar.finish_and_clear();
    summ.scene_seconds = ts.elapsed().as_secs_f64();
    summ.dense_seconds = dense_seconds;
    summ.scenes = scenes.len();
    summ.objects_labelled = used.len();
    summ.label_points = obj_summ.iter().map(|o| o.label_points).sum();
    summ.objects = obj_summ;
    summ.splits = plan
        .splits
        .iter()
        .enumerate()
        .map(|(si, sp)| SplitSummary {
            name: sp.name.clone(),
            scenes: scenes.iter().filter(|s| s.0 == si).map(|s| s.1).collect(),
            views: sp.views,
            seed: sp.seed,
            objects: sp.objects.iter().map(|&i| set[i].name.clone()).collect(),
        })
        .collect();
    summ.total_seconds = t0.elapsed().as_secs_f64();
    std::fs::write(
        out.join("dataset.json"),
        serde_json::to_string_pretty(&summ)?,
    )?;
    Ok(summ)
}

fn dense_labels_of(
    o: &Object,
    p: &DenseParams,
    cache: Option<&Path>,
    mp: &MultiProgress,
    progress: bool,
) -> Result<DenseLabels> {
    let obj = LabelObject::new(&o.mesh)?;
    let path = cache.map(|d| dense::cache_path(d, p.key(obj.hash)));
    if let Some(path) = &path {
        if path.exists() {
            if let Ok(l) = dataset::read_dense(path) {
                return Ok(l);
            }
        }
    }
    let pts = dense::sample_points(&o.mesh, p.spacing, p.seed);
    let pb = mp.add(dense::progress_bar(
        pts.len() as u64,
        &format!("labels {}", o.name),
        progress,
    ));
    let l = dense::dense_labels_at(&obj, pts, &pb);
    pb.finish_and_clear();
    mp.remove(&pb);
    if let Some(path) = &path {
        std::fs::create_dir_all(path.parent().unwrap_or(Path::new(".")))?;
        let tmp = path.with_extension("tmp");
        dataset::write_dense(&tmp, &l)?;
        std::fs::rename(&tmp, path)?;
    }
    Ok(l)
}

struct SceneResult {
    economic_points: usize,
    collision_tests: u64,
    positive: u64,
}

fn rows_f32(p: &parry3d::math::Pose) -> Vec<f32> {
    pose_to_rows(p).iter().flatten().copied().collect()
}

#[allow(clippy::too_many_arguments)]
fn build_scene(
    set: &ObjectSet,
    labels: &HashMap<usize, Arc<DenseLabels>>,
    geo: &HashMap<usize, LabelObject>,
    scene: &Scene,
    id: u32,
    out: &Path,
    noise: &NoiseModel,
    opt: &Options,
) -> Result<SceneResult> {
    let dir = crate::data::scene_dir(out, id);
    std::fs::create_dir_all(dir.join("frames"))?;
    let placed: Vec<Placed> = scene
        .objects
        .iter()
        .map(|o| Placed {
            object: &geo[&o.object],
            pose: o.pose,
        })
        .collect();
    let collider = SceneCollider::new(&placed);
    let mut econ = EconomicLabels::default();
    let mut graspness: Vec<Vec<f64>> = Vec::new();
    let mut tests = 0;
    let mut positive = 0;
    let mut dense_coll = Vec::new();
    for (i, o) in scene.objects.iter().enumerate() {
        let l = &labels[&o.object];
        let lazy = collider.lazy_object(i, l);
        economic::push_object(&mut econ, &l.points, i as u8, &lazy.per_point);
        graspness.push(lazy.graspness);
        tests += lazy.tested;
        positive += l.scores.iter().filter(|&&m| m > 0.0).count() as u64;
        if opt.dense {
            dense_coll.push(collider.dense_collision(i, l));
        }
    }
    let object_ids: Vec<u32> = scene.objects.iter().map(|o| o.object as u32).collect();
    economic::write_safetensors(&dir.join("economic.safetensors"), &econ, &object_ids)?;
    if opt.dense {
        dataset::write_collision(&dir.join("collision.safetensors"), &dense_coll)?;
    }
    // Scene file: object poses (object → table), camera poses (camera → table), ids.
    let n = scene.objects.len();
    let opose: Vec<f32> = scene
        .objects
        .iter()
        .flat_map(|o| rows_f32(&o.pose))
        .collect();
    let cpose: Vec<f32> = scene.camera_poses.iter().flat_map(rows_f32).collect();
    dataset::write_tensors(
        &dir.join("scene.safetensors"),
        &[
            OwnedTensor::f32("object_poses", vec![n, 4, 4], &opose),
            OwnedTensor::f32("camera_poses", vec![scene.num_views(), 4, 4], &cpose),
            OwnedTensor {
                name: "object_ids".into(),
                dtype: Dtype::U32,
                shape: vec![n],
                data: object_ids.iter().flat_map(|x| x.to_le_bytes()).collect(),
            },
        ],
        HashMap::from([
            ("format".to_string(), "econgrasp-scene-v1".to_string()),
            ("seed".to_string(), scene.seed.to_string()),
            (
                "object_names".to_string(),
                serde_json::to_string(
                    &scene
                        .objects
                        .iter()
                        .map(|o| set[o.object].name.clone())
                        .collect::<Vec<_>>(),
                )?,
            ),
        ]),
    )?;
    // Frames.
    let gpn: Vec<f64> = graspness.iter().flatten().copied().collect();
    (0..scene.num_views())
        .into_par_iter()
        .try_for_each(|v| -> Result<()> {
            let frame = scene.frame(set, v, noise);
            let (cloud, idx) = frame.cloud(true);
            let poses = scene.object_poses_in_camera(v);
            let mut lp = Vec::new();
            for (i, o) in scene.objects.iter().enumerate() {
                let rows = pose_to_rows(&poses[i]);
                let m: [[f64; 4]; 4] =
                    std::array::from_fn(|r| std::array::from_fn(|c| rows[r][c] as f64));
                lp.extend(economic::transform_points(&labels[&o.object].points, &m));
            }
            let g = economic::point_graspness(&lp, &gpn, &cloud)?;
            let k = frame.intrinsics;
            let (w, h) = (k.width as usize, k.height as usize);
            let kmat: Vec<f32> = k.matrix().iter().flatten().copied().collect();
            let op: Vec<f32> = poses.iter().flat_map(rows_f32).collect();
            dataset::write_tensors(
                &dir.join("frames").join(format!("{v:04}.safetensors")),
                &[
                    OwnedTensor::u16("depth", vec![h, w], &frame.depth_mm),
                    OwnedTensor::u8("seg", vec![h, w], frame.seg.clone()),
                    OwnedTensor::bool("workspace", vec![h, w], &frame.workspace),
                    OwnedTensor::f32("camera_pose", vec![4, 4], &rows_f32(&scene.camera_poses[v])),
                    OwnedTensor::f32("object_poses", vec![n, 4, 4], &op),
                    OwnedTensor::f32("intrinsics", vec![3, 3], &kmat),
                    OwnedTensor::f32("graspness", vec![g.len()], &g),
                    OwnedTensor {
                        name: "cloud_index".into(),
                        dtype: Dtype::U32,
                        shape: vec![idx.len()],
                        data: idx.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    },
                ],
                HashMap::from([("format".to_string(), "econgrasp-frame-v1".to_string())]),
            )
        })?;
    if opt.graspnet {
        write_graspnet_scene(
            set,
            scene,
            id,
            &out.join("graspnet"),
            noise,
            &econ,
            &dense_coll,
        )?;
    }
    Ok(SceneResult {
        economic_points: econ.num_points(),
        collision_tests: tests,
        positive,
    })
}

/// Writes one scene in the GraspNet-1Billion layout under `root` (Kinect camera): frames
/// (depth, label = object id + 1, meta, annotations), camK, camera poses, the economic labels
/// (`economic_grasp_label_300views/scene_%04d_labels.npz`) and, with dense collision, the
/// collision labels. Object ids are indices into the run's object list.
fn write_graspnet_scene(
    set: &ObjectSet,
    scene: &Scene,
    id: u32,
    root: &Path,
    noise: &NoiseModel,
    econ: &EconomicLabels,
    dense_coll: &[Vec<bool>],
) -> Result<()> {
    use crate::graspnet::{self, Camera};
    let ids: Vec<u32> = scene.objects.iter().map(|o| o.object as u32).collect();
    let mut gs =
        crate::scene::layout::to_graspnet_scene(scene, set, id, &ids, Camera::Kinect, noise)?;
    // Our ids index the run's object list: name the real meshes in the annotations.
    for a in gs.frames.iter_mut().flat_map(|f| f.annotation.iter_mut()) {
        let o = &set[a.obj_id as usize];
        a.obj_name = o.name.clone();
        a.obj_path = o
            .path
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
    }
    graspnet::write_scene(root, &gs)?;
    let ed = root.join("economic_grasp_label_300views");
    std::fs::create_dir_all(&ed)?;
    economic::write_npz(&ed.join(format!("scene_{id:04}_labels.npz")), econ)?;
    if !dense_coll.is_empty() {
        let c: Vec<(usize, &[bool])> = dense_coll
            .iter()
            .map(|c| (c.len() / crate::labels::GRASPS_PER_POINT, c.as_slice()))
            .collect();
        graspnet::write_scene_collision(root, id, &c)?;
    }
    Ok(())
}
