//! NumPy `.npy` arrays (format versions 1, 2 and 3; C or Fortran order on read, C order on write).
//!
//! Only the dtypes the GraspNet-1Billion files and the economic labels use are supported:
//! `f4 f8 u1 u2 i4 i8 b1` (little- or big-endian on read, little-endian on write). Fortran-ordered
//! arrays are transposed to C order when read, so callers always see row-major data.

use std::io::{Read, Write};

use anyhow::{bail, ensure, Context, Result};

/// Element data of an array, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub enum NpyData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

/// An n-dimensional array read from or written to a `.npy` file.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

/// Element kind of a dtype descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    F32,
    F64,
    U8,
    U16,
    I32,
    I64,
    Bool,
}

impl Kind {
    fn size(self) -> usize {
        match self {
            Kind::U8 | Kind::Bool => 1,
            Kind::U16 => 2,
            Kind::F32 | Kind::I32 => 4,
            Kind::F64 | Kind::I64 => 8,
        }
    }
    fn descr(self) -> &'static str {
        match self {
            Kind::F32 => "<f4",
            Kind::F64 => "<f8",
            Kind::U8 => "|u1",
            Kind::U16 => "<u2",
            Kind::I32 => "<i4",
            Kind::I64 => "<i8",
            Kind::Bool => "|b1",
        }
    }
}

/// Parsed `.npy` header.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub kind: Kind,
    pub big_endian: bool,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
}

impl Header {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl NpyData {
    pub fn len(&self) -> usize {
        match self {
            NpyData::F32(v) => v.len(),
            NpyData::F64(v) => v.len(),
            NpyData::U8(v) => v.len(),
            NpyData::U16(v) => v.len(),
            NpyData::I32(v) => v.len(),
            NpyData::I64(v) => v.len(),
            NpyData::Bool(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn kind(&self) -> Kind {
        match self {
            NpyData::F32(_) => Kind::F32,
            NpyData::F64(_) => Kind::F64,
            NpyData::U8(_) => Kind::U8,
            NpyData::U16(_) => Kind::U16,
            NpyData::I32(_) => Kind::I32,
            NpyData::I64(_) => Kind::I64,
            NpyData::Bool(_) => Kind::Bool,
        }
    }
}

impl NpyArray {
    /// An `[n, 3]` float32 array of points (GraspNet's `points` members).
    pub fn points(p: &[[f32; 3]]) -> Self {
        NpyArray {
            shape: vec![p.len(), 3],
            data: NpyData::F32(p.iter().flatten().copied().collect()),
        }
    }

    pub fn new(shape: Vec<usize>, data: NpyData) -> Result<Self> {
        let n: usize = shape.iter().product();
        ensure!(
            n == data.len(),
            "npy: shape {shape:?} holds {n} elements, data has {}",
            data.len()
        );
        Ok(NpyArray { shape, data })
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Values as f32, converting like numpy's `astype(np.float32)` (f64 rounds to nearest).
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        Ok(match &self.data {
            NpyData::F32(v) => v.clone(),
            NpyData::F64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U8(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U16(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I32(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::Bool(_) => bail!("npy: expected a numeric array, found bool"),
        })
    }

    /// Values as f64.
    pub fn to_f64(&self) -> Result<Vec<f64>> {
        Ok(match &self.data {
            NpyData::F32(v) => v.iter().map(|&x| x as f64).collect(),
            NpyData::F64(v) => v.clone(),
            NpyData::U8(v) => v.iter().map(|&x| x as f64).collect(),
            NpyData::U16(v) => v.iter().map(|&x| x as f64).collect(),
            NpyData::I32(v) => v.iter().map(|&x| x as f64).collect(),
            NpyData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            NpyData::Bool(_) => bail!("npy: expected a numeric array, found bool"),
        })
    }

    /// Values as bool (numeric arrays: nonzero is true).
    pub fn to_bool(&self) -> Result<Vec<bool>> {
        Ok(match &self.data {
            NpyData::Bool(v) => v.clone(),
            NpyData::U8(v) => v.iter().map(|&x| x != 0).collect(),
            other => bail!("npy: expected a bool array, found {:?}", other.kind()),
        })
    }

    /// Checks the shape, with `None` for "any size" on an axis.
    pub fn expect_shape(&self, what: &str, want: &[Option<usize>]) -> Result<()> {
        let ok = self.shape.len() == want.len()
            && self
                .shape
                .iter()
                .zip(want)
                .all(|(&s, w)| w.is_none_or(|w| w == s));
        ensure!(ok, "{what}: shape {:?}, expected {want:?}", self.shape);
        Ok(())
    }
}

/// Reads and parses the magic and header of a `.npy` stream.
pub fn read_header<R: Read>(r: &mut R) -> Result<Header> {
    // Magic, version and a 2-byte (version 1) or 4-byte (versions 2 and 3) header length.
    let mut pre = [0u8; 12];
    r.read_exact(&mut pre[..10]).context("npy: short file")?;
    let n = if pre[6] >= 2 { 12 } else { 10 };
    r.read_exact(&mut pre[10..n]).context("npy: short file")?;
    let (_, len) = econgrasp_runtime::input::npy_preamble(&pre[..n])
        .map_err(|e| anyhow::anyhow!("npy: {e}"))?;
    // Read what is there, up to the length the file claims (never allocate that up front).
    let mut text = Vec::new();
    r.take(len as u64).read_to_end(&mut text)?;
    ensure!(text.len() == len, "npy: short header");
    parse_header(&String::from_utf8_lossy(&text))
}

/// The header text through the runtime's one parser of the format; only the dtypes above.
fn parse_header(text: &str) -> Result<Header> {
    let h = econgrasp_runtime::input::parse_npy_header(text)
        .map_err(|e| anyhow::anyhow!("npy: {e}: {text}"))?;
    let kind = match h.dtype.as_str() {
        "f4" => Kind::F32,
        "f8" => Kind::F64,
        "u1" => Kind::U8,
        "u2" => Kind::U16,
        "i4" => Kind::I32,
        "i8" => Kind::I64,
        "b1" | "?" => Kind::Bool,
        _ => bail!("npy: unsupported dtype {}", h.descr),
    };
    h.shape
        .iter()
        .try_fold(kind.size(), |a, &d| a.checked_mul(d))
        .with_context(|| format!("npy: shape {:?} is too large", h.shape))?;
    Ok(Header {
        kind,
        big_endian: h.big_endian,
        fortran_order: h.fortran_order,
        shape: h.shape,
    })
}

/// Reads a whole `.npy` stream.
pub fn read_npy<R: Read>(r: &mut R) -> Result<NpyArray> {
    let h = read_header(r)?;
    let bytes = (h.len() * h.kind.size()) as u64;
    // Read what is there, up to what the shape says: a header cannot make us allocate more
    // than the stream holds.
    let mut raw = Vec::new();
    r.take(bytes).read_to_end(&mut raw)?;
    ensure!(
        raw.len() as u64 == bytes,
        "npy: data shorter than the shape says ({} of {bytes} bytes)",
        raw.len()
    );
    let data = decode(&raw, h.kind, h.big_endian);
    let data = if h.fortran_order && h.shape.len() > 1 {
        fortran_to_c(data, &h.shape)
    } else {
        data
    };
    NpyArray::new(h.shape, data)
}

/// Reads one component of the last axis of a C-ordered float array as f32 (`a[..., k]`),
/// streaming, so `offsets [Np,300,12,4,3]` never needs to be held whole.
pub fn read_npy_last_axis_f32<R: Read>(r: &mut R, k: usize) -> Result<(Vec<usize>, Vec<f32>)> {
    let h = read_header(r)?;
    ensure!(!h.fortran_order, "npy: Fortran order not supported here");
    let last = *h.shape.last().context("npy: 0-d array")?;
    ensure!(k < last, "npy: component {k} of an axis of {last}");
    let size = h.kind.size();
    ensure!(
        matches!(h.kind, Kind::F32 | Kind::F64),
        "npy: expected a float array, found {:?}",
        h.kind
    );
    let rows = h.len() / last;
    // (A shape with a zero elsewhere, like (0, 2^62), passes the header's size check.)
    let row_bytes = last
        .checked_mul(size)
        .filter(|&b| b <= 1 << 26)
        .with_context(|| format!("npy: rows of {last} values are too long"))?;
    // Grown as rows arrive: the header alone must not decide how much is allocated.
    let mut out = Vec::with_capacity(rows.min(1 << 20));
    let chunk_rows = (1 << 20) / row_bytes.max(1) + 1;
    let mut buf = vec![0u8; chunk_rows * row_bytes];
    let mut done = 0;
    while done < rows {
        let m = chunk_rows.min(rows - done);
        let b = &mut buf[..m * row_bytes];
        r.read_exact(b)
            .context("npy: data shorter than the shape says")?;
        for row in 0..m {
            let e = &b[row * row_bytes + k * size..row * row_bytes + (k + 1) * size];
            out.push(match (h.kind, h.big_endian) {
                (Kind::F32, false) => f32::from_le_bytes(e.try_into().unwrap()),
                (Kind::F32, true) => f32::from_be_bytes(e.try_into().unwrap()),
                (_, false) => f64::from_le_bytes(e.try_into().unwrap()) as f32,
                (_, true) => f64::from_be_bytes(e.try_into().unwrap()) as f32,
            });
        }
        done += m;
    }
    let mut shape = h.shape;
    shape.pop();
    Ok((shape, out))
}

fn decode(raw: &[u8], kind: Kind, be: bool) -> NpyData {
    macro_rules! num {
        ($t:ty, $n:expr) => {
            raw.chunks_exact($n)
                .map(|c| {
                    let b: [u8; $n] = c.try_into().unwrap();
                    if be {
                        <$t>::from_be_bytes(b)
                    } else {
                        <$t>::from_le_bytes(b)
                    }
                })
                .collect()
        };
    }
    match kind {
        Kind::F32 => NpyData::F32(num!(f32, 4)),
        Kind::F64 => NpyData::F64(num!(f64, 8)),
        Kind::U8 => NpyData::U8(raw.to_vec()),
        Kind::U16 => NpyData::U16(num!(u16, 2)),
        Kind::I32 => NpyData::I32(num!(i32, 4)),
        Kind::I64 => NpyData::I64(num!(i64, 8)),
        Kind::Bool => NpyData::Bool(raw.iter().map(|&b| b != 0).collect()),
    }
}

/// Reorders column-major data of `shape` into row-major order.
pub fn fortran_to_c_index(shape: &[usize]) -> Vec<usize> {
    let n: usize = shape.iter().product();
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        // idx runs in C order; its column-major offset:
        let mut off = 0;
        let mut stride = 1;
        for (i, &s) in idx.iter().zip(shape) {
            off += i * stride;
            stride *= s;
        }
        out.push(off);
        for ax in (0..shape.len()).rev() {
            idx[ax] += 1;
            if idx[ax] < shape[ax] {
                break;
            }
            idx[ax] = 0;
        }
    }
    out
}

fn fortran_to_c(data: NpyData, shape: &[usize]) -> NpyData {
    let perm = fortran_to_c_index(shape);
    macro_rules! p {
        ($v:expr, $c:ident) => {
            NpyData::$c(perm.iter().map(|&i| $v[i]).collect())
        };
    }
    match data {
        NpyData::F32(v) => p!(v, F32),
        NpyData::F64(v) => p!(v, F64),
        NpyData::U8(v) => p!(v, U8),
        NpyData::U16(v) => p!(v, U16),
        NpyData::I32(v) => p!(v, I32),
        NpyData::I64(v) => p!(v, I64),
        NpyData::Bool(v) => p!(v, Bool),
    }
}

/// Writes a version-1 `.npy` stream (C order, header padded to 64 bytes as numpy does).
pub fn write_npy<W: Write>(w: &mut W, a: &NpyArray) -> Result<()> {
    ensure!(
        a.shape.iter().product::<usize>() == a.data.len(),
        "npy: shape and data disagree"
    );
    w.write_all(&econgrasp_runtime::output::npy_header(
        a.data.kind().descr(),
        &a.shape,
    ))?;
    let mut raw = Vec::with_capacity(a.data.len() * a.data.kind().size());
    match &a.data {
        NpyData::F32(v) => v.iter().for_each(|x| raw.extend(x.to_le_bytes())),
        NpyData::F64(v) => v.iter().for_each(|x| raw.extend(x.to_le_bytes())),
        NpyData::U8(v) => raw.extend_from_slice(v),
        NpyData::U16(v) => v.iter().for_each(|x| raw.extend(x.to_le_bytes())),
        NpyData::I32(v) => v.iter().for_each(|x| raw.extend(x.to_le_bytes())),
        NpyData::I64(v) => v.iter().for_each(|x| raw.extend(x.to_le_bytes())),
        NpyData::Bool(v) => raw.extend(v.iter().map(|&b| b as u8)),
    }
    w.write_all(&raw)?;
    Ok(())
}

/// Reads a `.npy` file.
pub fn load(path: &std::path::Path) -> Result<NpyArray> {
    let f = std::fs::File::open(path).with_context(|| format!("open {}", path.display()))?;
    read_npy(&mut std::io::BufReader::new(f)).with_context(|| format!("read {}", path.display()))
}

/// Writes a `.npy` file.
pub fn save(path: &std::path::Path, a: &NpyArray) -> Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut w = std::io::BufWriter::new(f);
    write_npy(&mut w, a)?;
    w.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_all_dtypes() {
        let arrays = [
            NpyArray::new(
                vec![2, 3],
                NpyData::F32(vec![1.0, -2.5, 3.0, 4.0, 5.0, 6.0]),
            )
            .unwrap(),
            NpyArray::new(vec![3], NpyData::F64(vec![0.1, 0.2, 0.3])).unwrap(),
            NpyArray::new(vec![2, 2], NpyData::U8(vec![0, 1, 254, 255])).unwrap(),
            NpyArray::new(vec![1, 2], NpyData::U16(vec![65535, 7])).unwrap(),
            NpyArray::new(vec![2], NpyData::I32(vec![-1, 1 << 30])).unwrap(),
            NpyArray::new(vec![], NpyData::I64(vec![-5])).unwrap(),
            NpyArray::new(vec![0, 4], NpyData::Bool(vec![])).unwrap(),
            NpyArray::new(vec![3], NpyData::Bool(vec![true, false, true])).unwrap(),
        ];
        for a in arrays {
            let mut buf = Vec::new();
            write_npy(&mut buf, &a).unwrap();
            let hl = u16::from_le_bytes([buf[8], buf[9]]) as usize;
            assert_eq!((10 + hl) % 64, 0);
            let b = read_npy(&mut buf.as_slice()).unwrap();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn fortran_order_and_v2_and_big_endian() {
        // v2 header, Fortran order, big-endian f4, shape (2,3): column-major 1..6.
        let header = "{'descr': '>f4', 'fortran_order': True, 'shape': (2, 3), }\n";
        let mut buf = b"\x93NUMPY\x02\x00".to_vec();
        buf.extend((header.len() as u32).to_le_bytes());
        buf.extend(header.as_bytes());
        for v in [1f32, 2., 3., 4., 5., 6.] {
            buf.extend(v.to_be_bytes());
        }
        let a = read_npy(&mut buf.as_slice()).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, NpyData::F32(vec![1., 3., 5., 2., 4., 6.]));
    }

    #[test]
    fn last_axis_component() {
        let data: Vec<f32> = (0..24).map(|i| i as f32).collect();
        let a = NpyArray::new(vec![2, 4, 3], NpyData::F32(data)).unwrap();
        let mut buf = Vec::new();
        write_npy(&mut buf, &a).unwrap();
        let (shape, v) = read_npy_last_axis_f32(&mut buf.as_slice(), 2).unwrap();
        assert_eq!(shape, vec![2, 4]);
        assert_eq!(v, (0..8).map(|i| (i * 3 + 2) as f32).collect::<Vec<_>>());
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(read_npy(&mut &b"nope"[..]).is_err());
        let header = "{'descr': '<c16', 'fortran_order': False, 'shape': (1,), }\n";
        let mut buf = b"\x93NUMPY\x01\x00".to_vec();
        buf.extend((header.len() as u16).to_le_bytes());
        buf.extend(header.as_bytes());
        assert!(read_npy(&mut buf.as_slice()).is_err());
    }
}
