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
