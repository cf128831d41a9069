//! `open`: an open-loop load generator — requests leave at a fixed rate whatever the server
//! does, as robots' frames do — for overload, soak and shutdown tests (`tests/load/`).
//! Every request ends in exactly one outcome; per-interval and whole-run rows go to stdout
//! as CSV. Bounded: rate × seconds requests at most, at most `max_inflight` at once.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use sea_serve::api::native::grpc::pb;

#[derive(clap::Args)]
pub struct OpenArgs {
    /// Loopback URL: http://127.0.0.1:8080/v1/affordance or http://127.0.0.1:50051 (gRPC).
    #[arg(long)]
    url: String,
    #[arg(long, default_value = "http")]
    protocol: String,
    #[arg(long)]
    image: PathBuf,
    /// Requests per second.
    #[arg(long)]
    rate: f64,
    #[arg(long)]
    seconds: f64,
    /// Seconds per reported interval.
    #[arg(long, default_value_t = 10.0)]
    interval: f64,
    /// Server process, for RSS (and the target of --sigterm-after).
    #[arg(long)]
    pid: Option<u32>,
    /// Requests in flight at most; beyond it the generator skips (and counts) a request.
    #[arg(long, default_value_t = 1000)]
    max_inflight: usize,
    #[arg(long, default_value = "run")]
    label: String,
    /// Send SIGTERM to --pid this many seconds into the run (shutdown test).
    #[arg(long)]
    sigterm_after: Option<f64>,
    /// Poll this readiness URL every 10 ms and report when it stopped answering 200.
    #[arg(long)]
    ready_url: Option<String>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Outcome {
    Ok,
    /// 503 / UNAVAILABLE "overloaded": shed by the queue or the connection limit.
    Shed,
    /// 503 / UNAVAILABLE "not ready": the server is draining.
    Draining,
    /// No connection (listener closed or not there).
    Refused,
    /// Anything else: reset connections, 5xx, timeouts. Should be zero.
    Failed,
    /// Not sent: the generator's in-flight bound was reached.
    Skipped,
}

struct Record {
    sent_s: f64,
    latency_ms: f64,
    outcome: Outcome,
}

enum Target {
    Http(reqwest::Client, String),
    Grpc(Vec<pb::affordance_client::AffordanceClient<tonic::transport::Channel>>),
}

impl Target {
    async fn send(&self, image: &[u8], n: usize) -> Outcome {
        match self {
            Target::Http(c, url) => {
                let r = c
                    .post(url.as_str())
                    .header("content-type", "image/jpeg")
                    .body(image.to_vec())
                    .send()
                    .await;
                match r {
                    Err(e) if e.is_connect() => Outcome::Refused,
                    Err(_) => Outcome::Failed,
                    Ok(r) => {
                        let status = r.status();
                        let body = r.bytes().await.unwrap_or_default();
                        match status.as_u16() {
                            200 => Outcome::Ok,
                            503 if contains(&body, "overloaded") => Outcome::Shed,
                            503 if contains(&body, "not_ready") => Outcome::Draining,
                            _ => Outcome::Failed,
                        }
                    }
                }
            }
            Target::Grpc(clients) => {
                let mut c = clients[n % clients.len()].clone();
                let r = c
                    .predict(pb::PredictRequest {
                        image: image.to_vec(),
                        ..Default::default()
                    })
                    .await;
                match r {
                    Ok(_) => Outcome::Ok,
                    Err(s) if s.code() == tonic::Code::Unavailable => {
                        let m = s.message();
                        if m.contains("overloaded") {
                            Outcome::Shed
                        } else if m.contains("shutting down") || m.contains("loading") {
                            Outcome::Draining
                        } else if m.contains("connect") || m.contains("transport") {
                            Outcome::Refused
                        } else {
                            Outcome::Failed
                        }
                    }
                    Err(_) => Outcome::Failed,
                }
            }
        }
    }
}

fn contains(body: &[u8], what: &str) -> bool {
    String::from_utf8_lossy(body).contains(what)
}

async fn target(protocol: &str, url: &str) -> anyhow::Result<Target> {
    super::loopback_only(url)?;
    Ok(match protocol {
        "http" => Target::Http(
            reqwest::Client::builder()
                .pool_max_idle_per_host(256)
                .timeout(Duration::from_secs(30))
                .build()?,
            url.to_string(),
        ),
        "grpc" => {
            let mut clients = Vec::new();
            for _ in 0..4 {
                let ch = tonic::transport::Endpoint::from_shared(url.to_string())?
                    .timeout(Duration::from_secs(30))
                    .connect_lazy();
                clients.push(pb::affordance_client::AffordanceClient::new(ch));
            }
            Target::Grpc(clients)
        }
        other => bail!("unknown protocol {other}"),
    })
}

fn rss_mb(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn pct(v: &mut [f64], q: f64) -> String {
    if v.is_empty() {
        return String::new();
    }
    v.sort_by(f64::total_cmp);
    format!("{:.2}", v[((v.len() - 1) as f64 * q).round() as usize])
}

const HEADER: &str = "label,interval_end_s,sent,ok,shed,draining,refused,failed,skipped,ok_rps,ok_p50_ms,ok_p99_ms,shed_p50_ms,shed_p99_ms,rss_mb";

fn row(label: &str, end: &str, secs: f64, recs: &[&Record], rss: Option<f64>) -> String {
    let count = |o| recs.iter().filter(|r| r.outcome == o).count();
    let mut ok: Vec<f64> = recs
        .iter()
        .filter(|r| r.outcome == Outcome::Ok)
        .map(|r| r.latency_ms)
        .collect();
    let mut shed: Vec<f64> = recs
        .iter()
        .filter(|r| r.outcome == Outcome::Shed)
        .map(|r| r.latency_ms)
        .collect();
    format!(
        "{label},{end},{},{},{},{},{},{},{},{:.1},{},{},{},{},{}",
        recs.len(),
        ok.len(),
        shed.len(),
        count(Outcome::Draining),
        count(Outcome::Refused),
        count(Outcome::Failed),
        count(Outcome::Skipped),
        ok.len() as f64 / secs,
        pct(&mut ok, 0.5),
        pct(&mut ok, 0.99),
        pct(&mut shed, 0.5),
        pct(&mut shed, 0.99),
        rss.map(|r| format!("{r:.1}")).unwrap_or_default()
    )
}

pub async fn run(a: OpenArgs) -> anyhow::Result<()> {
    let image: Arc<[u8]> = std::fs::read(&a.image)
        .with_context(|| a.image.display().to_string())?
        .into();
    let target = Arc::new(target(&a.protocol, &a.url).await?);
    let records = Arc::new(Mutex::new(Vec::<Record>::new()));
    let inflight = Arc::new(tokio::sync::Semaphore::new(a.max_inflight));
    let total = (a.rate * a.seconds).round() as usize;
    let start = Instant::now();
    let mut sigterm_sent: Option<Instant> = None;
    let ready_flip = Arc::new(Mutex::new(None::<Instant>));
    if let Some(url) = a.ready_url.clone() {
        let flip = ready_flip.clone();
        tokio::spawn(async move {
            let c = reqwest::Client::new();
            loop {
                let ok = matches!(c.get(&url).send().await, Ok(r) if r.status() == 200);
                if !ok {
                    flip.lock().unwrap().get_or_insert(Instant::now());
                    return;
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
    }
    println!("{HEADER}");
    let mut tasks = Vec::with_capacity(total);
    let mut next_report = a.interval;
    let mut rss_series = Vec::new();
    for n in 0..total {
        let due = start + Duration::from_secs_f64(n as f64 / a.rate);
        tokio::time::sleep_until(due.into()).await;
        if let (Some(after), Some(pid), None) = (a.sigterm_after, a.pid, sigterm_sent)
            && start.elapsed().as_secs_f64() >= after
        {
            std::process::Command::new("kill")
                .args(["-TERM", &pid.to_string()])
                .status()?;
            sigterm_sent = Some(Instant::now());
        }
        let sent_s = start.elapsed().as_secs_f64();
        let Ok(permit) = inflight.clone().try_acquire_owned() else {
            records.lock().unwrap().push(Record {
                sent_s,
                latency_ms: 0.0,
                outcome: Outcome::Skipped,
            });
            continue;
        };
        let (target, image, records) = (target.clone(), image.clone(), records.clone());
        tasks.push(tokio::spawn(async move {
            let t0 = Instant::now();
            let outcome = target.send(&image, n).await;
            let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
            records.lock().unwrap().push(Record {
                sent_s,
                latency_ms,
                outcome,
            });
            drop(permit);
        }));
        if sent_s >= next_report {
            rss_series.push(a.pid.and_then(rss_mb));
            next_report += a.interval;
        }
    }
    // The last interval ends with the run.
    let intervals = (a.seconds / a.interval).ceil() as usize;
    while rss_series.len() < intervals {
        rss_series.push(a.pid.and_then(rss_mb));
    }
    for t in tasks {
        t.await?;
    }
    let recs = records.lock().unwrap();
    // Rows per interval of send time, each with the RSS sampled at its end.
    for (i, rss) in rss_series.iter().enumerate() {
        let (from, to) = (i as f64 * a.interval, (i + 1) as f64 * a.interval);
        let window: Vec<&Record> = recs
            .iter()
            .filter(|r| r.sent_s >= from && r.sent_s < to)
            .collect();
        println!(
            "{}",
            row(&a.label, &format!("{to:.0}"), a.interval, &window, *rss)
        );
    }
    let all: Vec<&Record> = recs.iter().collect();
    println!(
        "{}",
        row(&a.label, "all", a.seconds, &all, a.pid.and_then(rss_mb))
    );
    if let Some(t) = sigterm_sent {
        let flip = *ready_flip.lock().unwrap();
        let at = t.duration_since(start).as_secs_f64();
        let (before, after): (Vec<&Record>, Vec<&Record>) = all.iter().partition(|r| r.sent_s < at);
        println!(
            "{}",
            row(
                &format!("{}-before-sigterm", a.label),
                &format!("{at:.2}"),
                at,
                &before,
                None
            )
        );
        println!(
            "{}",
            row(
                &format!("{}-after-sigterm", a.label),
                "all",
                a.seconds - at,
                &after,
                None
            )
        );
        eprintln!(
            "sigterm at {at:.2} s; readiness stopped answering 200 {} after it",
            flip.map(|f| format!(
                "{:.1} ms",
                f.saturating_duration_since(t).as_secs_f64() * 1e3
            ))
            .unwrap_or("never".into()),
        );
    }
    Ok(())
}
