//! Point-cloud readers: PLY (ascii, binary little/big endian), NPY (N×3 float32/float64), and
//! depth PNG (16-bit) with pinhole intrinsics and an optional workspace mask. Every reader gives
//! camera-frame points `[x, y, z]` in metres and refuses a malformed file with the reason.
//!
//! Depth to points follows EconomicGrasp's `create_point_cloud_from_depth_image`:
//! `z = d / scale`, `x = (u − cx)·z / fx`, `y = (v − cy)·z / fy`, pixels with `d = 0` (and, with
//! a mask, mask = 0) skipped, row-major pixel order.

use std::path::Path;

use crate::kernels::pool::SharedMut;

/// Why an input file was refused.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// The cause is in the message and not also a `source()`, so error chains (`{:#}`) name it
    /// once.
    #[error("cannot read {path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    #[error("{path}: {reason}")]
    Malformed { path: String, reason: String },
    #[error("{0}")]
    Invalid(String),
}

fn malformed(path: &Path, reason: impl Into<String>) -> InputError {
    InputError::Malformed {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, InputError> {
    std::fs::read(path).map_err(|cause| InputError::Io {
        path: path.display().to_string(),
        cause,
    })
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl std::str::FromStr for Intrinsics {
    type Err = InputError;
    /// Parses `fx,fy,cx,cy`.
    fn from_str(s: &str) -> Result<Self, InputError> {
        let v: Vec<f32> = s
            .split(',')
            .map(|t| t.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| {
                InputError::Invalid(format!("intrinsics `{s}`: {e} (want fx,fy,cx,cy)"))
            })?;
        if v.len() != 4 {
            return Err(InputError::Invalid(format!(
                "intrinsics `{s}`: {} numbers, want 4 (fx,fy,cx,cy)",
                v.len()
            )));
        }
        let k = Intrinsics {
            fx: v[0],
            fy: v[1],
            cx: v[2],
            cy: v[3],
        };
        k.validate()?;
        Ok(k)
    }
}

impl Intrinsics {
    pub fn validate(&self) -> Result<(), InputError> {
        let ok = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0;
        if ok {
            Ok(())
        } else {
            Err(InputError::Invalid(format!(
                "intrinsics {self:?}: must be finite with fx, fy > 0"
            )))
        }
    }
}

/// How to turn a depth image into points.
#[derive(Debug, Clone)]
pub struct DepthParams {
    pub intrinsics: Intrinsics,
    /// Depth units per metre (1000 for millimetres).
    pub depth_scale: f32,
    /// Optional workspace mask PNG of the same size (nonzero = keep).
    pub mask: Option<std::path::PathBuf>,
}

/// A 16-bit depth image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u16>,
}

mod crop;
mod npy;
mod ply;
mod png_file;
mod project;

pub use crop::*;
pub use npy::*;
pub use ply::*;
pub use png_file::*;
pub use project::*;

/// Reads a point cloud, choosing the reader by extension (`.ply`, `.npy`, `.png`; a PNG needs
/// `depth`).
pub fn read_points(path: &Path, depth: Option<&DepthParams>) -> Result<Vec<[f32; 3]>, InputError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "ply" => read_ply(path),
        "npy" => read_npy_points(path),
        "png" => {
            let p = depth.ok_or_else(|| {
                InputError::Invalid(format!(
                    "{}: a depth PNG needs --intrinsics fx,fy,cx,cy",
                    path.display()
                ))
            })?;
            read_depth_points(path, p)
        }
        _ => Err(InputError::Invalid(format!(
            "{}: unknown input type (want .ply, .npy or a depth .png)",
            path.display()
        ))),
    }
}

/// Reads a depth PNG (+ optional mask) into points.
pub fn read_depth_points(path: &Path, p: &DepthParams) -> Result<Vec<[f32; 3]>, InputError> {
    p.intrinsics.validate()?;
    if !(p.depth_scale.is_finite() && p.depth_scale > 0.0) {
        return Err(InputError::Invalid(format!(
            "depth scale {} must be finite and > 0",
            p.depth_scale
        )));
    }
    let d = read_depth_png(path)?;
    let mask = match &p.mask {
        Some(m) => Some((m, WorkspaceMask::read(m)?)),
        None => None,
    };
    let mask = match &mask {
        Some((m, w)) => Some(w.fit(m, d.width, d.height)?),
        None => None,
    };
    let mut out = vec![[0f32; 3]; d.width * d.height];
    let n = depth_to_points_into(
        &d.data,
        d.width,
        d.height,
        &p.intrinsics,
        p.depth_scale,
        mask,
        &mut out,
    );
    out.truncate(n);
    Ok(out)
}

#[cfg(test)]
mod tests {
    /// A missing file's error chain (as the binaries print it, `{:#}`) names the cause once.
    #[test]
    fn missing_file_error_names_its_cause_once() {
        let e = read_points(std::path::Path::new("/nonexistent/x.ply"), None).unwrap_err();
        let chain = format!("{:#}", anyhow::Error::new(e));
        assert_eq!(chain.matches("No such file").count(), 1, "{chain}");
        assert!(chain.contains("/nonexistent/x.ply"), "{chain}");
    }

    use super::*;

    use crate::output::npy_bytes;

    #[test]
    fn npy_f32_f64_and_errors() {
        let f: Vec<u8> = [1f32, 2., 3., 4., 5., 6.]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse_npy(&npy_bytes("<f4", &[2, 3], &f)).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, vec![1., 2., 3., 4., 5., 6.]);
        let d: Vec<u8> = [0.5f64, -1.25, 3.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let a = parse_npy(&npy_bytes(">f8", &[1, 3], &d)).unwrap();
        assert_eq!(a.data, vec![0.5, -1.25, 3.0]);
        assert!(parse_npy(&npy_bytes("<i4", &[2, 3], &f))
            .unwrap_err()
            .contains("'<i4'"));
        assert!(parse_npy(&npy_bytes("<f4", &[3, 3], &f))
            .unwrap_err()
            .contains("truncated"));
        assert!(parse_npy(b"hello world").unwrap_err().contains("magic"));
        let mut fortran = npy_bytes("<f4", &[2, 3], &f);
        let i = fortran.windows(5).position(|w| w == b"False").unwrap();
        fortran[i..i + 5].copy_from_slice(b"True ");
        assert!(parse_npy(&fortran).unwrap_err().contains("Fortran"));
    }

    #[test]
    fn npy_file_shape_checked() {
        let dir = std::env::temp_dir().join(format!("econgrasp-input-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let f: Vec<u8> = [1f32, 2., 3., 4.]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        std::fs::write(&p, npy_bytes("<f4", &[4], &f)).unwrap();
        let e = read_npy_points(&p).unwrap_err().to_string();
        assert!(e.contains("shape [4], want (N, 3)"), "{e}");
        std::fs::write(&p, npy_bytes("<f4", &[0, 3], &[])).unwrap();
        assert_eq!(read_npy_points(&p).unwrap(), Vec::<[f32; 3]>::new());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn ply_ascii_with_extra_properties_and_faces() {
        let s = "ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float y\n\
                 property uchar red\nproperty float x\nproperty double z\n\
                 element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                 1.5 255 2.5 3.5\n-1 0 -2 -3\n3 0 1 1\n";
        let p = parse_ply(s.as_bytes()).unwrap();
        assert_eq!(p, vec![[2.5, 1.5, 3.5], [-2.0, -1.0, -3.0]]);
        let trunc = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                     property float z\nend_header\n1 2 3\n4 5\n";
        assert!(parse_ply(trunc.as_bytes())
            .unwrap_err()
            .contains("truncated"));
        assert!(parse_ply(b"plx").unwrap_err().contains("magic"));
        let noz = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        assert!(parse_ply(noz.as_bytes()).unwrap_err().contains("`z`"));
    }

    #[test]
    fn ply_binary_skips_leading_elements() {
        let mut v = b"ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float a\n\
                      element meta 1\nproperty list uchar int ids\n\
                      element vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
                      property uchar alpha\nend_header\n"
            .to_vec();
        v.extend(7f32.to_le_bytes());
        v.push(2);
        v.extend(1i32.to_le_bytes());
        v.extend(2i32.to_le_bytes());
        for p in [[0.1f64, 0.2, 0.3], [1.0, -2.0, 4.0]] {
            for c in p {
                v.extend(c.to_le_bytes());
            }
            v.push(9);
        }
        assert_eq!(
            parse_ply(&v).unwrap(),
            vec![[0.1, 0.2, 0.3], [1.0, -2.0, 4.0]]
        );
        let e = parse_ply(&v[..v.len() - 5]).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
    }

    fn close(a: &[[f32; 3]], b: &[[f32; 3]]) {
        assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
        for (p, q) in a.iter().zip(b) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn depth_to_points_formula_and_mask() {
        // 3×2 image, depth in mm.
        let depth = [0u16, 1000, 2000, 500, 0, 1500];
        let k = Intrinsics {
            fx: 100.0,
            fy: 200.0,
            cx: 1.0,
            cy: 0.5,
        };
        let mut out = [[0f32; 3]; 6];
        let n = depth_to_points_into(&depth, 3, 2, &k, 1000.0, None, &mut out);
        assert_eq!(n, 4);
        // (u=1, v=0, d=1000): z=1, x=0, y=(0−0.5)·1/200; (u=2, v=0, d=2000): x=(2−1)·2/100;
        // (u=0, v=1, d=500): x=(0−1)·0.5/100, y=0.5·0.5/200; (u=2, v=1, d=1500).
        close(
            &out[..4],
            &[
                [0.0, -0.0025, 1.0],
                [0.02, -0.005, 2.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        let mask = [1u8, 1, 0, 1, 1, 1];
        let n = depth_to_points_into(&depth, 3, 2, &k, 1000.0, Some(&mask), &mut out);
        assert_eq!(n, 3);
        close(
            &out[..3],
            &[
                [0.0, -0.0025, 1.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        // A short output buffer truncates, never overflows.
        let mut small = [[0f32; 3]; 2];
        assert_eq!(
            depth_to_points_into(&depth, 3, 2, &k, 1000.0, None, &mut small),
            2
        );
        assert!("1,2,3".parse::<Intrinsics>().is_err());
        assert!("1,2,3,x".parse::<Intrinsics>().is_err());
        assert!("0,2,3,4".parse::<Intrinsics>().is_err());
        assert_eq!(
            "631.5, 631.2,638.4,366.5".parse::<Intrinsics>().unwrap(),
            Intrinsics {
                fx: 631.5,
                fy: 631.2,
                cx: 638.4,
                cy: 366.5
            }
        );
    }

    /// The crop mask keeps exactly the points the plain filter keeps, finds the c-th one, and
    /// reports the first non-finite point, on every path (AVX-512 or not, strided or not).
    #[test]
    fn crop_mask_matches_the_plain_filter() {
        let u = crate::golden::uniform(5, 3 * 5000);
        let mut cloud: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, 0.5 + c[2] as f32])
            .collect();
        for i in (0..cloud.len()).step_by(37) {
            cloud[i] = [0.0; 3];
        }
        cloud[100] = [0.25, -0.5, 0.75]; // on the box's bounds: kept
        let ws = [-0.5, 0.25, -0.5, 0.5, 0.0, 0.75];
        let mut m = CropMask::new(5000);
        for n in [5000usize, 4999, 63, 64, 65, 17, 1, 0] {
            let cloud = &cloud[..n];
            for (stride, box_) in [(1, None), (1, Some(ws)), (3, Some(ws)), (2, None)] {
                let want: Vec<usize> = (0..n)
                    .step_by(stride)
                    .filter(|&i| keep(&cloud[i], &box_.unwrap_or(NO_WORKSPACE)))
                    .collect();
                assert_eq!(
                    m.build(cloud, stride, box_),
                    Ok(want.len()),
                    "n={n} stride={stride}"
                );
                assert_eq!(m.iter().collect::<Vec<_>>(), want);
                if stride == 1 {
                    // The portable marking gives the same bits as the one `build` chose.
                    let b = box_.unwrap_or(NO_WORKSPACE);
                    let mut bits = vec![0u64; n.div_ceil(64)];
                    mark(cloud, 1, n, &b, &mut bits).unwrap();
                    assert_eq!(bits, m.bits);
                }
                for (c, &i) in want.iter().enumerate() {
                    assert_eq!(m.nth(c), i, "n={n} c={c}");
                }
            }
        }
        let mut bad = cloud.clone();
        bad[4000][2] = f32::NAN;
        bad[4500][0] = f32::INFINITY;
        assert_eq!(m.build(&bad, 1, None), Err(4000));
        assert_eq!(m.build(&bad, 7, Some(ws)), Err(4000));
        bad[3][1] = f32::NEG_INFINITY;
        assert_eq!(m.build(&bad, 1, None), Err(3));
        assert_eq!(
            mark(&bad, 1, bad.len(), &NO_WORKSPACE, &mut vec![0; 100]),
            Err(3)
        );
        assert!(cloud.iter().any(|p| !keep(p, &ws)) && cloud.iter().any(|p| keep(p, &ws)));
    }

    /// A cloud large enough to be marked in two halves on the pool.
    #[test]
    fn crop_mask_split_over_the_pool() {
        let n = PARALLEL_POINTS * 2 + 77;
        let u = crate::golden::uniform(6, 3 * n);
        let mut cloud: Vec<[f32; 3]> = u
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect();
        for i in (0..n).step_by(101) {
            cloud[i] = [0.0; 3];
        }
        let ws = [-0.5, 0.25, -0.5, 0.5, -0.2, 0.75];
        let want: Vec<usize> = (0..n).filter(|&i| keep(&cloud[i], &ws)).collect();
        let mut m = CropMask::new(n);
        assert_eq!(m.build(&cloud, 1, Some(ws)), Ok(want.len()));
        assert!(m.iter().eq(want.iter().copied()));
        for c in (0..want.len()).step_by(97) {
            assert_eq!(m.nth(c), want[c]);
        }
        let picks: Vec<u32> = (0..want.len() as u32).rev().step_by(13).collect();
        let mut got = Vec::new();
        m.gather(&cloud, &picks, &mut got);
        assert!(got
            .iter()
            .eq(picks.iter().map(|&c| &cloud[want[c as usize]])));
        cloud[n - 5][1] = f32::NAN;
        assert_eq!(m.build(&cloud, 1, None), Err(n - 5));
        cloud[n / 2 - 1][0] = f32::INFINITY;
        assert_eq!(m.build(&cloud, 1, None), Err(n / 2 - 1));
        cloud[3][2] = f32::NAN;
        assert_eq!(m.build(&cloud, 1, None), Err(3));
    }

    /// A `w × h` depth image with holes (zero depth), depths over the whole u16 range in a few
    /// pixels, and a mask with holes.
    fn depth_scene(w: usize, h: usize, seed: u64) -> (Vec<u16>, Vec<u8>) {
        let u = crate::golden::uniform(seed, w * h);
        let depth = u
            .iter()
            .enumerate()
            .map(|(i, &r)| match i % 29 {
                0 => 0,
                1 => 65535,
                2 => 1,
                _ => (600.0 + 400.0 * r) as u16,
            })
            .collect();
        let mask = (0..w * h).map(|i| ((i / 7) % 5 != 0) as u8).collect();
        (depth, mask)
    }

    /// The crop of a depth frame from the image keeps, counts, finds and back-projects exactly
    /// what the crop of its cloud (`depth_to_points_into`) does, with and without a mask and a
    /// box, on odd sizes, on every marking level the CPU has, split over the pool or not.
    #[test]
    fn depth_crop_matches_the_crop_of_its_cloud() {
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 20.4,
            cy: 11.5,
        };
        let ws = [-0.02, 0.03, -0.5, 0.01, 0.0, 0.9];
        for (w, h) in [
            (37usize, 23usize),
            (64, 2),
            (1, 5),
            (300, 251),
            (16, 1),
            (0, 3),
        ] {
            let (depth, mask) = depth_scene(w, h, (w * h) as u64);
            let mut cloud = vec![[0f32; 3]; w * h];
            let mut mc = CropMask::new(w * h + 1);
            let mut md = CropMask::new(w * h + 1);
            for m in [None, Some(&mask[..])] {
                let frame = DepthFrame {
                    depth: &depth,
                    width: w,
                    height: h,
                    intrinsics: k,
                    depth_scale: 1000.0,
                    mask: m,
                };
                frame.validate().unwrap();
                let n = depth_to_points_into(&depth, w, h, &k, 1000.0, m, &mut cloud);
                let cloud = &cloud[..n];
                for box_ in [None, Some(ws)] {
                    let kept = mc.build(cloud, 1, box_).unwrap();
                    assert_eq!(md.build_depth(&frame, box_), Ok((n, kept)), "{w}×{h}");
                    let pts: Vec<[f32; 3]> = md.depth_points(&frame).collect();
                    let want: Vec<[f32; 3]> = mc.iter().map(|i| cloud[i]).collect();
                    assert_eq!(bits(&pts), bits(&want), "{w}×{h} {box_:?}");
                    let picks: Vec<u32> = (0..kept as u32).rev().step_by(3).collect();
                    let (mut a, mut b) = (Vec::new(), Vec::new());
                    md.gather_depth(&frame, &picks, &mut a);
                    mc.gather(cloud, &picks, &mut b);
                    assert_eq!(bits(&a), bits(&b));
                    // Both marking paths, plain and with the box, give the same bits.
                    let p = frame.projector();
                    let b6 = box_.unwrap_or(NO_WORKSPACE);
                    let words = (w * h).div_ceil(64);
                    let mut runs = Vec::new();
                    for simd in crate::kernels::Simd::available() {
                        let mut bits = vec![0u64; words];
                        let c = mark_depth(&frame, &p, 0..w * h, &b6, &mut bits, simd);
                        runs.push((c, bits));
                        if box_.is_none() {
                            let mut bits = vec![0u64; words];
                            let c = mark_valid(&frame, 0..w * h, &mut bits, simd);
                            runs.push((Ok(c), bits));
                        }
                    }
                    assert!(runs.iter().all(|r| *r == runs[0]), "{w}×{h} {box_:?}");
                    assert_eq!(runs[0].1, md.bits);
                }
            }
        }
    }

    fn bits(p: &[[f32; 3]]) -> Vec<u32> {
        p.iter().flatten().map(|v| v.to_bits()).collect()
    }

    /// Points that are not finite (a depth scale so small that far pixels overflow) or at the
    /// origin (so large that z² underflows) are refused or dropped as the cloud's crop does.
    #[test]
    fn depth_crop_of_extreme_scales() {
        let (w, h) = (45usize, 31usize);
        let (depth, mask) = depth_scene(w, h, 3);
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 20.4,
            cy: 11.5,
        };
        let mut cloud = vec![[0f32; 3]; w * h];
        let (mut mc, mut md) = (CropMask::new(w * h), CropMask::new(w * h));
        for scale in [1e-35f32, 2e-34, 1e20, 3e38, 1e-3] {
            for m in [None, Some(&mask[..])] {
                let frame = DepthFrame {
                    depth: &depth,
                    width: w,
                    height: h,
                    intrinsics: k,
                    depth_scale: scale,
                    mask: m,
                };
                let n = depth_to_points_into(&depth, w, h, &k, scale, m, &mut cloud);
                let want = mc.build(&cloud[..n], 1, None).map(|kept| (n, kept));
                assert_eq!(md.build_depth(&frame, None), want, "scale {scale}");
                if want.is_ok() {
                    assert!(md.iter().eq(mc.iter().map(|i| {
                        let mut c = 0;
                        (0..w * h)
                            .find(|&p| {
                                frame.valid(p) && {
                                    c += 1;
                                    c == i + 1
                                }
                            })
                            .unwrap()
                    })));
                }
            }
        }
        let bad = DepthFrame {
            depth: &depth[..10],
            width: w,
            height: h,
            intrinsics: k,
            depth_scale: 1000.0,
            mask: None,
        };
        assert!(bad.validate().is_err());
        let bad = DepthFrame {
            depth: &depth,
            mask: Some(&mask[..3]),
            ..bad
        };
        assert!(bad.validate().is_err());
        let bad = DepthFrame {
            mask: None,
            depth_scale: f32::NAN,
            ..bad
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn select_finds_the_rth_set_bit() {
        let x =
            0b1011_0000_0000_0000_0000_0001_0000_0000_1000_0000_0000_0000_0000_0000_1001_0110u64;
        let ones: Vec<u32> = (0..64).filter(|b| x >> b & 1 == 1).collect();
        for (r, &b) in ones.iter().enumerate() {
            assert_eq!(select(x, r as u32), b);
        }
        assert_eq!(select(u64::MAX, 63), 63);
        let u = crate::golden::uniform(9, 4000);
        for (i, c) in u.chunks_exact(2).enumerate() {
            let x = (c[0].to_bits() ^ c[1].to_bits().rotate_left(29)) >> (i % 64);
            let x = (if i % 5 == 0 { x & x >> 1 & x >> 2 } else { x }) | 1 << (i % 64);
            for r in 0..x.count_ones() {
                assert_eq!(select(x, r), select_loop(x, r), "{x:#x} {r}");
            }
        }
    }

    /// The vectorised rows give exactly the scalar formula's points, in order, with odd
    /// widths, zero depths, a mask and an output buffer that runs out mid-row.
    #[test]
    fn depth_to_points_vector_rows_match_the_formula() {
        let k = Intrinsics {
            fx: 631.5,
            fy: 631.2,
            cx: 638.4,
            cy: 366.5,
        };
        let mut g = crate::rng::SplitMix64::new(11);
        for (w, h) in [(1280usize, 3usize), (37, 5), (16, 2), (7, 1)] {
            let depth: Vec<u16> = (0..w * h)
                .map(|_| {
                    if g.below(4) == 0 {
                        0
                    } else {
                        300 + g.below(1500) as u16
                    }
                })
                .collect();
            let mask: Vec<u8> = (0..w * h).map(|_| (g.below(5) != 0) as u8).collect();
            for m in [None, Some(&mask[..])] {
                let mut want = Vec::new();
                for v in 0..h {
                    for u in 0..w {
                        let d = depth[v * w + u];
                        if d == 0 || m.is_some_and(|m| m[v * w + u] == 0) {
                            continue;
                        }
                        let z = d as f32 * (1.0 / 1000.0);
                        want.push([
                            (u as f32 - k.cx) * z * (1.0 / k.fx),
                            (v as f32 - k.cy) * (1.0 / k.fy) * z,
                            z,
                        ]);
                    }
                }
                for cap in [w * h, want.len(), want.len() / 2 + 3, 20] {
                    let mut out = vec![[f32::NAN; 3]; cap];
                    let n = depth_to_points_into(&depth, w, h, &k, 1000.0, m, &mut out);
                    let keep = want.len().min(cap);
                    assert_eq!(n, keep, "{w}x{h} cap {cap}");
                    let bits = |p: &[[f32; 3]]| {
                        p.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
                    };
                    assert_eq!(bits(&out[..n]), bits(&want[..keep]), "{w}x{h} cap {cap}");
                    assert!(
                        out[n..].iter().flatten().all(|v| v.is_nan()),
                        "wrote past the points"
                    );
                }
            }
        }
    }

    fn write_png(path: &Path, w: u32, h: u32, ct: png::ColorType, bd: png::BitDepth, data: &[u8]) {
        let f = std::fs::File::create(path).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
        e.set_color(ct);
        e.set_depth(bd);
        e.write_header().unwrap().write_image_data(data).unwrap();
    }

    #[test]
    fn depth_png_and_mask_png() {
        let dir = std::env::temp_dir().join(format!("econgrasp-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let d = dir.join("d.png");
        let vals = [0u16, 1000, 2000, 500, 0, 1500];
        let be: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        write_png(
            &d,
            3,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &be,
        );
        assert_eq!(read_depth_png(&d).unwrap().data, vals);
        let m = dir.join("m.png");
        write_png(
            &m,
            3,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[1, 1, 0, 255, 0, 7],
        );
        let params = DepthParams {
            intrinsics: "100,200,1,0.5".parse().unwrap(),
            depth_scale: 1000.0,
            mask: Some(m.clone()),
        };
        let pts = read_points(&d, Some(&params)).unwrap();
        close(
            &pts,
            &[
                [0.0, -0.0025, 1.0],
                [-0.005, 0.00125, 0.5],
                [0.015, 0.00375, 1.5],
            ],
        );
        // Wrong-size mask, 8-bit depth, not a PNG, PNG without intrinsics.
        let m2 = dir.join("m2.png");
        write_png(
            &m2,
            2,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[1, 1, 1, 1],
        );
        let e = read_points(
            &d,
            Some(&DepthParams {
                mask: Some(m2),
                ..params.clone()
            }),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("mask is 2×2"), "{e}");
        let e = read_depth_png(&m).unwrap_err().to_string();
        assert!(e.contains("16-bit grayscale"), "{e}");
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"not a png at all").unwrap();
        assert!(read_depth_png(&junk)
            .unwrap_err()
            .to_string()
            .contains("not a readable PNG"));
        assert!(read_points(&d, None)
            .unwrap_err()
            .to_string()
            .contains("--intrinsics"));
        assert!(read_points(&dir.join("x.txt"), None).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn graspnet_example_frame() {
        let shared = std::env::var("ECONGRASP_SHARED")
            .unwrap_or(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared").into());
        let dir = Path::new(&shared).join("data/graspnet_example");
        if !dir.join("depth.png").exists() {
            eprintln!("skipped: {} not found", dir.display());
            return;
        }
        let params = DepthParams {
            intrinsics: "631.54864502,631.20751953,638.43517329,366.49904066"
                .parse()
                .unwrap(),
            depth_scale: 1000.0,
            mask: Some(dir.join("workspace_mask.png")),
        };
        let d = read_depth_png(&dir.join("depth.png")).unwrap();
        assert_eq!((d.width, d.height), (1280, 720));
        let all = read_points(
            &dir.join("depth.png"),
            Some(&DepthParams {
                mask: None,
                ..params.clone()
            }),
        )
        .unwrap();
        let masked = read_points(&dir.join("depth.png"), Some(&params)).unwrap();
        assert_eq!(all.len(), d.data.iter().filter(|&&v| v > 0).count());
        assert!(
            masked.len() > 10_000 && masked.len() < all.len(),
            "{}",
            masked.len()
        );
        let (zmin, zmax) = masked
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p[2]), b.max(p[2])));
        // Counted independently with a plain-Python PNG decoder (depth > 0; the mask is a 1-bit PNG).
        assert_eq!((masked.len(), all.len()), (513_688, 825_160));
        assert!(
            (zmin - 0.302).abs() < 1e-6 && (zmax - 1.59).abs() < 1e-6,
            "z {zmin}..{zmax}"
        );
    }
}
