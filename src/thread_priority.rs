//! A thread's OS priority: Linux's nice value, which is per thread and inherited by the
//! threads it starts (ONNX Runtime's pool threads included). Elsewhere threads keep the
//! process's priority.

/// Adds `by` to the calling thread's nice value (at most 19); a refusal is logged and
/// leaves the thread as it was.
pub fn lower_this_thread(by: i32) {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid, getpriority and setpriority take no pointers; a refusal leaves the
    // thread as it was.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        let own = libc::getpriority(libc::PRIO_PROCESS, tid);
        if libc::setpriority(libc::PRIO_PROCESS, tid, (own + by).min(19)) != 0 {
            tracing::warn!("could not lower a thread's OS priority; it runs at the process's");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = by;
}

/// The calling thread's nice value (Linux; 0 elsewhere).
pub fn nice_of_this_thread() -> i32 {
    #[cfg(target_os = "linux")]
    // SAFETY: as above (nice values in use here are never -1, so no errno check).
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::getpriority(libc::PRIO_PROCESS, tid)
    }
    #[cfg(not(target_os = "linux"))]
    0
}
