//! The loss curve as a PNG, drawn by hand (no font or plotting library): log-scale y with a
//! grey line at every power of ten (the longer tick on the y axis marks 1), x = step, one coloured line per loss term, each a moving
//! average over 25 steps. Colours (also in the model card): black total, blue 100·view, green
//! 10·graspness, orange objectness, red angle + depth + score, purple 10·width; vertical grey
//! lines mark epochs.

use crate::eval::report::Canvas;
use anyhow::Result;
use std::path::Path;

pub const COLOURS: [[u8; 3]; 6] = [
    [0, 0, 0],
    [30, 90, 220],
    [20, 160, 60],
    [240, 140, 0],
    [210, 30, 30],
    [140, 50, 170],
];

/// `series[k]` are the values of curve k per step; `epoch_steps` where each epoch starts.
pub fn draw(path: &Path, series: &[Vec<f32>], epoch_steps: &[usize]) -> Result<()> {
    let (w, h) = (900usize, 420usize);
    let (l, r, t, b) = (40usize, 10usize, 10usize, 30usize);
    let mut img = Canvas::filled(w, h, [255; 3]);
    let put = |img: &mut Canvas, x: usize, y: usize, c: [u8; 3]| img.put(x as i64, y as i64, c);
    let smooth = |v: &[f32]| -> Vec<f32> {
        let k = 25;
        let mut out = Vec::with_capacity(v.len());
        let mut acc = 0f64;
        for i in 0..v.len() {
            acc += v[i] as f64;
            if i >= k {
                acc -= v[i - k] as f64;
            }
            out.push((acc / (i + 1).min(k) as f64) as f32);
        }
        out
    };
    let curves: Vec<Vec<f32>> = series.iter().map(|s| smooth(s)).collect();
    let n = curves.iter().map(Vec::len).max().unwrap_or(0).max(2);
    let pos: Vec<f32> = curves
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let lo = pos.iter().copied().fold(f32::INFINITY, f32::min).max(1e-4);
    let hi = pos.iter().copied().fold(0f32, f32::max).max(lo * 10.0);
    let (llo, lhi) = (lo.log10().floor(), hi.log10().ceil());
    let (pw, ph) = (w - l - r, h - t - b);
    let ymap = |v: f32| -> usize {
        let f = ((v.max(1e-30).log10() - llo) / (lhi - llo)).clamp(0.0, 1.0);
        t + ph - (f * ph as f32) as usize
    };
    let xmap = |i: usize| l + i * (pw - 1) / (n - 1);
    // Grid: powers of ten, epochs, axes.
    let grey = [200, 200, 200];
    let mut e = llo;
    while e <= lhi {
        let y = ymap(10f32.powf(e));
        for x in l..l + pw {
            put(&mut img, x, y, grey);
        }
        e += 1.0;
    }
    for &s in epoch_steps {
        let x = xmap(s.min(n - 1));
        for y in t..t + ph {
            put(&mut img, x, y, [225, 225, 225]);
        }
    }
    for y in t..=t + ph {
        put(&mut img, l, y, [0, 0, 0]);
    }
    for x in l..l + pw {
        put(&mut img, x, t + ph, [0, 0, 0]);
    }
    // Decade marks on the y axis: one short tick per decade, a long one at 1.
    let mut e = llo;
    while e <= lhi {
        let y = ymap(10f32.powf(e));
        let len = if e == 0.0 { 12 } else { 6 };
        for x in l.saturating_sub(len)..l {
            put(&mut img, x, y, [0, 0, 0]);
        }
        e += 1.0;
    }
    for (k, c) in curves.iter().enumerate() {
        let col = COLOURS[k % COLOURS.len()];
        let mut prev: Option<(f32, f32)> = None;
        for (i, &v) in c.iter().enumerate() {
            if !v.is_finite() {
                continue;
            }
            let p = (xmap(i) as f32, ymap(v) as f32);
            if let Some(q) = prev {
                img.line(q, p, col);
            }
            prev = Some(p);
        }
    }
    img.write_png(path)
}
