//! MATLAB level-5 MAT files, enough for GraspNet-1Billion's `meta/%04d.mat` (written by scipy
//! `savemat` with compression, YCB-Video style): numeric matrices (double, single, int8…uint64,
//! logical), each top-level element plain or wrapped in `miCOMPRESSED` (zlib). Cell, struct,
//! char, sparse and object arrays are skipped when read. Little-endian files only (every file
//! GraspNet ships is; a big-endian file is refused with a clear error).
//!
//! MATLAB stores arrays column-major; [`MatArray`] keeps that order and converts on request
//! ([`MatArray::row_major`], [`MatArray::from_row_major`]).

use std::io::{Read, Write};
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use flate2::read::ZlibDecoder;
use flate2::write::ZlibEncoder;

// Data types (MAT-file format, table 1-1).
const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

/// Array classes of numeric matrices (`mxDOUBLE_CLASS` = 6 … `mxUINT64_CLASS` = 15).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatClass {
    Double,
    Single,
    Int8,
    UInt8,
    Int16,
    UInt16,
    Int32,
    UInt32,
    Int64,
    UInt64,
}

impl MatClass {
    fn from_code(c: u32) -> Option<MatClass> {
        Some(match c {
            6 => MatClass::Double,
            7 => MatClass::Single,
            8 => MatClass::Int8,
            9 => MatClass::UInt8,
            10 => MatClass::Int16,
            11 => MatClass::UInt16,
            12 => MatClass::Int32,
            13 => MatClass::UInt32,
            14 => MatClass::Int64,
            15 => MatClass::UInt64,
            _ => return None,
        })
    }
    fn code(self) -> u32 {
        match self {
            MatClass::Double => 6,
            MatClass::Single => 7,
            MatClass::Int8 => 8,
            MatClass::UInt8 => 9,
            MatClass::Int16 => 10,
            MatClass::UInt16 => 11,
            MatClass::Int32 => 12,
            MatClass::UInt32 => 13,
            MatClass::Int64 => 14,
            MatClass::UInt64 => 15,
        }
    }
    /// The storage type that holds this class without loss.
    fn mi_type(self) -> u32 {
        match self {
            MatClass::Double => MI_DOUBLE,
            MatClass::Single => MI_SINGLE,
            MatClass::Int8 => MI_INT8,
            MatClass::UInt8 => MI_UINT8,
            MatClass::Int16 => MI_INT16,
            MatClass::UInt16 => MI_UINT16,
            MatClass::Int32 => MI_INT32,
            MatClass::UInt32 => MI_UINT32,
            MatClass::Int64 => MI_INT64,
            MatClass::UInt64 => MI_UINT64,
        }
    }
}

/// One numeric matrix. Values are held as f64 (exact for every class GraspNet uses: single,
/// double and integers below 2^53), in MATLAB's column-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct MatArray {
    pub name: String,
    pub class: MatClass,
    /// MATLAB dimensions (at least two).
    pub dims: Vec<usize>,
    /// Real part, column-major.
    pub data: Vec<f64>,
    /// The logical flag (bool arrays are stored as uint8 with this flag).
    pub logical: bool,
}

impl MatArray {
    /// Builds an array from row-major (C order) values of shape `dims`.
    pub fn from_row_major(
        name: &str,
        class: MatClass,
        dims: &[usize],
        data: &[f64],
    ) -> Result<Self> {
        let n: usize = dims.iter().product();
        ensure!(
            n == data.len(),
            "mat: dims {dims:?} but {} values",
            data.len()
        );
        let mut dims = dims.to_vec();
        while dims.len() < 2 {
            dims.push(1);
        }
        let perm = super::npy::fortran_to_c_index(&dims);
        let mut cm = vec![0.0; n];
        for (c_idx, &f_idx) in perm.iter().enumerate() {
            cm[f_idx] = data[c_idx];
        }
        Ok(MatArray {
            name: name.to_string(),
            class,
            dims,
            data: cm,
            logical: false,
        })
    }

    /// Values in row-major (C) order for `dims`, as numpy's `scipy.io.loadmat` presents them.
    pub fn row_major(&self) -> Vec<f64> {
        super::npy::fortran_to_c_index(&self.dims)
            .into_iter()
            .map(|i| self.data[i])
            .collect()
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}

/// The numeric arrays of a MAT file, in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MatFile {
    pub arrays: Vec<MatArray>,
}

impl MatFile {
    pub fn get(&self, name: &str) -> Result<&MatArray> {
        self.arrays
            .iter()
            .find(|a| a.name == name)
            .with_context(|| format!("mat: no variable '{name}'"))
    }
}

/// Reads a MAT file from disk.
pub fn load(path: &Path) -> Result<MatFile> {
    let bytes = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
    parse(&bytes).with_context(|| format!("parse {}", path.display()))
}

/// Parses the bytes of a level-5 MAT file.
pub fn parse(bytes: &[u8]) -> Result<MatFile> {
    ensure!(bytes.len() >= 128, "mat: shorter than the 128-byte header");
    match &bytes[126..128] {
        b"IM" => {}
        b"MI" => bail!("mat: big-endian MAT files are not supported"),
        _ => bail!("mat: not a level-5 MAT file (no endian indicator)"),
    }
    let mut out = MatFile::default();
    parse_elements(&bytes[128..], &mut out, true)?;
    Ok(out)
}

fn u32_at(b: &[u8], at: usize) -> Result<u32> {
    let s = b.get(at..at + 4).context("mat: truncated element")?;
    Ok(u32::from_le_bytes(s.try_into().unwrap()))
}

/// Reads one tag at `at`: (type, payload, position after the element).
fn element(b: &[u8], at: usize) -> Result<(u32, &[u8], usize)> {
    let w0 = u32_at(b, at)?;
    if w0 >> 16 != 0 {
        // Small data element: type and size share the first word, data in the second.
        let n = (w0 >> 16) as usize;
        ensure!(n <= 4, "mat: bad small element size {n}");
        let data = b
            .get(at + 4..at + 4 + n)
            .context("mat: truncated element")?;
        return Ok((w0 & 0xffff, data, at + 8));
    }
    let n = u32_at(b, at + 4)? as usize;
    let data = b
        .get(at + 8..at + 8 + n)
        .context("mat: element runs past the end of the file")?;
    let next = if w0 == MI_COMPRESSED {
        at + 8 + n
    } else {
        at + 8 + n.div_ceil(8) * 8
    };
    Ok((w0, data, next))
}

fn parse_elements(b: &[u8], out: &mut MatFile, top: bool) -> Result<()> {
    let mut at = 0;
    while at + 8 <= b.len() {
        let (ty, data, next) = element(b, at)?;
        match ty {
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                ZlibDecoder::new(data)
                    .read_to_end(&mut inflated)
                    .context("mat: bad zlib stream in a compressed element")?;
                parse_elements(&inflated, out, false)?;
            }
            MI_MATRIX => {
                if let Some(a) = parse_matrix(data)? {
                    out.arrays.push(a);
                }
            }
            _ if top => {} // unknown top-level element (e.g. subsystem data): skip
            _ => bail!("mat: unexpected element type {ty} inside a compressed element"),
        }
        at = next;
    }
    Ok(())
}

fn numeric(ty: u32, data: &[u8]) -> Result<Vec<f64>> {
    macro_rules! conv {
        ($t:ty, $n:expr) => {
            data.chunks_exact($n)
                .map(|c| <$t>::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect()
        };
    }
    Ok(match ty {
        MI_INT8 => data.iter().map(|&x| x as i8 as f64).collect(),
        MI_UINT8 => data.iter().map(|&x| x as f64).collect(),
        MI_INT16 => conv!(i16, 2),
        MI_UINT16 => conv!(u16, 2),
        MI_INT32 => conv!(i32, 4),
        MI_UINT32 => conv!(u32, 4),
        MI_SINGLE => conv!(f32, 4),
        MI_DOUBLE => conv!(f64, 8),
        MI_INT64 => conv!(i64, 8),
        MI_UINT64 => conv!(u64, 8),
        _ => bail!("mat: unsupported numeric storage type {ty}"),
    })
}

fn parse_matrix(b: &[u8]) -> Result<Option<MatArray>> {
    if b.is_empty() {
        return Ok(None);
    }
    let (ty, flags, at) = element(b, 0)?;
    ensure!(ty == MI_UINT32 && flags.len() == 8, "mat: bad array flags");
    let w0 = u32::from_le_bytes(flags[..4].try_into().unwrap());
    let class_code = w0 & 0xff;
    let complex = w0 & 0x800 != 0;
    let logical = w0 & 0x200 != 0;
    let Some(class) = MatClass::from_code(class_code) else {
        return Ok(None); // cell, struct, object, char, sparse: not needed here
    };
    let (ty, dims_raw, at) = element(b, at)?;
    ensure!(ty == MI_INT32, "mat: bad dimensions element");
    let dims: Vec<usize> = dims_raw
        .chunks_exact(4)
        .map(|c| i32::from_le_bytes(c.try_into().unwrap()).max(0) as usize)
        .collect();
    let (ty, name, at) = element(b, at)?;
    ensure!(
        ty == MI_INT8 || ty == MI_UTF8,
        "mat: bad array name element"
    );
    let name = String::from_utf8_lossy(name).to_string();
    let (ty, real, _at) = element(b, at)?;
    let data = numeric(ty, real).with_context(|| format!("mat: variable '{name}'"))?;
    let n = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .with_context(|| format!("mat: variable '{name}' has impossible dims {dims:?}"))?;
    ensure!(
        data.len() == n,
        "mat: variable '{name}' has dims {dims:?} but {} values",
        data.len()
    );
    ensure!(!complex || n == 0 || !data.is_empty(), "mat: complex data");
    Ok(Some(MatArray {
        name,
        class,
        dims,
        data,
        logical,
    }))
}

const MI_UTF8: u32 = 16;

fn push_element(out: &mut Vec<u8>, ty: u32, data: &[u8]) {
    if data.len() <= 4 && ty != MI_MATRIX {
        out.extend((ty | ((data.len() as u32) << 16)).to_le_bytes());
        out.extend(data);
        out.extend(std::iter::repeat_n(0u8, 4 - data.len()));
        return;
    }
    out.extend(ty.to_le_bytes());
    out.extend((data.len() as u32).to_le_bytes());
    out.extend(data);
    out.extend(std::iter::repeat_n(
        0u8,
        data.len().div_ceil(8) * 8 - data.len(),
    ));
}

fn encode_values(class: MatClass, data: &[f64]) -> Vec<u8> {
    let mut v = Vec::new();
    for &x in data {
        match class {
            MatClass::Double => v.extend(x.to_le_bytes()),
            MatClass::Single => v.extend((x as f32).to_le_bytes()),
            MatClass::Int8 => v.extend((x as i8).to_le_bytes()),
            MatClass::UInt8 => v.extend((x as u8).to_le_bytes()),
            MatClass::Int16 => v.extend((x as i16).to_le_bytes()),
            MatClass::UInt16 => v.extend((x as u16).to_le_bytes()),
            MatClass::Int32 => v.extend((x as i32).to_le_bytes()),
            MatClass::UInt32 => v.extend((x as u32).to_le_bytes()),
            MatClass::Int64 => v.extend((x as i64).to_le_bytes()),
            MatClass::UInt64 => v.extend((x as u64).to_le_bytes()),
        }
    }
    v
}

/// Serialises arrays as a level-5 MAT file, each one in its own `miCOMPRESSED` element (as
/// scipy's `savemat(..., do_compression=True)` writes them).
pub fn to_bytes(arrays: &[MatArray]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut text = b"MATLAB 5.0 MAT-file Platform: posix, Created by: econgrasp".to_vec();
    text.resize(116, b' ');
    out.extend(text);
    out.extend([0u8; 8]);
    out.extend(0x0100u16.to_le_bytes());
    out.extend(b"IM");
    for a in arrays {
        ensure!(
            a.dims.len() >= 2,
            "mat: '{}' needs at least two dims",
            a.name
        );
        ensure!(
            a.dims.iter().product::<usize>() == a.data.len(),
            "mat: '{}' dims and data disagree",
            a.name
        );
        let mut body = Vec::new();
        let flags = a.class.code() | if a.logical { 0x200 } else { 0 };
        let mut fl = flags.to_le_bytes().to_vec();
        fl.extend(0u32.to_le_bytes());
        push_element(&mut body, MI_UINT32, &fl);
        let dims: Vec<u8> = a
            .dims
            .iter()
            .flat_map(|&d| (d as i32).to_le_bytes())
            .collect();
        push_element(&mut body, MI_INT32, &dims);
        push_element(&mut body, MI_INT8, a.name.as_bytes());
        push_element(
            &mut body,
            a.class.mi_type(),
            &encode_values(a.class, &a.data),
        );
        let mut matrix = Vec::new();
        matrix.extend(MI_MATRIX.to_le_bytes());
        matrix.extend((body.len() as u32).to_le_bytes());
        matrix.extend(body);
        let mut z = ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        z.write_all(&matrix)?;
        let zbytes = z.finish()?;
        out.extend(MI_COMPRESSED.to_le_bytes());
        out.extend((zbytes.len() as u32).to_le_bytes());
        out.extend(zbytes);
    }
    Ok(out)
}

/// Writes a MAT file.
pub fn save(path: &Path, arrays: &[MatArray]) -> Result<()> {
    std::fs::write(path, to_bytes(arrays)?).with_context(|| format!("write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_orders() {
        // (2,3,2) row-major 0..12.
        let rm: Vec<f64> = (0..12).map(|i| i as f64).collect();
        let a = MatArray::from_row_major("poses", MatClass::Single, &[2, 3, 2], &rm).unwrap();
        // Column-major: element (i,j,k) at i + 2j + 6k holds 6i + 2j + k.
        assert_eq!(a.data[1], 6.0);
        assert_eq!(a.data[2], 2.0);
        assert_eq!(a.data[6], 1.0);
        assert_eq!(a.row_major(), rm);
        let s =
            MatArray::from_row_major("factor_depth", MatClass::Double, &[1, 1], &[1000.0]).unwrap();
        let c =
            MatArray::from_row_major("cls_indexes", MatClass::Int64, &[1, 3], &[1.0, 6.0, 52.0])
                .unwrap();
        let bytes = to_bytes(&[a.clone(), s.clone(), c.clone()]).unwrap();
        let f = parse(&bytes).unwrap();
        assert_eq!(f.arrays, vec![a, s, c]);
        assert!(f.get("nope").is_err());
    }

    #[test]
    fn bad_files_are_errors() {
        assert!(parse(b"short").is_err());
        let mut b = to_bytes(&[]).unwrap();
        b[126] = b'M';
        b[127] = b'I';
        assert!(parse(&b).is_err());
        let a = MatArray::from_row_major("x", MatClass::Double, &[1, 2], &[1.0, 2.0]).unwrap();
        let mut b = to_bytes(&[a]).unwrap();
        b.truncate(b.len() - 3);
        assert!(parse(&b).is_err());
    }
}
