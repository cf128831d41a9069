//! OpenTelemetry traces against a real OTLP receiver (a tonic `TraceService` from
//! `opentelemetry-proto`, in this test): the request span continues the client's
//! `traceparent`, has its stage children, and the batch span links every request it
//! carried; with the collector gone, requests are still answered and lost spans are counted.
//! The server is a spawned process (its tracing subscriber is global to its process),
//! configured by a `SEA_*` variable and flags.

use crate::common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::{
    TraceService, TraceServiceServer,
};
use opentelemetry_proto::tonic::collector::trace::v1::{
    ExportTraceServiceRequest, ExportTraceServiceResponse,
};
use opentelemetry_proto::tonic::common::v1::any_value::Value as AnyValue;
use opentelemetry_proto::tonic::trace::v1::Span;
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use tokio_util::sync::CancellationToken;

/// An OTLP trace receiver: what it got (the service name of each batch, and the spans).
#[derive(Clone, Default)]
struct Collector {
    got: Arc<Mutex<(Vec<String>, Vec<Span>)>>,
    grew: Arc<tokio::sync::Notify>,
}

#[tonic::async_trait]
impl TraceService for Collector {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut got = self.got.lock().unwrap();
        for rs in request.into_inner().resource_spans {
            let service = rs
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find(|a| a.key == "service.name")
                .and_then(|a| a.value.as_ref()?.value.clone());
            if let Some(AnyValue::StringValue(name)) = service {
                got.0.push(name);
            }
            for ss in rs.scope_spans {
                got.1.extend(ss.spans);
            }
        }
        self.grew.notify_waiters();
        Ok(tonic::Response::new(ExportTraceServiceResponse::default()))
    }
}

impl Collector {
    /// The spans received, once `done` holds for them (bounded by `common::WAIT`).
    async fn wait(&self, what: &str, done: impl Fn(&[Span]) -> bool) -> Vec<Span> {
        let until = tokio::time::Instant::now() + common::WAIT;
        loop {
            let grew = self.grew.notified();
            {
                let got = self.got.lock().unwrap();
                if done(&got.1) {
                    return got.1.clone();
                }
                assert!(
                    tokio::time::Instant::now() < until,
                    "the collector never received {what}: {:?}",
                    names(&got.1)
                );
            }
            let _ = tokio::time::timeout_at(until, grew).await;
        }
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

async fn post(c: &reqwest::Client, base: &str, traceparent: Option<&str>) -> u16 {
    let mut r = c
        .post(format!("{base}/v1/affordance?heatmap=none&top_k=3"))
        .header("content-type", "image/jpeg")
        .body(common::golden_image());
    if let Some(tp) = traceparent {
        r = r.header("traceparent", tp);
    }
    r.send().await.unwrap().status().as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_is_traced_through_its_batch_and_a_dead_collector_is_counted() {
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
    // Configured as operators do: the endpoint from the environment, the rest by flags.
    // Batches close 400 ms after their first image: three concurrent requests share one.
    let endpoint = format!("http://{addr}");
    let server = common::Spawned::command(
        &[
            "--otlp-service-name",
            "sea-serve-test",
            "--max-queue-delay-us",
            "400000",
            "--max-batch-size",
            "8",
        ],
        &[("SEA_OTLP_ENDPOINT", &endpoint)],
    );
    server.wait_ready();
    let base = server.base();
    let c = common::http();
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
    assert!(answers.iter().all(|s| *s == 200), "{answers:?}");
    // gRPC: the trace context comes in metadata.
    let grpc_trace = format!("{:032x}", 0xdef1u32);
    let mut grpc =
        AffordanceClient::new(common::channel(format!("127.0.0.1:{}", server.grpc)).await);
    let mut req = tonic::Request::new(pb::PredictRequest {
        image: common::golden_image(),
        ..Default::default()
    });
    let tp = format!("00-{grpc_trace}-00000000000000aa-01");
    req.metadata_mut()
        .insert("traceparent", tp.parse().unwrap());
    grpc.predict(req).await.unwrap();

    let is_request =
        |s: &Span, trace: &str| hex(&s.trace_id) == trace && s.name == "POST /v1/affordance";
    let spans = collector
        .wait(
            "every request's spans, the batch and the gRPC call",
            |spans| {
                let has_batch = spans
                    .iter()
                    .any(|s| s.name == "batch" && attr(s, "batch_size").as_deref() == Some("3"));
                let requests = clients.iter().all(|(trace, _)| {
                    spans.iter().filter(|s| is_request(s, trace)).any(|r| {
                        ["admission", "preprocess", "queue", "postprocess"]
                            .iter()
                            .all(|stage| {
                                spans
                                    .iter()
                                    .any(|s| s.name == *stage && s.parent_span_id == r.span_id)
                            })
                    })
                });
                let grpc = spans.iter().any(|s| {
                    hex(&s.trace_id) == grpc_trace && hex(&s.parent_span_id) == "00000000000000aa"
                });
                has_batch && requests && grpc
            },
        )
        .await;
    let services = collector.got.lock().unwrap().0.clone();
    assert!(
        services.iter().all(|s| s == "sea-serve-test"),
        "--otlp-service-name names every batch: {services:?}"
    );
    let batch = spans
        .iter()
        .find(|s| s.name == "batch" && attr(s, "batch_size").as_deref() == Some("3"))
        .unwrap();
    assert!(attr(batch, "inference_ms").is_some());
    for (trace, parent) in &clients {
        let request = spans.iter().find(|s| is_request(s, trace)).unwrap();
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
                .unwrap();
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
    assert_eq!(attr(g, "rpc.grpc.status").as_deref(), Some("OK"));

    if let Ok(path) = std::env::var("SEA_TRACE_TREE") {
        let request = spans.iter().find(|s| is_request(s, &clients[0].0)).unwrap();
        std::fs::write(path, span_tree(&spans, request, batch)).unwrap();
    }

    // The collector goes away: requests are still answered, and the spans an export loses
    // are counted (what the collector's absence costs in latency: docs/observability.md).
    stop.cancel();
    receiver.await.unwrap().unwrap();
    for _ in 0..10 {
        assert_eq!(post(&c, &base, None).await, 200);
    }
    let until = tokio::time::Instant::now() + common::WAIT;
    loop {
        let metrics = common::metrics_text(&c, &base).await;
        if common::metric(&metrics, "sea_trace_spans_dropped_total") > 0.0 {
            break;
        }
        assert!(
            tokio::time::Instant::now() < until,
            "lost spans are never counted: {}",
            server.log()
        );
        // Polls the counter: the next export fails within its 3 s timeout.
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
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
