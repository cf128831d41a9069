//! sea-bench: the numbers behind docs/benchmarks.md.
//!
//! - `ceiling`: ONNX Runtime alone (no server) on a bundle's vision model plus the heatmap
//!   postprocessing of the top pair, at several batch sizes;
//! - `load`: a closed-loop load generator (N concurrent clients, each sending the next
//!   request when the last is answered) against an HTTP, gRPC or OIP REST endpoint (OIP's
//!   binary-data form), with the server's CPU time and peak RSS read from /proc;
//! - `open`: an open-loop generator at a fixed rate (overload, soak, shutdown; `open_loop`).
//!
//! Both print CSV rows on stdout. Loopback targets only.

mod open_loop;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use sea_serve::api::native::grpc::pb;
use sea_serve::model::runtime::{DeviceChoice, Runtime, RuntimeOptions};
use sea_serve::model::{self, LoadOptions, Runner};
use sea_serve::postprocess as pp;

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Raw ONNX Runtime ceiling: vision model + top-1 heatmap, per batch size.
    Ceiling(CeilingArgs),
    /// Closed-loop load against a server.
    Load(LoadArgs),
    /// Open-loop load at a fixed rate.
    Open(open_loop::OpenArgs),
}

#[derive(clap::Args)]
struct CeilingArgs {
    #[arg(long, default_value = "models/sea-tiny")]
    model: PathBuf,
    #[arg(long, default_value = "vision")]
    vision_file: String,
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16")]
    batches: Vec<usize>,
    /// Seconds per batch size.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Heatmap size (the image size the server would upsample to).
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Label for the `system` column.
    #[arg(long, default_value = "raw-ort")]
    label: String,
    /// Execution provider, as `sea-serve --device` (`cuda` for the GPU ceiling).
    #[arg(long, default_value = "cpu")]
    device: DeviceChoice,
    /// libonnxruntime.so (as `sea-serve --ort-lib`; the GPU build for a GPU device).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// The network alone: no scores or heatmaps after each batch.
    #[arg(long)]
    model_only: bool,
}

#[derive(clap::Args)]
struct LoadArgs {
    /// http://127.0.0.1:8080/v1/affordance (HTTP) or http://127.0.0.1:50051 (gRPC).
    #[arg(long)]
    url: String,
    #[arg(long, default_value = "http")]
    protocol: String,
    #[arg(long)]
    image: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16,32")]
    concurrency: Vec<usize>,
    /// Seconds per concurrency level (after a 1 s warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Server process id, for CPU and RSS.
    #[arg(long)]
    pid: Option<u32>,
    #[arg(long)]
    label: String,
    /// Model label for the CSV.
    #[arg(long, default_value = "sea-tiny")]
    model_label: String,
    /// Content type of HTTP bodies (`application/octet-stream` for raw frames, whose
    /// pixel_format, width and height go in the URL's query).
    #[arg(long, default_value = "image/jpeg")]
    content_type: String,
    /// Priority level of gRPC and OIP requests (0: none asked; HTTP: `priority=` in the URL).
    #[arg(long, default_value_t = 0)]
    priority: u32,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

fn ceiling(args: CeilingArgs) -> anyhow::Result<()> {
    let CeilingArgs {
        model: model_dir,
        vision_file,
        batches,
        seconds,
        threads,
        width: w,
        height: h,
        label,
        device,
        ort_lib,
        model_only,
    } = args;
    let runtime = Runtime::init(&RuntimeOptions {
        library: ort_lib,
        device,
        ..Default::default()
    })?;
    let opts = LoadOptions {
        instances: 1,
        intra_threads: threads,
        vision_file,
        warmup_runs: 3,
        lower_instance: None,
    };
    let model::Loaded {
        spec, mut sessions, ..
    } = model::load(&runtime, &model_dir, &opts)?;
    let s = &mut sessions[0];
    let beta = spec.manifest.heatmap.beta;
    println!("system,model,batch,latency_ms_p50,latency_ms_p99,images_per_s");
    for &b in &batches {
        let input: Vec<f32> = (0..s.input_len() * b)
            .map(|i| ((i % 255) as f32 / 127.0) - 1.0)
            .collect();
        s.run(&input, b)?;
        let mut lat = Vec::new();
        let start = Instant::now();
        let mut images = 0usize;
        while start.elapsed().as_secs_f64() < seconds {
            let t = Instant::now();
            let outputs = s.run(&input, b)?;
            if model_only {
                std::hint::black_box(outputs);
            } else {
                for out in outputs {
                    let scores = spec.scores(&out.action_logits, &out.object_logits);
                    let best = pp::top_k(&scores.pairs, 5)[0];
                    let text = &spec.pairs[best].text_embed;
                    let map = spec.heatmap(&out.patch_embeds, text, w, h, beta);
                    std::hint::black_box(pp::stats(&map, w as usize));
                }
            }
            lat.push(t.elapsed().as_secs_f64() * 1e3);
            images += b;
        }
        let total = start.elapsed().as_secs_f64();
        lat.sort_by(f64::total_cmp);
        println!(
            "{label},{},{b},{:.3},{:.3},{:.2}",
            spec.manifest.name,
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
            images as f64 / total
        );
    }
    Ok(())
}

/// (utime + stime) seconds and peak RSS (bytes) of a process.
fn proc_stats(pid: u32) -> Option<(f64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let hwm = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse::<u64>()
        .ok()?
        * 1024;
    Some((ticks / 100.0, hwm))
}

enum Target {
    /// Client, URL, the body's content type.
    Http(reqwest::Client, String, String),
    /// Client, the priority asked.
    Grpc(
        pb::affordance_client::AffordanceClient<tonic::transport::Channel>,
        u32,
    ),
    /// OIP REST (`.../v2/models/NAME/infer`) in the binary-data form: client, URL, priority.
    Oip(reqwest::Client, String, u32),
}

impl Target {
    async fn send(&mut self, image: &Arc<Vec<u8>>) -> bool {
        match self {
            Target::Http(c, url, ctype) => {
                match c
                    .post(url.as_str())
                    .header("content-type", ctype.as_str())
                    .body(image.as_ref().clone())
                    .send()
                    .await
                {
                    Ok(r) => r.status().is_success() && r.bytes().await.is_ok(),
                    Err(_) => false,
                }
            }
            Target::Grpc(c, priority) => c
                .predict(pb::PredictRequest {
                    image: image.as_ref().clone(),
                    priority: *priority,
                    ..Default::default()
                })
                .await
                .is_ok(),
            Target::Oip(c, url, priority) => {
                let params = match priority {
                    0 => String::new(),
                    p => format!(r#","parameters":{{"priority":{p}}}"#),
                };
                let head = format!(
                    r#"{{"inputs":[{{"name":"image","shape":[1],"datatype":"BYTES","parameters":{{"binary_data_size":{}}}}}]{params}}}"#,
                    image.len() + 4
                );
                let mut body = head.clone().into_bytes();
                body.extend_from_slice(&(image.len() as u32).to_le_bytes());
                body.extend_from_slice(image);
                match c
                    .post(url.as_str())
                    .header("inference-header-content-length", head.len())
                    .header("content-type", "application/octet-stream")
                    .body(body)
                    .send()
                    .await
                {
                    Ok(r) => r.status().is_success() && r.bytes().await.is_ok(),
                    Err(_) => false,
                }
            }
        }
    }
}

/// Refuses anything but loopback targets (load tests never leave the machine).
fn loopback_only(url: &str) -> anyhow::Result<()> {
    if !url.contains("127.0.0.1") && !url.contains("localhost") {
        bail!("loopback targets only");
    }
    Ok(())
}

async fn target(protocol: &str, url: &str, ctype: &str, priority: u32) -> anyhow::Result<Target> {
    loopback_only(url)?;
    Ok(match protocol {
        "http" => Target::Http(
            reqwest::Client::builder()
                .pool_max_idle_per_host(64)
                .build()?,
            url.to_string(),
            ctype.to_string(),
        ),
        "grpc" => Target::Grpc(
            pb::affordance_client::AffordanceClient::connect(url.to_string())
                .await?
                .max_decoding_message_size(64 << 20),
            priority,
        ),
        "oip" => Target::Oip(
            reqwest::Client::builder()
                .pool_max_idle_per_host(64)
                .build()?,
            url.to_string(),
            priority,
        ),
        other => bail!("unknown protocol {other}"),
    })
}

async fn load(args: LoadArgs) -> anyhow::Result<()> {
    let LoadArgs {
        url,
        protocol,
        image,
        concurrency: levels,
        seconds,
        pid,
        label,
        model_label,
        content_type,
        priority,
    } = args;
    let img = Arc::new(std::fs::read(&image).with_context(|| image.display().to_string())?);
    println!(
        "system,model,protocol,concurrency,requests,errors,throughput_rps,p50_ms,p90_ms,p99_ms,server_cpu_cores,peak_rss_mb"
    );
    for &n in &levels {
        let stop = Arc::new(AtomicBool::new(false));
        let measuring = Arc::new(AtomicBool::new(false));
        let mut tasks = Vec::new();
        for _ in 0..n {
            let mut t = target(&protocol, &url, &content_type, priority).await?;
            let (img, stop, measuring) = (img.clone(), stop.clone(), measuring.clone());
            tasks.push(tokio::spawn(async move {
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                while !stop.load(Ordering::Relaxed) {
                    let start = Instant::now();
                    let ok = t.send(&img).await;
                    if measuring.load(Ordering::Relaxed) {
                        if ok {
                            lat.push(start.elapsed().as_secs_f64() * 1e3);
                        } else {
                            errors += 1;
                        }
                    }
                }
                (lat, errors)
            }));
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
        let before = pid.and_then(proc_stats);
        measuring.store(true, Ordering::Relaxed);
        let t0 = Instant::now();
        tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
        measuring.store(false, Ordering::Relaxed);
        let elapsed = t0.elapsed().as_secs_f64();
        let after = pid.and_then(proc_stats);
        stop.store(true, Ordering::Relaxed);
        let (mut lat, mut errors) = (Vec::new(), 0);
        for t in tasks {
            let (l, e) = t.await?;
            lat.extend(l);
            errors += e;
        }
        lat.sort_by(f64::total_cmp);
        let cpu = match (before, after) {
            (Some(b), Some(a)) => format!("{:.2}", (a.0 - b.0) / elapsed),
            _ => String::new(),
        };
        let rss = after
            .map(|a| format!("{:.1}", a.1 as f64 / 1e6))
            .unwrap_or_default();
        println!(
            "{label},{model_label},{protocol},{n},{},{errors},{:.2},{:.2},{:.2},{:.2},{cpu},{rss}",
            lat.len(),
            lat.len() as f64 / elapsed,
            percentile(&lat, 0.5),
            percentile(&lat, 0.9),
            percentile(&lat, 0.99)
        );
    }
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Ceiling(args) => tokio::task::spawn_blocking(move || ceiling(args)).await?,
        Cmd::Load(args) => load(args).await,
        Cmd::Open(args) => open_loop::run(args).await,
    }
}
