//! Annotation XML of GraspNet-1Billion (`{camera}/annotations/%04d.xml`, graspnetAPI
//! `utils/xmlhandler.py`): `<scene>` with one `<obj>` per object holding `obj_id`, `obj_name`,
//! `obj_path`, `pos_in_world` ("x y z", m) and `ori_in_world` ("w x y z" quaternion). Despite the
//! names the pose is object → camera of that frame (graspnetAPI issue #26).
//!
//! graspnetAPI writes 4 decimals; we write the shortest text that reads back to the same f64, so
//! our own files round-trip exactly and stay readable by graspnetAPI (`float()` parses either).

use anyhow::{bail, Context, Result};

/// One `<obj>` entry.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPose {
    /// 0-based object id.
    pub obj_id: u32,
    pub obj_name: String,
    pub obj_path: String,
    /// Translation, metres.
    pub pos: [f64; 3],
    /// Rotation as a quaternion (w, x, y, z), transforms3d order; need not be normalised.
    pub quat_wxyz: [f64; 4],
}

impl ObjectPose {
    /// 4×4 object → camera matrix (the quaternion is normalised first, which is what
    /// graspnetAPI's quat → Euler → matrix path amounts to).
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let [w, x, y, z] = self.quat_wxyz;
        let n = (w * w + x * x + y * y + z * z).sqrt();
        let (w, x, y, z) = if n > 0.0 {
            (w / n, x / n, y / n, z / n)
        } else {
            (1.0, 0.0, 0.0, 0.0)
        };
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        let mut m = [[0.0; 4]; 4];
        for i in 0..3 {
            m[i][..3].copy_from_slice(&r[i]);
            m[i][3] = self.pos[i];
        }
        m[3][3] = 1.0;
        m
    }

    /// Entry from a rigid 4×4 matrix (quaternion with w ≥ 0, like transforms3d's `mat2quat`).
    pub fn from_matrix(obj_id: u32, m: &[[f64; 4]; 4]) -> Self {
        let q = quat_from_rotation(m);
        ObjectPose {
            obj_id,
            obj_name: format!("{obj_id:03}.ply"),
            obj_path: format!("models/{obj_id:03}/nontextured.ply"),
            pos: [m[0][3], m[1][3], m[2][3]],
            quat_wxyz: q,
        }
    }
}

fn quat_from_rotation(m: &[[f64; 4]; 4]) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&amp;", "&")
}

/// Serialises the annotation of one frame (pretty-printed with 4-space indent like minidom).
pub fn to_string(objs: &[ObjectPose]) -> String {
    let mut s = String::from("<?xml version=\"1.0\" ?>\n<scene>\n");
    for o in objs {
        s.push_str("    <obj>\n");
        s.push_str(&format!("        <obj_id>{}</obj_id>\n", o.obj_id));
        s.push_str(&format!(
            "        <obj_name>{}</obj_name>\n",
            escape(&o.obj_name)
        ));
        s.push_str(&format!(
            "        <obj_path>{}</obj_path>\n",
            escape(&o.obj_path)
        ));
        s.push_str(&format!(
            "        <pos_in_world>{} {} {}</pos_in_world>\n",
            o.pos[0], o.pos[1], o.pos[2]
        ));
        let q = o.quat_wxyz;
        s.push_str(&format!(
            "        <ori_in_world>{} {} {} {}</ori_in_world>\n",
            q[0], q[1], q[2], q[3]
        ));
        s.push_str("    </obj>\n");
    }
    s.push_str("</scene>\n");
    s
}

fn tag<'a>(body: &'a str, name: &str) -> Result<&'a str> {
    let open = format!("<{name}>");
    let close = format!("</{name}>");
    let a = body
        .find(&open)
        .with_context(|| format!("annotation xml: <obj> lacks <{name}>"))?;
    let rest = &body[a + open.len()..];
    let b = rest
        .find(&close)
        .with_context(|| format!("annotation xml: unclosed <{name}>"))?;
    Ok(rest[..b].trim())
}

fn floats<const N: usize>(s: &str, what: &str) -> Result<[f64; N]> {
    let v: Vec<f64> = s
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("annotation xml: bad numbers in {what}: '{s}'"))?;
    if v.len() != N {
        bail!("annotation xml: {what} needs {N} numbers, found '{s}'");
    }
    Ok(std::array::from_fn(|i| v[i]))
}

/// Parses an annotation (tolerant of whitespace, attributes on `<scene>` and the XML declaration).
pub fn parse(text: &str) -> Result<Vec<ObjectPose>> {
    if !text.contains("<scene") {
        bail!("annotation xml: no <scene> element");
    }
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(a) = rest.find("<obj>") {
        let body_start = a + "<obj>".len();
        let b = rest[body_start..]
            .find("</obj>")
            .context("annotation xml: unclosed <obj>")?;
        let body = &rest[body_start..body_start + b];
        let obj_id = tag(body, "obj_id")?
            .parse::<u32>()
            .context("annotation xml: bad obj_id")?;
        out.push(ObjectPose {
            obj_id,
            obj_name: unescape(tag(body, "obj_name").unwrap_or("")),
            obj_path: unescape(tag(body, "obj_path").unwrap_or("")),
            pos: floats::<3>(tag(body, "pos_in_world")?, "pos_in_world")?,
            quat_wxyz: floats::<4>(tag(body, "ori_in_world")?, "ori_in_world")?,
        });
        rest = &rest[body_start + b + "</obj>".len()..];
    }
    Ok(out)
}

/// Reads an annotation file.
pub fn load(path: &std::path::Path) -> Result<Vec<ObjectPose>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    parse(&text).with_context(|| format!("parse {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn graspnet_api_text_parses() {
        let text = "<?xml version=\"1.0\" ?>\n<scene>\n    <obj>\n        <obj_id>5</obj_id>\n        <obj_name>005.ply</obj_name>\n        <obj_path>/data/models/005.ply</obj_path>\n        <pos_in_world>0.0123 -0.0456 0.6000</pos_in_world>\n        <ori_in_world>0.7071 0.0000 0.0000 0.7071</ori_in_world>\n    </obj>\n</scene>\n";
        let objs = parse(text).unwrap();
        assert_eq!(objs.len(), 1);
        assert_eq!(objs[0].obj_id, 5);
        let m = objs[0].matrix();
        // 90° about z.
        assert!((m[0][1] + 1.0).abs() < 1e-4 && (m[1][0] - 1.0).abs() < 1e-4);
        assert_eq!(m[2][3], 0.6);
    }

    #[test]
    fn round_trip_and_matrix_quaternion() {
        let o = ObjectPose {
            obj_id: 17,
            obj_name: "a&b".into(),
            obj_path: "x/<y>".into(),
            pos: [0.1, -0.2, 0.712345678901],
            quat_wxyz: [0.5, -0.5, 0.5, 0.5],
        };
        let back = parse(&to_string(std::slice::from_ref(&o))).unwrap();
        assert_eq!(back, vec![o.clone()]);
        let q = ObjectPose::from_matrix(17, &o.matrix()).quat_wxyz;
        for (a, b) in q.iter().zip(&o.quat_wxyz) {
            assert!((a - b).abs() < 1e-12);
        }
        assert!(parse("<scene><obj><obj_id>x</obj_id></obj></scene>").is_err());
    }
}
