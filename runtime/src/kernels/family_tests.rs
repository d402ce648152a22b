//! The vector families: every level this CPU runs gives the portable body's bits, on random
//! inputs of several sizes (0, 1, below, at and past the vector widths), with signed zeros,
//! NaNs and infinities where a family meets them; and every family reports a body the CPU
//! runs. Levels the CPU lacks are skipped.

use super::*;
use crate::rng::SplitMix64;

/// The levels this CPU runs besides the portable one (printing the ones it skips).
fn levels() -> Vec<Simd> {
    Simd::ALL
        .into_iter()
        .filter(|&s| s != Simd::Portable)
        .filter(|s| {
            let ok = s.supported();
            if !ok {
                eprintln!(
                    "skipped: vector level {} not supported by this CPU",
                    s.name()
                );
            }
            ok
        })
        .collect()
}

/// Uniform floats in [-1, 1), every 13th replaced by a special value when `specials`.
fn floats(r: &mut SplitMix64, n: usize, specials: bool) -> Vec<f32> {
    let mut v: Vec<f32> = (0..n).map(|_| r.unit_f64() as f32 * 2.0 - 1.0).collect();
    if specials {
        for i in (5..n).step_by(13) {
            v[i] = [0.0, -0.0, f32::NAN, -f32::NAN, 1e-45, -1e-45, f32::INFINITY][i % 7];
        }
    }
    v
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Lengths with and without tails of the 8- and 16-lane bodies.
const LENS: [usize; 10] = [0, 1, 2, 7, 15, 16, 17, 33, 100, 1001];

#[test]
fn every_family_reports_a_body_this_cpu_runs() {
    let paths = kernel_paths();
    assert_eq!(paths.map(|p| p.0), KERNEL_FAMILIES);
    for (family, body) in paths {
        assert!(body_supported(body), "{family} reports {body}");
    }
    // The families follow the GEMM path, so `ECONGRASP_KERNEL=portable` runs each portably.
    if default_path() == Path::Portable {
        for (family, body) in paths {
            assert_eq!(body, "portable", "{family} with ECONGRASP_KERNEL=portable");
        }
    }
    assert_eq!(Simd::active(), Simd::of(default_path()));
    for path in Path::ALL.into_iter().filter(|p| p.supported()) {
        for (family, body) in kernel_paths_at(path) {
            assert!(body_supported(body), "{} {family}: {body}", path.name());
            if path == Path::Portable {
                assert_eq!(body, "portable", "{family}");
            }
        }
    }
    let line = kernel_paths_line();
    assert!(
        line.starts_with("gemm_f32 ") && line.contains(", crop "),
        "{line}"
    );
}

#[test]
fn rows_every_level_matches_portable() {
    let mut r = SplitMix64::new(1);
    for &n in &LENS {
        for c in [1usize, 3, 16, 19] {
            let (y0, bias) = (floats(&mut r, n * c, true), floats(&mut r, c, true));
            for relu in [false, true] {
                let mut want = y0.clone();
                rows::bias_relu_on(Simd::Portable, &mut want, &bias, relu);
                // Strided: the first `c` columns of rows `c + 2` wide.
                let ld = c + 2;
                let ys0 = floats(&mut r, n * ld, true);
                let mut want_s = ys0.clone();
                rows::bias_relu_strided_on(Simd::Portable, &mut want_s, ld, &bias, relu);
                for s in levels() {
                    let mut got = y0.clone();
                    rows::bias_relu_on(s, &mut got, &bias, relu);
                    assert_eq!(bits(&got), bits(&want), "bias_relu {s:?} n {n} c {c}");
                    let mut got = ys0.clone();
                    rows::bias_relu_strided_on(s, &mut got, ld, &bias, relu);
                    assert_eq!(bits(&got), bits(&want_s), "strided {s:?} n {n} c {c}");
                }
            }
        }
        let (y0, r0) = (floats(&mut r, n, true), floats(&mut r, n, true));
        let mut want = y0.clone();
        rows::residual_relu_on(Simd::Portable, &mut want, &r0);
        let mut want_into = r0.clone();
        rows::residual_relu_into_on(Simd::Portable, &y0, &mut want_into);
        assert_eq!(
            bits(&want_into),
            bits(&want),
            "into is the same join, n {n}"
        );
        for s in levels() {
            let mut got = y0.clone();
            rows::residual_relu_on(s, &mut got, &r0);
            assert_eq!(bits(&got), bits(&want), "residual {s:?} n {n}");
            let mut got = r0.clone();
            rows::residual_relu_into_on(s, &y0, &mut got);
            assert_eq!(bits(&got), bits(&want), "residual into {s:?} n {n}");
        }
    }
    // The column copy leaves the other columns alone.
    for (ca, cb, n) in [
        (96, 16, 7),
        (3, 17, 5),
        (16, 0, 9),
        (1, 1, 1),
        (0, 5, 3),
        (4, 3, 0),
        (33, 31, 210),
    ] {
        let w = ca + cb + 2;
        let b = floats(&mut r, cb * n, true);
        let d0 = floats(&mut r, w * n, true);
        let mut want = d0.clone();
        rows::copy_columns_on(Simd::Portable, &mut want, w, ca, &b, cb);
        for row in 0..n {
            assert_eq!(
                bits(&want[row * w + ca..row * w + ca + cb]),
                bits(&b[row * cb..(row + 1) * cb])
            );
        }
        for s in levels() {
            let mut got = d0.clone();
            rows::copy_columns_on(s, &mut got, w, ca, &b, cb);
            assert_eq!(bits(&got), bits(&want), "copy_columns {s:?} {ca} {cb} {n}");
        }
    }
}

#[test]
fn layer_norm_every_level_matches_portable() {
    let mut r = SplitMix64::new(2);
    for d in [1usize, 2, 7, 8, 9, 16, 17, 64, 259] {
        for rows in [0usize, 1, 3, 17] {
            let x0 = floats(&mut r, rows * d, false);
            let (g, b) = (floats(&mut r, d, false), floats(&mut r, d, false));
            let mut want = x0.clone();
            norm::layer_norm_on(Simd::Portable, &mut want, d, &g, &b);
            for s in levels() {
                let mut got = x0.clone();
                norm::layer_norm_on(s, &mut got, d, &g, &b);
                assert_eq!(bits(&got), bits(&want), "{s:?} d {d} rows {rows}");
            }
        }
    }
}

/// Every level gives the portable attention bit for bit, on widths with and without a tail
/// and on sequence lengths that use each key block (and the unpaired path past the limit).
#[test]
fn attention_every_level_matches_portable() {
    let mut r = SplitMix64::new(3);
    for (d, len, groups) in [
        (24, 16, 3),
        (259, 16, 2),
        (131, 4, 3),
        (19, 5, 3),
        (7, 13, 2),
        (9, 70, 2),
        (1, 1, 1),
        (16, 2, 0),
        (33, 17, 1),
    ] {
        let proj = floats(&mut r, groups * len * 2 * d, false);
        let x = floats(&mut r, groups * len * d, false);
        let run = |s: Simd| {
            let mut c = vec![0f32; groups * len * d];
            attention::attend_on(s, &proj, &x, d, len, &mut vec![0f32; len], &mut c);
            bits(&c)
        };
        let want = run(Simd::Portable);
        for s in levels() {
            assert_eq!(run(s), want, "{s:?} d {d} len {len} groups {groups}");
        }
    }
}

#[test]
fn grouping_every_level_matches_portable() {
    let mut r = SplitMix64::new(4);
    for g0 in [1usize, 7, 16, 33, 64] {
        let w = floats(&mut r, 3 * g0, false);
        let q: Vec<i8> = (0..3 * g0)
            .map(|_| (r.below(255) as i32 - 127) as i8)
            .collect();
        let scale: Vec<f32> = (0..g0).map(|_| r.unit_f64() as f32 * 0.01).collect();
        for weights in [
            grouping::XyzWeights::new(&Weights::F32(w)),
            grouping::XyzWeights::new(&Weights::I8 { q, scale }),
        ] {
            for rows in [0usize, 1, 15, 16, 17, 100] {
                let seeds = 5;
                let mut local = floats(&mut r, rows * 3, false);
                if rows > 3 {
                    local[..3].fill(0.0); // a row whose int8 scale is 0
                }
                let idx: Vec<u32> = (0..rows).map(|_| r.below(seeds) as u32).collect();
                let fproj = floats(&mut r, seeds * g0, false);
                let run = |s: Simd| {
                    let mut h = vec![0f32; rows * g0];
                    grouping::group0_rows_on(s, &weights, &local, &idx, &fproj, &mut h);
                    bits(&h)
                };
                let want = run(Simd::Portable);
                for s in levels() {
                    assert_eq!(run(s), want, "{s:?} g0 {g0} rows {rows}");
                }
            }
        }
    }
}

#[test]
fn voxel_every_level_matches_portable() {
    let mut r = SplitMix64::new(5);
    let (s, limit) = (0.005f32, (1 << 20) as f32);
    for &n in &LENS {
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| std::array::from_fn(|_| r.unit_f64() as f32 * 0.6 - 0.3))
            .collect();
        if n > 3 {
            pts[1] = [-0.0, 0.0, -1e-30];
            pts[2] = [3.0 * s, -7.0 * s, -s];
        }
        // Clean, then with an out-of-range point in the first group, a later one, the tail.
        let mut cases = vec![pts.clone()];
        for bad in [0, 17, n.saturating_sub(1)] {
            for v in [f32::NAN, f32::INFINITY, 1e5] {
                if bad < n {
                    let mut p = pts.clone();
                    p[bad][bad % 3] = v;
                    cases.push(p);
                }
            }
        }
        for p in cases {
            let run = |simd: Simd| {
                let mut out = vec![[7i32; 3]; n];
                let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
                let done = voxel::point_coords_on(simd, &p, s, limit, &mut out, &mut lo, &mut hi);
                out.truncate(done);
                (done, out, (done == n).then_some((lo, hi)))
            };
            let want = run(Simd::Portable);
            for simd in levels() {
                assert_eq!(run(simd), want, "{simd:?} n {n}");
            }
        }
    }
}

#[test]
fn kernel_map_search_every_level_matches_portable() {
    let mut r = SplitMix64::new(6);
    for &n in &LENS {
        // A grid of 4096 cells, about a third occupied (cell → row + 1), the voxels' cells away
        // from the border so every offset stays inside.
        let cells: Vec<u32> = (0..4096)
            .map(|_| match r.below(3) {
                0 => r.below(n.max(1)) as u32 + 1,
                _ => 0,
            })
            .collect();
        let cell: Vec<u32> = (0..n).map(|_| 100 + r.below(3896) as u32).collect();
        let off: Vec<i64> = vec![-100, -37, -1, 0, 1, 2, 64, 99];
        for rows in [0..n, n / 3..n] {
            let run = |s: Simd| {
                let mut cur: Vec<usize> = (0..off.len()).map(|w| w * n).collect();
                let (mut inp, mut out) =
                    (vec![u32::MAX; off.len() * n], vec![u32::MAX; off.len() * n]);
                // SAFETY: region w (n pairs) has room for one pair per row; every cell + offset
                // lies in `cells`.
                unsafe {
                    kernel_map::search_on(
                        s,
                        &cell,
                        rows.clone(),
                        &cells,
                        &off,
                        &mut cur,
                        inp.as_mut_ptr(),
                        out.as_mut_ptr(),
                    )
                };
                // The pairs each offset found (what lies past a cursor is scratch).
                let found: Vec<(Vec<u32>, Vec<u32>)> = cur
                    .iter()
                    .enumerate()
                    .map(|(w, &c)| (inp[w * n..c].to_vec(), out[w * n..c].to_vec()))
                    .collect();
                (cur, found)
            };
            let want = run(Simd::Portable);
            for s in levels() {
                assert_eq!(run(s), want, "{s:?} n {n} rows {rows:?}");
            }
        }
    }
}

/// Random blocks as `crate::fps` lays them out: boxes that hold their points, skipped and
/// padding slots at −1, a few blocks all skipped.
struct FpsBlocks {
    xyz: [Vec<f32>; 3],
    d: Vec<f32>,
    orig: Vec<u32>,
    lo: [Vec<f32>; 3],
    hi: [Vec<f32>; 3],
    bmax: Vec<f32>,
    lb: Vec<f32>,
}

impl FpsBlocks {
    fn new(r: &mut SplitMix64, nb: usize) -> Self {
        use fps::BLOCK;
        let slots = nb * BLOCK;
        // Coarse coordinates: many exact ties.
        let xyz: [Vec<f32>; 3] = std::array::from_fn(|_| {
            (0..slots)
                .map(|_| (r.unit_f64() * 8.0).round() as f32 * 0.05)
                .collect()
        });
        let d: Vec<f32> = (0..slots)
            .map(|i| match (i / BLOCK % 7, r.below(9)) {
                (3, _) | (_, 0) => -1.0,
                (_, 1) => 1e10,
                _ => (r.unit_f64() * 4.0).round() as f32 * 0.01,
            })
            .collect();
        let orig = (0..slots as u32).map(|i| i * 7919 % slots as u32).collect();
        let per = |f: &dyn Fn(&[f32]) -> f32, v: &[f32]| -> Vec<f32> {
            v.chunks_exact(BLOCK).map(f).collect()
        };
        let min = |c: &[f32]| {
            c.iter()
                .fold(f32::INFINITY, |m, &x| if x < m { x } else { m })
        };
        let max = |c: &[f32]| {
            c.iter()
                .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m })
        };
        let lo = std::array::from_fn(|a| per(&min, &xyz[a]));
        let hi = std::array::from_fn(|a| per(&max, &xyz[a]));
        let bmax = per(
            &|c: &[f32]| c.iter().fold(-1f32, |m, &x| if x > m { x } else { m }),
            &d,
        );
        FpsBlocks {
            xyz,
            d,
            orig,
            lo,
            hi,
            bmax,
            lb: vec![0.0; nb],
        }
    }

    fn blocks(&mut self) -> fps::Blocks<'_> {
        fps::Blocks {
            x: &self.xyz[0],
            y: &self.xyz[1],
            z: &self.xyz[2],
            d: &mut self.d,
            orig: &self.orig,
            lo: [self.lo[0].as_slice(), &self.lo[1], &self.lo[2]],
            hi: [self.hi[0].as_slice(), &self.hi[1], &self.hi[2]],
            bmax: &mut self.bmax,
            lb: &mut self.lb,
        }
    }
}

#[test]
fn fps_every_level_matches_portable() {
    for nb in [0usize, 16, 32, 64] {
        let picks: Vec<[f32; 3]> = {
            let mut r = SplitMix64::new(70 + nb as u64);
            (0..12)
                .map(|_| std::array::from_fn(|_| (r.unit_f64() * 8.0).round() as f32 * 0.05))
                .collect()
        };
        // Several steps in a row, each from the distances the last one left.
        let run = |s: Simd| {
            let mut b = FpsBlocks::new(&mut SplitMix64::new(7 + nb as u64), nb);
            let mut steps = Vec::new();
            for &c in &picks {
                let mut blocks = b.blocks();
                let best = fps::update_on(s, &mut blocks, c);
                let pick = fps::argmax_on(s, &blocks, best);
                steps.push((best.to_bits(), pick));
            }
            (steps, bits(&b.d), bits(&b.bmax))
        };
        let want = run(Simd::Portable);
        for s in levels() {
            assert_eq!(run(s), want, "{s:?} blocks {nb}");
        }
    }
}

#[test]
fn cylinder_every_level_matches_portable() {
    let mut r = SplitMix64::new(8);
    let shape = cylinder::Shape {
        radius: 0.05,
        hmin: -0.02,
        hmax: 0.04,
        nsample: 16,
    };
    for &n in &LENS {
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| std::array::from_fn(|_| 0.1 * (r.unit_f64() as f32 - 0.5)))
            .collect();
        if n > 5 {
            pts[3] = [f32::NAN, 0.0, 0.0];
            pts[n / 2] = [0.0, f32::INFINITY, 0.0];
        }
        let centres: Vec<[f32; 3]> = pts.iter().take(9).copied().chain([[0.0; 3]]).collect();
        let rots: Vec<[f32; 9]> = (0..centres.len())
            .map(|i| crate::views::view_rotation(i * 31 % 300, 0.3))
            .collect();
        let run = |s: Simd| {
            let mut idx = vec![7u32; centres.len() * shape.nsample];
            cylinder::query_on(s, &shape, &pts, &centres, &rots, &mut idx);
            idx
        };
        let want = run(Simd::Portable);
        for s in levels() {
            assert_eq!(run(s), want, "{s:?} n {n}");
        }
    }
}

/// A depth row with holes, and a mask with holes.
fn depth_row(r: &mut SplitMix64, w: usize) -> (Vec<u16>, Vec<u8>) {
    let depth = (0..w)
        .map(|_| match r.below(5) {
            0 => 0,
            1 => u16::MAX,
            _ => 300 + r.below(1200) as u16,
        })
        .collect();
    let mask = (0..w).map(|_| (r.below(4) != 0) as u8).collect();
    (depth, mask)
}

#[test]
fn project_every_level_matches_portable() {
    let mut r = SplitMix64::new(9);
    for &w in &LENS {
        let (depth, mask) = depth_row(&mut r, w);
        for m in [None, Some(&mask[..])] {
            let px = project::DepthRow {
                depth: &depth,
                mask: m,
                cx: 20.4,
                yf: -0.3,
                ifx: 1.0 / 631.5,
                inv_s: 1e-3,
            };
            // Room for all, for a few, for none; starting empty or part full.
            for (cap, n0) in [(w + 3, 0), (w + 20, 3), (5, 0), (19, 2), (0, 0), (4, 4)] {
                let run = |s: Simd| {
                    let mut out = vec![[7f32; 3]; cap];
                    let n = project::depth_row_on(s, &px, &mut out, n0);
                    (
                        n,
                        out.iter()
                            .flatten()
                            .map(|v| v.to_bits())
                            .collect::<Vec<_>>(),
                    )
                };
                let want = run(Simd::Portable);
                for s in levels() {
                    assert_eq!(run(s), want, "{s:?} w {w} cap {cap} mask {}", m.is_some());
                }
            }
        }
    }
}

#[test]
fn crop_every_level_matches_portable() {
    let mut r = SplitMix64::new(10);
    let boxes = [
        [
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            -1.0,
            1.0,
        ],
        [-0.2, 0.3, -0.5, 0.1, 0.0, 0.9],
    ];
    // Clouds: every point, then with a non-finite one early, late and in the tail.
    for &n in &LENS {
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|i| match i % 11 {
                4 => [0.0, -0.0, 0.0],
                _ => std::array::from_fn(|_| r.unit_f64() as f32 * 2.0 - 1.0),
            })
            .collect();
        let mut clouds = vec![pts.clone()];
        for bad in [1, 20, n.saturating_sub(1)] {
            if bad < n {
                let mut p = pts.clone();
                p[bad][bad % 3] = [f32::NAN, f32::INFINITY][bad % 2];
                clouds.push(p);
            }
        }
        for (cloud, b) in clouds
            .iter()
            .flat_map(|c| boxes.iter().map(move |b| (c, b)))
        {
            let run = |s: Simd| {
                let mut bits = vec![0u64; n.div_ceil(64)];
                let res = crop::mark_points_on(s, cloud, b, &mut bits);
                // After an error the bits are undefined (the caller drops them).
                (res, res.is_ok().then_some(bits))
            };
            let want = run(Simd::Portable);
            for s in levels() {
                assert_eq!(run(s), want, "points {s:?} n {n}");
            }
        }
    }
    // Depth rows: columns from anywhere, bits from any offset; a scale that overflows.
    for &w in &LENS {
        let (depth, mask) = depth_row(&mut r, w);
        for (m, b, inv_s) in [
            (None, &boxes[0], 1e-3),
            (Some(&mask[..]), &boxes[1], 1e-3),
            (Some(&mask[..]), &boxes[0], 1e36),
        ] {
            let px = project::DepthRow {
                depth: &depth,
                mask: m,
                cx: 20.4,
                yf: 0.2,
                ifx: 1.0 / 631.5,
                inv_s,
            };
            for (u0, bit0) in [(0, 0), (w / 3, 5), (w.saturating_sub(1), 61), (w, 3)] {
                let run = |s: Simd| {
                    let mut bits = vec![0u64; (bit0 + w - u0).div_ceil(64) + 1];
                    let res = crop::mark_depth_row_on(s, &px, u0..w, b, &mut bits, bit0);
                    (res, res.is_ok().then_some(bits))
                };
                let want = run(Simd::Portable);
                for s in levels() {
                    assert_eq!(run(s), want, "depth row {s:?} w {w} u0 {u0} bit0 {bit0}");
                }
            }
        }
    }
    // Valid pixels of an image, from word-aligned starts.
    for &len in &LENS {
        let (depth, mask) = depth_row(&mut r, len + 200);
        for m in [None, Some(&mask[..])] {
            for start in [0usize, 64, 128] {
                let range = start..start + len;
                let run = |s: Simd| {
                    let mut bits = vec![0u64; len.div_ceil(64)];
                    let c = crop::mark_valid_on(s, &depth, m, range.clone(), &mut bits);
                    (c, bits)
                };
                let want = run(Simd::Portable);
                for s in levels() {
                    assert_eq!(run(s), want, "valid {s:?} {range:?}");
                }
            }
        }
    }
}

#[test]
fn probe_every_level_matches_portable() {
    for (steps, seed) in [(0u32, 1.0f32), (1, 2.0), (1000, 1.5)] {
        let want = probe::probe_on(Simd::Portable, steps, seed).to_bits();
        for s in levels() {
            assert_eq!(probe::probe_on(s, steps, seed).to_bits(), want, "{s:?}");
        }
    }
}
