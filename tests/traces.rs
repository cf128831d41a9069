//! OpenTelemetry traces against a real OTLP receiver (a tonic `TraceService` from
//! `opentelemetry-proto`, in this test): the request span continues the client's
//! `traceparent`, has its stage children, and the batch span links every request it
//! carried; with the collector gone, requests keep their latency and lost spans are counted.
//! One test function: the tracing subscriber is global to this binary.

mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::{
    TraceService, TraceServiceServer,
};
use opentelemetry_proto::tonic::collector::trace::v1::{
    ExportTraceServiceRequest, ExportTraceServiceResponse,
};
use opentelemetry_proto::tonic::trace::v1::Span;
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::telemetry::traces::{self, OtlpProtocol, TraceSettings};
use tokio_util::sync::CancellationToken;

#[derive(Clone, Default)]
struct Collector(Arc<Mutex<Vec<Span>>>);

#[tonic::async_trait]
impl TraceService for Collector {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut spans = self.0.lock().unwrap();
        for rs in request.into_inner().resource_spans {
            for ss in rs.scope_spans {
                spans.extend(ss.spans);
            }
        }
        Ok(tonic::Response::new(ExportTraceServiceResponse::default()))
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn attr(span: &Span, key: &str) -> Option<String> {
    use opentelemetry_proto::tonic::common::v1::any_value::Value;
    let v = span
        .attributes
        .iter()
        .find(|a| a.key == key)?
        .value
        .as_ref()?;
    Some(match v.value.as_ref()? {
        Value::StringValue(s) => s.clone(),
        Value::IntValue(i) => i.to_string(),
        Value::DoubleValue(d) => d.to_string(),
        Value::BoolValue(b) => b.to_string(),
        _ => return None,
    })
}

async fn post(c: &reqwest::Client, base: &str, traceparent: Option<&str>) -> (u16, Duration) {
    let mut r = c
        .post(format!("{base}/v1/affordance?heatmap=none&top_k=3"))
        .header("content-type", "image/jpeg")
        .body(common::golden_image());
    if let Some(tp) = traceparent {
        r = r.header("traceparent", tp);
    }
    let started = Instant::now();
    let status = r.send().await.unwrap().status().as_u16();
    (status, started.elapsed())
}

async fn p50(c: &reqwest::Client, base: &str, n: usize) -> Duration {
    let mut lat = Vec::new();
    for _ in 0..n {
        let (status, d) = post(c, base, None).await;
        assert_eq!(status, 200);
        lat.push(d);
    }
    lat.sort();
    lat[n / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_is_traced_through_its_batch_and_a_dead_collector_costs_nothing() {
    let collector = Collector::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let stop = CancellationToken::new();
    let receiver = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(TraceServiceServer::new(collector.clone()))
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                stop.clone().cancelled_owned(),
            ),
    );
    let provider = traces::provider(&TraceSettings {
        endpoint: Some(format!("http://{addr}")),
        protocol: OtlpProtocol::Grpc,
        service_name: "sea-serve-test".into(),
        sample_ratio: 1.0,
    })
    .unwrap()
    .unwrap();
    sea_serve::telemetry::logging::init(false, Some(&provider));

    // Batches close 400 ms after their first image: three concurrent requests share one.
    let (server, base) =
        common::start(&["--max-queue-delay-us", "400000", "--max-batch-size", "8"]).await;
    let c = reqwest::Client::new();
    let clients: Vec<(String, String)> = (1..=3u8)
        .map(|i| {
            (
                format!("{:032x}", 0xabc000 + u32::from(i)),
                format!("{:016x}", 0x51 + u32::from(i)),
            )
        })
        .collect();
    let tps: Vec<String> = clients
        .iter()
        .map(|(t, s)| format!("00-{t}-{s}-01"))
        .collect();
    let answers = futures::future::join_all(tps.iter().map(|tp| post(&c, &base, Some(tp)))).await;
    assert!(answers.iter().all(|(s, _)| *s == 200));
    // gRPC: the trace context comes in metadata.
    let grpc_trace = format!("{:032x}", 0xdef1u32);
    let mut grpc = AffordanceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap();
    let mut req = tonic::Request::new(pb::PredictRequest {
        image: common::golden_image(),
        ..Default::default()
    });
    let tp = format!("00-{grpc_trace}-00000000000000aa-01");
    req.metadata_mut()
        .insert("traceparent", tp.parse().unwrap());
    grpc.predict(req).await.unwrap();
    provider.force_flush().unwrap();

    let spans = collector.0.lock().unwrap().clone();
    let batch = spans
        .iter()
        .find(|s| s.name == "batch" && attr(s, "batch_size").as_deref() == Some("3"))
        .unwrap_or_else(|| panic!("no batch span of 3 among {:?}", names(&spans)));
    assert!(attr(batch, "inference_ms").is_some());
    for (trace, parent) in &clients {
        let request = spans
            .iter()
            .find(|s| hex(&s.trace_id) == *trace && s.name == "POST /v1/affordance")
            .unwrap_or_else(|| panic!("no request span continues trace {trace}"));
        assert_eq!(
            hex(&request.parent_span_id),
            *parent,
            "the client's span is the parent"
        );
        assert_eq!(
            attr(request, "http.response.status_code").as_deref(),
            Some("200")
        );
        assert_eq!(attr(request, "model").as_deref(), Some("sea-tiny"));
        assert_eq!(attr(request, "image.width").as_deref(), Some("320"));
        assert_eq!(attr(request, "top_k").as_deref(), Some("3"));
        for stage in ["admission", "preprocess", "queue", "postprocess"] {
            let child = spans
                .iter()
                .find(|s| s.name == stage && s.parent_span_id == request.span_id)
                .unwrap_or_else(|| panic!("request of trace {trace} has no {stage} span"));
            assert!(
                child.start_time_unix_nano >= request.start_time_unix_nano,
                "{stage}"
            );
            assert!(
                child.end_time_unix_nano <= request.end_time_unix_nano,
                "{stage}"
            );
            assert!(
                child.end_time_unix_nano >= child.start_time_unix_nano,
                "{stage}"
            );
        }
        let queue = spans
            .iter()
            .find(|s| s.name == "queue" && s.parent_span_id == request.span_id)
            .unwrap();
        // Waiting for the batch to close is most of this request.
        let waited = queue.end_time_unix_nano - queue.start_time_unix_nano;
        assert!(waited > 100_000_000, "queue span of {waited} ns");
        assert!(
            batch
                .links
                .iter()
                .any(|l| l.span_id == request.span_id && hex(&l.trace_id) == *trace),
            "the batch span links the request of trace {trace}"
        );
    }

    let g = spans
        .iter()
        .find(|s| hex(&s.trace_id) == grpc_trace && hex(&s.parent_span_id) == "00000000000000aa")
        .unwrap_or_else(|| panic!("no span continues the gRPC trace: {:?}", names(&spans)));
    assert_eq!(g.name, "sea.v1.Affordance/Predict");
    assert_eq!(hex(&g.parent_span_id), "00000000000000aa");
    assert_eq!(attr(g, "rpc.grpc.status").as_deref(), Some("OK"));

    if let Ok(path) = std::env::var("SEA_TRACE_TREE") {
        let request = spans
            .iter()
            .find(|s| hex(&s.trace_id) == clients[0].0 && s.name == "POST /v1/affordance")
            .unwrap();
        std::fs::write(path, span_tree(&spans, request, batch)).unwrap();
    }

    // The collector goes away: requests keep their latency, lost spans are counted.
    let up = p50(&c, &base, 15).await;
    stop.cancel();
    receiver.await.unwrap().unwrap();
    let dropped = || traces::SPANS_DROPPED.get();
    let before = dropped();
    let down = p50(&c, &base, 15).await;
    let _ = tokio::task::spawn_blocking(move || provider.force_flush()).await;
    let deadline = Instant::now() + Duration::from_secs(15);
    while dropped() == before && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(dropped() > before, "lost spans are counted");
    let metrics = common::metrics_text(&c, &base).await;
    assert!(common::metric(&metrics, "sea_trace_spans_dropped_total") > 0.0);
    assert!(
        down < up * 3 + Duration::from_millis(50),
        "p50 {down:?} with the collector down vs {up:?} with it up"
    );
    common::stop(server).await;
}

fn names(spans: &[Span]) -> Vec<(String, Option<String>)> {
    spans
        .iter()
        .map(|s| (s.name.clone(), attr(s, "batch_size")))
        .collect()
}

/// One request's trace as text: its spans by start time, indented by depth, with offsets and
/// durations, then the batch span that links it (docs/observability.md shows one).
fn span_tree(spans: &[Span], request: &Span, batch: &Span) -> String {
    let t0 = request.start_time_unix_nano;
    let ms = |ns: u64| ns as f64 / 1e6;
    let line = |depth: usize, s: &Span| {
        let attrs: Vec<String> = [
            "http.route",
            "http.response.status_code",
            "model",
            "image.width",
            "image.height",
            "top_k",
            "batch_size",
            "instance",
            "inference_ms",
        ]
        .iter()
        .filter_map(|k| attr(s, k).map(|v| format!("{k}={v}")))
        .collect();
        format!(
            "{:>8.2} ms {:>8.2} ms  {}{} {}\n",
            ms(s.start_time_unix_nano.saturating_sub(t0)),
            ms(s.end_time_unix_nano - s.start_time_unix_nano),
            "  ".repeat(depth),
            s.name,
            attrs.join(" ")
        )
    };
    let mut out = format!(
        "trace {}\n   start   duration  span\n",
        hex(&request.trace_id)
    );
    out += &line(0, request);
    let mut children: Vec<&Span> = spans
        .iter()
        .filter(|s| s.parent_span_id == request.span_id)
        .collect();
    children.sort_by_key(|s| s.start_time_unix_nano);
    for c in children {
        out += &line(1, c);
    }
    out += &format!(
        "linked from trace {} ({} links):\n",
        hex(&batch.trace_id),
        batch.links.len()
    );
    out += &line(1, batch);
    out
}
