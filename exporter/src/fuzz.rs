//! The bodies of the exporter's fuzz targets (`exporter/fuzz`, cargo-fuzz): GraspNet-1Billion's
//! file formats as a user's dataset brings them. Each takes arbitrary bytes and must return
//! without panicking. The regression tests replay `exporter/fuzz/regressions/<target>/`.

use crate::graspnet::{mat, npy, npz::Npz, xml};
use econgrasp_runtime::fuzz::Target;

/// Every target by name, for the regression replay.
pub const TARGETS: [(&str, Target); 4] = [
    ("npz", npz_file),
    ("npy", npy_file),
    ("mat", mat_file),
    ("xml", xml_file),
];

/// An `.npz` archive: every member read (labels, collision masks).
pub fn npz_file(data: &[u8]) {
    if let Ok(mut z) = Npz::new(std::io::Cursor::new(data), "fuzz".into()) {
        for k in z.keys() {
            let _ = z.read(&k);
            let _ = z.read_last_axis_f32(&k, 3);
        }
    }
}

pub fn npy_file(data: &[u8]) {
    let _ = npy::read_npy(&mut std::io::Cursor::new(data));
    let _ = npy::read_npy_last_axis_f32(&mut std::io::Cursor::new(data), 4);
}

/// A MATLAB v5 file (GraspNet's `meta/*.mat`).
pub fn mat_file(data: &[u8]) {
    let _ = mat::parse(data);
}

/// An object-pose annotation (`annotations/*.xml`).
pub fn xml_file(data: &[u8]) {
    let _ = xml::parse(&String::from_utf8_lossy(data));
}
