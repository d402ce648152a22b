//! `exporter show`: one picture of a frame — depth in grey (near is bright), the segmentation as
//! translucent colours per object, and label points coloured by graspness (blue low → red high).

use crate::scene::{Intrinsics, NoiseModel, Scene, SceneConfig};
use anyhow::{ensure, Context, Result};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Dataset root: an `exporter synth` output (`dataset.json` + `scenes/scene_%04d/frames/`,
    /// our own format; the frame's cloud points coloured by their point graspness), or the
    /// GraspNet-1Billion layout (`synth --graspnet` writes one, or the real dataset):
    /// `scenes/scene_%04d/<camera>/{depth,label,meta}`, with `grasp_label/` and
    /// `collision_label/` for the label points.
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "kinect")]
    pub camera: crate::graspnet::Camera,
    #[arg(long, default_value_t = 0)]
    pub scene: usize,
    #[arg(long, default_value_t = 0)]
    pub view: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Without --data: render a synthetic scene from this seed instead (procedural objects, or
    /// the meshes of --objects), with no label points.
    #[arg(long)]
    pub demo_seed: Option<u64>,
    /// Mesh folder for --demo-seed.
    #[arg(long)]
    pub objects: Option<PathBuf>,
}

/// An 8-bit RGB image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<[u8; 3]>,
}

impl RgbImage {
    /// Writes an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let f =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), self.width, self.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header()?;
        w.write_image_data(self.data.as_flattened())?;
        Ok(())
    }
}

/// Colour of segmentation label `l` (> 0): well-separated hues.
pub fn label_colour(l: u8) -> [u8; 3] {
    let h = (l as f32 * 0.618_034).fract();
    hsv(h, 0.85, 1.0)
}

fn hsv(h: f32, s: f32, v: f32) -> [u8; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    let (r, g, b) = match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [r, g, b].map(|x| (x * 255.0).round() as u8)
}

/// Graspness in [0, 1] → colour (blue, cyan, green, yellow, red).
pub fn graspness_colour(g: f32) -> [u8; 3] {
    let g = g.clamp(0.0, 1.0);
    hsv((1.0 - g) * 0.66, 1.0, 1.0)
}

/// Draws depth (millimetres, 0 = none, shown black), segmentation and label points
/// `(u, v, graspness)` (pixel coordinates; graspness in [0, 1]) into one picture.
pub fn render_picture(
    depth_mm: &[u16],
    seg: &[u8],
    width: u32,
    height: u32,
    points: &[(f32, f32, f32)],
) -> Result<RgbImage> {
    let n = (width * height) as usize;
    ensure!(
        depth_mm.len() == n,
        "depth has {} pixels, want {n}",
        depth_mm.len()
    );
    ensure!(
        seg.len() == n,
        "segmentation has {} pixels, want {n}",
        seg.len()
    );
    // Grey scale over the objects' depth range ± 15 cm (else the 2nd..98th percentile of valid
    // depths), so the objects and the table around them get the contrast.
    let fg: Vec<u16> = depth_mm
        .iter()
        .zip(seg)
        .filter(|(&d, &s)| d > 0 && s > 0)
        .map(|(&d, _)| d)
        .collect();
    let (lo, hi) = if !fg.is_empty() {
        let a = *fg.iter().min().unwrap() as f32 - 150.0;
        let b = *fg.iter().max().unwrap() as f32 + 150.0;
        (a.max(0.0), b)
    } else {
        let mut valid: Vec<u16> = depth_mm.iter().copied().filter(|&d| d > 0).collect();
        valid.sort_unstable();
        if valid.is_empty() {
            (0.0, 1.0)
        } else {
            let a = valid[valid.len() / 50] as f32;
            let b = valid[valid.len() * 49 / 50] as f32;
            (a, b.max(a + 1.0))
        }
    };
    let mut data: Vec<[u8; 3]> = (0..n)
        .map(|i| {
            let d = depth_mm[i];
            if d == 0 {
                return [0, 0, 0];
            }
            let g = 1.0 - ((d as f32 - lo) / (hi - lo)).clamp(0.0, 1.0);
            let grey = 40.0 + 200.0 * g;
            let base = [grey; 3];
            let out = if seg[i] > 0 {
                let c = label_colour(seg[i]);
                [0, 1, 2].map(|k| 0.55 * base[k] + 0.45 * c[k] as f32 * (0.4 + 0.6 * g))
            } else {
                base
            };
            out.map(|x| x.round().clamp(0.0, 255.0) as u8)
        })
        .collect();
    let (w, h) = (width as i64, height as i64);
    let r = if width >= 960 { 2 } else { 1 };
    for &(u, v, g) in points {
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        let c = graspness_colour(g);
        for dv in -r..=r {
            for du in -r..=r {
                let (x, y) = (cu + du, cv + dv);
                if x >= 0 && y >= 0 && x < w && y < h {
                    data[(y * w + x) as usize] = c;
                }
            }
        }
    }
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

pub fn run(a: Args) -> Result<()> {
    if let Some(seed) = a.demo_seed {
        let set = match &a.objects {
            Some(dir) => crate::mesh::ObjectSet::load_dir(dir)?,
            None => crate::mesh::ObjectSet::procedural(crate::mesh::Family::SYNTH_V1, 9, seed)?,
        };
        let cfg = SceneConfig {
            num_objects: (5, 8),
            intrinsics: Intrinsics::KINECT,
            ..Default::default()
        };
        let all: Vec<usize> = (0..set.len()).collect();
        let scene = Scene::generate(&set, &all, &cfg, seed)?;
        ensure!(a.view < scene.num_views(), "view {} out of range", a.view);
        let f = scene.frame(&set, a.view, &NoiseModel::kinect());
        let img = render_picture(
            &f.depth_mm,
            &f.seg,
            f.intrinsics.width,
            f.intrinsics.height,
            &[],
        )?;
        img.write_png(&a.out)?;
        println!(
            "wrote {} ({} objects: {})",
            a.out.display(),
            scene.objects.len(),
            scene
                .objects
                .iter()
                .map(|o| set[o.object].name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        return Ok(());
    }
    let data = a
        .data
        .context("--data DIR is required (or --demo-seed S for a synthetic scene)")?;
    let (img, note) = if data.join("dataset.json").is_file() {
        picture_of_synth_frame(&data, a.scene as u32, a.view)?
    } else {
        picture_of_graspnet_frame(&data, a.scene as u32, a.camera, a.view)?
    };
    img.write_png(&a.out)?;
    println!("wrote {} ({note})", a.out.display());
    Ok(())
}

/// The picture of frame `view` of scene `scene` of an `exporter synth` dataset (our own
/// format): depth, segmentation, and every cloud point with a positive point graspness
/// coloured by it (normalised by the frame's maximum).
pub fn picture_of_synth_frame(root: &Path, scene: u32, view: usize) -> Result<(RgbImage, String)> {
    let path = root
        .join("scenes")
        .join(format!("scene_{scene:04}"))
        .join("frames")
        .join(format!("{view:04}.safetensors"));
    ensure!(
        path.is_file(),
        "{} not found (scene {scene} view {view} is not in this dataset)",
        path.display()
    );
    let f = crate::dataset::TensorFile::open(&path)?;
    let (shape, depth) = f.u16("depth")?;
    ensure!(shape.len() == 2, "{}: depth is not 2-D", path.display());
    let (h, w) = (shape[0], shape[1]);
    let (_, seg) = f.u8("seg")?;
    let (_, g) = f.f32("graspness")?;
    let (_, idx) = f.raw("cloud_index", safetensors::Dtype::U32)?;
    let idx: Vec<u32> = idx
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    ensure!(
        idx.len() == g.len(),
        "{}: {} cloud indices but {} graspness values",
        path.display(),
        idx.len(),
        g.len()
    );
    let gmax = g.iter().copied().fold(0f32, f32::max);
    let points: Vec<(f32, f32, f32)> = idx
        .iter()
        .zip(&g)
        .filter(|&(&i, &gv)| gv > 0.0 && (i as usize) < w * h)
        .map(|(&i, &gv)| ((i as usize % w) as f32, (i as usize / w) as f32, gv / gmax))
        .collect();
    let img = render_picture(&depth, &seg, w as u32, h as u32, &points)?;
    let note = format!(
        "{} of {} cloud points with graspness > 0 (max {gmax:.3})",
        points.len(),
        g.len()
    );
    Ok((img, note))
}

/// The picture of frame `view` of scene `scene` in a GraspNet-layout root: depth, label image,
/// and the visible label points of every object coloured by point graspness (normalised by
/// the frame's maximum). Without label files the points are left out; the returned note says
/// what was drawn.
pub fn picture_of_graspnet_frame(
    root: &Path,
    scene: u32,
    camera: crate::graspnet::Camera,
    view: usize,
) -> Result<(RgbImage, String)> {
    use crate::graspnet as gn;
    let f = gn::read_frame(root, scene, camera, view)
        .with_context(|| format!("scene {scene} view {view}"))?;
    let k = f.meta.intrinsic;
    let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    let points = match frame_label_points(root, scene, camera, &f) {
        Ok((pts, g)) => {
            let gmax = g.iter().copied().fold(0f64, f64::max);
            let w = f.width as usize;
            let mut out = Vec::new();
            for (p, &gv) in pts.iter().zip(&g) {
                if p[2] <= 0.0 {
                    continue;
                }
                let u = fx * p[0] as f64 / p[2] as f64 + cx;
                let v = fy * p[1] as f64 / p[2] as f64 + cy;
                let (ui, vi) = (u.round() as i64, v.round() as i64);
                if ui < 0 || vi < 0 || ui >= f.width as i64 || vi >= f.height as i64 {
                    continue;
                }
                // Visible: not behind the measured surface by more than 1 cm.
                let d = f.depth[vi as usize * w + ui as usize];
                if d == 0 || (p[2] as f64 * f.meta.factor_depth) > d as f64 + 10.0 {
                    continue;
                }
                let g = if gmax > 0.0 { gv / gmax } else { 0.0 };
                out.push((u as f32, v as f32, g as f32));
            }
            out
        }
        Err(e) => {
            let img = render_picture(&f.depth, &f.label, f.width, f.height, &[])?;
            return Ok((img, format!("no label points: {e:#}")));
        }
    };
    let img = render_picture(&f.depth, &f.label, f.width, f.height, &points)?;
    let note = format!("{} visible label points", points.len());
    Ok((img, note))
}

/// Label points of a frame (camera frame) and their point graspness, from the root's dense
/// labels, scene collisions and the frame's object poses.
fn frame_label_points(
    root: &Path,
    scene: u32,
    camera: crate::graspnet::Camera,
    f: &crate::graspnet::Frame,
) -> Result<(Vec<[f32; 3]>, Vec<f64>)> {
    use crate::graspnet as gn;
    let ids = gn::scene_object_order(root, scene, camera)?;
    ensure!(
        ids.len() == f.meta.poses.len(),
        "{} objects but {} poses",
        ids.len(),
        f.meta.poses.len()
    );
    let mut z = gn::npz::Npz::open(&gn::scene_collision_path(root, scene))?;
    let mut labels = Vec::with_capacity(ids.len());
    let mut cols = Vec::with_capacity(ids.len());
    for (i, &id) in ids.iter().enumerate() {
        let l = gn::read_object_labels(root, id)?;
        cols.push(gn::read_scene_collision_of(&mut z, i, l.num_points())?);
        labels.push(l);
    }
    let objects: Vec<_> = labels
        .iter()
        .zip(&cols)
        .map(|(l, c)| (l, c.as_slice()))
        .collect();
    let poses: Vec<[[f64; 4]; 4]> = f
        .meta
        .poses
        .iter()
        .map(|p| {
            let mut m = [[0f64; 4]; 4];
            for r in 0..3 {
                for c in 0..4 {
                    m[r][c] = p[r][c] as f64;
                }
            }
            m[3][3] = 1.0;
            m
        })
        .collect();
    crate::economic::frame_label_points(&objects, &poses)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn picture_sizes_and_point_colour() {
        let (w, h) = (8u32, 4u32);
        let depth = vec![500u16; 32];
        let mut seg = vec![0u8; 32];
        seg[5] = 1;
        let img = render_picture(&depth, &seg, w, h, &[(2.0, 2.0, 1.0)]).unwrap();
        assert_eq!(img.data.len(), 32);
        assert_eq!(img.data[2 * 8 + 2], graspness_colour(1.0));
        assert_ne!(img.data[5], img.data[6]);
        assert!(render_picture(&depth[..31], &seg, w, h, &[]).is_err());
    }
}
