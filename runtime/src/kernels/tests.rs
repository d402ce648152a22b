//! Every SIMD kernel against the portable one and against a naive reference, on odd and typical
//! sizes, dense and gathered, single- and multi-threaded. Paths this CPU lacks are skipped.

#![allow(clippy::needless_range_loop)]

use super::*;

/// Deterministic pseudo-random numbers in [-1, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
    fn idx(&mut self, n: usize, below: usize) -> Vec<u32> {
        (0..n)
            .map(|_| ((self.next() * 0.5 + 0.5) * below as f32) as u32 % below as u32)
            .collect()
    }
}

fn paths() -> Vec<Path> {
    Path::ALL
        .iter()
        .copied()
        .filter(|p| {
            let ok = p.supported();
            if !ok {
                eprintln!(
                    "skipped: kernel path {} not supported by this CPU",
                    p.name()
                );
            }
            ok
        })
        .collect()
}

/// Naive `y (+)= x·w`, plus `Σ |x||w|` per output (the scale of the rounding error).
fn reference(x: &[f32], w: &[f32], rows: usize, cin: usize, cout: usize) -> (Vec<f32>, Vec<f32>) {
    let mut y = vec![0f32; rows * cout];
    portable::gemm_f32(rows, cout, cin, x, cin, w, cout, &mut y, cout, false);
    let xa: Vec<f32> = x.iter().map(|v| v.abs()).collect();
    let wa: Vec<f32> = w.iter().map(|v| v.abs()).collect();
    let mut mag = vec![0f32; rows * cout];
    portable::gemm_f32(rows, cout, cin, &xa, cin, &wa, cout, &mut mag, cout, false);
    (y, mag)
}

fn assert_close(got: &[f32], want: &[f32], mag: &[f32], rel: f32, what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, ((&g, &w), &m)) in got.iter().zip(want).zip(mag).enumerate() {
        let tol = rel * (m + 1e-6);
        assert!(
            (g - w).abs() <= tol,
            "{what}: element {i}: got {g}, want {w} (tol {tol})"
        );
    }
}

/// Odd and typical `(rows, cin, cout)`, including `K` above one chunk.
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (3, 3, 13),
    (13, 27, 32),
    (12, 16, 16),
    (37, 300, 259),
    (25, 515, 33),
    (7, 259, 1),
    (100, 16, 17),
    (29, 1030, 40),
    (61, 64, 64),
    (5, 3, 300),
    (19, 2100, 9),
];

#[test]
fn kernels_f32_every_path_matches_reference() {
    let mut rng = Rng(0x9E3779B97F4A7C15);
    for &(rows, cin, cout) in SHAPES {
        let x = rng.vec(rows * cin);
        let w = rng.vec(cin * cout);
        let (want, mag) = reference(&x, &w, rows, cin, cout);
        let mut portable_out = Vec::new();
        for p in paths() {
            let m = PackedMatrix::from_f32_on(p, cin, cout, &w);
            assert_eq!(m.path(), p);
            let mut y = vec![f32::NAN; rows * cout + 3];
            m.matmul_with(None, &x, rows, &mut y, false);
            assert!(
                y[rows * cout..].iter().all(|v| v.is_nan()),
                "wrote past the output"
            );
            let what = format!("{} {rows}x{cin}x{cout}", p.name());
            assert_close(&y[..rows * cout], &want, &mag, 1e-5, &what);
            // accumulate adds onto what is there
            let base = rng.vec(rows * cout);
            let mut ya = base.clone();
            m.matmul_with(None, &x, rows, &mut ya, true);
            let wa: Vec<f32> = want.iter().zip(&base).map(|(a, b)| a + b).collect();
            let ma: Vec<f32> = mag.iter().zip(&base).map(|(a, b)| a + b.abs()).collect();
            assert_close(&ya, &wa, &ma, 1e-5, &format!("{what} accumulate"));
            if p == Path::Portable {
                portable_out = y[..rows * cout].to_vec();
            } else {
                assert_close(
                    &y[..rows * cout],
                    &portable_out,
                    &mag,
                    1e-5,
                    &format!("{what} vs portable"),
                );
            }
        }
    }
}

/// Reference sparse step: gather, naive GEMM, scatter-add.
fn reference_gather_scatter(
    x: &[f32],
    w: &[f32],
    cin: usize,
    cout: usize,
    in_idx: &[u32],
    out_idx: &[u32],
    y: &mut [f32],
) {
    let n = in_idx.len();
    let mut a = vec![0f32; n * cin];
    for (row, &i) in a.chunks_exact_mut(cin).zip(in_idx) {
        row.copy_from_slice(&x[i as usize * cin..(i as usize + 1) * cin]);
    }
    let mut c = vec![0f32; n * cout];
    portable::gemm_f32(n, cout, cin, &a, cin, w, cout, &mut c, cout, false);
    for (row, &o) in c.chunks_exact(cout).zip(out_idx) {
        for (yv, cv) in y[o as usize * cout..(o as usize + 1) * cout]
            .iter_mut()
            .zip(row)
        {
            *yv += cv;
        }
    }
}

#[test]
fn kernels_gather_scatter_every_path_matches_reference() {
    let mut rng = Rng(12345);
    let pool = ThreadPool::new(2);
    for &(n, cin, cout, nin, nout) in &[
        (1usize, 3usize, 13usize, 5usize, 4usize),
        (200, 27, 32, 300, 250),
        (777, 32, 64, 900, 800),
        (301, 259, 259, 400, 350),
        (2500, 64, 40, 3000, 2600),
    ] {
        let x = rng.vec(nin * cin);
        let w = rng.vec(cin * cout);
        let in_idx = rng.idx(n, nin);
        // random outputs (with repeats) and strictly increasing outputs (a real kernel map)
        let rand_out = rng.idx(n, nout);
        let mut inc_out: Vec<u32> = (0..nout as u32).filter(|i| i % 3 != 1).collect();
        inc_out.truncate(n);
        let in_inc = &in_idx[..inc_out.len()];
        let y0 = rng.vec(nout * cout);
        for (ii, oo) in [(&in_idx[..], &rand_out[..]), (in_inc, &inc_out[..])] {
            let mut want = y0.clone();
            reference_gather_scatter(&x, &w, cin, cout, ii, oo, &mut want);
            // error scale: |y0| plus Σ|x||w| of every pair added in
            let mut mag: Vec<f32> = y0.iter().map(|v| v.abs()).collect();
            let xa: Vec<f32> = x.iter().map(|v| v.abs()).collect();
            let wa: Vec<f32> = w.iter().map(|v| v.abs()).collect();
            reference_gather_scatter(&xa, &wa, cin, cout, ii, oo, &mut mag);
            for p in paths() {
                let m = PackedMatrix::from_f32_on(p, cin, cout, &w);
                let what = format!("{} gather {n}x{cin}x{cout}", p.name());
                let mut y = y0.clone();
                m.gather_matmul_scatter_add(&x, ii, oo, &mut y, &mut []);
                assert_close(&y, &want, &mag, 1e-5, &what);
                let mut yp = y0.clone();
                m.gather_matmul_scatter_add_with(Some(&pool), &x, ii, oo, &mut yp);
                assert_eq!(y, yp, "{what}: threaded differs from single-threaded");
            }
        }
        // gather into a dense output
        for p in paths() {
            let m = PackedMatrix::from_f32_on(p, cin, cout, &w);
            let mut dense = vec![0f32; n * cin];
            for (row, &i) in dense.chunks_exact_mut(cin).zip(&in_idx) {
                row.copy_from_slice(&x[i as usize * cin..(i as usize + 1) * cin]);
            }
            let mut want = vec![0f32; n * cout];
            m.matmul_with(None, &dense, n, &mut want, false);
            let mut y = vec![0f32; n * cout];
            m.gather_matmul(&x, &in_idx, &mut y, false);
            assert_eq!(y, want, "{} gather_matmul", p.name());
        }
    }
}

#[test]
fn kernels_threaded_matmul_is_bit_identical() {
    let mut rng = Rng(777);
    let pools = [ThreadPool::new(2), ThreadPool::new(3)];
    for &(rows, cin, cout) in &[
        (2000usize, 288usize, 64usize),
        (1024, 515, 256),
        (999, 259, 259),
        (5000, 27, 32),
    ] {
        let x = rng.vec(rows * cin);
        let w = rng.vec(cin * cout);
        let q: Vec<i8> = w.iter().map(|v| (v * 127.0).round() as i8).collect();
        let s = vec![1.0 / 127.0; cout];
        for p in paths() {
            for m in [
                PackedMatrix::from_f32_on(p, cin, cout, &w),
                PackedMatrix::from_i8_on(p, cin, cout, &q, &s),
            ] {
                let mut y1 = vec![0f32; rows * cout];
                m.matmul_with(None, &x, rows, &mut y1, false);
                for pool in &pools {
                    let mut y2 = vec![0f32; rows * cout];
                    m.matmul_with(Some(pool), &x, rows, &mut y2, false);
                    assert_eq!(
                        y1,
                        y2,
                        "{} {rows}x{cin}x{cout} on {} threads",
                        m.kernel_name(),
                        pool.threads()
                    );
                }
                // the global-pool entry point as well
                let mut y3 = vec![0f32; rows * cout];
                m.matmul(&x, rows, &mut y3, false);
                assert_eq!(y1, y3, "{} via matmul()", m.kernel_name());
            }
        }
    }
}

/// int8 reference: quantise rows like the kernels, integer dot, scales.
fn reference_i8(x: &[f32], q: &[i8], s: &[f32], rows: usize, cin: usize, cout: usize) -> Vec<f32> {
    let mut y = vec![0f32; rows * cout];
    for r in 0..rows {
        let xr = &x[r * cin..(r + 1) * cin];
        let m = xr.iter().fold(0f32, |a, v| a.max(v.abs()));
        let (sa, inv) = if m > 0.0 {
            (m / 127.0, 127.0 / m)
        } else {
            (0.0, 0.0)
        };
        let a: Vec<i32> = xr
            .iter()
            .map(|&v| (v * inv).clamp(-127.0, 127.0).round_ties_even() as i32)
            .collect();
        for o in 0..cout {
            let d: i32 = (0..cin).map(|k| a[k] * q[k * cout + o] as i32).sum();
            y[r * cout + o] = d as f32 * (sa * s[o]);
        }
    }
    y
}

#[test]
fn kernels_int8_every_path_matches_reference_and_f32_within_bound() {
    let mut rng = Rng(4242);
    for &(rows, cin, cout) in SHAPES {
        let x = rng.vec(rows * cin);
        // weights with per-channel scales, including the extreme code -128
        let s: Vec<f32> = (0..cout).map(|o| 0.01 + 0.001 * (o % 7) as f32).collect();
        let mut q: Vec<i8> = (0..cin * cout)
            .map(|_| (rng.next() * 127.0).round() as i8)
            .collect();
        q[0] = -128;
        let want = reference_i8(&x, &q, &s, rows, cin, cout);
        let wf: Vec<f32> = q
            .iter()
            .enumerate()
            .map(|(i, &v)| v as f32 * s[i % cout])
            .collect();
        let (yf, _) = reference(&x, &wf, rows, cin, cout);
        let mut portable_out = Vec::new();
        for p in paths() {
            let m = PackedMatrix::from_i8_on(p, cin, cout, &q, &s);
            assert!(m.is_quantized());
            let what = format!("{} {rows}x{cin}x{cout}", m.kernel_name());
            let mut y = vec![0f32; rows * cout];
            m.matmul_with(None, &x, rows, &mut y, false);
            // same integers and the same final multiply on every path: the same bits
            if p == Path::Portable {
                if cin <= driver::KC_I8 {
                    assert_eq!(y, want, "{what}: int8 result differs from the reference");
                } else {
                    // K in two chunks: the two partial products are rounded separately
                    let mag: Vec<f32> = want.iter().map(|v| v.abs() + 1e-3).collect();
                    assert_close(&y, &want, &mag, 1e-5, &what);
                }
                portable_out = y.clone();
            } else {
                assert_eq!(
                    y, portable_out,
                    "{what}: int8 result differs from the portable path"
                );
            }
            // accumulate
            let mut ya = vec![1.0f32; rows * cout];
            m.matmul_with(None, &x, rows, &mut ya, true);
            for (a, b) in ya.iter().zip(&y) {
                // one K chunk: y + v exactly; two chunks: (y + v0) + v1
                let tol = if cin <= driver::KC_I8 {
                    0.0
                } else {
                    1e-5 * (1.0 + b.abs())
                };
                assert!(
                    (*a - (1.0 + b)).abs() <= tol,
                    "{what}: accumulate {a} vs {}",
                    1.0 + b
                );
            }
            // against f32 with the dequantised weights: activation rounding bound
            for r in 0..rows {
                let sa = int8::row_scale(&x[r * cin..(r + 1) * cin]);
                for o in 0..cout {
                    let bound: f32 =
                        (0..cin).map(|k| wf[k * cout + o].abs()).sum::<f32>() * sa * 0.5;
                    let e = (y[r * cout + o] - yf[r * cout + o]).abs();
                    assert!(
                        e <= bound * 1.0001 + 1e-5,
                        "{what}: error {e} above bound {bound}"
                    );
                }
            }
        }
    }
}

/// Rows after a ReLU (every activation in 0..=127) take the AVX2 kernel's tile without
/// `psignb`; a single negative value anywhere in a block, the strip's tail included, must send
/// it back to the signed tile. Both give the reference's integers, and the extreme products
/// (127 · −128 and 127 · 127 in every pair, the `pmaddubsw` saturation bound) stay exact.
#[test]
fn kernels_int8_nonnegative_rows_and_worst_case_are_exact() {
    let mut rng = Rng(77);
    let check =
        |x: &[f32], q: &[i8], s: &[f32], rows: usize, cin: usize, cout: usize, what: &str| {
            let want = reference_i8(x, q, s, rows, cin, cout);
            for p in paths() {
                let m = PackedMatrix::from_i8_on(p, cin, cout, q, s);
                let mut y = vec![0f32; rows * cout];
                m.matmul_with(None, x, rows, &mut y, false);
                assert_eq!(y, want, "{} {what} {rows}x{cin}x{cout}", m.kernel_name());
            }
        };
    for &(rows, cin, cout) in SHAPES {
        if cin > driver::KC_I8 {
            continue; // two K chunks round twice: covered against portable above
        }
        let s: Vec<f32> = (0..cout).map(|o| 0.01 + 0.001 * (o % 5) as f32).collect();
        let q: Vec<i8> = (0..cin * cout)
            .map(|_| (rng.next() * 128.0).floor().clamp(-128.0, 127.0) as i8)
            .collect();
        let relu: Vec<f32> = rng.vec(rows * cin).iter().map(|v| v.max(0.0)).collect();
        check(&relu, &q, &s, rows, cin, cout, "relu rows");
        // one negative value in the last column of the middle row: that block is signed
        let mut mixed = relu.clone();
        mixed[(rows / 2) * cin + cin - 1] = -0.5;
        check(&mixed, &q, &s, rows, cin, cout, "one negative");
        // every activation quantises to 127 (or −127), every weight is −128 or 127
        let wq: Vec<i8> = (0..cin * cout)
            .map(|i| {
                if (i / cout + i % cout) % 2 == 0 {
                    -128
                } else {
                    127
                }
            })
            .collect();
        let ones = vec![1.0f32; rows * cin];
        check(&ones, &wq, &s, rows, cin, cout, "worst case");
        let minus: Vec<f32> = ones.iter().map(|v| -v).collect();
        check(&minus, &wq, &s, rows, cin, cout, "worst case, negative");
    }
}

#[test]
fn kernels_int8_gather_scatter_matches_dense() {
    let mut rng = Rng(99);
    let (n, cin, cout, nin, nout) = (500usize, 32usize, 48usize, 600usize, 550usize);
    let x = rng.vec(nin * cin);
    let q: Vec<i8> = (0..cin * cout)
        .map(|_| (rng.next() * 127.0) as i8)
        .collect();
    let s = vec![0.02f32; cout];
    let in_idx = rng.idx(n, nin);
    let out_idx = rng.idx(n, nout);
    let pool = ThreadPool::new(2);
    for p in paths() {
        let m = PackedMatrix::from_i8_on(p, cin, cout, &q, &s);
        let mut dense = vec![0f32; n * cin];
        for (row, &i) in dense.chunks_exact_mut(cin).zip(&in_idx) {
            row.copy_from_slice(&x[i as usize * cin..(i as usize + 1) * cin]);
        }
        let mut c = vec![0f32; n * cout];
        m.matmul_with(None, &dense, n, &mut c, false);
        let mut want = vec![0.5f32; nout * cout];
        for (row, &o) in c.chunks_exact(cout).zip(&out_idx) {
            for (yv, cv) in want[o as usize * cout..(o as usize + 1) * cout]
                .iter_mut()
                .zip(row)
            {
                *yv += cv;
            }
        }
        let mut y = vec![0.5f32; nout * cout];
        m.gather_matmul_scatter_add(&x, &in_idx, &out_idx, &mut y, &mut []);
        assert_eq!(y, want, "{}", m.kernel_name());
        let mut yp = vec![0.5f32; nout * cout];
        m.gather_matmul_scatter_add_with(Some(&pool), &x, &in_idx, &out_idx, &mut yp);
        assert_eq!(yp, want, "{} threaded", m.kernel_name());
    }
}

#[test]
fn kernels_edge_cases() {
    for p in paths() {
        // zero rows, zero cin (y = 0), an all-zero int8 row
        let m = PackedMatrix::from_f32_on(p, 0, 5, &[]);
        let mut y = vec![3.0f32; 10];
        m.matmul_with(None, &[], 2, &mut y, false);
        assert_eq!(y, vec![0.0; 10]);
        let m = PackedMatrix::from_i8_on(p, 4, 3, &[1; 12], &[1.0; 3]);
        let mut y = vec![3.0f32; 6];
        m.matmul_with(None, &[0.0; 8], 2, &mut y, false);
        assert_eq!(y, vec![0.0; 6]);
        m.matmul_with(None, &[], 0, &mut [], false);
        m.gather_matmul_scatter_add(&[], &[], &[], &mut [], &mut []);
    }
}

#[test]
#[should_panic(expected = "in_idx holds row 7")]
fn kernels_reject_out_of_range_index() {
    let m = PackedMatrix::from_f32(2, 2, &[1.0; 4]);
    let mut y = vec![0f32; 4];
    m.gather_matmul_scatter_add(&[0.0; 4], &[7], &[0], &mut y, &mut []);
}

#[test]
fn kernels_path_names_and_override_parse() {
    assert_eq!(Path::parse("AVX2"), Some(Path::Avx2));
    assert_eq!(Path::parse("avx512"), Some(Path::Avx512));
    assert_eq!(Path::parse("amx"), Some(Path::Amx));
    assert_eq!(Path::parse("avx-vnni"), Some(Path::AvxVnni));
    assert_eq!(Path::parse("portable"), Some(Path::Portable));
    assert_eq!(Path::parse("neon"), Some(Path::Neon));
    assert_eq!(Path::parse("NEON"), Some(Path::Neon));
    assert_eq!(Path::parse("sve"), None);
    assert!(!Path::Neon.supported() || cfg!(target_arch = "aarch64"));
    assert!(Path::best().supported());
    assert!(default_path().supported());
    let name = active_path();
    assert!(
        [
            "avx512-amx",
            "avx512-vnni",
            "avx512",
            "avx2-vnni",
            "avx2-fma",
            "neon-i8mm",
            "neon-dotprod",
            "neon",
            "portable"
        ]
        .contains(&name),
        "{name}"
    );
    eprintln!("active kernel path: {name}");
    assert_eq!(gemm_flops(2, 3, 4), 48);
    let m = PackedMatrix::from_f32(3, 4, &[0.0; 12]);
    assert_eq!(m.flops(2), 48);
    assert_eq!(m.scratch_len(100), 0);
}

/// int8 against f32 on a backbone-like layer: prints the relative RMS error against the f32
/// weights (weight + activation quantisation) and against the dequantised weights (activation
/// quantisation only). Run with `--nocapture` to see the figures.
#[test]
fn kernels_int8_error_vs_f32_report() {
    let mut rng = Rng(2024);
    for &(rows, cin, cout, relu) in &[
        (2000usize, 288usize, 64usize, true),
        (1000, 27, 32, false),
        (500, 515, 256, true),
    ] {
        let mut x = rng.vec(rows * cin);
        if relu {
            x.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        let w: Vec<f32> = (0..cin * cout)
            .map(|_| rng.next() + rng.next() + rng.next())
            .collect();
        let mut s = vec![0f32; cout];
        for (i, v) in w.iter().enumerate() {
            s[i % cout] = s[i % cout].max(v.abs() / 127.0);
        }
        let q: Vec<i8> = w
            .iter()
            .enumerate()
            .map(|(i, v)| (v / s[i % cout]).round() as i8)
            .collect();
        let wd: Vec<f32> = q
            .iter()
            .enumerate()
            .map(|(i, &v)| v as f32 * s[i % cout])
            .collect();
        let p = Path::best();
        let (mut yf, mut yd, mut yq) = (
            vec![0f32; rows * cout],
            vec![0f32; rows * cout],
            vec![0f32; rows * cout],
        );
        PackedMatrix::from_f32_on(p, cin, cout, &w).matmul_with(None, &x, rows, &mut yf, false);
        PackedMatrix::from_f32_on(p, cin, cout, &wd).matmul_with(None, &x, rows, &mut yd, false);
        PackedMatrix::from_i8_on(p, cin, cout, &q, &s).matmul_with(None, &x, rows, &mut yq, false);
        let rms = |a: &[f32], b: &[f32]| {
            let e: f64 = a.iter().zip(b).map(|(u, v)| ((u - v) as f64).powi(2)).sum();
            let n: f64 = b.iter().map(|v| (*v as f64).powi(2)).sum();
            (e / n).sqrt()
        };
        let (total, act) = (rms(&yq, &yf), rms(&yq, &yd));
        eprintln!(
            "int8 vs f32 {rows}x{cin}x{cout}{}: relative RMS error {:.2e} (vs dequantised weights {:.2e})",
            if relu { " (ReLU inputs)" } else { "" },
            total,
            act
        );
        assert!(
            total < 0.02 && act < 0.02,
            "int8 error too large: {total} / {act}"
        );
    }
}

/// Rows quantised once (split over the global pool when large) and read by the `_quantized`
/// products give the same bits as quantising on the fly, on every int8 path, odd sizes too.
#[test]
fn kernels_prequantised_rows_are_bit_identical() {
    for path in paths() {
        for (rows, cin, cout) in [(5003usize, 101usize, 37usize), (7, 3, 5), (300, 2049, 17)] {
            let x: Vec<f32> = (0..rows * cin)
                .map(|i| ((i * 7919 % 1013) as f32 - 506.0) / 97.0)
                .collect();
            let q: Vec<i8> = (0..cin * cout)
                .map(|i| ((i * 31 % 255) as i32 - 127) as i8)
                .collect();
            let s: Vec<f32> = (0..cout).map(|o| 0.001 + o as f32 * 1e-4).collect();
            let m = PackedMatrix::from_i8_on(path, cin, cout, &q, &s);
            let mut buf = QuantBuf::new(rows, cin);
            assert!(m.quantize_input(&x, rows, &mut buf));
            let (mut a, mut b) = (vec![0f32; rows * cout], vec![0f32; rows * cout]);
            m.matmul(&x, rows, &mut a, false);
            m.matmul_quantized(&x, &buf, rows, &mut b, false);
            assert_eq!(a, b, "{path:?} {rows}x{cin}x{cout}");
            let idx: Vec<u32> = (0..rows as u32).rev().step_by(3).collect();
            let out: Vec<u32> = (0..idx.len() as u32).collect();
            let (mut c, mut d) = (vec![0f32; rows * cout], vec![0f32; rows * cout]);
            m.gather_matmul_scatter_add(&x, &idx, &out, &mut c, &mut []);
            m.gather_matmul_scatter_add_quantized(&x, &buf, &idx, &out, &mut d);
            assert_eq!(c, d, "{path:?} gather {rows}x{cin}x{cout}");
        }
    }
}

/// Output rows `ldy > cout` apart (the decoder writes its transposed convolution into the first
/// columns of the concatenation): on every path, f32 and int8 (prequantised or not), dense and
/// scattered, one thread or two, columns `0..cout` get the dense result's bits, every other
/// float (the gaps and past the last row) keeps its value, and the paths agree with the
/// portable one (int8: bit for bit).
#[test]
fn kernels_strided_output_matches_dense_and_portable() {
    let mut rng = Rng(0x5EED);
    let pool = ThreadPool::new(2);
    const MARK: u32 = 0x7FC0_1234;
    let marked = |n: usize| vec![f32::from_bits(MARK); n];
    for &(rows, cin, cout) in &[
        (1usize, 1usize, 1usize),
        (13, 27, 32),
        (37, 300, 259),
        (61, 64, 96),
        (7, 259, 1),
        (100, 16, 17),
        (33, 3, 45),
        (2600, 64, 96),
    ] {
        let x = rng.vec(rows * cin);
        let w = rng.vec(cin * cout);
        let q: Vec<i8> = w.iter().map(|v| (v * 127.0).round() as i8).collect();
        let s: Vec<f32> = (0..cout).map(|o| 0.01 + 0.001 * (o % 5) as f32).collect();
        // repeated outputs, and strictly increasing ones (split by rows on the pool)
        let nout = rows + 5;
        let in_idx = rng.idx(rows, rows);
        let rep_out = rng.idx(rows, nout);
        let inc_out: Vec<u32> = (0..rows as u32).map(|i| i + (i % 3 == 0) as u32).collect();
        let inc_out: Vec<u32> = inc_out
            .iter()
            .scan(0u32, |last, &o| {
                *last = (*last + 1).max(o);
                Some(*last - 1)
            })
            .collect();
        for ldy in [cout + 1, cout + 7, cout + 33] {
            let mut portable: Vec<Vec<f32>> = Vec::new();
            for p in paths() {
                let mats = [
                    PackedMatrix::from_f32_on(p, cin, cout, &w),
                    PackedMatrix::from_i8_on(p, cin, cout, &q, &s),
                ];
                let mut got_all: Vec<Vec<f32>> = Vec::new();
                for m in &mats {
                    let what = format!("{} {rows}x{cin}x{cout} ldy {ldy}", m.kernel_name());
                    let mut xq = QuantBuf::new(rows, cin);
                    let empty = QuantBuf::new(0, 0);
                    m.quantize_input(&x, rows, &mut xq);
                    let check = |got: &[f32], dense: &[f32], n: usize, what: &str| {
                        for (k, g) in got.iter().enumerate() {
                            let (r, j) = (k / ldy, k % ldy);
                            let want = if r < n && j < cout {
                                dense[r * cout + j].to_bits()
                            } else {
                                MARK
                            };
                            assert_eq!(g.to_bits(), want, "{what}: row {r} column {j}");
                        }
                    };
                    for xqb in [&xq, &empty] {
                        for (pl, acc) in [(None, false), (Some(&pool), false), (None, true)] {
                            let init = |n: usize| {
                                let mut d = vec![0.25f32; n * cout];
                                let mut st = marked((n - 1) * ldy + cout + 9);
                                if acc {
                                    for r in 0..n {
                                        for j in 0..cout {
                                            d[r * cout + j] = (r * 7 + j) as f32 * 0.01;
                                            st[r * ldy + j] = d[r * cout + j];
                                        }
                                    }
                                } else {
                                    for r in 0..n {
                                        st[r * ldy..r * ldy + cout].fill(0.25);
                                    }
                                }
                                (d, st)
                            };
                            let (mut d, mut st) = init(rows);
                            m.matmul_quantized_with(pl, &x, xqb, rows, &mut d, acc);
                            m.matmul_quantized_strided_with(pl, &x, xqb, rows, &mut st, ldy, acc);
                            check(&st, &d, rows, &format!("{what} dense acc {acc}"));
                            if !acc && pl.is_none() && std::ptr::eq(xqb, &xq) {
                                got_all.push(d.clone());
                            }
                            for oo in [&rep_out, &inc_out] {
                                let n = *oo.iter().max().unwrap() as usize + 1;
                                let (mut d, mut st) = init(n);
                                m.gather_matmul_scatter_add_quantized_with(
                                    pl, &x, xqb, &in_idx, oo, &mut d,
                                );
                                m.gather_matmul_scatter_add_quantized_strided_with(
                                    pl, &x, xqb, &in_idx, oo, &mut st, ldy,
                                );
                                check(&st, &d, n, &format!("{what} scatter"));
                            }
                        }
                    }
                }
                // against the portable path: f32 close, int8 the same bits
                if p == Path::Portable {
                    portable = got_all;
                } else {
                    let (_, mag) = reference(&x, &w, rows, cin, cout);
                    let what = format!("{} {rows}x{cin}x{cout} ldy {ldy}", p.name());
                    assert_close(&got_all[0], &portable[0], &mag, 1e-5, &what);
                    assert_eq!(got_all[1], portable[1], "{what} int8 vs portable");
                }
            }
        }
    }
}

#[test]
#[should_panic(expected = "out_idx holds row 2")]
fn kernels_strided_output_rejects_rows_past_the_buffer() {
    let m = PackedMatrix::from_f32(2, 3, &[1.0; 6]);
    // rows 5 apart: 2 rows need 5 + 3 floats
    let mut y = vec![0f32; 12];
    let xq = QuantBuf::new(0, 0);
    m.gather_matmul_scatter_add_quantized_strided_with(
        None,
        &[0.0; 4],
        &xq,
        &[0, 1],
        &[1, 2],
        &mut y,
        5,
    );
}

/// The AVX2 quantiser against the scalar definition: ties to even, clamping, every tail length.
#[cfg(target_arch = "x86_64")]
#[test]
fn kernels_avx2_quantize_matches_scalar() {
    use driver::I8Kernel;
    if !Path::Avx2.supported() {
        eprintln!("skipped: no AVX2");
        return;
    }
    let mut rng = Rng(5);
    for n in 0..100 {
        // halves (ties), values past the clamp and ordinary ones
        let x: Vec<f32> = (0..n)
            .map(|i| match i % 3 {
                0 => (i as f32 - 50.0) + 0.5,
                1 => rng.next() * 300.0,
                _ => rng.next() * 127.0,
            })
            .collect();
        for xor in [0u8, 0x80] {
            let mut want = vec![0u8; n];
            int8::quantize(&x, 1.0, xor, &mut want);
            let mut got = vec![7u8; n + 1];
            // SAFETY: AVX2 checked above; `x` and `got` hold `n` values.
            unsafe {
                if xor == 0 {
                    avx2::Avx2I8::quantize(x.as_ptr(), n, 1.0, got.as_mut_ptr());
                } else {
                    avx2::AvxVnniI8::quantize(x.as_ptr(), n, 1.0, got.as_mut_ptr());
                }
            }
            assert_eq!(&got[..n], &want[..], "n = {n}, xor = {xor:#x}");
            assert_eq!(got[n], 7, "n = {n}: wrote past the end");
        }
    }
}
