//! GEMM probe: GF/s (thread CPU time, best and median of 30) of `y = x[idx] · W` on one thread.
//! `f32probe M K N GATHER(0|1) [SRC_ROWS]`: gathered rows are drawn from SRC_ROWS (default
//! max(M, 16384)) rows of x; `K=portable|avx2|avx512` picks the kernel path.
use econgrasp_runtime::cpu_time::thread_ns;
use econgrasp_runtime::kernels::{set_threads, PackedMatrix, Path};

fn main() {
    set_threads(1);
    let args: Option<Vec<usize>> = std::env::args().skip(1).map(|s| s.parse().ok()).collect();
    let Some(args) = args.filter(|a| a.len() >= 4) else {
        eprintln!("usage: f32probe M K N GATHER(0|1) [SRC_ROWS]");
        std::process::exit(2);
    };
    let (m, k, n, gather) = (args[0], args[1], args[2], args[3]);
    let src_rows = args.get(4).copied().unwrap_or(m.max(16384));
    let w: Vec<f32> = (0..k * n)
        .map(|i| ((i * 7919 % 1000) as f32) / 1000.0 - 0.5)
        .collect();
    let path = Path::parse(&std::env::var("K").unwrap_or("avx512".into())).unwrap_or(Path::best());
    let pm = PackedMatrix::from_f32_on(path, k, n, &w);
    let x: Vec<f32> = (0..src_rows * k)
        .map(|i| ((i * 31 % 977) as f32) / 977.0)
        .collect();
    let mut y = vec![0f32; m * n];
    let idx: Vec<u32> = (0..m as u64)
        .map(|i| {
            if gather == 1 {
                ((i * 2654435761) % src_rows as u64) as u32
            } else {
                (i % src_rows as u64) as u32
            }
        })
        .collect();
    let mut t = vec![];
    for _ in 0..30 {
        let t0 = thread_ns().unwrap();
        pm.gather_matmul(&x, &idx, &mut y, false);
        t.push((thread_ns().unwrap() - t0) as f64 * 1e-9);
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let fl = 2.0 * (m * k * n) as f64;
    println!(
        "m={m} k={k} n={n} gather={gather} src={src_rows}: best {:.1} GF/s, median {:.1} GF/s",
        fl / t[0] / 1e9,
        fl / t[15] / 1e9
    );
}
