//! One training batch: frames sampled and augmented as the paper's loader does (spec §1.1, §7),
//! voxelized, and the runtime's kernel maps of every scene joined into the batch's maps.
//!
//! Every random choice is drawn from a stream keyed by (seed, step, sample), so a batch depends
//! only on those: a resumed run sees exactly the batches an uninterrupted one would.

use super::net::BatchMaps;
use super::sparse_conv_op::ConvMap;
use crate::data::{read_labelled_frame, LabelledFrame, SceneRecord};
use anyhow::{Context, Result};
use econgrasp_runtime::backbone::topology::{submanifold_maps, LEVELS};
use econgrasp_runtime::kernel_map::CoordHierarchy;
use econgrasp_runtime::model_format::ArchConfig;
use econgrasp_runtime::rng::{mix64, SplitMix64};
use econgrasp_runtime::voxel::Voxelizer;
use std::sync::Arc;

/// A random stream for one purpose of one sample of one step.
pub fn stream(seed: u64, step: u64, sample: u64, purpose: u64) -> SplitMix64 {
    SplitMix64::new(mix64(
        seed ^ mix64(step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ mix64(sample << 8 | purpose)),
    ))
}

/// Purposes of the streams (one stream each, so that adding a draw changes nothing else).
pub mod purpose {
    pub const POINTS: u64 = 1;
    pub const FLIP: u64 = 2;
    pub const VIEWS: u64 = 3;
    pub const DROPOUT: u64 = 4;
    pub const ORDER: u64 = 5;
}

/// One frame of a batch.
pub struct Sample {
    /// Index of its scene in the loader's list.
    pub scene: usize,
    /// `num_points` camera-frame points (x-flipped when `flipped`).
    pub points: Vec<[f32; 3]>,
    pub objectness: Vec<u32>,
    pub graspness: Vec<f32>,
    /// Object → camera, 3×4 (the flipped pose `diag(−1,1,1)·pose` when flipped).
    pub poses: Vec<[[f32; 4]; 3]>,
    pub flipped: bool,
}

/// Samples `n` of the cloud's points: without replacement when there are enough, else all of
/// them plus random repeats (the paper's loader).
pub fn sample_indices(total: usize, n: usize, rng: &mut SplitMix64) -> Vec<usize> {
    if total >= n {
        // Partial Fisher-Yates over 0..total.
        let mut idx: Vec<usize> = (0..total).collect();
        for i in 0..n {
            let j = i + rng.below(total - i);
            idx.swap(i, j);
        }
        idx.truncate(n);
        idx
    } else {
        let mut idx: Vec<usize> = (0..total).collect();
        idx.extend((0..n - total).map(|_| rng.below(total)));
        idx
    }
}

/// Frame → sample: point sampling and the random x-flip (p = 0.5) of points and poses.
pub fn make_sample(
    f: &LabelledFrame,
    scene: usize,
    num_points: usize,
    augment: bool,
    seed: u64,
    step: u64,
    k: u64,
) -> Result<Sample> {
    anyhow::ensure!(!f.cloud.is_empty(), "the frame's cropped cloud is empty");
    let mut rng = stream(seed, step, k, purpose::POINTS);
    let idx = sample_indices(f.cloud.len(), num_points, &mut rng);
    let flipped = augment && stream(seed, step, k, purpose::FLIP).unit_f64() < 0.5;
    let sx = if flipped { -1.0 } else { 1.0 };
    let points = idx
        .iter()
        .map(|&i| {
            let p = f.cloud[i];
            [sx * p[0], p[1], p[2]]
        })
        .collect();
    let poses = f
        .object_poses
        .iter()
        .map(|p| {
            let mut q = *p;
            if flipped {
                q[0] = q[0].map(|v| -v);
            }
            q
        })
        .collect();
    Ok(Sample {
        scene,
        objectness: idx.iter().map(|&i| f.objectness[i] as u32).collect(),
        graspness: idx.iter().map(|&i| f.graspness[i]).collect(),
        points,
        poses,
        flipped,
    })
}

/// Voxels and maps of a batch, with each point's level-0 row.
pub struct Voxelized {
    pub maps: BatchMaps,
    /// Level-0 row (over the whole batch) of every point, `[samples × num_points]`.
    pub point_rows: Vec<u32>,
    /// Level-0 rows of each sample: `[start, end)`.
    pub level0: Vec<(usize, usize)>,
    /// Voxel coordinate of every level-0 row.
    pub level0_coords: Vec<[i32; 3]>,
}

/// Reusable voxelization and kernel-map buffers for a batch.
pub struct Voxelizing {
    cfg: ArchConfig,
    voxelizer: Voxelizer,
    maps: CoordHierarchy,
}

impl Voxelizing {
    pub fn new(cfg: &ArchConfig) -> Self {
        let n = cfg.num_points;
        Voxelizing {
            cfg: cfg.clone(),
            voxelizer: Voxelizer::new(n, n),
            maps: CoordHierarchy::new(LEVELS, n, &submanifold_maps(cfg.stem_kernel)),
        }
    }

    pub fn run(&mut self, samples: &[Sample]) -> Result<Voxelized> {
        let mut stem = Vec::new();
        let mut subm: [Vec<ConvMap>; LEVELS] = Default::default();
        let mut down: [Vec<ConvMap>; LEVELS - 1] = Default::default();
        let mut rows = [0usize; LEVELS];
        let mut point_rows = Vec::with_capacity(samples.len() * self.cfg.num_points);
        let mut level0 = Vec::new();
        let mut level0_coords = Vec::new();
        for s in samples {
            self.voxelizer
                .voxelize(&s.points, self.cfg.voxel_size)
                .context("voxelizing a training frame")?;
            self.maps
                .build(self.voxelizer.coords())
                .context("kernel maps of a training frame")?;
            let h = &self.maps;
            let n: [usize; LEVELS] = std::array::from_fn(|l| h.level(l).len());
            // Voxel v (input order) is level-0 row row_of[v].
            let mut row_of: Vec<u32> = (0..n[0] as u32).collect();
            if let Some(perm) = h.perm() {
                for (r, &v) in perm.iter().enumerate() {
                    row_of[v as usize] = r as u32;
                }
            }
            let base = rows[0] as u32;
            point_rows.extend(
                self.voxelizer
                    .inverse()
                    .iter()
                    .map(|&v| base + row_of[v as usize]),
            );
            level0.push((rows[0], rows[0] + n[0]));
            level0_coords.extend_from_slice(h.level(0).coords());
            stem.push(ConvMap::from_kernel_map(
                h.submanifold(0, self.cfg.stem_kernel),
                n[0],
                n[0],
            ));
            for l in 0..LEVELS {
                subm[l].push(ConvMap::from_kernel_map(h.submanifold(l, 3), n[l], n[l]));
                rows[l] += n[l];
            }
            for l in 0..LEVELS - 1 {
                down[l].push(ConvMap::from_kernel_map(h.down(l), n[l], n[l + 1]));
            }
        }
        let down: [ConvMap; LEVELS - 1] = std::array::from_fn(|l| ConvMap::concat(&down[l]));
        Ok(Voxelized {
            maps: BatchMaps {
                rows,
                stem: Arc::new(ConvMap::concat(&stem)),
                subm: std::array::from_fn(|l| Arc::new(ConvMap::concat(&subm[l]))),
                up: std::array::from_fn(|l| Arc::new(down[l].transposed())),
                down: down.map(Arc::new),
            },
            point_rows,
            level0,
            level0_coords,
        })
    }
}

/// Reads frame `frame` of scene `scene` and makes it a sample.
#[allow(clippy::too_many_arguments)]
pub fn load_sample(
    scenes: &[SceneRecord],
    scene: usize,
    frame: usize,
    cfg: &ArchConfig,
    augment: bool,
    seed: u64,
    step: u64,
    k: u64,
) -> Result<Sample> {
    let rec = &scenes[scene];
    let path = &rec.frames[frame];
    let f = read_labelled_frame(path, rec.object_ids.len())
        .with_context(|| format!("frame {}", path.display()))?;
    make_sample(&f, scene, cfg.num_points, augment, seed, step, k)
}
