//! Integration tests of the runtime (one binary). Each section is a module.

/// The backbone against MinkowskiEngine's outputs of the paper's `TDUnet` on the real frame
/// (`shared/fixtures/me_tdunet_golden.safetensors`, weights from the fixture's formula).
mod backbone_golden {
    use econgrasp_runtime::backbone::{Backbone, BackboneWorkspace, STAGES};
    use econgrasp_runtime::model_format::ArchConfig;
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
        let mut src = econgrasp_runtime::golden::state_dict(golden, "backbone.");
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

    /// int8 against f32 on the fixture's golden weights (BatchNorm folded, then quantised per
    /// output channel as the exporter does), the fixture's voxels: every stage's relative max
    /// and RMS error (`--nocapture` prints them; benches/README.md quotes them).
    #[test]
    fn int8_error_per_stage_on_golden_weights() {
        use econgrasp_runtime::model_format::Quantized;
        let Some(bytes) = fixture() else { return };
        let (f32_net, mut wf, input) = setup(&bytes);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let golden = &meta.metadata().as_ref().unwrap()["golden"];
        let mut src = Quantized(econgrasp_runtime::golden::state_dict(golden, "backbone."));
        let cfg = ArchConfig::paper();
        let i8_net = Backbone::new(&cfg, &mut src).unwrap();
        let mut wq = BackboneWorkspace::new(&cfg, input.len());
        f32_net.forward(&mut wf, &input).unwrap();
        i8_net.forward(&mut wq, &input).unwrap();
        println!("int8 vs f32, golden weights, {} voxels:", input.len());
        println!("  stage     rel max    rel rms");
        for stage in STAGES {
            let (a, b) = (wf.stage(stage).unwrap().1, wq.stage(stage).unwrap().1);
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
            let max = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) as f64;
            let rms = |v: &mut dyn Iterator<Item = f64>| {
                let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
                (s / n.max(1) as f64).sqrt()
            };
            let num = rms(&mut a.iter().zip(b).map(|(x, y)| (x - y) as f64));
            let den = rms(&mut a.iter().map(|&x| x as f64));
            println!("  {stage:8} {:9.2e}  {:9.2e}", max / scale, num / den);
            assert!(
                num / den < 0.05,
                "{stage}: int8 relative RMS error {}",
                num / den
            );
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
            (
                "truncated",
                bytes[..bytes.len() * 2 / 3].to_vec(),
                "truncated file",
            ),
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
    use econgrasp_runtime::golden;
    use econgrasp_runtime::grasp::Grasp;
    use econgrasp_runtime::heads::{Heads, HeadsWorkspace, STAGES};
    use econgrasp_runtime::model_format::state_dict::StateDict;
    use econgrasp_runtime::model_format::ArchConfig;
    use safetensors::SafeTensors;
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

    /// The fixture's tensors by their PyTorch names, plus a graspable layer: not part of the
    /// fixture (it starts at the seeds), so any weights do.
    fn weights(golden_json: &str, cfg: &ArchConfig) -> StateDict {
        let mut sd = golden::state_dict(golden_json, "");
        let (cin, cout) = (cfg.feat_dim, 3);
        let u = golden::uniform(1 << 20, cin * cout);
        let w = u.iter().map(|&v| (0.05 * v) as f32).collect();
        sd.insert("graspable.conv_graspable.weight", vec![cout, cin, 1], w)
            .unwrap();
        sd.insert("graspable.conv_graspable.bias", vec![cout], vec![0.0; cout])
            .unwrap();
        sd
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
        let heads = Heads::new(&cfg, &mut weights(golden_json, &cfg)).unwrap();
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

    /// int8 against f32 on the heads' golden weights and the fixture's seeds: each output's
    /// relative max and RMS error, and the decoded grasps' agreement (same classes, score and
    /// width errors). `--nocapture` prints them; benches/README.md quotes them.
    #[test]
    fn int8_error_of_heads_and_decoded_grasps() {
        use econgrasp_runtime::model_format::Quantized;
        let Some(bytes) = fixture() else { return };
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let golden_json = &meta.metadata().as_ref().unwrap()["golden"];
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let cfg = ArchConfig::paper();
        let hf = Heads::new(&cfg, &mut weights(golden_json, &cfg)).unwrap();
        let hq = Heads::new(&cfg, &mut Quantized(weights(golden_json, &cfg))).unwrap();
        let (m, f) = (cfg.num_seeds, cfg.feat_dim);
        let xyz: Vec<[f32; 3]> = f32s(&st, "seed_xyz")
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let feat = to_rows(&f32s(&st, "seed_features"), f, m);
        let (mut wf, mut wq) = (HeadsWorkspace::new(&cfg, 1), HeadsWorkspace::new(&cfg, 1));
        hf.run_seeds(&mut wf, &xyz, &feat).unwrap();
        hq.run_seeds(&mut wq, &xyz, &feat).unwrap();
        let err = |a: &[f32], b: &[f32]| {
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
            let max = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) as f64;
            let ss = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>();
            let num = ss(&mut a.iter().zip(b).map(|(x, y)| (x - y) as f64));
            let den = ss(&mut a.iter().map(|&x| x as f64));
            (max / scale, (num / den.max(1e-30)).sqrt())
        };
        println!("int8 vs f32, heads golden weights, {m} seeds:");
        println!("  output           rel max    rel rms");
        let outs: [(&str, &[f32], &[f32]); 7] = [
            (
                "view_score",
                &wf.view_score[..m * 300],
                &wq.view_score[..m * 300],
            ),
            ("vp_features", &wf.vp_features, &wq.vp_features),
            ("tokens_attn", &wf.tokens_attn, &wq.tokens_attn),
            ("angle logits", &wf.angle, &wq.angle),
            ("depth logits", &wf.depth, &wq.depth),
            ("width", &wf.width, &wq.width),
            ("score logits", &wf.score, &wq.score),
        ];
        for (name, a, b) in outs {
            let (mx, rms) = err(a, b);
            println!("  {name:14} {mx:9.2e}  {rms:9.2e}");
        }
        let same_view = (0..m).filter(|&i| wf.view[i] == wq.view[i]).count();
        let (mut gf, mut gq) = (vec![Grasp::default(); m], vec![Grasp::default(); m]);
        assert_eq!(decode(&wf, &xyz, &mut gf), m);
        assert_eq!(decode(&wq, &xyz, &mut gq), m);
        let cls = |w: &HeadsWorkspace, i: usize| {
            (
                econgrasp_runtime::heads::argmax(&w.angle[i * 13..(i + 1) * 13]),
                econgrasp_runtime::heads::argmax(&w.depth[i * 5..(i + 1) * 5]),
            )
        };
        let same_cls = (0..m)
            .filter(|&i| wf.view[i] == wq.view[i] && cls(&wf, i) == cls(&wq, i))
            .count();
        let (mut smax, mut ssum, mut wmax, mut wsum) = (0f32, 0f32, 0f32, 0f32);
        for (a, b) in gf.iter().zip(&gq) {
            smax = smax.max((a.score - b.score).abs());
            ssum += (a.score - b.score).abs();
            wmax = wmax.max((a.width - b.width).abs());
            wsum += (a.width - b.width).abs();
        }
        let top = |g: &[Grasp]| {
            let mut i: Vec<usize> = (0..m).collect();
            i.sort_by(|&a, &b| g[b].score.total_cmp(&g[a].score));
            i.truncate(50);
            i
        };
        let (tf, tq) = (top(&gf), top(&gq));
        let overlap = tf.iter().filter(|i| tq.contains(i)).count();
        let smax_f = gf.iter().fold(0f32, |a, g| a.max(g.score));
        println!(
            "  decoded grasps: same view {:.3}, same view+angle+depth {:.3}, top-50 overlap {:.2}",
            same_view as f64 / m as f64,
            same_cls as f64 / m as f64,
            overlap as f64 / 50.0
        );
        println!(
            "  score abs error max {smax:.3e} mean {:.3e} (max score {smax_f:.3}); width max {:.2} mm mean {:.3} mm",
            ssum / m as f32,
            wmax * 1e3,
            wsum / m as f32 * 1e3
        );
        assert!(
            same_cls as f64 >= 0.9 * m as f64,
            "int8 changed {} of {m} grasp classes",
            m - same_cls
        );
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

/// The engine end to end on random weights: shapes, orthonormal rotations, bad input, and the
/// allocation-free `detect` proven with a counting allocator.
mod engine {
    use econgrasp_runtime::engine::{Capacities, DetectOptions, Engine};
    use econgrasp_runtime::input::{depth_to_points_into, Intrinsics, WorkspaceMask};
    use econgrasp_runtime::model_format::{self, ArchConfig, Model, Quantization};
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::sync::atomic::{AtomicU64, Ordering};

    /// Counts every allocation of the process, worker threads included. The probe below runs in
    /// a child process of this test binary with only itself selected, so the count is its own.
    struct Counting;
    static ALLOCS: AtomicU64 = AtomicU64::new(0);
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            unsafe { System.alloc(l) }
        }
        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            unsafe { System.dealloc(p, l) }
        }
        unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            unsafe { System.realloc(p, l, n) }
        }
    }
    #[global_allocator]
    static GLOBAL: Counting = Counting;

    fn allocs() -> u64 {
        ALLOCS.load(Ordering::SeqCst)
    }

    /// A small model of the edge architecture with fewer points and seeds (fast in tests).
    pub fn small_model(quant: Quantization) -> Model {
        let arch = ArchConfig {
            num_points: 3000,
            num_seeds: 128,
            ..ArchConfig::edge()
        };
        let header = model_format::new_header("edge", &arch, quant);
        let (bytes, _) =
            model_format::model_bytes(&header, &mut |s| model_format::test_weights(s)).unwrap();
        Model::from_bytes(&bytes).unwrap()
    }

    /// A tabletop-like cloud: a plane and a box, `n` points, jittered by `seed`.
    pub fn scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        (0..n)
            .map(|i| {
                let (u, v) = (rnd() - 0.5, rnd() - 0.5);
                if i % 3 == 0 {
                    [0.03 * u, 0.03 * v, 0.55]
                } else {
                    [0.3 * u, 0.3 * v, 0.6 + 0.002 * rnd()]
                }
            })
            .collect()
    }

    fn orthonormal(r: &[f32; 9]) -> bool {
        (0..3).all(|a| {
            (0..3).all(|b| {
                let d: f32 = (0..3).map(|k| r[k * 3 + a] * r[k * 3 + b]).sum();
                (d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-4
            })
        })
    }

    #[test]
    fn detects_finite_grasps_best_first() {
        let model = small_model(Quantization::F32);
        let opts = DetectOptions {
            all_seeds: true,
            ..Default::default()
        };
        let mut engine = Engine::new(
            &model,
            Capacities {
                max_input_points: 50_000,
            },
            opts,
        )
        .unwrap();
        let grasps = engine.detect(&scene(8000, 1)).unwrap().to_vec();
        assert_eq!(grasps.len(), 128, "one grasp per seed");
        for w in grasps.windows(2) {
            assert!(w[0].score >= w[1].score);
        }
        for g in &grasps {
            assert!(g.as_array().iter().all(|v| v.is_finite()));
            assert!(orthonormal(&g.rotation));
            assert!((0.0..=0.1).contains(&g.width));
        }
        // Same input, same output.
        assert_eq!(engine.detect(&scene(8000, 1)).unwrap(), &grasps[..]);
        // Top-K and NMS shrink the list.
        engine.set_options(DetectOptions {
            top_k: 10,
            nms: true,
            ..opts
        });
        let few = engine.detect(&scene(8000, 1)).unwrap();
        assert!(few.len() <= 10 && !few.is_empty());
    }

    #[test]
    fn bad_clouds_give_errors_or_nothing() {
        let model = small_model(Quantization::F32);
        let mut engine = Engine::new(
            &model,
            Capacities {
                max_input_points: 10_000,
            },
            DetectOptions::default(),
        )
        .unwrap();
        assert!(engine.detect(&[]).unwrap().is_empty());
        let mut c = scene(500, 2);
        c[7][1] = f32::NAN;
        assert!(engine.detect(&c).is_err());
        // Larger than capacity: subsampled, not reallocated.
        assert!(engine.detect(&scene(40_000, 3)).is_ok());
        // A single point.
        assert!(engine.detect(&[[0.0, 0.0, 0.5]]).is_ok());
    }

    /// Runs `allocation_probe` alone in a child process and checks its verdict.
    #[test]
    fn detect_performs_no_heap_allocation() {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "engine::allocation_probe",
                "--test-threads=1",
                "--nocapture",
            ])
            .env("ECONGRASP_ALLOC_PROBE", "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{text}");
        assert!(text.contains("allocation probe: 0 allocations"), "{text}");
    }

    #[test]
    fn allocation_probe() {
        if std::env::var("ECONGRASP_ALLOC_PROBE").is_err() {
            return; // only meaningful alone in its own process (see above)
        }
        let mut total = 0;
        for quant in [Quantization::F32, Quantization::Int8PerChannel] {
            let model = small_model(quant);
            let opts = DetectOptions {
                all_seeds: true,
                nms: true,
                collision: true,
                top_k: 50,
                ..Default::default()
            };
            let mut engine = Engine::new(
                &model,
                Capacities {
                    max_input_points: 20_000,
                },
                opts,
            )
            .unwrap();
            let clouds: Vec<Vec<[f32; 3]>> =
                (0..8).map(|i| scene(500 + 2500 * i, i as u64)).collect();
            assert!(allocs() > 0, "the counter sees the engine's own set-up");
            // Warm-up over every size once.
            for c in &clouds {
                engine.detect(c).unwrap();
            }
            let before = allocs();
            for f in 0..100 {
                engine.detect(&clouds[f % clouds.len()]).unwrap();
                assert!(engine.stats().seeds > 0);
            }
            let n = allocs() - before;
            println!("{quant:?}: {n} allocations in 100 frames");
            total += n;

            // `runtime serve --input depth --workspace-mask`'s per-frame path: the mask looked up
            // for the frame's size, depth to points into the buffer allocated at start, detect.
            let (w, h) = (64, 48);
            let depth: Vec<u16> = (0..w * h)
                .map(|i| {
                    if (20..44).contains(&(i % w)) && (12..36).contains(&(i / w)) {
                        550
                    } else {
                        600
                    }
                })
                .collect();
            let mask = WorkspaceMask {
                width: w,
                height: h,
                data: (0..w * h).map(|i| (i % w < 40) as u8).collect(),
            };
            let k = Intrinsics {
                fx: 60.0,
                fy: 60.0,
                cx: 31.5,
                cy: 23.5,
            };
            let mut points = vec![[0f32; 3]; w * h];
            let mut depth_frame = |engine: &mut Engine| {
                let m = mask.for_size(w, h).expect("the frame's size");
                let n = depth_to_points_into(&depth, w, h, &k, 1000.0, Some(m), &mut points);
                assert!(n > 0 && n < w * h, "the mask drops some pixels");
                engine.detect(&points[..n]).unwrap();
            };
            depth_frame(&mut engine);
            let before = allocs();
            for _ in 0..20 {
                depth_frame(&mut engine);
            }
            let n = allocs() - before;
            println!("{quant:?}: {n} allocations in 20 masked depth frames");
            total += n;
        }
        println!("allocation probe: {total} allocations");
    }
}

/// `runtime serve`, `runtime publish` and `controller` as separate processes over iceoryx2
/// (issue 5). Each test has its own IPC prefix and service name, kills its children and removes
/// its shared-memory files when it ends, and bounds every wait.
mod ipc {
    use econgrasp_runtime::ipc::{self as eipc, GraspFrame, PointCloudFrame};
    use econgrasp_runtime::model_format::{self, ArchConfig, Quantization};
    use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder};
    use iceoryx2::service::port_factory::PortFactory as _;
    use std::io::{BufRead, BufReader};
    use std::path::PathBuf;
    use std::process::{Child, Command, Stdio};
    use std::sync::mpsc;
    use std::time::{Duration, Instant};

    /// Per-test prefix, service, temp dir (model, cloud, logs) and children; cleans up on drop.
    struct Setup {
        prefix: String,
        service: String,
        dir: PathBuf,
        children: Vec<Child>,
    }

    impl Setup {
        fn new(tag: &str) -> Setup {
            Setup::sized(tag, 3000, 128, 4000)
        }

        /// A setup whose model samples `points` points and `seeds` seeds, and a cloud of `n`.
        fn sized(tag: &str, points: usize, seeds: usize, n: usize) -> Setup {
            let prefix = format!("egt{}{tag}_", std::process::id());
            let dir = std::env::temp_dir().join(&prefix);
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            // A small edge model (fewer points and seeds than the preset: fast in tests).
            let arch = ArchConfig {
                num_points: points,
                num_seeds: seeds,
                ..ArchConfig::edge()
            };
            let header = model_format::new_header("edge", &arch, Quantization::F32);
            let (bytes, _) =
                model_format::model_bytes(&header, &mut |s| model_format::test_weights(s)).unwrap();
            std::fs::write(dir.join("m.safetensors"), bytes).unwrap();
            let flat: Vec<f32> = cloud(n, 7).into_iter().flatten().collect();
            std::fs::write(
                dir.join("cloud.npy"),
                econgrasp_runtime::output::npy_f32_bytes(&[flat.len() / 3, 3], &flat),
            )
            .unwrap();
            Setup {
                service: format!("econgrasp_test/{prefix}"),
                prefix,
                dir,
                children: Vec::new(),
            }
        }

        fn path(&self, name: &str) -> String {
            self.dir.join(name).to_string_lossy().into_owned()
        }

        fn cmd(&self, bin: &str, args: &[&str]) -> Command {
            let mut c = Command::new(bin);
            c.args(args)
                .env("ECONGRASP_IPC_PREFIX", &self.prefix)
                .stdin(Stdio::null());
            c
        }

        /// Starts a child whose stderr goes to `<dir>/<log>`; returns its index.
        fn spawn(&mut self, mut c: Command, log: &str, stdout: Stdio) -> usize {
            let err = std::fs::File::create(self.dir.join(log)).unwrap();
            self.children
                .push(c.stdout(stdout).stderr(err).spawn().unwrap());
            self.children.len() - 1
        }

        fn log(&self, name: &str) -> String {
            std::fs::read_to_string(self.dir.join(name)).unwrap_or_default()
        }

        /// Starts `runtime serve` and waits until its ports exist.
        fn serve(&mut self) -> usize {
            self.serve_with(&[])
        }

        /// `runtime serve` with extra arguments (e.g. `--input depth`).
        fn serve_with(&mut self, extra: &[&str]) -> usize {
            let model = self.path("m.safetensors");
            let mut args = vec!["serve", "--model", &model, "--service", &self.service];
            args.extend_from_slice(extra);
            let c = self.cmd(env!("CARGO_BIN_EXE_runtime"), &args);
            let i = self.spawn(c, "serve.log", Stdio::null());
            let deadline = Instant::now() + Duration::from_secs(15);
            while !self.log("serve.log").contains("serving") {
                assert!(
                    self.children[i].try_wait().unwrap().is_none(),
                    "serve exited: {}",
                    self.log("serve.log")
                );
                assert!(
                    Instant::now() < deadline,
                    "serve did not start: {}",
                    self.log("serve.log")
                );
                std::thread::sleep(Duration::from_millis(20));
            }
            i
        }

        /// Replays the test cloud as camera frames.
        fn publish(&mut self, rate: &str, count: &str) -> usize {
            let input = self.path("cloud.npy");
            self.publish_with(&input, rate, count, &[])
        }

        /// Replays `input` with extra arguments (e.g. `--as-depth --intrinsics ...`).
        fn publish_with(&mut self, input: &str, rate: &str, count: &str, extra: &[&str]) -> usize {
            let mut args = vec![
                "publish",
                "--input",
                input,
                "--service",
                &self.service,
                "--rate",
                rate,
                "--count",
                count,
                "--wait-subscriber",
                "10",
            ];
            args.extend_from_slice(extra);
            let c = self.cmd(env!("CARGO_BIN_EXE_runtime"), &args);
            self.spawn(c, "publish.log", Stdio::null())
        }

        fn controller(&mut self, args: &[&str], log: &str) -> usize {
            let mut all = vec!["--service", self.service.as_str()];
            all.extend_from_slice(args);
            let c = self.cmd(env!("CARGO_BIN_EXE_controller"), &all);
            self.spawn(c, log, Stdio::piped())
        }

        /// Waits (bounded) for child `i` to exit; returns its exit code and stdout.
        fn finish(&mut self, i: usize, within: Duration) -> (Option<i32>, String) {
            let deadline = Instant::now() + within;
            let status = loop {
                if let Some(s) = self.children[i].try_wait().unwrap() {
                    break s;
                }
                if Instant::now() > deadline {
                    let _ = self.children[i].kill();
                    break self.children[i].wait().unwrap();
                }
                std::thread::sleep(Duration::from_millis(20));
            };
            let mut out = String::new();
            if let Some(mut o) = self.children[i].stdout.take() {
                let _ = std::io::Read::read_to_string(&mut o, &mut out);
            }
            (status.code(), out)
        }

        fn alive(&mut self, i: usize) -> bool {
            self.children[i].try_wait().unwrap().is_none()
        }

        fn terminate(&self, i: usize) {
            let pid = self.children[i].id().to_string();
            assert!(Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .unwrap()
                .success());
        }
    }

    impl Drop for Setup {
        fn drop(&mut self) {
            for c in &mut self.children {
                let _ = c.kill();
                let _ = c.wait();
            }
            if std::env::var("ECONGRASP_IPC_KEEP").is_err() {
                let _ = std::fs::remove_dir_all(&self.dir); // kept for debugging and benchmarks
            }
            sweep_ipc_files(&self.prefix);
        }
    }

    /// Removes iceoryx2's files of a prefix: shared memory, and node/service records under
    /// /tmp/iceoryx2 (a node's folder there holds only its own files: removed when left empty).
    fn sweep_ipc_files(prefix: &str) {
        fn sweep(dir: &std::path::Path, prefix: &str, depth: usize) {
            for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
                let p = e.path();
                if e.file_name().to_string_lossy().starts_with(prefix) {
                    let _ = if p.is_dir() {
                        std::fs::remove_dir_all(&p)
                    } else {
                        std::fs::remove_file(&p)
                    };
                } else if p.is_dir() && depth > 0 {
                    let before = std::fs::read_dir(&p).map(|r| r.count()).unwrap_or(0);
                    sweep(&p, prefix, depth - 1);
                    if before > 0 && depth == 1 {
                        let _ = std::fs::remove_dir(&p); // fails unless now empty
                    }
                }
            }
        }
        sweep(std::path::Path::new("/dev/shm"), prefix, 0);
        sweep(std::path::Path::new("/tmp/iceoryx2"), prefix, 2);
    }

    /// A tabletop-like cloud: a plane and a small box on it, jittered by `seed`.
    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        (0..n)
            .map(|i| {
                let (u, v) = (rnd() - 0.5, rnd() - 0.5);
                if i % 3 == 0 {
                    [0.04 * u, 0.04 * v, 0.55 + 0.01 * rnd()]
                } else {
                    [0.3 * u, 0.3 * v, 0.6 + 0.002 * rnd()]
                }
            })
            .collect()
    }

    fn json(s: &str) -> serde_json::Value {
        serde_json::from_str(s.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {s}"))
    }

    #[test]
    fn published_frame_yields_the_grasps_of_runtime_detect() {
        let mut t = Setup::new("a");
        let o = Command::new(env!("CARGO_BIN_EXE_runtime"))
            .args([
                "detect",
                "--model",
                &t.path("m.safetensors"),
                "--input",
                &t.path("cloud.npy"),
                "--json",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let detected = json(&String::from_utf8_lossy(&o.stdout))["grasps"].clone();
        assert!(!detected.as_array().unwrap().is_empty());

        t.serve();
        let c = t.controller(&["--once", "--json", "--give-up", "15"], "controller.log");
        t.publish("20", "300");
        let (code, out) = t.finish(c, Duration::from_secs(18));
        assert_eq!(
            code,
            Some(0),
            "controller: {}\nserve: {}\npublish: {}",
            t.log("controller.log"),
            t.log("serve.log"),
            t.log("publish.log")
        );
        let frame = json(&out);
        assert_eq!(frame["status"], 0);
        assert_eq!(frame["rejected"], 0);
        assert_eq!(
            frame["grasps"], detected,
            "grasps over IPC differ from runtime detect"
        );
        assert!(frame["command"]["position"].is_array());
    }

    /// A 64×48 depth image (mm): a table at 600 mm with a 20×16-pixel box top at 550 mm.
    fn write_depth_png(path: &str) {
        let (w, h) = (64u32, 48u32);
        let mut bytes = Vec::with_capacity((w * h * 2) as usize);
        for v in 0..h {
            for u in 0..w {
                let d: u16 = if (22..42).contains(&u) && (16..32).contains(&v) {
                    550
                } else {
                    600
                };
                bytes.extend_from_slice(&d.to_be_bytes());
            }
        }
        let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut enc = png::Encoder::new(f, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        enc.write_header()
            .unwrap()
            .write_image_data(&bytes)
            .unwrap();
    }

    /// A workspace mask PNG of `w`×`h` keeping the columns left of 40 (8-bit, 255 = keep).
    fn write_mask_png(path: &str, w: u32, h: u32) {
        let bytes: Vec<u8> = (0..w * h)
            .map(|i| if i % w < 40 { 255 } else { 0 })
            .collect();
        let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut enc = png::Encoder::new(f, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&bytes)
            .unwrap();
    }

    /// Intrinsics of the test depth image.
    const DEPTH_K: &str = "60,60,31.5,23.5";

    /// `runtime detect --json` on a depth PNG with `extra` flags: its grasps.
    fn detect_depth(t: &Setup, png: &str, extra: &[&str]) -> serde_json::Value {
        let o = Command::new(env!("CARGO_BIN_EXE_runtime"))
            .args([
                "detect",
                "--model",
                &t.path("m.safetensors"),
                "--input",
                png,
            ])
            .args(["--intrinsics", DEPTH_K, "--all-seeds", "--json"])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        json(&String::from_utf8_lossy(&o.stdout))["grasps"].clone()
    }

    /// Publishes `png` as depth frames to `runtime serve --input depth` (with `extra` flags);
    /// returns the first grasp frame the controller received, and serve's child index.
    fn serve_depth(t: &mut Setup, png: &str, extra: &[&str]) -> (serde_json::Value, usize) {
        let mut args = vec!["--input", "depth", "--all-seeds"];
        args.extend_from_slice(extra);
        let serve = t.serve_with(&args);
        let c = t.controller(&["--once", "--json", "--give-up", "15"], "controller.log");
        t.publish_with(png, "20", "300", &["--as-depth", "--intrinsics", DEPTH_K]);
        let (code, out) = t.finish(c, Duration::from_secs(18));
        assert_eq!(
            code,
            Some(0),
            "controller: {}\nserve: {}\npublish: {}",
            t.log("controller.log"),
            t.log("serve.log"),
            t.log("publish.log")
        );
        (json(&out), serve)
    }

    #[test]
    fn depth_frames_yield_the_grasps_of_runtime_detect() {
        let mut t = Setup::new("d");
        let png = t.path("depth.png");
        write_depth_png(&png);
        let detected = detect_depth(&t, &png, &[]);
        assert!(!detected.as_array().unwrap().is_empty());
        let (frame, _) = serve_depth(&mut t, &png, &[]);
        assert_eq!(frame["status"], 0);
        assert_eq!(
            frame["grasps"], detected,
            "grasps over IPC differ from runtime detect"
        );
    }

    /// `serve --workspace-mask` crops depth frames as `detect --workspace-mask` crops the file.
    #[test]
    fn served_depth_frames_are_cropped_by_the_workspace_mask() {
        let mut t = Setup::new("wm");
        let (png, mask) = (t.path("depth.png"), t.path("mask.png"));
        write_depth_png(&png);
        write_mask_png(&mask, 64, 48);
        let flag = ["--workspace-mask", mask.as_str()];
        let masked = detect_depth(&t, &png, &flag);
        assert!(!masked.as_array().unwrap().is_empty());
        assert_ne!(
            masked,
            detect_depth(&t, &png, &[]),
            "the mask had no effect"
        );
        let (frame, _) = serve_depth(&mut t, &png, &flag);
        assert_eq!(frame["status"], 0);
        assert_eq!(
            frame["grasps"], masked,
            "masked grasps over IPC differ from runtime detect's"
        );
    }

    /// A depth frame of another size than serve's workspace mask is refused, and serving goes
    /// on; a mask without `--input depth` is an argument error.
    #[test]
    fn depth_frames_of_another_size_than_the_mask_are_refused() {
        let mut t = Setup::new("wn");
        let (png, mask) = (t.path("depth.png"), t.path("mask.png"));
        write_depth_png(&png);
        write_mask_png(&mask, 32, 24);
        let o = t
            .cmd(
                env!("CARGO_BIN_EXE_runtime"),
                &[
                    "serve",
                    "--model",
                    &t.path("m.safetensors"),
                    "--service",
                    &t.service,
                    "--workspace-mask",
                    &mask,
                ],
            )
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains("--input depth"), "{err}");

        let (frame, serve) = serve_depth(&mut t, &png, &["--workspace-mask", &mask]);
        assert_eq!(frame["status"], eipc::STATUS_REFUSED);
        // Every frame is refused (the controller may have connected after the first answer).
        assert!(frame["rejected"].as_u64() >= Some(1), "{frame}");
        assert!(frame["grasps"].as_array().unwrap().is_empty());
        assert!(t.alive(serve), "{}", t.log("serve.log"));
        let log = t.log("serve.log");
        assert!(
            log.contains("size 64x48 differs from the workspace mask's 32x24"),
            "{log}"
        );
    }

    /// iceoryx2 creates a service's files for its user alone; a service that others could write
    /// (here its dynamic config made world-writable, as iceoryx2's `dev_permissions` feature
    /// creates it) is refused by the ipc module, so `runtime serve` does not start on it
    /// (README.md, "Who can reach the services").
    #[test]
    fn services_that_others_could_write_are_refused() {
        use std::os::unix::fs::PermissionsExt;
        let mut t = Setup::new("p");
        let node = eipc::node_with_prefix(&t.prefix).unwrap();
        let name = eipc::cloud_service(&t.service);
        let cloud = eipc::open_pubsub::<PointCloudFrame>(&node, &name).unwrap();
        let files = eipc::access::service_files(node.config(), &cloud).unwrap();
        let mode = |p: &PathBuf| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
        assert_eq!(files.len(), 2, "{files:?}");
        assert_eq!(mode(&files[0]), 0o400, "static config {:?}", files[0]);
        assert_eq!(mode(&files[1]), 0o600, "dynamic config {:?}", files[1]);
        for dir in eipc::access::folders(node.config()) {
            assert_eq!(mode(&dir) & 0o022, 0, "{dir:?}");
        }

        std::fs::set_permissions(&files[1], std::fs::Permissions::from_mode(0o666)).unwrap();
        let Err(e) = eipc::open_pubsub::<PointCloudFrame>(&node, &name) else {
            panic!("a world-writable service was opened");
        };
        let e = e.to_string();
        assert!(e.contains("writable by anyone (mode 0666)"), "{e}");
        // `serve` opens the same service (kept alive by the node above) and refuses to start.
        let model = t.path("m.safetensors");
        let c = t.cmd(
            env!("CARGO_BIN_EXE_runtime"),
            &["serve", "--model", &model, "--service", &t.service],
        );
        let serve = t.spawn(c, "serve.log", Stdio::null());
        let (code, _) = t.finish(serve, Duration::from_secs(15));
        let log = t.log("serve.log");
        assert_eq!(code, Some(2), "{log}");
        assert!(
            log.contains("not private to this user") && log.contains(&*files[1].to_string_lossy()),
            "{log}"
        );
    }

    #[test]
    fn serve_survives_a_killed_controller() {
        let mut t = Setup::new("b");
        let serve = t.serve();
        let first = t.controller(&[], "controller1.log");
        let publisher = t.publish("30", "450");
        // Read the first controller's lines in a thread so that waiting for one is bounded.
        let out = t.children[first].stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let line = rx
            .recv_timeout(Duration::from_secs(15))
            .unwrap_or_else(|_| panic!("no frame at the first controller: {}", t.log("serve.log")));
        assert!(line.starts_with("frame "), "{line}");
        t.children[first].kill().unwrap(); // SIGKILL mid-stream: no cleanup in that process
        t.children[first].wait().unwrap();

        std::thread::sleep(Duration::from_millis(300));
        assert!(
            t.alive(serve),
            "serve died with the controller: {}",
            t.log("serve.log")
        );
        let second = t.controller(&["--once", "--json", "--give-up", "10"], "controller2.log");
        let (code, out) = t.finish(second, Duration::from_secs(12));
        assert_eq!(
            code,
            Some(0),
            "second controller: {}\nserve: {}",
            t.log("controller2.log"),
            t.log("serve.log")
        );
        assert_eq!(json(&out)["status"], 0);
        assert!(t.alive(serve), "{}", t.log("serve.log"));

        // SIGTERM: a clean shutdown with a summary and exit code 0.
        t.terminate(serve);
        let (code, _) = t.finish(serve, Duration::from_secs(5));
        assert_eq!(code, Some(0), "{}", t.log("serve.log"));
        assert!(
            t.log("serve.log").contains("served "),
            "{}",
            t.log("serve.log")
        );
        t.children[publisher].kill().unwrap();
    }

    /// SIGKILL of `serve` and of the camera stand-in mid-stream, each restarted: the others
    /// never block, the restarted process picks up, and the restarted `serve` publishes the same
    /// grasps for the same frame (stale ports of the dead process are cleaned up by iceoryx2's
    /// dead-node sweep when the new one opens the service).
    #[test]
    fn killed_serve_and_camera_restart_and_give_the_same_grasps() {
        let mut t = Setup::new("k");
        let shm = |prefix: &str| -> Vec<String> {
            std::fs::read_dir("/dev/shm")
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix) && n.ends_with(".data"))
                .collect()
        };
        let serve = t.serve();
        let served_segments = shm(&t.prefix); // the grasp publisher's, before any other process
        assert!(!served_segments.is_empty());
        let camera = t.publish("30", "3000");
        let once = &["--once", "--json", "--give-up", "10"];
        let frame = |t: &mut Setup, log: &str| {
            let c = t.controller(once, log);
            let (code, out) = t.finish(c, Duration::from_secs(12));
            assert_eq!(
                code,
                Some(0),
                "{}\nserve: {}",
                t.log(log),
                t.log("serve.log")
            );
            let j = json(&out);
            assert_eq!(j["status"], 0, "{out}");
            j["grasps"].clone()
        };
        let before = frame(&mut t, "c1.log");
        assert!(!before.as_array().unwrap().is_empty());

        t.children[serve].kill().unwrap(); // no cleanup in that process
        t.children[serve].wait().unwrap();
        std::thread::sleep(Duration::from_millis(200));
        assert!(
            t.alive(camera),
            "the camera died with serve: {}",
            t.log("publish.log")
        );
        let t0 = Instant::now();
        let serve = t.serve();
        let after = frame(&mut t, "c2.log");
        println!("serve restarted and answered in {:?}", t0.elapsed());
        assert_eq!(
            before, after,
            "a restarted serve gives other grasps for the same frame"
        );
        let left = shm(&t.prefix);
        assert!(
            served_segments.iter().all(|f| !left.contains(f)),
            "the killed serve's segments {served_segments:?} were not cleaned up: {left:?}"
        );

        t.children[camera].kill().unwrap();
        t.children[camera].wait().unwrap();
        std::thread::sleep(Duration::from_millis(200));
        assert!(
            t.alive(serve),
            "serve died with the camera: {}",
            t.log("serve.log")
        );
        let t0 = Instant::now();
        let camera = t.publish("30", "3000");
        assert_eq!(frame(&mut t, "c3.log"), before);
        println!("camera restarted, frame answered in {:?}", t0.elapsed());
        assert!(t.alive(serve) && t.alive(camera));
    }

    #[test]
    fn malformed_frames_are_refused_and_counted() {
        let mut t = Setup::new("c");
        let serve = t.serve();
        // A test-only camera and controller in this process, through the ipc module.
        let node = eipc::node_with_prefix(&t.prefix).unwrap();
        let cloud_name = eipc::cloud_service(&t.service);
        let grasp_name = eipc::grasp_service(&t.service);
        let cloud_svc = eipc::open_pubsub::<PointCloudFrame>(&node, &cloud_name).unwrap();
        let publisher = cloud_svc.publisher_builder().create().unwrap();
        let notifier = eipc::open_event(&node, &cloud_name)
            .unwrap()
            .notifier_builder()
            .create()
            .unwrap();
        let subscriber = eipc::open_pubsub::<GraspFrame>(&node, &grasp_name)
            .unwrap()
            .subscriber_builder()
            .create()
            .unwrap();
        let listener = eipc::open_event(&node, &grasp_name)
            .unwrap()
            .listener_builder()
            .create()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while cloud_svc.dynamic_config().number_of_subscribers() == 0 {
            assert!(Instant::now() < deadline, "serve never subscribed");
            std::thread::sleep(Duration::from_millis(10));
        }

        let good = cloud(4000, 7); // the cloud of the other tests: it has grasps
                                   // Sends a frame with `count` (may exceed capacity) and the given points; returns the
                                   // grasp frame that answers it as (status, count, rejected).
        let exchange = |seq: u64, count: u32, points: &[[f32; 3]]| -> (u32, u32, u32) {
            let mut s = publisher.loan_uninit().unwrap();
            let s = unsafe {
                let p = s.payload_mut().as_mut_ptr();
                (*p).seq = seq;
                (*p).stamp_ns = eipc::now_ns();
                (*p).frame_id = eipc::frame_id("test");
                (*p).count = count;
                (*p)._pad = 0;
                (std::ptr::addr_of_mut!((*p).points) as *mut [f32; 3])
                    .copy_from_nonoverlapping(points.as_ptr(), points.len());
                s.assume_init()
            };
            s.send().unwrap();
            notifier.notify().unwrap();
            let deadline = Instant::now() + Duration::from_secs(10);
            loop {
                assert!(
                    Instant::now() < deadline,
                    "no answer to frame {seq}: {}",
                    t.log("serve.log")
                );
                let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
                while let Some(g) = subscriber.receive().unwrap() {
                    if g.payload().source_seq == seq {
                        let f = g.payload();
                        return (f.status, f.count, f.rejected);
                    }
                }
            }
        };

        let over = (eipc::MAX_CLOUD_POINTS + 1) as u32;
        assert_eq!(
            exchange(0, over, &[]),
            (eipc::STATUS_REFUSED, 0, 1),
            "count over capacity"
        );
        let mut nan = good.clone();
        nan[1234][2] = f32::NAN;
        assert_eq!(
            exchange(1, nan.len() as u32, &nan),
            (eipc::STATUS_REFUSED, 0, 2),
            "NaN point"
        );
        let (status, count, rejected) = exchange(2, good.len() as u32, &good);
        assert_eq!(
            (status, rejected),
            (eipc::STATUS_OK, 2),
            "serving goes on after refusals"
        );
        assert!(count > 0);
        assert!(t.alive(serve));
        let log = t.log("serve.log");
        assert!(
            log.contains("exceeds") && log.contains("not finite"),
            "{log}"
        );
    }

    /// IPC and end-to-end latency over many frames, three processes (benches/README.md, "IPC
    /// latency"): `cargo test -p econgrasp-runtime --test integration ipc::latency -- --ignored
    /// --nocapture`; ECONGRASP_IPC_FRAMES (default 3000), ECONGRASP_IPC_RATE (Hz, default 200),
    /// ECONGRASP_IPC_SERVE_ARGS and ECONGRASP_IPC_CONTROLLER_ARGS (extra flags).
    #[test]
    #[ignore]
    fn latency() {
        let var = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
        let (frames, rate) = (
            var("ECONGRASP_IPC_FRAMES", "3000"),
            var("ECONGRASP_IPC_RATE", "200"),
        );
        // Extra flags, e.g. ECONGRASP_IPC_CONTROLLER_ARGS="--spin-us 0 --cpu-wake-us 0".
        let (serve_args, controller_args) = (
            var("ECONGRASP_IPC_SERVE_ARGS", ""),
            var("ECONGRASP_IPC_CONTROLLER_ARGS", ""),
        );
        let mut t = Setup::sized("lat", 1024, 64, 1500);
        let serve = t.serve_with(&serve_args.split_whitespace().collect::<Vec<_>>());
        let mut args = vec!["--frames", &frames, "--give-up", "20", "--timeout", "5"];
        args.extend(controller_args.split_whitespace());
        let c = t.controller(&args, "controller.log");
        std::thread::sleep(Duration::from_millis(300));
        // The camera runs until the controller has its frames (serve may be slower than `rate`:
        // then it skips frames and end-to-end includes the wait for the frame in progress).
        let camera = t.publish(&rate, "100000000");
        let (code, out) = t.finish(c, Duration::from_secs(600));
        t.children[camera].kill().unwrap();
        assert_eq!(
            code,
            Some(0),
            "{}\n{}\n{}",
            t.log("controller.log"),
            t.log("serve.log"),
            t.log("publish.log")
        );
        t.terminate(serve);
        let _ = t.finish(serve, Duration::from_secs(5));
        println!("latency: {}", out.trim());
        println!("serve: {}", t.log("serve.log").lines().last().unwrap_or(""));
    }

    // ---- Where the IPC time goes (benches/README.md, "IPC latency") ----
    //
    // `wake_probe` receives in this process from a sender child (this test binary again, running
    // `wake_probe_sender`): sporadic one-way messages at a fixed rate, each stamped just before it
    // is sent; the receiver stamps it when it holds it. Same clock as the controller
    // (`ipc::now_ns`, CLOCK_REALTIME through the vDSO, one clock for all processes).

    /// How the receiver waits.
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    enum Probe {
        /// The platform floor: a Unix datagram socket (the kernel wake-up under iceoryx2's event
        /// service), receiver asleep in `recv` with a 100 ms timeout.
        UdsSleep,
        /// Same socket, receiver spinning on a non-blocking `recv` (one core busy).
        UdsSpin,
        /// iceoryx2 publish-subscribe, receiver spinning on `Subscriber::receive` (no event).
        Ix2Poll,
        /// `Listener::timed_wait`, then `Node::wait(0)` (a `nanosleep(0)`), then `receive`: the
        /// controller's and serve's wait before this probe existed.
        Ix2NodeWait,
        /// `ipc::wait` (`timed_wait` plus the flag check), then `receive`: the path now.
        Ix2Listener,
        /// `ipc::Waiter` with `ipc::SPIN_DEFAULT`: the controller's and serve's default.
        Ix2Waiter,
        /// A `WaitSet` with the listener attached.
        Ix2WaitSet,
    }

    impl Probe {
        fn parse(s: &str) -> Probe {
            match s {
                "uds-sleep" => Probe::UdsSleep,
                "uds-spin" => Probe::UdsSpin,
                "ix2-poll" => Probe::Ix2Poll,
                "ix2-nodewait" => Probe::Ix2NodeWait,
                "ix2-listener" => Probe::Ix2Listener,
                "ix2-waiter" => Probe::Ix2Waiter,
                "ix2-waitset" => Probe::Ix2WaitSet,
                _ => panic!("unknown probe {s}"),
            }
        }
        fn uds(self) -> bool {
            matches!(self, Probe::UdsSleep | Probe::UdsSpin)
        }
    }

    /// This thread's CPU time so far (ns, from /proc/thread-self/schedstat).
    fn thread_cpu_ns() -> u64 {
        std::fs::read_to_string("/proc/thread-self/schedstat")
            .ok()
            .and_then(|s| s.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    }

    /// Sends `frames` stamped messages at `rate` Hz, when started by `wake_probe`
    /// (ECONGRASP_WAKE_SENDER="uds|ix2 ADDRESS RATE FRAMES BUSY"); otherwise does nothing.
    /// BUSY > 0 starts that many threads that spin meanwhile (a busy `runtime serve`).
    #[test]
    #[ignore]
    fn wake_probe_sender() {
        let Ok(spec) = std::env::var("ECONGRASP_WAKE_SENDER") else {
            return;
        };
        let f: Vec<&str> = spec.split(' ').collect();
        let (kind, addr) = (f[0], f[1]);
        let rate: f64 = f[2].parse().unwrap();
        let frames: u64 = f[3].parse().unwrap();
        let busy: usize = f[4].parse().unwrap();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        for _ in 0..busy {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    for _ in 0..10_000 {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                }
            });
        }
        let period = Duration::from_secs_f64(1.0 / rate);
        let pace = |start: Instant, i: u64| {
            let next = start + period.mul_f64((i + 1) as f64);
            if let Some(w) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(w);
            }
        };
        if kind == "uds" {
            let sock = std::os::unix::net::UnixDatagram::unbound().unwrap();
            std::thread::sleep(Duration::from_millis(100));
            let start = Instant::now();
            for i in 0..frames {
                sock.send_to(&eipc::now_ns().to_ne_bytes(), addr).unwrap();
                pace(start, i);
            }
        } else {
            let (prefix, service) = addr.split_once(',').unwrap();
            let node = eipc::node_with_prefix(prefix).unwrap();
            let svc = eipc::open_pubsub::<GraspFrame>(&node, service).unwrap();
            let publisher = svc
                .publisher_builder()
                .max_loaned_samples(2)
                .create()
                .unwrap();
            let notifier = eipc::open_event(&node, service)
                .unwrap()
                .notifier_builder()
                .create()
                .unwrap();
            let deadline = Instant::now() + Duration::from_secs(10);
            while svc.dynamic_config().number_of_subscribers() == 0 {
                assert!(Instant::now() < deadline, "no subscriber");
                std::thread::sleep(Duration::from_millis(5));
            }
            std::thread::sleep(Duration::from_millis(100));
            let mut costs = Vec::with_capacity(frames as usize);
            let start = Instant::now();
            for i in 0..frames {
                // As `runtime serve` publishes: every field and all 256 rows written in place.
                let mut s = publisher.loan_uninit().unwrap();
                let (s, stamp) = unsafe {
                    let p = s.payload_mut().as_mut_ptr();
                    (*p).seq = i;
                    (*p).source_seq = i;
                    (*p).source_stamp_ns = 0;
                    (*p).compute_ns = 0;
                    (*p).count = 1;
                    (*p).skipped = 0;
                    (*p).rejected = 0;
                    (*p).status = eipc::STATUS_OK;
                    for row in (*p).grasps.iter_mut() {
                        *row = [i as f32; 17];
                    }
                    (*p).publish_stamp_ns = eipc::now_ns();
                    (s.assume_init(), (*p).publish_stamp_ns)
                };
                s.send().unwrap();
                let sent = eipc::now_ns();
                notifier.notify().unwrap();
                let notified = eipc::now_ns();
                costs.push((sent - stamp, notified - sent));
                pace(start, i);
            }
            let q = |f: fn(&(u64, u64)) -> u64| {
                let mut v: Vec<f64> = costs.iter().map(|c| f(c) as f64 * 1e-3).collect();
                v.sort_by(f64::total_cmp);
                (
                    econgrasp_runtime::bench::percentile(&v, 50.0),
                    econgrasp_runtime::bench::percentile(&v, 99.0),
                )
            };
            eprintln!(
                "sender: stamp->sent p50/p99 {:.1?} µs, notify {:.1?} µs",
                q(|c| c.0),
                q(|c| c.1)
            );
            // A departing publisher takes its unread samples with it.
            std::thread::sleep(Duration::from_millis(300));
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Latencies (µs) of one probe run, the receiver's CPU share (%) and the waiter's spin hits
    /// and spins.
    fn probe_once(
        probe: Probe,
        spin: Duration,
        rate: f64,
        frames: usize,
        busy: usize,
        tag: &str,
    ) -> (Vec<f64>, f64, (u64, u64)) {
        let prefix = format!("egw{}{tag}_", std::process::id());
        let service = format!("econgrasp_wake/{prefix}");
        let sock_path = std::env::temp_dir().join(format!("{prefix}.sock"));
        let addr = if probe.uds() {
            sock_path.to_string_lossy().into_owned()
        } else {
            format!("{prefix},{service}")
        };
        let spec = format!(
            "{} {addr} {rate} {frames} {busy}",
            if probe.uds() { "uds" } else { "ix2" }
        );
        let mut lat = Vec::with_capacity(frames);
        let timeout = Duration::from_secs_f64(frames as f64 / rate + 15.0);
        let spawn = || {
            Command::new(std::env::current_exe().unwrap())
                .args([
                    "--exact",
                    "ipc::wake_probe_sender",
                    "--ignored",
                    "--nocapture",
                ])
                .env("ECONGRASP_WAKE_SENDER", &spec)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .spawn()
                .unwrap()
        };
        let mut child;
        let (cpu0, wall0);
        let mut spins = (0, 0);
        if probe.uds() {
            let _ = std::fs::remove_file(&sock_path);
            let sock = std::os::unix::net::UnixDatagram::bind(&sock_path).unwrap();
            let mut buf = [0u8; 8];
            if probe == Probe::UdsSpin {
                sock.set_nonblocking(true).unwrap();
            } else {
                sock.set_read_timeout(Some(Duration::from_millis(100)))
                    .unwrap();
            }
            child = spawn();
            let end = Instant::now() + timeout;
            (cpu0, wall0) = (thread_cpu_ns(), Instant::now());
            while lat.len() < frames && Instant::now() < end {
                if let Ok(8) = sock.recv(&mut buf) {
                    let now = eipc::now_ns();
                    lat.push(now.saturating_sub(u64::from_ne_bytes(buf)) as f64 * 1e-3);
                }
            }
            let _ = std::fs::remove_file(&sock_path);
        } else {
            let node = eipc::node_with_prefix(&prefix).unwrap();
            let sub = eipc::open_pubsub::<GraspFrame>(&node, &service)
                .unwrap()
                .subscriber_builder()
                .create()
                .unwrap();
            let event = eipc::open_event(&node, &service).unwrap();
            let listener =
                (probe != Probe::Ix2Poll).then(|| event.listener_builder().create().unwrap());
            child = spawn();
            let end = Instant::now() + timeout;
            let take = |lat: &mut Vec<f64>| {
                while let Some(s) = sub.receive().unwrap() {
                    let now = eipc::now_ns();
                    lat.push(now.saturating_sub(s.payload().publish_stamp_ns) as f64 * 1e-3);
                }
            };
            (cpu0, wall0) = (thread_cpu_ns(), Instant::now());
            match probe {
                Probe::Ix2Poll => {
                    while lat.len() < frames && Instant::now() < end {
                        take(&mut lat);
                    }
                }
                Probe::Ix2NodeWait => {
                    let l = listener.as_ref().unwrap();
                    while lat.len() < frames && Instant::now() < end {
                        let _ = l.timed_wait(|_| {}, Duration::from_millis(100));
                        let _ = node.wait(Duration::ZERO);
                        take(&mut lat);
                    }
                }
                Probe::Ix2Listener => {
                    let l = listener.as_ref().unwrap();
                    let mut after_wake = Vec::with_capacity(frames);
                    while lat.len() < frames && Instant::now() < end {
                        eipc::wait(&node, l, Duration::from_millis(100)).unwrap();
                        let woke = Instant::now();
                        let n = lat.len();
                        take(&mut lat);
                        if lat.len() > n {
                            after_wake.push(woke.elapsed().as_nanos() as f64 * 1e-3);
                        }
                    }
                    after_wake.sort_by(f64::total_cmp);
                    println!(
                        "listener: wait returned -> sample held p50 {:.1} µs, p99 {:.1} µs",
                        econgrasp_runtime::bench::percentile(&after_wake, 50.0),
                        econgrasp_runtime::bench::percentile(&after_wake, 99.0)
                    );
                }
                Probe::Ix2Waiter => {
                    let l = listener.as_ref().unwrap();
                    let mut waiter = eipc::Waiter::new(spin, l).unwrap();
                    while lat.len() < frames && Instant::now() < end {
                        waiter
                            .wait(&node, l, Duration::from_millis(100), || {
                                sub.has_samples().unwrap_or(false)
                            })
                            .unwrap();
                        take(&mut lat);
                    }
                    spins = (waiter.hits, waiter.spins);
                    let (p, j, l) = waiter.estimates_us();
                    println!(
                        "waiter: period {p:.0} µs, jitter {j:.0} µs, sleep lateness {l:.0} µs"
                    );
                }
                Probe::Ix2WaitSet => {
                    let l = listener.as_ref().unwrap();
                    let ws = WaitSetBuilder::new()
                        .create::<iceoryx2::service::ipc::Service>()
                        .unwrap();
                    let guard = ws.attach_notification(l).unwrap();
                    while lat.len() < frames && Instant::now() < end {
                        ws.wait_and_process_once_with_timeout(
                            |id| {
                                if id.has_event_from(&guard) {
                                    let _ = l.try_wait(|_| {});
                                    take(&mut lat);
                                }
                                CallbackProgression::Continue
                            },
                            Duration::from_millis(100),
                        )
                        .unwrap();
                    }
                }
                Probe::UdsSleep | Probe::UdsSpin => unreachable!(),
            }
        }
        let cpu = (thread_cpu_ns() - cpu0) as f64 / wall0.elapsed().as_nanos() as f64 * 100.0;
        // The sender exits on its own after a short linger (killing it would leave its ports).
        let deadline = Instant::now() + Duration::from_secs(5);
        while child.try_wait().unwrap().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
        sweep_ipc_files(&prefix);
        (lat, cpu, spins)
    }

    /// Wake-up latency of one-way messages between two processes, by how the receiver waits:
    /// the platform floor (a Unix datagram socket, asleep or spinning), iceoryx2 with a spinning
    /// receiver, and iceoryx2's event paths. `cargo test -p econgrasp-runtime --test integration
    /// ipc::wake_probe -- --ignored --nocapture --exact`. ECONGRASP_WAKE_FRAMES (per probe and
    /// rate, default 2000), ECONGRASP_WAKE_RATES (Hz, default "100,20"), ECONGRASP_WAKE_ROUNDS
    /// (probes interleaved in this many rounds, default 4), ECONGRASP_WAKE_PROBES (default all;
    /// each `NAME[:SPIN_US][+qos]`, e.g. `ix2-waiter:1000` or `uds-sleep+qos`: a 0 µs
    /// `/dev/cpu_dma_latency` request held during that probe, idle CPUs poll instead of halting),
    /// ECONGRASP_WAKE_BUSY (spinning threads in the sender, default 0), ECONGRASP_WAKE_QOS=1 (the
    /// request held for the whole run).
    #[test]
    #[ignore]
    fn wake_probe() {
        let var = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
        let frames: usize = var("ECONGRASP_WAKE_FRAMES", "2000").parse().unwrap();
        let rounds: usize = var("ECONGRASP_WAKE_ROUNDS", "4").parse().unwrap();
        let busy: usize = var("ECONGRASP_WAKE_BUSY", "0").parse().unwrap();
        let rates: Vec<f64> = var("ECONGRASP_WAKE_RATES", "100,20")
            .split(',')
            .map(|r| r.parse().unwrap())
            .collect();
        // "PROBE[:SPIN_US][+qos]": the waiter's spin budget, and a 0 µs PM QoS request held
        // during that probe only.
        let probes: Vec<(String, Probe, Duration, bool)> = var(
            "ECONGRASP_WAKE_PROBES",
            "uds-sleep,uds-spin,ix2-poll,ix2-nodewait,ix2-listener,ix2-waiter,ix2-waitset",
        )
        .split(',')
        .map(|label| {
            let (rest, qos) = match label.strip_suffix("+qos") {
                Some(r) => (r, true),
                None => (label, false),
            };
            let (name, spin) = match rest.split_once(':') {
                Some((n, us)) => (n, Duration::from_micros(us.parse().unwrap())),
                None => (rest, eipc::SPIN_DEFAULT),
            };
            (label.to_string(), Probe::parse(name), spin, qos)
        })
        .collect();
        let _qos = (var("ECONGRASP_WAKE_QOS", "0") == "1")
            .then(|| eipc::CpuWakeLatency::request(Duration::ZERO).unwrap());
        let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
        println!(
            "wake probe: {frames} frames per probe and rate in {rounds} rounds, busy {busy}, qos {}, loadavg {}",
            _qos.is_some(),
            load.trim()
        );
        println!("| probe | rate Hz | frames | p50 µs | p90 µs | p99 µs | p99.9 µs | max µs | receiver CPU % | spin hits/spins |");
        println!("|---|---|---|---|---|---|---|---|---|---|");
        for &rate in &rates {
            let mut all: Vec<(Vec<f64>, f64, (u64, u64))> =
                vec![(Vec::new(), 0.0, (0, 0)); probes.len()];
            for round in 0..rounds {
                for (i, (_, p, spin, qos)) in probes.iter().enumerate() {
                    let _qos = qos.then(|| eipc::CpuWakeLatency::request(Duration::ZERO).unwrap());
                    let (lat, cpu, (hits, spins)) = probe_once(
                        *p,
                        *spin,
                        rate,
                        frames / rounds,
                        busy,
                        &format!("{i}r{round}"),
                    );
                    all[i].0.extend(lat);
                    all[i].1 += cpu / rounds as f64;
                    all[i].2 .0 += hits;
                    all[i].2 .1 += spins;
                }
            }
            for (i, (lat, cpu, (hits, spins))) in all.iter_mut().enumerate() {
                lat.sort_by(f64::total_cmp);
                let q = |p| econgrasp_runtime::bench::percentile(lat, p);
                println!(
                    "| {} | {rate} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {hits}/{spins} |",
                    probes[i].0,
                    lat.len(),
                    q(50.0),
                    q(90.0),
                    q(99.0),
                    q(99.9),
                    lat.last().copied().unwrap_or(f64::NAN),
                    cpu
                );
            }
        }
        println!(
            "loadavg after: {}",
            std::fs::read_to_string("/proc/loadavg")
                .unwrap_or_default()
                .trim()
        );
    }
}

/// `runtime bench` end to end on a small model written here: JSON fields, zero allocations per
/// frame after warm-up, finite numbers; and the `--compare-int8` report.
mod bench {
    use econgrasp_runtime::kernels;
    use econgrasp_runtime::model_format::{self, ArchConfig, Quantization};
    use std::path::PathBuf;
    use std::process::Command;

    /// A small edge-architecture model file (few points and seeds: fast in the dev profile).
    fn small_model_file(quant: Quantization, test: &str) -> PathBuf {
        let arch = ArchConfig {
            num_points: 3000,
            num_seeds: 64,
            ..ArchConfig::edge()
        };
        let header = model_format::new_header("edge", &arch, quant);
        let (bytes, _) =
            model_format::model_bytes(&header, &mut model_format::test_weights).unwrap();
        let dir = std::env::temp_dir().join(format!("econgrasp-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // One file per test: the tests run in parallel.
        let path = dir.join(format!("{test}-{}.safetensors", quant.as_str()));
        std::fs::write(&path, bytes).unwrap();
        path
    }

    fn bench_json(args: &[&str]) -> serde_json::Value {
        let out = Command::new(env!("CARGO_BIN_EXE_runtime"))
            .arg("bench")
            .args(args)
            .arg("--json")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "bench {args:?} failed: {}{stdout}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"))
    }

    fn finite(v: &serde_json::Value, key: &str) -> f64 {
        let x = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing in {v}"));
        assert!(x.is_finite(), "{key} = {x}");
        x
    }

    /// `runtime probe` times its fixed workloads back to back and reports both parts; a
    /// meaningless duration is refused with the reason.
    #[test]
    fn probe_reports_the_hosts_jitter() {
        let run = |args: &[&str]| {
            Command::new(env!("CARGO_BIN_EXE_runtime"))
                .arg("probe")
                .args(args)
                .output()
                .unwrap()
        };
        let out = run(&["--seconds", "0.2", "--threads", "1", "--json"]);
        assert!(out.status.success(), "{out:?}");
        let v: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        let n = v["probes"].as_u64().unwrap();
        assert!(n > 0, "{v}");
        for part in ["vector", "scalar"] {
            assert_eq!(v[format!("{part}_ms")].as_array().unwrap().len() as u64, n);
            assert!(finite(&v[part]["summary_ms"], "p50") > 0.0);
            assert!(finite(&v[part], "p99_over_p50") >= 1.0);
            let share = finite(&v[part], "slow_share");
            assert!((0.0..=1.0).contains(&share));
        }
        let out = run(&["--seconds", "0"]);
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("--seconds"));
    }

    /// `--lock-memory` either locks (the bench then still allocates nothing per frame and stays
    /// within its RSS limit: pages are locked as touched, not all at once) or, without the
    /// privilege, fails at start with the reason and the limit to raise.
    #[test]
    fn bench_locks_memory_or_says_why_not() {
        let model = small_model_file(Quantization::Int8PerChannel, "lock");
        let out = Command::new(env!("CARGO_BIN_EXE_runtime"))
            .args(["bench", "--model", model.to_str().unwrap()])
            .args(["--frames", "3", "--warmup", "1", "--lock-memory", "--json"])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        if !out.status.success() {
            assert!(stderr.contains("ulimit -l"), "{stderr}");
            return;
        }
        let v: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        assert!(v["locked_mappings_bytes"].as_u64().unwrap() > 0, "{v}");
        assert_eq!(v["allocations_per_frame"].as_f64(), Some(0.0));
        assert_eq!(v["rss_within_limit"], true, "{v}");
    }

    /// The soak form: `--seconds` stops the measured frames (before `--frames`), `--rss-every`
    /// samples the resident set between frames without allocating; nonsense values are refused.
    #[test]
    fn bench_soak_stops_on_time_and_samples_memory() {
        let model = small_model_file(Quantization::Int8PerChannel, "soak");
        let m = model.to_str().unwrap();
        let v = bench_json(&[
            "--model",
            m,
            "--seconds",
            "0.5",
            "--frames",
            "100000",
            "--rss-every",
            "2",
            "--warmup",
            "1",
        ]);
        let frames = v["frames"].as_u64().unwrap();
        assert!((1..100_000).contains(&frames), "{v}");
        assert!(finite(&v, "measured_seconds") >= 0.5, "{v}");
        assert_eq!(v["allocations_per_frame"].as_f64(), Some(0.0), "{v}");
        let samples = v["rss_samples"].as_array().unwrap();
        assert_eq!(samples.len() as u64, frames.div_ceil(2), "{v}");
        assert!(samples.iter().all(|s| s[2].as_u64().unwrap() > 0), "{v}");
        assert!(v["rss_growth_bytes"].as_u64().is_some(), "{v}");
        for bad in [["--seconds", "0"], ["--rss-every", "0"]] {
            let out = Command::new(env!("CARGO_BIN_EXE_runtime"))
                .args(["bench", "--model", m])
                .args(bad)
                .output()
                .unwrap();
            assert!(!out.status.success());
            assert!(String::from_utf8_lossy(&out.stderr).contains(bad[0]));
        }
    }

    #[test]
    fn bench_reports_stages_without_allocating() {
        for quant in [Quantization::F32, Quantization::Int8PerChannel] {
            let model = small_model_file(quant, "stages");
            // The host probe on one of the two runs: it must not allocate either.
            let probe = quant == Quantization::Int8PerChannel;
            let mut args = vec![
                "--model",
                model.to_str().unwrap(),
                "--frames",
                "4",
                "--warmup",
                "2",
                "--all-seeds",
                "--nms",
                "--collision",
                "--threads",
                "2",
            ];
            if probe {
                args.push("--host-probe");
            }
            let v = bench_json(&args);
            assert_eq!(v["allocations_per_frame"].as_f64(), Some(0.0), "{v}");
            assert_eq!(v["allocations_total"].as_u64(), Some(0));
            assert_eq!(v["quantization"], quant.as_str());
            assert_eq!(
                v["stats"]["seeds"].as_u64(),
                Some(64),
                "--all-seeds keeps all M"
            );
            assert_eq!(v["threads"].as_u64(), Some(2));
            assert!(v["kernel_path"].as_str().is_some_and(|s| !s.is_empty()));
            // Every kernel family's body, each one this CPU runs (the bench runs in its own
            // process: `ECONGRASP_KERNEL` decides there as here).
            let paths = v["kernel_paths"].as_object().expect("kernel_paths");
            assert_eq!(paths.len(), kernels::KERNEL_FAMILIES.len(), "{paths:?}");
            for (family, body) in kernels::kernel_paths() {
                assert_eq!(paths[family].as_str(), Some(body), "{family}");
                assert!(kernels::body_supported(body), "{family}: {body}");
            }
            assert!(v["cpu"].as_str().is_some());
            let stages = v["stages"].as_array().unwrap();
            let names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
            for want in [
                "crop+sample",
                "voxelize",
                "backbone/kernel maps",
                "backbone/enc s16",
                "heads/attn16",
                "decode",
                "collision",
                "nms",
                "total",
            ] {
                assert!(names.contains(&want), "{want} not in {names:?}");
            }
            for s in stages {
                for k in ["p50_ms", "p90_ms", "p99_ms"] {
                    assert!(finite(s, k) >= 0.0, "{s}");
                }
                assert!(s["p50_ms"].as_f64() <= s["p99_ms"].as_f64());
            }
            let total = &v["total_ms"];
            assert!(finite(total, "p50") > 0.0);
            assert!(finite(&v, "p99_over_p50") >= 1.0);
            // Every measured frame in order: the wall time, and the process's CPU time.
            let wall = v["frame_ms"].as_array().unwrap();
            let cpu = v["frame_cpu_ms"].as_array().unwrap();
            assert_eq!((wall.len(), cpu.len()), (4, 4));
            let max = wall.iter().map(|x| x.as_f64().unwrap()).fold(0.0, f64::max);
            assert_eq!(max, finite(total, "max"));
            assert!(cpu.iter().all(|x| x.as_f64().is_some_and(|c| c > 0.0)));
            // One probe time per measured frame with --host-probe, none without.
            for key in ["probe_ms", "probe_scalar_ms"] {
                let probes = v[key].as_array().unwrap();
                assert_eq!(probes.len(), if probe { 4 } else { 0 });
                assert!(probes.iter().all(|x| x.as_f64().is_some_and(|p| p > 0.0)));
            }
            assert_eq!(v["probe_summary_ms"].is_null(), !probe, "{v}");
            assert_eq!(v["probe_scalar_summary_ms"].is_null(), !probe, "{v}");
            assert_eq!(v["slow_frames"].is_null(), !probe, "{v}");
            if probe {
                let slow = v["slow_frames"]["frames"].as_u64().unwrap();
                // Of 4 frames only the 2 above the (nearest-rank) p50 can be slow.
                assert!(slow <= 2, "{v}");
            }
            assert!(finite(&v, "gflop_per_frame") > 0.0);
            assert!(finite(&v, "gflops_achieved") > 0.0);
            assert!(v["peak_rss_bytes"].as_u64().unwrap() > 0);
            let mb = v["model_bytes"].as_u64().unwrap();
            assert_eq!(mb, std::fs::metadata(&model).unwrap().len());
            assert_eq!(
                v["rss_limit_bytes"].as_u64(),
                Some(2 * mb + 64 * 1024 * 1024)
            );
            assert!(v["rss_within_limit"].is_boolean());
            println!(
                "{}: total p50 {:.2} ms, {:.3} GFLOP, kernels {}",
                quant.as_str(),
                total["p50"],
                v["gflop_per_frame"],
                v["kernel_path"]
            );
        }
    }

    #[test]
    fn bench_compares_int8_with_f32() {
        let model = small_model_file(Quantization::F32, "int8");
        let v = bench_json(&["--model", model.to_str().unwrap(), "--compare-int8"]);
        let r = &v["report"];
        let layers = r["layers"].as_array().unwrap();
        let names: Vec<&str> = layers
            .iter()
            .map(|l| l["layer"].as_str().unwrap())
            .collect();
        for want in [
            "backbone.stem",
            "backbone.final",
            "view.score",
            "grasp_head.score",
        ] {
            assert!(names.contains(&want), "{want} not in {names:?}");
        }
        for l in layers {
            let rel = finite(l, "rel_max_abs");
            assert!((0.0..1.0).contains(&rel), "{l}");
        }
        // The stem sees only the weight rounding (0.4 % per weight, summed over neighbours).
        assert!(
            layers[0]["rel_max_abs"].as_f64().unwrap() < 0.05,
            "{}",
            layers[0]
        );
        let g = &r["grasps"];
        assert_eq!(g["seeds"].as_u64(), Some(64));
        for k in [
            "same_view",
            "same_angle",
            "same_depth",
            "same_all",
            "top50_overlap",
        ] {
            assert!((0.0..=1.0).contains(&finite(g, k)), "{k}: {g}");
        }
        assert!(finite(g, "score_max_abs") >= 0.0 && finite(g, "width_max_abs") >= 0.0);
        assert!(!r["weight_errors"].as_array().unwrap().is_empty());
    }
}

/// Every input a fuzz target crashed on (`runtime/fuzz/regressions/<target>/`, kept by
/// `runtime/fuzz/run.sh`) and the seed corpus, replayed through the targets' bodies: none may
/// panic.
mod fuzz_regressions {
    #[test]
    fn fuzz_regressions_and_seeds_do_not_panic() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
        let replayed = econgrasp_runtime::fuzz::replay(&root, &econgrasp_runtime::fuzz::TARGETS);
        assert!(replayed > 0, "no seeds under {}", root.display());
    }

    /// What the fuzzer found (`regressions/png/oom-*`, whose CRCs only a fuzzing build ignores):
    /// a PNG header asking for 100,000 × 100,000 16-bit pixels is refused before anything is
    /// allocated (an allocation of 20 GB may succeed where memory is overcommitted, so the
    /// replay above cannot show it).
    #[test]
    fn a_png_claiming_gigapixels_is_refused_before_allocating() {
        fn crc32(b: &[u8]) -> u32 {
            let mut c = !0u32;
            for &x in b {
                c ^= x as u32;
                for _ in 0..8 {
                    c = if c & 1 != 0 {
                        0xEDB8_8320 ^ (c >> 1)
                    } else {
                        c >> 1
                    };
                }
            }
            !c
        }
        let chunk = |t: &[u8], d: &[u8]| {
            let mut v = (d.len() as u32).to_be_bytes().to_vec();
            v.extend_from_slice(t);
            v.extend_from_slice(d);
            v.extend_from_slice(&crc32(&[t, d].concat()).to_be_bytes());
            v
        };
        let mut ihdr = 100_000u32.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&100_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[16, 0, 0, 0, 0]); // 16-bit grayscale
        let png = [
            &b"\x89PNG\r\n\x1a\n"[..],
            &chunk(b"IHDR", &ihdr),
            &chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]),
            &chunk(b"IEND", &[]),
        ]
        .concat();
        let e = econgrasp_runtime::input::parse_depth_png(&png).unwrap_err();
        assert!(e.contains("claims 100000x100000"), "{e}");
    }
}
