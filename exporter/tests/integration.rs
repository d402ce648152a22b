//! Integration tests of the exporter (one binary). Each section is a module.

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
            let (ok, out, err) = init(&["--preset", "edge", "--seed", seed, "--out", p.to_str().unwrap()]);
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
        let Weights::F32(w) = w else { panic!("f32 file") };
        let std = (w.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        let want = (2.0f64 / (16.0 * 125.0)).sqrt() / (1.0f64 + 1e-5).sqrt();
        assert!((std / want - 1.0).abs() < 0.05, "{std} vs {want}");
        assert!(bias.iter().all(|&v| v == 0.0));

        let (ok, out, err) = init(&[
            "--preset", "edge", "--seed", "5", "--int8", "--json", "--out", q.to_str().unwrap(),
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
        let Weights::I8 { q: qv, scale } = wq else { panic!("int8 file") };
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
        let set = ObjectSet::procedural(12, 5).unwrap();
        let cfg = SceneConfig {
            num_objects: (10, 10),
            trajectory: Trajectory {
                num_views: 4,
                ..Default::default()
            },
            ..Default::default()
        };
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
        let set = ObjectSet::procedural(9, 1).unwrap();
        let cfg = SceneConfig {
            num_objects: (4, 6),
            intrinsics: Intrinsics::REALSENSE.downscaled(4),
            trajectory: Trajectory {
                num_views: 3,
                ..Default::default()
            },
            ..Default::default()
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
        let set = ObjectSet::procedural(3, 2).unwrap();
        let cfg = SceneConfig {
            num_objects: (3, 3),
            trajectory: Trajectory {
                num_views: 5,
                ..Default::default()
            },
            ..Default::default()
        };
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
            num_objects: (5, 5),
            intrinsics: Intrinsics::KINECT.downscaled(4),
            trajectory: Trajectory {
                num_views: 2,
                ..Default::default()
            },
            ..Default::default()
        };
        let s = Scene::generate(&set, &[0, 1, 2, 3, 4], &cfg, 7).unwrap();
        let f = s.frame(&set, 0, &NoiseModel::kinect());
        let labels: std::collections::BTreeSet<u8> = f.seg.iter().copied().collect();
        assert!(labels.len() >= 3, "labels seen {labels:?}");
        assert!(f.workspace.iter().filter(|&&m| m).count() > 100);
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
                num_objects: (5, 5),
                intrinsics: k,
                trajectory: Trajectory {
                    num_views: 4,
                    ..Default::default()
                },
                ..Default::default()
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
