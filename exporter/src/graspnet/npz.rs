//! NumPy `.npz` archives: a zip of `.npy` members named `<key>.npy`, stored (`np.savez`) or
//! deflated (`np.savez_compressed`). Members are read by key, lazily, so a reader can stream one
//! array of a large label file without inflating the others.

use std::fs::File;
use std::io::{BufReader, Read, Seek, Write};
use std::path::Path;

use anyhow::{Context, Result};
use zip::write::SimpleFileOptions;
use zip::CompressionMethod;

use super::npy::{self, NpyArray};

/// An open `.npz` archive.
pub struct Npz<R: Read + Seek = BufReader<File>> {
    zip: zip::ZipArchive<R>,
    name: String,
}

impl Npz<BufReader<File>> {
    /// Opens an archive on disk.
    pub fn open(path: &Path) -> Result<Self> {
        let f = File::open(path).with_context(|| format!("open {}", path.display()))?;
        Npz::new(BufReader::new(f), path.display().to_string())
    }
}

impl<R: Read + Seek> Npz<R> {
    /// Wraps any seekable reader; `name` is used in error messages.
    pub fn new(r: R, name: String) -> Result<Self> {
        let zip = zip::ZipArchive::new(r).with_context(|| format!("{name}: not a zip archive"))?;
        Ok(Npz { zip, name })
    }

    /// Keys of the archive (member names without `.npy`), in the archive's order.
    pub fn keys(&self) -> Vec<String> {
        self.zip
            .file_names()
            .map(|n| n.strip_suffix(".npy").unwrap_or(n).to_string())
            .collect()
    }

    pub fn contains(&self, key: &str) -> bool {
        self.zip.index_for_name(&format!("{key}.npy")).is_some()
    }

    /// Reads the array stored under `key`.
    pub fn read(&mut self, key: &str) -> Result<NpyArray> {
        let name = self.name.clone();
        let mut f = self
            .zip
            .by_name(&format!("{key}.npy"))
            .with_context(|| format!("{name}: no key '{key}'"))?;
        npy::read_npy(&mut f).with_context(|| format!("{name}: key '{key}'"))
    }

    /// Reads `a[..., k]` of the float array under `key` as f32 without holding `a` whole.
    pub fn read_last_axis_f32(&mut self, key: &str, k: usize) -> Result<(Vec<usize>, Vec<f32>)> {
        let name = self.name.clone();
        let mut f = self
            .zip
            .by_name(&format!("{key}.npy"))
            .with_context(|| format!("{name}: no key '{key}'"))?;
        npy::read_npy_last_axis_f32(&mut f, k).with_context(|| format!("{name}: key '{key}'"))
    }
}

/// Writes an `.npz` archive member by member.
pub struct NpzWriter<W: Write + Seek = File> {
    zip: zip::ZipWriter<W>,
    options: SimpleFileOptions,
}

impl NpzWriter<File> {
    /// Creates `path`; `compressed` chooses deflate (`savez_compressed`) or stored (`savez`).
    pub fn create(path: &Path, compressed: bool) -> Result<Self> {
        let f = File::create(path).with_context(|| format!("create {}", path.display()))?;
        Ok(NpzWriter::new(f, compressed))
    }
}

impl<W: Write + Seek> NpzWriter<W> {
    pub fn new(w: W, compressed: bool) -> Self {
        let method = if compressed {
            CompressionMethod::Deflated
        } else {
            CompressionMethod::Stored
        };
        let options = SimpleFileOptions::default()
            .compression_method(method)
            .large_file(false);
        NpzWriter {
            zip: zip::ZipWriter::new(w),
            options,
        }
    }

    /// Adds `key.npy`.
    pub fn add(&mut self, key: &str, a: &NpyArray) -> Result<()> {
        let mut buf = Vec::new();
        npy::write_npy(&mut buf, a)?;
        let opts = if buf.len() >= (1 << 32) - 1 {
            self.options.large_file(true)
        } else {
            self.options
        };
        self.zip.start_file(format!("{key}.npy"), opts)?;
        self.zip.write_all(&buf)?;
        Ok(())
    }

    /// Writes the central directory and returns the inner writer.
    pub fn finish(self) -> Result<W> {
        Ok(self.zip.finish()?)
    }
}

#[cfg(test)]
mod tests {
    use super::super::npy::NpyData;
    use super::*;
    use std::io::Cursor;

    #[test]
    fn round_trip_stored_and_deflated() {
        for compressed in [false, true] {
            let mut w = NpzWriter::new(Cursor::new(Vec::new()), compressed);
            let a = NpyArray::new(vec![2, 2], NpyData::F32(vec![1., 2., 3., 4.])).unwrap();
            let b = NpyArray::new(vec![3], NpyData::Bool(vec![true, false, true])).unwrap();
            w.add("arr_1", &a).unwrap();
            w.add("arr_0", &b).unwrap();
            let bytes = w.finish().unwrap().into_inner();
            let mut r = Npz::new(Cursor::new(bytes), "test".into()).unwrap();
            assert_eq!(r.keys(), vec!["arr_1", "arr_0"]);
            assert_eq!(r.read("arr_0").unwrap(), b);
            assert_eq!(r.read("arr_1").unwrap(), a);
            assert!(r.read("arr_2").is_err());
            assert_eq!(r.read_last_axis_f32("arr_1", 1).unwrap().1, vec![2., 4.]);
        }
    }
}
