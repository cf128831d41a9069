//! The dynamic batcher: a bounded queue in front of the model instances, with Triton's
//! semantics. A batch closes when it holds `max_batch_size` images or `max_queue_delay`
//! after its first image was enqueued, whichever comes first.
//!
//! Each model instance runs on its own OS thread (never on the async workers). The threads
//! share the queue's receiver behind a mutex: while one instance computes, another forms
//! the next batch. Before compute, requests whose caller has gone (reply channel closed)
//! are dropped, requests past their deadline are answered with `DeadlineExceeded`, and
//! stream frames past their [`Freshness`] with `Stale` or `Superseded`.
//!
//! Admission happens before any work: a request takes a queue [`Slot`] before its image is
//! decoded and gives it back when its job leaves the queue for a batch. So the queue bound
//! covers images being preprocessed too, and a request shed under overload costs almost
//! nothing (decoding it first would take the CPU the model needs).

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::error::{Result, SeaError};
use crate::model::Runner;
use crate::telemetry::{ModelMetrics, traces};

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
    _permit: tokio::sync::OwnedSemaphorePermit,
}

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
    pub enqueued: Instant,
    pub deadline: Option<Instant>,
    pub freshness: Freshness,
    pub reply: oneshot::Sender<Result<Inference<O>>>,
    pub span: tracing::Span,
    /// The request's time in the queue (a child of `span`), closed when its batch starts.
    pub waiting: tracing::Span,
}

/// Batching knobs.
#[derive(Debug, Clone, Copy)]
pub struct BatcherConfig {
    pub max_batch_size: usize,
    pub max_queue_delay: Duration,
    pub max_queue_size: usize,
}

/// Which instances take batches: one that fails a batch is down while it is rebuilt; one
/// whose rebuild fails is out of service for good, and the reason is kept.
#[derive(Default)]
struct Instances {
    total: usize,
    up: AtomicUsize,
    out_of_service: AtomicUsize,
    down_because: Mutex<Option<String>>,
    /// Signalled when an instance goes down or comes back.
    changed: Mutex<Option<Arc<tokio::sync::Notify>>>,
}

/// Tries of a rebuild after a failed batch, with the wait before each.
const REBUILD_WAITS: [Duration; 3] = [
    Duration::ZERO,
    Duration::from_millis(500),
    Duration::from_secs(2),
];

/// Handle to the queue; dropping it lets the instance threads finish the queue and exit.
pub struct Batcher<R: Runner> {
    tx: SyncSender<Job<R::Output>>,
    slots: Arc<tokio::sync::Semaphore>,
    depth: Arc<AtomicUsize>,
    instances: Arc<Instances>,
    workers: Vec<JoinHandle<()>>,
    metrics: ModelMetrics,
    max_queue_delay: Duration,
}

impl<R: Runner> Batcher<R> {
    /// Starts one thread per runner (model instance), and returns once each one runs (with
    /// its name set, so a ready server's model threads can be seen and counted).
    pub fn start(runners: Vec<R>, cfg: BatcherConfig, metrics: ModelMetrics) -> Result<Self> {
        let (tx, rx) = std::sync::mpsc::sync_channel(cfg.max_queue_size.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let depth = Arc::new(AtomicUsize::new(0));
        let instances = Arc::new(Instances {
            total: runners.len(),
            up: AtomicUsize::new(runners.len()),
            ..Default::default()
        });
        metrics.instances_up.set(runners.len() as i64);
        let mut workers = Vec::with_capacity(runners.len());
        let (running, started) = std::sync::mpsc::channel();
        for (i, runner) in runners.into_iter().enumerate() {
            let worker = Worker {
                index: i,
                rx: rx.clone(),
                depth: depth.clone(),
                instances: instances.clone(),
                metrics: metrics.clone(),
                cfg,
                runner,
            };
            let running = running.clone();
            let thread = std::thread::Builder::new()
                .name(format!("sea-model-{i}"))
                .spawn(move || {
                    let _ = running.send(());
                    worker.run()
                })
                .map_err(|e| SeaError::Internal(format!("cannot start a model thread: {e}")))?;
            workers.push(thread);
        }
        drop(running);
        for _ in &workers {
            started
                .recv()
                .map_err(|_| SeaError::Internal("a model thread ended as it started".into()))?;
        }
        Ok(Batcher {
            tx,
            slots: Arc::new(tokio::sync::Semaphore::new(cfg.max_queue_size.max(1))),
            depth,
            instances,
            workers,
            metrics,
            max_queue_delay: cfg.max_queue_delay,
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

    /// Reserves a place in the queue, or rejects the request at once when there is none,
    /// or when every instance is out of service for good (a rebuilding one comes back, so
    /// its requests wait in the queue).
    pub fn reserve(&self) -> Result<Slot> {
        let i = &self.instances;
        if i.out_of_service.load(Ordering::SeqCst) >= i.total {
            let why = i.down_because.lock().unwrap_or_else(|p| p.into_inner());
            return Err(SeaError::NotReady(format!(
                "every instance of this model is out of service: {}",
                why.as_deref().unwrap_or("unknown")
            )));
        }
        match self.slots.clone().try_acquire_owned() {
            Ok(permit) => Ok(Slot { _permit: permit }),
            Err(_) => Err(self.overloaded()),
        }
    }

    fn overloaded(&self) -> SeaError {
        self.metrics.rejected("overloaded").inc();
        let retry_after_s = (self.max_queue_delay.as_secs_f64().ceil() as u32).max(1);
        SeaError::Overloaded { retry_after_s }
    }

    /// Enqueues a job (holding its [`Slot`], so the queue has room).
    pub fn submit(&self, job: Job<R::Output>) -> Result<()> {
        self.depth.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(job) {
            Ok(()) => {
                self.metrics
                    .queue_depth
                    .set(self.depth.load(Ordering::SeqCst) as i64);
                Ok(())
            }
            Err(TrySendError::Full(_)) => {
                // Only reachable with a job submitted without a slot.
                self.depth.fetch_sub(1, Ordering::SeqCst);
                Err(self.overloaded())
            }
            Err(TrySendError::Disconnected(_)) => {
                self.depth.fetch_sub(1, Ordering::SeqCst);
                Err(SeaError::NotReady("the model is shutting down".into()))
            }
        }
    }

    /// Closes the queue and waits until every queued job is answered.
    pub fn shutdown(self) {
        drop(self.tx);
        for w in self.workers {
            let _ = w.join();
        }
    }
}

struct Worker<R: Runner> {
    /// The model instance this thread drives.
    index: usize,
    rx: Arc<Mutex<Receiver<Job<R::Output>>>>,
    depth: Arc<AtomicUsize>,
    instances: Arc<Instances>,
    metrics: ModelMetrics,
    cfg: BatcherConfig,
    runner: R,
}

impl<R: Runner> Worker<R> {
    fn run(mut self) {
        let mut buffer = Vec::new();
        while let Some(batch) = self.next_batch() {
            if self.execute(batch, &mut buffer).is_err() && !self.rebuild() {
                return; // out of service; the other instances take the queue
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

    /// Blocks for a first job, then gathers until the batch is full or its delay is over.
    /// `None` when the queue is closed and empty.
    fn next_batch(&self) -> Option<Vec<Job<R::Output>>> {
        let rx = self.rx.lock().unwrap_or_else(|p| p.into_inner());
        let mut batch = Vec::with_capacity(self.cfg.max_batch_size);
        let mut close_at: Option<Instant> = None;
        while batch.len() < self.cfg.max_batch_size {
            let job = match close_at {
                None => rx.recv().ok()?,
                Some(t) => match rx.recv_timeout(t.saturating_duration_since(Instant::now())) {
                    Ok(job) => job,
                    Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                },
            };
            self.depth.fetch_sub(1, Ordering::SeqCst);
            let mut job = job;
            job.slot = None; // out of the queue: its place is free
            if let Some(job) = self.admit(job) {
                close_at.get_or_insert(job.enqueued + self.cfg.max_queue_delay);
                batch.push(job);
            }
        }
        self.metrics
            .queue_depth
            .set(self.depth.load(Ordering::SeqCst) as i64);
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

    /// Runs one batch; a failure, or a panic of the runner (contained here, so the instance
    /// and its thread go on with the next batch), is [`SeaError::InferenceFailed`] for the
    /// whole batch.
    fn run_batch(&mut self, buffer: &[f32], n: usize) -> Result<Vec<R::Output>> {
        let runner = &mut self.runner;
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner.run(buffer, n)));
        let failed = |kind: &str, cause: String| {
            self.metrics.inference_failures(kind).inc();
            SeaError::InferenceFailed(cause)
        };
        match ran {
            Ok(Ok(outputs)) if outputs.len() == n => Ok(outputs),
            Ok(Ok(outputs)) => Err(failed(
                "error",
                format!(
                    "the model returned {} outputs for a batch of {n}",
                    outputs.len()
                ),
            )),
            Ok(Err(e)) => Err(failed("error", e.to_string())),
            Err(panic) => {
                let cause = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown cause".into());
                Err(failed("panic", format!("the model panicked: {cause}")))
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
        let started = Instant::now();
        let result = self.run_batch(buffer, n);
        let compute = started.elapsed();
        span.record("inference_ms", compute.as_secs_f64() * 1e3);
        self.metrics
            .inference_seconds
            .observe(compute.as_secs_f64());
        self.metrics.batch_size.observe(n as f64);
        match result {
            Ok(outputs) => {
                for (job, output) in batch.into_iter().zip(outputs) {
                    let queue = started.duration_since(job.enqueued);
                    self.metrics.queue_seconds.observe(queue.as_secs_f64());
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
            Err(e) => {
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

    fn submit<R: Runner<Output = f32>>(
        b: &Batcher<R>,
        value: f32,
    ) -> oneshot::Receiver<Result<Inference<f32>>> {
        let (reply, rx) = oneshot::channel();
        b.submit(Job {
            slot: Some(b.reserve().unwrap()),
            input: vec![value],
            enqueued: Instant::now(),
            deadline: None,
            freshness: Freshness::default(),
            reply,
            span: tracing::Span::none(),
            waiting: tracing::Span::none(),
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
        };
        let b = Batcher::start(vec![Faulty], cfg, metrics.clone()).unwrap();
        for marker in [PANIC, FAIL] {
            // Three jobs in one batch (the batch waits 200 ms for more), one of them bad.
            let rxs = [submit(&b, 1.0), submit(&b, marker), submit(&b, 3.0)];
            for rx in rxs {
                match rx.await.unwrap() {
                    Err(SeaError::InferenceFailed(cause)) => {
                        assert!(cause.contains("injected"), "{cause}")
                    }
                    other => panic!("expected inference_failed, got {other:?}"),
                }
            }
            // The same (only) instance answers the next batch.
            let ok = submit(&b, 7.0).await.unwrap().unwrap();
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
        };
        let b = Batcher::start(vec![Broken], cfg, metrics.clone()).unwrap();
        let rx = submit(&b, 1.0);
        assert!(matches!(
            rx.await.unwrap(),
            Err(SeaError::InferenceFailed(_))
        ));
        // After three tries over 2.5 s, out of service for good, with why.
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            match b.reserve() {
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
}
