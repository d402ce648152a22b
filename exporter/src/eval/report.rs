//! `--report OUT`: a markdown table of the results and PNG pictures of the top-10 grasps of a few
//! frames drawn over the depth image (gripper outlines projected with the intrinsics), coloured by
//! the evaluator's verdict, so a person can see what a detector does.

use super::{Verdict, NUM_MU};
use anyhow::{Context, Result};
use econgrasp_runtime::grasp::Grasp;
use std::fmt::Write as _;
use std::path::Path;

/// A depth image with its pinhole intrinsics.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    pub width: u32,
    pub height: u32,
    /// Millimetres, row-major; 0 = no return.
    pub depth_mm: &'a [u16],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// Verdict colours: force closure at μ ≤ 0.4 green, at higher μ yellow, no force closure blue,
/// collision red, empty magenta.
pub fn verdict_colour(v: &Verdict) -> [u8; 3] {
    if v.collision {
        [230, 40, 40]
    } else if v.empty {
        [220, 60, 220]
    } else if v.success_at(0.4) {
        [40, 220, 60]
    } else if v.fc_score > 0.0 {
        [240, 210, 40]
    } else {
        [60, 120, 255]
    }
}

/// An RGB picture to draw lines on (also the training loss curve's).
pub(crate) struct Canvas {
    pub w: i64,
    pub h: i64,
    pub rgb: Vec<u8>,
}

impl Canvas {
    /// A `w × h` canvas filled with one colour.
    pub fn filled(w: usize, h: usize, c: [u8; 3]) -> Canvas {
        Canvas {
            w: w as i64,
            h: h as i64,
            rgb: c.repeat(w * h),
        }
    }

    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let i = ((y * self.w + x) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }
    /// A 2-pixel line (Bresenham, doubled).
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), c: [u8; 3]) {
        if !(a.0.is_finite() && a.1.is_finite() && b.0.is_finite() && b.1.is_finite()) {
            return;
        }
        let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
        let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
        if (x0 - x1).abs() > 4 * self.w || (y0 - y1).abs() > 4 * self.h {
            return;
        }
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        loop {
            self.put(x0, y0, c);
            self.put(x0 + 1, y0, c);
            self.put(x0, y0 + 1, c);
            if x0 == x1 && y0 == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x0 += sx;
            }
            if e2 <= dx {
                err += dx;
                y0 += sy;
            }
        }
    }
}

/// Draws the grasps (best first, up to 10) over the depth image into a PNG, coloured by verdict.
pub fn draw_grasps(view: &DepthView, grasps: &[Verdict], path: &Path) -> Result<()> {
    let coloured: Vec<(Grasp, [u8; 3])> = grasps
        .iter()
        .take(10)
        .map(|v| (v.grasp, verdict_colour(v)))
        .collect();
    draw_coloured_grasps(view, &coloured, path)
}

/// Draws each grasp in its colour over the depth image into a PNG.
pub fn draw_coloured_grasps(
    view: &DepthView,
    grasps: &[(Grasp, [u8; 3])],
    path: &Path,
) -> Result<()> {
    let (w, h) = (view.width as i64, view.height as i64);
    anyhow::ensure!(
        view.depth_mm.len() as i64 == w * h,
        "depth image has {} pixels, expected {}×{}",
        view.depth_mm.len(),
        w,
        h
    );
    // Grey by depth between the 2nd and 98th percentiles (so a far floor does not flatten the
    // objects), plus hill shading from the depth gradient so object outlines and faces show.
    let mut valid: Vec<u16> = view.depth_mm.iter().copied().filter(|&d| d > 0).collect();
    valid.sort_unstable();
    let pct = |q: f32| {
        valid
            .get(((valid.len() as f32 - 1.0) * q) as usize)
            .copied()
    };
    let (lo, hi) = (pct(0.02).unwrap_or(0), pct(0.98).unwrap_or(1));
    let span = (hi.saturating_sub(lo)).max(1) as f32;
    let mut cv = Canvas {
        w,
        h,
        rgb: Vec::with_capacity((w * h * 3) as usize),
    };
    let at = |x: i64, y: i64| -> f32 {
        let (x, y) = (x.clamp(0, w - 1), y.clamp(0, h - 1));
        view.depth_mm[(y * w + x) as usize] as f32
    };
    for y in 0..h {
        for x in 0..w {
            let d = at(x, y);
            let g = if d == 0.0 {
                0
            } else {
                let t = ((d - lo as f32) / span).clamp(0.0, 1.0);
                let (l, r, u, b) = (at(x - 1, y), at(x + 1, y), at(x, y - 1), at(x, y + 1));
                let shade = if l > 0.0 && r > 0.0 && u > 0.0 && b > 0.0 {
                    (((r - l) + (b - u)) * 3.5).clamp(-60.0, 60.0)
                } else {
                    0.0
                };
                (200.0 - 120.0 * t - shade).clamp(10.0, 250.0) as u8
            };
            cv.rgb.extend_from_slice(&[g, g, g]);
        }
    }
    let project = |p: [f32; 3]| -> (f32, f32) {
        if p[2] <= 1e-3 {
            return (f32::NAN, f32::NAN);
        }
        (
            view.fx * p[0] / p[2] + view.cx,
            view.fy * p[1] / p[2] + view.cy,
        )
    };
    for (g, c) in grasps {
        let at = |x: f32, y: f32| -> (f32, f32) {
            let mut p = g.translation;
            for (r, pr) in p.iter_mut().enumerate() {
                *pr += g.rotation[r * 3] * x + g.rotation[r * 3 + 1] * y;
            }
            project(p)
        };
        let (hw, d, base, c) = (g.width / 2.0, g.depth, 0.02, *c);
        cv.line(at(-base, -hw), at(d, -hw), c);
        cv.line(at(-base, hw), at(d, hw), c);
        cv.line(at(-base, -hw), at(-base, hw), c);
        cv.line(at(-base, 0.0), at(-base - 0.04, 0.0), c);
    }
    cv.write_png(path)
}

impl Canvas {
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(&self.rgb)?;
        Ok(())
    }
}

/// One row of the results table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub method: String,
    pub split: String,
    pub frames: usize,
    /// AP, AP_0.8, AP_0.4 ×100.
    pub ap: f32,
    pub ap08: f32,
    pub ap04: f32,
    /// AP_μ ×100 for μ = 0.2..1.2.
    pub ap_mu: [f32; NUM_MU],
    /// Frames with no successful grasp at μ = 0.2 among the top 50.
    pub failures: usize,
    /// Mean evaluation time per frame (inference excluded), ms.
    pub eval_ms: f64,
    /// Median of the same.
    pub eval_ms_median: f64,
    /// Mean detection time per frame, ms.
    pub detect_ms: f64,
}

/// The markdown table of `rows` (one line per method and split).
pub fn markdown_table(rows: &[Row]) -> String {
    let mut s = String::new();
    s.push_str(
        "| method | split | frames | AP | AP0.8 | AP0.4 | failures | eval ms/frame (median) | \
         detect ms/frame |\n",
    );
    s.push_str("|---|---|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {} | {:.1} | {:.1} |",
            r.method,
            r.split,
            r.frames,
            r.ap,
            r.ap08,
            r.ap04,
            r.failures,
            r.eval_ms_median,
            r.detect_ms
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use econgrasp_runtime::grasp::Grasp;

    #[test]
    fn draws_a_png() {
        let depth = vec![500u16; 64 * 48];
        let view = DepthView {
            width: 64,
            height: 48,
            depth_mm: &depth,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
        };
        let v = Verdict {
            grasp: Grasp {
                width: 0.05,
                depth: 0.02,
                rotation: [0., 0., -1., 0., 1., 0., 1., 0., 0.],
                translation: [0.0, 0.0, 0.5],
                ..Default::default()
            },
            object: 0,
            collision: false,
            empty: false,
            fc_score: 0.2,
        };
        let dir = std::env::temp_dir().join(format!("econgrasp-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("g.png");
        draw_grasps(&view, &[v], &p).unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 100);
        std::fs::remove_dir_all(&dir).ok();
    }
}
