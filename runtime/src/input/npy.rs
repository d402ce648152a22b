//! `.npy` headers (the one parser of the format, the exporter's GraspNet reader uses it too) and
//! N×3 `.npy` clouds (float32 or float64, either byte order, C order).

use super::*;

/// An n-dimensional array read from a `.npy` file, converted to f32.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A `.npy` header, the one parser of the format for the runtime's and the exporter's readers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NpyHeader {
    /// The dtype as written (`<f4`), for messages.
    pub descr: String,
    /// The dtype's type code without its byte-order mark: `f4`, `f8`, `i8`, `b1`, ...
    pub dtype: String,
    pub big_endian: bool,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
}

impl NpyHeader {
    /// The number of elements, `None` where the shape overflows.
    pub fn elements(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b))
    }
}

/// Where a `.npy` file's header text lies, from its first bytes (magic, version, length):
/// `(start, length)`. Needs 10 bytes for version 1 and 12 for versions 2 and 3.
pub fn npy_preamble(bytes: &[u8]) -> Result<(usize, usize), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    match bytes[6] {
        1 => Ok((10, u16::from_le_bytes([bytes[8], bytes[9]]) as usize)),
        2 | 3 => match bytes.get(8..12) {
            Some(b) => Ok((12, u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)),
            None => Err("truncated .npy header".into()),
        },
        v => Err(format!("unsupported .npy version {v}")),
    }
}

/// Parses a `.npy` header's dictionary text (`{'descr': '<f4', 'fortran_order': False,
/// 'shape': (3, 4), }`; keys in single or double quotes).
pub fn parse_npy_header(text: &str) -> Result<NpyHeader, String> {
    let field = |key: &str| -> Result<&str, String> {
        let (i, quoted) = [format!("'{key}'"), format!("\"{key}\"")]
            .into_iter()
            .find_map(|q| text.find(&q).map(|i| (i, q.len())))
            .ok_or(format!("header has no '{key}'"))?;
        let rest = text[i + quoted..].trim_start();
        let rest = rest.strip_prefix(':').ok_or("bad header")?;
        Ok(rest.trim_start())
    };
    let d = field("descr")?;
    let q = d
        .chars()
        .next()
        .filter(|c| *c == '\'' || *c == '"')
        .ok_or("bad descr")?;
    let descr = d[1..]
        .split(q)
        .next()
        .filter(|_| d[1..].contains(q))
        .ok_or("bad descr")?;
    // The byte-order mark is one character; `descr` can hold any text (split at a char).
    let (order, code) = descr.split_at(descr.chars().next().map_or(0, char::len_utf8));
    let (big_endian, dtype) = match order {
        "<" | "=" | "|" => (false, code),
        ">" => (true, code),
        _ => (false, descr),
    };
    let f = field("fortran_order")?;
    let fortran_order = match () {
        _ if f.starts_with("True") => true,
        _ if f.starts_with("False") => false,
        _ => return Err("bad fortran_order".into()),
    };
    let s = field("shape")?;
    let s = s
        .strip_prefix('(')
        .and_then(|s| s.split(')').next().filter(|_| s.contains(')')))
        .ok_or("bad shape")?;
    let shape = s
        .split(',')
        .map(|p| p.trim().trim_end_matches('L'))
        .filter(|p| !p.is_empty())
        .map(|p| {
            p.parse::<usize>()
                .map_err(|_| format!("bad shape entry '{p}'"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(NpyHeader {
        descr: descr.to_string(),
        dtype: dtype.to_string(),
        big_endian,
        fortran_order,
        shape,
    })
}

/// Parses `.npy` bytes holding float32 or float64 (either byte order), C order.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    let (hstart, hlen) = npy_preamble(bytes)?;
    let header = bytes
        .get(hstart..hstart + hlen)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let h = parse_npy_header(header)?;
    let size = match h.dtype.as_str() {
        "f4" => 4,
        "f8" => 8,
        _ => return Err(format!("dtype '{}' (want float32 or float64)", h.descr)),
    };
    if h.fortran_order {
        return Err("Fortran-order arrays are not supported (save with C order)".into());
    }
    let n = h.elements().ok_or("shape overflows")?;
    let data = &bytes[hstart + hlen..];
    let need = n.checked_mul(size).ok_or("shape overflows")?;
    if data.len() < need {
        return Err(format!(
            "truncated: shape {:?} needs {need} data bytes, file has {}",
            h.shape,
            data.len()
        ));
    }
    let data = &data[..need];
    let big = h.big_endian;
    let values = if size == 4 {
        data.chunks_exact(4)
            .map(|c| {
                let a = [c[0], c[1], c[2], c[3]];
                if big {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }
            })
            .collect()
    } else {
        data.chunks_exact(8)
            .map(|c| {
                let a: [u8; 8] = c.try_into().unwrap();
                (if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                }) as f32
            })
            .collect()
    };
    Ok(NpyArray {
        shape: h.shape,
        data: values,
    })
}

/// Reads an (N, 3) float32/float64 `.npy` point cloud.
pub fn read_npy_points(path: &Path) -> Result<Vec<[f32; 3]>, InputError> {
    let a = parse_npy(&read_file(path)?).map_err(|r| malformed(path, r))?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(malformed(
            path,
            format!("array shape {:?}, want (N, 3)", a.shape),
        ));
    }
    Ok(a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}
