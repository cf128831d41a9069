//! The memory budget: every request reserves what it will hold — its decoded image and its
//! heatmaps as answered — before its image is decoded, from one budget the whole server
//! shares (`--memory-budget-mb`). Requests that do not fit wait in arrival order (so a large
//! one is not starved by a stream of small ones) for at most [`MEMORY_WAIT`] or their
//! deadline, then get 503 `over_budget`; one that could never fit is 413. The reservation
//! lives until the answer has been sent (`api::edge::held`), so it covers the edge's
//! serialisation and the body on its way out too — except a `PredictStream` frame's, which
//! is released once its answer message is built (one body carries the whole stream).

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::priority::{Levels, Priority};
use super::types::{HeatmapFormat, HeatmapScope};
use crate::error::{Result, SeaError};

/// Bytes per decoded pixel budgeted for, the larger of the decoders' peaks: libjpeg-turbo
/// decoding a progressive 4:4:4 JPEG in full holds every DCT coefficient (2 bytes × 3
/// components) beside its RGB output (3) — a scaled decode holds less; the pure-Rust decoders
/// hold their 8-bit RGBA output and the upright RGB copy (7).
pub const DECODE_BYTES_PER_PIXEL: u64 = 9;

/// Longest wait for memory before `over_budget`.
pub const MEMORY_WAIT: Duration = Duration::from_secs(2);

/// Accounting unit (semaphore permits are counted in KiB).
const UNIT: u64 = 1024;

/// The server's memory budget for request data: a shared part every level takes from, and
/// level 1's reserved part (empty with one level), disjoint, so no request below level 1 —
/// waiting or holding — can take what is held for level 1.
#[derive(Debug)]
pub struct MemoryBudget {
    total: u64,
    shared: Pool,
    reserved: Pool,
}

#[derive(Debug)]
struct Pool {
    units: u64,
    free: Arc<Semaphore>,
}

impl Pool {
    fn new(units: u64) -> Pool {
        Pool {
            units,
            free: Arc::new(Semaphore::new(units as usize)),
        }
    }
}

/// Takes `n` permits from the first of `pools` that has them now, else (with `until`)
/// waits on all of them and takes the first that can give them; `None` when none could.
pub(super) async fn take(
    pools: &[&Arc<Semaphore>],
    n: u32,
    until: Option<Instant>,
) -> Option<OwnedSemaphorePermit> {
    for pool in pools {
        if let Ok(permit) = Arc::clone(pool).try_acquire_many_owned(n) {
            return Some(permit);
        }
    }
    let until = until?;
    let waits = pools
        .iter()
        .map(|pool| Box::pin(Arc::clone(pool).acquire_many_owned(n)));
    match tokio::time::timeout_at(until.into(), futures::future::select_all(waits)).await {
        Ok((Ok(permit), _, _)) => Some(permit),
        _ => None,
    }
}

/// Bytes held by one request or more until their answer is dropped (clones share them).
#[derive(Debug, Clone, Default)]
pub struct Reservation {
    held: Vec<Arc<OwnedSemaphorePermit>>,
}

impl Reservation {
    /// Holds `other`'s bytes too (an answer built from several requests).
    pub fn join(&mut self, other: Reservation) {
        self.held.extend(other.held);
    }
}

impl Default for MemoryBudget {
    /// No practical limit.
    fn default() -> Self {
        MemoryBudget::new(u64::MAX)
    }
}

impl MemoryBudget {
    /// A budget of `bytes`, with no share held for level 1.
    pub fn new(bytes: u64) -> MemoryBudget {
        MemoryBudget::with_levels(bytes, &Levels::default())
    }

    /// A budget of `bytes`, a share of which only level 1 may take (`levels`' reserved
    /// percent).
    pub fn with_levels(bytes: u64, levels: &Levels) -> MemoryBudget {
        let units = (bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64);
        let reserved = levels.reserved_of(units);
        MemoryBudget {
            total: units * UNIT,
            shared: Pool::new(units - reserved),
            reserved: Pool::new(reserved),
        }
    }

    /// The budget in bytes.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Reserves `bytes` for a request of level `priority`, waiting (in arrival order) until
    /// they fit, at most [`MEMORY_WAIT`] and not past `deadline`; refuses with `TooLarge`
    /// when they exceed what one request of its level can hold (below level 1 the shared
    /// part, level 1 the whole budget) and `OverBudget` when the wait ends first. Level 1
    /// takes from whichever part has room, and a request larger than the shared part from
    /// both (the shared part first).
    pub async fn reserve(
        &self,
        bytes: u64,
        deadline: Option<Instant>,
        priority: Priority,
    ) -> Result<Reservation> {
        let top = priority == Priority::TOP;
        let largest = if top {
            self.total
        } else {
            self.shared.units * UNIT
        };
        if bytes > largest {
            let whole = if largest == self.total {
                String::new()
            } else {
                " (priority levels below 1 share the budget less --priority-reserved-percent)"
                    .to_string()
            };
            return Err(SeaError::TooLarge(format!(
                "this request needs about {} MiB of memory (its decoded image and heatmaps), \
                 more than the {} MiB one request may hold of the server's budget of {} MiB \
                 (--memory-budget-mb){whole}: send a smaller image, fewer heatmaps or a smaller \
                 heatmap_size",
                bytes >> 20,
                largest >> 20,
                self.total >> 20
            )));
        }
        let units = u32::try_from(bytes.div_ceil(UNIT).max(1)).unwrap_or(u32::MAX);
        let until = deadline.map_or(Instant::now() + MEMORY_WAIT, |d| {
            d.min(Instant::now() + MEMORY_WAIT)
        });
        let over = || SeaError::OverBudget { retry_after_s: 1 };
        let n = u64::from(units);
        if top && n > self.shared.units {
            // Larger than the shared part: all of it, and the rest from level 1's own.
            let from_shared = self.shared.units as u32;
            let mut held = Vec::with_capacity(2);
            for (pool, k) in [
                (&self.shared.free, from_shared),
                (&self.reserved.free, units - from_shared),
            ] {
                let permit = take(&[pool], k, Some(until)).await.ok_or_else(over)?;
                held.push(Arc::new(permit));
            }
            return Ok(Reservation { held });
        }
        let mut pools = vec![&self.shared.free];
        if top && n <= self.reserved.units {
            pools.push(&self.reserved.free);
        }
        let permit = take(&pools, units, Some(until)).await.ok_or_else(over)?;
        Ok(Reservation {
            held: vec![Arc::new(permit)],
        })
    }

    /// Bytes held by requests now.
    pub fn in_use(&self) -> u64 {
        let free = self.shared.free.available_permits() + self.reserved.free.available_permits();
        self.total - free as u64 * UNIT
    }
}

/// Bytes per heatmap pixel as answered: float32 values (4), their little-endian copy (4),
/// base64 (16/3) and the JSON body holding it, up to twice that while it grows (32/3).
pub const RAW_BYTES_PER_PIXEL: u64 = 24;
/// The same for PNG: the deflated data and its copies into the zlib stream and the file
/// (at most 1 + 1, as the 8-bit map and its PNG once were; a map barely compresses to less
/// than a byte a pixel only when it is noise), base64 (4/3), JSON (8/3).
pub const PNG_BYTES_PER_PIXEL: u64 = 6;
/// The same for 8-bit levels: the levels (1), base64 (4/3), JSON (8/3); a ROS 2 image
/// message's copy (1) is within that.
pub const U8_BYTES_PER_PIXEL: u64 = 5;

/// What one request will hold: its decoded image (`image` pixels) and its heatmaps of
/// `heatmap` pixels each, as answered.
pub fn request_bytes(
    image: u64,
    heatmap: u64,
    format: HeatmapFormat,
    scope: HeatmapScope,
    top_k: usize,
    text_query: bool,
) -> u64 {
    let per_heatmap = match format {
        HeatmapFormat::Raw => heatmap * RAW_BYTES_PER_PIXEL,
        HeatmapFormat::Png => heatmap * PNG_BYTES_PER_PIXEL,
        HeatmapFormat::U8 => heatmap * U8_BYTES_PER_PIXEL,
        HeatmapFormat::None => 0,
    };
    let heatmaps = match scope {
        HeatmapScope::Top1 => 1,
        HeatmapScope::All => top_k as u64,
    } + u64::from(text_query);
    image * DECODE_BYTES_PER_PIXEL + heatmaps * per_heatmap
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn reservations_wait_in_order_are_held_until_dropped_and_refused_beyond() {
        let b = Arc::new(MemoryBudget::new(10 << 20));
        let soon = Some(Instant::now() + Duration::from_millis(50));
        let a = b.reserve(6 << 20, None, Priority::TOP).await.unwrap();
        let shared = a.clone();
        assert!(matches!(
            b.reserve(6 << 20, soon, Priority::TOP).await,
            Err(SeaError::OverBudget { .. })
        ));
        // A waiting large request is served before a later small one that would fit now.
        let (b1, b2) = (b.clone(), b.clone());
        let large = tokio::spawn(async move {
            b1.reserve(8 << 20, None, Priority::TOP)
                .await
                .map(|_| Instant::now())
        });
        tokio::time::sleep(Duration::from_millis(20)).await;
        let small = tokio::spawn(async move {
            b2.reserve(1 << 20, None, Priority::TOP)
                .await
                .map(|_| Instant::now())
        });
        tokio::time::sleep(Duration::from_millis(20)).await;
        drop(a);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(
            !large.is_finished(),
            "a clone still holds the first reservation"
        );
        drop(shared);
        let (large, small) = (large.await.unwrap().unwrap(), small.await.unwrap().unwrap());
        assert!(large <= small);
        assert_eq!(b.in_use(), 0);
        assert!(matches!(
            b.reserve(11 << 20, None, Priority::TOP).await,
            Err(SeaError::TooLarge(_))
        ));
    }

    #[tokio::test]
    async fn a_joined_reservation_holds_both_until_dropped() {
        let b = MemoryBudget::new(10 << 20);
        let mut one = b.reserve(1 << 20, None, Priority::TOP).await.unwrap();
        one.join(b.reserve(2 << 20, None, Priority::TOP).await.unwrap());
        assert_eq!(b.in_use(), 3 << 20);
        drop(one);
        assert_eq!(b.in_use(), 0);
    }

    #[test]
    fn heatmaps_dominate_when_asked_for_all_as_values() {
        let fhd = 1920 * 1080;
        let png = request_bytes(fhd, fhd, HeatmapFormat::Png, HeatmapScope::Top1, 5, false);
        assert_eq!(png, fhd * 9 + fhd * 6);
        let all = request_bytes(fhd, fhd, HeatmapFormat::Raw, HeatmapScope::All, 10, true);
        assert_eq!(all, fhd * 9 + 11 * fhd * 24);
    }

    #[tokio::test]
    async fn a_share_of_the_budget_is_left_for_level_one() {
        let levels = Levels::new(2, 1, 25, &[]).unwrap();
        let b = MemoryBudget::with_levels(8 << 20, &levels);
        let two = Priority::TOP.lower_by(1);
        let _bulk = b.reserve(6 << 20, None, two).await.unwrap();
        // A level-2 request waiting for room does not take level 1's share meanwhile.
        let soon = Some(Instant::now() + Duration::from_millis(200));
        let waiting = b.reserve(1 << 20, soon, two);
        let robot = async {
            tokio::task::yield_now().await;
            b.reserve(2 << 20, Some(Instant::now()), Priority::TOP)
                .await
        };
        let (waited, robot) = tokio::join!(waiting, robot);
        assert!(matches!(waited, Err(SeaError::OverBudget { .. })));
        let _robot = robot.unwrap();
        assert!(matches!(
            b.reserve(7 << 20, None, two).await,
            Err(SeaError::TooLarge(_))
        ));
    }
}
