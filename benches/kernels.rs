//! GEMM and sparse-convolution kernels, per instruction-set path, against a naive dense
//! reference, so that a regression shows. Throughput is reported in elements = flops, i.e.
//! criterion's `Gelem/s` reads as GFLOP/s.
//!
//! `cargo bench --bench kernels` (all paths the CPU supports; single-threaded unless the id says
//! `threads`). Filter as usual, e.g. `cargo bench --bench kernels -- gemm_int8`.
//!
//! `ECONGRASP_BENCH_CLOCK=cpu` times the benchmark thread's own CPU time (Linux
//! `CLOCK_THREAD_CPUTIME_ID`) instead of wall time, which keeps single-threaded figures
//! meaningful on a machine shared with other jobs; the multi-threaded ids are skipped then.

use criterion::{
    black_box, criterion_group, criterion_main, Bencher, BenchmarkId, Criterion, Throughput,
};
use econgrasp_runtime::kernels::{self, pool::ThreadPool, portable, PackedMatrix, Path, QuantBuf};
use std::collections::HashMap;
use std::time::Duration;

/// Deterministic pseudo-random values in [-1, 1).
fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn quantize(w: &[f32], cout: usize) -> (Vec<i8>, Vec<f32>) {
    let mut s = vec![0f32; cout];
    for (i, v) in w.iter().enumerate() {
        s[i % cout] = s[i % cout].max(v.abs() / 127.0);
    }
    let q = w
        .iter()
        .enumerate()
        .map(|(i, v)| (v / s[i % cout]).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (q, s)
}

/// Nanoseconds this thread has run on a CPU (`/proc` schedstat only advances at scheduler
/// ticks, too coarse for millisecond iterations).
fn thread_cpu_ns() -> u64 {
    econgrasp_runtime::cpu_time::thread_ns()
        .expect("ECONGRASP_BENCH_CLOCK=cpu needs a thread CPU-time clock (Linux)")
}

fn cpu_clock() -> bool {
    std::env::var("ECONGRASP_BENCH_CLOCK").is_ok_and(|v| v == "cpu")
}

/// `b.iter(f)`, on the thread's CPU clock when `ECONGRASP_BENCH_CLOCK=cpu`.
fn run(b: &mut Bencher, mut f: impl FnMut()) {
    if cpu_clock() {
        b.iter_custom(|iters| {
            let t0 = thread_cpu_ns();
            for _ in 0..iters {
                f();
            }
            Duration::from_nanos(thread_cpu_ns() - t0)
        })
    } else {
        b.iter(f)
    }
}

fn paths() -> Vec<Path> {
    Path::ALL
        .iter()
        .copied()
        .filter(|p| p.supported())
        .collect()
}

/// The paths with a kernel of their own for f32 (AMX and AVX-VNNI run f32 on the AVX-512 and
/// AVX2 kernels) or int8.
fn paths_for(int8: bool) -> Vec<Path> {
    paths()
        .into_iter()
        .filter(|&p| int8 || !matches!(p, Path::Amx | Path::AvxVnni))
        .collect()
}

fn config() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1))
}

/// Dense shapes `(rows, cin, cout)`: a backbone 1×1 layer, a head layer, a wide layer.
const DENSE: &[(usize, usize, usize)] = &[(20000, 288, 64), (1024, 515, 256), (16384, 259, 259)];

fn bench_dense(c: &mut Criterion) {
    kernels::set_threads(1);
    eprintln!(
        "kernel path: {} (default); clock: {}",
        kernels::active_path(),
        if cpu_clock() {
            "thread CPU time"
        } else {
            "wall"
        }
    );
    let pool = ThreadPool::new(2);
    for int8 in [false, true] {
        let mut g = c.benchmark_group(if int8 { "gemm_int8" } else { "gemm_f32" });
        for &(rows, cin, cout) in DENSE {
            let shape = format!("{rows}x{cin}x{cout}");
            let x = rand_vec(rows * cin, 1);
            let w = rand_vec(cin * cout, 2);
            let (q, s) = quantize(&w, cout);
            let mut y = vec![0f32; rows * cout];
            g.throughput(Throughput::Elements(kernels::gemm_flops(rows, cin, cout)));
            for p in paths_for(int8) {
                let m = if int8 {
                    PackedMatrix::from_i8_on(p, cin, cout, &q, &s)
                } else {
                    PackedMatrix::from_f32_on(p, cin, cout, &w)
                };
                g.bench_with_input(BenchmarkId::new(m.kernel_name(), &shape), &m, |b, m| {
                    run(b, || {
                        m.matmul_with(None, black_box(&x), rows, &mut y, false)
                    })
                });
                if p == Path::best() && !cpu_clock() {
                    let id = format!("{}-threads{}", m.kernel_name(), pool.threads());
                    g.bench_with_input(BenchmarkId::new(id, &shape), &m, |b, m| {
                        run(b, || {
                            m.matmul_with(Some(&pool), black_box(&x), rows, &mut y, false)
                        })
                    });
                }
            }
            if !int8 {
                g.bench_function(BenchmarkId::new("dense-reference", &shape), |b| {
                    run(b, || {
                        portable::gemm_f32(
                            rows,
                            cout,
                            cin,
                            black_box(&x),
                            cin,
                            &w,
                            cout,
                            &mut y,
                            cout,
                            false,
                        )
                    })
                });
            }
        }
        g.finish();
    }
}

/// A submanifold 3³ kernel map on a voxelised sphere shell (a surface, like a depth frame's
/// voxels): per offset, the `(in, out)` pairs in output order; the centre offset is the identity.
/// Per kernel offset, the (input rows, output rows) pairs.
type PairLists = Vec<(Vec<u32>, Vec<u32>)>;

fn shell_kernel_map(target: usize) -> (usize, PairLists) {
    let r = 1.01 * (target as f32 / (4.0 * std::f32::consts::PI)).sqrt();
    let ri = r.ceil() as i32 + 1;
    let mut vox = Vec::new();
    for x in -ri..=ri {
        for y in -ri..=ri {
            for z in -ri..=ri {
                let d = ((x * x + y * y + z * z) as f32).sqrt();
                if (d - r).abs() < 0.5 {
                    vox.push([x, y, z]);
                }
            }
        }
    }
    vox.truncate(target);
    let index: HashMap<[i32; 3], u32> = vox
        .iter()
        .enumerate()
        .map(|(i, v)| (*v, i as u32))
        .collect();
    let mut maps = Vec::new();
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                let (mut ins, mut outs) = (Vec::new(), Vec::new());
                for (o, v) in vox.iter().enumerate() {
                    if let Some(&i) = index.get(&[v[0] + dx, v[1] + dy, v[2] + dz]) {
                        ins.push(i);
                        outs.push(o as u32);
                    }
                }
                maps.push((ins, outs));
            }
        }
    }
    (vox.len(), maps)
}

/// One full submanifold convolution (27 offsets, gather-GEMM-scatter each) on 11880 voxels.
fn bench_sparse_conv(c: &mut Criterion) {
    kernels::set_threads(1);
    let (n, maps) = shell_kernel_map(11880);
    let pairs: usize = maps.iter().map(|m| m.0.len()).sum();
    eprintln!(
        "sparse conv: {n} voxels, {pairs} pairs over 27 offsets ({:.1} per voxel)",
        pairs as f32 / n as f32
    );
    let pool = ThreadPool::new(2);
    for &(cin, cout) in &[(32usize, 32usize), (64, 64)] {
        let shape = format!("{n}x27x{cin}-{cout}");
        // The backbone's convolutions see BatchNorm + ReLU outputs: non-negative rows, which
        // the AVX2 int8 kernel multiplies without a sign step.
        let x: Vec<f32> = rand_vec(n * cin, 3).iter().map(|v| v.max(0.0)).collect();
        let ws: Vec<Vec<f32>> = (0..27).map(|k| rand_vec(cin * cout, 10 + k)).collect();
        let mut y = vec![0f32; n * cout];
        let flops = kernels::gemm_flops(pairs, cin, cout);
        for int8 in [false, true] {
            let mut g = c.benchmark_group(if int8 {
                "subm_conv_int8"
            } else {
                "subm_conv_f32"
            });
            g.throughput(Throughput::Elements(flops));
            for p in paths_for(int8) {
                let mats: Vec<PackedMatrix> = ws
                    .iter()
                    .map(|w| {
                        if int8 {
                            let (q, s) = quantize(w, cout);
                            PackedMatrix::from_i8_on(p, cin, cout, &q, &s)
                        } else {
                            PackedMatrix::from_f32_on(p, cin, cout, w)
                        }
                    })
                    .collect();
                // As the backbone runs it: int8 inputs quantised once per convolution (an f32
                // matrix leaves `xq` empty and the products read `x`), the centre offset (13)
                // first as a direct GEMM, then the others.
                let mut xq = QuantBuf::new(n, cin);
                let conv = |pool: Option<&ThreadPool>, y: &mut [f32], xq: &mut QuantBuf| {
                    mats[13].quantize_input(&x, n, xq);
                    mats[13].matmul_quantized_with(pool, &x, xq, n, y, false);
                    for (k, (ins, outs)) in maps.iter().enumerate() {
                        if k != 13 {
                            mats[k].gather_matmul_scatter_add_quantized_with(
                                pool, &x, xq, ins, outs, y,
                            );
                        }
                    }
                };
                let name = mats[0].kernel_name();
                g.bench_function(BenchmarkId::new(name, &shape), |b| {
                    run(b, || conv(None, &mut y, &mut xq))
                });
                if p == Path::best() && !cpu_clock() {
                    let id = format!("{name}-threads{}", pool.threads());
                    g.bench_function(BenchmarkId::new(id, &shape), |b| {
                        run(b, || conv(Some(&pool), &mut y, &mut xq))
                    });
                }
            }
            if !int8 {
                // the pre-kernels approach: gather copy, naive GEMM, scatter-add, per offset
                let mut a = vec![0f32; n * cin];
                let mut t = vec![0f32; n * cout];
                g.bench_function(BenchmarkId::new("dense-reference", &shape), |b| {
                    run(b, || {
                        y.iter_mut().for_each(|v| *v = 0.0);
                        for (k, (ins, outs)) in maps.iter().enumerate() {
                            let m = ins.len();
                            for (row, &i) in a.chunks_exact_mut(cin).zip(ins) {
                                row.copy_from_slice(&x[i as usize * cin..(i as usize + 1) * cin]);
                            }
                            portable::gemm_f32(
                                m, cout, cin, &a, cin, &ws[k], cout, &mut t, cout, false,
                            );
                            for (row, &o) in t.chunks_exact(cout).zip(outs) {
                                for (yv, tv) in y[o as usize * cout..(o as usize + 1) * cout]
                                    .iter_mut()
                                    .zip(row)
                                {
                                    *yv += tv;
                                }
                            }
                        }
                    })
                });
            }
            g.finish();
        }
    }
}

/// One offset's gather-GEMM-scatter alone (the inner step), f32 and int8.
fn bench_gather_step(c: &mut Criterion) {
    kernels::set_threads(1);
    let (n, maps) = shell_kernel_map(11880);
    let (ins, outs) = &maps[4];
    let (cin, cout) = (32, 32);
    let x = rand_vec(n * cin, 5);
    let w = rand_vec(cin * cout, 6);
    let (q, s) = quantize(&w, cout);
    let mut y = vec![0f32; n * cout];
    let mut g = c.benchmark_group("gather_scatter_step");
    g.throughput(Throughput::Elements(kernels::gemm_flops(
        ins.len(),
        cin,
        cout,
    )));
    let shape = format!("{}x{cin}x{cout}", ins.len());
    for p in paths() {
        for m in [
            PackedMatrix::from_f32_on(p, cin, cout, &w),
            PackedMatrix::from_i8_on(p, cin, cout, &q, &s),
        ] {
            if !paths_for(m.is_quantized()).contains(&p) {
                continue;
            }
            g.bench_function(BenchmarkId::new(m.kernel_name(), &shape), |b| {
                run(b, || {
                    m.gather_matmul_scatter_add_with(None, black_box(&x), ins, outs, &mut y)
                })
            });
        }
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = config();
    targets = bench_dense, bench_sparse_conv, bench_gather_step
}
criterion_main!(benches);
