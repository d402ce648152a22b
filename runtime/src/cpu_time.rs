//! CPU-time clocks (`clock_gettime`), for timings that other processes on a shared machine do
//! not distort: the stage clock under `ECONGRASP_BENCH_CLOCK=cpu`, the backbone dump's
//! per-pass CPU time and the criterion benches.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The clock of the stage timings: wall time since the first call, or with
/// `ECONGRASP_BENCH_CLOCK=cpu` the calling thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`; exact
/// for single-threaded runs, and unaffected by other processes on a shared machine).
pub fn stage_clock() -> Duration {
    static CPU: OnceLock<bool> = OnceLock::new();
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    let cpu = *CPU.get_or_init(|| {
        std::env::var("ECONGRASP_BENCH_CLOCK").is_ok_and(|v| v.eq_ignore_ascii_case("cpu"))
    });
    if cpu {
        if let Some(t) = thread_ns() {
            return Duration::from_nanos(t);
        }
    }
    ORIGIN.get_or_init(Instant::now).elapsed()
}

/// CPU time consumed by the calling thread (`CLOCK_THREAD_CPUTIME_ID`), in nanoseconds; `None`
/// where the platform has no such clock.
pub fn thread_ns() -> Option<u64> {
    clock_ns(CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time consumed by this process, all threads (`CLOCK_PROCESS_CPUTIME_ID`), in nanoseconds.
pub fn process_ns() -> Option<u64> {
    clock_ns(CLOCK_PROCESS_CPUTIME_ID)
}

const CLOCK_PROCESS_CPUTIME_ID: i32 = 2;
const CLOCK_THREAD_CPUTIME_ID: i32 = 3;

#[cfg(target_os = "linux")]
fn clock_ns(clock: i32) -> Option<u64> {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, tp: *mut Timespec) -> i32;
    }
    let mut t = Timespec { sec: 0, nsec: 0 };
    // SAFETY: plain libc call writing into `t`.
    let rc = unsafe { clock_gettime(clock, &mut t) };
    (rc == 0).then(|| t.sec as u64 * 1_000_000_000 + t.nsec as u64)
}

#[cfg(not(target_os = "linux"))]
fn clock_ns(_clock: i32) -> Option<u64> {
    None
}

#[cfg(test)]
mod tests {
    #[test]
    fn cpu_clocks_advance_with_work() {
        let (Some(t0), Some(p0)) = (super::thread_ns(), super::process_ns()) else {
            return; // no CPU-time clock on this platform
        };
        let mut x = 0u64;
        for i in 0..2_000_000u64 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(i);
        }
        std::hint::black_box(x);
        assert!(super::thread_ns().unwrap() > t0);
        assert!(super::process_ns().unwrap() > p0);
    }
}
