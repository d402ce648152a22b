//! `exporter labels --loading N`: the paper's economy claim at our scale, for the loading side.
//! For N batches of 4 training frames it times what a data loader reads per batch under either
//! supervision: the frames themselves (both), the scenes' economic label files (economic), or
//! the dense per-object label tables of every object in those scenes (dense: 300 views × 12
//! angles × 4 depths per label point, read from the synth cache). It also gives the memory the
//! labels of the whole split take once decoded, which a loader that keeps them (GSNet keeps the
//! dense object labels in RAM) holds for the whole run.

use crate::data::{read_info, read_labelled_frame, read_scene, split_scenes};
use crate::dense::{cache_path, DenseParams};
use anyhow::{Context, Result};
use econgrasp_runtime::rng::SplitMix64;
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, serde::Serialize)]
pub struct Loading {
    pub batches: usize,
    pub batch: usize,
    /// Median per batch, milliseconds.
    pub frames_ms: f64,
    pub economic_labels_ms: f64,
    pub dense_labels_ms: f64,
    /// Decoded labels of the whole split (bytes in memory).
    pub economic_resident_bytes: u64,
    pub dense_resident_bytes: u64,
    /// Objects of the split whose dense table was found in the cache.
    pub dense_objects: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

pub fn measure(dir: &Path, batches: usize, batch: usize) -> Result<Loading> {
    let info = read_info(dir)?;
    let params = DenseParams {
        spacing: info["spacing"].as_f64().unwrap_or(0.01) as f32,
        seed: info["seed"].as_u64().unwrap_or(0),
    };
    let hash: HashMap<u32, u64> = info["objects"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|o| {
            let id = o["id"].as_u64()? as u32;
            let h = u64::from_str_radix(o["mesh_hash"].as_str()?, 16).ok()?;
            Some((id, h))
        })
        .collect();
    let cache = dir.join("cache");
    let dense_file = |id: u32| hash.get(&id).map(|&h| cache_path(&cache, params.key(h)));

    let ids = split_scenes(dir, "train")?;
    let scenes = ids
        .iter()
        .map(|&id| read_scene(dir, id))
        .collect::<Result<Vec<_>>>()?;
    let frames: Vec<(usize, usize)> = scenes
        .iter()
        .enumerate()
        .flat_map(|(s, r)| (0..r.frames.len()).map(move |f| (s, f)))
        .collect();
    anyhow::ensure!(!frames.is_empty(), "the train split has no frames");

    // Resident size of each kind of label for the whole split.
    let economic_resident_bytes = scenes
        .iter()
        // Per point: xyz, object id, and per view angle, depth, score, width (u8), topview
        // (u16) and view graspness (f32).
        .map(|s| (s.labels.num_points() * (12 + 1 + 300 * (4 + 2 + 4))) as u64)
        .sum();
    let mut objects: Vec<u32> = scenes.iter().flat_map(|s| s.object_ids.clone()).collect();
    objects.sort_unstable();
    objects.dedup();
    let mut dense_resident_bytes = 0u64;
    let mut dense_objects = 0;
    for &o in &objects {
        if let Some(p) = dense_file(o).filter(|p| p.exists()) {
            let l = crate::dataset::read_dense(&p)?;
            dense_resident_bytes +=
                (l.points.len() * 12 + (l.scores.len() + l.widths.len()) * 4) as u64;
            dense_objects += 1;
        }
    }

    let mut rng = SplitMix64::new(5);
    let (mut tf, mut te, mut td) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..batches {
        let pick: Vec<(usize, usize)> = (0..batch)
            .map(|_| frames[rng.below(frames.len())])
            .collect();
        let t = Instant::now();
        for &(s, f) in &pick {
            let r = &scenes[s];
            read_labelled_frame(&r.frames[f], r.object_ids.len())?;
        }
        tf.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        for &(s, _) in &pick {
            let p = crate::data::scene_dir(dir, scenes[s].id).join("economic.safetensors");
            crate::economic::read_safetensors(&p)?;
        }
        te.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        for &(s, _) in &pick {
            for &o in &scenes[s].object_ids {
                if let Some(p) = dense_file(o).filter(|p| p.exists()) {
                    crate::dataset::read_dense(&p)
                        .with_context(|| format!("dense labels of object {o}"))?;
                }
            }
        }
        td.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Loading {
        batches,
        batch,
        frames_ms: median(tf),
        economic_labels_ms: median(te),
        dense_labels_ms: median(td),
        economic_resident_bytes,
        dense_resident_bytes,
        dense_objects,
    })
}
