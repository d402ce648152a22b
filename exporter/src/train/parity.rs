//! Parity of the candle network with the runtime: a network with non-trivial BatchNorm
//! statistics, exported to an f32 model file, gives in the runtime the backbone features and head
//! outputs that the candle model's eval-mode forward gives (spec: what ships is what trained).

#[cfg(test)]
mod tests {
    use crate::export::write_net;
    use crate::train::batch::{Sample, Voxelized, Voxelizing};
    use crate::train::net::tests::rand_tensor;
    use crate::train::net::Net;
    use crate::train::step::heads_eval;
    use candle_core::{Device, Tensor};
    use econgrasp_runtime::backbone::{Backbone, BackboneWorkspace, STAGES};
    use econgrasp_runtime::fps::{Fps, Seeds};
    use econgrasp_runtime::heads::{argmax, Heads, HeadsWorkspace};
    use econgrasp_runtime::model_format::{ArchConfig, Model, Quantization};
    use econgrasp_runtime::rng::SplitMix64;
    use std::collections::HashMap;

    /// A table-top-like cloud: a plane and three spheres, `n` points, camera frame (z ≈ 0.6 m).
    fn scene(n: usize) -> Vec<[f32; 3]> {
        let mut rng = SplitMix64::new(21);
        let mut u = || rng.unit_f64() as f32;
        (0..n)
            .map(|i| match i % 4 {
                0 => [u() * 0.3 - 0.15, u() * 0.3 - 0.15, 0.65],
                k => {
                    let c = [[-0.06, 0.0, 0.6], [0.05, 0.04, 0.61], [0.03, -0.07, 0.62]][k - 1];
                    let (a, b) = (u() * std::f32::consts::TAU, u() * 2.0 - 1.0);
                    let r = 0.03 + 0.01 * k as f32;
                    let s = (1.0 - b * b).sqrt();
                    [
                        c[0] + r * s * a.cos(),
                        c[1] + r * s * a.sin(),
                        c[2] - r * b.abs(),
                    ]
                }
            })
            .collect()
    }

    fn max_abs(v: &[f32]) -> f32 {
        v.iter().fold(0f32, |a, &x| a.max(x.abs()))
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let tol = 1e-4 * max_abs(want).max(1e-6);
        let worst = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst <= tol, "{what}: max |diff| {worst} > {tol}");
    }

    /// An edge network with non-trivial BatchNorm statistics and affine terms (so folding is
    /// tested), the test cloud and its voxelization.
    fn net_and_scene() -> (ArchConfig, Net, Vec<[f32; 3]>, Voxelized) {
        let cfg = ArchConfig::edge();
        let net = Net::new(&cfg, 11).unwrap();
        let mut rng = SplitMix64::new(3);
        for (_, bn) in net.batch_norms() {
            let c = bn.stats.borrow().mean.len();
            let mut s = bn.stats.borrow_mut();
            for j in 0..c {
                s.mean[j] = (rng.unit_f64() as f32 - 0.5) * 0.2;
                s.var[j] = 0.5 + rng.unit_f64() as f32;
            }
            bn.gamma
                .set(&rand_tensor(&mut rng, &[c], 0.3).affine(1.0, 1.0).unwrap())
                .unwrap();
            bn.beta.set(&rand_tensor(&mut rng, &[c], 0.1)).unwrap();
        }
        let points = scene(cfg.num_points);
        let sample = Sample {
            scene: 0,
            objectness: vec![0; points.len()],
            graspness: vec![0.0; points.len()],
            points: points.clone(),
            poses: vec![],
            flipped: false,
        };
        let vox = Voxelizing::new(&cfg)
            .run(std::slice::from_ref(&sample))
            .unwrap();
        (cfg, net, points, vox)
    }

    fn export_f32(net: &Net, tag: &str) -> (std::path::PathBuf, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("econgrasp-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("edge.f32.safetensors");
        write_net(
            &path,
            net,
            "edge",
            Quantization::F32,
            serde_json::json!({"steps": 7}),
            "test",
        )
        .unwrap();
        (dir, path)
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// Starting from an exported f32 file (`train --init MODEL`): the unfolded network computes
    /// what the file computes in eval mode, and its first train-mode forward, which sets the
    /// BatchNorms from that batch, computes the same too.
    #[test]
    fn a_network_started_from_an_exported_file_computes_what_it_computes() {
        let (cfg, net, _, vox) = net_and_scene();
        let want = net.backbone(&vox.maps, false).unwrap();
        let (dir, path) = export_f32(&net, "unfold");
        let (again, from) = crate::train::checkpoint::init_from_model(&path, &cfg).unwrap();
        assert_eq!(from.steps, 7);
        let eval = again.backbone(&vox.maps, false).unwrap();
        let train = again.backbone(&vox.maps, true).unwrap();
        let after = again.backbone(&vox.maps, false).unwrap();
        for (s, w) in want.iter().enumerate() {
            let w = values(w);
            assert_close(&values(&eval[s]), &w, &format!("eval, stage {s}"));
            assert_close(
                &values(&train[s]),
                &w,
                &format!("first train forward, stage {s}"),
            );
            assert_close(&values(&after[s]), &w, &format!("eval after it, stage {s}"));
        }
        // An int8 file is refused: its weights are rounded.
        let int8 = dir.join("edge.int8.safetensors");
        write_net(
            &int8,
            &net,
            "edge",
            Quantization::Int8PerChannel,
            serde_json::json!({}),
            "t",
        )
        .unwrap();
        let err = crate::train::checkpoint::init_from_model(&int8, &cfg)
            .err()
            .unwrap();
        assert!(err.to_string().contains("f32 export"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn exported_f32_model_runs_like_the_candle_model() {
        let (cfg, net, points, vox) = net_and_scene();
        let stages = net.backbone(&vox.maps, false).unwrap();

        let (dir, path) = export_f32(&net, "parity");
        let model = Model::load(&path).unwrap();
        let backbone = Backbone::new(&cfg, &mut &model).unwrap();
        let mut bws = BackboneWorkspace::new(&cfg, cfg.num_points);
        let mut voxelizer =
            econgrasp_runtime::voxel::Voxelizer::new(cfg.num_points, cfg.num_points);
        voxelizer.voxelize(&points, cfg.voxel_size).unwrap();
        let coords = voxelizer.coords().to_vec();
        backbone.forward(&mut bws, &coords).unwrap();
        // Stages stem..block8 in the coordinate sets' order (the same hierarchy on both sides).
        for (s, name) in STAGES.iter().enumerate().take(9) {
            let (_, want) = bws.stage(name).unwrap();
            let got = stages[s].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_close(&got, want, name);
        }
        // The final features, matched by coordinate (the runtime's are in input order).
        let f = cfg.feat_dim;
        let row: HashMap<[i32; 3], usize> = vox
            .level0_coords
            .iter()
            .enumerate()
            .map(|(r, &c)| (c, r))
            .collect();
        let fin = stages[9].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (rc, rf) = bws.stage("final").unwrap();
        let got: Vec<f32> = rc
            .iter()
            .flat_map(|c| fin[row[c] * f..][..f].to_vec())
            .collect();
        assert_close(&got, rf, "final");

        // Heads on FPS seeds over every point, each side from its own backbone's features.
        let mut seeds = Seeds::new();
        let all: Vec<u32> = (0..points.len() as u32).collect();
        Fps::new(points.len()).sample(&points, &all, cfg.num_seeds, &mut seeds);
        let seed_xyz: Vec<[f32; 3]> = seeds.iter().map(|&i| points[i as usize]).collect();
        let seed_rows: Vec<u32> = seeds.iter().map(|&i| vox.point_rows[i as usize]).collect();
        let seed_feat = stages[9]
            .index_select(
                &Tensor::from_vec(seed_rows, seeds.len(), &Device::Cpu).unwrap(),
                0,
            )
            .unwrap();
        let inverse = voxelizer.inverse();
        let runtime_feat: Vec<f32> = seeds
            .iter()
            .flat_map(|&i| rf[inverse[i as usize] as usize * f..][..f].to_vec())
            .collect();
        let heads = Heads::new(&cfg, &mut &model).unwrap();
        let mut hws = HeadsWorkspace::new(&cfg, cfg.num_points);
        heads.run_seeds(&mut hws, &seed_xyz, &runtime_feat).unwrap();
        let (view_score, views, [a, d, w, sc]) = heads_eval(&net, &seed_feat, &seed_xyz).unwrap();
        let m = seed_xyz.len();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_close(
            &v(&view_score),
            &hws.view_score[..m * cfg.num_views],
            "view scores",
        );
        let same_views = views
            .iter()
            .zip(&hws.view)
            .filter(|(a, b)| **a == **b as usize)
            .count();
        assert!(
            same_views >= m - 2,
            "views agree on {same_views} of {m} seeds"
        );
        // Head outputs where both sides grouped in the same view frame.
        let (na, nd) = (cfg.angle_classes(), cfg.depth_classes());
        let (ga, gd, gw, gs) = (v(&a), v(&d), v(&w), v(&sc));
        let mut compared = 0;
        for i in (0..m).filter(|&i| views[i] == hws.view[i] as usize) {
            let class = |x: &[f32], k: usize| argmax(&x[i * k..(i + 1) * k]);
            assert_eq!(
                class(&ga, na),
                class(&hws.angle, na),
                "angle class, seed {i}"
            );
            assert_eq!(
                class(&gd, nd),
                class(&hws.depth, nd),
                "depth class, seed {i}"
            );
            compared += 1;
        }
        assert!(compared > 0);
        assert_close(&gw, &hws.width[..m], "width");
        assert_close(&gs, &hws.score[..m * cfg.num_score_classes], "score logits");
        std::fs::remove_dir_all(&dir).ok();
    }
}
