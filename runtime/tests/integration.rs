//! Integration tests of the runtime (one binary). Each section is a module.

/// The backbone against MinkowskiEngine's outputs of the paper's `TDUnet` on the real frame
/// (`shared/fixtures/me_tdunet_golden.safetensors`, weights from the fixture's formula).
mod backbone_golden {
    use econgrasp_runtime::backbone::{Backbone, BackboneWorkspace, STAGES};
    use econgrasp_runtime::kernels::Weights;
    use econgrasp_runtime::model_format::{ArchConfig, FormatError, LayerSpec, WeightSource};
    use econgrasp_runtime::nn::fold_batch_norm;
    use std::collections::HashMap;
    use std::path::PathBuf;

    fn fixture() -> Option<Vec<u8>> {
        let shared = std::env::var("ECONGRASP_SHARED")
            .map(PathBuf::from)
            .unwrap_or_else(|_| {
                PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared"))
            });
        let path = shared.join("fixtures/me_tdunet_golden.safetensors");
        match std::fs::read(&path) {
            Ok(b) => Some(b),
            Err(_) => {
                println!("skipped: {} not found", path.display());
                None
            }
        }
    }

    /// The fixture's ME tensors, BN folded, served under our layer names.
    struct Golden(HashMap<String, (Vec<usize>, Vec<f32>)>);

    impl WeightSource for Golden {
        fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
            let name = spec.name.strip_prefix("backbone.").expect("backbone layer");
            // ME's names of the kernel and of the BatchNorm after it.
            let (kernel, bn) = if let Some(b) = name.strip_suffix(".downsample") {
                (
                    format!("{b}.downsample.0.kernel"),
                    format!("{b}.downsample.1.bn"),
                )
            } else if let Some(b) = name.strip_suffix(".conv1") {
                (format!("{name}.kernel"), format!("{b}.norm1.bn"))
            } else if let Some(b) = name.strip_suffix(".conv2") {
                (format!("{name}.kernel"), format!("{b}.norm2.bn"))
            } else if let Some(rest) = name.strip_prefix("convtr") {
                (format!("{name}.kernel"), format!("bntr{}.bn", &rest[..1]))
            } else if let Some(rest) = name.strip_prefix("conv") {
                (format!("{name}.kernel"), format!("bn{}.bn", &rest[..1]))
            } else {
                (format!("{name}.kernel"), String::new())
            };
            let get = |n: &str| {
                self.0.get(n).cloned().ok_or_else(|| FormatError::Tensor {
                    name: n.into(),
                    reason: "missing from the fixture".into(),
                })
            };
            let (shape, mut w) = get(&kernel)?;
            assert_eq!(shape, spec.weight_shape(), "{kernel}");
            let b = if spec.bn {
                let p = |s: &str| get(&format!("{bn}.{s}")).map(|t| t.1);
                fold_batch_norm(
                    &mut w,
                    None,
                    &p("weight")?,
                    &p("bias")?,
                    &p("running_mean")?,
                    &p("running_var")?,
                    1e-5,
                )
            } else {
                get(&format!("{name}.bias"))?.1
            };
            Ok((Weights::F32(w), b))
        }
    }

    fn i32s(st: &safetensors::SafeTensors, name: &str) -> Vec<i32> {
        let t = st.tensor(name).unwrap();
        t.data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn f32s(st: &safetensors::SafeTensors, name: &str) -> Vec<f32> {
        let t = st.tensor(name).unwrap();
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn coords3(v: &[i32]) -> Vec<[i32; 3]> {
        v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    fn setup(bytes: &[u8]) -> (Backbone, BackboneWorkspace, Vec<[i32; 3]>) {
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
        let golden = &meta.metadata().as_ref().unwrap()["golden"];
        let mut src = Golden(econgrasp_runtime::golden::build_all(golden));
        let cfg = ArchConfig::paper();
        let backbone = Backbone::new(&cfg, &mut src).unwrap();
        let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
        let input = coords3(&i32s(&st, "input.coords"));
        let ws = BackboneWorkspace::new(&cfg, input.len());
        (backbone, ws, input)
    }

    #[test]
    fn every_stage_matches_minkowski_engine() {
        let Some(bytes) = fixture() else { return };
        let (backbone, mut ws, input) = setup(&bytes);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        backbone.forward(&mut ws, &input).unwrap();
        for stage in STAGES {
            let me = coords3(&i32s(&st, &format!("{stage}.coords")));
            let sample = i32s(&st, &format!("{stage}.sample_index"));
            let want = f32s(&st, &format!("{stage}.sample_feats"));
            let (coords, feats) = ws.stage(stage).unwrap();
            let ours: HashMap<[i32; 3], usize> =
                coords.iter().enumerate().map(|(i, &c)| (c, i)).collect();
            assert_eq!(ours.len(), me.len(), "{stage}: voxel count");
            assert!(
                me.iter().all(|c| ours.contains_key(c)),
                "{stage}: coordinate sets differ"
            );
            let c = want.len() / sample.len();
            assert_eq!(feats.len(), coords.len() * c, "{stage}: width");
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let mut max_err = 0f32;
            for (r, &s) in sample.iter().enumerate() {
                let row = ours[&me[s as usize]];
                for (a, b) in feats[row * c..(row + 1) * c]
                    .iter()
                    .zip(&want[r * c..(r + 1) * c])
                {
                    max_err = max_err.max((a - b).abs());
                }
            }
            println!(
                "{stage:>6}: {} voxels, max |err| {max_err:.3e} (largest |value| {scale:.3}, relative {:.2e})",
                coords.len(),
                max_err / scale
            );
            assert!(
                max_err <= 1e-4 * scale,
                "{stage}: max error {max_err} > 1e-4 × {scale}"
            );
        }
    }

    /// Forward time of the paper backbone on the golden frame (median of 3), per level.
    /// `cargo test -p econgrasp-runtime --test integration backbone_golden -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn forward_time() {
        let Some(bytes) = fixture() else { return };
        let (backbone, mut ws, input) = setup(&bytes);
        let mut runs = Vec::new();
        for _ in 0..3 {
            let t = std::time::Instant::now();
            backbone.forward(&mut ws, &input).unwrap();
            runs.push((t.elapsed(), ws.timings().to_vec()));
        }
        runs.sort_by_key(|r| r.0);
        let (total, levels) = &runs[1];
        println!(
            "paper backbone, {} voxels: median {:.1} ms",
            input.len(),
            total.as_secs_f64() * 1e3
        );
        for (name, d) in levels {
            println!("  {name:>12}: {:.1} ms", d.as_secs_f64() * 1e3);
        }
    }
}

mod model_format_cli {
    //! `runtime inspect` on a good file and on broken ones (the binary, spawned).
    use econgrasp_runtime::model_format::{
        model_bytes, new_header, test_weights, ArchConfig, Quantization,
    };
    use std::path::PathBuf;
    use std::process::Command;

    fn dir() -> PathBuf {
        let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("model_format_cli");
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn inspect(path: &std::path::Path, json: bool) -> (i32, String, String) {
        let mut c = Command::new(env!("CARGO_BIN_EXE_runtime"));
        c.arg("inspect").arg(path);
        if json {
            c.arg("--json");
        }
        let o = c.output().unwrap();
        (
            o.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    }

    #[test]
    fn inspect_accepts_good_and_refuses_broken_files() {
        let d = dir();
        let (bytes, rep) = model_bytes(
            &new_header("edge", &ArchConfig::edge(), Quantization::Int8PerChannel),
            &mut test_weights,
        )
        .unwrap();
        let good = d.join("edge-int8.safetensors");
        std::fs::write(&good, &bytes).unwrap();

        let (code, out, err) = inspect(&good, true);
        assert_eq!(code, 0, "{err}");
        let j: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(j["preset"], "edge");
        assert_eq!(j["quantization"], "int8-per-channel-symmetric");
        assert_eq!(j["format_version"], 1);
        assert_eq!(j["bytes"], bytes.len());
        assert_eq!(j["tensors"], rep.tensors);
        assert_eq!(j["stored_parameters"], rep.stored_parameters);
        assert_eq!(j["arch"]["num_seeds"], 256);
        assert_eq!(
            j["trainable_parameters"],
            econgrasp_runtime::model_format::arch::unfolded_params(&ArchConfig::edge())
        );
        // Data bytes by dtype plus the 8-byte length and the header make up the file.
        let by = &j["bytes_by_dtype"];
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(
            by["I8"].as_u64().unwrap() + by["F32"].as_u64().unwrap() + 8 + header,
            bytes.len() as u64
        );
        // Same through --model, as text.
        let o = Command::new(env!("CARGO_BIN_EXE_runtime"))
            .args(["inspect", "--model"])
            .arg(&good)
            .output()
            .unwrap();
        assert!(o.status.success());
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(text.contains("valid econgrasp model"));
        assert!(text.contains("int8-per-channel-symmetric"));

        let cases: [(&str, Vec<u8>, &str); 4] = [
            ("empty", Vec::new(), "empty file"),
            ("truncated", bytes[..bytes.len() * 2 / 3].to_vec(), "truncated file"),
            (
                "garbage",
                (0..10_000u32)
                    .map(|i| (i.wrapping_mul(2654435761) >> 7) as u8)
                    .collect(),
                "not a safetensors model file",
            ),
            ("header-only", bytes[..40].to_vec(), "truncated file"),
        ];
        for (name, data, want) in cases {
            let p = d.join(format!("{name}.safetensors"));
            std::fs::write(&p, &data).unwrap();
            let (code, out, err) = inspect(&p, false);
            assert_eq!(code, 2, "{name}: {out} {err}");
            assert!(err.contains(want), "{name}: {err}");
            assert!(!err.contains("panicked"), "{name}: {err}");
        }
        let (code, _, err) = inspect(&d.join("does-not-exist.safetensors"), false);
        assert_eq!(code, 2);
        assert!(err.contains("cannot open"), "{err}");
    }
}

/// The heads against EconomicGrasp's own head modules and `pred_decode`
/// (`shared/fixtures/eg_heads_golden.safetensors`, README there), and FPS against its seeds.
mod heads_golden {
    use econgrasp_runtime::decode::decode;
    use econgrasp_runtime::fps::{Fps, Seeds};
    use econgrasp_runtime::grasp::Grasp;
    use econgrasp_runtime::heads::{Heads, HeadsWorkspace, STAGES};
    use econgrasp_runtime::kernels::Weights;
    use econgrasp_runtime::model_format::{
        ArchConfig, FormatError, LayerKind, LayerSpec, WeightSource,
    };
    use econgrasp_runtime::{golden, nn};
    use safetensors::SafeTensors;
    use std::collections::HashMap;
    use std::path::PathBuf;
    use std::time::Duration;

    fn fixture() -> Option<Vec<u8>> {
        let shared = std::env::var("ECONGRASP_SHARED")
            .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").into());
        let path = PathBuf::from(shared).join("fixtures/eg_heads_golden.safetensors");
        match std::fs::read(&path) {
            Ok(b) => Some(b),
            Err(_) => {
                println!("skipped: {} not found", path.display());
                None
            }
        }
    }

    fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn i32s(st: &SafeTensors, name: &str) -> Vec<i32> {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::I32, "{name}");
        t.data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    /// The fixture's PyTorch tensors as the runtime's layers: `[out, in, 1(, 1)]` transposed to
    /// `[in, out]`, BatchNorm folded (eps 1e-5).
    struct GoldenWeights(HashMap<String, (Vec<usize>, Vec<f32>)>);

    impl GoldenWeights {
        fn get(&self, name: &str) -> Result<&[f32], FormatError> {
            self.0
                .get(name)
                .map(|(_, v)| v.as_slice())
                .ok_or_else(|| FormatError::Tensor {
                    name: name.into(),
                    reason: "not in the golden listing".into(),
                })
        }
        fn transposed(&self, name: &str, cin: usize, cout: usize) -> Result<Vec<f32>, FormatError> {
            let w = self.get(name)?;
            assert_eq!(w.len(), cin * cout, "{name}");
            Ok((0..cin * cout)
                .map(|j| w[(j % cout) * cin + j / cout])
                .collect())
        }
    }

    impl WeightSource for GoldenWeights {
        fn layer(&mut self, s: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
            let n = &s.name;
            if n == "graspable.conv_graspable" {
                // Not part of the fixture (it starts at the seeds); any weights do.
                let u = golden::uniform(1 << 20, s.cin * s.cout + s.cout);
                let w = u[..s.cin * s.cout]
                    .iter()
                    .map(|&v| (0.05 * v) as f32)
                    .collect();
                return Ok((Weights::F32(w), vec![0.0; s.cout]));
            }
            if s.kind == LayerKind::LayerNorm {
                let g = self.get(&format!("{n}.weight"))?.to_vec();
                return Ok((Weights::F32(g), self.get(&format!("{n}.bias"))?.to_vec()));
            }
            if s.bn {
                let mut w = self.transposed(&format!("{n}.conv.weight"), s.cin, s.cout)?;
                let bn = |k: &str| self.get(&format!("{n}.bn.bn.{k}"));
                let b = nn::fold_batch_norm(
                    &mut w,
                    None,
                    bn("weight")?,
                    bn("bias")?,
                    bn("running_mean")?,
                    bn("running_var")?,
                    1e-5,
                );
                return Ok((Weights::F32(w), b));
            }
            let w = self.transposed(&format!("{n}.weight"), s.cin, s.cout)?;
            Ok((Weights::F32(w), self.get(&format!("{n}.bias"))?.to_vec()))
        }
    }

    /// Max |ours − theirs| over a tensor; asserts it is within 1e-4 of the tensor's largest |value|.
    fn check(name: &str, ours: &[f32], theirs: &[f32]) {
        assert_eq!(ours.len(), theirs.len(), "{name}");
        let scale = theirs.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = ours
            .iter()
            .zip(theirs)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        println!(
            "{name:20} max |err| {err:.3e}  (largest |value| {scale:.3e}, relative {:.2e})",
            err / scale
        );
        assert!(
            err <= 1e-4 * scale,
            "{name}: max error {err} > 1e-4 × {scale}"
        );
    }

    /// Channel-major `[c, m]` to row-major `[m, c]`.
    fn to_rows(x: &[f32], c: usize, m: usize) -> Vec<f32> {
        (0..m * c).map(|j| x[(j % c) * m + j / c]).collect()
    }

    /// Checks argmax classes `[m, n]`: exact, except where the reference's class scores within
    /// `tol` of ours (a rounding-level tie). Returns the rows whose class differs.
    fn check_classes(name: &str, logits: &[f32], n: usize, theirs: &[i32], tol: f32) -> Vec<usize> {
        let mut differ = Vec::new();
        for (i, row) in logits.chunks_exact(n).enumerate().take(theirs.len()) {
            let ours = econgrasp_runtime::heads::argmax(row);
            let t = theirs[i] as usize;
            if ours != t {
                let gap = row[ours] - row[t];
                assert!(
                    gap <= tol,
                    "{name}: row {i} class {ours} vs reference {t}, gap {gap}"
                );
                differ.push(i);
            }
        }
        println!(
            "{name:20} classes exact except {} rounding-level ties {:?}",
            differ.len(),
            differ
        );
        differ
    }

    #[test]
    fn heads_reproduce_economicgrasp() {
        let Some(bytes) = fixture() else { return };
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let golden_json = &meta.metadata().as_ref().unwrap()["golden"];
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let cfg = ArchConfig::paper();
        let heads = Heads::new(&cfg, &mut GoldenWeights(golden::build_all(golden_json))).unwrap();
        let (m, f, ns, d) = (
            cfg.num_seeds,
            cfg.feat_dim,
            cfg.cylinder_samples,
            cfg.attn16_dim(),
        );

        let xyz: Vec<[f32; 3]> = f32s(&st, "seed_xyz")
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let feat = to_rows(&f32s(&st, "seed_features"), f, m);
        let mut ws = HeadsWorkspace::new(&cfg, 1);
        // One run keeps the test short; HEADS_GOLDEN_RUNS=3 gives the median of three.
        let runs: usize = std::env::var("HEADS_GOLDEN_RUNS")
            .ok()
            .and_then(|r| r.parse().ok())
            .unwrap_or(1);
        let mut totals = Vec::new();
        for _ in 0..runs.max(1) {
            heads.run_seeds(&mut ws, &xyz, &feat).unwrap();
            totals.push((ws.total_time(), ws.timings));
        }
        totals.sort_by_key(|t| t.0);
        let (total, stages) = totals[totals.len() / 2];
        println!(
            "heads, {m} seeds (paper), median of {}: {:.1} ms",
            totals.len(),
            ms(total)
        );
        for (s, t) in stages {
            println!("  {s:20} {:.1} ms", ms(t));
        }
        assert_eq!(stages.map(|s| s.0), STAGES);

        let vs = f32s(&st, "view_score");
        check("view_score", &ws.view_score[..m * 300], &vs);
        let vscale = vs.iter().fold(0f32, |a, v| a.max(v.abs()));
        let views = i32s(&st, "top_view_inds");
        let ours_views: Vec<f32> = ws.view_score[..m * 300].to_vec();
        let view_ties = check_classes("top_view_inds", &ours_views, 300, &views, 1e-6 * vscale);
        let keep = |i: usize| !view_ties.contains(&i);
        let rot: Vec<f32> = ws.view_rot[..m].iter().flatten().copied().collect();
        let rot_ref = f32s(&st, "top_view_rot");
        let sel = |x: &[f32], w: usize| -> Vec<f32> {
            x.chunks_exact(w)
                .enumerate()
                .filter(|(i, _)| keep(*i))
                .flat_map(|(_, r)| r.to_vec())
                .collect()
        };
        check("top_view_rot", &sel(&rot, 9), &sel(&rot_ref, 9));
        check(
            "features_plus_res",
            &ws.features[..m * f],
            &to_rows(&f32s(&st, "features_plus_res"), f, m),
        );

        let cyl = i32s(&st, "cylinder_idx");
        let bad: Vec<usize> = (0..m)
            .filter(|&i| {
                keep(i) && (0..ns).any(|j| ws.cylinder_idx[i * ns + j] as i32 != cyl[i * ns + j])
            })
            .collect();
        assert!(bad.is_empty(), "cylinder_idx differs at seeds {bad:?}");
        println!("cylinder_idx         exact ({} seeds)", m - view_ties.len());

        // Sampled intermediates: mlps [256, 64, 16], attention [64, 16, 259].
        let sampled: Vec<usize> = i32s(&st, "sampled_seeds")
            .iter()
            .map(|&s| s as usize)
            .collect();
        let g1 = cfg.group_mlp[1];
        let (mut mlps, mut mlps_ref, mut att, mut att_ref) = (vec![], vec![], vec![], vec![]);
        let (mr, ar) = (f32s(&st, "mlps_sampled"), f32s(&st, "attn16_sampled"));
        for (si, &s) in sampled.iter().enumerate().filter(|(_, &s)| keep(s)) {
            for j in 0..ns {
                let row = (s * ns + j) * d;
                for c in 0..g1 {
                    mlps.push(ws.grouped[row + c]);
                    mlps_ref.push(mr[(c * sampled.len() + si) * ns + j]);
                }
                att.extend_from_slice(&ws.attn16[row..row + d]);
                att_ref.extend_from_slice(&ar[(si * ns + j) * d..(si * ns + j + 1) * d]);
            }
        }
        check("mlps_sampled", &mlps, &mlps_ref);
        check("attn16_sampled", &att, &att_ref);

        let p1 = cfg.group_mlp2[1];
        let rows_ref = |name: &str, c: usize| sel(&to_rows(&f32s(&st, name), c, m), c);
        check(
            "vp_features",
            &sel(&ws.vp_features[..m * p1], p1),
            &rows_ref("vp_features", p1),
        );
        check(
            "angle_logits",
            &sel(&ws.angle[..m * 13], 13),
            &rows_ref("angle_logits", 13),
        );
        check(
            "depth_logits",
            &sel(&ws.depth[..m * 5], 5),
            &rows_ref("depth_logits", 5),
        );
        check(
            "width_pred",
            &sel(&ws.width[..m], 1),
            &rows_ref("width_pred", 1),
        );
        check(
            "score_logits",
            &sel(&ws.score[..m * 6], 6),
            &rows_ref("score_logits", 6),
        );

        // Decoded grasps: classes exact up to ties, then the 17 floats of rows whose classes agree.
        let mut grasps = vec![Grasp::default(); m];
        assert_eq!(decode(&ws, &xyz, &mut grasps), m);
        let g_ref = f32s(&st, "grasps");
        let angle_cls = class_of(&to_rows(&f32s(&st, "angle_logits"), 13, m), 13);
        let depth_cls = class_of(&to_rows(&f32s(&st, "depth_logits"), 5, m), 5);
        let lt = |name: &str, c: usize| {
            let v = f32s(&st, name);
            1e-6 * v.iter().fold(0f32, |a, x| a.max(x.abs())) * c as f32
        };
        let a_ties = check_classes(
            "angle classes",
            &ws.angle[..m * 13],
            13,
            &angle_cls,
            lt("angle_logits", 1),
        );
        let d_ties = check_classes(
            "depth classes",
            &ws.depth[..m * 5],
            5,
            &depth_cls,
            lt("depth_logits", 1),
        );
        let ours: Vec<f32> = grasps.iter().flat_map(|g| g.as_array()).collect();
        let keep_g = |i: usize| keep(i) && !a_ties.contains(&i) && !d_ties.contains(&i);
        let pick = |x: &[f32]| -> Vec<f32> {
            x.chunks_exact(17)
                .enumerate()
                .filter(|(i, _)| keep_g(*i))
                .flat_map(|(_, r)| r.to_vec())
                .collect()
        };
        check("grasps", &pick(&ours), &pick(&g_ref));
    }

    /// Argmax class per row (first on ties), as i32 for [`check_classes`].
    fn class_of(rows: &[f32], n: usize) -> Vec<i32> {
        rows.chunks_exact(n)
            .map(|r| econgrasp_runtime::heads::argmax(r) as i32)
            .collect()
    }

    fn ms(t: Duration) -> f64 {
        t.as_secs_f64() * 1e3
    }

    /// Min squared distance (the kernel's f32 formula) from `p` to the picked points.
    fn min_dist(pts: &[[f32; 3]], picked: &[u32], p: [f32; 3]) -> f32 {
        picked.iter().fold(1e10f32, |m, &i| {
            let q = pts[i as usize];
            let d = (p[0] - q[0]) * (p[0] - q[0])
                + (p[1] - q[1]) * (p[1] - q[1])
                + (p[2] - q[2]) * (p[2] - q[2]);
            m.min(d)
        })
    }

    #[test]
    fn fps_reproduces_the_seeds() {
        let Some(bytes) = fixture() else { return };
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let pts: Vec<[f32; 3]> = f32s(&st, "points")
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let want: Vec<u32> = i32s(&st, "seed_index").iter().map(|&i| i as u32).collect();
        let seed_xyz = f32s(&st, "seed_xyz");
        for (k, &i) in want.iter().enumerate() {
            assert_eq!(
                &pts[i as usize][..],
                &seed_xyz[k * 3..k * 3 + 3],
                "seed_xyz {k}"
            );
        }
        let all: Vec<u32> = (0..pts.len() as u32).collect();
        let mut fps = Fps::new(pts.len());
        let mut out = Seeds::new();
        let t = std::time::Instant::now();
        fps.sample(&pts, &all, want.len(), &mut out);
        println!("fps over {} points: {:.1} ms", pts.len(), ms(t.elapsed()));
        assert_eq!(out.len(), want.len());
        match out.iter().zip(&want).position(|(a, b)| a != b) {
            None => println!("fps: all {} seeds identical", want.len()),
            Some(k) => {
                // Allowed only if the two picks tie at rounding level given the same earlier picks.
                let (a, b) = (out[k], want[k]);
                let (da, db) = (
                    min_dist(&pts, &out[..k], pts[a as usize]),
                    min_dist(&pts, &out[..k], pts[b as usize]),
                );
                println!("fps: first mismatch at pick {k} ({a} vs {b}, distances {da} vs {db})");
                assert!(
                    (da - db).abs() <= 1e-6 * da,
                    "pick {k} is not a rounding-level tie"
                );
            }
        }
    }
}
