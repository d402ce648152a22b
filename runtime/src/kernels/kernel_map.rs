//! The grid search of the kernel maps (family `kernel_map`): for each voxel and searched
//! offset, the neighbour's row from a dense cell lookup, AVX-512 (a gather per offset, hits
//! compress-stored) or portable.

use super::Simd;

/// [`search_on`] at [`Simd::active`].
///
/// # Safety
/// As [`search_on`].
pub unsafe fn search(
    cell: &[u32],
    rows: std::ops::Range<usize>,
    cells: &[u32],
    off: &[i64],
    cur: &mut [usize],
    inp: *mut u32,
    out: *mut u32,
) {
    search_on(Simd::active(), cell, rows, cells, off, cur, inp, out)
}

/// The body that runs [`search`] at level `simd`.
pub(crate) fn path(simd: Simd) -> &'static str {
    super::rows::avx512_or_portable(simd)
}

/// [`search`] at level `simd` (AVX-512 or portable); panics if the CPU lacks it. The
/// voxel-major grid search of rows `rows`: for each voxel and searched offset, the
/// neighbour's row is written at the offset's cursor, which advances only on a hit.
///
/// # Safety
/// `inp`/`out` have room at every cursor for one pair per row of `rows`, and every
/// `cell + off` indexes `cells`.
#[allow(clippy::too_many_arguments)]
pub unsafe fn search_on(
    simd: Simd,
    cell: &[u32],
    rows: std::ops::Range<usize>,
    cells: &[u32],
    off: &[i64],
    cur: &mut [usize],
    inp: *mut u32,
    out: *mut u32,
) {
    simd.check();
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))] // set by the x86 bodies only
    let mut first = rows.start;
    #[cfg(target_arch = "x86_64")]
    {
        if simd == Simd::Avx512 {
            first = x86::search_avx512(cell, rows.clone(), cells, off, cur, inp, out);
        }
    }
    for (i, &c) in cell.iter().enumerate().take(rows.end).skip(first) {
        for (&o, at) in off.iter().zip(cur.iter_mut()) {
            let j = cells[(c as i64 + o) as usize];
            *inp.add(*at) = j.wrapping_sub(1);
            *out.add(*at) = i as u32;
            *at += (j != 0) as usize;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// `search` on AVX-512, 16 voxels at a time: one gather per offset, the hits
    /// compress-stored at the offset's cursor. Returns the first row it did not handle (the
    /// caller does the last < 16).
    ///
    /// # Safety
    /// As `search`, and the CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn search_avx512(
        cell: &[u32],
        rows: std::ops::Range<usize>,
        cells: &[u32],
        off: &[i64],
        cur: &mut [usize],
        inp: *mut u32,
        out: *mut u32,
    ) -> usize {
        if cells.len() > i32::MAX as usize {
            return rows.start;
        }
        let one = _mm512_set1_epi32(1);
        let lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let base = cells.as_ptr() as *const i32;
        let mut i0 = rows.start;
        while i0 + 16 <= rows.end {
            let c = _mm512_loadu_si512(cell.as_ptr().add(i0) as *const _);
            let ids = _mm512_add_epi32(_mm512_set1_epi32(i0 as i32), lanes);
            for (&o, at) in off.iter().zip(cur.iter_mut()) {
                let idx = _mm512_add_epi32(c, _mm512_set1_epi32(o as i32));
                let j = _mm512_i32gather_epi32::<4>(idx, base);
                let hit = _mm512_test_epi32_mask(j, j);
                _mm512_mask_compressstoreu_epi32(
                    inp.add(*at) as *mut _,
                    hit,
                    _mm512_sub_epi32(j, one),
                );
                _mm512_mask_compressstoreu_epi32(out.add(*at) as *mut _, hit, ids);
                *at += hit.count_ones() as usize;
            }
            i0 += 16;
        }
        i0
    }
}
