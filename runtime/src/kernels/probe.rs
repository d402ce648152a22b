//! The vector half of `bench::host_probe` (family `probe`): fixed multiply-add work, one
//! source vectorised by the compiler for every level.

use super::Simd;

/// `steps` rounds of `x = x·m + b` over 256 floats (16 vectors of 16): enough independent
/// chains to keep the vector units busy, 1 KB of stack, the same instructions every call.
#[inline(always)]
fn probe_body(steps: u32, seed: f32) -> f32 {
    let mut acc = [seed; 256];
    let (m, b) = (1.0 - 1e-7 * seed, 1e-7 * seed);
    for _ in 0..steps {
        for v in acc.iter_mut() {
            *v = *v * m + b;
        }
    }
    acc.iter().sum()
}

widest_vectors! {
    /// `steps` rounds of `x = x·m + b` over 256 floats (the host probe's vector work), on the
    /// widest vectors of the active level.
    pub fn probe / probe_on(steps: u32, seed: f32) -> f32 = probe_body;
}

/// The body that runs [`probe`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    simd.name()
}
