//! Where a request's CPU work (decode and resize, heatmaps) runs, by priority level. Level
//! 1's runs on tokio's blocking pool at the process's own OS priority. While level 1 is
//! active (a level-1 request within the last [`TOP_ACTIVE`]), lower levels' runs on a pool
//! of threads at a lower OS priority (`--lower-priority-nice`), so on shared cores a bulk
//! job's decodes and heatmaps yield to a robot's frames instead of taking turns with them;
//! otherwise it runs as level 1's does, so a bulk job alone loses nothing (at a lower
//! priority its decodes would wait for every model run instead of overlapping them).
//!
//! The lowered priority is Linux's per-thread nice value; elsewhere the pool's threads keep
//! the process's priority (the queue order of [`super::batcher`] still holds).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use super::priority::Priority;
use crate::error::{Result, SeaError};
use crate::thread_priority::lower_this_thread;

/// The default `--lower-priority-nice` (0 is the process's priority, 19 the lowest): at
/// 10 a thread gets about a tenth of a core that a level-1 thread wants too.
pub const DEFAULT_LOWER_NICE: u8 = 10;

/// How long after a level-1 request level 1 counts as active (a camera at 1 fps or more
/// keeps it so).
pub const TOP_ACTIVE: Duration = Duration::from_secs(2);

/// The server's CPU work by level (one for every model: cores are the process's).
#[derive(Debug)]
pub struct CpuWork {
    /// Added to the lower levels' threads' nice value; 0: they run on the blocking pool
    /// as level 1 does.
    lower_nice: u8,
    /// The lower levels' threads, one per core, started at the first request below level
    /// 1 that level 1 is active beside (`None`: they could not be started). Work that fans
    /// out inside them (a large map's strips) stays on them.
    lower: OnceLock<Option<rayon::ThreadPool>>,
    /// When level 1 last had work, ms after `epoch` (0: never).
    top_seen_ms: AtomicU64,
    epoch: Instant,
}

impl Default for CpuWork {
    fn default() -> Self {
        CpuWork::new(DEFAULT_LOWER_NICE)
    }
}

impl CpuWork {
    pub fn new(lower_nice: u8) -> CpuWork {
        CpuWork {
            lower_nice: lower_nice.min(19),
            lower: OnceLock::new(),
            top_seen_ms: AtomicU64::new(0),
            epoch: Instant::now(),
        }
    }

    /// A level-1 request had work within [`TOP_ACTIVE`].
    fn top_active(&self) -> bool {
        let seen = self.top_seen_ms.load(Ordering::Relaxed);
        seen > 0 && self.now_ms().saturating_sub(seen) <= TOP_ACTIVE.as_millis() as u64
    }

    /// Ms since `epoch`, at least 1 (0 means never).
    fn now_ms(&self) -> u64 {
        (self.epoch.elapsed().as_millis() as u64).max(1)
    }

    /// Runs `work` off the async workers, on the threads of `priority`'s level; a panic is
    /// an internal error of this request alone.
    pub async fn run<T, F>(&self, priority: Priority, work: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        if priority == Priority::TOP {
            self.top_seen_ms.store(self.now_ms(), Ordering::Relaxed);
        }
        let lower = (priority != Priority::TOP && self.lower_nice > 0 && self.top_active())
            .then(|| self.lower_pool())
            .flatten();
        let Some(pool) = lower else {
            return tokio::task::spawn_blocking(work)
                .await
                .map_err(SeaError::internal);
        };
        let (tx, rx) = oneshot::channel();
        pool.spawn(move || {
            // A request that has gone (cancelled, past its deadline) costs nothing more.
            if !tx.is_closed() {
                let _ = tx.send(catch_unwind(AssertUnwindSafe(work)));
            }
        });
        match rx.await {
            Ok(Ok(out)) => Ok(out),
            Ok(Err(panic)) => Err(SeaError::Internal(format!(
                "a lower level's work panicked: {}",
                panic_message(&*panic)
            ))),
            Err(_) => Err(SeaError::Internal(
                "a lower level's work was dropped".into(),
            )),
        }
    }

    /// The pool, started on first use; `None` if its threads cannot be started (logged
    /// once; lower levels then run as level 1 does).
    fn lower_pool(&self) -> Option<&rayon::ThreadPool> {
        let nice = i32::from(self.lower_nice);
        self.lower
            .get_or_init(|| {
                rayon::ThreadPoolBuilder::new()
                    .thread_name(|i| format!("sea-lower-{i}"))
                    .start_handler(move |_| lower_this_thread(nice))
                    // Work is contained in `run`; anything else is logged, never an abort.
                    .panic_handler(|_| tracing::error!("a lower level's thread caught a panic"))
                    .build()
                    .inspect_err(|e| {
                        tracing::error!(error = %e, "cannot start the lower levels' threads; their work runs at the process's priority")
                    })
                    .ok()
            })
            .as_ref()
    }
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> &str {
    panic
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| panic.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("(no message)")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::thread_priority::nice_of_this_thread;

    #[cfg(target_os = "linux")]
    #[tokio::test]
    async fn lower_levels_run_at_a_lower_os_priority_beside_level_one_and_at_the_process_own_alone()
    {
        let own = nice_of_this_thread();
        let cpu = CpuWork::new(5);
        // Alone, a lower level runs at the process's priority.
        let alone = cpu.run(Priority::TOP.lower_by(1), nice_of_this_thread);
        assert_eq!(alone.await.unwrap(), own);
        // Beside level 1, lower.
        let top = cpu.run(Priority::TOP, nice_of_this_thread).await.unwrap();
        let lower = cpu.run(Priority::TOP.lower_by(1), nice_of_this_thread);
        assert_eq!(top, own);
        assert_eq!(lower.await.unwrap(), (own + 5).min(19));
        // Work fanned out from a lower level's thread stays at its priority.
        let fanned = cpu.run(Priority::TOP.lower_by(2), || {
            let (a, b) = rayon::join(nice_of_this_thread, nice_of_this_thread);
            a.min(b)
        });
        assert_eq!(fanned.await.unwrap(), (own + 5).min(19));
        // 0: every level at the process's priority.
        let off = CpuWork::new(0);
        off.run(Priority::TOP, || ()).await.unwrap();
        let off = off.run(Priority::TOP.lower_by(1), nice_of_this_thread);
        assert_eq!(off.await.unwrap(), own);
    }

    #[tokio::test]
    async fn a_panic_in_lower_level_work_is_an_error_of_its_request_and_the_pool_goes_on() {
        let (cpu, lower) = (CpuWork::default(), Priority::TOP.lower_by(1));
        cpu.run(Priority::TOP, || ()).await.unwrap();
        let e = cpu
            .run(lower, || -> u8 { panic!("boom") })
            .await
            .unwrap_err();
        assert!(
            matches!(&e, SeaError::Internal(m) if m.contains("boom")),
            "{e:?}"
        );
        assert_eq!(cpu.run(lower, || 7).await.unwrap(), 7);
    }
}
