//! `runtime probe`: the host's own jitter, with no model. It runs the bench's host probe
//! ([`bench::host_probe`]: fixed vector and scalar workloads on every thread) back to back and
//! reports how much their times vary. A tail target like p99 ≤ 1.3 × p50 can only be met where
//! this fixed work meets it too, so run it first on a machine whose frames have a long tail.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use econgrasp_runtime::bench::{self, Summary};
use econgrasp_runtime::kernels;
use serde_json::json;

#[derive(clap::Args)]
pub struct Args {
    /// How long to probe.
    #[arg(long, default_value_t = 30.0)]
    seconds: f64,
    /// Threads to probe at once (default: ECONGRASP_THREADS or all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// A probe slower than this × its median counts as slow.
    #[arg(long, default_value_t = 1.3)]
    slow: f64,
    /// Print JSON (with every probe's times, in order) instead of a table.
    #[arg(long)]
    json: bool,
}

/// One part's times: percentiles, the share of slow probes and the longest stretch of them.
struct Part {
    summary: Summary,
    slow_share: f64,
    longest_slow_ms: f64,
}

/// `times[i]` of the probe that started at `at[i]` (ms since the first); a stretch runs from
/// the start of its first slow probe to the end of its last.
fn part(times: &[f64], at: &[f64], slow: f64) -> Part {
    let summary = Summary::of(&mut times.to_vec());
    let limit = slow * summary.p50;
    let (mut first, mut longest, mut n_slow) = (None, 0.0f64, 0usize);
    for (&t, &t0) in times.iter().zip(at) {
        if t > limit {
            n_slow += 1;
            let f = *first.get_or_insert(t0);
            longest = longest.max(t0 + t - f);
        } else {
            first = None;
        }
    }
    Part {
        summary,
        slow_share: n_slow as f64 / times.len().max(1) as f64,
        longest_slow_ms: longest,
    }
}

pub fn run(a: Args) -> Result<()> {
    let start = Instant::now();
    let Some(end) = Duration::try_from_secs_f64(a.seconds)
        .ok()
        .filter(|d| !d.is_zero())
        .and_then(|d| start.checked_add(d))
    else {
        bail!("--seconds must be a positive number of seconds");
    };
    if !(a.slow > 1.0 && a.slow.is_finite()) {
        bail!("--slow must be a number above 1");
    }
    if let Some(t) = a.threads {
        kernels::set_threads(t);
    }
    let (mut vector, mut scalar, mut at) = (Vec::new(), Vec::new(), Vec::new());
    while Instant::now() < end {
        at.push(start.elapsed().as_secs_f64() * 1e3);
        let p = bench::host_probe();
        vector.push(p.vector_ms);
        scalar.push(p.scalar_ms);
    }
    // The scalar part starts when the vector part ends.
    let at_scalar: Vec<f64> = at.iter().zip(&vector).map(|(t, v)| t + v).collect();
    let (v, s) = (
        part(&vector, &at, a.slow),
        part(&scalar, &at_scalar, a.slow),
    );
    if a.json {
        let j = |p: &Part| {
            json!({"summary_ms": p.summary, "p99_over_p50": p.summary.p99 / p.summary.p50,
                   "slow_share": p.slow_share, "longest_slow_ms": p.longest_slow_ms})
        };
        let out = json!({
            "seconds": a.seconds,
            "threads": kernels::threads(),
            "probes": vector.len(),
            "slow_factor": a.slow,
            "vector": j(&v),
            "scalar": j(&s),
            "vector_ms": vector,
            "scalar_ms": scalar,
        });
        println!("{out}");
        return Ok(());
    }
    println!(
        "{} probes in {:.1} s on {} thread(s); slow = over {} × the median",
        vector.len(),
        a.seconds,
        kernels::threads(),
        a.slow
    );
    println!(
        "{:<8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>14}",
        "part", "p50 ms", "p90", "p99", "max", "p99/p50", "slow", "longest slow"
    );
    for (name, p) in [("vector", &v), ("scalar", &s)] {
        println!(
            "{name:<8} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.2} {:>6.1}% {:>11.0} ms",
            p.summary.p50,
            p.summary.p90,
            p.summary.p99,
            p.summary.max,
            p.summary.p99 / p.summary.p50,
            100.0 * p.slow_share,
            p.longest_slow_ms
        );
    }
    // The same fixed work every time: a tail above `--slow` is the machine's, and no engine's
    // p99 can be tighter than it here.
    let worst = (v.summary.p99 / v.summary.p50).max(s.summary.p99 / s.summary.p50);
    if worst > a.slow {
        println!(
            "\nThe p99 of this fixed work is {worst:.2} × its p50: no frame-time target of p99 ≤ {} × p50 \
             can hold on this machine as it is (something else shares its cores).",
            a.slow
        );
    } else {
        println!(
            "\nThe p99 of this fixed work stayed within {} × its p50 for {:.0} s (probe a minute or \
             more: slow stretches can come seconds apart).",
            a.slow, a.seconds
        );
    }
    Ok(())
}
