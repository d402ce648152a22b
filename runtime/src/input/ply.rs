//! PLY clouds and meshes (ascii, binary little and big endian).

use super::*;

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => PlyType::I8,
            "uchar" | "uint8" => PlyType::U8,
            "short" | "int16" => PlyType::I16,
            "ushort" | "uint16" => PlyType::U16,
            "int" | "int32" => PlyType::I32,
            "uint" | "uint32" => PlyType::U32,
            "float" | "float32" => PlyType::F32,
            "double" | "float64" => PlyType::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            PlyType::I8 | PlyType::U8 => 1,
            PlyType::I16 | PlyType::U16 => 2,
            PlyType::I32 | PlyType::U32 | PlyType::F32 => 4,
            PlyType::F64 => 8,
        }
    }
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            PlyType::I8 => b[0] as i8 as f64,
            PlyType::U8 => b[0] as f64,
            PlyType::I16 => rd!(i16, 2),
            PlyType::U16 => rd!(u16, 2),
            PlyType::I32 => rd!(i32, 4),
            PlyType::U32 => rd!(u32, 4),
            PlyType::F32 => rd!(f32, 4),
            PlyType::F64 => rd!(f64, 8),
        }
    }
}

#[derive(Debug, Clone)]
enum PlyProp {
    Scalar(String, PlyType),
    /// Name, count type, item type.
    List(String, PlyType, PlyType),
}

#[derive(Debug, Clone)]
struct PlyElement {
    name: String,
    count: usize,
    props: Vec<PlyProp>,
}

/// Reads the vertices (x, y, z) of a PLY file; other properties and elements are skipped.
pub fn read_ply(path: &Path) -> Result<Vec<[f32; 3]>, InputError> {
    parse_ply(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// Parses PLY bytes (ascii, binary_little_endian or binary_big_endian) into vertex positions.
pub fn parse_ply(bytes: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    parse_ply_elements(bytes, false).map(|(v, _)| v)
}

/// Vertex positions and face index lists of a PLY file.
pub type PlyMesh = (Vec<[f32; 3]>, Vec<Vec<u32>>);

/// A PLY mesh: vertex positions and the `face` element's index lists (`vertex_indices` or
/// `vertex_index`), polygons as given. The exporter's mesh loader builds on this.
pub fn parse_ply_mesh(bytes: &[u8]) -> Result<PlyMesh, String> {
    parse_ply_elements(bytes, true)
}

/// Where the reader stores what it keeps: the vertex element's xyz columns and, when faces are
/// wanted, the face element and its index-list property.
struct PlyTargets {
    vertex: usize,
    xyz: [usize; 3],
    face: Option<(usize, usize)>,
}

impl PlyTargets {
    /// Elements past this one are not read.
    fn last(&self) -> usize {
        self.face.map_or(self.vertex, |(f, _)| f.max(self.vertex))
    }
}

fn parse_ply_elements(bytes: &[u8], want_faces: bool) -> Result<PlyMesh, String> {
    if !bytes.starts_with(b"ply") {
        return Err("not a PLY file (no `ply` magic)".into());
    }
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or("no `end_header` line")?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "header is not text")?;
    let mut body = end + 10;
    // The header ends with "end_header\n" (or "\r\n").
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for line in header.lines().skip(1) {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.first().copied() {
            Some("format") => format = t.get(1).map(|s| s.to_string()),
            Some("element") => {
                if t.len() != 3 {
                    return Err(format!("bad element line `{line}`"));
                }
                let count = t[2]
                    .parse()
                    .map_err(|_| format!("bad element count in `{line}`"))?;
                elements.push(PlyElement {
                    name: t[1].to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let bad = || format!("bad property line `{line}`");
                if t.get(1) == Some(&"list") {
                    if t.len() != 5 {
                        return Err(bad());
                    }
                    el.props.push(PlyProp::List(
                        t[4].to_string(),
                        PlyType::parse(t[2]).ok_or_else(bad)?,
                        PlyType::parse(t[3]).ok_or_else(bad)?,
                    ));
                } else {
                    if t.len() != 3 {
                        return Err(bad());
                    }
                    el.props.push(PlyProp::Scalar(
                        t[2].to_string(),
                        PlyType::parse(t[1]).ok_or_else(bad)?,
                    ));
                }
            }
            _ => {} // comment, obj_info, blank
        }
    }
    let format = format.ok_or("no `format` line")?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or("no `vertex` element")?;
    let pos = |name: &str| {
        elements[vi]
            .props
            .iter()
            .position(|p| matches!(p, PlyProp::Scalar(n, _) if n == name))
            .ok_or(format!("vertex has no `{name}` property"))
    };
    let face = if want_faces {
        let fi = elements
            .iter()
            .position(|e| e.name == "face")
            .ok_or("no `face` element")?;
        let pi = elements[fi]
            .props
            .iter()
            .position(|p| matches!(p, PlyProp::List(n, ..) if n == "vertex_indices" || n == "vertex_index"))
            .ok_or("face has no `vertex_indices` list")?;
        Some((fi, pi))
    } else {
        None
    };
    let targets = PlyTargets {
        vertex: vi,
        xyz: [pos("x")?, pos("y")?, pos("z")?],
        face,
    };
    let data = &bytes[body..];
    match format.as_str() {
        "ascii" => ply_ascii(data, &elements, &targets),
        "binary_little_endian" => ply_binary(data, &elements, &targets, false),
        "binary_big_endian" => ply_binary(data, &elements, &targets, true),
        f => Err(format!("unknown PLY format `{f}`")),
    }
}

fn ply_ascii(data: &[u8], elements: &[PlyElement], t: &PlyTargets) -> Result<PlyMesh, String> {
    let (vi, xyz) = (t.vertex, t.xyz);
    let text = std::str::from_utf8(data).map_err(|_| "ascii body is not text")?;
    let mut tokens = text.split_ascii_whitespace();
    let mut next = |what: &str| -> Result<f64, String> {
        let t = tokens
            .next()
            .ok_or(format!("truncated: body ends inside {what}"))?;
        t.parse::<f64>()
            .map_err(|_| format!("bad number `{t}` in {what}"))
    };
    let mut out = Vec::new();
    let mut faces = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        if ei > t.last() {
            break;
        }
        if el.props.is_empty() {
            continue; // its rows hold nothing (and a huge count would loop for nothing)
        }
        if ei == vi {
            // Every value takes at least two bytes ("0 "): a header's count cannot make us
            // reserve more than the body can hold.
            out.reserve(el.count.min(data.len() / (2 * el.props.len())));
        }
        for r in 0..el.count {
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                let keep_list = t.face == Some((ei, pi));
                match prop {
                    PlyProp::Scalar(..) => {
                        let v = next(&format!("{} {r}", el.name))?;
                        if ei == vi {
                            if let Some(k) = xyz.iter().position(|&x| x == pi) {
                                p[k] = v as f32;
                            }
                        }
                    }
                    PlyProp::List(..) => {
                        let n = next(&format!("{} {r}", el.name))?;
                        if !(n >= 0.0 && n.fract() == 0.0) {
                            return Err(format!("bad list count {n} in {} {r}", el.name));
                        }
                        let cap = if keep_list {
                            n.min(data.len() as f64 / 2.0)
                        } else {
                            0.0
                        };
                        let mut f = Vec::with_capacity(cap as usize);
                        for _ in 0..n as usize {
                            let i = next(&format!("{} {r}", el.name))?;
                            if keep_list {
                                f.push(i as u32);
                            }
                        }
                        if keep_list {
                            faces.push(f);
                        }
                    }
                }
            }
            if ei == vi {
                out.push(p);
            }
        }
    }
    Ok((out, faces))
}

fn ply_binary(
    data: &[u8],
    elements: &[PlyElement],
    t: &PlyTargets,
    big: bool,
) -> Result<PlyMesh, String> {
    let (vi, xyz) = (t.vertex, t.xyz);
    let mut at = 0usize;
    let mut out = Vec::new();
    let mut faces = Vec::new();
    let trunc = |el: &PlyElement, r: usize| format!("truncated: data ends inside {} {r}", el.name);
    for (ei, el) in elements.iter().enumerate() {
        if ei > t.last() {
            break;
        }
        let fixed: Option<usize> = el
            .props
            .iter()
            .map(|p| match p {
                PlyProp::Scalar(_, t) => Some(t.size()),
                PlyProp::List(..) => None,
            })
            .sum();
        if ei < vi && t.face.is_none_or(|(f, _)| ei != f) {
            if let Some(sz) = fixed {
                at = el
                    .count
                    .checked_mul(sz)
                    .and_then(|n| n.checked_add(at))
                    .filter(|&e| e <= data.len())
                    .ok_or_else(|| trunc(el, el.count))?;
                continue;
            }
        }
        if ei == vi {
            let need = fixed
                .map(|s| s.saturating_mul(el.count))
                .unwrap_or(el.count);
            if need > data.len() - at {
                return Err(format!(
                    "truncated: {} vertices need at least {need} bytes, {} left",
                    el.count,
                    data.len() - at
                ));
            }
            out.reserve(el.count);
        }
        if el.props.is_empty() {
            continue; // as in ply_ascii
        }
        for r in 0..el.count {
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                match prop {
                    PlyProp::Scalar(_, t) => {
                        let b = data.get(at..at + t.size()).ok_or_else(|| trunc(el, r))?;
                        if ei == vi {
                            if let Some(k) = xyz.iter().position(|&x| x == pi) {
                                p[k] = t.read(b, big) as f32;
                            }
                        }
                        at += t.size();
                    }
                    PlyProp::List(_, ct, vt) => {
                        let b = data.get(at..at + ct.size()).ok_or_else(|| trunc(el, r))?;
                        let n = ct.read(b, big);
                        if n < 0.0 {
                            return Err(format!("negative list count in {} {r}", el.name));
                        }
                        let start = at + ct.size();
                        at = (n as usize)
                            .checked_mul(vt.size())
                            .and_then(|len| start.checked_add(len))
                            .filter(|&end| end <= data.len())
                            .ok_or_else(|| trunc(el, r))?;
                        if t.face == Some((ei, pi)) {
                            faces.push(
                                data[start..at]
                                    .chunks_exact(vt.size())
                                    .map(|c| vt.read(c, big) as u32)
                                    .collect(),
                            );
                        }
                    }
                }
            }
            if ei == vi {
                out.push(p);
            }
        }
    }
    Ok((out, faces))
}
