//! The heads after the backbone, as EconomicGrasp's `models/modules_economicgrasp.py` computes
//! them in eval mode (spec/economicgrasp.md §2):
//!
//! - graspable head (`GraspableNet`): objectness logits (2) and graspness per feature row;
//! - view head (`ViewNet`): `res = ReLU(conv1 f)`, 300 view scores `conv2 res`, argmax view,
//!   `R_view = R(-view, 0)`, then `f + res`;
//! - cylinder grouping (`Cylinder_Grouping_Global_Interaction`): 16 seeds per seed →
//!   SharedMLP → concat the absolute seed xyz → attention over the 16 → SharedMLP → max over 16;
//! - interactive grasp head (`Grasp_Head_Local_Interaction`): four part tokens (angle, depth,
//!   width, score) → attention over the 4 → angle 13 / depth 5 / width 1 / score 6 outputs.
//!
//! Activations are row-major `[rows, channels]` (the reference is channel-major). Every dense layer
//! is an [`nn::Dense`], so the kernel behind [`crate::kernels::PackedMatrix`] serves all of them.
//! Rewrites that change the arithmetic order only:
//! - the first grouping layer sees `[local_xyz(3), feature(F)]` of a neighbour; its feature part
//!   depends only on the neighbour, so it is computed once per seed (`M·F·C` instead of
//!   `16·M·F·C`) and gathered, and only the 3 xyz columns run per grouped sample;
//! - the four token convolutions run as one layer whose output row is the `[4, token_dim]` tokens;
//! - each attention's four products fold into two at load ([`crate::attention`]);
//! - the engine runs the graspable layer composed with the backbone's final one on the trunk
//!   features ([`Heads::graspable_logits_at`] takes its logits).
//!
//! All buffers live in [`HeadsWorkspace`], allocated once; the run functions do not allocate.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use crate::cpu_time::stage_clock;

pub use crate::attention::{Attention, AttnScratch};
use crate::cylinder::Cylinder;
use crate::kernels::grouping::group0_rows;
/// The grouping MLP's xyz rows: the kernels' (`kernels::grouping`).
pub use crate::kernels::grouping::XyzWeights;
use crate::kernels::pool::SharedMut;
use crate::kernels::{for_row_ranges, Weights};
use crate::model_format::{layer_spec, load_checked, ArchConfig, FormatError, WeightSource};
use crate::nn::Dense;
use crate::views;

/// Why a head run was refused.
#[derive(Debug, thiserror::Error)]
pub enum HeadsError {
    #[error("{what}: {got} rows exceed the workspace capacity of {capacity}")]
    Capacity {
        what: &'static str,
        got: usize,
        capacity: usize,
    },
    #[error("{what}: expected {expected} values, got {got}")]
    Shape {
        what: &'static str,
        expected: usize,
        got: usize,
    },
}

/// The graspable head's layer, and its outputs per row: objectness (2) and graspness.
pub const GRASPABLE_LAYER: &str = "graspable.conv_graspable";
pub const GRASPABLE_LOGITS: usize = 3;

/// Named stages of [`Heads::run_seeds`], in order, for [`HeadsWorkspace::timings`].
pub const STAGES: [&str; 8] = [
    "view",
    "cylinder_query",
    "group_mlps",
    "attn16",
    "group_mlps2_maxpool",
    "tokens",
    "attn4",
    "outputs",
];

/// Index of the largest value, the first one on ties (like `torch.max(dim)`).
pub fn argmax(x: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in x.iter().enumerate() {
        if v > x[best] {
            best = i;
        }
    }
    best
}

/// Every layer after the backbone, weights packed.
#[derive(Debug, Clone)]
pub struct Heads {
    cfg: ArchConfig,
    cylinder: Cylinder,
    pub graspable: Dense,
    pub view_conv1: Dense,
    pub view_conv2: Dense,
    /// `cy_group.mlps.layer0` split: rows 0..3 (local xyz, no bias; three multiply-adds per
    /// output in [`group0_rows`]) and rows 3.. (feature, bias).
    pub group0_xyz: XyzWeights,
    pub group0_feat: Dense,
    pub group1: Dense,
    pub attn16: Attention,
    pub group2_0: Dense,
    pub group2_1: Dense,
    /// The four `conv_*_feature` layers side by side: output row = tokens angle, depth, width, score.
    pub tokens: Dense,
    pub attn4: Attention,
    /// Output convolutions, one per token in token order: angle, depth, width, score.
    pub outputs: [Dense; 4],
}

const TOKENS: [&str; 4] = ["angle", "depth", "width", "score"];

impl Heads {
    /// Requests every non-backbone layer of `model_format::arch::layers(cfg)` by name.
    pub fn new(cfg: &ArchConfig, src: &mut dyn WeightSource) -> Result<Heads, FormatError> {
        let f = cfg.feat_dim;
        let g0 = cfg.group_mlp[0];
        let spec0 = layer_spec(cfg, "cy_group.mlps.layer0");
        let (w0, b0) = load_checked(src, &spec0)?;
        let (w_xyz, w_feat) = split_rows(&w0, 3, g0);
        let mut tok_w = Vec::new();
        let mut tok_b = Vec::new();
        for part in TOKENS {
            let spec = layer_spec(cfg, &format!("grasp_head.conv_{part}_feature"));
            let (w, b) = load_checked(src, &spec)?;
            tok_w.push((w, spec.cout));
            tok_b.extend(b);
        }
        let tok_cin = cfg.group_mlp2[1];
        let outputs = [
            load_dense(cfg, src, "grasp_head.conv_angle")?,
            load_dense(cfg, src, "grasp_head.conv_depth")?,
            load_dense(cfg, src, "grasp_head.conv_width")?,
            load_dense(cfg, src, "grasp_head.conv_score")?,
        ];
        Ok(Heads {
            cfg: cfg.clone(),
            cylinder: Cylinder::from_arch(cfg),
            graspable: load_dense(cfg, src, GRASPABLE_LAYER)?,
            view_conv1: load_dense(cfg, src, "view.conv1")?,
            view_conv2: load_dense(cfg, src, "view.conv2")?,
            group0_xyz: XyzWeights::new(&w_xyz),
            group0_feat: Dense::new(f, g0, &w_feat, b0),
            group1: load_dense(cfg, src, "cy_group.mlps.layer1")?,
            attn16: Attention::load(cfg, src, "cy_group.local_interaction_module")?,
            group2_0: load_dense(cfg, src, "cy_group.mlps2.layer0")?,
            group2_1: load_dense(cfg, src, "cy_group.mlps2.layer1")?,
            tokens: Dense::new(
                tok_cin,
                4 * cfg.token_dim,
                &concat_cols(&tok_w, tok_cin),
                tok_b,
            ),
            attn4: Attention::load(cfg, src, "grasp_head.global_interaction_module")?,
            outputs,
        })
    }

    pub fn arch(&self) -> &ArchConfig {
        &self.cfg
    }

    /// Graspable head over `rows` feature rows (`[rows, feat_dim]`, e.g. one per voxel, since the
    /// points of a voxel share its feature): `ws.graspable` gets `[obj0, obj1, graspness]` per row.
    pub fn graspable(
        &self,
        ws: &mut HeadsWorkspace,
        feat: &[f32],
        rows: usize,
    ) -> Result<(), HeadsError> {
        self.graspable_at(ws, feat, rows, 0)
    }

    /// [`Self::graspable`] for feature rows `at..at + rows` (chunks of the voxels, in order):
    /// results go to those rows of `ws.graspable`, which then holds `at + rows` rows.
    pub fn graspable_at(
        &self,
        ws: &mut HeadsWorkspace,
        feat: &[f32],
        rows: usize,
        at: usize,
    ) -> Result<(), HeadsError> {
        check_capacity("graspable rows", at + rows, ws.max_points)?;
        check_len("graspable features", rows * self.cfg.feat_dim, feat.len())?;
        self.graspable.forward(
            feat,
            rows,
            &mut ws.graspable[at * GRASPABLE_LOGITS..],
            false,
        );
        ws.graspable_rows = at + rows;
        Ok(())
    }

    /// [`Self::graspable_at`] from logits computed elsewhere (`[rows, GRASPABLE_LOGITS]`: the
    /// engine runs the graspable layer composed with the backbone's final one).
    pub fn graspable_logits_at(
        &self,
        ws: &mut HeadsWorkspace,
        logits: &[f32],
        rows: usize,
        at: usize,
    ) -> Result<(), HeadsError> {
        check_capacity("graspable rows", at + rows, ws.max_points)?;
        check_len("graspable logits", rows * GRASPABLE_LOGITS, logits.len())?;
        let g = GRASPABLE_LOGITS;
        ws.graspable[at * g..(at + rows) * g].copy_from_slice(logits);
        ws.graspable_rows = at + rows;
        Ok(())
    }

    /// Seed mask of row `i` of the last [`Self::graspable`] run:
    /// `argmax(objectness) == 1 && graspness > graspness_threshold`.
    pub fn is_graspable(&self, ws: &HeadsWorkspace, i: usize) -> bool {
        let r = &ws.graspable[i * GRASPABLE_LOGITS..(i + 1) * GRASPABLE_LOGITS];
        r[1] > r[0] && r[2] > self.cfg.graspness_threshold
    }

    /// Everything from the seeds to the grasp head outputs; `seed_feat` is `[M, feat_dim]`.
    pub fn run_seeds(
        &self,
        ws: &mut HeadsWorkspace,
        seed_xyz: &[[f32; 3]],
        seed_feat: &[f32],
    ) -> Result<(), HeadsError> {
        let cfg = &self.cfg;
        let m = seed_xyz.len();
        let (f, nv, ns) = (cfg.feat_dim, cfg.num_views, cfg.cylinder_samples);
        let t = cfg.token_dim;
        let rows = m * ns;
        check_capacity("seeds", m, ws.max_seeds)?;
        check_len("seed features", m * f, seed_feat.len())?;
        ws.seeds = m;
        let mut clock = stage_clock();
        ws.timings = STAGES.map(|s| (s, Duration::ZERO));
        let mut lap = |ws: &mut HeadsWorkspace, stage: usize| {
            let now = stage_clock();
            ws.timings[stage].1 += now - clock;
            clock = now;
        };

        // View head: residual features, view scores, argmax view and its rotation (angle 0).
        self.view_conv1
            .forward(seed_feat, m, &mut ws.features, true);
        self.view_conv2
            .forward(&ws.features, m, &mut ws.view_score, false);
        assert!(ws.view.len() >= m && ws.view_rot.len() >= m && ws.features.len() >= m * f);
        let (score, view) = (&ws.view_score[..m * nv], SharedMut(ws.view.as_mut_ptr()));
        let (rot, feat) = (
            SharedMut(ws.view_rot.as_mut_ptr()),
            SharedMut(ws.features.as_mut_ptr()),
        );
        for_row_ranges(m, nv + f, &|i0, i1| {
            // SAFETY: seeds i0..i1 of each buffer (all hold `m` seeds, checked above) are
            // written by this call alone, and the buffers outlive it.
            let (view, rot, feat) = unsafe {
                (
                    view.slice(i0, i1 - i0),
                    rot.slice(i0, i1 - i0),
                    feat.slice(i0 * f, (i1 - i0) * f),
                )
            };
            for (i, (v, r)) in (i0..i1).zip(view.iter_mut().zip(rot)) {
                let best = argmax(&score[i * nv..(i + 1) * nv]);
                *v = best as u32;
                *r = views::view_rotation(best, 0.0);
            }
            for (r, &x) in feat.iter_mut().zip(&seed_feat[i0 * f..i1 * f]) {
                *r += x;
            }
        });
        lap(ws, 0);

        // Cylinder grouping among the seeds, local coordinates in each seed's gripper frame.
        self.cylinder_parallel(
            seed_xyz,
            &ws.view_rot[..m],
            &mut ws.cylinder_idx[..rows],
            &mut ws.local_xyz[..rows * 3],
        );
        // The feature part of the first grouping layer, once per seed (gathered below).
        self.group0_feat
            .forward(&ws.features, m, &mut ws.feat_proj, false);
        lap(ws, 1);

        // Per chunk of seeds (bounded memory, kept in cache): SharedMLP 1, attention over the
        // samples of each seed, SharedMLP 2 and the max over the samples. The chunks are spread
        // over the threads (each its own slot of the buffers); each stage's time is the wall
        // time of the whole loop split in proportion to the time the threads spent in it.
        let times = self.group_chunks(ws, seed_xyz);
        lap(ws, 2);
        let wall = ws.timings[2].1.as_nanos();
        let spent: u128 = times.iter().map(|t| t.as_nanos()).sum();
        for (k, t) in times.iter().enumerate() {
            ws.timings[2 + k].1 = match spent {
                0 => Duration::ZERO,
                sum => Duration::from_nanos((wall * t.as_nanos() / sum) as u64),
            };
        }

        // Four part tokens per seed (no activation): rows of [m·4, t].
        self.tokens
            .forward(&ws.vp_features, m, &mut ws.tokens, false);
        lap(ws, 5);
        let scratch = AttnScratch {
            proj: &mut ws.proj,
            scores: &mut ws.scores,
        };
        self.attn4
            .forward(&ws.tokens, m, 4, scratch, &mut ws.tokens_attn);
        lap(ws, 6);

        // Output convolution of each token.
        for (p, conv) in self.outputs.iter().enumerate() {
            for (dst, src) in ws.token_rows[..m * t]
                .chunks_exact_mut(t)
                .zip(ws.tokens_attn.chunks_exact(4 * t))
            {
                dst.copy_from_slice(&src[p * t..(p + 1) * t]);
            }
            let out = match p {
                0 => &mut ws.angle,
                1 => &mut ws.depth,
                2 => &mut ws.width,
                _ => &mut ws.score,
            };
            conv.forward(&ws.token_rows, m, out, false);
        }
        lap(ws, 7);
        Ok(())
    }
}

impl Heads {
    /// Cylinder neighbours and their local coordinates of every seed (the seeds are the points),
    /// seeds split over the kernels' pool (each seed's list is computed alone: same results).
    fn cylinder_parallel(
        &self,
        seed_xyz: &[[f32; 3]],
        rot: &[[f32; 9]],
        idx: &mut [u32],
        local: &mut [f32],
    ) {
        let (m, ns) = (seed_xyz.len(), self.cylinder.nsample);
        let part = |c0: usize, c1: usize, idx: &mut [u32], local: &mut [f32]| {
            let (cs, rs) = (&seed_xyz[c0..c1], &rot[c0..c1]);
            self.cylinder.query(seed_xyz, cs, rs, idx);
            self.cylinder.local_xyz(seed_xyz, cs, rs, idx, local);
        };
        let tasks = (crate::kernels::threads() * 4).min(m.div_ceil(CYLINDER_TASK_SEEDS));
        if tasks < 2 || m < CYLINDER_MIN_SEEDS {
            return part(0, m, idx, local);
        }
        let (pi, pl) = (SharedMut(idx.as_mut_ptr()), SharedMut(local.as_mut_ptr()));
        crate::kernels::with_global_pool(|pool| {
            let Some(pool) = pool else {
                return part(0, m, idx, local);
            };
            pool.run(tasks, &|t| {
                let (c0, c1) = (t * m / tasks, (t + 1) * m / tasks);
                // SAFETY: task `t` alone writes seeds c0..c1 of both outputs (`ns` indices and
                // `3·ns` floats each), which outlive `run`.
                let (i, l) = unsafe {
                    (
                        std::slice::from_raw_parts_mut(pi.get().add(c0 * ns), (c1 - c0) * ns),
                        std::slice::from_raw_parts_mut(
                            pl.get().add(c0 * ns * 3),
                            (c1 - c0) * ns * 3,
                        ),
                    )
                };
                part(c0, c1, i, l);
            });
        })
    }

    /// The per-chunk grouping stages over all seeds, chunks spread over the kernels' pool:
    /// each thread takes the next chunk and runs it in its own slot of the buffers with every
    /// product on itself (one dispatch for the whole loop instead of several per chunk). A chunk
    /// is computed the same way whichever thread runs it, so results are bit-identical to one
    /// thread. Returns the time spent in SharedMLP 1, the attention and SharedMLP 2 + max, summed
    /// over the threads.
    fn group_chunks(&self, ws: &mut HeadsWorkspace, seed_xyz: &[[f32; 3]]) -> [Duration; 3] {
        let cfg = &self.cfg;
        let m = ws.seeds;
        let (ns, d, p1) = (cfg.cylinder_samples, cfg.attn16_dim(), cfg.group_mlp2[1]);
        let (hw, pw) = (
            cfg.group_mlp[0].max(cfg.group_mlp2[0]),
            cfg.group_mlp[1].max(cfg.group_mlp2[1]),
        );
        let chunk = ws.chunk_seeds;
        let nchunks = m.div_ceil(chunk);
        let sl = ns.max(4);
        // Rows each buffer region must hold: every seed's (kept), or one chunk per slot.
        let cap_rows = if ws.keep_all { m } else { ws.slots * chunk } * ns;
        assert!(
            ws.hidden.len() >= cap_rows * hw
                && ws.grouped.len() >= cap_rows * d
                && ws.attn16.len() >= cap_rows * d
                && ws.proj.len() >= cap_rows * 2 * d
                && ws.pool.len() >= cap_rows * pw
                && ws.scores.len() >= ws.slots * sl
                && ws.vp_features.len() >= m * p1,
            "heads workspace too small for its chunks"
        );
        let bufs = ChunkBufs {
            hidden: SharedMut(ws.hidden.as_mut_ptr()),
            grouped: SharedMut(ws.grouped.as_mut_ptr()),
            attn16: SharedMut(ws.attn16.as_mut_ptr()),
            proj: SharedMut(ws.proj.as_mut_ptr()),
            pool: SharedMut(ws.pool.as_mut_ptr()),
            scores: SharedMut(ws.scores.as_mut_ptr()),
            vp: SharedMut(ws.vp_features.as_mut_ptr()),
        };
        let (keep_all, cidx, local, fproj) = (
            ws.keep_all,
            &ws.cylinder_idx[..m * ns],
            &ws.local_xyz[..m * ns * 3],
            &ws.feat_proj[..m * cfg.group_mlp[0]],
        );
        let next = AtomicUsize::new(0);
        let spent: [AtomicU64; 3] = Default::default();
        let task = |t: usize| {
            let mut times = [Duration::ZERO; 3];
            loop {
                let c = next.fetch_add(1, Ordering::Relaxed);
                if c >= nchunks {
                    break;
                }
                let s0 = c * chunk;
                let n = chunk.min(m - s0);
                let base = if keep_all { s0 * ns } else { t * chunk * ns };
                let cr = n * ns;
                let b = &bufs;
                // SAFETY: rows base..base + cr of each buffer belong to this chunk alone (its
                // seeds' rows when every seed is kept, else slot `t`, which only task `t` uses),
                // scores slot `t` likewise, and vp_features rows s0..s0 + n; all were checked
                // against the lengths above and outlive the dispatch.
                let bufs = unsafe {
                    ChunkSlices {
                        hidden: b.hidden.slice(base * hw, cr * hw),
                        grouped: b.grouped.slice(base * d, cr * d),
                        attn16: b.attn16.slice(base * d, cr * d),
                        proj: b.proj.slice(base * 2 * d, cr * 2 * d),
                        pool: b.pool.slice(base * pw, cr * pw),
                        scores: b.scores.slice(t * sl, ns),
                        vp: b.vp.slice(s0 * p1, n * p1),
                    }
                };
                let rows = s0 * ns..(s0 + n) * ns;
                let lap = self.group_chunk(
                    bufs,
                    &seed_xyz[s0..s0 + n],
                    &cidx[rows.clone()],
                    &local[rows.start * 3..rows.end * 3],
                    fproj,
                );
                for (a, l) in times.iter_mut().zip(lap) {
                    *a += l;
                }
            }
            for (a, l) in spent.iter().zip(times) {
                a.fetch_add(l.as_nanos() as u64, Ordering::Relaxed);
            }
        };
        let tasks = ws.slots.min(crate::kernels::threads()).min(nchunks);
        if tasks < 2 {
            // One thread: every product may still use the pool itself.
            task(0);
        } else {
            crate::kernels::with_global_pool(|pool| match pool {
                Some(pool) => pool.run(tasks, &task),
                None => task(0),
            });
        }
        spent.map(|a| Duration::from_nanos(a.into_inner()))
    }

    /// One chunk of `n = xyz.len()` seeds: SharedMLP 1 (gathered per-seed feature part plus the
    /// per-sample xyz part), attention over each seed's samples, SharedMLP 2 and the max over
    /// the samples into `b.vp`. `idx` and `local` are the chunk's cylinder rows; `fproj` is every
    /// seed's feature part. Returns the time of the three stages.
    fn group_chunk(
        &self,
        b: ChunkSlices<'_>,
        xyz: &[[f32; 3]],
        idx: &[u32],
        local: &[f32],
        fproj: &[f32],
    ) -> [Duration; 3] {
        let cfg = &self.cfg;
        let (ns, g0, g1, d) = (
            cfg.cylinder_samples,
            cfg.group_mlp[0],
            cfg.group_mlp[1],
            cfg.attn16_dim(),
        );
        let p1 = cfg.group_mlp2[1];
        let (n, cr) = (xyz.len(), idx.len());
        let t0 = stage_clock();
        // Layer0 = per-sample xyz part + gathered per-seed feature part, ReLU.
        group0_rows(
            &self.group0_xyz,
            local,
            idx,
            fproj,
            &mut b.hidden[..cr * g0],
        );
        // Layer1 goes through `pool`, then into `grouped` next to the seed xyz.
        self.group1.forward(b.hidden, cr, b.pool, true);
        for (r, (gr, mr)) in b.grouped[..cr * d]
            .chunks_exact_mut(d)
            .zip(b.pool.chunks_exact(g1))
            .enumerate()
        {
            gr[..g1].copy_from_slice(mr);
            gr[g1..].copy_from_slice(&xyz[r / ns]);
        }
        let t1 = stage_clock();
        let scratch = AttnScratch {
            proj: b.proj,
            scores: b.scores,
        };
        self.attn16.forward(b.grouped, n, ns, scratch, b.attn16);
        let t2 = stage_clock();
        self.group2_0.forward(b.attn16, cr, b.hidden, true);
        self.group2_1.forward(b.hidden, cr, b.pool, true);
        for (out, samples) in
            b.vp.chunks_exact_mut(p1)
                .zip(b.pool[..cr * p1].chunks_exact(ns * p1))
        {
            out.copy_from_slice(&samples[..p1]);
            for sample in samples.chunks_exact(p1).skip(1) {
                for (o, &v) in out.iter_mut().zip(sample) {
                    *o = o.max(v);
                }
            }
        }
        [t1 - t0, t2 - t1, stage_clock() - t2]
    }
}

/// Seeds per task of the parallel cylinder query, and the fewest seeds it splits (the edge
/// preset's 256 take about 0.1 ms on one core).
const CYLINDER_TASK_SEEDS: usize = 32;
const CYLINDER_MIN_SEEDS: usize = 512;

/// The buffers of [`Heads::group_chunks`], shared by its tasks.
struct ChunkBufs {
    hidden: SharedMut<f32>,
    grouped: SharedMut<f32>,
    attn16: SharedMut<f32>,
    proj: SharedMut<f32>,
    pool: SharedMut<f32>,
    scores: SharedMut<f32>,
    vp: SharedMut<f32>,
}

/// One chunk's part of [`ChunkBufs`].
struct ChunkSlices<'a> {
    hidden: &'a mut [f32],
    grouped: &'a mut [f32],
    attn16: &'a mut [f32],
    proj: &'a mut [f32],
    pool: &'a mut [f32],
    scores: &'a mut [f32],
    vp: &'a mut [f32],
}

/// Seeds per chunk of the grouping stages in the engine's workspace ([`HeadsWorkspace::chunked`]):
/// 64 × 16 rows keep each layer's input and output in L2 and the buffers a few MB.
pub const CHUNK_SEEDS: usize = 32;

/// Every buffer of the heads, allocated once for `max_points` graspable rows and
/// `cfg.num_seeds` seeds. Public fields hold the last run's results (first `seeds` rows valid);
/// the per-sample ones (`hidden`, `grouped`, `attn16`) hold every seed's rows in a workspace from
/// [`HeadsWorkspace::new`], and only the last chunk of each thread (in its slot) in one from
/// [`HeadsWorkspace::chunked`].
pub struct HeadsWorkspace {
    max_points: usize,
    max_seeds: usize,
    chunk_seeds: usize,
    /// Buffer slots of the grouping stages, one per thread (see [`Heads::group_chunks`]).
    slots: usize,
    /// The per-sample buffers hold every seed's rows (each chunk at its seeds' rows), else one
    /// chunk per slot.
    keep_all: bool,
    graspable_rows: usize,
    seeds: usize,
    /// `[max_points, 3]`: objectness logits 0, 1 and graspness.
    pub graspable: Vec<f32>,
    /// `[M, 300]` view scores.
    pub view_score: Vec<f32>,
    /// `[M]` chosen view (argmax).
    pub view: Vec<u32>,
    /// `[M]` view rotation `R(-view, 0)`, row-major.
    pub view_rot: Vec<[f32; 9]>,
    /// `[M, F]` seed features plus ReLU(view.conv1) (ReLU(conv1) alone until the view head ends).
    pub features: Vec<f32>,
    /// `[M, g0]` feature part of the first grouping layer (with its bias), per seed.
    pub feat_proj: Vec<f32>,
    /// `[M, ns]` cylinder neighbours (indices into the seeds).
    pub cylinder_idx: Vec<u32>,
    /// `[M, ns, 3]` neighbours in the seed's gripper frame, divided by the radius.
    pub local_xyz: Vec<f32>,
    /// `[chunk·ns, max(g0, p0)]` hidden layer of either SharedMLP (the second overwrites the first).
    pub hidden: Vec<f32>,
    /// `[chunk, ns, d]`: first SharedMLP output (columns `..g1`) and the absolute seed xyz.
    pub grouped: Vec<f32>,
    /// `[chunk, ns, d]` output of the 16-point attention.
    pub attn16: Vec<f32>,
    /// `[M, p1]` after the second SharedMLP and the max over samples.
    pub vp_features: Vec<f32>,
    /// `[M, 4, t]` part tokens, before and after their attention.
    pub tokens: Vec<f32>,
    pub tokens_attn: Vec<f32>,
    /// Logits `[M, 13]`, `[M, 5]`, width `[M, 1]`, score logits `[M, 6]`.
    pub angle: Vec<f32>,
    pub depth: Vec<f32>,
    pub width: Vec<f32>,
    pub score: Vec<f32>,
    /// Elapsed time per stage of the last [`Heads::run_seeds`], in [`STAGES`] order.
    pub timings: [(&'static str, Duration); STAGES.len()],
    /// Attention scratch: `[rows, 2d]` products (see [`Attention`]).
    proj: Vec<f32>,
    scores: Vec<f32>,
    /// `[chunk·ns, max(g1, p1)]` output of either SharedMLP's last layer.
    pool: Vec<f32>,
    token_rows: Vec<f32>,
}

impl HeadsWorkspace {
    /// Keeps every seed's per-sample intermediates (tests and the int8 error report read them).
    pub fn new(cfg: &ArchConfig, max_points: usize) -> Self {
        Self::build(cfg, max_points, CHUNK_SEEDS, true)
    }

    /// Runs the grouping stages `chunk_seeds` seeds at a time (split between the threads
    /// [`crate::kernels::threads`] gives now, each thread its own part): same results as
    /// [`Self::new`], per-sample buffers `chunk_seeds / num_seeds` the size.
    pub fn chunked(cfg: &ArchConfig, max_points: usize, chunk_seeds: usize) -> Self {
        Self::build(cfg, max_points, chunk_seeds, false)
    }

    fn build(cfg: &ArchConfig, max_points: usize, chunk_seeds: usize, keep_all: bool) -> Self {
        let m = cfg.num_seeds;
        let slots = crate::kernels::threads().max(1);
        let c = if keep_all {
            chunk_seeds
        } else {
            chunk_seeds.div_ceil(slots)
        }
        .clamp(1, m.max(1));
        let ns = cfg.cylinder_samples;
        let rows = m * ns;
        // Rows of the per-sample buffers: every seed's, or one chunk per slot.
        let crows = if keep_all { rows } else { slots * c * ns };
        let d = cfg.attn16_dim();
        let t = cfg.token_dim;
        let z = |n: usize| vec![0f32; n];
        HeadsWorkspace {
            max_points,
            max_seeds: m,
            chunk_seeds: c,
            slots,
            keep_all,
            graspable_rows: 0,
            seeds: 0,
            graspable: z(max_points * GRASPABLE_LOGITS),
            view_score: z(m * cfg.num_views),
            view: vec![0; m],
            view_rot: vec![[0.0; 9]; m],
            features: z(m * cfg.feat_dim),
            feat_proj: z(m * cfg.group_mlp[0]),
            cylinder_idx: vec![0; rows],
            local_xyz: z(rows * 3),
            hidden: z(crows * cfg.group_mlp[0].max(cfg.group_mlp2[0])),
            grouped: z(crows * d),
            attn16: z(crows * d),
            vp_features: z(m * cfg.group_mlp2[1]),
            tokens: z(m * 4 * t),
            tokens_attn: z(m * 4 * t),
            angle: z(m * cfg.angle_classes()),
            depth: z(m * cfg.depth_classes()),
            width: z(m),
            score: z(m * cfg.num_score_classes),
            timings: STAGES.map(|s| (s, Duration::ZERO)),
            proj: z((crows * 2 * d).max(m * 4 * 2 * t)),
            scores: z(slots * ns.max(4)),
            pool: z(crows * cfg.group_mlp[1].max(cfg.group_mlp2[1])),
            token_rows: z(m * t),
        }
    }

    /// Seeds per chunk of the grouping stages.
    pub fn chunk_seeds(&self) -> usize {
        self.chunk_seeds
    }

    /// Seeds of the last [`Heads::run_seeds`].
    pub fn seeds(&self) -> usize {
        self.seeds
    }

    #[cfg(test)]
    pub(crate) fn set_seeds_for_test(&mut self, m: usize) {
        self.seeds = m;
    }

    /// Rows of the last [`Heads::graspable`] run.
    pub fn graspable_rows(&self) -> usize {
        self.graspable_rows
    }

    /// Total time of the last [`Heads::run_seeds`].
    pub fn total_time(&self) -> Duration {
        self.timings.iter().map(|t| t.1).sum()
    }
}

fn check_capacity(what: &'static str, got: usize, capacity: usize) -> Result<(), HeadsError> {
    if got > capacity {
        return Err(HeadsError::Capacity {
            what,
            got,
            capacity,
        });
    }
    Ok(())
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), HeadsError> {
    if expected != got {
        return Err(HeadsError::Shape {
            what,
            expected,
            got,
        });
    }
    Ok(())
}

fn load_dense(
    cfg: &ArchConfig,
    src: &mut dyn WeightSource,
    name: &str,
) -> Result<Dense, FormatError> {
    let spec = layer_spec(cfg, name);
    let (w, b) = load_checked(src, &spec)?;
    Ok(Dense::new(spec.cin, spec.cout, &w, b))
}

/// Splits a row-major `[cin, cout]` matrix into rows `..at` and `at..`.
fn split_rows(w: &Weights, at: usize, cout: usize) -> (Weights, Weights) {
    match w {
        Weights::F32(v) => (
            Weights::F32(v[..at * cout].to_vec()),
            Weights::F32(v[at * cout..].to_vec()),
        ),
        Weights::I8 { q, scale } => (
            Weights::I8 {
                q: q[..at * cout].to_vec(),
                scale: scale.clone(),
            },
            Weights::I8 {
                q: q[at * cout..].to_vec(),
                scale: scale.clone(),
            },
        ),
    }
}

/// Places `[cin, cout_i]` matrices side by side into one `[cin, Σ cout_i]` matrix (int8 only when
/// all are int8; otherwise dequantised to f32).
fn concat_cols(parts: &[(Weights, usize)], cin: usize) -> Weights {
    let all_i8 = parts.iter().all(|(w, _)| matches!(w, Weights::I8 { .. }));
    if all_i8 {
        let mut q = Vec::new();
        let mut scale = Vec::new();
        for i in 0..cin {
            for (w, c) in parts {
                if let Weights::I8 { q: qw, .. } = w {
                    q.extend_from_slice(&qw[i * c..(i + 1) * c]);
                }
            }
        }
        for (w, _) in parts {
            if let Weights::I8 { scale: s, .. } = w {
                scale.extend_from_slice(s);
            }
        }
        return Weights::I8 { q, scale };
    }
    let mut out = Vec::new();
    for i in 0..cin {
        for (w, c) in parts {
            match w {
                Weights::F32(v) => out.extend_from_slice(&v[i * c..(i + 1) * c]),
                Weights::I8 { q, scale } => out.extend(
                    q[i * c..(i + 1) * c]
                        .iter()
                        .zip(scale)
                        .map(|(&x, &s)| x as f32 * s),
                ),
            }
        }
    }
    Weights::F32(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model_format::{LayerKind, LayerSpec};

    #[test]
    fn heads_on_two_threads_equal_one_thread() {
        let cfg = ArchConfig::paper();
        // Every seed makes the view head's, the cylinder query's and attn4's row passes go
        // parallel too; 101 leaves the last chunk partial.
        assert!(cfg.num_seeds * 4 * cfg.token_dim >= crate::kernels::PAR_MIN_VALUES);
        assert!(cfg.num_seeds >= CYLINDER_MIN_SEEDS);
        for m in [101, cfg.num_seeds] {
            two_threads_equal_one(&cfg, m);
        }
    }

    fn two_threads_equal_one(cfg: &ArchConfig, m: usize) {
        let cfg = cfg.clone();
        let xyz: Vec<[f32; 3]> = crate::golden::uniform(11, m * 3)
            .chunks_exact(3)
            .map(|c| {
                [
                    0.05 * c[0] as f32,
                    0.05 * c[1] as f32,
                    0.5 + 0.05 * c[2] as f32,
                ]
            })
            .collect();
        let feat: Vec<f32> = crate::golden::uniform(12, m * cfg.feat_dim)
            .iter()
            .map(|&v| v as f32)
            .collect();
        let f32_heads = Heads::new(&cfg, &mut Hashed(3)).unwrap();
        let i8_heads = Heads::new(&cfg, &mut crate::model_format::Quantized(Hashed(3))).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let threads = crate::kernels::threads();
        for heads in [&f32_heads, &i8_heads] {
            let mut outs = Vec::new();
            for (t, keep) in [(1, false), (2, false), (2, true), (1, true)] {
                crate::kernels::set_threads(t);
                let mut ws = if keep {
                    HeadsWorkspace::new(&cfg, 1)
                } else {
                    HeadsWorkspace::chunked(&cfg, 1, CHUNK_SEEDS)
                };
                heads.run_seeds(&mut ws, &xyz, &feat).unwrap();
                let mut all = bits(
                    &ws.cylinder_idx
                        .iter()
                        .map(|&i| i as f32)
                        .collect::<Vec<_>>(),
                );
                for v in [
                    &ws.local_xyz,
                    &ws.vp_features,
                    &ws.angle,
                    &ws.depth,
                    &ws.width,
                    &ws.score,
                ] {
                    all.extend(bits(v));
                }
                if keep {
                    let rows = m * cfg.cylinder_samples * cfg.attn16_dim();
                    all.extend(bits(&ws.grouped[..rows]));
                    all.extend(bits(&ws.attn16[..rows]));
                }
                outs.push(all);
            }
            assert_eq!(outs[0], outs[1], "chunked, 2 threads");
            assert_eq!(outs[2], outs[3], "keep all, 2 threads");
            let common = outs[0].len();
            assert_eq!(outs[0], outs[2][..common], "keep all against chunked");
        }
        crate::kernels::set_threads(threads);
    }

    /// Deterministic pseudo-random weights for every layer.
    pub(crate) struct Hashed(pub u64);
    impl WeightSource for Hashed {
        fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
            self.0 += 1;
            let n: usize = spec.weight_shape().iter().product();
            let u = crate::golden::uniform(self.0, n + spec.cout);
            let s = if spec.kind == LayerKind::LayerNorm {
                0.05
            } else {
                1.0 / (spec.cin as f64).sqrt()
            };
            let off = if spec.kind == LayerKind::LayerNorm {
                1.0
            } else {
                0.0
            };
            let w = u[..n].iter().map(|&v| (off + 1.7 * s * v) as f32).collect();
            let b = u[n..].iter().map(|&v| (0.1 * v) as f32).collect();
            Ok((Weights::F32(w), b))
        }
    }

    fn naive_linear(x: &[f32], d: &Dense) -> Vec<f32> {
        let (cin, cout) = (d.cin(), d.cout());
        // Recover W from unit rows.
        let mut w = vec![0f32; cin * cout];
        let mut e = vec![0f32; cin];
        let mut y = vec![0f32; cout];
        for i in 0..cin {
            e.fill(0.0);
            e[i] = 1.0;
            d.forward(&e, 1, &mut y, false);
            for o in 0..cout {
                w[i * cout + o] = y[o] - d.b[o];
            }
        }
        x.chunks_exact(cin)
            .flat_map(|r| {
                (0..cout)
                    .map(|o| d.b[o] + (0..cin).map(|i| r[i] * w[i * cout + o]).sum::<f32>())
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// The fused xyz part of grouping layer 0 gives, for int8 weights, exactly the int8 GEMM's
    /// bits (then the gathered feature part and the ReLU), on every kernel path; f32 within
    /// rounding of it.
    #[test]
    fn group0_rows_match_the_gemm() {
        let (rows, g0, seeds) = (53, 37, 7);
        let v = |seed, n| -> Vec<f32> {
            crate::golden::uniform(seed, n)
                .into_iter()
                .map(|v| v as f32)
                .collect()
        };
        let mut local = v(1, rows * 3);
        local[3..6].fill(0.0); // an all-zero row: scale 0
        let fproj = v(2, seeds * g0);
        let idx: Vec<u32> = (0..rows as u32).map(|r| (r * 5) % seeds as u32).collect();
        let w = v(3, 3 * g0);
        let (q, scale) = crate::model_format::quantize_per_channel(&w, g0);
        for weights in [Weights::F32(w.clone()), Weights::I8 { q, scale }] {
            let int8 = matches!(weights, Weights::I8 { .. });
            let mut got = vec![f32::NAN; rows * g0];
            group0_rows(&XyzWeights::new(&weights), &local, &idx, &fproj, &mut got);
            for path in crate::kernels::Path::ALL {
                if !path.supported() {
                    continue;
                }
                let m = crate::kernels::PackedMatrix::from_weights_on(path, 3, g0, &weights);
                let mut want = vec![0f32; rows * g0];
                m.matmul(&local, rows, &mut want, false);
                for (r, h) in want.chunks_exact_mut(g0).enumerate() {
                    let k = idx[r] as usize;
                    for (hv, &f) in h.iter_mut().zip(&fproj[k * g0..(k + 1) * g0]) {
                        *hv = (*hv + f).max(0.0);
                    }
                }
                if int8 {
                    let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&got), bits(&want), "{path:?}");
                } else {
                    let err = got
                        .iter()
                        .zip(&want)
                        .fold(0f32, |e, (a, b)| e.max((a - b).abs()));
                    assert!(err < 1e-5, "{path:?}: {err}");
                }
            }
        }
    }

    /// The folded attention (two products) against the module as written (four), in f64 on
    /// the same weights.
    #[test]
    fn attention_matches_a_naive_implementation() {
        let cfg = ArchConfig::edge();
        let prefix = "grasp_head.global_interaction_module";
        let a = Attention::load(&cfg, &mut Hashed(7), prefix).unwrap();
        // The same source again: the four linears exactly as the file holds them.
        let mut src = Hashed(7);
        let lin: Vec<Dense> = (0..4)
            .map(|i| load_dense(&cfg, &mut src, &format!("{prefix}.msa.linears.{i}")).unwrap())
            .collect();
        let (d, groups, len) = (a.dim(), 3, 4);
        let x: Vec<f32> = crate::golden::uniform(99, groups * len * d)
            .iter()
            .map(|&v| v as f32)
            .collect();
        let n = groups * len * d;
        let (mut proj, mut sc, mut y) = (vec![0.0; 2 * n], vec![0.0; len], vec![0.0; n]);
        let s = AttnScratch {
            proj: &mut proj,
            scores: &mut sc,
        };
        a.forward(&x, groups, len, s, &mut y);

        let (qn, kn, vn) = (
            naive_linear(&x, &lin[0]),
            naive_linear(&x, &lin[1]),
            naive_linear(&x, &lin[2]),
        );
        let mut ctx = vec![0f32; n];
        for g in 0..groups {
            for i in 0..len {
                let r = |m: &[f32], j: usize| m[(g * len + j) * d..(g * len + j + 1) * d].to_vec();
                let logits: Vec<f64> = (0..len)
                    .map(|j| {
                        let (qi, kj) = (r(&qn, i), r(&kn, j));
                        (0..d).map(|c| qi[c] as f64 * kj[c] as f64).sum::<f64>() / (d as f64).sqrt()
                    })
                    .collect();
                let mx = logits.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..d {
                    let sum: f64 = (0..len).map(|j| e[j] / z * r(&vn, j)[c] as f64).sum();
                    ctx[(g * len + i) * d + c] = sum as f32;
                }
            }
        }
        let mut want = naive_linear(&ctx, &lin[3]);
        for (w, &xv) in want.iter_mut().zip(&x) {
            *w += xv;
        }
        for row in want.chunks_exact_mut(d) {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            for (c, v) in row.iter_mut().enumerate() {
                *v = ((*v as f64 - mean) / (var + 1e-5).sqrt() * a.gamma[c] as f64
                    + a.beta[c] as f64) as f32;
            }
        }
        let err = y
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(err < 1e-4, "max error {err}");
    }

    #[test]
    fn graspable_head_and_seed_mask() {
        let cfg = ArchConfig::edge();
        let heads = Heads::new(&cfg, &mut Hashed(2)).unwrap();
        let mut ws = HeadsWorkspace::new(&cfg, 8);
        let f = cfg.feat_dim;
        let feat: Vec<f32> = crate::golden::uniform(5, 8 * f)
            .iter()
            .map(|&v| 3.0 * v as f32)
            .collect();
        heads.graspable(&mut ws, &feat, 8).unwrap();
        assert_eq!(ws.graspable_rows(), 8);
        let want = naive_linear(&feat, &heads.graspable);
        for i in 0..8 {
            let r = &want[i * 3..i * 3 + 3];
            for (a, b) in ws.graspable[i * 3..i * 3 + 3].iter().zip(r) {
                assert!((a - b).abs() < 1e-4);
            }
            let mask = r[1] > r[0] && r[2] > cfg.graspness_threshold;
            assert_eq!(heads.is_graspable(&ws, i), mask);
        }
        // Ties in objectness go to class 0 (not graspable), like torch.argmax.
        ws.graspable[..3].copy_from_slice(&[1.0, 1.0, 5.0]);
        assert!(!heads.is_graspable(&ws, 0));
        ws.graspable[..3].copy_from_slice(&[0.0, 1.0, 0.1]);
        assert!(!heads.is_graspable(&ws, 0));
        assert!(heads.graspable(&mut ws, &vec![0.0; 9 * f], 9).is_err());
    }

    #[test]
    fn argmax_takes_the_first_maximum() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 2.0]), 1);
        assert_eq!(argmax(&[5.0]), 0);
    }

    #[test]
    fn edge_heads_run_and_refuse_too_many_seeds() {
        let cfg = ArchConfig::edge();
        let heads = Heads::new(&cfg, &mut Hashed(1)).unwrap();
        let mut ws = HeadsWorkspace::new(&cfg, 100);
        let m = 50;
        let xyz: Vec<[f32; 3]> = crate::golden::uniform(3, m * 3)
            .chunks_exact(3)
            // Spread out, so each cylinder holds few seeds (the centre among them).
            .map(|c| {
                [
                    0.3 * c[0] as f32,
                    0.3 * c[1] as f32,
                    0.5 + 0.3 * c[2] as f32,
                ]
            })
            .collect();
        let feat: Vec<f32> = crate::golden::uniform(4, m * cfg.feat_dim)
            .iter()
            .map(|&v| v as f32)
            .collect();
        heads.run_seeds(&mut ws, &xyz, &feat).unwrap();
        assert_eq!(ws.seeds(), m);
        assert!(ws.score[..m * 6].iter().all(|v| v.is_finite()));
        assert!(ws.cylinder_idx[..m * 16]
            .chunks_exact(16)
            .enumerate()
            .all(|(i, s)| s.contains(&(i as u32))));
        let too_many = vec![[0.0; 3]; cfg.num_seeds + 1];
        let f2 = vec![0.0; too_many.len() * cfg.feat_dim];
        assert!(heads.run_seeds(&mut ws, &too_many, &f2).is_err());
    }
}
