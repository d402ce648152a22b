//! Load-time packing of a `[cin, cout]` weight matrix into the panel layout of one micro-kernel.
//!
//! f32: panels of `NR` output columns, each `[cin][NR]` row-major (a last panel no wider than one
//! vector `VW` is `[cin][VW]`), zero-padded; panel `j` starts at `j·NR·cin`.
//! int8: panels of `NR` columns, each `[G][NR][4]` with `G = driver::packed_groups(cin, kpad)`
//! (`ceil(cin/4)`, rounded up to the kernel's `K` step): the 4 consecutive `k` of one output
//! column are adjacent, which is the operand shape of `vpdpbusd` / `pmaddubsw`+`pmaddwd` and of
//! an AMX B tile; panel `j` starts at `j·NR·G·4`. Scales and the `vpdpbusd` zero-point correction are padded
//! to whole panels. Buffers are 64-byte aligned.

/// Element types that are valid for any bit pattern (so a zeroed buffer is a valid value).
pub(crate) trait Pod: Copy + Default + 'static {}
impl Pod for f32 {}
impl Pod for i8 {}
impl Pod for i32 {}

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// A zero-initialised heap buffer aligned to a cache line.
#[derive(Clone)]
pub(crate) struct AlignedBuf<T: Pod> {
    lines: Vec<Line>,
    len: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Pod> AlignedBuf<T> {
    pub fn zeroed(len: usize) -> Self {
        let bytes = len * std::mem::size_of::<T>();
        AlignedBuf {
            lines: vec![Line([0; 64]); bytes.div_ceil(64)],
            len,
            _t: std::marker::PhantomData,
        }
    }
    pub fn as_slice(&self) -> &[T] {
        // SAFETY: the lines hold at least `len` properly aligned `T`s; any bit pattern is valid.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const T, self.len) }
    }
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, and we hold the only reference.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut T, self.len) }
    }
    pub fn bytes(&self) -> usize {
        self.lines.len() * 64
    }
}

impl<T: Pod> std::fmt::Debug for AlignedBuf<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedBuf[{}]", self.len)
    }
}

/// Column stride of the panel that starts at column `j0`.
pub(crate) fn panel_stride(cout: usize, j0: usize, nr: usize, vw: usize) -> usize {
    if cout - j0 <= vw {
        vw
    } else {
        nr
    }
}

/// Packs row-major f32 `w[cin][cout]` into `NR`-column panels.
pub(crate) fn pack_f32(
    cin: usize,
    cout: usize,
    w: &[f32],
    nr: usize,
    vw: usize,
) -> AlignedBuf<f32> {
    let np = cout.div_ceil(nr);
    let last = if np == 0 {
        0
    } else {
        panel_stride(cout, (np - 1) * nr, nr, vw)
    };
    let len = (np.saturating_sub(1) * nr + last) * cin;
    let mut buf = AlignedBuf::zeroed(len);
    let out = buf.as_mut_slice();
    for pj in 0..np {
        let j0 = pj * nr;
        let s = panel_stride(cout, j0, nr, vw);
        let width = nr.min(cout - j0);
        let base = j0 * cin;
        for p in 0..cin {
            out[base + p * s..base + p * s + width]
                .copy_from_slice(&w[p * cout + j0..p * cout + j0 + width]);
        }
    }
    buf
}

/// int8 weights packed for one kernel, with per-channel scales and zero-point corrections.
#[derive(Clone, Debug)]
pub(crate) struct PackedI8 {
    pub q: AlignedBuf<i8>,
    /// `scale[o]`, padded with zeros to whole panels.
    pub scale: AlignedBuf<f32>,
    /// `128 · Σ_k q[k][o]` over the `k` of each `K` chunk (`[chunk][o]`): what `vpdpbusd` on
    /// `u8 = i8 + 128` activations adds in excess, so every chunk's partial is the i8 dot.
    pub corr: AlignedBuf<i32>,
}

/// Packs row-major int8 `q[cin][cout]` with scales `[cout]` into `NR`-column panels of a
/// kernel with `K` steps of `kpad` bytes.
pub(crate) fn pack_i8(
    cin: usize,
    cout: usize,
    q: &[i8],
    scale: &[f32],
    (nr, vw, kpad): (usize, usize, usize),
) -> PackedI8 {
    use super::driver::{chunks, packed_groups, I8_CHUNK_ALIGN, KC_I8};
    let np = cout.div_ceil(nr);
    let g = packed_groups(cin, kpad);
    let mut qb = AlignedBuf::zeroed(np * nr * g * 4);
    let mut sb = AlignedBuf::zeroed(np * nr);
    let (nch, kcs) = chunks(cin, KC_I8, I8_CHUNK_ALIGN);
    let mut cb = AlignedBuf::zeroed(nch * np * nr);
    let out = qb.as_mut_slice();
    for pj in 0..np {
        let j0 = pj * nr;
        let s = panel_stride(cout, j0, nr, vw);
        let width = nr.min(cout - j0);
        let base = j0 * g * 4;
        for p in 0..cin {
            let (gi, t) = (p / 4, p % 4);
            for j in 0..width {
                out[base + gi * s * 4 + j * 4 + t] = q[p * cout + j0 + j];
            }
        }
    }
    sb.as_mut_slice()[..cout].copy_from_slice(scale);
    let corr = cb.as_mut_slice();
    for p in 0..cin {
        let row = (p / kcs.max(1)) * np * nr;
        for o in 0..cout {
            corr[row + o] += 128 * q[p * cout + o] as i32;
        }
    }
    PackedI8 {
        q: qb,
        scale: sb,
        corr: cb,
    }
}
