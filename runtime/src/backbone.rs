//! The sparse voxel UNet of EconomicGrasp (`TDUnet`, MinkUNet14D-style; spec §1.2), with
//! MinkowskiEngine's semantics and BatchNorm folded into every convolution:
//!
//! ```text
//! stem   relu(conv k5)                                     stride 1
//! enc i  relu(conv k2 s2) → BasicBlock          i = 1..4   strides 2, 4, 8, 16
//! dec i  relu(convtr k2 s2) → cat(·, skip) → BasicBlock    strides 8, 4, 2, 1 (blocks 5..8)
//! final  1×1 with bias, no ReLU
//! ```
//! BasicBlock: `relu(conv2(relu(conv1 x)) + ds(x))`, `ds` a 1×1 when the width changes, else the
//! identity. The skips are the stem and blocks 1..3; `cat` puts the decoder output first.
//!
//! [`BackboneWorkspace`] owns every buffer (sized by the voxel capacity) and the per-frame
//! [`CoordHierarchy`]; [`Backbone::forward`] allocates nothing.

use std::time::Duration;

use crate::cpu_time::stage_clock;

use crate::kernel_map::{CoordHierarchy, KernelMap};
use crate::kernels::rows::{residual_relu, residual_relu_into};
use crate::kernels::{QuantBuf, Weights};
use crate::model_format::{layer_spec, ArchConfig, FormatError, LayerSpec, WeightSource};
use crate::nn::Dense;
use crate::sparse_conv::{OnesInputConv, SparseConv};
use crate::voxel::VoxelError;

/// The UNet's topology, the one list that the runtime's backbone, `bench` and the exporter's
/// trainer all read: coordinate levels, which layer moves between them, which maps each uses.
pub mod topology {
    /// Coordinate levels: strides 1, 2, 4, 8, 16.
    pub const LEVELS: usize = 5;
    /// Stride-2 convolutions, level l → l + 1 (each followed by block l + 1 on level l + 1).
    pub const DOWN_LAYERS: [&str; LEVELS - 1] =
        ["conv1p1s2", "conv2p2s2", "conv3p4s2", "conv4p8s2"];
    /// Transposed convolutions of the decoder, in order: `UP_LAYERS[i]` goes from level
    /// `LEVELS − 1 − i` to `LEVELS − 2 − i` over that level's stride-2 map, then block 5 + i runs
    /// on `cat(output, skip)`, the skip being the stem (level 0) or block `LEVELS − 2 − i`.
    pub const UP_LAYERS: [&str; LEVELS - 1] =
        ["convtr4p16s2", "convtr5p8s2", "convtr6p4s2", "convtr7p2s2"];
    /// Coordinate level of each stage of [`super::STAGES`].
    pub const STAGE_LEVEL: [usize; 10] = [0, 1, 2, 3, 4, 3, 2, 1, 0, 0];
    /// The submanifold maps a network with stem kernel `stem_kernel` needs: (level, k).
    pub fn submanifold_maps(stem_kernel: usize) -> Vec<(usize, usize)> {
        let mut v = vec![(0, stem_kernel)];
        v.extend((0..LEVELS).map(|l| (l, 3)));
        v
    }
}
use topology::{DOWN_LAYERS, LEVELS, STAGE_LEVEL, UP_LAYERS};

/// Stage names, in forward order; [`BackboneWorkspace::stage`] takes these.
pub const STAGES: [&str; 10] = [
    "stem", "block1", "block2", "block3", "block4", "block5", "block6", "block7", "block8", "final",
];

/// Timed parts of a forward pass, in order ([`BackboneWorkspace::timings`]).
pub const TIMED: [&str; 11] = [
    "kernel maps",
    "stem s1",
    "enc s2",
    "enc s4",
    "enc s8",
    "enc s16",
    "dec s8",
    "dec s4",
    "dec s2",
    "dec s1",
    "final",
];

/// `relu(conv2(relu(conv1 x)) + ds(x))`, all at one coordinate set.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: SparseConv,
    conv2: SparseConv,
    ds: Option<Dense>,
}

impl BasicBlock {
    fn load(cfg: &ArchConfig, src: &mut dyn WeightSource, name: &str) -> Result<Self, FormatError> {
        let prefix = format!("backbone.{name}.0");
        let ds_name = format!("{prefix}.downsample");
        let has_ds = crate::model_format::layers(cfg)
            .iter()
            .any(|l| l.name == ds_name);
        Ok(BasicBlock {
            conv1: sparse(cfg, src, &format!("{prefix}.conv1"))?,
            conv2: sparse(cfg, src, &format!("{prefix}.conv2"))?,
            ds: if has_ds {
                Some(dense(cfg, src, &ds_name)?)
            } else {
                None
            },
        })
    }

    /// `out[n, cout] = block(x[n, cin])`; `tmp` and `res` hold `n·cout` floats. The 1×1
    /// downsample runs right after conv1, on the same quantised input (int8).
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        map: &KernelMap,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        tmp: &mut [f32],
        res: &mut [f32],
        xq: &mut QuantBuf,
    ) {
        let c = self.conv2.cout();
        let x = &x[..n * self.conv1.cin()];
        self.conv1.forward(map, x, tmp, n, true, xq);
        if let Some(ds) = &self.ds {
            ds.forward_quantized(x, xq, n, res, false);
        }
        self.conv2
            .forward(map, &tmp[..n * self.conv1.cout()], out, n, false, xq);
        match &self.ds {
            Some(_) => residual_relu(&mut out[..n * c], &res[..n * c]),
            None => residual_relu(&mut out[..n * c], &x[..n * c]),
        }
    }

    /// [`Self::forward`] with the input in `buf` (`[n, cin]`), which the block overwrites, and
    /// its output (`[n, cout]`, same bits) left where `out` says. With a downsample, the input
    /// is dead once conv1 and the downsample (into `res`) have read it, so conv2 writes over it;
    /// without one, conv2 goes to `res` and the input is the identity residual. Either way the
    /// join adds the same two terms (in either order: the same sum).
    #[allow(clippy::too_many_arguments)]
    fn forward_over(
        &self,
        map: &KernelMap,
        buf: &mut [f32],
        n: usize,
        tmp: &mut [f32],
        res: &mut [f32],
        xq: &mut QuantBuf,
        out: BlockOut,
    ) {
        let c = self.conv2.cout();
        let x = &buf[..n * self.conv1.cin()];
        self.conv1.forward(map, x, tmp, n, true, xq);
        let h = &tmp[..n * self.conv1.cout()];
        match &self.ds {
            Some(ds) => {
                ds.forward_quantized(x, xq, n, res, false);
                self.conv2.forward(map, h, buf, n, false, xq);
            }
            None => self.conv2.forward(map, h, res, n, false, xq),
        }
        let (buf, res) = (&mut buf[..n * c], &mut res[..n * c]);
        match out {
            BlockOut::Buf => residual_relu(buf, res),
            BlockOut::Res => residual_relu_into(buf, res),
        }
    }
}

/// Where [`BasicBlock::forward_over`] leaves a block's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BlockOut {
    /// Over the block's input, in `buf`.
    Buf,
    /// In `res`, so that it outlives `buf`.
    Res,
}

fn request(
    cfg: &ArchConfig,
    src: &mut dyn WeightSource,
    name: &str,
) -> Result<(LayerSpec, Weights, Vec<f32>), FormatError> {
    let spec = layer_spec(cfg, name);
    let (w, b) = src.layer(&spec)?;
    Ok((spec, w, b))
}

fn sparse(
    cfg: &ArchConfig,
    src: &mut dyn WeightSource,
    name: &str,
) -> Result<SparseConv, FormatError> {
    let (spec, w, b) = request(cfg, src, name)?;
    SparseConv::new(&spec, &w, b)
}

fn dense(cfg: &ArchConfig, src: &mut dyn WeightSource, name: &str) -> Result<Dense, FormatError> {
    let (spec, w, b) = request(cfg, src, name)?;
    let n = spec.cin * spec.cout;
    let ok = match &w {
        Weights::F32(v) => v.len() == n,
        Weights::I8 { q, scale } => q.len() == n && scale.len() == spec.cout,
    };
    if !ok {
        return Err(FormatError::Tensor {
            name: format!("{name}.weight"),
            reason: format!("expected {}×{} values", spec.cin, spec.cout),
        });
    }
    if b.len() != spec.cout {
        return Err(FormatError::Tensor {
            name: format!("{name}.bias"),
            reason: format!("expected {} values, got {}", spec.cout, b.len()),
        });
    }
    Ok(Dense::new(spec.cin, spec.cout, &w, b))
}

fn four<T: std::fmt::Debug>(v: Vec<T>) -> [T; 4] {
    v.try_into().expect("four layers")
}

/// The backbone's layers, loaded once.
#[derive(Debug, Clone)]
pub struct Backbone {
    stem_kernel: usize,
    /// Width of each stage (checked against the workspace's).
    widths: [usize; 10],
    /// The input features are all ones (occupancy), so the stem needs no GEMM.
    stem: OnesInputConv,
    /// conv1p1s2 … conv4p8s2.
    down: [SparseConv; 4],
    /// block1 … block4.
    enc: [BasicBlock; 4],
    /// convtr4p16s2 … convtr7p2s2.
    up: [SparseConv; 4],
    /// block5 … block8.
    dec: [BasicBlock; 4],
    final_: Dense,
}

impl Backbone {
    /// Requests every `backbone.*` layer of `cfg` from `src` (names as in `model_format::layers`).
    pub fn new(cfg: &ArchConfig, src: &mut dyn WeightSource) -> Result<Backbone, FormatError> {
        let (spec, w, b) = request(cfg, src, "backbone.conv0p1s1")?;
        let stem = OnesInputConv::new(&spec, &w, b)?;
        let (d, u) = (DOWN_LAYERS, UP_LAYERS);
        let mut down = Vec::with_capacity(4);
        let mut enc = Vec::with_capacity(4);
        for (i, name) in d.iter().enumerate() {
            down.push(sparse(cfg, src, &format!("backbone.{name}"))?);
            enc.push(BasicBlock::load(cfg, src, &format!("block{}", i + 1))?);
        }
        let mut up = Vec::with_capacity(4);
        let mut dec = Vec::with_capacity(4);
        for (i, name) in u.iter().enumerate() {
            up.push(sparse(cfg, src, &format!("backbone.{name}"))?);
            dec.push(BasicBlock::load(cfg, src, &format!("block{}", i + 5))?);
        }
        let final_ = dense(cfg, src, "backbone.final")?;
        Ok(Backbone {
            stem_kernel: cfg.stem_kernel,
            widths: stage_widths(cfg),
            stem,
            down: four(down),
            enc: four(enc),
            up: four(up),
            dec: four(dec),
            final_,
        })
    }

    /// Output feature width.
    pub fn feat_dim(&self) -> usize {
        self.final_.cout()
    }

    /// Features `[n, feat_dim]` of the unique input voxels `coords`, rows in the input order.
    pub fn forward<'w>(
        &self,
        ws: &'w mut BackboneWorkspace,
        coords: &[[i32; 3]],
    ) -> Result<&'w [f32], VoxelError> {
        let mut clock = self.trunk(ws, coords, true)?;
        let n0 = ws.maps.level(0).len();
        let (body, fin) = ws.stages.split_at_mut(9);
        let b8 = &body[8][..n0 * self.final_.cin()];
        if ws.inv_perm.is_empty() {
            self.final_.forward(b8, n0, &mut fin[0], false)
        } else {
            self.final_
                .forward_gather(b8, &ws.inv_perm, &mut fin[0], false);
        }
        clock.lap(&mut ws.timings);
        Ok(&ws.stages[9][..ws.n_input * self.feat_dim()])
    }

    /// Everything but the final 1×1 layer (its time slot is zeroed): the engine then computes the
    /// final features only in chunks and for the seeds ([`Self::final_rows`]), so the
    /// `[voxels, feat_dim]` output is never stored. `stage("final")` is not filled, and the
    /// decoder's stages are not kept (each decoder block writes its output over its
    /// concatenated input, which the next level's transposed convolution reads): `stage` gives
    /// `block8` but not `block5`..`block7`. Same bits as [`Self::forward`], with the memory of
    /// four stride-1..8 activations less.
    pub fn forward_trunk(
        &self,
        ws: &mut BackboneWorkspace,
        coords: &[[i32; 3]],
    ) -> Result<(), VoxelError> {
        self.trunk(ws, coords, false).map(|_| ())
    }

    /// Stem, encoder and decoder; `keep`: every stage in its own buffer, else the decoder's in
    /// `cat` (see [`Self::forward_trunk`]).
    fn trunk(
        &self,
        ws: &mut BackboneWorkspace,
        coords: &[[i32; 3]],
        keep: bool,
    ) -> Result<Clock, VoxelError> {
        assert_eq!(
            ws.widths, self.widths,
            "workspace built for another configuration"
        );
        let t0 = stage_clock();
        ws.input.clear();
        ws.n_input = 0;
        ws.decoder_kept = keep;
        ws.maps.build(coords)?;
        ws.input.extend_from_slice(coords);
        ws.n_input = coords.len();
        let mut clock = Clock { last: t0, i: 0 };
        clock.lap(&mut ws.timings);

        let BackboneWorkspace {
            maps,
            stages,
            widths,
            t_down,
            t_up,
            cat,
            tmp,
            inv_perm,
            xq,
            timings,
            ..
        } = ws;
        let n = |l: usize| maps.level(l).len();

        // Stem, on all-ones input features.
        let stem_map = maps.submanifold(0, self.stem_kernel);
        self.stem.forward(stem_map, &mut stages[0], n(0), true);
        clock.lap(timings);

        // Encoder: stage i + 1 = block(i+1)(relu(down_i(stage i))).
        // The residual of a block goes through `t_up`, which is free until the decoder.
        for i in 0..4 {
            let (prev, rest) = stages.split_at_mut(i + 1);
            let x = &prev[i][..n(i) * widths[i]];
            self.down[i].forward(maps.down(i), x, t_down, n(i + 1), true, xq);
            let map = maps.submanifold(i + 1, 3);
            self.enc[i].forward(map, t_down, n(i + 1), &mut rest[0], tmp, t_up, xq);
            clock.lap(timings);
        }

        // Decoder: stage 5 + i at level 3 − i = block(cat(relu(up_i(stage 4 + i)), skip)).
        // The transposed convolution writes the concatenation itself (its output in the first
        // columns, the skip copied in as each row range is done). Unless `keep`, blocks 5..7
        // write into `t_up`, where the next level's transposed convolution reads them, and
        // block 8 over its input in `cat`.
        for i in 0..4 {
            let lf = 3 - i;
            let (up, dec) = (&self.up[i], &self.dec[i]);
            let nx = n(lf + 1) * widths[4 + i];
            let nl = n(lf);
            let w = dec.conv1.cin();
            let cs = w - up.cout();
            let x = match keep || i == 0 {
                true => &stages[4 + i][..nx],
                false => &t_up[..nx],
            };
            // Skip of level lf: the stem (level 0) or block lf.
            let skip = (&stages[lf][..], cs);
            up.forward_transposed_concat(maps.down(lf), x, skip, cat, nl, true, xq);
            let map = maps.submanifold(lf, 3);
            // The transposed convolution's input (`t_up` unless `keep`) is dead: `t_up` takes
            // the residual (and, for blocks 5..7 unless `keep`, the output).
            match (keep, i) {
                (true, _) => dec.forward(map, cat, nl, &mut stages[5 + i], tmp, t_up, xq),
                (false, 3) => dec.forward_over(map, cat, nl, tmp, t_up, xq, BlockOut::Buf),
                (false, _) => dec.forward_over(map, cat, nl, tmp, t_up, xq, BlockOut::Res),
            }
            clock.lap(timings);
        }

        // The final 1×1 reads input row i from level-0 row inv[i].
        inv_perm.clear();
        if let Some(perm) = maps.perm() {
            inv_perm.resize(perm.len(), 0);
            for (r, &i) in perm.iter().enumerate() {
                inv_perm[i as usize] = r as u32;
            }
        }
        timings[TIMED.len() - 1].1 = Duration::ZERO;
        Ok(clock)
    }

    /// Final features of the input voxels `input_rows` (indices in the input order of the last
    /// [`Self::forward_trunk`]) into `out` (`[input_rows.len(), feat_dim]`), exactly the rows
    /// [`Self::forward`] computes; the time adds to the `final` slot.
    pub fn final_rows(&self, ws: &mut BackboneWorkspace, input_rows: &[u32], out: &mut [f32]) {
        let t0 = stage_clock();
        self.trunk_rows_through(ws, &self.final_, input_rows, out);
        let slot = &mut ws.timings[TIMED.len() - 1].1;
        *slot += stage_clock() - t0;
    }

    /// `layer` (a 1×1 layer on the trunk's last features, as the final layer is) on the input
    /// voxels `input_rows` into `out` (`[input_rows.len(), layer.cout()]`); not timed.
    pub fn trunk_rows_through(
        &self,
        ws: &mut BackboneWorkspace,
        layer: &Dense,
        input_rows: &[u32],
        out: &mut [f32],
    ) {
        assert_eq!(
            layer.cin(),
            self.final_.cin(),
            "a layer on the trunk features"
        );
        let n0 = ws.maps.level(0).len();
        let b8 = match ws.decoder_kept {
            true => &ws.stages[8][..n0 * layer.cin()],
            false => &ws.cat[..n0 * layer.cin()],
        };
        ws.final_idx.clear();
        if ws.inv_perm.is_empty() {
            ws.final_idx.extend_from_slice(input_rows);
        } else {
            ws.final_idx
                .extend(input_rows.iter().map(|&i| ws.inv_perm[i as usize]));
        }
        layer.forward_gather(b8, &ws.final_idx, out, false);
    }

    /// The final features of `input_rows` into the workspace's scratch, read back with
    /// [`BackboneWorkspace::final_scratch`]: computed as [`Self::final_rows`] does after
    /// [`Self::forward_trunk`], copied from the `final` stage after [`Self::forward`]. The
    /// scratch holds the convolutions' intermediates during a pass, so it costs no memory of its
    /// own; it is valid until the next pass. Panics if the workspace was built for fewer rows
    /// ([`BackboneWorkspace::with_final_rows`]).
    pub fn final_rows_to_scratch(&self, ws: &mut BackboneWorkspace, input_rows: &[u32]) {
        let f = self.feat_dim();
        let n = input_rows.len() * f;
        assert!(
            n <= ws.tmp.len(),
            "{} final rows do not fit the workspace's scratch",
            input_rows.len()
        );
        let mut out = std::mem::take(&mut ws.tmp);
        if ws.decoder_kept {
            let feats = &ws.stages[9];
            for (o, &i) in out[..n].chunks_exact_mut(f).zip(input_rows) {
                let i = i as usize;
                o.copy_from_slice(&feats[i * f..(i + 1) * f]);
            }
        } else {
            self.final_rows(ws, input_rows, &mut out[..n]);
        }
        ws.tmp = out;
        ws.scratch_rows = input_rows.len();
    }
}

/// Lap clock of one forward pass.
struct Clock {
    last: Duration,
    i: usize,
}

impl Clock {
    fn lap(&mut self, t: &mut [(&'static str, Duration); TIMED.len()]) {
        let now = stage_clock();
        t[self.i].1 = now - self.last;
        self.last = now;
        self.i += 1;
    }
}

fn stage_widths(cfg: &ArchConfig) -> [usize; 10] {
    let p = cfg.planes;
    [
        cfg.init_dim,
        p[0],
        p[1],
        p[2],
        p[3],
        p[4],
        p[5],
        p[6],
        p[7],
        cfg.feat_dim,
    ]
}

/// Every buffer of a backbone forward pass, allocated once for `max_voxels` input voxels.
#[derive(Debug)]
pub struct BackboneWorkspace {
    maps: CoordHierarchy,
    /// Output of each of [`STAGES`], `max_voxels × width` floats.
    stages: [Vec<f32>; 10],
    widths: [usize; 10],
    t_down: Vec<f32>,
    /// The residual of every block; unless the decoder's stages are kept, also the output of
    /// blocks 5..7 (each the next level's transposed-convolution input).
    t_up: Vec<f32>,
    cat: Vec<f32>,
    tmp: Vec<f32>,
    /// Level-0 row of each input row (empty when the input is in key order).
    inv_perm: Vec<u32>,
    /// Level-0 rows of one [`Backbone::final_rows`] call.
    final_idx: Vec<u32>,
    /// Rows in `tmp` of the last [`Backbone::final_rows_to_scratch`].
    scratch_rows: usize,
    /// Each layer's input quantised once (int8 models).
    xq: QuantBuf,
    /// The last pass kept the decoder's stages in their buffers (else block 5..8 wrote into
    /// `cat`, where block8's output is).
    decoder_kept: bool,
    input: Vec<[i32; 3]>,
    n_input: usize,
    timings: [(&'static str, Duration); TIMED.len()],
}

impl BackboneWorkspace {
    pub fn new(cfg: &ArchConfig, max_voxels: usize) -> Self {
        Self::with_final_rows(cfg, max_voxels, 0)
    }

    /// [`Self::new`], with scratch for `max_final_rows` rows of
    /// [`Backbone::final_rows_to_scratch`].
    pub fn with_final_rows(cfg: &ArchConfig, max_voxels: usize, max_final_rows: usize) -> Self {
        let p = cfg.planes;
        let i0 = cfg.init_dim;
        let widths = stage_widths(cfg);
        let skips = [p[2], p[1], p[0], i0];
        let max_cat = (0..4).map(|i| p[4 + i] + skips[i]).max().unwrap();
        let max_plane = *p.iter().max().unwrap();
        let max_ch = max_cat.max(max_plane).max(i0);
        // Zeroed allocations: pages not touched by a frame are never committed.
        let buf = |c: usize| vec![0f32; max_voxels * c];
        let subm = topology::submanifold_maps(cfg.stem_kernel);
        BackboneWorkspace {
            maps: CoordHierarchy::new(LEVELS, max_voxels, &subm),
            stages: widths.map(buf),
            widths,
            t_down: buf(max_plane.max(i0)),
            t_up: buf(max_plane),
            cat: buf(max_cat),
            tmp: vec![0f32; (max_voxels * max_plane).max(max_final_rows * cfg.feat_dim)],
            inv_perm: Vec::with_capacity(max_voxels),
            final_idx: Vec::with_capacity(max_voxels),
            scratch_rows: 0,
            xq: QuantBuf::new(max_voxels, max_ch),
            decoder_kept: true,
            input: Vec::with_capacity(max_voxels),
            n_input: 0,
            timings: TIMED.map(|t| (t, Duration::ZERO)),
        }
    }

    /// Coordinates (input-voxel units) and features `[n, width]` of stage `name` of the last
    /// frame (one of [`STAGES`]). Rows are in the backbone's order (coordinate-key order), except
    /// `final`, which is in the input order. After [`Backbone::forward_trunk`], `block5`..`block7`
    /// are `None` (not kept) and `final` holds no features of that frame.
    pub fn stage(&self, name: &str) -> Option<(&[[i32; 3]], &[f32])> {
        let s = STAGES.iter().position(|&s| s == name)?;
        let coords = if s == 9 {
            &self.input[..self.n_input]
        } else {
            self.maps.level(STAGE_LEVEL[s]).coords()
        };
        let buf = match (self.decoder_kept, s) {
            (false, 5..=7) => return None,
            (false, 8) => &self.cat,
            _ => &self.stages[s],
        };
        Some((coords, &buf[..coords.len() * self.widths[s]]))
    }

    /// The rows of the last [`Backbone::final_rows_to_scratch`], `[rows, feat_dim]`.
    pub fn final_scratch(&self) -> &[f32] {
        &self.tmp[..self.scratch_rows * self.widths[9]]
    }

    /// Elapsed time of each part of the last forward pass (names in [`TIMED`]).
    pub fn timings(&self) -> &[(&'static str, Duration)] {
        &self.timings
    }

    /// The coordinate sets and kernel maps of the last frame.
    pub fn maps(&self) -> &CoordHierarchy {
        &self.maps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model_format::{layers, LayerKind};
    use std::collections::HashMap;

    /// Random weights for any layer, recording the names asked for.
    struct RandomSource {
        asked: Vec<String>,
    }
    impl WeightSource for RandomSource {
        fn layer(&mut self, spec: &LayerSpec) -> Result<(Weights, Vec<f32>), FormatError> {
            self.asked.push(spec.name.clone());
            let n: usize = spec.weight_shape().iter().product();
            let t = self.asked.len() as u64;
            let fan = (spec.kvol() * spec.cin) as f64;
            let w = crate::golden::uniform(t, n)
                .iter()
                .map(|u| (u * (3.0 / fan).sqrt()) as f32)
                .collect();
            let b = crate::golden::uniform(t + 500, spec.cout)
                .iter()
                .map(|u| (0.1 * u) as f32)
                .collect();
            Ok((Weights::F32(w), b))
        }
    }

    fn model(cfg: &ArchConfig) -> Backbone {
        let mut src = RandomSource { asked: vec![] };
        let b = Backbone::new(cfg, &mut src).unwrap();
        let mut want: Vec<String> = layers(cfg)
            .into_iter()
            .filter(|l| l.name.starts_with("backbone."))
            .map(|l| l.name)
            .collect();
        want.sort();
        src.asked.sort();
        assert_eq!(src.asked, want);
        b
    }

    #[test]
    fn requests_every_backbone_layer_and_runs_both_presets() {
        for cfg in [ArchConfig::paper(), ArchConfig::edge()] {
            let b = model(&cfg);
            let mut ws = BackboneWorkspace::new(&cfg, 300);
            let coords = crate::kernel_map::tests::random_coords(200, 8, 3);
            let y = b.forward(&mut ws, &coords).unwrap().to_vec();
            assert_eq!(y.len(), 200 * cfg.feat_dim);
            assert!(y.iter().all(|v| v.is_finite()));
            assert!(y.iter().any(|&v| v != 0.0));
            assert_eq!(ws.timings().len(), TIMED.len());
            for s in STAGES {
                let (c, f) = ws.stage(s).unwrap();
                assert!(!c.is_empty() && f.iter().all(|v| v.is_finite()), "{s}");
            }
        }
    }

    /// The trunk (decoder blocks writing over `cat`) gives block8 and, row by row through the
    /// scratch, the final features of the full pass that keeps every stage, bit for bit; the
    /// stages it does not keep are not offered.
    #[test]
    fn trunk_and_scratch_rows_equal_the_full_pass() {
        for cfg in [ArchConfig::paper(), ArchConfig::edge()] {
            let b = model(&cfg);
            let f = cfg.feat_dim;
            let mut ws = BackboneWorkspace::with_final_rows(&cfg, 300, 7);
            let coords = crate::kernel_map::tests::random_coords(250, 9, 5);
            let full = b.forward(&mut ws, &coords).unwrap().to_vec();
            let b8 = ws.stage("block8").unwrap().1.to_vec();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let rows: Vec<u32> = vec![3, 0, 249, 17, 17, 100, 42];
            let pick = |rows: &[u32]| {
                rows.iter()
                    .flat_map(|&r| full[r as usize * f..(r as usize + 1) * f].to_vec())
                    .collect::<Vec<f32>>()
            };
            b.final_rows_to_scratch(&mut ws, &rows);
            assert_eq!(bits(ws.final_scratch()), bits(&pick(&rows)));
            b.forward_trunk(&mut ws, &coords).unwrap();
            assert_eq!(bits(ws.stage("block8").unwrap().1), bits(&b8));
            assert!(ws.stage("block5").is_none() && ws.stage("block7").is_none());
            assert!(ws.stage("block4").is_some());
            for r in rows.chunks(3) {
                b.final_rows_to_scratch(&mut ws, r);
                assert_eq!(bits(ws.final_scratch()), bits(&pick(r)));
            }
            let mut out = vec![0f32; rows.len() * f];
            b.final_rows(&mut ws, &rows, &mut out);
            assert_eq!(bits(&out), bits(&pick(&rows)));
        }
    }

    /// The three ways a block runs (separate output, over its input, into the residual
    /// buffer) give the same bits, with a downsample and with the identity residual, f32 and
    /// int8.
    #[test]
    fn block_forward_variants_are_bit_identical() {
        let cfg = ArchConfig::edge();
        let coords = crate::kernel_map::tests::random_coords(260, 8, 11);
        let mut h = CoordHierarchy::new(1, 300, &[(0, 3)]);
        h.build(&coords).unwrap();
        let (n, map) = (h.level(0).len(), h.submanifold(0, 3));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for int8 in [false, true] {
            let mut src = RandomSource { asked: vec![] };
            for name in ["block1", "block5"] {
                let mut b = BasicBlock::load(&cfg, &mut src, name).unwrap();
                if int8 {
                    let q = |c: &SparseConv, seed| {
                        let s = layer_spec(&cfg, "backbone.block5.0.conv1");
                        let s = LayerSpec {
                            cin: c.cin(),
                            cout: c.cout(),
                            ..s
                        };
                        let k = s.kvol() * c.cin() * c.cout();
                        let w = Weights::I8 {
                            q: crate::golden::uniform(seed, k)
                                .iter()
                                .map(|u| (u * 127.0) as i8)
                                .collect(),
                            scale: vec![0.002; c.cout()],
                        };
                        SparseConv::new(&s, &w, vec![0.01; c.cout()]).unwrap()
                    };
                    b.conv1 = q(&b.conv1, 1);
                    b.conv2 = q(&b.conv2, 2);
                }
                assert_eq!(b.ds.is_some(), name == "block5");
                let (ci, co) = (b.conv1.cin(), b.conv2.cout());
                let x: Vec<f32> = crate::golden::uniform(5, n * ci)
                    .iter()
                    .map(|&u| u as f32)
                    .collect();
                let mut xq = QuantBuf::new(300, ci.max(co));
                let w = ci.max(co);
                let (mut tmp, mut res) = (vec![0f32; n * w], vec![0f32; n * w]);
                let mut want = vec![0f32; n * co];
                b.forward(map, &x, n, &mut want, &mut tmp, &mut res, &mut xq);
                let mut buf = x.clone();
                buf.resize(n * w, 0.0);
                b.forward_over(map, &mut buf, n, &mut tmp, &mut res, &mut xq, BlockOut::Buf);
                assert_eq!(
                    bits(&buf[..n * co]),
                    bits(&want),
                    "{name} int8 {int8} in place"
                );
                let mut buf = x.clone();
                buf.resize(n * w, 0.0);
                b.forward_over(map, &mut buf, n, &mut tmp, &mut res, &mut xq, BlockOut::Res);
                assert_eq!(
                    bits(&res[..n * co]),
                    bits(&want),
                    "{name} int8 {int8} to res"
                );
            }
        }
    }

    #[test]
    fn output_follows_input_order_and_is_repeatable() {
        let cfg = ArchConfig::edge();
        let b = model(&cfg);
        let mut ws = BackboneWorkspace::new(&cfg, 300);
        let mut coords = crate::kernel_map::tests::random_coords(150, 6, 4);
        let f = cfg.feat_dim;
        let y1 = b.forward(&mut ws, &coords).unwrap().to_vec();
        let by_coord: HashMap<[i32; 3], Vec<f32>> = coords
            .iter()
            .enumerate()
            .map(|(i, &c)| (c, y1[i * f..(i + 1) * f].to_vec()))
            .collect();
        coords.reverse();
        let y2 = b.forward(&mut ws, &coords).unwrap().to_vec();
        for (i, c) in coords.iter().enumerate() {
            let a = &by_coord[c];
            for (x, y) in a.iter().zip(&y2[i * f..(i + 1) * f]) {
                assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0));
            }
        }
    }

    #[test]
    fn degenerate_inputs() {
        let cfg = ArchConfig::edge();
        let b = model(&cfg);
        let mut ws = BackboneWorkspace::new(&cfg, 16);
        let f = cfg.feat_dim;
        assert_eq!(b.forward(&mut ws, &[[-3, -7, -100]]).unwrap().len(), f);
        let far = [
            [-100000, 5, 0],
            [0, 0, 0],
            [99999, -99999, 12345],
            [-1, -1, -1],
        ];
        let y = b.forward(&mut ws, &far).unwrap().to_vec();
        assert_eq!(y.len(), 4 * f);
        assert!(y.iter().all(|v| v.is_finite()));
        // Far-apart voxels see nothing of each other: each equals its own single-voxel result,
        // except [0,0,0] and [-1,-1,-1], which are neighbours.
        let alone = b.forward(&mut ws, &[far[2]]).unwrap().to_vec();
        for (x, y) in alone.iter().zip(&y[2 * f..3 * f]) {
            assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0));
        }
        let m = crate::voxel::MAX_ABS_COORD;
        let y = b
            .forward(&mut ws, &[[-m, -m, -m], [m, m, m], [m, -m, 0]])
            .unwrap();
        assert!(y.iter().all(|v| v.is_finite()));
        assert!(b.forward(&mut ws, &[]).unwrap().is_empty());
        assert!(b.forward(&mut ws, &[[0; 3]; 17]).is_err());
        assert!(b.forward(&mut ws, &[[0; 3], [0; 3]]).is_err());
        assert!(b.forward(&mut ws, &[[i32::MAX, 0, 0]]).is_err());
    }

    #[test]
    fn stem_kernel_is_the_configured_one() {
        let cfg = ArchConfig::paper();
        let s = layer_spec(&cfg, "backbone.conv0p1s1");
        assert_eq!(s.kind, LayerKind::Sparse { k: 5, stride: 1 });
    }
}
