//! What each fuzz target runs on one input, shared by the libFuzzer targets
//! (`fuzz/fuzz_targets/*.rs`) and by `cargo test`, which replays the seeds and every
//! regression input (`tests/integration/fuzz_regressions.rs`). A panic or a failed assertion is a bug.

#![allow(dead_code)] // each fuzz target uses one of these functions

use std::sync::OnceLock;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use prost::Message;
use sea_serve::api::native::grpc::{pb, request_options};
use sea_serve::api::native::http::parse_request;
use sea_serve::api::oip::check_load_parameters;
use sea_serve::api::oip::grpc::pb as oip_pb;
use sea_serve::api::oip::rest::{parse_index, parse_infer, parse_load};
use sea_serve::api::state::EdgeConfig;
use sea_serve::imaging::{self, ImageInput, ImageLimits, PixelFormat, RawImage};
use sea_serve::model::manifest::{Manifest, Preprocess};
use sea_serve::model::text::Tokenizer;

/// models/sea-tiny, from the fuzz crate or the server's tests.
fn bundle_dir() -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    ["models/sea-tiny", "../models/sea-tiny"]
        .iter()
        .map(|p| dir.join(p))
        .find(|p| p.is_dir())
        .expect("models/sea-tiny")
}

fn preprocess_spec() -> &'static Preprocess {
    static SPEC: OnceLock<Preprocess> = OnceLock::new();
    SPEC.get_or_init(|| {
        Manifest::load(&bundle_dir())
            .expect("models/sea-tiny")
            .preprocess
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
/// tonic's). Oracle: options are refused whenever an enum value is undefined, and accepted
/// ones carry the message's top_k (0: the default) and threshold unchanged.
pub fn grpc_request(data: &[u8]) {
    if let Ok(req) = pb::PredictRequest::decode(data) {
        let defined = pb::HeatmapEncoding::try_from(req.heatmap).is_ok()
            && pb::HeatmapScope::try_from(req.heatmaps).is_ok();
        // (An error may also be a bad heatmap_size or intent.)
        if let Ok(opts) = request_options(&req) {
            assert!(defined, "undefined heatmap enum accepted: {req:?}");
            assert_eq!(opts.top_k, (req.top_k > 0).then_some(req.top_k as usize));
            assert_eq!(
                opts.threshold.map(f32::to_bits),
                req.threshold.map(f32::to_bits)
            );
        }
        // Re-encoding is stable (compared as bytes: a NaN threshold is not equal to itself).
        let bytes = req.encode_to_vec();
        let again = pb::PredictRequest::decode(bytes.as_slice()).expect("re-decodes");
        assert_eq!(again.encode_to_vec(), bytes);
    }
}

/// A raw camera frame → exact size checks → RGB → tensor. Input: width and height (u16 LE),
/// pixel format (byte % 5), row stride (u16 LE, 0 = packed), then the pixel bytes. The
/// oracle: a frame is accepted exactly when its sizes are consistent.
pub fn raw_frame(data: &[u8]) {
    let [w0, w1, h0, h1, f, s0, s1, pixels @ ..] = data else {
        return;
    };
    let formats = [
        PixelFormat::Rgb8,
        PixelFormat::Bgr8,
        PixelFormat::Rgba8,
        PixelFormat::Bgra8,
        PixelFormat::Mono8,
        PixelFormat::Uyvy,
        PixelFormat::Yuyv,
    ];
    let (w, h) = (
        u16::from_le_bytes([*w0, *w1]),
        u16::from_le_bytes([*h0, *h1]),
    );
    let format = formats[*f as usize % formats.len()];
    let stride = u16::from_le_bytes([*s0, *s1]);
    let raw = RawImage {
        width: w.into(),
        height: h.into(),
        format,
        row_stride: stride.into(),
        data: bytes::Bytes::copy_from_slice(pixels),
    };
    let packed = usize::from(w) * format.bytes_per_pixel() as usize;
    let yuv = matches!(format, PixelFormat::Uyvy | PixelFormat::Yuyv);
    let row = if stride == 0 { packed } else { stride.into() };
    let consistent = w > 0
        && h > 0
        && u64::from(w) * u64::from(h) <= LIMITS.max_pixels
        && row >= packed
        && pixels.len() == row * usize::from(h)
        && !(yuv && w % 2 == 1);
    let got = imaging::preprocess_input(&ImageInput::Raw(raw), LIMITS, preprocess_spec());
    assert_eq!(
        got.is_ok(),
        consistent,
        "w {w} h {h} stride {stride} len {}",
        pixels.len()
    );
    if let Ok(pre) = got {
        assert_eq!((pre.width, pre.height), (w.into(), h.into()));
        assert!(pre.tensor.iter().all(|v| v.is_finite()));
    }
}

/// An Open Inference Protocol infer body → JSON header, BYTES / UINT8 tensors (JSON data or
/// Triton's binary extension), parameters and wanted outputs. Input: byte 0 bit 0 sends
/// `Inference-Header-Content-Length` with the value of bytes 1..5 (u32 LE); the rest is the
/// body. Raw frames it yields are converted (their size checks are the engine's next step).
pub fn oip_request(data: &[u8]) {
    let [flags, l0, l1, l2, l3, body @ ..] = data else {
        return;
    };
    let mut headers = axum::http::HeaderMap::new();
    if flags & 1 == 1 {
        let n = u32::from_le_bytes([*l0, *l1, *l2, *l3]);
        headers.insert("inference-header-content-length", n.into());
    }
    let body = bytes::Bytes::copy_from_slice(body);
    if let Ok(infer) = parse_infer(&headers, &body) {
        assert!(!infer.images.is_empty());
        for image in &infer.images {
            match image {
                ImageInput::Encoded(b) => assert!(b.len() <= body.len()),
                ImageInput::Raw(r) => {
                    assert!(r.data.len() <= body.len());
                    let _ = imaging::preprocess_input(image, LIMITS, preprocess_spec());
                }
            }
        }
    }
}

/// An intent query's text → sea-tiny's tokenizer: always exactly `context_length` ids, each
/// in the vocabulary, and every unknown word it reports non-empty.
pub fn intent_text(data: &[u8]) {
    static TOKENIZER: OnceLock<Tokenizer> = OnceLock::new();
    let tok = TOKENIZER.get_or_init(|| {
        let dir = bundle_dir();
        let m = Manifest::load(&dir).expect("models/sea-tiny");
        Tokenizer::open(&dir, &m).expect("tokenizer")
    });
    let text = String::from_utf8_lossy(data);
    if let Ok((ids, unknown)) = tok.encode(&text) {
        assert_eq!(ids.len(), tok.context_length());
        let vocab = tok.vocab_size() as i64;
        assert!(ids.iter().all(|&i| (0..vocab).contains(&i)), "{ids:?}");
        assert!(unknown.iter().all(|u| !u.is_empty()), "{unknown:?}");
    }
}

/// Model-repository request bodies: byte 0 picks the HTTP index body (0), the HTTP load body
/// (1) or a gRPC `RepositoryModelLoadRequest` message (2); the rest is the body. Oracle: a
/// load is refused for its parameters exactly when one is named `config` or `file:…`, and
/// the same parameter names get the same answer on both transports.
pub fn repository_request(data: &[u8]) {
    let [op, body @ ..] = data else {
        return;
    };
    let forbidden = |k: &str| k == "config" || k.starts_with("file:");
    let http_load_of = |names: &[&str]| {
        let params: serde_json::Map<String, serde_json::Value> = names
            .iter()
            .map(|k| (k.to_string(), serde_json::json!({})))
            .collect();
        parse_load(
            serde_json::json!({ "parameters": params })
                .to_string()
                .as_bytes(),
        )
    };
    match op % 3 {
        0 => {
            // Accepted: an empty body (ready = false) or JSON whose `ready` is the answer.
            if let Ok(ready) = parse_index(body) {
                let v: serde_json::Value = match body.is_empty() {
                    true => serde_json::json!({}),
                    false => serde_json::from_slice(body)
                        .expect("parse_index accepted a body that is not JSON"),
                };
                assert_eq!(ready, v["ready"].as_bool().unwrap_or(false), "{v}");
            }
        }
        1 => {
            if parse_load(body).is_ok() && !body.is_empty() {
                let v: serde_json::Value = serde_json::from_slice(body)
                    .expect("parse_load accepted a body that is not JSON");
                let names = v["parameters"]
                    .as_object()
                    .into_iter()
                    .flat_map(|p| p.keys());
                assert!(!names.clone().any(|k| forbidden(k)), "{v}");
            }
        }
        _ => {
            if let Ok(r) = oip_pb::RepositoryModelLoadRequest::decode(body) {
                let names: Vec<&str> = r.parameters.keys().map(String::as_str).collect();
                let grpc = check_load_parameters(names.iter().copied());
                assert_eq!(
                    grpc.is_err(),
                    names.iter().any(|k| forbidden(k)),
                    "{names:?}"
                );
                assert_eq!(http_load_of(&names).is_err(), grpc.is_err(), "{names:?}");
            }
        }
    }
}
