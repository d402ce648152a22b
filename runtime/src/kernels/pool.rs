//! A persistent worker pool for splitting one large GEMM across cores.
//!
//! Threads are spawned once; [`ThreadPool::run`] hands them a borrowed closure, joins in itself and
//! returns when every task is done, so nothing is allocated per call (the job is passed as a
//! lifetime-erased pointer that is only dereferenced while `run` is on the stack). Workers spin
//! for a while after a job before sleeping on a condvar, so that the products of one frame, with
//! the short serial stages between them, do not pay a wake-up each (on a virtual machine waking
//! an idle vCPU costs tens of µs, and a frame has dozens of dispatches). A `run` that finds the
//! pool busy (nested or concurrent use) runs its tasks on the calling thread, which gives the
//! same results and cannot deadlock.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, TryLockError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker (and a caller waiting for its workers) spins before it blocks,
/// unless `ECONGRASP_SPIN_US` says otherwise. 2 ms covers the serial stages between one
/// frame's products, so a worker wakes about once per frame. On the idle 2-vCPU VM, 2 threads,
/// medians of ABBA runs' p50: edge int8 23.8 → 18.1 ms (8 runs of 100 frames each), paper int8
/// 93.6 → 72.5 ms (6 of 40) from a 100 µs spin to 2 ms. On a machine whose cores are busy with
/// other work a spinning worker takes CPU from them (edge 26–36 → 48–56 ms at load 4 with a
/// 5 ms spin); there a short spin (`ECONGRASP_SPIN_US=100`) is better.
const DEFAULT_SPIN: Duration = Duration::from_millis(2);
/// The largest spin `ECONGRASP_SPIN_US` may ask for (a typo must not make workers spin forever).
const MAX_SPIN: Duration = Duration::from_millis(100);

/// `ECONGRASP_SPIN_US` (µs, at most [`MAX_SPIN`]), else [`DEFAULT_SPIN`].
fn spin_from_env() -> Duration {
    std::env::var("ECONGRASP_SPIN_US")
        .ok()
        .and_then(|s| s.trim().parse::<u64>().ok())
        .map_or(DEFAULT_SPIN, |us| Duration::from_micros(us).min(MAX_SPIN))
}

type Task = dyn Fn(usize) + Sync;

/// A lifetime-erased pointer to the caller's closure; valid while `run` waits.
#[derive(Clone, Copy)]
struct Job(*const Task);
// SAFETY: the pointee is `Sync` and outlives every use (see `ThreadPool::run`).
unsafe impl Send for Job {}

struct State {
    generation: u64,
    /// The current job; `None` once the caller has retired it (no worker may start it then).
    job: Option<Job>,
    tasks: usize,
    /// Workers that took the current job (they, and only they, must finish before `run` returns).
    started: usize,
    shutdown: bool,
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
    done: Condvar,
    /// Mirrors `State::generation` for the lock-free spin.
    generation: AtomicU64,
    next: AtomicUsize,
    finished: AtomicUsize,
    panicked: AtomicBool,
    /// How long idle threads spin before they block.
    spin: Duration,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A fixed set of worker threads plus the calling thread.
pub struct ThreadPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    run_lock: Mutex<()>,
}

impl std::fmt::Debug for ThreadPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ThreadPool({} threads)", self.threads())
    }
}

impl ThreadPool {
    /// A pool of `threads` in total: the caller of [`run`](Self::run) plus `threads - 1` workers,
    /// spinning as `ECONGRASP_SPIN_US` says (default 2 ms) before they block.
    pub fn new(threads: usize) -> Self {
        Self::with_spin(threads, spin_from_env())
    }

    /// [`new`](Self::new) with an explicit idle spin.
    pub fn with_spin(threads: usize, spin: Duration) -> Self {
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                generation: 0,
                job: None,
                tasks: 0,
                started: 0,
                shutdown: false,
            }),
            wake: Condvar::new(),
            done: Condvar::new(),
            generation: AtomicU64::new(0),
            next: AtomicUsize::new(0),
            finished: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            spin,
        });
        let nworkers = threads.max(1) - 1;
        let workers = (0..nworkers)
            .map(|i| {
                let s = shared.clone();
                std::thread::Builder::new()
                    .name(format!("econgrasp-gemm-{i}"))
                    .spawn(move || worker(&s))
                    .expect("spawning a GEMM worker thread")
            })
            .collect();
        ThreadPool {
            shared,
            workers,
            run_lock: Mutex::new(()),
        }
    }

    /// Threads that work on a job, the caller included.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Calls `f(i)` for every `i in 0..tasks`, spread over the pool and the calling thread, and
    /// returns when all calls are done. A panic in any task is re-raised here.
    pub fn run<'a>(&self, tasks: usize, f: &'a (dyn Fn(usize) + Sync + 'a)) {
        if self.workers.is_empty() || tasks <= 1 {
            (0..tasks).for_each(f);
            return;
        }
        let _guard = match self.run_lock.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(e)) => e.into_inner(),
            Err(TryLockError::WouldBlock) => {
                (0..tasks).for_each(f);
                return;
            }
        };
        let sh = &*self.shared;
        // SAFETY: only the lifetime is erased; we do not return before every worker that took
        // the job has reported `finished`, and no worker can take it after we retire it.
        let job = Job(unsafe {
            std::mem::transmute::<*const (dyn Fn(usize) + Sync + 'a), *const Task>(f)
        });
        sh.next.store(0, Ordering::Relaxed);
        sh.finished.store(0, Ordering::Relaxed);
        sh.panicked.store(false, Ordering::Relaxed);
        {
            let mut st = lock(&sh.state);
            st.job = Some(job);
            st.tasks = tasks;
            st.started = 0;
            st.generation += 1;
            sh.generation.store(st.generation, Ordering::Release);
        }
        sh.wake.notify_all();
        let mine = catch_unwind(AssertUnwindSafe(|| loop {
            let i = sh.next.fetch_add(1, Ordering::AcqRel);
            if i >= tasks {
                break;
            }
            f(i);
        }));
        // Retire the job: a worker that has not taken it yet (descheduled on a busy machine)
        // never will, so only the workers that started it are waited for.
        let started = {
            let mut st = lock(&sh.state);
            st.job = None;
            st.started
        };
        let t0 = Instant::now();
        while sh.finished.load(Ordering::Acquire) < started && t0.elapsed() < sh.spin {
            std::hint::spin_loop();
        }
        if sh.finished.load(Ordering::Acquire) < started {
            let mut st = lock(&sh.state);
            while sh.finished.load(Ordering::Acquire) < started {
                st = sh.done.wait(st).unwrap_or_else(|e| e.into_inner());
            }
        }
        if let Err(p) = mine {
            resume_unwind(p);
        }
        if sh.panicked.load(Ordering::Acquire) {
            panic!("a GEMM worker task panicked");
        }
    }
}

fn worker(sh: &Shared) {
    let mut seen = 0u64;
    loop {
        let t0 = Instant::now();
        while sh.generation.load(Ordering::Acquire) == seen && t0.elapsed() < sh.spin {
            for _ in 0..64 {
                std::hint::spin_loop();
            }
        }
        let (job, tasks) = {
            let mut st = lock(&sh.state);
            while st.generation == seen && !st.shutdown {
                st = sh.wake.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.shutdown {
                return;
            }
            seen = st.generation;
            match st.job {
                Some(j) => {
                    st.started += 1;
                    (j, st.tasks)
                }
                None => continue,
            }
        };
        loop {
            let i = sh.next.fetch_add(1, Ordering::AcqRel);
            if i >= tasks {
                break;
            }
            // SAFETY: `run` keeps the closure alive until every worker that took it has finished.
            let r = catch_unwind(AssertUnwindSafe(|| unsafe { (*job.0)(i) }));
            if r.is_err() {
                sh.panicked.store(true, Ordering::Release);
            }
        }
        sh.finished.fetch_add(1, Ordering::AcqRel);
        // Under the lock, so the caller cannot miss the wake-up between its check and its wait.
        let _st = lock(&sh.state);
        sh.done.notify_one();
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        lock(&self.shared.state).shutdown = true;
        self.shared.wake.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// A buffer pointer shared by the tasks of one [`ThreadPool::run`], each of which writes its
/// own part of the buffer (every use says which). A method reads it, so that a closure captures
/// the whole `Sync` wrapper rather than the raw pointer inside.
pub struct SharedMut<T>(pub *mut T);
// SAFETY: only used for disjoint writes by the tasks of one dispatch (see each use).
unsafe impl<T> Sync for SharedMut<T> {}
unsafe impl<T> Send for SharedMut<T> {}
impl<T> Clone for SharedMut<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SharedMut<T> {}

impl<T> SharedMut<T> {
    pub fn get(&self) -> *mut T {
        self.0
    }
    /// # Safety
    /// `at..at + len` in bounds of the buffer, written by no one else while the slice lives.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slice<'a>(&self, at: usize, len: usize) -> &'a mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(at), len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn pool_runs_every_task_once() {
        let pool = ThreadPool::new(3);
        for round in 0..200 {
            let hits: Vec<AtomicU32> = (0..37).map(|_| AtomicU32::new(0)).collect();
            pool.run(37, &|i| {
                hits[i].fetch_add(round + 1, Ordering::Relaxed);
            });
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == round + 1));
        }
    }

    /// Many short jobs, so that workers often arrive after the caller has done every task and
    /// retired the job: each task still runs exactly once per job.
    #[test]
    fn pool_late_workers_never_run_a_retired_job() {
        let pool = ThreadPool::new(2);
        let hits: Vec<AtomicU32> = (0..3).map(|_| AtomicU32::new(0)).collect();
        for _ in 0..20_000 {
            pool.run(3, &|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
        }
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 20_000));
    }

    /// Without a spin every hand-off goes through the condvars (sleep, wake, join).
    #[test]
    fn pool_without_spin_blocks_and_wakes() {
        let pool = ThreadPool::with_spin(3, Duration::ZERO);
        let n = AtomicUsize::new(0);
        for _ in 0..2_000 {
            pool.run(7, &|i| {
                n.fetch_add(i, Ordering::Relaxed);
            });
        }
        assert_eq!(n.load(Ordering::Relaxed), 2_000 * 21);
    }

    #[test]
    fn pool_nested_run_falls_back_to_caller() {
        let pool = ThreadPool::new(2);
        let total = AtomicUsize::new(0);
        pool.run(4, &|_| {
            pool.run(5, &|j| {
                total.fetch_add(j, Ordering::Relaxed);
            });
        });
        assert_eq!(total.load(Ordering::Relaxed), 4 * 10);
    }

    #[test]
    fn pool_propagates_panics_and_survives() {
        let pool = ThreadPool::new(2);
        let r = catch_unwind(AssertUnwindSafe(|| {
            pool.run(8, &|i| {
                if i == 5 {
                    panic!("boom");
                }
            })
        }));
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        pool.run(8, &|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 8);
    }
}
