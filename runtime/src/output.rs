//! Writers for detection results: an (N, 17) float32 `.npy` that graspnetAPI's
//! `GraspGroup(np.load(path))` takes as is, a JSON list, and a PLY scene (cloud plus one box
//! gripper per grasp, coloured by score) for MeshLab.

use crate::grasp::{Grasp, GRASP_LEN};
use crate::gripper;
use std::io::Write;
use std::path::Path;

/// The `.npy` v1.0 preamble and header of a C-order array of `shape` whose elements are numpy
/// type `descr` (e.g. `<f4`): the one writer of the format (the exporter's too).
pub fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64.
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut v = Vec::with_capacity(10 + h.len());
    v.extend_from_slice(b"\x93NUMPY\x01\x00");
    v.extend_from_slice(&(h.len() as u16).to_le_bytes());
    v.extend_from_slice(h.as_bytes());
    v
}

/// `.npy` v1.0 bytes of a C-order array of `shape` whose elements are numpy type `descr`
/// (e.g. `<f4`) and whose little-endian bytes are `data`.
pub fn npy_bytes(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let mut v = npy_header(descr, shape);
    v.extend_from_slice(data);
    v
}

/// `.npy` v1.0 bytes of a C-order little-endian float32 array of `shape`.
pub fn npy_f32_bytes(shape: &[usize], data: &[f32]) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len());
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    npy_bytes("<f4", shape, &bytes)
}

/// Writes grasps as an (N, 17) float32 `.npy` (GraspNet row order).
pub fn write_grasps_npy(path: &Path, grasps: &[Grasp]) -> std::io::Result<()> {
    std::fs::write(
        path,
        npy_f32_bytes(&[grasps.len(), GRASP_LEN], Grasp::as_flat(grasps)),
    )
}

/// An f32 as the JSON number with its shortest decimal form (0.02, not 0.019999999552965164);
/// non-finite values become null.
fn num(v: f32) -> serde_json::Value {
    if v.is_finite() {
        serde_json::Value::from(format!("{v}").parse::<f64>().unwrap_or(v as f64))
    } else {
        serde_json::Value::Null
    }
}

/// `{"score","width","height","depth","rotation":[9],"translation":[3]}` for one grasp.
pub fn grasp_json(g: &Grasp) -> serde_json::Value {
    serde_json::json!({
        "score": num(g.score),
        "width": num(g.width),
        "height": num(g.height),
        "depth": num(g.depth),
        "rotation": g.rotation.iter().map(|&v| num(v)).collect::<Vec<_>>(),
        "translation": g.translation.iter().map(|&v| num(v)).collect::<Vec<_>>(),
    })
}

/// `{"grasps": [...]}`; callers may add keys (e.g. `timing_ms`).
pub fn grasps_json(grasps: &[Grasp]) -> serde_json::Value {
    serde_json::json!({ "grasps": grasps.iter().map(grasp_json).collect::<Vec<_>>() })
}

/// Writes `{"grasps": [...]}` to a file.
pub fn write_grasps_json(path: &Path, grasps: &[Grasp]) -> std::io::Result<()> {
    let s = serde_json::to_string_pretty(&grasps_json(grasps)).map_err(std::io::Error::other)?;
    std::fs::write(path, s)
}

/// The boxes drawn for one gripper, in the grasp frame (x approach, y closing, z height):
/// `[x0, x1, y0, y1, z0, z1]`. Fingers and palm follow the evaluator's gripper (fingers from
/// the palm, `DEPTH_BASE` behind the grasp point, to the tips at `depth`); the approach stick
/// is `APPROACH_DIST` long behind the palm.
pub fn gripper_boxes(g: &Grasp) -> [[f32; 6]; 4] {
    use gripper::eval::{DEPTH_BASE, FINGER_WIDTH as F};
    let (w, h, d) = (g.width.max(0.0), g.height.max(0.002), g.depth);
    let tail = gripper::model_free::APPROACH_DIST;
    let hz = h * 0.5;
    [
        [-DEPTH_BASE, d, -w * 0.5 - F, -w * 0.5, -hz, hz],
        [-DEPTH_BASE, d, w * 0.5, w * 0.5 + F, -hz, hz],
        [
            -DEPTH_BASE - F,
            -DEPTH_BASE,
            -w * 0.5 - F,
            w * 0.5 + F,
            -hz,
            hz,
        ],
        [
            -DEPTH_BASE - F - tail,
            -DEPTH_BASE - F,
            -F * 0.5,
            F * 0.5,
            -hz,
            hz,
        ],
    ]
}

/// Score → colour: red for the best grasp of the set, blue for the worst (graspnetAPI style).
fn score_colour(s: f32, lo: f32, hi: f32) -> [u8; 3] {
    let t = if hi > lo && s.is_finite() {
        ((s - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    [(255.0 * t) as u8, 0, (255.0 * (1.0 - t)) as u8]
}

/// PLY bytes (binary little endian) of the cloud (grey points) and one gripper mesh per grasp.
pub fn scene_ply_bytes(cloud: &[[f32; 3]], grasps: &[Grasp]) -> Vec<u8> {
    const BOX_FACES: [[u32; 3]; 12] = [
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6],
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7],
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5],
    ];
    let nv = cloud.len() + grasps.len() * 4 * 8;
    let nf = grasps.len() * 4 * 12;
    let mut out = Vec::with_capacity(300 + nv * 15 + nf * 13);
    let _ = write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment econgrasp: scene cloud and grasps \
         (red = best score, blue = worst)\nelement vertex {nv}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nelement face {nf}\nproperty list uchar int vertex_indices\n\
         end_header\n"
    );
    let vertex = |out: &mut Vec<u8>, p: [f32; 3], c: [u8; 3]| {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&c);
    };
    for &p in cloud {
        vertex(&mut out, p, [160, 160, 160]);
    }
    let (lo, hi) = grasps
        .iter()
        .filter(|g| g.score.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), g| {
            (l.min(g.score), h.max(g.score))
        });
    for g in grasps {
        let c = score_colour(g.score, lo, hi);
        for b in gripper_boxes(g) {
            for corner in 0..8 {
                let q = [
                    b[corner & 1],
                    b[2 + ((corner >> 1) & 1)],
                    b[4 + ((corner >> 2) & 1)],
                ];
                let mut p = g.translation;
                for (row, pv) in p.iter_mut().enumerate() {
                    *pv += g.r(row, 0) * q[0] + g.r(row, 1) * q[1] + g.r(row, 2) * q[2];
                }
                vertex(&mut out, p, c);
            }
        }
    }
    let base = cloud.len() as u32;
    for b in 0..(grasps.len() * 4) as u32 {
        for f in BOX_FACES {
            out.push(3);
            for i in f {
                out.extend_from_slice(&(base + b * 8 + i).to_le_bytes());
            }
        }
    }
    out
}

/// Writes the cloud and gripper meshes as a PLY for MeshLab.
pub fn write_scene_ply(path: &Path, cloud: &[[f32; 3]], grasps: &[Grasp]) -> std::io::Result<()> {
    std::fs::write(path, scene_ply_bytes(cloud, grasps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::{parse_npy, parse_ply};

    fn grasp(score: f32) -> Grasp {
        Grasp {
            score,
            width: 0.04,
            height: 0.02,
            depth: 0.03,
            rotation: crate::views::rotation_from_approach([0.0, 0.0, 1.0], 0.3),
            translation: [0.1, -0.2, 0.6],
            object_id: -1.0,
        }
    }

    #[test]
    fn npy_is_n_by_17_float32_and_reads_back() {
        let gs = [grasp(0.9), grasp(0.1)];
        let b = npy_f32_bytes(&[2, GRASP_LEN], Grasp::as_flat(&gs));
        // numpy's header for this array, padded to 64 bytes.
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
        assert!(header.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 17), }"));
        assert!(header.ends_with('\n'));
        assert_eq!(b.len(), 10 + hlen + 2 * 17 * 4);
        let a = parse_npy(&b).unwrap();
        assert_eq!(a.shape, vec![2, 17]);
        assert_eq!(a.data, Grasp::as_flat(&gs));
        assert_eq!(a.data[16], -1.0);
        assert_eq!(a.data[17], 0.1);
        let empty = parse_npy(&npy_f32_bytes(&[0, GRASP_LEN], &[])).unwrap();
        assert_eq!(empty.shape, vec![0, 17]);
    }

    #[test]
    fn json_has_the_fields_with_short_numbers() {
        let j = grasps_json(&[grasp(0.5)]);
        let g = &j["grasps"][0];
        assert_eq!(g["score"], 0.5);
        assert_eq!(g["height"], 0.02);
        assert_eq!(g["depth"], 0.03);
        assert_eq!(g["width"], 0.04);
        assert_eq!(g["rotation"].as_array().unwrap().len(), 9);
        assert_eq!(g["translation"], serde_json::json!([0.1, -0.2, 0.6]));
        assert!(g.get("object_id").is_none());
        let mut nan = grasp(f32::NAN);
        nan.width = f32::INFINITY;
        let j = grasps_json(&[nan]);
        assert!(j["grasps"][0]["score"].is_null());
    }

    #[test]
    fn ply_scene_reads_back_with_gripper_geometry() {
        let cloud = [[0.0, 0.0, 0.5], [0.01, 0.0, 0.5]];
        let gs = [grasp(1.0), grasp(0.0)];
        let b = scene_ply_bytes(&cloud, &gs);
        let v = parse_ply(&b).unwrap();
        assert_eq!(v.len(), 2 + 2 * 32);
        assert_eq!(&v[..2], &cloud);
        // The right finger's far top corner (x = depth, y = w/2 + F, z = h/2) in the camera frame.
        let g = &gs[0];
        let q = [0.03, 0.02 + 0.01, 0.01];
        let mut p = g.translation;
        for (row, pv) in p.iter_mut().enumerate() {
            *pv += g.r(row, 0) * q[0] + g.r(row, 1) * q[1] + g.r(row, 2) * q[2];
        }
        let finger = &v[2 + 8..2 + 16];
        assert!(finger
            .iter()
            .any(|c| (0..3).all(|k| (c[k] - p[k]).abs() < 1e-6)));
        // Colours: best red, worst blue. Vertex records are 15 bytes after the header.
        let body = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let colour = |i: usize| &b[body + i * 15 + 12..body + i * 15 + 15];
        assert_eq!(colour(0), &[160, 160, 160]);
        assert_eq!(colour(2), &[255, 0, 0]);
        assert_eq!(colour(2 + 32), &[0, 0, 255]);
        // Faces: 2 grasps × 4 boxes × 12 triangles, each 1 + 3·4 bytes.
        let faces = b.len() - body - v.len() * 15;
        assert_eq!(faces, 2 * 4 * 12 * 13);
    }
}
