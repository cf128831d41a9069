//! glibc malloc, tuned for a server whose large buffers (decoded images, heatmaps, response
//! bodies) come and go: they are mapped and unmapped on their own, so memory goes back to
//! the system when a request ends, and a model unload hands freed heap pages back too.
//! (Measured in docs/reliability.md, "Memory budget"; other allocators are untouched.)

/// Allocations from this size up are mapped (and unmapped when freed). glibc raises its
/// default threshold (128 KiB) after the first large free, up to 32 MiB, after which such
/// buffers stay in the heap and the resident set no longer falls when requests end; fixing
/// the threshold keeps it at 1 MiB.
const MMAP_THRESHOLD: i32 = 1 << 20;

/// Applies the settings (call once, before threads start).
pub fn tune() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before other threads run.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
    }
}

/// Hands the heap's free pages back to the system (after a model unload).
pub fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory of the allocator's own arenas.
    unsafe {
        libc::malloc_trim(0);
    }
}
