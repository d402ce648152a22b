//! Decoder-concatenation probe: thread CPU time of one decoder level's transposed convolution
//! plus the concatenation with its skip, done two ways in the same process, interleaved
//! (ABBA) so that the host's slow stretches hit both alike:
//! - `copy`:   `forward_transposed` into its own buffer, then both parts copied into `cat`
//!   (64-byte AVX-512 moves, as the backbone did before `forward_transposed_concat`);
//! - `direct`: `forward_transposed_concat`, the convolution writing into `cat` itself and each
//!   row range copying its skip.
//!
//! `concatprobe [REPS]` on a sparse synthetic surface (level 0 of about 7.4k voxels, about as
//! many coarse rows per fine row as the GraspNet example frame), for the edge (96 + 16) and
//! paper (192 + 32) widths, f32 and int8; prints min and median per way and checks the bits
//! agree. Between repetitions a 64 MB buffer is written (not timed) so that `cat` and the
//! convolution's output start out of cache, as in a frame (`NOFLUSH=1`: not, all in cache).
use econgrasp_runtime::cpu_time::thread_ns;
use econgrasp_runtime::kernel_map::CoordHierarchy;
use econgrasp_runtime::kernels::{set_threads, QuantBuf, Weights};
use econgrasp_runtime::model_format::{LayerKind, LayerSpec};
use econgrasp_runtime::sparse_conv::SparseConv;

fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

/// The backbone's former concatenation: `cat[r] = [a[r], b[r]]` in 64-byte moves.
fn concat(cat: &mut [f32], a: &[f32], ca: usize, b: &[f32], cb: usize, n: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature; the slices hold `n` rows each.
            return unsafe { concat_avx512(cat, a, ca, b, cb, n) };
        }
    }
    let w = ca + cb;
    for r in 0..n {
        cat[r * w..r * w + ca].copy_from_slice(&a[r * ca..(r + 1) * ca]);
        cat[r * w + ca..(r + 1) * w].copy_from_slice(&b[r * cb..(r + 1) * cb]);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn concat_avx512(cat: &mut [f32], a: &[f32], ca: usize, b: &[f32], cb: usize, n: usize) {
    use std::arch::x86_64::*;
    let w = ca + cb;
    assert!(cat.len() >= n * w && a.len() >= n * ca && b.len() >= n * cb);
    let part = |dst: *mut f32, src: *const f32, c: usize| {
        let mut j = 0;
        while j + 16 <= c {
            _mm512_storeu_ps(dst.add(j), _mm512_loadu_ps(src.add(j)));
            j += 16;
        }
        if j < c {
            let m = ((1u32 << (c - j)) - 1) as u16;
            _mm512_mask_storeu_ps(dst.add(j), m, _mm512_maskz_loadu_ps(m, src.add(j)));
        }
    };
    let (o, pa, pb) = (cat.as_mut_ptr(), a.as_ptr(), b.as_ptr());
    for r in 0..n {
        part(o.add(r * w), pa.add(r * ca), ca);
        part(o.add(r * w + ca), pb.add(r * cb), cb);
    }
}

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    set_threads(1);
    // A wavy surface with about half its cells kept: ~7.4k fine voxels, ~0.5 coarse per fine.
    let mut coords = Vec::new();
    let mut s = 12345u64;
    for x in 0..122i32 {
        for y in 0..122i32 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            if s.is_multiple_of(2) {
                let z = (10.0 * (x as f32 / 7.0).sin() * (y as f32 / 9.0).cos()).round() as i32;
                coords.push([x, y, z]);
            }
        }
    }
    let mut h = CoordHierarchy::new(2, coords.len(), &[]);
    h.build(&coords).unwrap();
    let (n0, n1) = (h.level(0).len(), h.level(1).len());
    println!("fine {n0} coarse {n1} reps {reps} (ABBA)");
    let mut flush = vec![
        0u8;
        if std::env::var_os("NOFLUSH").is_some() {
            0
        } else {
            64 << 20
        }
    ];
    for (cu, cs, cin) in [(96usize, 16usize, 96usize), (192, 32, 192)] {
        for int8 in [false, true] {
            let spec = LayerSpec {
                name: "probe".into(),
                kind: LayerKind::SparseTransposed,
                cin,
                cout: cu,
                bn: false,
            };
            let wf = rand_vec(8 * cin * cu, 1);
            let w = if int8 {
                Weights::I8 {
                    q: wf.iter().map(|v| (v * 254.0) as i8).collect(),
                    scale: (0..cu).map(|o| 0.01 + 0.0001 * o as f32).collect(),
                }
            } else {
                Weights::F32(wf)
            };
            let conv = SparseConv::new(&spec, &w, rand_vec(cu, 2)).unwrap();
            let x = rand_vec(n1 * cin, 3);
            let skip = rand_vec(n0 * cs, 4);
            let wd = cu + cs;
            let mut t_up = vec![0f32; n0 * cu];
            let (mut cat_a, mut cat_b) = (vec![0f32; n0 * wd], vec![0f32; n0 * wd]);
            let mut xq = QuantBuf::new(n1.max(n0), cin);
            let (mut ta, mut tb) = (Vec::new(), Vec::new());
            for r in 0..reps {
                for way in if r % 2 == 0 {
                    [0, 1, 1, 0]
                } else {
                    [1, 0, 0, 1]
                } {
                    for (i, b) in flush.iter_mut().enumerate().step_by(64) {
                        *b = (i ^ r) as u8;
                    }
                    let t0 = thread_ns().unwrap();
                    if way == 0 {
                        conv.forward_transposed(h.down(0), &x, &mut t_up, n0, true, &mut xq);
                        concat(&mut cat_a, &t_up, cu, &skip, cs, n0);
                    } else {
                        let sk = (&skip[..], cs);
                        conv.forward_transposed_concat(
                            h.down(0),
                            &x,
                            sk,
                            &mut cat_b,
                            n0,
                            true,
                            &mut xq,
                        );
                    }
                    let dt = (thread_ns().unwrap() - t0) as f64 * 1e-6;
                    if way == 0 { &mut ta } else { &mut tb }.push(dt);
                }
            }
            let same = cat_a
                .iter()
                .zip(&cat_b)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            let stats = |t: &mut Vec<f64>| {
                t.sort_by(|a, b| a.partial_cmp(b).unwrap());
                (t[0], t[t.len() / 2])
            };
            let ((amin, amed), (bmin, bmed)) = (stats(&mut ta), stats(&mut tb));
            println!(
                "{cu:3}+{cs:2} cin {cin:3} {}: copy min {amin:.3} med {amed:.3} ms | direct min \
                 {bmin:.3} med {bmed:.3} ms | direct/copy med {:.3}  bits equal {same}",
                if int8 { "int8" } else { "f32 " },
                bmed / amed
            );
        }
    }
}
