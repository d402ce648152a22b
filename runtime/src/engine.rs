//! The preallocated inference engine: cloud → crop and sample → voxels → sparse UNet → heads →
//! decode → collision filter / NMS → grasps, best first.
//!
//! [`Engine::new`] allocates every buffer once from the model's sizes and the [`Capacities`];
//! [`Engine::detect`] then performs no heap allocation (a test counts them). Inputs are validated
//! per frame: a non-finite point is an error, an empty cloud gives no grasps, and a cloud larger
//! than the capacity is subsampled deterministically instead of growing a buffer.

use std::time::Duration;

use crate::backbone::{Backbone, BackboneWorkspace};
use crate::collision::{CollisionDetector, CollisionParams};
use crate::decode;
use crate::fps::{Fps, Seeds};
use crate::grasp::Grasp;
use crate::heads::{Heads, HeadsWorkspace, CHUNK_SEEDS, GRASPABLE_LAYER, GRASPABLE_LOGITS};
use crate::input::{CropMask, DepthFrame};
use crate::model_format::{layer_spec, ArchConfig, FormatError, Model, WeightSource};
use crate::nms::{self, NmsParams};
use crate::nn::Dense;
use crate::rng::SplitMix64;
use crate::voxel::Voxelizer;

/// Capacities the engine preallocates for.
#[derive(Debug, Clone, Copy)]
pub struct Capacities {
    /// Largest input cloud taken as is; larger clouds are subsampled deterministically.
    pub max_input_points: usize,
}

impl Capacities {
    /// A full 1280×720 depth frame's worth of points.
    pub fn for_model(_model: &Model) -> Self {
        Capacities {
            max_input_points: 1280 * 720,
        }
    }
}

/// Per-frame choices.
#[derive(Debug, Clone, Copy)]
pub struct DetectOptions {
    /// Keep at most this many grasps (best first).
    pub top_k: usize,
    /// GraspNet NMS (0.03 m, 30°) before the top-K cut.
    pub nms: bool,
    /// Model-free collision filter against the input cloud.
    pub collision: bool,
    /// Keep only points inside this camera-frame box: xmin,xmax,ymin,ymax,zmin,zmax.
    pub workspace: Option<[f32; 6]>,
    /// Ignore the graspness mask and sample seeds from every point (worst-case timing).
    pub all_seeds: bool,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            top_k: usize::MAX,
            nms: false,
            collision: false,
            workspace: None,
            all_seeds: false,
        }
    }
}

/// Why a frame was refused.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("point {index} is not finite")]
    NonFinite { index: usize },
    #[error("{0}")]
    Internal(String),
    #[error("bad depth frame: {0}")]
    BadDepth(String),
    #[error("depth frame of {pixels} pixels exceeds the capacity of {cap} points")]
    DepthTooLarge { pixels: usize, cap: usize },
}

/// Voxels per chunk of the graspable logits.
const LOGITS_CHUNK: usize = 256;

/// Stages timed on every frame, in order.
pub const STAGES: [&str; 9] = [
    "input",
    "voxelize",
    "backbone",
    "graspable",
    "seeds",
    "heads",
    "decode",
    "collision",
    "nms",
];

pub use crate::cpu_time::stage_clock;

/// Frame statistics of the last `detect`.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameStats {
    pub input_points: usize,
    pub sampled_points: usize,
    pub voxels: usize,
    pub graspable_points: usize,
    pub seeds: usize,
    pub grasps: usize,
}

pub struct Engine {
    cfg: ArchConfig,
    opts: DetectOptions,
    caps: Capacities,
    backbone: Backbone,
    bws: BackboneWorkspace,
    heads: Heads,
    hws: HeadsWorkspace,
    voxelizer: Voxelizer,
    fps: Fps,
    collision: CollisionDetector,
    /// Cropped input (`max_input_points`), filled only for the collision filter.
    cropped: Vec<[f32; 3]>,
    /// Which input points the crop keeps (one bit each).
    crop: CropMask,
    /// Sampling without replacement, in memory for `num_points`.
    sampler: SparseShuffle,
    /// The `num_points` network input points.
    points: Vec<[f32; 3]>,
    /// Seed candidates (indices into `points`).
    candidates: Vec<u32>,
    seeds: Seeds,
    seed_xyz: Vec<[f32; 3]>,
    /// Input-order voxel rows of one trunk-rows call (a chunk of voxels, or the seeds').
    rows: Vec<u32>,
    /// Graspable logits of one chunk of voxels (`LOGITS_CHUNK × GRASPABLE_LOGITS`).
    logits_chunk: Vec<f32>,
    /// The backbone's final 1×1 layer composed with the graspable head: both are linear with
    /// nothing between, so every voxel's logits come straight from the trunk features at
    /// `3 / feat_dim` of the final layer's cost, and the `feat_dim`-wide final features are
    /// computed for the seeds only.
    graspable_trunk: Dense,
    /// Keep every intermediate (full final features, all seeds' head buffers).
    keep: bool,
    grasps: Vec<Grasp>,
    len: usize,
    stats: FrameStats,
    timings: [(&'static str, Duration); STAGES.len()],
}

impl Engine {
    /// Builds the network from a validated model and allocates every buffer.
    pub fn new(
        model: &Model,
        caps: Capacities,
        opts: DetectOptions,
    ) -> Result<Engine, FormatError> {
        let cfg = model.arch().clone();
        let mut src = model;
        let backbone = Backbone::new(&cfg, &mut src)?;
        let heads = Heads::new(&cfg, &mut src)?;
        let graspable_trunk = {
            let mut layer = |name: &str| {
                let spec = layer_spec(&cfg, name);
                src.layer(&spec).map(|(w, b)| (w, b, spec.cin))
            };
            let (wf, bf, cin) = layer("backbone.final")?;
            let (wg, bg, _) = layer(GRASPABLE_LAYER)?;
            Dense::composed((&wf, &bf, cin), (&wg, &bg, GRASPABLE_LOGITS))
        };
        let n = cfg.num_points;
        let m = cfg.num_seeds;
        let caps = Capacities {
            max_input_points: caps.max_input_points.max(1),
        };
        Ok(Engine {
            bws: BackboneWorkspace::with_final_rows(&cfg, n, m),
            hws: HeadsWorkspace::chunked(&cfg, n, CHUNK_SEEDS),
            voxelizer: Voxelizer::new(n, n),
            fps: Fps::new(n),
            collision: CollisionDetector::new(CollisionParams::default(), caps.max_input_points)
                .map_err(|e| FormatError::Invalid(e.to_string()))?,
            cropped: Vec::with_capacity(caps.max_input_points),
            crop: CropMask::new(caps.max_input_points),
            sampler: SparseShuffle::new(n),
            points: Vec::with_capacity(n),
            candidates: Vec::with_capacity(n),
            seeds: Seeds::new(),
            seed_xyz: Vec::with_capacity(m),
            rows: Vec::with_capacity(LOGITS_CHUNK.max(m)),
            logits_chunk: vec![0.0; LOGITS_CHUNK * GRASPABLE_LOGITS],
            graspable_trunk,
            keep: false,
            grasps: vec![Grasp::default(); m],
            len: 0,
            stats: FrameStats::default(),
            timings: std::array::from_fn(|i| (STAGES[i], Duration::ZERO)),
            backbone,
            heads,
            cfg,
            opts,
            caps,
        })
    }

    pub fn arch(&self) -> &ArchConfig {
        &self.cfg
    }
    pub fn options(&self) -> &DetectOptions {
        &self.opts
    }
    pub fn set_options(&mut self, opts: DetectOptions) {
        self.opts = opts;
    }
    /// The grasps of the last frame, best first.
    pub fn grasps(&self) -> &[Grasp] {
        &self.grasps[..self.len]
    }
    pub fn stats(&self) -> FrameStats {
        self.stats
    }
    /// Engine stage timings of the last frame.
    pub fn timings(&self) -> &[(&'static str, Duration)] {
        &self.timings
    }
    pub fn backbone_timings(&self) -> &[(&'static str, Duration)] {
        self.bws.timings()
    }
    pub fn head_timings(&self) -> &[(&'static str, Duration)] {
        &self.hws.timings
    }
    /// The backbone's buffers of the last frame: per-stage features and the kernel maps
    /// (read by `runtime bench` for FLOP counts and the int8-vs-f32 error report).
    pub fn backbone_workspace(&self) -> &BackboneWorkspace {
        &self.bws
    }
    /// Keep every intermediate: the backbone's `final` stage (otherwise computed in chunks and
    /// not stored) and every seed's per-sample head buffers (`grouped`, `attn16`; otherwise the
    /// last chunk's only), for error reports, at the memory cost of all of them. Reallocates the
    /// heads workspace: call it before detecting, not per frame.
    pub fn keep_intermediates(&mut self, keep: bool) {
        self.keep = keep;
        let n = self.cfg.num_points;
        self.hws = if keep {
            HeadsWorkspace::new(&self.cfg, n)
        } else {
            HeadsWorkspace::chunked(&self.cfg, n, CHUNK_SEEDS)
        };
    }

    /// The heads' outputs of the last frame, per seed (read by `runtime bench`).
    pub fn heads_workspace(&self) -> &HeadsWorkspace {
        &self.hws
    }

    /// The capacities the engine was built with.
    pub fn capacities(&self) -> Capacities {
        self.caps
    }

    /// Grasps for one cloud (camera frame, metres), best first.
    pub fn detect(&mut self, cloud: &[[f32; 3]]) -> Result<&[Grasp], DetectError> {
        let clock = self.begin(cloud.len());
        self.prepare_points(cloud)?;
        self.run(clock)
    }

    /// Grasps for one depth frame: the grasps, stats and errors [`Self::detect`] gives for the
    /// cloud [`depth_to_points_into`](crate::input::depth_to_points_into) makes of it, without
    /// making that cloud: the crop marks the kept pixels in one pass over the image and only the
    /// sampled ones are back-projected (the `input` stage covers all of it). Frames of more
    /// pixels than `max_input_points` are refused ([`DetectError::DepthTooLarge`]; convert
    /// them and call [`Self::detect`]).
    pub fn detect_depth(&mut self, frame: &DepthFrame) -> Result<&[Grasp], DetectError> {
        frame
            .validate()
            .map_err(|e| DetectError::BadDepth(e.to_string()))?;
        if frame.pixels() > self.caps.max_input_points {
            return Err(DetectError::DepthTooLarge {
                pixels: frame.pixels(),
                cap: self.caps.max_input_points,
            });
        }
        let clock = self.begin(0);
        self.prepare_depth(frame)?;
        self.run(clock)
    }

    /// Clears the last frame's results; the stage clock's start.
    fn begin(&mut self, input_points: usize) -> Duration {
        let clock = stage_clock();
        self.timings.iter_mut().for_each(|t| t.1 = Duration::ZERO);
        self.len = 0;
        self.stats = FrameStats {
            input_points,
            ..Default::default()
        };
        clock
    }

    /// Everything after the input stage (which started at `clock`), on `points`.
    fn run(&mut self, mut clock: Duration) -> Result<&[Grasp], DetectError> {
        let mut lap = |t: &mut [(&'static str, Duration)], i: usize| {
            let now = stage_clock();
            t[i].1 = now - clock;
            clock = now;
        };
        lap(&mut self.timings, 0);
        if self.points.is_empty() {
            return Ok(&self.grasps[..0]);
        }

        self.voxelizer
            .voxelize(&self.points, self.cfg.voxel_size)
            .map_err(|e| DetectError::Internal(e.to_string()))?;
        self.stats.voxels = self.voxelizer.coords().len();
        lap(&mut self.timings, 1);

        // The final 1×1 layer runs for the seeds' voxels only; every voxel's graspable logits
        // come from the trunk through `graspable_trunk` (see there).
        let nvox = self.voxelizer.coords().len();
        let coords = self.voxelizer.coords();
        let run = if self.keep {
            self.backbone.forward(&mut self.bws, coords).map(|_| ())
        } else {
            self.backbone.forward_trunk(&mut self.bws, coords)
        };
        run.map_err(|e| DetectError::Internal(e.to_string()))?;
        lap(&mut self.timings, 2);

        // Graspable logits per voxel (the points of a voxel share them), in chunks of voxels.
        for v0 in (0..nvox).step_by(LOGITS_CHUNK) {
            let n = LOGITS_CHUNK.min(nvox - v0);
            self.rows.clear();
            self.rows.extend(v0 as u32..(v0 + n) as u32);
            let out = &mut self.logits_chunk[..n * GRASPABLE_LOGITS];
            self.backbone
                .trunk_rows_through(&mut self.bws, &self.graspable_trunk, &self.rows, out);
            self.heads
                .graspable_logits_at(&mut self.hws, out, n, v0)
                .map_err(|e| DetectError::Internal(e.to_string()))?;
        }
        self.candidates.clear();
        let inverse = self.voxelizer.inverse();
        for (i, &v) in inverse.iter().enumerate() {
            if self.opts.all_seeds || self.heads.is_graspable(&self.hws, v as usize) {
                self.candidates.push(i as u32);
            }
        }
        self.stats.graspable_points = self.candidates.len();
        lap(&mut self.timings, 3);
        // The final layer's time is reported in the backbone's `final` slot, not here.
        let final_time =
            |bws: &BackboneWorkspace| bws.timings().last().map_or(Duration::ZERO, |t| t.1);
        let t_final = final_time(&self.bws);
        self.timings[3].1 = self.timings[3].1.saturating_sub(t_final);
        if self.candidates.is_empty() {
            return Ok(&self.grasps[..0]);
        }

        self.fps.sample(
            &self.points,
            &self.candidates,
            self.cfg.num_seeds,
            &mut self.seeds,
        );
        self.seed_xyz.clear();
        self.rows.clear();
        for &s in self.seeds.iter() {
            self.seed_xyz.push(self.points[s as usize]);
            self.rows.push(inverse[s as usize]);
        }
        // Copied from the full `final` stage when kept, else computed for the seeds only.
        self.backbone
            .final_rows_to_scratch(&mut self.bws, &self.rows);
        let m = self.seeds.len();
        self.stats.seeds = m;
        lap(&mut self.timings, 4);
        let t_seeds = final_time(&self.bws).saturating_sub(t_final);
        self.timings[4].1 = self.timings[4].1.saturating_sub(t_seeds);

        self.heads
            .run_seeds(&mut self.hws, &self.seed_xyz, self.bws.final_scratch())
            .map_err(|e| DetectError::Internal(e.to_string()))?;
        lap(&mut self.timings, 5);

        let mut n = decode::decode(&self.hws, &self.seed_xyz, &mut self.grasps[..m]);
        // Best first; unstable sort does not allocate and is deterministic for equal input.
        self.grasps[..n].sort_unstable_by(|a, b| b.score.total_cmp(&a.score));
        lap(&mut self.timings, 6);

        if self.opts.collision {
            self.collision
                .set_cloud(&self.cropped)
                .map_err(|e| DetectError::Internal(e.to_string()))?;
            n = self.collision.filter_in_place(&mut self.grasps[..n]);
        }
        lap(&mut self.timings, 7);
        if self.opts.nms {
            n = nms::nms_in_place(&mut self.grasps[..n], NmsParams::default(), self.opts.top_k);
        }
        n = n.min(self.opts.top_k);
        lap(&mut self.timings, 8);
        self.len = n;
        self.stats.grasps = n;
        Ok(&self.grasps[..n])
    }

    /// Checks every point is finite, crops to the workspace (stride-subsampled past capacity)
    /// and samples the network's `num_points` (without replacement when there are enough, else
    /// all points plus random repeats, as the reference loader does), deterministically. The
    /// crop is a bit per point ([`CropMask`]); the cropped cloud is stored (in `cropped`) only
    /// when the collision filter needs it. The partial Fisher–Yates shuffle runs on a sparse
    /// permutation (the `num_points` low positions plus the high positions it swaps), so no
    /// buffer grows with the input cloud; the sample is the same either way.
    fn prepare_points(&mut self, cloud: &[[f32; 3]]) -> Result<(), DetectError> {
        let stride = cloud.len().div_ceil(self.caps.max_input_points).max(1);
        // Points at the camera origin are invalid depth, not data: the crop drops them.
        let n = self
            .crop
            .build(cloud, stride, self.opts.workspace)
            .map_err(|index| DetectError::NonFinite { index })?;
        self.cropped.clear();
        if self.opts.collision {
            self.cropped.extend(self.crop.iter().map(|i| cloud[i]));
        }
        self.sample(n, |crop, picks, out| match picks {
            Some(picks) => crop.gather(cloud, picks, out),
            None => out.extend(crop.iter().map(|i| cloud[i])),
        });
        Ok(())
    }

    /// [`Self::prepare_points`] for the cloud of a depth frame, from the image.
    fn prepare_depth(&mut self, frame: &DepthFrame) -> Result<(), DetectError> {
        let (valid, n) = self
            .crop
            .build_depth(frame, self.opts.workspace)
            .map_err(|index| DetectError::NonFinite { index })?;
        self.stats.input_points = valid;
        self.cropped.clear();
        if self.opts.collision {
            self.cropped.extend(self.crop.depth_points(frame));
        }
        self.sample(n, |crop, picks, out| match picks {
            Some(picks) => crop.gather_depth(frame, picks, out),
            None => out.extend(crop.depth_points(frame)),
        });
        Ok(())
    }

    /// Samples the network's points from the `n` kept points of the crop; `take(crop, picks,
    /// out)` appends the kept points `picks` (or all of them, in order, for `None`).
    fn sample(&mut self, n: usize, take: impl Fn(&CropMask, Option<&[u32]>, &mut Vec<[f32; 3]>)) {
        let want = self.cfg.num_points;
        // Re-seeded every frame: the same cloud gives the same sample.
        let mut rng = SplitMix64::new(0x5EED_0FEC_092A_5F00);
        self.points.clear();
        if n == 0 {
            return;
        }
        if n >= want {
            self.sampler.shuffle(n, want, &mut rng);
            take(&self.crop, Some(&self.sampler.lo[..want]), &mut self.points);
        } else {
            take(&self.crop, None, &mut self.points);
            for _ in n..want {
                let p = self.points[rng.below(n)];
                self.points.push(p);
            }
        }
        self.stats.sampled_points = self.points.len();
    }
}

/// The first `want` positions of a partial Fisher–Yates shuffle of `0..n`, with memory for
/// `want` only: positions below `want` are a dense array, the (at most `want`) higher positions
/// a swap displaced are an open-addressing table; untouched positions hold their own index.
struct SparseShuffle {
    /// Positions `0..want` (after the shuffle: the picks, in order).
    lo: Vec<u32>,
    /// Table of displaced high positions: key (`u32::MAX` = empty) and value.
    keys: Vec<u32>,
    vals: Vec<u32>,
    /// Slots in use, to empty the table for the next frame.
    used: Vec<u32>,
}

impl SparseShuffle {
    fn new(want: usize) -> Self {
        let slots = (2 * want).next_power_of_two().max(2);
        SparseShuffle {
            lo: Vec::with_capacity(want),
            keys: vec![u32::MAX; slots],
            vals: vec![0; slots],
            used: Vec::with_capacity(want),
        }
    }

    fn slot(&self, j: u32) -> usize {
        let mask = self.keys.len() - 1;
        let mut h = (j.wrapping_mul(0x9E37_79B1) as usize) & mask;
        while self.keys[h] != u32::MAX && self.keys[h] != j {
            h = (h + 1) & mask;
        }
        h
    }

    /// `for i in 0..want { j = i + rng.below(n − i); perm.swap(i, j) }` on `perm = 0..n`.
    fn shuffle(&mut self, n: usize, want: usize, rng: &mut SplitMix64) {
        for &h in &self.used {
            self.keys[h as usize] = u32::MAX;
        }
        self.used.clear();
        self.lo.clear();
        self.lo.extend(0..want as u32);
        for i in 0..want {
            let j = i + rng.below(n - i);
            let vi = self.lo[i];
            if j < want {
                self.lo.swap(i, j);
            } else {
                let h = self.slot(j as u32);
                let vj = if self.keys[h] == u32::MAX {
                    self.keys[h] = j as u32;
                    self.used.push(h as u32);
                    j as u32
                } else {
                    self.vals[h]
                };
                self.vals[h] = vi;
                self.lo[i] = vj;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model_format::{self, Quantization};

    fn small_model(quant: Quantization) -> Model {
        let arch = ArchConfig {
            num_points: 3000,
            num_seeds: 200,
            ..ArchConfig::edge()
        };
        let header = model_format::new_header("edge", &arch, quant);
        let (bytes, _) =
            model_format::model_bytes(&header, &mut model_format::test_weights).unwrap();
        Model::from_bytes(&bytes).unwrap()
    }

    /// A plane with a box on it, shuffled (so the voxels are not in key order).
    fn scene(n: usize) -> Vec<[f32; 3]> {
        let u = crate::golden::uniform(77, n * 3);
        u.chunks_exact(3)
            .enumerate()
            .map(|(i, c)| {
                let (x, y) = (0.2 * c[0] as f32, 0.2 * c[1] as f32);
                let z = if i % 3 == 0 && x.abs() < 0.05 && y.abs() < 0.05 {
                    0.55 + 0.05 * c[2] as f32
                } else {
                    0.6 + 0.002 * c[2] as f32
                };
                [x, y, z]
            })
            .collect()
    }

    /// The sparse shuffle picks exactly what a dense partial Fisher–Yates picks.
    #[test]
    fn sparse_shuffle_equals_the_dense_one() {
        let mut sh = SparseShuffle::new(300);
        for (n, want) in [
            (300usize, 300usize),
            (301, 300),
            (1000, 300),
            (100_000, 300),
            (5, 3),
        ] {
            for frame in 0..2 {
                let mut rng = SplitMix64::new(0x5EED_0FEC_092A_5F00 + frame);
                sh.shuffle(n, want, &mut rng);
                let mut rng = SplitMix64::new(0x5EED_0FEC_092A_5F00 + frame);
                let mut perm: Vec<u32> = (0..n as u32).collect();
                for i in 0..want {
                    let j = i + rng.below(n - i);
                    perm.swap(i, j);
                }
                assert_eq!(&sh.lo[..want], &perm[..want], "n={n} want={want}");
            }
        }
    }

    /// Sampling through the stored cropped cloud (collision filter on) and through the two
    /// passes (off) gives the same network input.
    #[test]
    fn sampled_points_do_not_depend_on_storing_the_crop() {
        let model = small_model(Quantization::F32);
        let mut e = Engine::new(
            &model,
            Capacities::for_model(&model),
            DetectOptions::default(),
        )
        .unwrap();
        for n in [10_000usize, 2000] {
            let mut cloud = scene(n);
            cloud[7] = [0.0; 3];
            e.set_options(DetectOptions::default());
            e.prepare_points(&cloud).unwrap();
            let a = e.points.clone();
            e.set_options(DetectOptions {
                collision: true,
                ..Default::default()
            });
            e.prepare_points(&cloud).unwrap();
            assert_eq!(a, e.points, "n={n}");
            assert_eq!(a.len(), 3000);
        }
    }

    fn grasp_bits(g: &[Grasp]) -> Vec<u32> {
        g.iter()
            .flat_map(|g| g.as_array())
            .map(f32::to_bits)
            .collect()
    }

    /// A depth frame straight into the engine gives the grasps, stats and errors of its cloud:
    /// a synthetic tabletop (many points and few, with a mask, a box, the collision filter)
    /// and, when the shared data is there, the GraspNet example frame with its mask.
    #[test]
    fn depth_frames_give_the_grasps_of_their_clouds() {
        use crate::input::{depth_to_points_into, Intrinsics};
        let model = small_model(Quantization::Int8PerChannel);
        let k = Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 80.5,
            cy: 60.0,
        };
        // A 160×120 tabletop at 0.6 m with a box, holes every 11th pixel.
        let (w, h) = (160usize, 120usize);
        let u = crate::golden::uniform(3, w * h);
        let depth: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let box_ = (60..100).contains(&x) && (40..80).contains(&y);
                match i % 11 {
                    0 => 0,
                    _ if box_ => 550 + (5.0 * u[i]) as u16,
                    _ => 600 + (2.0 * u[i]) as u16,
                }
            })
            .collect();
        let mask: Vec<u8> = (0..w * h).map(|i| (i % w > 10) as u8).collect();
        let mut opts = DetectOptions {
            all_seeds: true,
            ..Default::default()
        };
        let mut e = Engine::new(&model, Capacities::for_model(&model), opts).unwrap();
        let mut cloud = vec![[0f32; 3]; w * h];
        let cases = [
            (h, None, None, false),
            (h, Some(&mask[..]), None, true),
            (h, None, Some([-0.1, 0.1, -0.08, 0.1, 0.0, 0.7]), false),
            (10, Some(&mask[..]), None, true), // fewer points than the network takes
        ];
        for (rows, m, ws, collision) in cases {
            opts.workspace = ws;
            opts.collision = collision;
            opts.nms = collision;
            e.set_options(opts);
            let frame = DepthFrame {
                depth: &depth[..w * rows],
                width: w,
                height: rows,
                intrinsics: k,
                depth_scale: 1000.0,
                mask: m.map(|m| &m[..w * rows]),
            };
            let n = depth_to_points_into(frame.depth, w, rows, &k, 1000.0, frame.mask, &mut cloud);
            let want = grasp_bits(e.detect(&cloud[..n]).unwrap());
            let st = e.stats();
            assert!(st.seeds > 0 && (collision || !want.is_empty()), "{st:?}");
            let got = grasp_bits(e.detect_depth(&frame).unwrap());
            assert_eq!(got, want, "rows {rows} mask {} box {ws:?}", m.is_some());
            let sd = e.stats();
            assert_eq!(
                (
                    sd.input_points,
                    sd.sampled_points,
                    sd.voxels,
                    sd.seeds,
                    sd.grasps
                ),
                (
                    st.input_points,
                    st.sampled_points,
                    st.voxels,
                    st.seeds,
                    st.grasps
                )
            );
        }
        // Bad frames are refused, not a panic.
        let short = DepthFrame {
            depth: &depth[..100],
            width: w,
            height: h,
            intrinsics: k,
            depth_scale: 1000.0,
            mask: None,
        };
        assert!(matches!(
            e.detect_depth(&short),
            Err(DetectError::BadDepth(_))
        ));
        let big = vec![1u16; 1281 * 720];
        let big = DepthFrame {
            depth: &big,
            width: 1281,
            height: 720,
            ..short
        };
        assert!(matches!(
            e.detect_depth(&big),
            Err(DetectError::DepthTooLarge { .. })
        ));
        let tiny_scale = DepthFrame {
            depth: &depth,
            depth_scale: 1e-36,
            ..short
        };
        let n = depth_to_points_into(&depth, w, h, &k, 1e-36, None, &mut cloud);
        let want = e.detect(&cloud[..n]).map(|_| ()).unwrap_err().to_string();
        let got = e
            .detect_depth(&tiny_scale)
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert_eq!(got, want);

        // The GraspNet example frame with the repository's edge model (10 000 points).
        let shared = std::env::var("ECONGRASP_SHARED")
            .unwrap_or(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").into());
        let dir = std::path::Path::new(&shared).join("data/graspnet_example");
        if !dir.join("depth.png").exists() {
            eprintln!("skipped: {} not found", dir.display());
            return;
        }
        let d = crate::input::read_depth_png(&dir.join("depth.png")).unwrap();
        let (_, _, mask) = crate::input::read_mask_png(&dir.join("workspace_mask.png")).unwrap();
        let k: Intrinsics = "631.54864502,631.20751953,638.43517329,366.49904066"
            .parse()
            .unwrap();
        let frame = DepthFrame {
            depth: &d.data,
            width: d.width,
            height: d.height,
            intrinsics: k,
            depth_scale: 1000.0,
            mask: Some(&mask),
        };
        let mut cloud = vec![[0f32; 3]; d.width * d.height];
        let n = depth_to_points_into(
            &d.data,
            d.width,
            d.height,
            &k,
            1000.0,
            Some(&mask),
            &mut cloud,
        );
        let edge = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../models/edge.int8.safetensors"
        );
        let model = Model::load(std::path::Path::new(edge)).unwrap();
        let mut e = Engine::new(&model, Capacities::for_model(&model), opts).unwrap();
        e.set_options(DetectOptions {
            all_seeds: true,
            ..Default::default()
        });
        let want = grasp_bits(e.detect(&cloud[..n]).unwrap());
        assert_eq!(want.len(), 17 * model.arch().num_seeds);
        assert_eq!(grasp_bits(e.detect_depth(&frame).unwrap()), want);
        assert_eq!(e.stats().input_points, n);
    }

    /// The chunked final layer and chunked heads (the default) give exactly the grasps of the
    /// full pass that keeps every intermediate.
    #[test]
    fn chunked_final_and_heads_are_bit_identical_to_the_full_pass() {
        let cloud = scene(5000);
        for quant in [Quantization::F32, Quantization::Int8PerChannel] {
            let model = small_model(quant);
            let opts = DetectOptions {
                all_seeds: true,
                ..Default::default()
            };
            let caps = Capacities::for_model(&model);
            let mut e = Engine::new(&model, caps, opts).unwrap();
            let chunked: Vec<Grasp> = e.detect(&cloud).unwrap().to_vec();
            assert!(e.stats().seeds > CHUNK_SEEDS, "more seeds than one chunk");
            e.keep_intermediates(true);
            let full: Vec<Grasp> = e.detect(&cloud).unwrap().to_vec();
            assert!(!full.is_empty());
            let bits = |g: &[Grasp]| -> Vec<u32> {
                g.iter()
                    .flat_map(|g| g.as_array())
                    .map(f32::to_bits)
                    .collect()
            };
            assert_eq!(bits(&chunked), bits(&full), "{quant:?}");
        }
    }
}
