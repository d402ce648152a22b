//! Architecture sizes and the list of every layer of the network, with its file name and shape.
//! This list is the one place that names tensors: the loader validates against it, `exporter init`
//! writes it, and the backbone and heads request their weights by these names.

use serde::{Deserialize, Serialize};

/// Every size of the EconomicGrasp network (spec/economicgrasp.md §1-§2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArchConfig {
    /// Input feature channels (occupancy only: all ones).
    pub in_channels: usize,
    /// Kernel size of the stem convolution `conv0p1s1`.
    pub stem_kernel: usize,
    /// Channels of the stem and the first stride-2 convolution.
    pub init_dim: usize,
    /// Output channels of block1..block8.
    pub planes: [usize; 8],
    /// Per-point feature width after the final 1×1 convolution.
    pub feat_dim: usize,
    /// Points fed to the network per frame.
    pub num_points: usize,
    /// Seeds chosen by furthest point sampling.
    pub num_seeds: usize,
    /// Voxel edge in metres.
    pub voxel_size: f32,
    /// View templates.
    pub num_views: usize,
    /// Angle / depth bins (the heads add one "no label" class each).
    pub num_angles: usize,
    pub num_depths: usize,
    /// Score classes (class c stands for score 0.2 c).
    pub num_score_classes: usize,
    /// Cylinder grouping: radius, height range (hmin, hmax) along the approach, samples per seed.
    pub cylinder_radius: f32,
    pub cylinder_hmin: f32,
    pub cylinder_hmax: f32,
    pub cylinder_samples: usize,
    /// SharedMLP widths before the 16-point attention (input is 3 + feat_dim).
    pub group_mlp: [usize; 2],
    /// SharedMLP widths after the 16-point attention (input is group_mlp[1] + 3).
    pub group_mlp2: [usize; 2],
    /// Width of the four part tokens of the grasp head.
    pub token_dim: usize,
    /// Seed mask threshold on predicted graspness.
    pub graspness_threshold: f32,
}

impl ArchConfig {
    /// The paper's network, exactly (15,750,238 trainable parameters before BN folding).
    pub fn paper() -> Self {
        ArchConfig {
            in_channels: 3,
            stem_kernel: 5,
            init_dim: 32,
            planes: [32, 64, 128, 256, 192, 192, 192, 192],
            feat_dim: 512,
            num_points: 20000,
            num_seeds: 1024,
            voxel_size: 0.005,
            num_views: 300,
            num_angles: 12,
            num_depths: 4,
            num_score_classes: 6,
            cylinder_radius: 0.05,
            cylinder_hmin: -0.02,
            cylinder_hmax: 0.04,
            cylinder_samples: 16,
            group_mlp: [256, 256],
            group_mlp2: [256, 256],
            token_dim: 64,
            graspness_threshold: 0.1,
        }
    }

    /// A CPU-sized variant of the same architecture: half the backbone channels, a 128-wide point
    /// feature, 10,000 points and 256 seeds. The head cost scales with seeds × widths, the backbone
    /// with voxels × channels², so this is roughly 1/8 of the paper's work per frame.
    pub fn edge() -> Self {
        ArchConfig {
            init_dim: 16,
            planes: [16, 32, 64, 128, 96, 96, 96, 96],
            feat_dim: 128,
            num_points: 10000,
            num_seeds: 256,
            group_mlp: [128, 128],
            group_mlp2: [128, 128],
            token_dim: 32,
            ..Self::paper()
        }
    }

    /// Width of the 16-point attention (grouped features plus the seed centre).
    pub fn attn16_dim(&self) -> usize {
        self.group_mlp[1] + 3
    }

    /// Output classes of the angle / depth heads (bins plus the filler class).
    pub fn angle_classes(&self) -> usize {
        self.num_angles + 1
    }
    pub fn depth_classes(&self) -> usize {
        self.num_depths + 1
    }
}

/// What kind of operation a layer is; fixes how its weight tensor is shaped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerKind {
    /// Sparse convolution, kernel `k`, stride `stride` (1 or 2); weight `[k³, cin, cout]`.
    Sparse { k: usize, stride: usize },
    /// Sparse transposed convolution k=2, s=2; weight `[8, cin, cout]`.
    SparseTransposed,
    /// Dense layer (1×1 conv, linear); weight `[cin, cout]`.
    Dense,
    /// LayerNorm: `weight [cout]`, `bias [cout]` (cin == cout).
    LayerNorm,
}

/// One layer: the file holds `{name}.weight` and `{name}.bias` (after BN folding every
/// convolution has a bias).
#[derive(Debug, Clone, PartialEq)]
pub struct LayerSpec {
    pub name: String,
    pub kind: LayerKind,
    pub cin: usize,
    pub cout: usize,
    /// The trained network had a BatchNorm after this layer (folded at export; no own bias).
    pub bn: bool,
}

impl LayerSpec {
    /// Kernel volume (1 for dense layers).
    pub fn kvol(&self) -> usize {
        match self.kind {
            LayerKind::Sparse { k, .. } => k * k * k,
            LayerKind::SparseTransposed => 8,
            LayerKind::Dense | LayerKind::LayerNorm => 1,
        }
    }

    /// Shape of `{name}.weight` in the file.
    pub fn weight_shape(&self) -> Vec<usize> {
        match self.kind {
            LayerKind::Sparse { .. } | LayerKind::SparseTransposed => {
                vec![self.kvol(), self.cin, self.cout]
            }
            LayerKind::Dense => vec![self.cin, self.cout],
            LayerKind::LayerNorm => vec![self.cout],
        }
    }

    /// Trainable parameters of this layer before BN folding.
    pub fn unfolded_params(&self) -> usize {
        match self.kind {
            LayerKind::LayerNorm => 2 * self.cout,
            _ => {
                self.kvol() * self.cin * self.cout + if self.bn { 2 * self.cout } else { self.cout }
            }
        }
    }

    /// Whether int8 quantization applies (matrices yes; LayerNorm vectors stay f32).
    pub fn quantizable(&self) -> bool {
        self.kind != LayerKind::LayerNorm
    }
}

fn push(v: &mut Vec<LayerSpec>, name: String, kind: LayerKind, cin: usize, cout: usize, bn: bool) {
    v.push(LayerSpec {
        name,
        kind,
        cin,
        cout,
        bn,
    });
}

/// Backbone layers of a BasicBlock `backbone.{block}.0`.
fn basic_block(v: &mut Vec<LayerSpec>, block: &str, cin: usize, cout: usize) {
    let k3 = LayerKind::Sparse { k: 3, stride: 1 };
    push(v, format!("backbone.{block}.0.conv1"), k3, cin, cout, true);
    push(v, format!("backbone.{block}.0.conv2"), k3, cout, cout, true);
    if cin != cout {
        push(
            v,
            format!("backbone.{block}.0.downsample"),
            LayerKind::Dense,
            cin,
            cout,
            true,
        );
    }
}

/// Every layer of the network in file order, named after the paper's state dict
/// (`backbone.*`, `graspable.*`, `view.*`, `cy_group.*`, `grasp_head.*`), BN folded away.
pub fn layers(c: &ArchConfig) -> Vec<LayerSpec> {
    use LayerKind::*;
    let mut v = Vec::new();
    let p = c.planes;
    let s2 = Sparse { k: 2, stride: 2 };
    push(
        &mut v,
        "backbone.conv0p1s1".into(),
        Sparse {
            k: c.stem_kernel,
            stride: 1,
        },
        c.in_channels,
        c.init_dim,
        true,
    );
    push(
        &mut v,
        "backbone.conv1p1s2".into(),
        s2,
        c.init_dim,
        c.init_dim,
        true,
    );
    basic_block(&mut v, "block1", c.init_dim, p[0]);
    push(&mut v, "backbone.conv2p2s2".into(), s2, p[0], p[0], true);
    basic_block(&mut v, "block2", p[0], p[1]);
    push(&mut v, "backbone.conv3p4s2".into(), s2, p[1], p[1], true);
    basic_block(&mut v, "block3", p[1], p[2]);
    push(&mut v, "backbone.conv4p8s2".into(), s2, p[2], p[2], true);
    basic_block(&mut v, "block4", p[2], p[3]);
    push(
        &mut v,
        "backbone.convtr4p16s2".into(),
        SparseTransposed,
        p[3],
        p[4],
        true,
    );
    basic_block(&mut v, "block5", p[4] + p[2], p[4]);
    push(
        &mut v,
        "backbone.convtr5p8s2".into(),
        SparseTransposed,
        p[4],
        p[5],
        true,
    );
    basic_block(&mut v, "block6", p[5] + p[1], p[5]);
    push(
        &mut v,
        "backbone.convtr6p4s2".into(),
        SparseTransposed,
        p[5],
        p[6],
        true,
    );
    basic_block(&mut v, "block7", p[6] + p[0], p[6]);
    push(
        &mut v,
        "backbone.convtr7p2s2".into(),
        SparseTransposed,
        p[6],
        p[7],
        true,
    );
    basic_block(&mut v, "block8", p[7] + c.init_dim, p[7]);
    push(
        &mut v,
        "backbone.final".into(),
        Dense,
        p[7],
        c.feat_dim,
        false,
    );

    let f = c.feat_dim;
    push(
        &mut v,
        "graspable.conv_graspable".into(),
        Dense,
        f,
        3,
        false,
    );
    push(&mut v, "view.conv1".into(), Dense, f, f, false);
    push(&mut v, "view.conv2".into(), Dense, f, c.num_views, false);
    let g = c.group_mlp;
    push(
        &mut v,
        "cy_group.mlps.layer0".into(),
        Dense,
        f + 3,
        g[0],
        true,
    );
    push(
        &mut v,
        "cy_group.mlps.layer1".into(),
        Dense,
        g[0],
        g[1],
        true,
    );
    let d = c.attn16_dim();
    for i in 0..4 {
        push(
            &mut v,
            format!("cy_group.local_interaction_module.msa.linears.{i}"),
            Dense,
            d,
            d,
            false,
        );
    }
    push(
        &mut v,
        "cy_group.local_interaction_module.norm1".into(),
        LayerNorm,
        d,
        d,
        false,
    );
    let g2 = c.group_mlp2;
    push(
        &mut v,
        "cy_group.mlps2.layer0".into(),
        Dense,
        d,
        g2[0],
        true,
    );
    push(
        &mut v,
        "cy_group.mlps2.layer1".into(),
        Dense,
        g2[0],
        g2[1],
        true,
    );
    let t = c.token_dim;
    for part in ["angle", "depth", "width", "score"] {
        push(
            &mut v,
            format!("grasp_head.conv_{part}_feature"),
            Dense,
            g2[1],
            t,
            false,
        );
    }
    for i in 0..4 {
        push(
            &mut v,
            format!("grasp_head.global_interaction_module.msa.linears.{i}"),
            Dense,
            t,
            t,
            false,
        );
    }
    push(
        &mut v,
        "grasp_head.global_interaction_module.norm1".into(),
        LayerNorm,
        t,
        t,
        false,
    );
    push(
        &mut v,
        "grasp_head.conv_angle".into(),
        Dense,
        t,
        c.angle_classes(),
        false,
    );
    push(
        &mut v,
        "grasp_head.conv_depth".into(),
        Dense,
        t,
        c.depth_classes(),
        false,
    );
    push(&mut v, "grasp_head.conv_width".into(), Dense, t, 1, false);
    push(
        &mut v,
        "grasp_head.conv_score".into(),
        Dense,
        t,
        c.num_score_classes,
        false,
    );
    v
}

/// Trainable parameters of the unfolded network.
pub fn unfolded_params(c: &ArchConfig) -> usize {
    layers(c).iter().map(LayerSpec::unfolded_params).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_parameter_count() {
        assert_eq!(unfolded_params(&ArchConfig::paper()), 15_750_238);
        let backbone: usize = layers(&ArchConfig::paper())
            .iter()
            .filter(|l| l.name.starts_with("backbone."))
            .map(LayerSpec::unfolded_params)
            .sum();
        assert_eq!(backbone, 14_646_816);
    }

    #[test]
    fn names_are_unique() {
        let l = layers(&ArchConfig::paper());
        let mut names: Vec<_> = l.iter().map(|s| s.name.clone()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), l.len());
    }
}
