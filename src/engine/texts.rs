//! Text embeddings of intent queries: an LRU cache in front of one thread that owns the
//! bundle's text encoder. Encoding never runs on tokio workers; the encoder's queue is
//! bounded like the image queue (full: `Overloaded`, 503), and texts queued together are
//! encoded in one run. A failed run fails only the texts in it.

use std::num::NonZeroUsize;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use lru::LruCache;
use tokio::sync::oneshot;

use crate::error::{Result, SeaError};
use crate::model::text::TextEncoder;
use crate::telemetry::ModelMetrics;

/// A unit-length text embedding, shared between the cache and requests.
pub type Embedding = Arc<[f32]>;

/// Texts encoded in one run, at most.
const MAX_RUN: usize = 32;

struct TextJob {
    ids: Vec<i64>,
    reply: oneshot::Sender<Result<Embedding>>,
}

/// The cache and the encoder thread.
pub struct TextQueries {
    /// `None` when the bundle has no text encoder.
    tx: Option<SyncSender<TextJob>>,
    cache: Option<Mutex<LruCache<Vec<i64>, Embedding>>>,
    metrics: ModelMetrics,
}

impl TextQueries {
    /// Starts the encoder thread (when there is an encoder) with a queue of `queue_size`
    /// texts and a cache of `cache_size` embeddings (0: no cache).
    pub fn start(
        encoder: Option<TextEncoder>,
        cache_size: usize,
        queue_size: usize,
        metrics: ModelMetrics,
    ) -> Result<TextQueries> {
        let tx = match encoder {
            Some(encoder) => {
                let (tx, rx) = sync_channel(queue_size.max(1));
                let m = metrics.clone();
                std::thread::Builder::new()
                    .name("sea-text".into())
                    .spawn(move || encode_loop(encoder, rx, &m))
                    .map_err(SeaError::internal)?;
                Some(tx)
            }
            None => None,
        };
        Ok(TextQueries {
            tx,
            cache: NonZeroUsize::new(cache_size).map(|n| Mutex::new(LruCache::new(n))),
            metrics,
        })
    }

    /// The embedding of the text with token `ids`: from the cache, or encoded (waiting at
    /// most until `deadline`).
    pub async fn embed(&self, ids: Vec<i64>, deadline: Option<Instant>) -> Result<Embedding> {
        if let Some(hit) = self.cached(&ids) {
            self.metrics.text_cache("hit").inc();
            return Ok(hit);
        }
        self.metrics.text_cache("miss").inc();
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| SeaError::NoTextEncoder("this model ships no text encoder".into()))?;
        let (reply, rx) = oneshot::channel();
        let job = TextJob {
            ids: ids.clone(),
            reply,
        };
        tx.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => {
                self.metrics.rejected("overloaded").inc();
                SeaError::Overloaded { retry_after_s: 1 }
            }
            TrySendError::Disconnected(_) => SeaError::Internal("the text encoder stopped".into()),
        })?;
        let started = Instant::now();
        let answer = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx).await.map_err(|_| {
                self.metrics.rejected("deadline").inc();
                SeaError::DeadlineExceeded {
                    waited_ms: started.elapsed().as_millis() as u64,
                }
            })?,
            None => rx.await,
        };
        let embedding =
            answer.map_err(|_| SeaError::Internal("the text encoder stopped".into()))??;
        if let Some(cache) = &self.cache
            && let Ok(mut c) = cache.lock()
        {
            c.put(ids, embedding.clone());
        }
        Ok(embedding)
    }

    fn cached(&self, ids: &[i64]) -> Option<Embedding> {
        let mut cache = self.cache.as_ref()?.lock().ok()?;
        cache.get(ids).cloned()
    }
}

/// The encoder thread: takes the queued texts (up to [`MAX_RUN`]) and encodes them in one
/// run, until the engine is dropped.
fn encode_loop(mut encoder: TextEncoder, rx: Receiver<TextJob>, metrics: &ModelMetrics) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        while jobs.len() < MAX_RUN
            && let Ok(job) = rx.try_recv()
        {
            jobs.push(job);
        }
        let ids: Vec<i64> = jobs.iter().flat_map(|j| j.ids.iter().copied()).collect();
        let started = Instant::now();
        let result = encoder.embed_ids(&ids);
        metrics
            .text_encode_seconds
            .observe(started.elapsed().as_secs_f64());
        match result {
            Ok(embeds) => {
                metrics.text_encoded.inc_by(jobs.len() as u64);
                for (job, e) in jobs.into_iter().zip(embeds) {
                    let _ = job.reply.send(Ok(e.into()));
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, texts = jobs.len(), "text encoder run failed");
                for job in jobs {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }
}
