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
