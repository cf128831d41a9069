//! `--record DIR`: a record of what the server was asked and what it answered, in rotating
//! MCAP files (`format` says what each holds; `crate::replay` reads them back).
//!
//! Recording never blocks a request: [`McapRecorder::offer`] queues the record for one
//! writer thread within a byte bound (`--record-queue-mb`), and a record that does not fit
//! is dropped and counted (`sea_records_total{result="dropped"}`). The thread encodes and
//! writes; a failed write (a full disk) drops that record, counts it (`failed`), sets
//! `sea_recorder_healthy` to 0 and shows in `/readyz` while serving goes on; the next
//! record opens a new file.

pub mod format;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::engine::HeatmapData;
use crate::engine::record::{Record, Recorder};
use crate::telemetry::Metrics;
use format::Messages;

/// The recorder's settings (`--record*` flags).
#[derive(Debug, Clone)]
pub struct RecordSettings {
    pub dir: PathBuf,
    /// Fraction of predictions recorded, in (0, 1].
    pub sample: f64,
    /// A file is finished and a new one started past this size or age.
    pub file_bytes: u64,
    pub file_age: Duration,
    /// The most the recording's files may take together; the oldest go first (0: no cap).
    pub max_bytes: u64,
    /// Bytes of records waiting for the writer; beyond it records are dropped.
    pub queue_bytes: u64,
}

/// What the writer thread is told.
enum Order {
    Write(Box<Record>, u64),
    /// Finish the open file, then answer.
    Finish(mpsc::Sender<()>),
}

/// The recorder behind `--record`.
pub struct McapRecorder {
    orders: Mutex<Option<mpsc::Sender<Order>>>,
    queued: Arc<AtomicU64>,
    queue_bytes: u64,
    sample: f64,
    offered: AtomicU64,
    failing: Arc<Mutex<Option<String>>>,
    metrics: Arc<Metrics>,
    writer: Mutex<Option<JoinHandle<()>>>,
}

impl McapRecorder {
    /// Creates the folder (if needed) and starts the writer thread.
    pub fn start(settings: RecordSettings, metrics: Arc<Metrics>) -> anyhow::Result<Arc<Self>> {
        anyhow::ensure!(
            settings.sample > 0.0 && settings.sample <= 1.0,
            "--record-sample {}: a fraction in (0, 1]",
            settings.sample
        );
        std::fs::create_dir_all(&settings.dir).map_err(|e| {
            anyhow::anyhow!("--record {}: cannot create it: {e}", settings.dir.display())
        })?;
        let (tx, rx) = mpsc::channel();
        let queued = Arc::new(AtomicU64::new(0));
        let failing = Arc::new(Mutex::new(None));
        let writer = Writer {
            settings: settings.clone(),
            file: None,
            sequence: 0,
            queued: queued.clone(),
            failing: failing.clone(),
            metrics: metrics.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("sea-recorder".into())
            .spawn(move || writer.run(rx))?;
        tracing::info!(dir = %settings.dir.display(), sample = settings.sample, "recording requests (camera images included)");
        Ok(Arc::new(McapRecorder {
            orders: Mutex::new(Some(tx)),
            queued,
            queue_bytes: settings.queue_bytes,
            sample: settings.sample,
            offered: AtomicU64::new(0),
            failing,
            metrics,
            writer: Mutex::new(Some(thread)),
        }))
    }

    /// Finishes the open file (its summary written, so readers can seek) and stops the
    /// writer; records offered afterwards are dropped.
    pub fn finish(&self) {
        let orders = self.orders.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(orders) = orders {
            let (done, finished) = mpsc::channel();
            if orders.send(Order::Finish(done)).is_ok() {
                let _ = finished.recv();
            }
        }
        let writer = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(w) = writer {
            let _ = w.join();
        }
    }
}

impl std::fmt::Debug for McapRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapRecorder")
            .field("sample", &self.sample)
            .field("queue_bytes", &self.queue_bytes)
            .finish_non_exhaustive()
    }
}

impl Recorder for McapRecorder {
    /// Every `1/sample`-th prediction, evenly (no randomness: a fraction of 0.25 records
    /// the 4th, 8th, ... predictions).
    fn sample(&self) -> bool {
        let n = self.offered.fetch_add(1, Ordering::Relaxed);
        ((n + 1) as f64 * self.sample).floor() > (n as f64 * self.sample).floor()
    }

    fn offer(&self, record: Record) {
        let heatmap = match &record.result {
            Ok(p) => p
                .predictions
                .first()
                .and_then(|i| i.heatmap.as_ref())
                .map_or(0, |h| match &h.data {
                    HeatmapData::Raw(v) => 4 * v.len(),
                    HeatmapData::U8(v) | HeatmapData::Png(v) => v.len(),
                }),
            Err(_) => 0,
        };
        // What the record holds while it waits: its input, its top-1 heatmap, the rest.
        let bytes = (record.image.carried_bytes() + heatmap) as u64 + 4096;
        let queued = self.queued.fetch_add(bytes, Ordering::SeqCst);
        let orders = self.orders.lock().unwrap_or_else(|p| p.into_inner());
        let sent = match orders.as_ref() {
            Some(tx) if queued + bytes <= self.queue_bytes => {
                tx.send(Order::Write(Box::new(record), bytes)).is_ok()
            }
            _ => false,
        };
        if !sent {
            self.queued.fetch_sub(bytes, Ordering::SeqCst);
            self.metrics.records.with_label_values(&["dropped"]).inc();
        }
    }

    fn health(&self) -> Result<(), String> {
        match &*self.failing.lock().unwrap_or_else(|p| p.into_inner()) {
            Some(why) => Err(why.clone()),
            None => Ok(()),
        }
    }
}

/// The channels of one file.
struct Channels {
    request: u16,
    compressed: u16,
    raw: u16,
    heatmap: u16,
}

struct OpenFile {
    mcap: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    path: PathBuf,
    opened: Instant,
    /// Message bytes written to it (rotation by size).
    written: u64,
}

struct Writer {
    settings: RecordSettings,
    file: Option<OpenFile>,
    /// The record's number: every message of one record has it as its `sequence`.
    sequence: u32,
    queued: Arc<AtomicU64>,
    failing: Arc<Mutex<Option<String>>>,
    metrics: Arc<Metrics>,
}

impl Writer {
    fn run(mut self, orders: mpsc::Receiver<Order>) {
        while let Ok(order) = orders.recv() {
            match order {
                Order::Write(record, bytes) => {
                    self.queued.fetch_sub(bytes, Ordering::SeqCst);
                    // A panic fails this record, not the recorder.
                    let written = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        format::messages(&record)
                            .map_err(|e| e.to_string())
                            .and_then(|m| self.write(&record, &m))
                    }))
                    .unwrap_or_else(|_| Err("encoding the record panicked".into()));
                    self.outcome(written);
                }
                Order::Finish(done) => {
                    if let Err(e) = self.close() {
                        tracing::warn!(error = %e, "the last recording file was not finished");
                    }
                    let _ = done.send(());
                    return;
                }
            }
        }
        let _ = self.close();
    }

    fn outcome(&mut self, written: Result<u64, String>) {
        let mut failing = self.failing.lock().unwrap_or_else(|p| p.into_inner());
        match written {
            Ok(bytes) => {
                self.metrics.records.with_label_values(&["written"]).inc();
                self.metrics.record_bytes.inc_by(bytes);
                if failing.take().is_some() {
                    tracing::info!("recording again");
                }
                self.metrics.recorder_healthy.set(1);
            }
            Err(why) => {
                self.metrics.records.with_label_values(&["failed"]).inc();
                self.metrics.recorder_healthy.set(0);
                if failing.is_none() {
                    tracing::error!(error = %why, "a record was not written; serving goes on");
                }
                *failing = Some(why);
                // The file may be broken: start a new one with the next record.
                self.file = None;
            }
        }
    }

    /// Writes one record's messages; the bytes written.
    fn write(&mut self, r: &Record, m: &Messages) -> Result<u64, String> {
        self.rotate_if_due()?;
        if self.file.is_none() {
            self.file = Some(self.open()?);
        }
        let file = self.file.as_mut().expect("opened above");
        self.sequence = self.sequence.wrapping_add(1);
        let at = r
            .received
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: at,
            publish_time: at,
        };
        let c = &file.channels;
        let input = if m.input.0 == format::RAW_TOPIC {
            c.raw
        } else {
            c.compressed
        };
        let mut messages = vec![(c.request, &m.request[..]), (input, &m.input.1[..])];
        if let Some(png) = &m.heatmap {
            messages.push((c.heatmap, &png[..]));
        }
        let mut bytes = 0;
        for (channel, data) in messages {
            file.mcap
                .write_to_known_channel(&header(channel), data)
                .map_err(|e| format!("{}: {e}", file.path.display()))?;
            bytes += data.len() as u64;
        }
        file.written += bytes;
        Ok(bytes)
    }

    /// Finishes the open file when it is past its size or age.
    fn rotate_if_due(&mut self) -> Result<(), String> {
        let due = self.file.as_ref().is_some_and(|f| {
            f.opened.elapsed() >= self.settings.file_age || f.written >= self.settings.file_bytes
        });
        if due {
            self.close()?;
        }
        Ok(())
    }

    fn open(&mut self) -> Result<OpenFile, String> {
        let stamp = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        let path = self.settings.dir.join(format!(
            "sea-{}-{:06}.mcap",
            stamp.as_millis(),
            self.sequence.wrapping_add(1)
        ));
        let failed = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let file = File::create(&path).map_err(|e| failed(&e))?;
        let out = BufWriter::new(file);
        let mut mcap = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("sea-serve ", env!("CARGO_PKG_VERSION")))
            .compression(None)
            .chunk_size(Some(1 << 20))
            .create(out)
            .map_err(|e| failed(&e))?;
        let none = BTreeMap::new();
        let schema = serde_json::to_vec(&format::request_schema()).map_err(|e| failed(&e))?;
        let mut channel = |schema: (&str, &str, &[u8]), topic: &str, encoding: &str| {
            let id = mcap.add_schema(schema.0, schema.1, schema.2)?;
            mcap.add_channel(id, topic, encoding, &none)
        };
        let compressed = (
            "sensor_msgs/msg/CompressedImage",
            "ros2msg",
            format::COMPRESSED_IMAGE_MSG.as_bytes(),
        );
        let channels = (|| {
            Ok::<_, mcap::McapError>(Channels {
                request: channel(
                    ("sea_serve/Request", "jsonschema", &schema),
                    format::REQUEST_TOPIC,
                    "json",
                )?,
                compressed: channel(compressed, format::COMPRESSED_TOPIC, "cdr")?,
                raw: channel(
                    (
                        "sensor_msgs/msg/Image",
                        "ros2msg",
                        format::IMAGE_MSG.as_bytes(),
                    ),
                    format::RAW_TOPIC,
                    "cdr",
                )?,
                heatmap: channel(compressed, format::HEATMAP_TOPIC, "cdr")?,
            })
        })()
        .map_err(|e| failed(&e))?;
        Ok(OpenFile {
            mcap,
            channels,
            path,
            opened: Instant::now(),
            written: 0,
        })
    }

    /// Finishes the open file (summary and footer), then keeps the folder within
    /// `max_bytes`.
    fn close(&mut self) -> Result<(), String> {
        let Some(mut f) = self.file.take() else {
            return Ok(());
        };
        f.mcap
            .finish()
            .map_err(|e| format!("{}: {e}", f.path.display()))?;
        let mut out = f.mcap.into_inner();
        out.flush()
            .map_err(|e| format!("{}: {e}", f.path.display()))?;
        prune(&self.settings.dir, self.settings.max_bytes);
        Ok(())
    }
}

/// Deletes the oldest finished recordings (`sea-*.mcap`) until the folder's recordings
/// take at most `max_bytes` (0: no cap).
fn prune(dir: &Path, max_bytes: u64) {
    if max_bytes == 0 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut files: Vec<(PathBuf, u64)> = entries
        .flatten()
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("sea-") && name.ends_with(".mcap")
        })
        .filter_map(|e| Some((e.path(), e.metadata().ok()?.len())))
        .collect();
    files.sort();
    let mut total: u64 = files.iter().map(|(_, n)| n).sum();
    for (path, size) in files {
        if total <= max_bytes {
            break;
        }
        if std::fs::remove_file(&path).is_ok() {
            tracing::info!(file = %path.display(), "recording removed (--record-max-bytes)");
            total -= size;
        }
    }
}
