//! Keeping the process's memory in RAM (`mlockall`), for a detector that must never wait for a
//! page. The engine allocates nothing per frame, but the kernel may still page its buffers out
//! under memory pressure (or a robot's zram swap), and the next frame then stalls on the page
//! faults. Locked once the engine is built, each page stays in RAM from its first use on.

/// Why the memory could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "locking memory (mlockall) was refused: {os}; it needs CAP_IPC_LOCK (root) or a locked-memory \
         limit (`ulimit -l`, now {limit}) above the process's mapped size (VmSize)"
    )]
    Refused { os: std::io::Error, limit: String },
    #[error("locking memory is not supported on this platform")]
    Unsupported,
}

/// Keeps every page of the process in RAM once it has been touched
/// (`mlockall(MCL_CURRENT | MCL_ONFAULT)`): the model, the engine's buffers, the worker
/// threads' stacks (the pool is started first), the shared-memory segments. Call it once these
/// exist. Pages are locked as they are first used, not all at once: the engine's buffers are
/// sized for its largest input and a frame touches only part of them, so locking everything
/// would cost RAM for nothing (edge: 272 MB mapped against 37 MB used). The first frame faults
/// its pages in; after it, no frame does. Mappings made later are not locked (`MCL_FUTURE` is
/// not set), so no later allocation can fail on the locked-memory limit; the engine makes none
/// per frame.
#[cfg(target_os = "linux")]
pub fn lock_all() -> Result<(), LockError> {
    const MCL_CURRENT: i32 = 1;
    const MCL_ONFAULT: i32 = 4;
    extern "C" {
        fn mlockall(flags: i32) -> i32;
    }
    crate::kernels::with_global_pool(|_| ());
    // SAFETY: plain libc call with flag arguments only.
    if unsafe { mlockall(MCL_CURRENT | MCL_ONFAULT) } == 0 {
        return Ok(());
    }
    let os = std::io::Error::last_os_error();
    let limit = std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Max locked memory"))
                .map(|l| {
                    let v: Vec<&str> = l.split_whitespace().collect();
                    // "Max locked memory  <soft> <hard> bytes"
                    format!("{} {}", v.get(3).unwrap_or(&"?"), v.get(5).unwrap_or(&""))
                })
        })
        .unwrap_or_else(|| "unknown".into());
    Err(LockError::Refused { os, limit })
}

#[cfg(not(target_os = "linux"))]
pub fn lock_all() -> Result<(), LockError> {
    Err(LockError::Unsupported)
}

/// Size of the process's locked mappings (`VmLck` of `/proc/self/status`): with on-fault
/// locking this counts whole mappings, touched or not, so it says *that* memory is locked, not
/// how much is resident (that is the RSS). `None` where the platform does not say.
pub fn locked_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmLck:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}
