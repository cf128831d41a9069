//! Streams of frames (a camera feeding a robot's control loop), the same for every
//! transport: a transport feeds in the [`Frame`]s it reads and reads back one [`Answered`]
//! per frame, in frame order. The rules, all here:
//!
//! - frames are numbered as they are read; a `latest_only` frame supersedes the stream's
//!   frames still queued (they are answered `Superseded`, not computed);
//! - a frame is stale `max_age` after its capture time (after its arrival when it has
//!   none): answered `Stale`, not computed (on arrival or when a model thread takes it);
//! - each frame's deadline is the engine's rule from when it was read, no later than the
//!   stream's own deadline;
//! - at most `max_inflight` frames compute at once, and no frame is read while they do;
//! - a frame's memory is held by its [`Answered`], released when the transport has built
//!   its message and drops it (one transport body carries the whole stream, so it cannot
//!   hold a reservation per message until sent); answers leave in frame order, so one that
//!   finishes early holds its memory until those before it are answered.
//!
//! A unary call's message follows the same freshness rule ([`Arrival::freshness`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime};

use futures::StreamExt as _;

use super::batcher::Freshness;
use super::budget::Reservation;
use super::pipeline::Engine;
use super::types::{PredictOptions, PredictRequest, Prediction};
use crate::error::Result;
use crate::imaging::ImageInput;

/// When a message was read, by the wall clock (echoed to clients, compared with capture
/// times) and the monotonic one (deadlines).
#[derive(Debug, Clone, Copy)]
pub struct Arrival {
    pub wall: SystemTime,
    pub at: Instant,
}

impl Arrival {
    /// Now.
    pub fn now() -> Arrival {
        Arrival {
            wall: SystemTime::now(),
            at: Instant::now(),
        }
    }

    /// A unary call's: when the transport's layer first saw the call (now outside one).
    pub fn of_call() -> Arrival {
        Arrival {
            wall: SystemTime::now(),
            at: crate::telemetry::request::arrived(),
        }
    }

    /// Stale `max_age` after `captured` (after this arrival when the frame has no capture
    /// time; a capture time in the future counts as now).
    pub fn freshness(&self, captured: Option<SystemTime>, max_age: Option<Duration>) -> Freshness {
        let stale_after = max_age.map(|max_age| {
            let age = captured
                .and_then(|c| self.wall.duration_since(c).ok())
                .unwrap_or(Duration::ZERO);
            let limit = if age <= max_age {
                self.at + (max_age - age)
            } else {
                self.at.checked_sub(age - max_age).unwrap_or(self.at)
            };
            (limit, max_age)
        });
        Freshness {
            stale_after,
            superseded: None,
        }
    }
}

/// What to compute for one message: an image and its options, for an engine.
pub struct Work {
    pub engine: Arc<Engine>,
    pub image: ImageInput,
    pub options: PredictOptions,
}

impl Work {
    /// Answers it within `deadline` while `freshness` allows.
    pub async fn predict(
        self,
        deadline: Option<Instant>,
        freshness: Freshness,
    ) -> Result<(Prediction, Reservation)> {
        let request = PredictRequest {
            image: self.image,
            options: self.options,
            deadline,
            freshness,
        };
        self.engine.predict(request).await
    }
}

/// One frame as its transport read it.
pub struct Frame<T> {
    /// What the transport carries from the frame to its answer (its id, its header).
    pub tag: T,
    /// The work, or why the frame cannot be answered (it is answered with that error, in
    /// its place).
    pub work: Result<Work>,
    /// Whether this frame supersedes the stream's frames still queued.
    pub latest_only: bool,
    /// How old the frame may be when a model thread takes it.
    pub max_age: Option<Duration>,
    /// When the camera took it, if the frame says.
    pub captured: Option<SystemTime>,
}

/// The answer to one frame.
pub struct Answered<T> {
    pub tag: T,
    /// When the frame was read and when its answer was ready.
    pub received: SystemTime,
    pub replied: SystemTime,
    pub result: Result<Prediction>,
    /// The memory the answer holds, released with it.
    pub reservation: Reservation,
}

/// One stream's settings.
#[derive(Debug, Clone, Copy)]
pub struct Stream {
    /// The stream's own deadline (a gRPC call's `grpc-timeout`), bounding every frame.
    pub deadline: Option<Instant>,
    /// Frames computed at once.
    pub max_inflight: usize,
}

impl Stream {
    /// The answers to `frames`, in their order; an error reading the transport passes
    /// through in its place.
    pub fn answers<T, E, S>(
        self,
        frames: S,
    ) -> impl futures::Stream<Item = std::result::Result<Answered<T>, E>> + Send
    where
        S: futures::Stream<Item = std::result::Result<Frame<T>, E>> + Send,
        T: Send,
        E: Send,
    {
        let latest = Arc::new(AtomicU64::new(0));
        let mut seq = 0u64;
        // The transport's request scope (its id, transport, caller), for every frame: the
        // frames are computed as the answers are polled, outside the call's own future.
        let scope = crate::telemetry::request::current();
        frames
            .map(move |frame| {
                seq += 1;
                let arrival = Arrival::now();
                if let Ok(f) = &frame
                    && f.latest_only
                {
                    latest.fetch_max(seq, Ordering::SeqCst);
                }
                let superseded = (latest.clone(), seq);
                let scope = scope.clone();
                async move {
                    let f = frame?;
                    let mut freshness = arrival.freshness(f.captured, f.max_age);
                    freshness.superseded = Some(superseded);
                    let (result, reservation) = match f.work {
                        Ok(work) => match self.answer(work, arrival, freshness, scope).await {
                            Ok((p, held)) => (Ok(p), held),
                            Err(e) => (Err(e), Reservation::default()),
                        },
                        Err(e) => (Err(e), Reservation::default()),
                    };
                    Ok(Answered {
                        tag: f.tag,
                        received: arrival.wall,
                        replied: SystemTime::now(),
                        result,
                        reservation,
                    })
                }
            })
            .buffered(self.max_inflight.max(1))
    }

    async fn answer(
        self,
        work: Work,
        arrival: Arrival,
        freshness: Freshness,
        scope: Option<Arc<crate::telemetry::request::RequestScope>>,
    ) -> Result<(Prediction, Reservation)> {
        let own = work
            .engine
            .deadline(None, arrival.at, work.options.priority);
        let deadline = match (own, self.deadline) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        match scope {
            Some(scope) => scope.run(work.predict(deadline, freshness)).await,
            None => work.predict(deadline, freshness).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::SeaError;

    fn arrival() -> Arrival {
        Arrival::now()
    }

    #[test]
    fn a_frame_without_a_capture_time_ages_from_its_arrival() {
        let a = arrival();
        let f = a.freshness(None, Some(Duration::from_millis(50)));
        assert!(f.check(a.at).is_none());
        assert!(f.check(a.at + Duration::from_millis(49)).is_none());
        match f.check(a.at + Duration::from_millis(60)) {
            Some(SeaError::Stale { age_ms, max_age_ms }) => {
                assert_eq!((age_ms, max_age_ms), (60, 50));
            }
            other => panic!("expected stale, got {other:?}"),
        }
    }

    #[test]
    fn a_frame_older_than_its_max_age_on_arrival_is_stale_at_once() {
        let a = arrival();
        let captured = a.wall - Duration::from_millis(200);
        let f = a.freshness(Some(captured), Some(Duration::from_millis(50)));
        match f.check(a.at) {
            Some(SeaError::Stale { age_ms, .. }) => assert!(age_ms >= 200, "{age_ms}"),
            other => panic!("expected stale, got {other:?}"),
        }
        // Captured 20 ms before arrival: 30 ms left.
        let f = a.freshness(
            Some(a.wall - Duration::from_millis(20)),
            Some(Duration::from_millis(50)),
        );
        assert!(f.check(a.at + Duration::from_millis(29)).is_none());
        assert!(f.check(a.at + Duration::from_millis(31)).is_some());
    }

    #[test]
    fn a_capture_time_in_the_future_counts_as_now_and_no_max_age_never_stales() {
        let a = arrival();
        let ahead = a.wall + Duration::from_secs(5);
        let f = a.freshness(Some(ahead), Some(Duration::from_millis(50)));
        assert!(f.check(a.at + Duration::from_millis(49)).is_none());
        assert!(f.check(a.at + Duration::from_millis(51)).is_some());
        let never = a.freshness(Some(a.wall - Duration::from_secs(60)), None);
        assert!(never.check(a.at + Duration::from_secs(3600)).is_none());
    }
}
