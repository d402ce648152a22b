//! f32 probe: CPU time (min and median of `REPS`) of a 3×3×3 submanifold convolution on a
//! synthetic 12k-voxel surface (about 8 neighbours per voxel, like the paper's dec s1; 224→192
//! and 192→192) and of dense products of 16384 rows like the heads'.
//! `convprobe [THREADS] [REPS]` prints one line per case with a checksum of the output bits, so
//! two builds compare side by side for speed and bit-identity (`THREADS` > 1: process CPU time).
//! `CONV_ONLY=1`: the 224→192 convolution alone (for `perf record`); `PAIRS=1`: print the
//! pairs per kernel offset; `INT8=1`: int8 weights (per-channel scales) instead of f32;
//! `SIZES=112x96,96x96`: the (cin, cout) pairs to run instead of 224×192 and 192×192.
use econgrasp_runtime::cpu_time::{process_ns, thread_ns};
use econgrasp_runtime::kernel_map::CoordHierarchy;
use econgrasp_runtime::kernels::{set_threads, PackedMatrix, QuantBuf, Weights};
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

fn sum_bits(v: &[f32]) -> u64 {
    v.iter().fold(0u64, |h, x| {
        h.wrapping_mul(31).wrapping_add(x.to_bits() as u64)
    })
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().unwrap_or(0))
        .collect();
    let threads = args.first().copied().unwrap_or(1).max(1);
    let reps = args.get(1).copied().unwrap_or(15).max(1);
    set_threads(threads);
    let clock = || {
        if threads > 1 {
            process_ns().unwrap()
        } else {
            thread_ns().unwrap()
        }
    };
    let wall = std::time::Instant::now;
    let mut coords = Vec::new();
    for x in 0..110i32 {
        for y in 0..108i32 {
            let z = (10.0 * (x as f32 / 7.0).sin() * (y as f32 / 9.0).cos()).round() as i32;
            coords.push([x, y, z]);
        }
    }
    let n = coords.len();
    let mut h = CoordHierarchy::new(1, n, &[(0, 3)]);
    h.build(&coords).unwrap();
    let map = h.submanifold(0, 3);
    let n = h.level(0).len();
    if std::env::var("PAIRS").is_ok() {
        let v: Vec<usize> = (0..27).map(|w| map.pairs(w).0.len()).collect();
        println!("pairs per offset: {v:?}");
    }
    let report = |name: &str, flops: f64, t: &mut Vec<(f64, f64)>, ck: u64| {
        t.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
        let med = t[t.len() / 2];
        let mut w: Vec<f64> = t.iter().map(|x| x.1).collect();
        w.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!(
            "{name:>22}: cpu min {:7.2} med {:7.2} ms ({:5.1} GF/s)  wall med {:7.2}  ck {ck:016x}",
            t[0].0 * 1e3,
            med.0 * 1e3,
            flops / t[0].0 / 1e9,
            w[w.len() / 2] * 1e3
        );
    };
    let int8 = std::env::var("INT8").is_ok();
    let sizes: Vec<(usize, usize)> = match std::env::var("SIZES") {
        Ok(v) => v
            .split(',')
            .filter_map(|p| {
                let (a, b) = p.split_once('x')?;
                Some((a.parse().ok()?, b.parse().ok()?))
            })
            .collect(),
        Err(_) => vec![(224, 192), (192, 192)],
    };
    for (cin, cout) in sizes {
        let spec = LayerSpec {
            name: "probe".into(),
            kind: LayerKind::Sparse { k: 3, stride: 1 },
            cin,
            cout,
            bn: false,
        };
        let wf = rand_vec(27 * cin * cout, 1);
        let w = if int8 {
            Weights::I8 {
                q: wf.iter().map(|v| (v * 254.0) as i8).collect(),
                scale: (0..cout).map(|o| 0.01 + 0.0001 * o as f32).collect(),
            }
        } else {
            Weights::F32(wf)
        };
        let conv = SparseConv::new(&spec, &w, rand_vec(cout, 2)).unwrap();
        let x = rand_vec(n * cin, 3);
        if std::env::var("CONV_ONLY").is_ok() && cin != 224 && std::env::var("SIZES").is_err() {
            continue;
        }
        let mut y = vec![0f32; n * cout];
        let mut xq = QuantBuf::new(n, cin);
        let mut t = vec![];
        for _ in 0..reps {
            let (c0, w0) = (clock(), wall());
            conv.forward(map, &x, &mut y, n, true, &mut xq);
            t.push(((clock() - c0) as f64 * 1e-9, w0.elapsed().as_secs_f64()));
        }
        let flops = 2.0 * (map.len() + n) as f64 * (cin * cout) as f64;
        report(
            &format!("conv{cin}x{cout} n{n} p{}", map.len() / n),
            flops,
            &mut t,
            sum_bits(&y),
        );
    }
    if std::env::var("CONV_ONLY").is_ok() {
        return;
    }
    for (m, k, nn) in [(16384, 256, 259), (16384, 259, 256), (16384, 256, 256)] {
        let w = PackedMatrix::from_f32(k, nn, &rand_vec(k * nn, 4));
        let x = rand_vec(m * k, 5);
        let mut y = vec![0f32; m * nn];
        let mut t = vec![];
        for _ in 0..reps {
            let (c0, w0) = (clock(), wall());
            w.matmul(&x, m, &mut y, false);
            t.push(((clock() - c0) as f64 * 1e-9, w0.elapsed().as_secs_f64()));
        }
        report(
            &format!("dense {m}x{k}x{nn}"),
            2.0 * (m * k * nn) as f64,
            &mut t,
            sum_bits(&y),
        );
    }
}
