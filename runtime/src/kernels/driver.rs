//! The blocked GEMM loops shared by every instruction set: rows in blocks of the micro-kernel's
//! `MR`, `K` in chunks that keep the activation strip in L1, output columns in the packed weight
//! panels. Each row block's activations are copied (f32) or quantised (int8) into a strip on the
//! stack, reading each row through the optional gather index, so the gather of a sparse
//! convolution costs nothing beyond the packing every GEMM does; the tile writes through the
//! optional scatter index straight into the output rows.

#![allow(clippy::needless_range_loop)]

use std::mem::MaybeUninit;

/// Largest `MR` of any micro-kernel (the strip buffers are sized for it).
pub(crate) const MAX_MR: usize = 32;
/// f32: `K` chunk (floats per row).
pub(crate) const KC_F32: usize = 512;
/// int8 strip: `K` chunk (bytes per row), a multiple of [`I8_CHUNK_ALIGN`].
pub(crate) const KC_I8: usize = 2048;
/// Distance between int8 strip rows (bytes): one cache line more than the chunk, so that the
/// rows of a strip fall in different L1 sets (at exactly 2 KiB apart they share two of the 64
/// sets and evict each other).
pub(crate) const STRIP_I8: usize = KC_I8 + 64;
/// Every int8 kernel splits `K` at the same multiples of 64 bytes (the AMX tile depth), so the
/// per-chunk float partials, and with them the results, are the same on every path.
pub(crate) const I8_CHUNK_ALIGN: usize = 64;

/// Groups of 4 `k` per packed int8 panel for a kernel whose `K` steps are `kpad` bytes:
/// `ceil(cin/4)` rounded up to whole steps (the padding weights are zero).
pub(crate) fn packed_groups(cin: usize, kpad: usize) -> usize {
    cin.div_ceil(kpad) * kpad / 4
}

/// An f32 micro-kernel: `c[r][0..nvalid] (+)= Σ_p a[r][p] · b[p·stride + j]` for `r < mr`,
/// `p < kc`, where `stride` is `NR`, or `VW` for a panel no wider than one vector. The rows
/// `a[r]` are read where they lie (the gathered input rows themselves): no strip copy.
pub(crate) trait F32Kernel {
    const MR: usize;
    const NR: usize;
    const VW: usize;
    /// # Safety
    /// The pointers must be valid for the extents above; the CPU must have the kernel's features.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        mr: usize,
        kc: usize,
        a: &[*const f32; MAX_MR],
        b: *const f32,
        stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
    );
}

/// An int8 micro-kernel over `groups` groups of 4 `k`: integer dot `d[r][j]` of the strip row
/// (`STRIP_I8` bytes apart, XORed with `XOR`) with panel `b` (`stride·4` bytes per group), then
/// `c[r][j] (+)= ((d − corr[j]) as f32) · (sa[r] · sw[j])` (`corr` may be null: no correction).
pub(crate) trait I8Kernel {
    const MR: usize;
    const NR: usize;
    const VW: usize;
    /// XOR applied to each quantised activation byte (0x80 turns i8 into u8 for `vpdpbusd`).
    const XOR: u8;
    /// `K` bytes per step of the kernel: the strip and the panels are padded to a multiple
    /// (padding activations are `XOR`, i.e. zero, and padding weights zero).
    const KPAD: usize = 4;
    /// Per-thread set-up before a GEMM's first tile (AMX loads its tile configuration).
    ///
    /// # Safety
    /// CPU features present.
    unsafe fn begin() {}
    /// `nonneg`: [`strip_nonneg`](Self::strip_nonneg) accepted the strip (a kernel may then
    /// take a shorter instruction sequence for the same integers).
    ///
    /// # Safety
    /// As for [`F32Kernel::tile`]; `sw` (and `corr` unless null) hold `stride` values.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        mr: usize,
        groups: usize,
        a: *const u8,
        b: *const i8,
        stride: usize,
        c: &[*mut f32; MAX_MR],
        nvalid: usize,
        accumulate: bool,
        sa: &[f32; MAX_MR],
        sw: *const f32,
        corr: *const i32,
        nonneg: bool,
    );
    /// Whether the first `mr` rows of the strip at `a`, `bytes` each (a multiple of 4), are all
    /// in `0..=127`, passed on to [`tile`](Self::tile) as `nonneg`: a kernel with a faster tile
    /// for such rows says so, the others answer `false`. Rows after a ReLU, most of the network,
    /// pass.
    ///
    /// # Safety
    /// The strip rows valid for `bytes` reads; CPU features present.
    unsafe fn strip_nonneg(_a: *const u8, _mr: usize, _bytes: usize) -> bool {
        false
    }
    /// Copies `n` prequantised bytes of a row into the strip at `dst` and pads it with `XOR`
    /// up to `padded` bytes (bytes after `padded`, up to the next multiple of 64 inside the
    /// strip row, may be overwritten too).
    ///
    /// # Safety
    /// `src` valid for `n` reads, `dst` for `padded.next_multiple_of(64)` writes; CPU features
    /// present.
    unsafe fn load_row(src: *const u8, n: usize, dst: *mut u8, padded: usize) {
        std::ptr::copy_nonoverlapping(src, dst, n);
        std::ptr::write_bytes(dst.add(n), Self::XOR, padded - n);
    }
    /// [`load_row`](Self::load_row) for the rows `0..mr` of a block: row `r` from
    /// `src[r] + k0` into the strip at `dst + r·STRIP_I8` (one call per block, so a kernel can
    /// keep the loop inside its own instruction set).
    ///
    /// # Safety
    /// As for [`load_row`](Self::load_row), for every row.
    unsafe fn load_rows(
        src: &[*const u8; MAX_MR],
        mr: usize,
        k0: usize,
        n: usize,
        dst: *mut u8,
        padded: usize,
    ) {
        for r in 0..mr {
            Self::load_row(src[r].add(k0), n, dst.add(r * STRIP_I8), padded);
        }
    }
    /// `max |x[i]|` over `n` floats.
    ///
    /// # Safety
    /// `x` valid for `n` reads; CPU features present.
    unsafe fn absmax(x: *const f32, n: usize) -> f32;
    /// `dst[i] = (clamp(rne(x[i]·inv), −127, 127) as i8 as u8) ^ XOR`.
    ///
    /// # Safety
    /// `x` valid for `n` reads, `dst` for `n` writes; CPU features present.
    unsafe fn quantize(x: *const f32, n: usize, inv: f32, dst: *mut u8);
    /// [`quantize`](Self::quantize), then `XOR` bytes from `n` up to `padded` (nothing after).
    ///
    /// # Safety
    /// As for `quantize`, with `dst` valid for `padded` writes.
    unsafe fn quantize_padded(x: *const f32, n: usize, inv: f32, dst: *mut u8, padded: usize) {
        Self::quantize(x, n, inv, dst);
        for t in n..padded {
            *dst.add(t) = Self::XOR;
        }
    }
}

/// Where the rows of one GEMM come from and go to, as raw pointers so that threads can share them.
#[derive(Clone, Copy)]
pub(crate) struct Operands<'a> {
    pub x: *const f32,
    pub in_idx: Option<&'a [u32]>,
    pub y: *mut f32,
    /// Floats between consecutive rows of `y` (`>= cout`; `cout` for a dense output). Only
    /// columns `0..cout` of a row are read or written.
    pub ldy: usize,
    pub out_idx: Option<&'a [u32]>,
    pub accumulate: bool,
    /// The rows of `x` already quantised for this int8 kernel (ignored by f32 matrices).
    pub xq: Option<QuantRows>,
}

/// Activation rows quantised once, as [`gemm_i8`] would quantise them: row `i` is `stride`
/// bytes at `q + i·stride` (`stride = ceil(cin/4)·4`, padding bytes equal to the kernel's
/// `XOR`), with scale `sa[i]` (0 for an all-zero row).
#[derive(Clone, Copy)]
pub(crate) struct QuantRows {
    pub q: *const u8,
    pub sa: *const f32,
    pub stride: usize,
}

/// Quantises `rows` rows of `x` (`cin` wide) into `q` (`stride` bytes per row) and `sa`, with
/// exactly the arithmetic of [`gemm_i8`], so the prequantised and on-the-fly paths agree bit
/// for bit.
///
/// # Safety
/// `x` valid for `rows·cin` reads, `q` for `rows·stride` writes (`stride >= ceil(cin/4)·4`),
/// `sa` for `rows`; CPU features present.
pub(crate) unsafe fn quantize_rows<K: I8Kernel>(
    x: *const f32,
    rows: usize,
    cin: usize,
    q: *mut u8,
    stride: usize,
    sa: *mut f32,
) {
    for i in 0..rows {
        let xr = x.add(i * cin);
        let m = K::absmax(xr, cin);
        let (s, inv) = if m > 0.0 && m.is_finite() {
            (m / 127.0, 127.0 / m)
        } else {
            (0.0, 0.0)
        };
        *sa.add(i) = s;
        let dst = q.add(i * stride);
        K::quantize_padded(xr, cin, inv, dst, stride);
    }
}
// SAFETY: the callers split the work so that no two threads write the same output element.
unsafe impl Send for Operands<'_> {}
unsafe impl Sync for Operands<'_> {}

#[repr(C, align(64))]
struct StripI8([u8; MAX_MR * STRIP_I8]);

/// Even split of `k` into chunks of at most `max` (rounded up to `align`): `(count, size)`.
pub(crate) fn chunks(k: usize, max: usize, align: usize) -> (usize, usize) {
    let n = k.div_ceil(max).max(1);
    (n, k.div_ceil(n).div_ceil(align) * align)
}

/// The input and output row pointers of the block of `mr` rows at `i0`, into the first `mr`
/// entries of `xs` and `ys` (arrays the GEMM keeps for all its blocks: returned by value, the
/// two 32-entry arrays cost a `memcpy` per block).
#[inline]
fn row_ptrs(
    ops: &Operands,
    (i0, mr): (usize, usize),
    cin: usize,
    xs: &mut [*const f32; MAX_MR],
    ys: &mut [*mut f32; MAX_MR],
) {
    for r in 0..mr {
        let i = i0 + r;
        let ri = ops.in_idx.map_or(i, |v| v[i] as usize);
        let ro = ops.out_idx.map_or(i, |v| v[i] as usize);
        // SAFETY: indices were validated against the slice lengths by the caller.
        unsafe {
            xs[r] = ops.x.add(ri * cin);
            ys[r] = ops.y.add(ro * ops.ldy);
        }
    }
}

/// f32 GEMM over rows `rows` and weight panels `panels` of a packed `[cin, cout]` matrix.
///
/// # Safety
/// The CPU supports `K`; `packed` is laid out for `K`; `ops` rows are in bounds; no other thread
/// writes the same output elements.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_f32<K: F32Kernel>(
    packed: &[f32],
    cin: usize,
    cout: usize,
    ops: &Operands,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
) {
    let (nch, kcs) = chunks(cin, KC_F32, 1);
    let mut xs = [std::ptr::null::<f32>(); MAX_MR];
    let mut ys = [std::ptr::null_mut::<f32>(); MAX_MR];
    let mut a = [std::ptr::null::<f32>(); MAX_MR];
    let mut cs = [std::ptr::null_mut(); MAX_MR];
    let mut i0 = rows.start;
    while i0 < rows.end {
        let mr = K::MR.min(rows.end - i0);
        row_ptrs(ops, (i0, mr), cin, &mut xs, &mut ys);
        for c in 0..nch {
            let k0 = c * kcs;
            let kc = kcs.min(cin - k0);
            for r in 0..mr {
                a[r] = xs[r].add(k0);
            }
            for pj in panels.clone() {
                let j0 = pj * K::NR;
                let w = K::NR.min(cout - j0);
                let stride = if w <= K::VW { K::VW } else { K::NR };
                let b = packed.as_ptr().add(j0 * cin + k0 * stride);
                for r in 0..mr {
                    cs[r] = ys[r].add(j0);
                }
                K::tile(mr, kc, &a, b, stride, &cs, w, ops.accumulate || c > 0);
            }
        }
        i0 += mr;
    }
}

/// int8 GEMM: like [`gemm_f32`], with each row quantised symmetrically on the fly (its scale
/// `max|x|/127` taken over the whole row) and the packed int8 panels of [`super::pack`].
///
/// # Safety
/// As for [`gemm_f32`]; `sw` holds `npanels·NR` values, `corr` that many per `K` chunk.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_i8<K: I8Kernel>(
    packed: &[i8],
    sw: &[f32],
    corr: &[i32],
    cin: usize,
    cout: usize,
    ops: &Operands,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
) {
    let mut strip = MaybeUninit::<StripI8>::uninit();
    let a = strip.as_mut_ptr() as *mut u8;
    let (nch, kcs) = chunks(cin, KC_I8, I8_CHUNK_ALIGN);
    let kgroups = packed_groups(cin, K::KPAD);
    K::begin();
    let mut xs = [std::ptr::null::<f32>(); MAX_MR];
    let mut ys = [std::ptr::null_mut::<f32>(); MAX_MR];
    let mut cs = [std::ptr::null_mut(); MAX_MR];
    let mut sa = [0f32; MAX_MR];
    let mut inv = [0f32; MAX_MR];
    let mut qrows = [std::ptr::null::<u8>(); MAX_MR];
    let mut i0 = rows.start;
    while i0 < rows.end {
        let mr = K::MR.min(rows.end - i0);
        row_ptrs(ops, (i0, mr), cin, &mut xs, &mut ys);
        match ops.xq {
            Some(xq) => {
                for r in 0..mr {
                    let i = i0 + r;
                    let ri = ops.in_idx.map_or(i, |v| v[i] as usize);
                    sa[r] = *xq.sa.add(ri);
                    qrows[r] = xq.q.add(ri * xq.stride);
                }
            }
            None => {
                for r in 0..mr {
                    let m = K::absmax(xs[r], cin);
                    (sa[r], inv[r]) = if m > 0.0 && m.is_finite() {
                        (m / 127.0, 127.0 / m)
                    } else {
                        (0.0, 0.0)
                    };
                }
            }
        }
        for c in 0..nch {
            let k0 = c * kcs;
            let kc = kcs.min(cin - k0);
            let kc4 = kc.div_ceil(4) * 4;
            let kcp = kc.div_ceil(K::KPAD) * K::KPAD;
            if ops.xq.is_some() {
                K::load_rows(&qrows, mr, k0, kc4, a, kcp);
            } else {
                for r in 0..mr {
                    let dst = a.add(r * STRIP_I8);
                    K::quantize_padded(xs[r].add(k0), kc, inv[r], dst, kcp);
                }
            }
            let nonneg = K::strip_nonneg(a, mr, kcp);
            for pj in panels.clone() {
                let j0 = pj * K::NR;
                let w = K::NR.min(cout - j0);
                let stride = if w <= K::VW { K::VW } else { K::NR };
                let b = packed.as_ptr().add(j0 * kgroups * 4 + k0 * stride);
                for r in 0..mr {
                    cs[r] = ys[r].add(j0);
                }
                let cr = if K::XOR != 0 {
                    corr.as_ptr().add(c * sw.len() + j0)
                } else {
                    std::ptr::null()
                };
                K::tile(
                    mr,
                    kcp / 4,
                    a,
                    b,
                    stride,
                    &cs,
                    w,
                    ops.accumulate || c > 0,
                    &sa,
                    sw.as_ptr().add(j0),
                    cr,
                    nonneg,
                );
            }
        }
        i0 += mr;
    }
}
