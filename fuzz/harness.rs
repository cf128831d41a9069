//! What each fuzz target runs on one input, shared by the libFuzzer targets
//! (`fuzz/fuzz_targets/*.rs`) and by `cargo test`, which replays the seeds and every
//! regression input (`tests/fuzz_regressions.rs`). A panic or a failed assertion is a bug.

use std::sync::OnceLock;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use prost::Message;
use sea_serve::api::native::grpc::{pb, request_options};
use sea_serve::api::native::http::parse_request;
use sea_serve::api::state::EdgeConfig;
use sea_serve::imaging::{self, ImageInput, ImageLimits};
use sea_serve::model::manifest::{Manifest, Preprocess};

fn preprocess_spec() -> &'static Preprocess {
    static SPEC: OnceLock<Preprocess> = OnceLock::new();
    SPEC.get_or_init(|| {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let bundle = ["models/sea-tiny", "../models/sea-tiny"]
            .iter()
            .map(|p| dir.join(p))
            .find(|p| p.is_dir())
            .expect("models/sea-tiny");
        Manifest::load(&bundle).expect("models/sea-tiny").preprocess
    })
}

const LIMITS: ImageLimits = ImageLimits {
    max_pixels: 4_000_000,
    max_dimension: 4096,
};

/// Image bytes → decode (limits before decoding), EXIF, resize, normalise.
pub fn image(data: &[u8]) {
    if let Ok(pre) = imaging::preprocess(data, LIMITS, preprocess_spec()) {
        let s = preprocess_spec();
        assert_eq!(pre.tensor.len(), 3 * (s.width * s.height) as usize);
        assert!(pre.width > 0 && pre.height > 0);
        assert!(u64::from(pre.width) * u64::from(pre.height) <= LIMITS.max_pixels);
        assert!(pre.tensor.iter().all(|v| v.is_finite()));
    }
}

/// Whether the image pipeline refuses `data` (the regressions' inputs must stay refused: an
/// error, never a tensor of padding).
pub fn image_is_refused(data: &[u8]) -> bool {
    imaging::preprocess(data, LIMITS, preprocess_spec()).is_err()
}

const CONTENT_TYPES: [&str; 7] = [
    "image/jpeg",
    "application/octet-stream",
    "application/json",
    "multipart/form-data; boundary=X",
    "multipart/form-data",
    "text/plain",
    "",
];

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .expect("runtime")
    })
}

/// An HTTP predict request → image bytes and options (query string, deadline header, raw,
/// JSON or multipart body). Input: byte 0 picks the content type, byte 1 bit 0 sends a
/// deadline header; the rest is `query \0 header-value \0 body`.
pub fn http_request(data: &[u8]) {
    let [kind, flags, rest @ ..] = data else {
        return;
    };
    let mut parts = rest.splitn(3, |&b| b == 0);
    let query = String::from_utf8_lossy(parts.next().unwrap_or_default());
    let header = parts.next().unwrap_or_default();
    let body = parts.next().unwrap_or_default().to_vec();
    let mut req = Request::builder()
        .method("POST")
        .uri(format!("/v1/affordance?{query}"));
    let ctype = CONTENT_TYPES[*kind as usize % CONTENT_TYPES.len()];
    if !ctype.is_empty() {
        req = req.header("content-type", ctype);
    }
    if flags & 1 == 1 {
        req = req.header("x-sea-deadline-ms", header);
    }
    let Ok(req) = req.body(Body::from(body)) else {
        return; // not a valid URI or header value: hyper refuses those before us
    };
    let edge = EdgeConfig {
        max_body_bytes: 1 << 20,
        body_read_timeout: Duration::from_secs(5),
        ..EdgeConfig::default()
    };
    if let Ok((image, _)) = runtime().block_on(parse_request(&edge, req)) {
        let len = match image {
            ImageInput::Encoded(b) => b.len(),
            ImageInput::Raw(r) => r.data.len(),
        };
        assert!(len <= 1 << 20);
    }
}

/// A gRPC `PredictRequest` message → protobuf decode → engine options (tonic's framing is
/// tonic's).
pub fn grpc_request(data: &[u8]) {
    if let Ok(req) = pb::PredictRequest::decode(data) {
        let _ = request_options(&req);
        // Re-encoding is stable (compared as bytes: a NaN threshold is not equal to itself).
        let bytes = req.encode_to_vec();
        let again = pb::PredictRequest::decode(bytes.as_slice()).expect("re-decodes");
        assert_eq!(again.encode_to_vec(), bytes);
    }
}
