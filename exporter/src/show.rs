//! `exporter show`: one picture of a frame — depth in grey (near is bright), the segmentation as
//! translucent colours per object, and label points coloured by graspness (blue low → red high).

use crate::scene::{Intrinsics, NoiseModel, Scene, SceneConfig};
use anyhow::{ensure, Context, Result};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder written by `exporter synth`.
    #[arg(long)]
    pub data: Option<PathBuf>,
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
            None => crate::mesh::ObjectSet::procedural(9, seed)?,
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
    let _data = a
        .data
        .context("--data DIR is required (or --demo-seed S for a synthetic scene)")?;
    anyhow::bail!("reading a dataset folder waits for the dataset format (dataset.rs)")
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
