//! N×3 `.npy` clouds (float32 or float64, either byte order, C order).

use super::*;

/// An n-dimensional array read from a `.npy` file, converted to f32.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Parses `.npy` bytes holding float32 or float64 (either byte order), C order.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (hlen, hstart) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes
        .get(hstart..hstart + hlen)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let field = |key: &str| -> Result<&str, String> {
        let i = header
            .find(&format!("'{key}'"))
            .ok_or(format!("header has no '{key}'"))?;
        let rest = &header[i + key.len() + 2..];
        let rest = rest.trim_start().strip_prefix(':').ok_or("bad header")?;
        Ok(rest.trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or("bad descr")?;
    let (big, size) = match descr {
        "<f4" | "|f4" | "=f4" => (false, 4),
        ">f4" => (true, 4),
        "<f8" | "|f8" | "=f8" => (false, 8),
        ">f8" => (true, 8),
        d => return Err(format!("dtype '{d}' (want float32 or float64)")),
    };
    if field("fortran_order")?.starts_with("True") {
        return Err("Fortran-order arrays are not supported (save with C order)".into());
    }
    let shape_s = field("shape")?;
    let shape_s = shape_s
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("bad shape")?;
    let shape: Vec<usize> = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry '{s}'"))
        })
        .collect::<Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &b| a.checked_mul(b))
        .ok_or("shape overflows")?;
    let data = &bytes[hstart + hlen..];
    let need = n.checked_mul(size).ok_or("shape overflows")?;
    if data.len() < need {
        return Err(format!(
            "truncated: shape {shape:?} needs {need} data bytes, file has {}",
            data.len()
        ));
    }
    let data = &data[..need];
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
        shape,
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
