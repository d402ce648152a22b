//! End to end across both crates: the exporter writes a model file, the runtime loads it, runs
//! the shipped demo scene and writes graspnetAPI's (N, 17) array, which reads back unchanged.

use econgrasp_exporter::init::{write_init, Preset};
use econgrasp_runtime::engine::{Capacities, DetectOptions, Engine};
use econgrasp_runtime::grasp::{Grasp, GRASP_LEN};
use econgrasp_runtime::input;
use econgrasp_runtime::model_format::{Model, Quantization};
use econgrasp_runtime::output;

#[test]
fn exported_model_detects_on_the_demo_scene() {
    let dir = std::env::temp_dir().join(format!("econgrasp-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("edge.int8.safetensors");
    write_init(&path, Preset::Edge, Quantization::Int8PerChannel, 7).unwrap();

    let model = Model::load(&path).unwrap();
    assert_eq!(model.preset(), "edge");
    let cloud = input::read_points(
        std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/models/demo/demo_scene.ply"
        )),
        None,
    )
    .unwrap();
    assert!(cloud.len() > 20_000);

    let opts = DetectOptions {
        all_seeds: true,
        nms: true,
        top_k: 50,
        ..Default::default()
    };
    let mut engine = Engine::new(
        &model,
        Capacities {
            max_input_points: 100_000,
        },
        opts,
    )
    .unwrap();
    let grasps = engine.detect(&cloud).unwrap().to_vec();
    assert!(!grasps.is_empty() && grasps.len() <= 50);
    // Every grasp sits on a seed of the scene.
    for g in &grasps {
        assert!(
            cloud.iter().any(|p| p == &g.translation),
            "translation is an input point"
        );
    }

    let npy = dir.join("grasps.npy");
    output::write_grasps_npy(&npy, &grasps).unwrap();
    let back = input::parse_npy(&std::fs::read(&npy).unwrap()).unwrap();
    assert_eq!(back.shape, vec![grasps.len(), GRASP_LEN]);
    assert_eq!(back.data, Grasp::as_flat(&grasps));
    std::fs::remove_dir_all(&dir).ok();
}
