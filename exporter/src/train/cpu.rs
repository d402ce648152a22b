//! The contiguous f32 data behind a candle CPU storage, for the custom ops' kernels.

use candle_core::{bail, CpuStorage, Layout, Result, Storage};

/// The f32 values of `s` under layout `l`; `what` names the operand in the error.
pub fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what} must be f32");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what} must be contiguous");
    };
    Ok(&v[a..b])
}

/// [`f32_slice`] of a tensor's storage guard, which must be on the CPU.
pub fn storage_f32<'a>(s: &'a Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => f32_slice(c, l, what),
        _ => bail!("{what} must be on the CPU"),
    }
}
