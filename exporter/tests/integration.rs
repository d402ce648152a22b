//! Integration tests of the exporter (one binary). Each section is a module.

/// The GraspNet AP evaluator against graspnetAPI's own verdicts (fixtures/graspnet_eval_mini) and
/// on hand-made grasps.
mod evaluator {
    use econgrasp_exporter::eval::{
        load_fixture, Evaluator, FrameEval, FrameInput, OwnedTable, RigidPose, TableRef,
    };
    use econgrasp_runtime::grasp::{Grasp, GRASP_LEN};
    use std::path::PathBuf;

    fn shared() -> Option<PathBuf> {
        let p =
            PathBuf::from(std::env::var("ECONGRASP_SHARED").unwrap_or_else(|_| {
                concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").to_string()
            }));
        let d = p.join("fixtures/graspnet_eval_mini");
        if d.exists() {
            Some(d)
        } else {
            println!("skipped: {} not found", d.display());
            None
        }
    }

    struct Golden {
        bytes: Vec<u8>,
    }

    impl Golden {
        fn load(dir: &std::path::Path) -> Golden {
            Golden {
                bytes: std::fs::read(dir.join("eval_golden.safetensors")).unwrap(),
            }
        }
        fn raw(&self, name: &str) -> (Vec<u8>, Vec<usize>) {
            let st = safetensors::SafeTensors::deserialize(&self.bytes).unwrap();
            let t = st.tensor(name).unwrap_or_else(|_| panic!("tensor {name}"));
            (t.data().to_vec(), t.shape().to_vec())
        }
        fn f32s(&self, name: &str) -> Vec<f32> {
            let (d, _) = self.raw(name);
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        }
        fn points(&self, name: &str) -> Vec<[f32; 3]> {
            self.f32s(name)
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        }
        fn grasps(&self, name: &str) -> Vec<Grasp> {
            self.f32s(name)
                .chunks_exact(GRASP_LEN)
                .map(|c| Grasp::from_array(c.try_into().unwrap()))
                .collect()
        }
    }

    const NAMES: [&str; 2] = ["box", "cylinder"];

    /// The scene through the command's fixture reader (objects, poses, table points).
    fn scene(dir: &std::path::Path) -> (Evaluator, Vec<RigidPose>, Vec<[f32; 3]>) {
        let sc = load_fixture(dir).unwrap();
        let names: Vec<&str> = sc.objects.iter().map(|o| o.name.as_str()).collect();
        assert_eq!(names, NAMES);
        let fr = &sc.frames[0];
        let OwnedTable::CameraPoints(table) = &fr.table else {
            panic!("fixture without table points")
        };
        (
            Evaluator::new(&sc.objects).unwrap(),
            fr.poses.clone(),
            table.clone(),
        )
    }

    fn run_frames(f: impl Fn(usize, &Golden, &FrameEval)) {
        let Some(dir) = shared() else { return };
        let g = Golden::load(&dir);
        let (ev, poses, table) = scene(&dir);
        for frame in 0..6 {
            let grasps = g.grasps(&format!("frame{frame}.grasps_in"));
            let out = ev
                .evaluate(&FrameInput {
                    poses: &poses,
                    table: TableRef::CameraPoints(&table),
                    grasps: &grasps,
                })
                .unwrap();
            f(frame, &g, &out);
        }
    }

    #[test]
    fn golden_kept_grasps_exact() {
        run_frames(|frame, g, out| {
            for (i, n) in NAMES.iter().enumerate() {
                let want = g.grasps(&format!("frame{frame}.{n}.eval_grasps"));
                let got: Vec<Grasp> = out.per_object[i].iter().map(|v| v.grasp).collect();
                assert_eq!(got, want, "frame {frame} {n}: kept grasps");
            }
        });
    }

    /// Collision-or-empty flags (exact), force-closure scores (nearly all) and precision tables
    /// against graspnetAPI. A force-closure disagreement must be one step of the μ ladder (face
    /// normal vs dex-net's SVD plane fit) or dex-net's linear-SDF artefact: graspnetAPI says −1 for
    /// a grasp whose mesh contacts are exactly antipodal (α < 1°), because along a grid-aligned jaw
    /// line the SDF is exactly linear and its quadratic zero-crossing fit returns no contact.
    /// With those artefact verdicts replaced by graspnetAPI's, the precision tables must agree.
    #[test]
    fn golden_verdicts_and_precision() {
        use econgrasp_exporter::eval::{force_closure, protocol};
        use econgrasp_exporter::mesh::Mesh;
        use std::cell::Cell;
        let Some(dir) = shared() else { return };
        let shapes: Vec<_> = NAMES
            .iter()
            .map(|n| {
                Mesh::load_obj(&dir.join(format!("{n}.obj")))
                    .unwrap()
                    .to_trimesh()
                    .unwrap()
            })
            .collect();
        let (_, poses, _) = scene(&dir);
        let c = |v: usize| Cell::new(v);
        let (total, flags_ok, fc_ok, step, artefact) = (c(0), c(0), c(0), c(0), c(0));
        let (worst_raw, worst_adj) = (Cell::new(0f32), Cell::new(0f32));
        run_frames(|frame, g, out| {
            let mut adjusted: Vec<(f32, f32)> = Vec::new(); // (predicted score, fc score)
            for (i, n) in NAMES.iter().enumerate() {
                let (flags, _) = g.raw(&format!("frame{frame}.{n}.eval_collision"));
                let want = g.f32s(&format!("frame{frame}.{n}.eval_fc_scores"));
                assert_eq!(out.per_object[i].len(), flags.len());
                for (k, v) in out.per_object[i].iter().enumerate() {
                    total.set(total.get() + 1);
                    assert_eq!(v.masked() as u8, flags[k], "frame {frame} {n} #{k}: flag");
                    flags_ok.set(flags_ok.get() + 1);
                    let mut fc = v.fc_score;
                    if (v.fc_score - want[k]).abs() < 1e-4 {
                        fc_ok.set(fc_ok.get() + 1);
                    } else {
                        let alpha = force_closure::jaw_contacts(&shapes[i], &poses[i], &v.grasp)
                            .and_then(|(a, b)| force_closure::antipodal_angle(&a, &b))
                            .map_or(f64::NAN, f64::to_degrees);
                        let one_step = want[k] > 0.0 && (v.fc_score - want[k]).abs() < 0.21;
                        let is_artefact = want[k] < 0.0 && alpha < 1.0;
                        println!(
                            "frame {frame} {n} #{k}: force closure ours {} graspnetAPI {} \
                             (mesh contacts α = {alpha:.2}°): {}",
                            v.fc_score,
                            want[k],
                            if one_step {
                                "one μ step"
                            } else {
                                "linear-SDF artefact"
                            }
                        );
                        assert!(one_step || is_artefact, "unexplained disagreement");
                        step.set(step.get() + one_step as usize);
                        if is_artefact {
                            artefact.set(artefact.get() + 1);
                            fc = want[k];
                        }
                    }
                    adjusted.push((v.grasp.score, fc));
                }
            }
            adjusted.sort_by(|a, b| b.0.total_cmp(&a.0));
            let adj_fc: Vec<f32> = adjusted.iter().map(|e| e.1).collect();
            let (_, ap_adj) = protocol::average_precision(&protocol::precision_table(&adj_fc));
            let want = g.f32s(&format!("frame{frame}.precision_at_k"));
            let ap_ref = want.iter().sum::<f32>() / 300.0;
            println!(
                "frame {frame}: AP ours {:.2}, graspnetAPI {:.2}, ours with dex-net's artefact \
                 verdicts {:.2}",
                out.ap * 100.0,
                ap_ref * 100.0,
                ap_adj * 100.0
            );
            worst_raw.set(worst_raw.get().max((out.ap - ap_ref).abs()));
            worst_adj.set(worst_adj.get().max((ap_adj - ap_ref).abs()));
        });
        if total.get() == 0 {
            return;
        }
        let (t, s) = (total.get(), fc_ok.get());
        println!(
            "collision-or-empty flags {}/{t} exact; force-closure scores {s}/{t} agree ({:.1}%), \
             {} one μ step apart, {} linear-SDF artefacts; worst |dAP| {:.2} points raw, {:.2} with \
             the artefacts as graspnetAPI scores them",
            flags_ok.get(),
            100.0 * s as f64 / t as f64,
            step.get(),
            artefact.get(),
            worst_raw.get() * 100.0,
            worst_adj.get() * 100.0
        );
        assert!(
            s * 10 >= t * 9,
            "force-closure scores agree on only {s}/{t}"
        );
        assert!(
            worst_adj.get() <= 0.03,
            "AP differs by {} points",
            worst_adj.get() * 100.0
        );
    }

    #[test]
    fn golden_voxel_models_match_open3d() {
        let Some(dir) = shared() else { return };
        let g = Golden::load(&dir);
        for n in NAMES {
            let dense = g.points(&format!("{n}.dense_points"));
            let want = g.points(&format!("{n}.model_points_8mm"));
            let ours = econgrasp_exporter::eval::protocol::voxel_down_sample(&dense, 0.008);
            assert_eq!(ours.len(), want.len(), "{n}: voxel count");
            for w in &want {
                let best = ours
                    .iter()
                    .map(|p| {
                        ((p.x - w[0] as f64).powi(2)
                            + (p.y - w[1] as f64).powi(2)
                            + (p.z - w[2] as f64).powi(2))
                        .sqrt()
                    })
                    .fold(f64::MAX, f64::min);
                assert!(
                    best < 1e-6,
                    "{n}: model point {w:?} not reproduced ({best})"
                );
            }
        }
    }

    pub(super) fn fixture_cloud(dir: &std::path::Path) -> Vec<[f32; 3]> {
        load_fixture(dir).unwrap().frames[0].cloud.clone()
    }

    /// The antipodal baseline on the fixture scene (a synthetic single-view cloud): prints its AP.
    #[test]
    fn antipodal_baseline_on_fixture_scene() {
        use econgrasp_exporter::eval::baseline::{AntipodalBaseline, AntipodalParams};
        let Some(dir) = shared() else { return };
        let cloud = fixture_cloud(&dir);
        let t0 = std::time::Instant::now();
        // Fewer samples than the default keep the test fast in the dev profile.
        let params = AntipodalParams {
            num_samples: 400,
            ..AntipodalParams::default()
        };
        let grasps = AntipodalBaseline::new(params).detect(&cloud);
        let detect = t0.elapsed();
        let (ev, poses, table) = scene(&dir);
        let out = ev
            .evaluate(&FrameInput {
                poses: &poses,
                table: TableRef::CameraPoints(&table),
                grasps: &grasps,
            })
            .unwrap();
        let ok = out.ranked.iter().filter(|v| v.fc_score > 0.0).count();
        let coll = out.ranked.iter().filter(|v| v.collision).count();
        let empty = out.ranked.iter().filter(|v| v.empty).count();
        println!(
            "antipodal baseline: {} cloud points, {} grasps in {:.0} ms; evaluated {}, force \
             closure {ok}, collided {coll}, empty {empty}; AP {:.2}, AP0.8 {:.2}, AP0.4 {:.2}",
            cloud.len(),
            grasps.len(),
            detect.as_secs_f64() * 1e3,
            out.ranked.len(),
            out.ap * 100.0,
            out.ap_at(0.8) * 100.0,
            out.ap_at(0.4) * 100.0
        );
        assert!(!grasps.is_empty());
        assert!(ok > 0, "no successful baseline grasp");
    }

    /// Evaluation time of one frame (inference excluded) on a 10-object scene with 1,024
    /// predictions and GraspNet's 93,750 table points; prints the time per frame (target ≤ 50 ms in --release).
    #[test]
    fn eval_time_per_frame() {
        use econgrasp_exporter::eval::{EvalObject, Vec3};
        use econgrasp_runtime::views::rotation_from_approach;
        let Some(dir) = shared() else { return };
        let sc = load_fixture(&dir).unwrap();
        let fr = &sc.frames[0];
        let OwnedTable::CameraPoints(table) = &fr.table else {
            panic!()
        };
        let top: Vec<Vec3> = table
            .iter()
            .skip(5)
            .step_by(6)
            .map(|p| Vec3::from(p.map(|v| v as f64)))
            .collect();
        let (ex, ey) = (
            (top[1] - top[0]).normalize(),
            (top[125] - top[0]).normalize(),
        );
        let mut objects: Vec<EvalObject> = Vec::new();
        let mut poses = Vec::new();
        for i in 0..10 {
            let k = i % 2;
            objects.push(sc.objects[k].clone());
            let mut p = fr.poses[k];
            let (gx, gy) = ((i / 2) as f64 - 2.0, (i % 2) as f64 - 0.5);
            p.translation += ex * (gx * 0.09) + ey * (gy * 0.1);
            poses.push(p);
        }
        let ev = Evaluator::new(&objects).unwrap();
        let mut g = econgrasp_runtime::rng::SplitMix64::new(12345);
        let mut rnd = || g.unit_f64() as f32;
        let grasps: Vec<Grasp> = (0..1024)
            .map(|j| {
                let c = poses[j % 10].translation;
                let a = [rnd() - 0.5, rnd() - 0.5, rnd() + 0.2];
                Grasp {
                    score: rnd(),
                    width: 0.02 + 0.08 * rnd(),
                    height: 0.02,
                    depth: 0.01 * (1 + (j % 4)) as f32,
                    rotation: rotation_from_approach(a, rnd() * std::f32::consts::PI),
                    translation: [
                        c.x as f32 + 0.1 * (rnd() - 0.5),
                        c.y as f32 + 0.1 * (rnd() - 0.5),
                        c.z as f32 + 0.1 * (rnd() - 0.5),
                    ],
                    object_id: -1.0,
                }
            })
            .collect();
        let input = FrameInput {
            poses: &poses,
            table: TableRef::CameraPoints(table),
            grasps: &grasps,
        };
        let out = ev.evaluate(&input).unwrap();
        let runs = 5;
        let t0 = std::time::Instant::now();
        for _ in 0..runs {
            std::hint::black_box(ev.evaluate(&input).unwrap());
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / runs as f64;
        println!(
            "eval time per frame: {ms:.2} ms (10 objects, 1024 grasps -> {} after NMS, {} \
             evaluated, AP {:.2})",
            out.num_after_nms,
            out.ranked.len(),
            out.ap * 100.0,
        );
        // A measurement, not a verdict: speed targets are checked in benchmarks, not tests.
        assert!(ms.is_finite());
    }

    /// `exporter eval` on the fixture folder (its given grasps as the label row): the command's
    /// AP equals graspnetAPI's up to the documented force-closure differences, and --report
    /// writes the markdown.
    #[test]
    fn eval_command_on_fixture() {
        let Some(dir) = shared() else { return };
        let out_dir = std::env::temp_dir().join(format!("econgrasp-eval-{}", std::process::id()));
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_exporter"))
            .args(["eval", "--baseline", "labels", "--json", "--data"])
            .arg(&dir)
            .arg("--report")
            .arg(&out_dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        let row = &j["rows"][0];
        assert_eq!(row["frames"], 6);
        let ap = row["ap"].as_f64().unwrap();
        // graspnetAPI: mean of the six frames' AP = 14.04; ours differs by the linear-SDF artefacts.
        assert!((10.0..22.0).contains(&ap), "AP {ap}");
        assert_eq!(j["frames"].as_array().unwrap().len(), 6);
        let md = std::fs::read_to_string(out_dir.join("README.md")).unwrap();
        assert!(md.contains("| label grasps | fixture | 6 |"), "{md}");
        std::fs::remove_dir_all(&out_dir).ok();
    }
}

/// Objects, synthetic scenes and rendered depth (mesh.rs, scene/).
mod scenes {
    use econgrasp_exporter::mesh::{procedural, Family, Object, ObjectSet};
    use econgrasp_exporter::scene::placement::{objects_intersect, surfaces_intersect};
    use econgrasp_exporter::scene::*;
    use parry3d::math::{Pose, Vector};
    use std::path::PathBuf;

    fn shared_data() -> Option<PathBuf> {
        let dir = std::env::var("ECONGRASP_SHARED")
            .map(PathBuf::from)
            .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared")))
            .join("data");
        if dir.is_dir() {
            Some(dir)
        } else {
            println!("skipped: {} not found", dir.display());
            None
        }
    }

    /// Between `objects.0` and `objects.1` objects, `views` camera poses, the rest default.
    fn config(objects: (usize, usize), views: usize) -> SceneConfig {
        SceneConfig {
            num_objects: objects,
            trajectory: Trajectory {
                num_views: views,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    #[test]
    fn box_has_six_stable_poses() {
        let o = Object::new("box", procedural::cuboid(0.05, 0.07, 0.09)).unwrap();
        assert_eq!(o.stable_poses.len(), 6);
        let total: f32 = o.stable_poses.iter().map(|s| s.probability).sum();
        assert!((total - 1.0).abs() < 1e-4);
        // Largest faces (0.07 × 0.09) are the most probable; each pose rests on z = 0.
        let n0 = o.stable_poses[0].normal;
        assert!(n0[0].abs() > 0.99, "most probable face normal {n0:?}");
        for s in &o.stable_poses {
            let m = o.mesh.transformed(&s.pose);
            let (lo, _) = m.aabb();
            assert!(lo[2].abs() < 1e-5);
            assert!(s.probability > 0.05);
        }
    }

    /// A 10 cm cube on the table, camera 0.6 m straight above: the top face is at 0.5 m and
    /// covers (f · 0.1 / 0.5)² pixels.
    #[test]
    fn rendered_box_depth_and_silhouette() {
        let set = ObjectSet {
            objects: vec![Object::new("cube", procedural::cuboid(0.1, 0.1, 0.1)).unwrap()],
        };
        let k = Intrinsics::KINECT.downscaled(2);
        let scene = Scene {
            seed: 0,
            objects: vec![PlacedObject {
                object: 0,
                stable_pose: 0,
                pose: Pose::from_translation(Vector::new(0.0, 0.0, 0.05)),
            }],
            camera_poses: vec![look_at(Vector::new(0.0, 0.0, 0.6), Vector::ZERO)],
            intrinsics: k,
            table: Table::default(),
        };
        let img = scene.render(&set, 0);
        let mut area = 0usize;
        for (i, &s) in img.seg.iter().enumerate() {
            if s == 1 {
                area += 1;
                assert!(
                    (img.depth[i] - 0.5).abs() < 1e-4,
                    "cube depth {}",
                    img.depth[i]
                );
            } else {
                // The table plane: z-depth 0.6 wherever it is hit.
                if img.depth[i] > 0.0 && img.depth[i] < 0.7 {
                    assert!(
                        (img.depth[i] - 0.6).abs() < 1e-4,
                        "table depth {}",
                        img.depth[i]
                    );
                }
            }
        }
        let expect = (k.fx * 0.2) * (k.fy * 0.2);
        let rel = (area as f32 - expect).abs() / expect;
        assert!(rel < 0.03, "silhouette {area} px, expected {expect:.0}");
        // The noise-free frame quantises to millimetres.
        let f = scene.frame(&set, 0, &NoiseModel::none());
        let centre = (k.height as usize / 2) * k.width as usize + k.width as usize / 2;
        assert_eq!(f.depth_mm[centre], 500);
        assert!(f.workspace[centre]);
    }

    #[test]
    fn placement_has_no_interpenetration() {
        let set = ObjectSet::procedural(Family::SYNTH_V1, 12, 5).unwrap();
        let cfg = config((10, 10), 4);
        let all: Vec<usize> = (0..set.len()).collect();
        for seed in 0..3 {
            let s = Scene::generate(&set, &all, &cfg, seed).unwrap();
            assert!(s.objects.len() >= 8, "placed only {}", s.objects.len());
            for (i, a) in s.objects.iter().enumerate() {
                let (lo, _) = set[a.object].mesh.transformed(&a.pose).aabb();
                assert!(lo[2].abs() < 1e-4, "object rests at z {}", lo[2]);
                for b in &s.objects[i + 1..] {
                    assert!(!objects_intersect(
                        &set[a.object],
                        &a.pose,
                        &set[b.object],
                        &b.pose
                    ));
                    // Independent of GJK: no vertex of either lies inside the other's closed mesh.
                    for (x, y) in [(a, b), (b, a)] {
                        let (ox, oy) = (&set[x.object], &set[y.object]);
                        let inv = oy.shape.flags();
                        assert!(inv.contains(parry3d::shape::TriMeshFlags::ORIENTED));
                        for v in &ox.mesh.vertices {
                            let w = x.pose * Vector::from_array(*v);
                            let pr = parry3d::query::PointQuery::project_point(
                                &oy.shape, &y.pose, w, true,
                            );
                            assert!(!pr.is_inside || (pr.point - w).length() < 1e-4);
                        }
                    }
                    // Exact surface test too.
                    assert!(!surfaces_intersect(
                        &set[a.object],
                        &a.pose,
                        &set[b.object],
                        &b.pose
                    ));
                }
            }
            // Cameras look at the table centre from 0.5–0.8 m.
            for p in &s.camera_poses {
                let d = p.translation.length();
                assert!((0.49..=0.81).contains(&d), "camera distance {d}");
                let fwd = p.rotation * Vector::Z;
                assert!(fwd.dot(-p.translation.normalize()) > 0.999);
            }
        }
    }

    #[test]
    fn same_seed_same_bytes() {
        let set = ObjectSet::procedural(Family::SYNTH_V1, 9, 1).unwrap();
        let cfg = SceneConfig {
            intrinsics: Intrinsics::REALSENSE.downscaled(4),
            ..config((4, 6), 3)
        };
        let all: Vec<usize> = (0..set.len()).collect();
        let a = Scene::generate(&set, &all, &cfg, 11).unwrap();
        let b = Scene::generate(&set, &all, &cfg, 11).unwrap();
        assert_eq!(a, b);
        let fa = a.frame(&set, 2, &NoiseModel::kinect());
        let fb = b.frame(&set, 2, &NoiseModel::kinect());
        assert_eq!(fa, fb);
        let c = Scene::generate(&set, &all, &cfg, 12).unwrap();
        assert_ne!(
            fa.depth_mm,
            c.frame(&set, 2, &NoiseModel::kinect()).depth_mm
        );
        assert!(fa.seg.iter().any(|&s| s > 0), "objects visible");
    }

    /// GraspNet's pose files: camera k = cam0_wrt_table · camera_poses[k], and object → camera
    /// poses map object points to where the renderer sees them.
    #[test]
    fn graspnet_pose_conventions() {
        let set = ObjectSet::procedural(Family::SYNTH_V1, 3, 2).unwrap();
        let cfg = config((3, 3), 5);
        let s = Scene::generate(&set, &[0, 1, 2], &cfg, 3).unwrap();
        let rel = s.camera_poses_wrt_cam0();
        for (k, p) in s.camera_poses.iter().enumerate() {
            let q = s.cam0_wrt_table() * rel[k];
            assert!((q.translation - p.translation).length() < 1e-5);
        }
        let obj_cam = s.object_poses_in_camera(4);
        for (i, o) in s.objects.iter().enumerate() {
            let c = Vector::from_array(set[o.object].center_of_mass);
            let a = obj_cam[i] * c;
            let b = s.camera_poses[4].inverse() * (o.pose * c);
            assert!((a - b).length() < 1e-5);
        }
        let _ = Family::ALL;
    }

    #[test]
    fn ycb_scene_renders() {
        let Some(data) = shared_data() else { return };
        let files = ObjectSet::mesh_files(&data.join("ycb"), Some(5)).unwrap();
        let set = ObjectSet::load_files(&files).unwrap();
        let cfg = SceneConfig {
            intrinsics: Intrinsics::KINECT.downscaled(4),
            ..config((5, 5), 2)
        };
        let s = Scene::generate(&set, &[0, 1, 2, 3, 4], &cfg, 7).unwrap();
        let f = s.frame(&set, 0, &NoiseModel::kinect());
        let labels: std::collections::BTreeSet<u8> = f.seg.iter().copied().collect();
        assert!(labels.len() >= 3, "labels seen {labels:?}");
        assert!(f.workspace.iter().filter(|&&m| m).count() > 100);
    }

    /// A synthetic scene written in the GraspNet layout (with made-up dense labels whose
    /// graspness grows with the point index) and drawn by `exporter show`'s picture function.
    #[test]
    fn show_draws_a_graspnet_layout_frame() {
        use econgrasp_exporter::graspnet as gn;
        use econgrasp_exporter::labels::{DenseLabels, GRASPS_PER_POINT};
        let set = ObjectSet::procedural(Family::SYNTH_V1, 3, 4).unwrap();
        let cfg = SceneConfig {
            intrinsics: Intrinsics::KINECT.downscaled(4),
            ..config((3, 3), 2)
        };
        let s = Scene::generate(&set, &[0, 1, 2], &cfg, 9).unwrap();
        let ids: Vec<u32> = s.objects.iter().map(|o| o.object as u32).collect();
        let g =
            layout::to_graspnet_scene(&s, &set, 0, &ids, gn::Camera::Kinect, &NoiseModel::kinect())
                .unwrap();
        let root = std::env::temp_dir().join(format!("econgrasp_show_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        gn::write_scene(&root, &g).unwrap();
        let mut cols = Vec::new();
        for (i, o) in s.objects.iter().enumerate() {
            let pts: Vec<[f32; 3]> = set[o.object]
                .mesh
                .vertices
                .iter()
                .step_by(7)
                .copied()
                .collect();
            let np = pts.len();
            let mut scores = vec![-1f32; np * GRASPS_PER_POINT];
            for p in 0..np {
                for gi in 0..(GRASPS_PER_POINT * p / np) {
                    scores[p * GRASPS_PER_POINT + gi] = 0.2;
                }
            }
            let l = DenseLabels {
                points: pts,
                scores,
                widths: vec![0.05; np * GRASPS_PER_POINT],
            };
            gn::write_object_labels(&root, ids[i], &l).unwrap();
            cols.push((np, vec![false; np * GRASPS_PER_POINT]));
        }
        let refs: Vec<(usize, &[bool])> = cols.iter().map(|(n, c)| (*n, c.as_slice())).collect();
        gn::write_scene_collision(&root, 0, &refs).unwrap();
        let (img, note) =
            econgrasp_exporter::show::picture_of_graspnet_frame(&root, 0, gn::Camera::Kinect, 1)
                .unwrap();
        assert_eq!((img.width, img.height), (320, 180));
        let n: usize = note.split_whitespace().next().unwrap().parse().unwrap_or(0);
        assert!(n >= 10, "{note}");
        let out = std::env::var("ECONGRASP_SHOW_OUT")
            .map(PathBuf::from)
            .unwrap_or_else(|_| root.join("x.png"));
        img.write_png(&out).unwrap();
        assert!(std::fs::metadata(&out).unwrap().len() > 1000);
        let _ = std::fs::remove_dir_all(&root);
    }

    /// Timing (run with `--ignored --nocapture`): one 1280×720 and one 640×360 frame of a
    /// 5-object YCB scene.
    #[test]
    #[ignore]
    fn time_ycb_render() {
        let Some(data) = shared_data() else { return };
        let files = ObjectSet::mesh_files(&data.join("ycb"), Some(5)).unwrap();
        let t = std::time::Instant::now();
        let set = ObjectSet::load_files(&files).unwrap();
        println!("load 5 YCB objects: {:.2} s", t.elapsed().as_secs_f64());
        for k in [Intrinsics::KINECT, Intrinsics::KINECT.downscaled(2)] {
            let cfg = SceneConfig {
                intrinsics: k,
                ..config((5, 5), 4)
            };
            let s = Scene::generate(&set, &[0, 1, 2, 3, 4], &cfg, 7).unwrap();
            let _ = s.render(&set, 0);
            let t = std::time::Instant::now();
            let img = s.render(&set, 1);
            let tr = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            let f = s.frame(&set, 1, &NoiseModel::kinect());
            let tf = t.elapsed().as_secs_f64();
            println!(
                "{}x{}: render {:.3} s, frame (render+noise+crop) {:.3} s, {} object px, {} threads",
                k.width,
                k.height,
                tr,
                tf,
                img.seg.iter().filter(|&&x| x > 0).count(),
                rayon::current_num_threads()
            );
            assert_eq!(f.depth_mm.len(), (k.width * k.height) as usize);
        }
    }
}

mod init {
    //! `exporter init`: deterministic files the runtime loads, int8 smaller than f32.
    use econgrasp_runtime::kernels::Weights;
    use econgrasp_runtime::model_format::{layer_spec, Model, Quantization, WeightSource};
    use std::path::PathBuf;
    use std::process::Command;

    fn init(args: &[&str]) -> (bool, String, String) {
        let o = Command::new(env!("CARGO_BIN_EXE_exporter"))
            .arg("init")
            .args(args)
            .output()
            .unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    }

    #[test]
    fn edge_init_is_deterministic_and_loads() {
        let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("init");
        std::fs::create_dir_all(&d).unwrap();
        let a = d.join("a.safetensors");
        let b = d.join("b.safetensors");
        let c = d.join("c.safetensors");
        let q = d.join("q.safetensors");
        for (p, seed) in [(&a, "5"), (&b, "5"), (&c, "6")] {
            let (ok, out, err) = init(&[
                "--preset",
                "edge",
                "--seed",
                seed,
                "--out",
                p.to_str().unwrap(),
            ]);
            assert!(ok, "{err}");
            assert!(out.contains("bytes"), "{out}");
        }
        let (ba, bb, bc) = (
            std::fs::read(&a).unwrap(),
            std::fs::read(&b).unwrap(),
            std::fs::read(&c).unwrap(),
        );
        assert_eq!(ba, bb, "same seed, same file");
        assert_ne!(ba, bc, "another seed, other weights");
        let m = Model::load(&a).unwrap();
        assert_eq!(m.preset(), "edge");
        assert_eq!(m.quantization(), Quantization::F32);
        assert_eq!(m.config().training.as_ref().unwrap()["seed"], 5);

        // The stem: kaiming normal, fan_out = 16·125, BN folded with var 1.
        let spec = layer_spec(m.arch(), "backbone.conv0p1s1");
        let (w, bias) = (&m).layer(&spec).unwrap();
        let Weights::F32(w) = w else {
            panic!("f32 file")
        };
        let std = (w.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        let want = (2.0f64 / (16.0 * 125.0)).sqrt() / (1.0f64 + 1e-5).sqrt();
        assert!((std / want - 1.0).abs() < 0.05, "{std} vs {want}");
        assert!(bias.iter().all(|&v| v == 0.0));

        let (ok, out, err) = init(&[
            "--preset",
            "edge",
            "--seed",
            "5",
            "--int8",
            "--json",
            "--out",
            q.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let j: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(j["quantization"], "int8-per-channel-symmetric");
        let errs = j["quant_errors"].as_array().unwrap();
        assert!(!errs.is_empty());
        // Symmetric rounding: at most half a step, i.e. 1/254 of a column's max |w|.
        for e in errs {
            assert!(e["max_rel"].as_f64().unwrap() <= 0.5 / 127.0 + 1e-6, "{e}");
        }
        let mq = Model::load(&q).unwrap();
        assert_eq!(mq.quantization(), Quantization::Int8PerChannel);
        assert_eq!(mq.stored_parameters(), m.stored_parameters());
        let (fa, fq) = (m.file_bytes() as f64, mq.file_bytes() as f64);
        assert!(fq < 0.3 * fa, "int8 {fq} vs f32 {fa}");
        // The int8 weights dequantise to the f32 file's within half a step.
        let (wq, _) = (&mq).layer(&spec).unwrap();
        let Weights::I8 { q: qv, scale } = wq else {
            panic!("int8 file")
        };
        for (i, (&qi, &wf)) in qv.iter().zip(&w).enumerate() {
            let s = scale[i % spec.cout];
            assert!((qi as f32 * s - wf).abs() <= 0.5 * s * 1.001);
        }
        let (ok, _, err) = init(&["--preset", "huge", "--out", a.to_str().unwrap()]);
        assert!(!ok && err.contains("huge"), "{err}");
    }
}

/// The GraspNet-1Billion layout: MAT/NPY/NPZ/XML/PNG readers and writers, and the economic
/// labels of fixtures/graspnet_mini against the output of the paper's own generate_economic.py.
mod graspnet_layout {
    use econgrasp_exporter::economic::{self, SceneCollisionRef};
    use econgrasp_exporter::graspnet::{self, mat, Camera, Frame, GraspNetScene, Meta, ObjectPose};
    use econgrasp_exporter::labels::{DenseLabels, EconomicLabels, GRASPS_PER_POINT, NUM_VIEWS};
    use std::path::{Path, PathBuf};

    fn shared() -> Option<PathBuf> {
        let p =
            PathBuf::from(std::env::var("ECONGRASP_SHARED").unwrap_or_else(|_| {
                concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").to_string()
            }));
        if p.exists() {
            Some(p)
        } else {
            println!("skipped: {} not found", p.display());
            None
        }
    }

    fn mini() -> Option<PathBuf> {
        let d = shared()?.join("fixtures/graspnet_mini");
        if d.exists() {
            Some(d)
        } else {
            println!("skipped: {} not found", d.display());
            None
        }
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("econgrasp-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Compares two scenes' labels field by field, naming the first difference.
    fn assert_same(scene: u32, got: &EconomicLabels, want: &EconomicLabels) {
        assert_eq!(got.points, want.points, "scene {scene}: points");
        assert_eq!(got.pointid, want.pointid, "scene {scene}: pointid");
        let fields: [(&str, &[u8], &[u8]); 4] = [
            ("rotations", &got.rotations, &want.rotations),
            ("depth", &got.depth, &want.depth),
            ("scores", &got.scores, &want.scores),
            ("widths", &got.widths, &want.widths),
        ];
        for (p, (g, w)) in got
            .topview
            .chunks(NUM_VIEWS)
            .zip(want.topview.chunks(NUM_VIEWS))
            .enumerate()
        {
            if let Some(s) = (0..NUM_VIEWS).find(|&s| g[s] != w[s]) {
                panic!(
                    "scene {scene}: topview of point {p} differs from slot {s}: got {:?}, want {:?}",
                    &g[s..(s + 8).min(NUM_VIEWS)],
                    &w[s..(s + 8).min(NUM_VIEWS)]
                );
            }
        }
        for (name, g, w) in fields {
            if let Some(i) = (0..g.len()).find(|&i| g[i] != w[i]) {
                panic!(
                    "scene {scene}: {name} differs at point {} slot {}: got {}, want {}",
                    i / NUM_VIEWS,
                    i % NUM_VIEWS,
                    g[i],
                    w[i]
                );
            }
            assert_eq!(g.len(), w.len());
        }
        assert_eq!(got.vgraspness.len(), want.vgraspness.len());
        let worst = got
            .vgraspness
            .iter()
            .zip(&want.vgraspness)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= 1e-6,
            "scene {scene}: vgraspness differs by {worst}"
        );
    }

    #[test]
    fn graspnet_mini_economic_labels_match_generate_economic() {
        let Some(root) = mini() else { return };
        let scenes = graspnet::list_scenes(&root).unwrap();
        assert_eq!(scenes, vec![0, 1]);
        for s in scenes {
            let (got, ids, total) = graspnet::convert_scene(&root, s, Camera::Kinect).unwrap();
            let want = economic::read_npz(&root.join(format!(
                "economic_grasp_label_300views/scene_{s:04}_labels.npz"
            )))
            .unwrap();
            assert_eq!(
                ids,
                graspnet::read_object_id_list(
                    &root.join(format!("scenes/scene_{s:04}/object_id_list.txt"))
                )
                .unwrap()
            );
            assert!(got.num_points() < total, "pruning removed nothing");
            assert_same(s, &got, &want);
        }
    }

    /// The fixture's slot order is torch.topk's (libstdc++ nth_element + sort), not a stable
    /// sort: ties among equal view graspness are common and a stable order would differ.
    #[test]
    fn graspnet_mini_tie_order_is_torch_topk_not_stable() {
        let Some(root) = mini() else { return };
        let want =
            economic::read_npz(&root.join("economic_grasp_label_300views/scene_0000_labels.npz"))
                .unwrap();
        let (mut tied_points, mut stable_differs) = (0, 0);
        for p in 0..want.num_points() {
            let vg = &want.vgraspness[p * NUM_VIEWS..(p + 1) * NUM_VIEWS];
            let tv = &want.topview[p * NUM_VIEWS..(p + 1) * NUM_VIEWS];
            let mut stable: Vec<u16> = (0..NUM_VIEWS as u16).collect();
            stable.sort_by(|&a, &b| vg[b as usize].total_cmp(&vg[a as usize]));
            let mut d = vg.to_vec();
            d.sort_by(f32::total_cmp);
            d.dedup();
            tied_points += (d.len() < NUM_VIEWS) as usize;
            stable_differs += (stable != tv) as usize;
            let ours: Vec<u16> = economic::stl::topk_all_desc(vg)
                .into_iter()
                .map(|v| v as u16)
                .collect();
            assert_eq!(ours, tv, "point {p}");
        }
        println!("scene 0: {tied_points} points with tied views, stable order differs on {stable_differs}");
        assert!(stable_differs > 0);
    }

    #[test]
    fn graspnet_mini_command_writes_both_formats() {
        let Some(root) = mini() else { return };
        let out = temp_dir("graspnet-cli");
        graspnet::run(graspnet::Args {
            root: root.clone(),
            camera: Camera::Kinect,
            scenes: Some("0..=1".into()),
            out: out.clone(),
            json: true,
        })
        .unwrap();
        for s in [0u32, 1] {
            let want = economic::read_npz(&root.join(format!(
                "economic_grasp_label_300views/scene_{s:04}_labels.npz"
            )))
            .unwrap();
            let npz = economic::read_npz(&out.join(format!("scene_{s:04}_labels.npz"))).unwrap();
            assert_eq!(
                npz,
                want.clone(),
                "npz of scene {s} (bit-exact vgraspness too)"
            );
            let (st, ids) =
                economic::read_safetensors(&out.join(format!("scene_{s:04}.safetensors"))).unwrap();
            assert_eq!(st, want);
            assert_eq!(
                ids,
                graspnet::scene_object_order(&root, s, Camera::Kinect).unwrap()
            );
        }
        std::fs::remove_dir_all(&out).ok();
    }

    #[test]
    fn mat_reads_fixture_and_example_meta() {
        let Some(shared) = shared() else { return };
        let root = shared.join("fixtures/graspnet_mini");
        if root.exists() {
            for (s, ids) in [(0u32, vec![1u32, 6, 18]), (1, vec![52, 1])] {
                let m = graspnet::read_meta(
                    &root.join(format!("scenes/scene_{s:04}/kinect/meta/0000.mat")),
                )
                .unwrap();
                assert_eq!(m.cls_indexes, ids, "scene {s}");
                assert_eq!(m.poses.len(), ids.len());
                assert_eq!(m.factor_depth, 1000.0);
                for p in &m.poses {
                    // Rotation part is orthonormal.
                    for i in 0..3 {
                        let n: f32 = (0..3).map(|j| p[i][j] * p[i][j]).sum();
                        assert!((n - 1.0).abs() < 1e-4, "scene {s}: pose rows {p:?}");
                    }
                }
            }
        } else {
            println!("skipped: {} not found", root.display());
        }
        let ex = shared.join("data/graspnet_example/meta.mat");
        if !ex.exists() {
            println!("skipped: {} not found", ex.display());
            return;
        }
        let f = mat::load(&ex).unwrap();
        assert_eq!(f.get("poses").unwrap().dims, vec![3, 4, 9]);
        let m = graspnet::read_meta(&ex).unwrap();
        assert_eq!(m.cls_indexes, vec![1, 3, 6, 9, 23, 27, 52, 62, 39]);
        assert_eq!(m.factor_depth, 1000.0);
        let k = m.intrinsic;
        let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
        assert!(
            close(k[0][0], 631.54864502) && close(k[1][1], 631.20751953),
            "{k:?}"
        );
        assert!(
            close(k[0][2], 638.43517329) && close(k[1][2], 366.49904066),
            "{k:?}"
        );
        assert_eq!((k[2][0], k[2][1], k[2][2], k[0][1]), (0.0, 0.0, 1.0, 0.0));
        // Objects sit in front of the camera, 0.3–1.2 m away.
        for p in &m.poses {
            assert!(p[2][3] > 0.3 && p[2][3] < 1.2, "{p:?}");
        }
    }

    /// A small made-up scene: two objects, two 8×6 frames.
    fn made_up_scene() -> (GraspNetScene, Vec<(u32, DenseLabels)>, Vec<Vec<bool>>) {
        let ids = vec![3u32, 41];
        let (w, h) = (8u32, 6u32);
        let cam_k = [[631.5, 0.0, 3.5], [0.0, 631.2, 2.5], [0.0, 0.0, 1.0]];
        let pose = |k: usize| -> [[f64; 4]; 4] {
            let a = 0.1 * k as f64;
            [
                [a.cos(), -a.sin(), 0.0, 0.01 * k as f64],
                [a.sin(), a.cos(), 0.0, -0.02],
                [0.0, 0.0, 1.0, 0.003],
                [0.0, 0.0, 0.0, 1.0],
            ]
        };
        let frames: Vec<Frame> = (0..2)
            .map(|k| {
                let obj = |i: usize| -> [[f64; 4]; 4] {
                    let mut m = pose(k + 3 * i);
                    m[2][3] = 0.6 + 0.05 * i as f64;
                    m
                };
                Frame {
                    width: w,
                    height: h,
                    depth: (0..w * h)
                        .map(|i| {
                            if i % 7 == 0 {
                                0
                            } else {
                                600 + (i * 13 + k as u32) as u16
                            }
                        })
                        .collect(),
                    label: (0..w * h)
                        .map(|i| [0u8, 4, 42][(i as usize + k) % 3])
                        .collect(),
                    meta: Meta {
                        cls_indexes: ids.iter().map(|i| i + 1).collect(),
                        poses: (0..2)
                            .map(|i| {
                                let m = obj(i);
                                std::array::from_fn(|r| std::array::from_fn(|c| m[r][c] as f32))
                            })
                            .collect(),
                        intrinsic: cam_k,
                        factor_depth: 1000.0,
                    },
                    annotation: (0..2)
                        .map(|i| ObjectPose::from_matrix(ids[i], &obj(i)))
                        .collect(),
                }
            })
            .collect();
        let scene = GraspNetScene {
            scene_id: 7,
            camera: Camera::Realsense,
            object_ids: ids.clone(),
            cam_k,
            camera_poses: (0..2).map(pose).collect(),
            cam0_wrt_table: pose(5),
            frames,
        };
        let mut seed = 12345u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut labels = Vec::new();
        let mut cols = Vec::new();
        for (i, &id) in ids.iter().enumerate() {
            let np = 3 + i;
            let mut l = DenseLabels::default();
            for p in 0..np {
                l.points.push([0.01 * p as f32, -0.02, 0.005 * i as f32]);
            }
            let mut c = Vec::new();
            for _ in 0..np * GRASPS_PER_POINT {
                let r = next();
                l.scores.push(if r % 3 == 0 {
                    -1.0
                } else {
                    ((1 + (r >> 8) % 10) as f64 / 10.0) as f32
                });
                l.widths.push(((r >> 20) % 140) as f32 / 1000.0);
                c.push((r >> 40) % 5 == 0);
            }
            labels.push((id, l));
            cols.push(c);
        }
        (scene, labels, cols)
    }

    #[test]
    fn layout_round_trip_of_a_made_up_scene() {
        let (scene, labels, cols) = made_up_scene();
        let root = temp_dir("graspnet-layout");
        graspnet::write_scene(&root, &scene).unwrap();
        for (id, l) in &labels {
            graspnet::write_object_labels(&root, *id, l).unwrap();
        }
        let refs: Vec<(usize, &[bool])> = labels
            .iter()
            .zip(&cols)
            .map(|((_, l), c)| (l.num_points(), c.as_slice()))
            .collect();
        graspnet::write_scene_collision(&root, scene.scene_id, &refs).unwrap();

        let back = graspnet::read_scene(&root, scene.scene_id, scene.camera).unwrap();
        assert_eq!(back, scene);
        for (id, l) in &labels {
            assert_eq!(&graspnet::read_object_labels(&root, *id).unwrap(), l);
        }
        assert_eq!(
            graspnet::read_scene_collision(&root, scene.scene_id).unwrap(),
            cols
        );

        // Economic labels through the files equal those of the structs in memory.
        let mem: Vec<(&DenseLabels, &SceneCollisionRef)> = labels
            .iter()
            .zip(&cols)
            .map(|((_, l), c)| (l, c.as_slice()))
            .collect();
        let want = economic::economic_labels(&mem).unwrap();
        let (got, ids, _) = graspnet::convert_scene(&root, scene.scene_id, scene.camera).unwrap();
        assert_eq!(ids, scene.object_ids);
        assert_eq!(got, want);
        assert!(want.num_points() > 0);
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn missing_or_broken_files_are_errors() {
        let root = temp_dir("graspnet-broken");
        assert!(graspnet::read_scene(&root, 0, Camera::Kinect).is_err());
        assert!(graspnet::read_object_labels(&root, 0).is_err());
        std::fs::create_dir_all(root.join("grasp_label")).unwrap();
        std::fs::write(root.join("grasp_label/000_labels.npz"), b"not a zip").unwrap();
        assert!(graspnet::read_object_labels(&root, 0).is_err());
        assert!(graspnet::read_meta(Path::new("/nonexistent/meta.mat")).is_err());
        std::fs::remove_dir_all(&root).ok();
    }
}

mod dense_labels {
    //! Dense labels, scene collision and the lazy economic path (dense.rs) against the
    //! brute-force reference (full scene-collision table, then E1's economic functions).
    use econgrasp_exporter::dense::{self, DenseParams, LabelObject, Placed, SceneCollider};
    use econgrasp_exporter::economic;
    use econgrasp_exporter::labels::{DenseLabels, EconomicLabels};
    use econgrasp_exporter::mesh::{Object, ObjectSet};
    use econgrasp_exporter::scene::{Scene, SceneConfig};
    use parry3d::math::{Pose, Vector};

    fn small_set() -> ObjectSet {
        let mut set = ObjectSet::default();
        set.push(
            Object::new(
                "box",
                econgrasp_exporter::mesh::procedural::cuboid(0.05, 0.04, 0.06),
            )
            .unwrap(),
        );
        set.push(
            Object::new(
                "cyl",
                econgrasp_exporter::mesh::procedural::cylinder(0.025, 0.08, 24),
            )
            .unwrap(),
        );
        set.push(
            Object::new(
                "box2",
                econgrasp_exporter::mesh::procedural::cuboid(0.03, 0.06, 0.04),
            )
            .unwrap(),
        );
        set
    }

    fn label(o: &Object) -> DenseLabels {
        let obj = LabelObject::new(&o.mesh).unwrap();
        let pts = dense::sample_points(&o.mesh, 0.02, 1);
        dense::dense_labels_at(&obj, pts, &indicatif::ProgressBar::hidden())
    }

    /// Objects pushed close together so that many label grasps collide with neighbours.
    fn crowded(set: &ObjectSet) -> Vec<Pose> {
        let z = |i: usize| {
            let (lo, _) = set[i].mesh.aabb();
            -lo[2]
        };
        vec![
            Pose::from_translation(Vector::new(0.0, 0.0, z(0))),
            Pose::from_translation(Vector::new(0.052, 0.0, z(1))),
            Pose::from_translation(Vector::new(-0.045, 0.01, z(2))),
        ]
    }

    #[test]
    fn lazy_economic_labels_equal_brute_force() {
        let set = small_set();
        let labels: Vec<DenseLabels> = set.objects.iter().map(label).collect();
        let geo: Vec<LabelObject> = set
            .objects
            .iter()
            .map(|o| LabelObject::new(&o.mesh).unwrap())
            .collect();
        let poses = crowded(&set);
        let placed: Vec<Placed> = geo
            .iter()
            .zip(&poses)
            .map(|(g, p)| Placed {
                object: g,
                pose: *p,
            })
            .collect();
        let sc = SceneCollider::new(&placed);
        // Brute force.
        let full: Vec<Vec<bool>> = (0..3).map(|i| sc.dense_collision(i, &labels[i])).collect();
        let pairs: Vec<(&DenseLabels, &economic::SceneCollisionRef)> = labels
            .iter()
            .zip(&full)
            .map(|(l, c)| (l, c.as_slice()))
            .collect();
        let want = economic::economic_labels(&pairs).unwrap();
        // Lazy.
        let mut got = EconomicLabels::default();
        let mut tested = 0;
        let mut positive = 0;
        let mut colliding = 0;
        for i in 0..3 {
            let lazy = sc.lazy_object(i, &labels[i]);
            economic::push_object(&mut got, &labels[i].points, i as u8, &lazy.per_point);
            assert_eq!(
                lazy.graspness,
                economic::label_point_graspness(&labels[i], &full[i]).unwrap()
            );
            tested += lazy.tested;
            positive += labels[i].scores.iter().filter(|&&m| m > 0.0).count() as u64;
            colliding += full[i].iter().filter(|&&c| c).count() as u64;
        }
        eprintln!(
            "economic points {} of {}; collision tests lazy {tested} vs dense {positive}; colliding {colliding}",
            got.num_points(),
            labels.iter().map(|l| l.num_points()).sum::<usize>()
        );
        assert!(colliding > 100, "the scene should be crowded");
        assert!(want.num_points() > 0);
        assert!(tested < positive);
        assert_eq!(got, want);
    }

    #[test]
    fn generated_scene_lazy_equals_brute_force() {
        let set = small_set();
        let cfg = SceneConfig {
            num_objects: (3, 3),
            ..Default::default()
        };
        let scene = Scene::generate(&set, &[0, 1, 2], &cfg, 5).unwrap();
        let labels: Vec<DenseLabels> = scene
            .objects
            .iter()
            .map(|o| label(&set[o.object]))
            .collect();
        let geo: Vec<LabelObject> = scene
            .objects
            .iter()
            .map(|o| LabelObject::new(&set[o.object].mesh).unwrap())
            .collect();
        let placed: Vec<Placed> = geo
            .iter()
            .zip(&scene.objects)
            .map(|(g, o)| Placed {
                object: g,
                pose: o.pose,
            })
            .collect();
        let sc = SceneCollider::new(&placed);
        let full: Vec<Vec<bool>> = (0..labels.len())
            .map(|i| sc.dense_collision(i, &labels[i]))
            .collect();
        let pairs: Vec<(&DenseLabels, &economic::SceneCollisionRef)> = labels
            .iter()
            .zip(&full)
            .map(|(l, c)| (l, c.as_slice()))
            .collect();
        let want = economic::economic_labels(&pairs).unwrap();
        let mut got = EconomicLabels::default();
        for (i, l) in labels.iter().enumerate() {
            let lazy = sc.lazy_object(i, l);
            economic::push_object(&mut got, &l.points, i as u8, &lazy.per_point);
        }
        // Resting on the table: grasps from below collide.
        assert!(full.iter().flatten().any(|&c| c));
        assert_eq!(got, want);
    }

    #[test]
    fn dense_labels_cache_round_trip() {
        let set = small_set();
        let dir =
            std::env::temp_dir().join(format!("econgrasp-dense-cache-{}", std::process::id()));
        let p = DenseParams {
            spacing: 0.03,
            seed: 2,
        };
        let a = dense::dense_labels(&set[0].mesh, &p, Some(&dir), false, "box").unwrap();
        let files: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(files.len(), 1);
        let b = dense::dense_labels(&set[0].mesh, &p, Some(&dir), false, "box").unwrap();
        assert_eq!(a, b);
        assert!(
            a.scores.contains(&0.1),
            "a box has grasps at the lowest μ class"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn synth_and_labels_commands() {
        let out = std::env::temp_dir().join(format!("econgrasp-synth-{}", std::process::id()));
        let exe = env!("CARGO_BIN_EXE_exporter");
        let st = std::process::Command::new(exe)
            .args([
                "synth",
                "--procedural",
                "3",
                "--scenes",
                "1",
                "--views",
                "2",
                "--spacing",
                "0.03",
            ])
            .args([
                "--downscale",
                "8",
                "--dense",
                "--graspnet",
                "--quiet",
                "--json",
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let s: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
        assert_eq!(s["frames"], 2);
        // The GraspNet layout reads back to the same frames and economic labels.
        let gn = out.join("graspnet");
        let scene = econgrasp_exporter::graspnet::read_scene(
            &gn,
            0,
            econgrasp_exporter::graspnet::Camera::Kinect,
        )
        .unwrap();
        let f0 = econgrasp_exporter::dataset::TensorFile::open(
            &out.join("scenes/scene_0000/frames/0000.safetensors"),
        )
        .unwrap();
        assert_eq!(scene.frames[0].depth, f0.u16("depth").unwrap().1);
        let (ours, _) =
            economic::read_safetensors(&out.join("scenes/scene_0000/economic.safetensors"))
                .unwrap();
        let theirs =
            economic::read_npz(&gn.join("economic_grasp_label_300views/scene_0000_labels.npz"))
                .unwrap();
        assert_eq!(ours, theirs);
        let st = std::process::Command::new(exe)
            .args(["labels", "--json", "--dense", "--data"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let r: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
        assert!(r["economic_bytes"].as_u64().unwrap() > 0);
        assert!(r["dense_bytes"].as_u64().unwrap() > r["economic_bytes"].as_u64().unwrap());
        // `show` reads our own format: the picture has the frame's size, the points drawn are
        // the cloud points with graspness > 0, and a view that is not there is an error.
        let (img, note) =
            econgrasp_exporter::show::picture_of_synth_frame(&out, 0, 1).expect("synth frame");
        let (shape, _) = econgrasp_exporter::dataset::TensorFile::open(
            &out.join("scenes/scene_0000/frames/0001.safetensors"),
        )
        .unwrap()
        .u16("depth")
        .unwrap();
        assert_eq!(
            [img.height as usize, img.width as usize],
            [shape[0], shape[1]]
        );
        assert!(note.contains("cloud points"), "{note}");
        assert!(econgrasp_exporter::show::picture_of_synth_frame(&out, 0, 9).is_err());
        let png = out.join("show.png");
        let st = std::process::Command::new(exe)
            .args(["show", "--scene", "0", "--view", "1", "--data"])
            .arg(&out)
            .arg("--out")
            .arg(&png)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        assert!(std::fs::metadata(&png).unwrap().len() > 100);
        std::fs::remove_dir_all(&out).ok();
    }
}

/// `exporter eval` on `exporter synth` datasets built in the test: frames, meshes, label grasps.
mod eval_synth {
    use econgrasp_exporter::mesh::procedural::cuboid;
    use std::path::{Path, PathBuf};
    use std::process::Command;

    pub(super) fn exe() -> &'static str {
        env!("CARGO_BIN_EXE_exporter")
    }

    /// Runs the exporter with `args`, asserts that it fails, and returns its stderr.
    pub(super) fn refused<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> String {
        let o = Command::new(exe()).args(args).output().unwrap();
        assert!(!o.status.success(), "{:?} succeeded", o);
        String::from_utf8_lossy(&o.stderr).into_owned()
    }

    pub(super) fn temp(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("econgrasp-evalsynth-{tag}-{}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// One procedural scene, 2 views, 160×90 pixels, labels at 3 cm spacing.
    pub(super) fn synth(out: &Path, extra: &[&str]) {
        let o = Command::new(exe())
            .args([
                "synth",
                "--scenes",
                "1",
                "--views",
                "2",
                "--spacing",
                "0.03",
            ])
            .args(["--downscale", "4", "--quiet", "--out"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }

    fn eval(data: &Path, extra: &[&str]) -> std::process::Output {
        Command::new(exe())
            .args(["eval", "--json", "--data"])
            .arg(data)
            .args(extra)
            .output()
            .unwrap()
    }

    fn row(o: &std::process::Output) -> serde_json::Value {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        j["rows"][0].clone()
    }

    /// Procedural objects: every frame is read (cloud inside the workspace, poses, meshes from
    /// the generator), the economic label grasps score high (not 100: the ×1.2 width decode
    /// can touch neighbours, and the protocol's voxelised models differ from the label meshes),
    /// and the antipodal baseline and --views-per-scene run on the same frames.
    /// The random-shape families (`--families`): built, labelled, and rebuilt by name for the
    /// evaluation; an unknown family is named in the error.
    #[test]
    fn polytope_and_prism_objects_are_labelled_and_evaluated() {
        let d = temp("families");
        synth(&d, &["--procedural", "2", "--families", "polytope,prism"]);
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("dataset.json")).unwrap())
                .unwrap();
        let names: Vec<&str> = info["objects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o["name"].as_str().unwrap())
            .collect();
        assert!(names
            .iter()
            .all(|n| n.starts_with("polytope_") || n.starts_with("prism_")));
        let r = row(&eval(&d, &["--baseline", "labels"]));
        assert_eq!(r["frames"], 2);
        assert!(r["ap"].as_f64().unwrap() > 0.0, "{r}");
        let x = d.join("x");
        let e = refused(&[
            "synth",
            "--procedural",
            "1",
            "--families",
            "blob",
            "--out",
            x.to_str().unwrap(),
        ]);
        assert!(e.contains("unknown family `blob`"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn labels_score_high_on_a_tiny_synth_dataset() {
        let d = temp("labels");
        synth(&d, &["--procedural", "3"]);
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("dataset.json")).unwrap())
                .unwrap();
        let o0 = &info["objects"][0];
        assert!(o0["path"].is_null() && o0["mesh_hash"].as_str().unwrap().len() == 16);
        let r = row(&eval(&d, &["--baseline", "labels"]));
        assert_eq!(r["frames"], 2);
        assert_eq!(r["split"], "train");
        let ap = r["ap"].as_f64().unwrap();
        assert!(ap > 50.0 && ap <= 100.0, "label AP {ap}");
        assert_eq!(r["failures"], 0);
        let r = row(&eval(
            &d,
            &["--baseline", "antipodal", "--views-per-scene", "1"],
        ));
        assert_eq!(r["frames"], 1);
        assert!(r["ap"].as_f64().unwrap() >= 0.0);
        // The split a dataset does not have is named in the error.
        let o = eval(&d, &["--baseline", "labels", "--split", "novel"]);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("no split `test_novel`"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    /// A mesh file object: found through the path recorded in dataset.json, then, once moved,
    /// through `--objects`; gone, a clear error naming it; replaced by another mesh of the same
    /// name, a hash error.
    #[test]
    fn meshes_are_found_or_the_error_says_which() {
        let d = temp("mesh");
        let objs = d.join("objs");
        std::fs::create_dir_all(&objs).unwrap();
        let crate_a = cuboid(0.05, 0.04, 0.06);
        std::fs::write(objs.join("crate_a.obj"), crate_a.to_obj_string()).unwrap();
        let data = d.join("data");
        synth(&data, &["--objects", objs.to_str().unwrap()]);
        let ok = |extra: &[&str]| {
            let mut args = vec!["--baseline", "labels"];
            args.extend_from_slice(extra);
            row(&eval(&data, &args))
        };
        assert_eq!(ok(&[])["frames"], 2);
        let moved = d.join("moved");
        std::fs::create_dir_all(moved.join("sub")).unwrap();
        std::fs::rename(objs.join("crate_a.obj"), moved.join("sub/crate_a.obj")).unwrap();
        assert_eq!(ok(&["--objects", moved.to_str().unwrap()])["frames"], 2);
        let o = eval(
            &data,
            &["--baseline", "labels", "--objects", objs.to_str().unwrap()],
        );
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains("mesh of object `crate_a`") && e.contains("--objects"),
            "{e}"
        );
        std::fs::write(
            moved.join("sub/crate_a.obj"),
            cuboid(0.05, 0.04, 0.07).to_obj_string(),
        )
        .unwrap();
        let o = eval(
            &data,
            &["--baseline", "labels", "--objects", moved.to_str().unwrap()],
        );
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("not the one the dataset was built with"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }
}

/// `exporter train` and `exporter export` on a tiny dataset built in the test: the loss falls, a
/// stopped and resumed run ends where an uninterrupted one ends, and the exported files load in
/// the runtime and detect.
mod train_synth {
    use super::eval_synth::{exe, refused, synth, temp};
    use econgrasp_exporter::dataset::TensorFile;
    use econgrasp_runtime::engine::{Capacities, DetectOptions, Engine};
    use econgrasp_runtime::model_format::Model;
    use std::path::{Path, PathBuf};
    use std::process::{Command, Output};
    use std::sync::OnceLock;

    /// Two frames of one procedural scene (built once for the module's tests).
    fn data() -> &'static Path {
        static D: OnceLock<PathBuf> = OnceLock::new();
        D.get_or_init(|| {
            let d = temp("train-data");
            synth(&d, &["--procedural", "3"]);
            d
        })
    }

    fn run(args: &[&str]) -> Output {
        let o = Command::new(exe()).args(args).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        o
    }

    fn train(out: &Path, extra: &[&str]) {
        let mut a = vec!["train", "--quiet", "--batch", "2", "--data"];
        a.push(data().to_str().unwrap());
        a.push("--out");
        a.push(out.to_str().unwrap());
        a.extend_from_slice(extra);
        run(&a);
    }

    fn losses(run: &Path) -> Vec<f64> {
        std::fs::read_to_string(run.join("log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]
                    .as_f64()
                    .unwrap()
            })
            .collect()
    }

    /// Every tensor of a checkpoint, by name, as bytes.
    fn tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
        let f = TensorFile::open(path).unwrap();
        let mut names = f.names();
        names.sort();
        names
            .into_iter()
            .map(|n| {
                let b = f.raw(&n, safetensors::Dtype::F32).unwrap().1.to_vec();
                (n, b)
            })
            .collect()
    }

    #[test]
    fn a_few_steps_lower_the_loss() {
        let r = temp("train-loss");
        train(&r, &["--epochs", "14"]);
        let l = losses(&r);
        assert_eq!(l.len(), 14, "one step per epoch of 2 frames");
        let tail = l[l.len() - 3..].iter().sum::<f64>() / 3.0;
        assert!(tail < 0.7 * l[0], "loss {:.3} -> {tail:.3}: {l:?}", l[0]);
        assert!(r.join("loss.png").exists());
        std::fs::remove_dir_all(&r).ok();
    }

    #[test]
    fn resumed_run_ends_where_an_uninterrupted_one_ends() {
        let (a, b) = (temp("train-resume-a"), temp("train-resume-b"));
        train(&a, &["--epochs", "5", "--max-steps", "2"]);
        assert_eq!(losses(&a).len(), 2);
        train(&a, &["--epochs", "5", "--resume"]);
        train(&b, &["--epochs", "5"]);
        assert_eq!(losses(&a), losses(&b), "the logged losses differ");
        let ck = "last.ckpt.safetensors";
        let (ta, tb) = (tensors(&a.join(ck)), tensors(&b.join(ck)));
        assert_eq!(ta.len(), tb.len());
        for ((na, xa), (nb, xb)) in ta.iter().zip(&tb) {
            assert_eq!(na, nb);
            assert!(
                xa == xb,
                "{na} differs between the resumed and the uninterrupted run"
            );
        }
        // A checkpoint of another run is refused on resume.
        let e = refused(&[
            "train",
            "--quiet",
            "--batch",
            "2",
            "--seed",
            "9",
            "--resume",
            "--data",
            data().to_str().unwrap(),
            "--out",
            a.to_str().unwrap(),
        ]);
        assert!(e.contains("another run"), "{e}");
        std::fs::remove_dir_all(&a).ok();
        std::fs::remove_dir_all(&b).ok();
    }

    /// `--init`: a fine-tuning run starts from another run's weights (its first loss is that
    /// run's level, not a fresh initialisation's) and records where they came from, up to the
    /// exported model file.
    #[test]
    fn init_starts_from_a_checkpoint_and_records_it() {
        let (a, b) = (temp("train-init-a"), temp("train-init-b"));
        train(&a, &["--epochs", "14"]);
        let ck = a.join("last.ckpt.safetensors");
        train(
            &b,
            &[
                "--epochs",
                "1",
                "--seed",
                "3",
                "--init",
                ck.to_str().unwrap(),
            ],
        );
        let (la, lb) = (losses(&a), losses(&b));
        assert!(
            lb[0] < 0.7 * la[0],
            "fine-tuning starts at {} vs {}",
            lb[0],
            la[0]
        );
        let m = b.join("m.safetensors");
        let ckb = b.join("last.ckpt.safetensors");
        run(&[
            "export",
            "--ckpt",
            ckb.to_str().unwrap(),
            "--out",
            m.to_str().unwrap(),
        ]);
        let model = Model::load(&m).unwrap();
        let t = model.config().training.as_ref().unwrap();
        assert_eq!(t["steps"], 1);
        assert_eq!(t["init"]["steps"], 14);
        assert_eq!(t["init"]["checkpoint"], ck.to_str().unwrap());
        // From the exported f32 file instead of a checkpoint (BatchNorms unfolded), on two
        // --data folders (here the same one twice: 4 frames, 2 steps an epoch).
        let c = temp("train-init-c");
        let mut args = vec!["--epochs", "1", "--data", data().to_str().unwrap()];
        args.extend_from_slice(&["--init", m.to_str().unwrap()]);
        train(&c, &args);
        let lc = losses(&c);
        assert_eq!(lc.len(), 2);
        assert!(
            lc[0] < 0.7 * la[0],
            "from the file starts at {} vs {}",
            lc[0],
            la[0]
        );
        let m8 = b.join("m8.safetensors");
        let (ckb_s, m8_s) = (ckb.to_str().unwrap(), m8.to_str().unwrap());
        run(&["export", "--int8", "--ckpt", ckb_s, "--out", m8_s]);
        let e = refused(&[
            "train",
            "--quiet",
            "--data",
            data().to_str().unwrap(),
            "--init",
            m8_s,
            "--out",
            c.to_str().unwrap(),
        ]);
        assert!(e.contains("start from the f32 export"), "{e}");
        for d in [a, b, c] {
            std::fs::remove_dir_all(d).ok();
        }
    }

    #[test]
    fn exported_models_load_and_detect() {
        let r = temp("train-export");
        train(&r, &["--epochs", "2"]);
        let ck = r.join("last.ckpt.safetensors");
        for (name, int8) in [("m.f32.safetensors", false), ("m.int8.safetensors", true)] {
            let out = r.join(name);
            let mut a = vec!["export", "--json", "--ckpt", ck.to_str().unwrap()];
            a.extend_from_slice(&["--out", out.to_str().unwrap()]);
            if int8 {
                a.push("--int8");
            }
            let o = run(&a);
            let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            assert_eq!(j["steps"], 2);
            let model = Model::load(&out).unwrap();
            assert_eq!(
                model.arch(),
                &econgrasp_runtime::model_format::ArchConfig::edge()
            );
            let opts = DetectOptions {
                all_seeds: true,
                ..DetectOptions::default()
            };
            let mut e = Engine::new(&model, Capacities::for_model(&model), opts).unwrap();
            let cloud: Vec<[f32; 3]> = (0..3000)
                .map(|i| {
                    let t = i as f32 * 0.618;
                    [0.1 * t.cos(), 0.1 * t.sin(), 0.6 + 0.02 * (t * 3.0).sin()]
                })
                .collect();
            let g = e.detect(&cloud).unwrap();
            assert!(!g.is_empty() && g.iter().all(|g| g.score.is_finite()));
        }
        // --seeds: the same network on another seed count; out of range is refused.
        let s64 = r.join("m.s64.safetensors");
        let (ck_s, s64_s) = (ck.to_str().unwrap(), s64.to_str().unwrap());
        run(&["export", "--ckpt", ck_s, "--out", s64_s, "--seeds", "64"]);
        let mut arch = Model::load(&s64).unwrap().arch().clone();
        assert_eq!(arch.num_seeds, 64);
        arch.num_seeds = econgrasp_runtime::model_format::ArchConfig::edge().num_seeds;
        assert_eq!(arch, econgrasp_runtime::model_format::ArchConfig::edge());
        let e = refused(&["export", "--ckpt", ck_s, "--out", s64_s, "--seeds", "0"]);
        assert!(e.contains("--seeds 0: must be in 1..=10000"), "{e}");
        // A file that is not a checkpoint is refused with the reason.
        let (f32_s, x) = (r.join("m.f32.safetensors"), r.join("x.safetensors"));
        let e = refused(&[
            "export",
            "--ckpt",
            f32_s.to_str().unwrap(),
            "--out",
            x.to_str().unwrap(),
        ]);
        assert!(e.contains("not an econgrasp training checkpoint"), "{e}");
        std::fs::remove_dir_all(&r).ok();
    }
}

/// `exporter import` on a real `torch.save` file in the released checkpoints' layout
/// (shared/fixtures/eg_checkpoint_golden, README there): the imported model against the
/// MinkowskiEngine and EconomicGrasp golden fixtures, and every way a checkpoint can be wrong.
mod import {
    use econgrasp_exporter::import::{import, layers_from, read_state_dict, Args};
    use econgrasp_runtime::backbone::{Backbone, BackboneWorkspace, STAGES};
    use econgrasp_runtime::golden;
    use econgrasp_runtime::kernels::Weights;
    use econgrasp_runtime::model_format::state_dict::StateDict;
    use econgrasp_runtime::model_format::{layer_spec, layers, ArchConfig, Model, WeightSource};
    use safetensors::SafeTensors;
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};

    fn fixtures() -> Option<PathBuf> {
        let p =
            PathBuf::from(std::env::var("ECONGRASP_SHARED").unwrap_or_else(|_| {
                concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").to_string()
            }));
        let d = p.join("fixtures");
        if d.join("eg_checkpoint_golden").exists() {
            Some(d)
        } else {
            println!(
                "skipped: {} not found",
                d.join("eg_checkpoint_golden").display()
            );
            None
        }
    }

    fn checkpoint(f: &Path) -> PathBuf {
        f.join("eg_checkpoint_golden/economicgrasp_golden.tar")
    }

    fn out_dir(tag: &str) -> PathBuf {
        let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("import-{tag}"));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn args(ckpt: PathBuf, out: PathBuf, int8: bool) -> Args {
        Args {
            checkpoint: ckpt,
            out,
            int8,
            camera: None,
            json: false,
        }
    }

    fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
        let t = st.tensor(name).unwrap();
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn i32s(st: &SafeTensors, name: &str) -> Vec<i32> {
        let t = st.tensor(name).unwrap();
        t.data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn coords3(v: &[i32]) -> Vec<[i32; 3]> {
        v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    fn golden_json(bytes: &[u8]) -> String {
        let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
        meta.metadata().as_ref().unwrap()["golden"].clone()
    }

    /// Max |a − b| relative to max |b|.
    fn rel_err(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// The imported model's backbone on the fixture's voxels: every stage's features at the
    /// fixture's sample rows (relative max error per stage), and the graspable logits at the
    /// rows of `graspable.safetensors`.
    fn stage_errors(f: &Path, model: &Model) -> (Vec<(&'static str, f32)>, f32) {
        let bytes = std::fs::read(f.join("me_tdunet_golden.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let cfg = ArchConfig::paper();
        let backbone = Backbone::new(&cfg, &mut &*model).unwrap();
        let input = coords3(&i32s(&st, "input.coords"));
        let mut ws = BackboneWorkspace::new(&cfg, input.len());
        backbone.forward(&mut ws, &input).unwrap();
        let row_of = |stage: &str| -> (Vec<usize>, usize) {
            let (coords, feats) = ws.stage(stage).unwrap();
            let ours: HashMap<[i32; 3], usize> =
                coords.iter().enumerate().map(|(i, &c)| (c, i)).collect();
            let me = coords3(&i32s(&st, &format!("{stage}.coords")));
            (
                me.iter().map(|c| ours[c]).collect(),
                feats.len() / coords.len(),
            )
        };
        let mut errs = Vec::new();
        for stage in STAGES {
            let (rows, c) = row_of(stage);
            let feats = ws.stage(stage).unwrap().1;
            let sample = i32s(&st, &format!("{stage}.sample_index"));
            let ours: Vec<f32> = sample
                .iter()
                .flat_map(|&s| feats[rows[s as usize] * c..(rows[s as usize] + 1) * c].to_vec())
                .collect();
            errs.push((
                stage,
                rel_err(&ours, &f32s(&st, &format!("{stage}.sample_feats"))),
            ));
        }
        // Graspable logits: final features times the imported 1×1 layer.
        let g = std::fs::read(f.join("eg_checkpoint_golden/graspable.safetensors")).unwrap();
        let gs = SafeTensors::deserialize(&g).unwrap();
        let spec = layer_spec(&cfg, "graspable.conv_graspable");
        let (w, b) = match (&*model).layer(&spec).unwrap() {
            (Weights::F32(w), b) => (w, b),
            (Weights::I8 { q, scale }, b) => {
                let co = spec.cout;
                let w = q
                    .iter()
                    .enumerate()
                    .map(|(j, &q)| q as f32 * scale[j % co])
                    .collect();
                (w, b)
            }
        };
        let (rows, c) = row_of("final");
        let feats = ws.stage("final").unwrap().1;
        let logits: Vec<f32> = i32s(&gs, "sample_index")
            .iter()
            .flat_map(|&s| {
                let x = &feats[rows[s as usize] * c..(rows[s as usize] + 1) * c];
                (0..spec.cout)
                    .map(|o| b[o] + (0..c).map(|i| x[i] * w[i * spec.cout + o]).sum::<f32>())
                    .collect::<Vec<_>>()
            })
            .collect();
        (errs, rel_err(&logits, &f32s(&gs, "logits")))
    }

    #[test]
    fn imported_f32_model_reproduces_the_golden_fixtures() {
        let Some(f) = fixtures() else { return };
        let d = out_dir("f32");
        let out = d.join("eg.f32.safetensors");
        let rep = import(&args(checkpoint(&f), out.clone(), false)).unwrap();
        assert_eq!(rep.trainable_parameters, 15_750_238);
        let model = Model::load(&out).unwrap();
        assert_eq!(
            model.config().training.as_ref().unwrap()["kind"],
            "imported"
        );

        // The heads' layers are exactly the weights with which the runtime's heads reproduce
        // EconomicGrasp (runtime tests, `heads_golden`), read through the same mapping.
        let heads = std::fs::read(f.join("eg_heads_golden.safetensors")).unwrap();
        let mut want = golden::state_dict(&golden_json(&heads), "");
        let cfg = ArchConfig::paper();
        let mut checked = 0;
        for spec in layers(&cfg) {
            let n = &spec.name;
            if n.starts_with("backbone.") || n.starts_with("graspable.") {
                continue;
            }
            let (Weights::F32(a), ab) = (&model).layer(&spec).unwrap() else {
                panic!()
            };
            let (Weights::F32(b), bb) = want.layer(&spec).unwrap() else {
                panic!()
            };
            assert!(rel_err(&a, &b) < 1e-6 && rel_err(&ab, &bb) < 1e-6, "{n}");
            checked += 1;
        }
        assert_eq!(checked, 24);

        // The backbone against MinkowskiEngine at every stage, and the graspable logits.
        let (errs, logits) = stage_errors(&f, &model);
        for (stage, e) in &errs {
            println!("{stage:>8}: relative max error {e:.2e}");
            assert!(*e <= 1e-4, "{stage}: {e}");
        }
        println!("graspable logits: relative max error {logits:.2e}");
        assert!(logits <= 1e-4, "graspable logits: {logits}");
        std::fs::remove_dir_all(&d).ok();
    }

    /// The int8 import against the fixture (`--nocapture` prints the error per stage).
    #[test]
    fn imported_int8_model_error_per_stage() {
        let Some(f) = fixtures() else { return };
        let d = out_dir("int8");
        let out = d.join("eg.int8.safetensors");
        import(&args(checkpoint(&f), out.clone(), true)).unwrap();
        let model = Model::load(&out).unwrap();
        let (errs, logits) = stage_errors(&f, &model);
        println!("int8 import vs MinkowskiEngine (relative max error):");
        for (stage, e) in &errs {
            println!("  {stage:>8}: {e:.2e}");
            assert!(*e < 0.1, "{stage}: {e}");
        }
        println!("  graspable logits: {logits:.2e}");
        std::fs::remove_dir_all(&d).ok();
    }

    /// A complete state dict of the paper's network from the fixtures' formulas.
    fn formula_state_dict(f: &Path) -> StateDict {
        let me = std::fs::read(f.join("me_tdunet_golden.safetensors")).unwrap();
        let eg = std::fs::read(f.join("eg_heads_golden.safetensors")).unwrap();
        let mut sd = golden::state_dict(&golden_json(&me), "backbone.");
        for (k, (shape, v)) in golden::build_all(&golden_json(&eg)) {
            sd.insert(&format!("module.{k}"), shape, v).unwrap();
        }
        sd.insert(
            "graspable.conv_graspable.weight",
            vec![3, 512, 1],
            vec![0.01; 1536],
        )
        .unwrap();
        sd.insert("graspable.conv_graspable.bias", vec![3], vec![0.0; 3])
            .unwrap();
        sd
    }

    #[test]
    fn wrong_state_dicts_are_refused_naming_the_tensor() {
        let Some(f) = fixtures() else { return };
        let cfg = ArchConfig::paper();
        // Complete (half of it under DataParallel's `module.` prefix): accepted.
        assert!(layers_from(&mut formula_state_dict(&f), &cfg).is_ok());
        let err = |sd: &mut StateDict| format!("{:#}", layers_from(sd, &cfg).unwrap_err());

        let mut sd = formula_state_dict(&f);
        sd.remove("view.conv2.bias");
        let e = err(&mut sd);
        assert!(
            e.contains("view.conv2.bias") && e.contains("missing"),
            "{e}"
        );

        let mut sd = formula_state_dict(&f);
        sd.insert("view.conv3.weight", vec![1], vec![0.0]).unwrap();
        let e = err(&mut sd);
        assert!(
            e.contains("view.conv3.weight") && e.contains("no layer"),
            "{e}"
        );

        let mut sd = formula_state_dict(&f);
        let (_, v) = sd.remove("backbone.conv0p1s1.kernel").unwrap();
        sd.insert("backbone.conv0p1s1.kernel", vec![125, 32, 3], v)
            .unwrap();
        let e = err(&mut sd);
        assert!(
            e.contains("backbone.conv0p1s1.kernel")
                && e.contains("[125, 32, 3]")
                && e.contains("[125, 3, 32]"),
            "{e}"
        );

        let mut sd = StateDict::default();
        let e = sd
            .insert("view.conv1.bias", vec![2], vec![0.0, f32::INFINITY])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("view.conv1.bias") && e.contains("not finite"),
            "{e}"
        );
    }

    #[test]
    fn files_that_are_not_checkpoints_are_refused_and_nothing_is_written() {
        let Some(f) = fixtures() else { return };
        let d = out_dir("bad");
        let good = std::fs::read(checkpoint(&f)).unwrap();
        let cases: [(&str, Vec<u8>, &str); 4] = [
            ("empty", Vec::new(), "not a PyTorch checkpoint"),
            ("text", b"hello".to_vec(), "not a PyTorch checkpoint"),
            // The legacy format starts with a pickle protocol marker and torch's magic number.
            (
                "legacy",
                [&[0x80u8, 0x02, 0x8a, 0x0a][..], &[0u8; 64][..]].concat(),
                "torch.save",
            ),
            ("truncated", good[..good.len() / 2].to_vec(), ""),
        ];
        for (name, bytes, says) in cases {
            let ckpt = d.join(format!("{name}.tar"));
            std::fs::write(&ckpt, bytes).unwrap();
            let out = d.join(format!("{name}.safetensors"));
            let e = format!("{:#}", import(&args(ckpt, out.clone(), false)).unwrap_err());
            println!("{name}: {e}");
            assert!(e.contains(says), "{name}: {e}");
            assert!(!out.exists(), "{name}: output written");
            assert!(
                std::fs::read_dir(&d).unwrap().all(|e| !e
                    .unwrap()
                    .path()
                    .to_string_lossy()
                    .ends_with(".partial")),
                "{name}: partial file left"
            );
        }
        // The real checkpoint reads as 224 tensors; the optimizer's are never listed.
        let sd = read_state_dict(&checkpoint(&f)).unwrap();
        assert_eq!(sd.len(), 224);
        std::fs::remove_dir_all(&d).ok();
    }
}

/// Every input a fuzz target crashed on (`exporter/fuzz/regressions/<target>/`, kept by
/// `runtime/fuzz/run.sh`) and the seed corpus, replayed through the targets' bodies: none may
/// panic.
mod fuzz_regressions {
    #[test]
    fn fuzz_regressions_and_seeds_do_not_panic() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
        let replayed = econgrasp_runtime::fuzz::replay(&root, &econgrasp_exporter::fuzz::TARGETS);
        assert!(replayed > 0, "no seeds under {}", root.display());
    }
}
