//! The dynamic batcher: a bounded queue in front of the model instances, with Triton's
//! semantics. A batch closes when it holds `max_batch_size` images or `max_queue_delay`
//! after its first image was enqueued, whichever comes first. The queue has one lane per
//! priority level ([`super::priority`]); a batch is filled from the highest non-empty lane
//! first, so lower levels progress whenever higher ones leave room.
//!
//! Each model instance runs on its own OS thread (never on the async workers). One thread
//! at a time forms a batch (one per side with a lower-levels instance, below): while one
//! instance computes, another forms the next. Before
//! compute, requests whose caller has gone (reply channel closed) are dropped, requests past
//! their deadline are answered with `DeadlineExceeded`, and stream frames past their
//! [`Freshness`] with `Stale` or `Superseded`.
//!
//! A level-1 image queued while every instance computes (none forms a batch) may stop the
//! newest batch that holds only lower levels ([`BatcherConfig::preempt`]): its images go
//! back to the front of their lanes, never share a batch with a level-1 image, and their
//! next batch is not stopped; the stopped batch's work is lost. Those images hold no queue
//! place any more, and the bound leaves them out.
//!
//! With a lower-levels instance ([`Batcher::start_with_lower`]) level 1 never waits for a
//! lower batch: that instance takes only levels below 1, on a thread at a lower OS priority
//! (its ONNX Runtime threads too, `model::LoadOptions::lower_instance`), and the others take
//! level 1 only; so while a robot's frame computes, a bulk batch beside it yields the cores
//! instead of taking turns with it. Each side takes the other's levels only while no
//! instance of that side is up, so a failed instance never strands a level; once the queue
//! is closed, every instance drains what is left. Only a batch on an instance that would
//! take level 1 next may be preempted, so while the lower-levels instance is up nothing is.
//!
//! Admission happens before any work: a request takes a queue [`Slot`] before its image is
//! decoded and gives it back when its job leaves the queue for a batch. So the queue bound
//! covers images being preprocessed too, and a request shed under overload costs almost
//! nothing (decoding it first would take the CPU the model needs). Levels below 1 take
//! their slots within a smaller pool as well, so a share of the queue is always left for
//! level 1; a level may have its own bound, and may wait for a place instead of being
//! refused.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};

use super::budget::take;
use super::priority::{Levels, Priority, WhenFull};
use crate::error::{Result, SeaError};
use crate::model::{Interrupt, Runner};
use crate::telemetry::{ModelMetrics, traces};
use crate::thread_priority;

/// What a request gets back from the batcher: the runner's output for its image, and how
/// the batch went.
#[derive(Debug)]
pub struct Inference<O> {
    pub output: O,
    pub queue: Duration,
    pub compute: Duration,
    pub batch_size: usize,
}

/// A place in the queue, reserved before preprocessing; the place is freed when it drops.
pub struct Slot {
    _permits: Vec<OwnedSemaphorePermit>,
}

/// How long a level that waits when full waits for a request that brings no deadline.
pub const FULL_WAIT: Duration = Duration::from_secs(5);

/// When a queued frame is no longer worth computing (robot streams).
#[derive(Debug, Clone, Default)]
pub struct Freshness {
    /// Stale after this instant (from the frame's capture time and `max_age_ms`).
    pub stale_after: Option<(Instant, Duration)>,
    /// Superseded once the stream's latest frame number passes this frame's.
    pub superseded: Option<(Arc<AtomicU64>, u64)>,
}

impl Freshness {
    /// The `sea_rejected_total` reason of a [`Freshness::check`] error.
    pub fn reason(e: &SeaError) -> &'static str {
        match e {
            SeaError::Superseded => "superseded",
            _ => "stale",
        }
    }

    /// Why the frame should not be computed at `now`, if it should not.
    pub fn check(&self, now: Instant) -> Option<SeaError> {
        if let Some((latest, seq)) = &self.superseded
            && latest.load(Ordering::SeqCst) > *seq
        {
            return Some(SeaError::Superseded);
        }
        match self.stale_after {
            Some((at, max_age)) if now > at => Some(SeaError::Stale {
                age_ms: (max_age + (now - at)).as_millis() as u64,
                max_age_ms: max_age.as_millis() as u64,
            }),
            _ => None,
        }
    }
}

/// One queued image.
pub struct Job<O> {
    /// Released when the job leaves the queue.
    pub slot: Option<Slot>,
    pub input: Vec<f32>,
    /// Its lane in the queue.
    pub priority: Priority,
    pub enqueued: Instant,
    pub deadline: Option<Instant>,
    pub freshness: Freshness,
    pub reply: oneshot::Sender<Result<Inference<O>>>,
    pub span: tracing::Span,
    /// The request's time in the queue (a child of `span`), closed when its batch starts.
    pub waiting: tracing::Span,
    /// Its batch was stopped once for level 1 ([`BatcherConfig::preempt`]): the next one
    /// holding it runs to its end.
    pub preempted: bool,
}

/// Batching knobs.
#[derive(Debug, Clone, Copy)]
pub struct BatcherConfig {
    pub max_batch_size: usize,
    pub max_queue_delay: Duration,
    pub max_queue_size: usize,
    /// The priority levels and each one's queue policy.
    pub levels: Levels,
    /// Stop a batch of lower levels computing when a level-1 image is queued and every
    /// instance computes (module docs), so lower levels still progress: a batch holding
    /// an image stopped once runs to its end. Only on instances that would take level 1
    /// next: with a lower-levels instance up, none.
    pub preempt: bool,
}

/// Which instances take batches: one that fails a batch is down while it is rebuilt; one
/// whose rebuild fails is out of service for good, and the reason is kept.
#[derive(Default)]
struct Instances {
    total: usize,
    up: AtomicUsize,
    /// The lower-levels instance is up (false when there is none).
    lower_up: AtomicBool,
    out_of_service: AtomicUsize,
    down_because: Mutex<Option<String>>,
    /// Signalled when an instance goes down or comes back.
    changed: Mutex<Option<Arc<tokio::sync::Notify>>>,
}

/// Which levels an instance takes (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    /// Every level, highest first: there is no lower-levels instance.
    All,
    /// Level 1; lower levels only while the lower-levels instance is down.
    Top,
    /// Levels below 1, on a thread at a lower OS priority; level 1 only while no other
    /// instance is up.
    Lower,
}

/// The levels an instance takes now.
#[derive(Debug, Clone, Copy)]
struct Takes {
    top: bool,
    lower: bool,
}

impl Takes {
    fn lane(self, index: usize) -> bool {
        if index == Priority::TOP.index() {
            self.top
        } else {
            self.lower
        }
    }
}

/// How a batch failed, by its `sea_inference_failures_total` kind.
enum Failure {
    /// The runner returned an error (what a stopped run returns) or the wrong outputs.
    Error(String),
    /// The runner panicked (contained).
    Panic(String),
}

impl Failure {
    fn kind(&self) -> &'static str {
        match self {
            Failure::Error(_) => "error",
            Failure::Panic(_) => "panic",
        }
    }
}

/// Tries of a rebuild after a failed batch, with the wait before each.
const REBUILD_WAITS: [Duration; 3] = [
    Duration::ZERO,
    Duration::from_millis(500),
    Duration::from_secs(2),
];

/// The queue's lanes, one per level (highest first).
struct Lanes<O> {
    lanes: Vec<VecDeque<Job<O>>>,
    /// Each level's largest batch ([`Levels::max_batch`]).
    caps: Vec<usize>,
    /// Jobs put back by a stopped batch (they hold no place: the queue bound leaves them
    /// out).
    requeued: usize,
    closed: bool,
}

/// What a forming batch holds, as far as who may join it goes: level-1 images and the
/// images their preemption stopped never share a batch.
#[derive(Default, Clone, Copy)]
struct Holds {
    top: bool,
    preempted: bool,
}

impl<O> Lanes<O> {
    fn len(&self) -> usize {
        self.lanes.iter().map(VecDeque::len).sum()
    }

    /// Jobs queued in the lanes `takes` takes.
    fn len_taken(&self, takes: Takes) -> usize {
        let lanes = self.lanes.iter().enumerate();
        lanes
            .filter(|(i, _)| takes.lane(*i))
            .map(|(_, l)| l.len())
            .sum()
    }

    /// Jobs that hold a place (the bound `max_queue_size` is on these).
    fn placed(&self) -> usize {
        self.len() - self.requeued
    }

    /// The oldest job of the highest non-empty lane.
    fn pop(&mut self) -> Option<Job<O>> {
        let job = self.lanes.iter_mut().find_map(VecDeque::pop_front)?;
        Some(self.taken(job))
    }

    /// The oldest job of the highest non-empty lane taken by `takes` whose level may join
    /// a batch of `len` that holds `holds`.
    fn pop_joining(&mut self, len: usize, holds: Holds, takes: Takes) -> Option<Job<O>> {
        let job = self
            .lanes
            .iter_mut()
            .zip(&self.caps)
            .enumerate()
            .filter(|(i, (_, cap))| takes.lane(*i) && len < **cap)
            .filter(|(i, (lane, _))| match lane.front() {
                Some(j) if j.preempted => !holds.top,
                _ => !(holds.preempted && *i == Priority::TOP.index()),
            })
            .find_map(|(_, (lane, _))| lane.pop_front())?;
        Some(self.taken(job))
    }

    fn taken(&mut self, job: Job<O>) -> Job<O> {
        if job.preempted {
            self.requeued -= 1;
        }
        job
    }
}

/// The queue the instance threads share.
struct Queue<O> {
    lanes: Mutex<Lanes<O>>,
    /// Signalled when a job is queued or the queue closes.
    queued: Condvar,
    /// Held by the thread forming a batch: one for the lower-levels instance, one for the
    /// others (they take different lanes).
    forming: [Mutex<()>; 2],
    /// Instances forming or waiting to form a batch (not computing).
    idle: AtomicUsize,
    /// Instances whose batch was asked to stop and that have not gone back to the queue.
    stopping: AtomicUsize,
    /// Each instance's batch in progress.
    computing: Vec<Arc<Computing>>,
}

impl<O> Queue<O> {
    fn lock(&self) -> MutexGuard<'_, Lanes<O>> {
        self.lanes.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// No instance forms a batch or is about to: a level-1 image queued now would wait
    /// for a batch computing.
    fn all_busy(&self) -> bool {
        self.idle.load(Ordering::SeqCst) + self.stopping.load(Ordering::SeqCst) == 0
    }

    /// Stops the batch of lower levels that started last (the least work lost), if one
    /// computing may be stopped.
    fn preempt_newest(&self) {
        let newest = self
            .computing
            .iter()
            .filter_map(|c| Some((c.lock().stoppable()?, c)))
            .max_by_key(|(started, _)| *started);
        if let Some((_, c)) = newest {
            c.preempt(&self.stopping);
        }
    }
}

/// What an instance computes now, as far as preemption cares.
struct Computing {
    /// Stops the instance's run in progress (`None`: its runner cannot be stopped).
    interrupt: Option<Arc<dyn Interrupt>>,
    state: Mutex<RunState>,
}

#[derive(Default)]
struct RunState {
    /// When a batch that may be stopped started computing (`None`: none is computing).
    preemptible: Option<Instant>,
    /// It was asked to stop.
    stopped: bool,
}

impl RunState {
    /// When the batch computing started, if it may be stopped and has not been.
    fn stoppable(&self) -> Option<Instant> {
        self.preemptible.filter(|_| !self.stopped)
    }
}

impl Computing {
    fn lock(&self) -> MutexGuard<'_, RunState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Stops the batch computing now if it may be stopped (counted in `stopping` until
    /// its instance goes back to the queue).
    fn preempt(&self, stopping: &AtomicUsize) {
        let mut state = self.lock();
        if let Some(interrupt) = &self.interrupt
            && state.stoppable().is_some()
        {
            state.stopped = true;
            stopping.fetch_add(1, Ordering::SeqCst);
            interrupt.stop();
        }
    }
}

/// The queue's places: a shared pool every level takes from and level 1's reserved pool
/// (disjoint, so a request below level 1, waiting or holding, never takes what is held for
/// level 1), and a level's own bound where its policy sets one.
struct Places {
    shared: Arc<Semaphore>,
    reserved: Arc<Semaphore>,
    per_level: Vec<Option<Arc<Semaphore>>>,
}

impl Places {
    fn new(cfg: &BatcherConfig) -> Places {
        let size = cfg.max_queue_size.max(1);
        let reserved = cfg.levels.reserved_of(size as u64) as usize;
        Places {
            shared: Arc::new(Semaphore::new(size - reserved)),
            reserved: Arc::new(Semaphore::new(reserved)),
            per_level: cfg
                .levels
                .all()
                .map(|p| {
                    let bound = cfg.levels.policy(p).max_queue_size?;
                    Some(Arc::new(Semaphore::new(bound.min(size))))
                })
                .collect(),
        }
    }
}

/// Handle to the queue; dropping it lets the instance threads finish the queue and exit.
pub struct Batcher<R: Runner> {
    queue: Arc<Queue<R::Output>>,
    places: Places,
    levels: Levels,
    max_queue_size: usize,
    instances: Arc<Instances>,
    workers: Vec<JoinHandle<()>>,
    metrics: ModelMetrics,
    max_queue_delay: Duration,
    preempt: bool,
}

impl<R: Runner> Batcher<R> {
    /// Starts one thread per runner (model instance), and returns once each one runs (with
    /// its name set, so a ready server's model threads can be seen and counted).
    pub fn start(runners: Vec<R>, cfg: BatcherConfig, metrics: ModelMetrics) -> Result<Self> {
        Self::start_with_lower(runners, None, cfg, metrics)
    }

    /// As [`Batcher::start`], with `lower` = (runner, nice): a lower-levels instance (module
    /// docs) whose thread adds `nice` to its OS priority first. Its runner should have been
    /// made on such a thread too, so that threads it started share that priority.
    pub fn start_with_lower(
        runners: Vec<R>,
        lower: Option<(R, u8)>,
        cfg: BatcherConfig,
        metrics: ModelMetrics,
    ) -> Result<Self> {
        let regular = if lower.is_some() {
            Role::Top
        } else {
            Role::All
        };
        let has_lower = lower.is_some();
        let runners: Vec<(R, Role, Option<u8>)> = runners
            .into_iter()
            .map(|r| (r, regular, None))
            .chain(lower.map(|(r, nice)| (r, Role::Lower, Some(nice))))
            .collect();
        let queue = Arc::new(Queue {
            lanes: Mutex::new(Lanes {
                lanes: cfg.levels.all().map(|_| VecDeque::new()).collect(),
                caps: cfg
                    .levels
                    .all()
                    .map(|p| cfg.levels.max_batch(p, cfg.max_batch_size))
                    .collect(),
                requeued: 0,
                closed: false,
            }),
            queued: Condvar::new(),
            forming: Default::default(),
            idle: AtomicUsize::new(0),
            stopping: AtomicUsize::new(0),
            computing: runners
                .iter()
                .map(|(r, ..)| {
                    Arc::new(Computing {
                        interrupt: r.interrupt(),
                        state: Mutex::default(),
                    })
                })
                .collect(),
        });
        metrics.create_levels(usize::from(cfg.levels.count()));
        let instances = Arc::new(Instances {
            total: runners.len(),
            up: AtomicUsize::new(runners.len()),
            lower_up: AtomicBool::new(has_lower),
            ..Default::default()
        });
        metrics.instances_up.set(runners.len() as i64);
        let mut workers = Vec::with_capacity(runners.len());
        let (running, started) = std::sync::mpsc::channel();
        // A thread that started waits on the queue until it closes: close it on failure.
        let closing = |e: SeaError| {
            queue.lock().closed = true;
            queue.queued.notify_all();
            e
        };
        for (i, (runner, role, nice)) in runners.into_iter().enumerate() {
            let worker = Worker {
                index: i,
                role,
                computing: queue.computing[i].clone(),
                was_stopped: false,
                queue: queue.clone(),
                instances: instances.clone(),
                metrics: metrics.clone(),
                cfg,
                runner,
            };
            let running = running.clone();
            let name = match role {
                Role::Lower => "sea-model-lower".to_string(),
                _ => format!("sea-model-{i}"),
            };
            let thread = std::thread::Builder::new()
                .name(name)
                .spawn(move || {
                    if let Some(nice) = nice {
                        thread_priority::lower_this_thread(nice.into());
                    }
                    let _ = running.send(());
                    worker.run()
                })
                .map_err(|e| SeaError::Internal(format!("cannot start a model thread: {e}")))
                .map_err(closing)?;
            workers.push(thread);
        }
        drop(running);
        for _ in &workers {
            started
                .recv()
                .map_err(|_| SeaError::Internal("a model thread ended as it started".into()))
                .map_err(closing)?;
        }
        Ok(Batcher {
            queue,
            places: Places::new(&cfg),
            levels: cfg.levels,
            max_queue_size: cfg.max_queue_size.max(1),
            instances,
            workers,
            metrics,
            max_queue_delay: cfg.max_queue_delay,
            preempt: cfg.preempt,
        })
    }

    /// Signals `changed` whenever an instance goes down or comes back.
    pub fn on_instances_changed(self, changed: Arc<tokio::sync::Notify>) -> Self {
        *self
            .instances
            .changed
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some(changed);
        self
    }

    /// Instances taking batches now (not rebuilding, not out of service).
    pub fn instances_up(&self) -> usize {
        self.instances.up.load(Ordering::SeqCst)
    }

    /// Reserves a place in the queue for a request of level `p`. When there is none, its
    /// level's policy says: refuse at once (`overloaded`), or wait for one until `deadline`
    /// (`deadline_exceeded`; without a deadline at most [`FULL_WAIT`], then `overloaded`).
    /// Refuses at once when every instance is out of service for good (a rebuilding one
    /// comes back, so its requests wait in the queue).
    pub async fn reserve(&self, p: Priority, deadline: Option<Instant>) -> Result<Slot> {
        let i = &self.instances;
        if i.out_of_service.load(Ordering::SeqCst) >= i.total {
            let why = i.down_because.lock().unwrap_or_else(|p| p.into_inner());
            return Err(SeaError::NotReady(format!(
                "every instance of this model is out of service: {}",
                why.as_deref().unwrap_or("unknown")
            )));
        }
        let wait = self.levels.policy(p).when_full.unwrap_or_default() == WhenFull::Wait;
        let started = Instant::now();
        let until = wait.then(|| deadline.unwrap_or(started + FULL_WAIT));
        let full = || match deadline {
            Some(_) if wait => {
                self.metrics.rejected("deadline").inc();
                SeaError::DeadlineExceeded {
                    waited_ms: started.elapsed().as_millis() as u64,
                }
            }
            _ => self.overloaded(),
        };
        let mut permits = Vec::with_capacity(2);
        if let Some(own) = self
            .places
            .per_level
            .get(p.index())
            .and_then(Option::as_ref)
        {
            permits.push(take(&[own], 1, until).await.ok_or_else(full)?);
        }
        let mut pools = vec![&self.places.shared];
        if p == Priority::TOP {
            pools.push(&self.places.reserved);
        }
        permits.push(take(&pools, 1, until).await.ok_or_else(full)?);
        Ok(Slot { _permits: permits })
    }

    fn overloaded(&self) -> SeaError {
        self.metrics.rejected("overloaded").inc();
        let retry_after_s = (self.max_queue_delay.as_secs_f64().ceil() as u32).max(1);
        SeaError::Overloaded { retry_after_s }
    }

    /// Enqueues a job in its level's lane (holding its [`Slot`], so the queue has room).
    pub fn submit(&self, job: Job<R::Output>) -> Result<()> {
        let p = job.priority;
        let mut lanes = self.queue.lock();
        if lanes.closed {
            return Err(SeaError::NotReady("the model is shutting down".into()));
        }
        if lanes.placed() >= self.max_queue_size || p.index() >= lanes.lanes.len() {
            // Only reachable with a job submitted without a slot.
            return Err(self.overloaded());
        }
        lanes.lanes[p.index()].push_back(job);
        self.metrics.queue_depth.set(lanes.len() as i64);
        self.metrics
            .level_depth(p.label())
            .set(lanes.lanes[p.index()].len() as i64);
        drop(lanes);
        // Every waiting instance: a lower-levels instance and the others take different
        // lanes (and only the one forming a batch on each side waits here).
        self.queue.queued.notify_all();
        if p == Priority::TOP && self.preempt && self.queue.all_busy() {
            // Stop a batch of lower levels, if one is computing. (An instance about to start
            // one sees this job queued: `Worker::start_computing`.)
            self.queue.preempt_newest();
        }
        Ok(())
    }

    /// Closes the queue and waits until every queued job is answered.
    pub fn shutdown(mut self) {
        self.close();
        for w in std::mem::take(&mut self.workers) {
            let _ = w.join();
        }
    }

    /// Closes the queue: the instance threads answer what is queued, then exit (and drop
    /// their sessions).
    fn close(&self) {
        self.queue.lock().closed = true;
        self.queue.queued.notify_all();
    }
}

impl<R: Runner> Drop for Batcher<R> {
    /// Dropping the handle closes the queue without waiting for the threads.
    fn drop(&mut self) {
        self.close();
    }
}

struct Worker<R: Runner> {
    /// The model instance this thread drives.
    index: usize,
    role: Role,
    /// Its batch in progress (shared with [`Batcher::submit`], which may stop it).
    computing: Arc<Computing>,
    /// Its last batch was asked to stop (it counts in `Queue::stopping` until it is back
    /// at the queue).
    was_stopped: bool,
    queue: Arc<Queue<R::Output>>,
    instances: Arc<Instances>,
    metrics: ModelMetrics,
    cfg: BatcherConfig,
    runner: R,
}

impl<R: Runner> Worker<R> {
    fn run(mut self) {
        let mut buffer = Vec::new();
        loop {
            self.queue.idle.fetch_add(1, Ordering::SeqCst);
            if std::mem::take(&mut self.was_stopped) {
                self.queue.stopping.fetch_sub(1, Ordering::SeqCst);
            }
            let next = self.next_batch();
            self.queue.idle.fetch_sub(1, Ordering::SeqCst);
            let Some(batch) = next else { return };
            if self.execute(batch, &mut buffer).is_err() && !self.rebuild() {
                // Out of service; the other instances take the queue. The last one closes
                // it and answers what is queued, so no request waits for a model forever.
                if std::mem::take(&mut self.was_stopped) {
                    self.queue.stopping.fetch_sub(1, Ordering::SeqCst);
                }
                if self.instances.out_of_service.load(Ordering::SeqCst) >= self.instances.total {
                    let mut lanes = self.queue.lock();
                    lanes.closed = true;
                    while let Some(job) = lanes.pop() {
                        let _ = job.reply.send(Err(SeaError::NotReady(
                            "every instance of this model is out of service".into(),
                        )));
                    }
                    self.metrics.queue_depth.set(0);
                }
                return;
            }
        }
    }

    /// Rebuilds the runner after a failed batch (out of service meanwhile); false when
    /// every try failed.
    fn rebuild(&mut self) -> bool {
        self.set_up(false);
        let mut last = String::new();
        for wait in REBUILD_WAITS {
            std::thread::sleep(wait);
            let runner = &mut self.runner;
            match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner.rebuild())) {
                Ok(Ok(())) => {
                    self.metrics.instance_rebuilds("ok").inc();
                    tracing::info!(
                        instance = self.index,
                        "instance rebuilt after a failed batch"
                    );
                    self.set_up(true);
                    return true;
                }
                Ok(Err(e)) => last = e.to_string(),
                Err(_) => last = "the rebuild panicked".into(),
            }
            self.metrics.instance_rebuilds("failed").inc();
        }
        tracing::error!(instance = self.index, error = %last, "instance out of service: its rebuild failed");
        *self
            .instances
            .down_because
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some(format!("its rebuild failed: {last}"));
        self.instances.out_of_service.fetch_add(1, Ordering::SeqCst);
        false
    }

    fn set_up(&self, up: bool) {
        let n = if up {
            self.instances.up.fetch_add(1, Ordering::SeqCst) + 1
        } else {
            self.instances.up.fetch_sub(1, Ordering::SeqCst) - 1
        };
        if self.role == Role::Lower {
            self.instances.lower_up.store(up, Ordering::SeqCst);
        }
        // What the other side takes changed: wake it (under the lock, so that a thread
        // about to wait has either seen the change or waits already).
        drop(self.queue.lock());
        self.queue.queued.notify_all();
        self.metrics.instances_up.set(n as i64);
        let changed = self
            .instances
            .changed
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if let Some(c) = changed.as_ref() {
            c.notify_one();
        }
    }

    /// The levels this instance takes now (module docs).
    fn takes(&self) -> Takes {
        let lower_up = self.instances.lower_up.load(Ordering::SeqCst);
        match self.role {
            Role::All => Takes {
                top: true,
                lower: true,
            },
            Role::Top => Takes {
                top: true,
                lower: !lower_up,
            },
            Role::Lower => Takes {
                top: self.instances.up.load(Ordering::SeqCst) <= usize::from(lower_up),
                lower: true,
            },
        }
    }

    /// Blocks for a first job, then gathers until the batch is full or its delay is over,
    /// each job from the highest non-empty lane it takes whose level may still join (a
    /// level's `max_batch_size`); the batch closes early when only such jobs wait. `None`
    /// when the queue is closed and holds nothing it takes.
    fn next_batch(&self) -> Option<Vec<Job<R::Output>>> {
        let side = usize::from(self.role == Role::Lower);
        let _forming = self.queue.forming[side]
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let mut lanes = self.queue.lock();
        let mut batch = Vec::with_capacity(self.cfg.max_batch_size);
        let mut close_at: Option<Instant> = None;
        // The smallest cap of the levels in the batch: none of its images is in a larger one.
        let mut limit = self.cfg.max_batch_size;
        let mut holds = Holds::default();
        while batch.len() < limit {
            // Once closed, every instance drains whatever is queued, so none is left with
            // no instance to run it (the other side's may have exited or gone down).
            let takes = match lanes.closed {
                true => Takes {
                    top: true,
                    lower: true,
                },
                false => self.takes(),
            };
            if let Some(mut job) = lanes.pop_joining(batch.len(), holds, takes) {
                job.slot = None; // out of the queue: its place is free
                self.metrics
                    .level_depth(job.priority.label())
                    .set(lanes.lanes[job.priority.index()].len() as i64);
                if let Some(job) = self.admit(job) {
                    holds.top |= job.priority == Priority::TOP;
                    holds.preempted |= job.preempted;
                    close_at.get_or_insert(job.enqueued + self.cfg.max_queue_delay);
                    limit = limit.min(lanes.caps[job.priority.index()]);
                    batch.push(job);
                }
                continue;
            }
            if !batch.is_empty() && lanes.len_taken(takes) > 0 {
                break; // what waits is for the next batch
            }
            match close_at {
                None if lanes.closed => return None,
                None => {
                    lanes = self
                        .queue
                        .queued
                        .wait(lanes)
                        .unwrap_or_else(|p| p.into_inner())
                }
                Some(_) if lanes.closed => break,
                Some(t) => {
                    let left = t.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        break;
                    }
                    lanes = self
                        .queue
                        .queued
                        .wait_timeout(lanes, left)
                        .unwrap_or_else(|p| p.into_inner())
                        .0;
                }
            }
        }
        self.metrics.queue_depth.set(lanes.len() as i64);
        Some(batch)
    }

    /// Drops jobs whose caller left and answers those past their deadline.
    fn admit(&self, job: Job<R::Output>) -> Option<Job<R::Output>> {
        if job.reply.is_closed() {
            self.metrics.rejected("cancelled").inc();
            return None;
        }
        let now = Instant::now();
        if let Some(e) = job.freshness.check(now) {
            let reason = Freshness::reason(&e);
            self.metrics.rejected(reason).inc();
            let _ = job.reply.send(Err(e));
            return None;
        }
        if job.deadline.is_some_and(|d| d <= now) {
            self.metrics.rejected("deadline").inc();
            let waited_ms = now.duration_since(job.enqueued).as_millis() as u64;
            let _ = job
                .reply
                .send(Err(SeaError::DeadlineExceeded { waited_ms }));
            return None;
        }
        Some(job)
    }

    /// Marks the batch about to run as one that may be stopped, or not. A level-1 image
    /// already queued that no other instance will take stops it at once: [`Batcher::submit`]
    /// may have looked at this instance before it was marked.
    fn start_computing(&self, preemptible: bool) {
        let mut state = self.computing.lock();
        if let Some(interrupt) = &self.computing.interrupt {
            interrupt.reset();
        }
        *state = RunState {
            preemptible: preemptible.then(Instant::now),
            stopped: false,
        };
        drop(state);
        if preemptible
            && self.queue.all_busy()
            && !self.queue.lock().lanes[Priority::TOP.index()].is_empty()
        {
            self.computing.preempt(&self.queue.stopping);
        }
    }

    /// The batch is over; true when it was asked to stop.
    fn stop_computing(&mut self) -> bool {
        let stopped = std::mem::take(&mut *self.computing.lock()).stopped;
        self.was_stopped |= stopped;
        stopped
    }

    /// Puts a stopped batch's images back at the front of their lanes, in their order,
    /// marked so that their next batch runs to its end.
    fn requeue(&self, batch: Vec<Job<R::Output>>) {
        self.metrics.preempted_batches.inc();
        tracing::debug!(
            batch = batch.len(),
            instance = self.index,
            "batch stopped for level 1"
        );
        let mut lanes = self.queue.lock();
        for mut job in batch.into_iter().rev() {
            job.preempted = true;
            job.waiting = tracing::info_span!(parent: &job.span, "queue");
            let p = job.priority;
            lanes.lanes[p.index()].push_front(job);
            lanes.requeued += 1;
            self.metrics
                .level_depth(p.label())
                .set(lanes.lanes[p.index()].len() as i64);
        }
        self.metrics.queue_depth.set(lanes.len() as i64);
        drop(lanes);
        self.queue.queued.notify_all();
    }

    /// Runs one batch; a failure, or a panic of the runner (contained here, so the instance
    /// and its thread go on with the next batch), is a [`Failure`].
    fn run_batch(
        &mut self,
        buffer: &[f32],
        n: usize,
    ) -> std::result::Result<Vec<R::Output>, Failure> {
        let runner = &mut self.runner;
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner.run(buffer, n)));
        match ran {
            Ok(Ok(outputs)) if outputs.len() == n => Ok(outputs),
            Ok(Ok(outputs)) => Err(Failure::Error(format!(
                "the model returned {} outputs for a batch of {n}",
                outputs.len()
            ))),
            Ok(Err(e)) => Err(Failure::Error(e.to_string())),
            Err(panic) => {
                let cause = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown cause".into());
                Err(Failure::Panic(format!("the model panicked: {cause}")))
            }
        }
    }

    /// Runs one batch and answers its requests; Err when the model failed on it.
    fn execute(&mut self, batch: Vec<Job<R::Output>>, buffer: &mut Vec<f32>) -> Result<(), ()> {
        // Callers may have left, or deadlines passed, while the batch was forming.
        let mut batch: Vec<_> = batch.into_iter().filter_map(|j| self.admit(j)).collect();
        if batch.is_empty() {
            return Ok(());
        }
        let n = batch.len();
        // One span per batch, linked to (not parented by) every request it carries.
        let span = tracing::info_span!(
            parent: None,
            "batch",
            batch_size = n,
            instance = self.index,
            inference_ms = tracing::field::Empty,
            preempted = tracing::field::Empty,
        );
        for job in &mut batch {
            traces::link(&span, &job.span);
            job.waiting = tracing::Span::none();
        }
        let _entered = span.enter();
        buffer.clear();
        for job in &batch {
            buffer.extend_from_slice(&job.input);
        }
        // Only a batch on an instance that would take level 1 next: stopping the lower-levels
        // instance's batch frees nothing for level 1 while another instance is up.
        let preemptible = self.cfg.preempt
            && self.takes().top
            && batch
                .iter()
                .all(|j| j.priority != Priority::TOP && !j.preempted);
        self.start_computing(preemptible);
        let started = Instant::now();
        let result = self.run_batch(buffer, n);
        let compute = started.elapsed();
        span.record("inference_ms", compute.as_secs_f64() * 1e3);
        // A stopped run returns the runner's error (a panic is a failure all the same).
        if self.stop_computing() && matches!(result, Err(Failure::Error(_))) {
            span.record("preempted", true);
            self.requeue(batch);
            return Ok(());
        }
        self.metrics
            .inference_seconds
            .observe(compute.as_secs_f64());
        self.metrics.batch_size.observe(n as f64);
        match result {
            Ok(outputs) => {
                for (job, output) in batch.into_iter().zip(outputs) {
                    let queue = started.duration_since(job.enqueued);
                    self.metrics.queue_seconds.observe(queue.as_secs_f64());
                    self.metrics
                        .level_queue_seconds(job.priority.label())
                        .observe(queue.as_secs_f64());
                    job.span.in_scope(|| {
                        tracing::debug!(batch = n, queue_ms = queue.as_secs_f64() * 1e3, "computed")
                    });
                    let _ = job.reply.send(Ok(Inference {
                        output,
                        queue,
                        compute,
                        batch_size: n,
                    }));
                }
                Ok(())
            }
            Err(failure) => {
                self.metrics.inference_failures(failure.kind()).inc();
                let (Failure::Error(cause) | Failure::Panic(cause)) = failure;
                let e = SeaError::InferenceFailed(cause);
                tracing::error!(error = %e, batch = n, instance = self.index, "inference failed");
                for job in batch {
                    let _ = job.reply.send(Err(e.clone()));
                }
                Err(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::priority::QueuePolicy;

    /// Echoes each image's first value; fails or panics on a batch holding a marker.
    struct Faulty;

    const FAIL: f32 = -1.0;
    const PANIC: f32 = -2.0;

    impl Runner for Faulty {
        type Output = f32;

        fn input_len(&self) -> usize {
            1
        }

        fn run(&mut self, input: &[f32], _batch: usize) -> Result<Vec<f32>> {
            if input.contains(&PANIC) {
                panic!("injected panic");
            }
            if input.contains(&FAIL) {
                return Err(SeaError::Internal("injected failure".into()));
            }
            Ok(input.to_vec())
        }
    }

    async fn submit<R: Runner<Output = f32>>(
        b: &Batcher<R>,
        value: f32,
    ) -> oneshot::Receiver<Result<Inference<f32>>> {
        submit_at(b, value, Priority::TOP).await
    }

    async fn submit_at<R: Runner<Output = f32>>(
        b: &Batcher<R>,
        value: f32,
        priority: Priority,
    ) -> oneshot::Receiver<Result<Inference<f32>>> {
        let (reply, rx) = oneshot::channel();
        b.submit(Job {
            slot: Some(b.reserve(priority, None).await.unwrap()),
            input: vec![value],
            priority,
            enqueued: Instant::now(),
            deadline: None,
            freshness: Freshness::default(),
            reply,
            span: tracing::Span::none(),
            waiting: tracing::Span::none(),
            preempted: false,
        })
        .unwrap();
        rx
    }

    #[tokio::test]
    async fn a_failing_or_panicking_batch_fails_alone_and_the_instance_goes_on() {
        let metrics = ModelMetrics::detached();
        let cfg = BatcherConfig {
            max_batch_size: 4,
            max_queue_delay: Duration::from_millis(200),
            max_queue_size: 16,
            levels: Levels::default(),
            preempt: true,
        };
        let b = Batcher::start(vec![Faulty], cfg, metrics.clone()).unwrap();
        for marker in [PANIC, FAIL] {
            // Three jobs in one batch (the batch waits 200 ms for more), one of them bad.
            let rxs = [
                submit(&b, 1.0).await,
                submit(&b, marker).await,
                submit(&b, 3.0).await,
            ];
            for rx in rxs {
                match rx.await.unwrap() {
                    Err(SeaError::InferenceFailed(cause)) => {
                        assert!(cause.contains("injected"), "{cause}")
                    }
                    other => panic!("expected inference_failed, got {other:?}"),
                }
            }
            // The same (only) instance answers the next batch.
            let ok = submit(&b, 7.0).await.await.unwrap().unwrap();
            assert_eq!(ok.output, 7.0);
        }
        for kind in ["panic", "error"] {
            let n = metrics.inference_failures(kind).get();
            assert_eq!(n, 1, "{kind}");
        }
        // Each failure rebuilt the instance, which is back in service.
        assert_eq!(metrics.instance_rebuilds("ok").get(), 2);
        assert_eq!((b.instances_up(), metrics.instances_up.get()), (1, 1));
        b.shutdown();
    }

    /// Fails every batch, and cannot be rebuilt.
    struct Broken;

    impl Runner for Broken {
        type Output = f32;

        fn input_len(&self) -> usize {
            1
        }

        fn run(&mut self, _: &[f32], _: usize) -> Result<Vec<f32>> {
            Err(SeaError::Internal("broken".into()))
        }

        fn rebuild(&mut self) -> Result<()> {
            Err(SeaError::Bundle(
                "vision.onnx: missing from the bundle".into(),
            ))
        }
    }

    #[tokio::test]
    async fn an_instance_that_cannot_be_rebuilt_goes_out_of_service() {
        let metrics = ModelMetrics::detached();
        let cfg = BatcherConfig {
            max_batch_size: 1,
            max_queue_delay: Duration::ZERO,
            max_queue_size: 4,
            levels: Levels::default(),
            preempt: true,
        };
        let b = Batcher::start(vec![Broken], cfg, metrics.clone()).unwrap();
        let rx = submit(&b, 1.0).await;
        assert!(matches!(
            rx.await.unwrap(),
            Err(SeaError::InferenceFailed(_))
        ));
        // After three tries over 2.5 s, out of service for good, with why.
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            match b.reserve(Priority::TOP, None).await {
                Err(SeaError::NotReady(why)) if why.contains("missing from the bundle") => break,
                // (Still rebuilding: its requests would wait.)
                Ok(_) => {}
                Err(e) => panic!("{e}"),
            }
            assert!(Instant::now() < until, "never out of service");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert_eq!(metrics.instance_rebuilds("failed").get(), 3);
        assert_eq!(metrics.instances_up.get(), 0);
        b.shutdown();
    }

    /// Records each batch's values and size; the first batch blocks until the gate opens.
    struct Gated {
        started: std::sync::mpsc::Sender<()>,
        gate: Arc<(Mutex<bool>, Condvar)>,
        seen: Arc<Mutex<Vec<f32>>>,
        sizes: Arc<Mutex<Vec<usize>>>,
    }

    impl Runner for Gated {
        type Output = f32;

        fn input_len(&self) -> usize {
            1
        }

        fn run(&mut self, input: &[f32], _: usize) -> Result<Vec<f32>> {
            let _ = self.started.send(());
            let (open, changed) = &*self.gate;
            let mut open = open.lock().unwrap();
            while !*open {
                open = changed.wait(open).unwrap();
            }
            self.seen.lock().unwrap().extend_from_slice(input);
            self.sizes.lock().unwrap().push(input.len());
            Ok(input.to_vec())
        }
    }

    struct Held {
        batcher: Batcher<Gated>,
        _first: oneshot::Receiver<Result<Inference<f32>>>,
        gate: Arc<(Mutex<bool>, Condvar)>,
        seen: Arc<Mutex<Vec<f32>>>,
        sizes: Arc<Mutex<Vec<usize>>>,
    }

    impl Held {
        /// A batcher whose only instance is busy with a first job (0.0).
        async fn start(levels: Levels, max_queue_size: usize, max_batch_size: usize) -> Held {
            let (started, busy) = std::sync::mpsc::channel();
            let gate = Arc::new((Mutex::new(false), Condvar::new()));
            let seen = Arc::new(Mutex::new(Vec::new()));
            let sizes = Arc::new(Mutex::new(Vec::new()));
            let runner = Gated {
                started,
                gate: gate.clone(),
                seen: seen.clone(),
                sizes: sizes.clone(),
            };
            let cfg = BatcherConfig {
                max_batch_size,
                max_queue_delay: Duration::ZERO,
                max_queue_size,
                levels,
                preempt: true,
            };
            let batcher = Batcher::start(vec![runner], cfg, ModelMetrics::detached()).unwrap();
            let first = submit(&batcher, 0.0).await;
            busy.recv().unwrap();
            Held {
                batcher,
                _first: first,
                gate,
                seen,
                sizes,
            }
        }

        fn open(&self) {
            *self.gate.0.lock().unwrap() = true;
            self.gate.1.notify_all();
        }
    }

    #[tokio::test]
    async fn batches_take_the_highest_level_first_and_lower_levels_still_progress() {
        let levels = Levels::new(3, 1, 25, &[]).unwrap();
        let h = Held::start(levels, 16, 1).await;
        let (one, two, three) = (
            Priority::TOP,
            Priority::TOP.lower_by(1),
            Priority::TOP.lower_by(2),
        );
        let mut answers = Vec::new();
        for (value, p) in [
            (30.0, three),
            (20.0, two),
            (10.0, one),
            (21.0, two),
            (11.0, one),
        ] {
            answers.push(submit_at(&h.batcher, value, p).await);
        }
        h.open();
        for rx in answers {
            rx.await.unwrap().unwrap();
        }
        // Level 1 first, each level in arrival order, and the lowest level was answered.
        assert_eq!(*h.seen.lock().unwrap(), [0.0, 10.0, 11.0, 20.0, 21.0, 30.0]);
        h.batcher.shutdown();
    }

    #[tokio::test]
    async fn an_image_joins_only_batches_within_its_level_max_batch_size() {
        let small = QueuePolicy::parse_flag("2:max_batch_size=2").unwrap().1;
        let levels = Levels::new(2, 1, 25, &[(2, small)]).unwrap();
        let h = Held::start(levels, 16, 4).await;
        let two = Priority::TOP.lower_by(1);
        let mut answers = Vec::new();
        for (value, p) in [
            (20.0, two),
            (10.0, Priority::TOP),
            (21.0, two),
            (11.0, Priority::TOP),
            (22.0, two),
            (12.0, Priority::TOP),
        ] {
            answers.push(submit_at(&h.batcher, value, p).await);
        }
        h.open();
        for rx in answers {
            rx.await.unwrap().unwrap();
        }
        // Level 1's three fill a batch that level 2 (batches of at most 2) does not join;
        // level 2 then goes two at a time.
        assert_eq!(
            *h.seen.lock().unwrap(),
            [0.0, 10.0, 11.0, 12.0, 20.0, 21.0, 22.0]
        );
        assert_eq!(*h.sizes.lock().unwrap(), [1, 3, 2, 1]);
        h.batcher.shutdown();
    }

    #[tokio::test]
    async fn a_batch_grows_no_larger_than_the_smallest_cap_of_the_levels_in_it() {
        let small = QueuePolicy::parse_flag("2:max_batch_size=2").unwrap().1;
        let levels = Levels::new(3, 1, 25, &[(2, small)]).unwrap();
        let h = Held::start(levels, 16, 4).await;
        let (two, three) = (Priority::TOP.lower_by(1), Priority::TOP.lower_by(2));
        let mut answers = Vec::new();
        for (value, p) in [
            (10.0, Priority::TOP),
            (20.0, two),
            (30.0, three),
            (31.0, three),
            (32.0, three),
        ] {
            answers.push(submit_at(&h.batcher, value, p).await);
        }
        h.open();
        for rx in answers {
            rx.await.unwrap().unwrap();
        }
        // Level 3 (the model's 4) may not join a batch holding level 2's image (at most 2).
        assert_eq!(*h.sizes.lock().unwrap(), [1, 2, 3]);
        h.batcher.shutdown();
    }

    #[tokio::test]
    async fn a_flood_below_level_one_leaves_its_reserved_places() {
        let levels = Levels::new(2, 1, 25, &[]).unwrap();
        let h = Held::start(levels, 4, 1).await;
        let two = Priority::TOP.lower_by(1);
        // 4 places, 1 of them level 1's: level 2 gets 3.
        let mut flood = Vec::new();
        for _ in 0..3 {
            flood.push(h.batcher.reserve(two, None).await.unwrap());
        }
        assert!(matches!(
            h.batcher.reserve(two, None).await,
            Err(SeaError::Overloaded { .. })
        ));
        let robot = h.batcher.reserve(Priority::TOP, None).await.unwrap();
        assert!(matches!(
            h.batcher.reserve(Priority::TOP, None).await,
            Err(SeaError::Overloaded { .. })
        ));
        drop((robot, flood));
        h.open();
        h.batcher.shutdown();
    }

    #[tokio::test]
    async fn a_level_that_waits_when_full_waits_for_a_place_until_its_deadline() {
        let wait = QueuePolicy::parse_flag("2:max_queue_size=1,when_full=wait")
            .unwrap()
            .1;
        let levels = Levels::new(2, 1, 25, &[(2, wait)]).unwrap();
        let h = Held::start(levels, 8, 1).await;
        let two = Priority::TOP.lower_by(1);
        let first = h.batcher.reserve(two, None).await.unwrap();
        let soon = Instant::now() + Duration::from_millis(50);
        assert!(matches!(
            h.batcher.reserve(two, Some(soon)).await,
            Err(SeaError::DeadlineExceeded { .. })
        ));
        // Level 1 is not held by level 2's bound.
        let _robot = h.batcher.reserve(Priority::TOP, None).await.unwrap();
        // A waiting request gets the place once it is given back.
        let (tx, got) = tokio::sync::oneshot::channel();
        let waiting = async {
            let slot = h.batcher.reserve(two, None).await;
            let _ = tx.send(slot.is_ok());
        };
        let release = async {
            tokio::task::yield_now().await;
            drop(first);
        };
        tokio::join!(waiting, release);
        assert!(got.await.unwrap());
        h.open();
        h.batcher.shutdown();
    }

    /// Each run's values and whether it completed.
    type Runs = Arc<Mutex<Vec<(Vec<f32>, bool)>>>;

    /// Values of 20 and above block until the gate opens or the run is stopped; each run
    /// is recorded.
    struct Stoppable {
        started: std::sync::mpsc::Sender<()>,
        gate: Arc<Gate>,
        runs: Runs,
    }

    /// (open, stopped)
    #[derive(Default)]
    struct Gate(Mutex<(bool, bool)>, Condvar);

    impl Interrupt for Gate {
        fn stop(&self) {
            self.0.lock().unwrap().1 = true;
            self.1.notify_all();
        }

        fn reset(&self) {
            self.0.lock().unwrap().1 = false;
        }
    }

    impl Runner for Stoppable {
        type Output = f32;

        fn input_len(&self) -> usize {
            1
        }

        fn run(&mut self, input: &[f32], _: usize) -> Result<Vec<f32>> {
            if input.iter().all(|v| *v >= 20.0) {
                let _ = self.started.send(());
                let mut state = self.gate.0.lock().unwrap();
                while !state.0 && !state.1 {
                    state = self.gate.1.wait(state).unwrap();
                }
                if state.1 {
                    self.runs.lock().unwrap().push((input.to_vec(), false));
                    return Err(SeaError::Internal("stopped".into()));
                }
            }
            self.runs.lock().unwrap().push((input.to_vec(), true));
            Ok(input.to_vec())
        }

        fn interrupt(&self) -> Option<Arc<dyn Interrupt>> {
            Some(self.gate.clone())
        }
    }

    #[tokio::test]
    async fn a_level_one_image_stops_a_lower_batch_once_and_the_stopped_images_run_again() {
        let levels = Levels::new(2, 1, 25, &[]).unwrap();
        let (started, busy) = std::sync::mpsc::channel();
        let gate = Arc::new(Gate::default());
        let runs = Arc::new(Mutex::new(Vec::new()));
        let runner = Stoppable {
            started,
            gate: gate.clone(),
            runs: runs.clone(),
        };
        let cfg = BatcherConfig {
            max_batch_size: 4,
            max_queue_delay: Duration::ZERO,
            max_queue_size: 16,
            levels,
            preempt: true,
        };
        let metrics = ModelMetrics::detached();
        let b = Batcher::start(vec![runner], cfg, metrics.clone()).unwrap();
        let two = Priority::TOP.lower_by(1);
        let running = || busy.recv_timeout(Duration::from_secs(10)).is_ok();
        let bulk = submit_at(&b, 20.0, two).await;
        assert!(
            running(),
            "level 2's batch computes, the only instance is busy"
        );
        let robot = submit(&b, 10.0).await;
        // In a batch of its own: the image it stopped does not join it.
        assert_eq!(robot.await.unwrap().unwrap().output, 10.0);
        assert!(
            running(),
            "the stopped image runs again, after level 1's batch (and may not be stopped twice)"
        );
        let second = submit(&b, 11.0).await;
        gate.0.lock().unwrap().0 = true;
        gate.1.notify_all();
        assert_eq!(bulk.await.unwrap().unwrap().output, 20.0);
        assert_eq!(second.await.unwrap().unwrap().output, 11.0);
        assert_eq!(
            *runs.lock().unwrap(),
            [
                (vec![20.0], false),
                (vec![10.0], true),
                (vec![20.0], true),
                (vec![11.0], true)
            ]
        );
        assert_eq!(metrics.preempted_batches.get(), 1);
        assert_eq!(metrics.inference_failures("error").get(), 0);
        b.shutdown();
    }

    /// A gate a runner waits at until it opens.
    type OpenGate = Arc<(Mutex<bool>, Condvar)>;

    /// Says a run started, then waits until the gate opens.
    type StartGate = (std::sync::mpsc::Sender<()>, OpenGate);

    /// Answers each image with the OS nice value of the thread that ran it; with `gate`,
    /// waits until it opens (and says it started); with `broken`, fails every run and
    /// rebuild. Counts the stops asked of it (and ignores them).
    struct Niceness {
        gate: Option<StartGate>,
        broken: bool,
        stops: Arc<StopCount>,
    }

    #[derive(Default)]
    struct StopCount(AtomicUsize);

    impl Interrupt for StopCount {
        fn stop(&self) {
            self.0.fetch_add(1, Ordering::SeqCst);
        }

        fn reset(&self) {}
    }

    impl Runner for Niceness {
        type Output = f32;

        fn input_len(&self) -> usize {
            1
        }

        fn run(&mut self, _: &[f32], batch: usize) -> Result<Vec<f32>> {
            if self.broken {
                return Err(SeaError::Internal("broken".into()));
            }
            if let Some((started, gate)) = &self.gate {
                let _ = started.send(());
                let (open, changed) = &**gate;
                let mut open = open.lock().unwrap();
                while !*open {
                    open = changed.wait(open).unwrap();
                }
            }
            let nice = thread_priority::nice_of_this_thread() as f32;
            Ok(vec![nice; batch])
        }

        fn rebuild(&mut self) -> Result<()> {
            match self.broken {
                true => Err(SeaError::Bundle("broken for good".into())),
                false => Ok(()),
            }
        }

        fn interrupt(&self) -> Option<Arc<dyn Interrupt>> {
            Some(self.stops.clone())
        }
    }

    /// A gated runner, the channel that says it started and its gate.
    fn gated() -> (Niceness, std::sync::mpsc::Receiver<()>, OpenGate) {
        let (started, busy) = std::sync::mpsc::channel();
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let runner = Niceness {
            gate: Some((started, gate.clone())),
            ..free()
        };
        (runner, busy, gate)
    }

    fn open(gate: &(Mutex<bool>, Condvar)) {
        *gate.0.lock().unwrap() = true;
        gate.1.notify_all();
    }

    fn two_levels() -> BatcherConfig {
        BatcherConfig {
            max_batch_size: 4,
            max_queue_delay: Duration::ZERO,
            max_queue_size: 16,
            levels: Levels::new(2, 1, 25, &[]).unwrap(),
            preempt: true,
        }
    }

    fn free() -> Niceness {
        Niceness {
            gate: None,
            broken: false,
            stops: Arc::default(),
        }
    }

    fn broken() -> Niceness {
        Niceness {
            broken: true,
            ..free()
        }
    }

    /// The nice value a lower-levels instance lowered by 6 runs at.
    fn lowered() -> i32 {
        let own = thread_priority::nice_of_this_thread();
        if cfg!(target_os = "linux") {
            (own + 6).min(19)
        } else {
            own
        }
    }

    /// A free instance and a gated lower-levels one (lowered by 6), two levels.
    fn beside_a_gated_lower_instance()
    -> (Batcher<Niceness>, std::sync::mpsc::Receiver<()>, OpenGate) {
        let (lower, busy, gate) = gated();
        let metrics = ModelMetrics::detached();
        let b = Batcher::start_with_lower(vec![free()], Some((lower, 6)), two_levels(), metrics);
        (b.unwrap(), busy, gate)
    }

    #[tokio::test]
    async fn a_lower_levels_instance_runs_lower_levels_at_its_priority_while_level_one_runs_beside_it()
     {
        let own = thread_priority::nice_of_this_thread() as f32;
        let (b, busy, gate) = beside_a_gated_lower_instance();
        assert_eq!(b.instances_up(), 2);
        let level2 = Priority::TOP.lower_by(1);
        // A lower batch computing on the lower-levels instance...
        let bulk = submit_at(&b, 0.0, level2).await;
        busy.recv_timeout(Duration::from_secs(10))
            .expect("the lower instance took it");
        // ...does not hold level 1 up: the other instance answers it, at the process's own
        // priority.
        let frame = tokio::time::timeout(Duration::from_secs(10), submit(&b, 0.0).await)
            .await
            .expect("level 1 answered while a lower batch computes")
            .unwrap()
            .unwrap();
        assert_eq!(frame.output, own, "level 1 at the process's priority");
        // Another lower image waits for the lower instance, though the other one is free.
        let bulk2 = submit_at(&b, 0.0, level2).await;
        open(&gate);
        for bulk in [bulk, bulk2] {
            let bulk = bulk.await.unwrap().unwrap();
            assert_eq!(
                bulk.output,
                lowered() as f32,
                "lower levels at the instance's priority"
            );
        }
        // With both idle, level 1 still goes to the other instance, every time.
        for _ in 0..4 {
            assert_eq!(submit(&b, 0.0).await.await.unwrap().unwrap().output, own);
        }
        b.shutdown();
    }

    #[tokio::test]
    async fn while_the_lower_levels_instance_is_up_a_level_one_image_stops_nothing() {
        let (top, top_busy, top_gate) = gated();
        let (lower, lower_busy, lower_gate) = gated();
        let lower_stops = lower.stops.clone();
        let metrics = ModelMetrics::detached();
        let b =
            Batcher::start_with_lower(vec![top], Some((lower, 6)), two_levels(), metrics.clone())
                .unwrap();
        // Both instances computing: level 1 on one, level 2 on the lower-levels one.
        let first = submit(&b, 0.0).await;
        top_busy.recv_timeout(Duration::from_secs(10)).unwrap();
        let bulk = submit_at(&b, 0.0, Priority::TOP.lower_by(1)).await;
        lower_busy.recv_timeout(Duration::from_secs(10)).unwrap();
        // A level-1 image queued now waits for the first, not for the lower batch: stopping
        // that batch would free nothing for it.
        let second = submit(&b, 0.0).await;
        assert_eq!(
            lower_stops.0.load(Ordering::SeqCst),
            0,
            "the lower batch was asked to stop"
        );
        open(&top_gate);
        open(&lower_gate);
        for rx in [first, bulk, second] {
            rx.await.unwrap().unwrap();
        }
        assert_eq!(metrics.preempted_batches.get(), 0);
        b.shutdown();
    }

    #[tokio::test]
    async fn once_closed_every_instance_drains_what_is_queued() {
        let own = thread_priority::nice_of_this_thread() as f32;
        let (b, busy, gate) = beside_a_gated_lower_instance();
        let level2 = Priority::TOP.lower_by(1);
        let computing = submit_at(&b, 0.0, level2).await;
        busy.recv_timeout(Duration::from_secs(10)).unwrap();
        let queued = submit_at(&b, 0.0, level2).await;
        // Closed while the lower instance computes: the other one answers the queued image
        // (the lower one might fail its batch and go out of service next).
        drop(b);
        let queued = tokio::time::timeout(Duration::from_secs(10), queued)
            .await
            .expect("answered at close")
            .unwrap()
            .unwrap();
        assert_eq!(queued.output, own);
        open(&gate);
        computing.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn while_no_other_instance_is_up_the_lower_levels_instance_takes_level_one() {
        let metrics = ModelMetrics::detached();
        let b = Batcher::start_with_lower(vec![broken()], Some((free(), 6)), two_levels(), metrics)
            .unwrap();
        let first = submit(&b, 0.0).await.await.unwrap();
        assert!(
            matches!(first, Err(SeaError::InferenceFailed(_))),
            "{first:?}"
        );
        // The other instance is rebuilding, then out of service: level 1 runs on the lower
        // instance, at its priority.
        let next = tokio::time::timeout(Duration::from_secs(10), submit(&b, 0.0).await)
            .await
            .expect("level 1 answered without its instance")
            .unwrap()
            .unwrap();
        assert_eq!(next.output, lowered() as f32);
        b.shutdown();
    }

    #[tokio::test]
    async fn when_the_lower_levels_instance_is_out_of_service_the_others_take_its_levels() {
        let own = thread_priority::nice_of_this_thread();
        let metrics = ModelMetrics::detached();
        let b = Batcher::start_with_lower(
            vec![free()],
            Some((broken(), 6)),
            two_levels(),
            metrics.clone(),
        )
        .unwrap();
        let level2 = Priority::TOP.lower_by(1);
        let first = submit_at(&b, 0.0, level2).await.await.unwrap();
        assert!(
            matches!(first, Err(SeaError::InferenceFailed(_))),
            "{first:?}"
        );
        // While it is rebuilt, and after it went out of service for good, level 2 is
        // answered by the other instance.
        for _ in 0..2 {
            let next =
                tokio::time::timeout(Duration::from_secs(10), submit_at(&b, 0.0, level2).await)
                    .await
                    .expect("level 2 answered without its instance")
                    .unwrap()
                    .unwrap();
            assert_eq!(next.output, own as f32);
        }
        let until = Instant::now() + Duration::from_secs(10);
        while metrics.instance_rebuilds("failed").get() < 3 {
            assert!(Instant::now() < until, "never out of service");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let last = submit_at(&b, 0.0, level2).await.await.unwrap().unwrap();
        assert_eq!(last.output, own as f32);
        assert_eq!(b.instances_up(), 1);
        b.shutdown();
    }
}
