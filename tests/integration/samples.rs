//! The bundle's example images (`manifest.samples`, `samples/`): listed and served by index
//! from memory under `/v1/models/{name}[/versions/{version}]/samples`, with 404s in the API's
//! error shape for anything else; a bundle whose samples leave it, are missing, too large or
//! not images is refused at load.

use std::path::Path;

use reqwest::StatusCode;
use reqwest::header;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::{bundle_errors, common};

fn manifest(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap()
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut Value)) {
    let mut m = manifest(dir);
    f(&mut m);
    std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
}

/// A 404 in the native error shape whose message says `says`.
async fn not_found(r: reqwest::Response, says: &str) {
    assert_eq!(r.status(), StatusCode::NOT_FOUND, "{}", r.url());
    let url = r.url().to_string();
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "not_found", "{url}: {v}");
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains(says), "{url}: {msg}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lists_and_serves_the_bundles_example_images() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let version = common::shipped_version();
    let shipped = manifest(&common::bundle());
    let entries = shipped["samples"]
        .as_array()
        .expect("sea-tiny ships samples");
    assert!(!entries.is_empty() && entries.len() <= 16);

    let list = common::get_json(&c, format!("{base}/v1/models/sea-tiny/samples")).await;
    assert_eq!(list["model"]["name"], "sea-tiny");
    assert_eq!(list["model"]["version"], version.as_str());
    let samples = list["samples"].as_array().unwrap();
    assert_eq!(samples.len(), entries.len());
    // The versioned list is the same; the listed URLs name the version.
    let versioned = format!("{base}/v1/models/sea-tiny/versions/{version}/samples");
    assert_eq!(common::get_json(&c, versioned.clone()).await, list);
    let mut objects = std::collections::BTreeSet::new();
    for (i, (s, e)) in samples.iter().zip(entries).enumerate() {
        assert_eq!(s["index"], i);
        assert_eq!(s["label"], e["label"]);
        assert_eq!(s["action"], e["action"]);
        assert_eq!(s["object"], e["object"]);
        assert!(objects.insert(s["object"].as_str().unwrap().to_string()));
        let url = s["url"].as_str().unwrap();
        assert_eq!(
            url,
            format!("/v1/models/sea-tiny/versions/{version}/samples/{i}")
        );
        let file = std::fs::read(common::bundle().join(e["file"].as_str().unwrap())).unwrap();
        assert_eq!(s["bytes"], file.len());
        assert_eq!(s["content_type"], "image/jpeg");
        let img = image::load_from_memory(&file).unwrap();
        assert_eq!(
            (s["width"].clone(), s["height"].clone()),
            (img.width().into(), img.height().into())
        );

        // The bytes are the file's, unchanged, under the listed URL and the unversioned one.
        let r = c.get(format!("{base}{url}")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        let h = r.headers().clone();
        assert_eq!(h[header::CONTENT_TYPE], "image/jpeg");
        assert_eq!(h[header::CACHE_CONTROL], "private, no-cache");
        assert_eq!(h[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
        let etag = h[header::ETAG].to_str().unwrap().to_string();
        assert!(etag.starts_with('"') && etag.ends_with('"'), "{etag}");
        assert_eq!(r.bytes().await.unwrap(), file);
        let r = c
            .get(format!("{base}/v1/models/sea-tiny/samples/{i}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.headers()[header::ETAG], etag.as_str());
        assert_eq!(r.bytes().await.unwrap(), file);
        // Revalidation: the same ETag answers 304 with no body.
        let r = c
            .get(format!("{base}{url}"))
            .header(header::IF_NONE_MATCH, format!("W/\"x\", {etag}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NOT_MODIFIED);
        assert_eq!(r.headers()[header::ETAG], etag.as_str());
        assert!(r.bytes().await.unwrap().is_empty());
        let r = c
            .get(format!("{base}{url}"))
            .header(header::IF_NONE_MATCH, "\"other\"")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);

        // And the model answers it like any image.
        let url = format!("{base}/v1/affordance?heatmap=none");
        let (status, v) = common::post(&c, &url, "image/jpeg", file.clone()).await;
        assert_eq!(status, 200, "{v}");
    }

    // Anything but an index in range is the handler's 404, in the API's error shape.
    let n = samples.len();
    for index in [
        n.to_string(),
        "-1".into(),
        "01".into(),
        "+1".into(),
        "1.0".into(),
        "18446744073709551616".into(),
        "x".into(),
        "..%2Fmanifest.json".into(),
        "..%2F..%2Fmanifest.json".into(),
        "0%2F..%2F..%2Fmanifest.json".into(),
        "samples%2Fbottle-drink_with.jpg".into(),
        "%2Fetc%2Fpasswd".into(),
    ] {
        for prefix in [
            format!("{base}/v1/models/sea-tiny/samples"),
            format!("{base}/v1/models/sea-tiny/versions/{version}/samples"),
        ] {
            let r = c.get(format!("{prefix}/{index}")).send().await.unwrap();
            not_found(r, "has no sample").await;
        }
    }
    // Unknown models and versions: the repository's 404.
    for url in [
        format!("{base}/v1/models/nope/samples"),
        format!("{base}/v1/models/nope/samples/0"),
        format!("{base}/v1/models/sea-tiny/versions/9.9/samples"),
        format!("{base}/v1/models/sea-tiny/versions/9.9/samples/0"),
        format!("{base}/v1/models/..%2Fsea-tiny/samples/0"),
    ] {
        let r = c.get(url).send().await.unwrap();
        not_found(r, "").await;
    }

    // `..` sent as is (a client that does not normalise the path): never a file, never 200.
    let addr = base.trim_start_matches("http://").to_string();
    for path in [
        "/v1/models/sea-tiny/samples/../../../manifest.json",
        "/v1/models/sea-tiny/samples/..",
        "/v1/models/sea-tiny/samples/%2E%2E",
        "/v1/models/%2E%2E/samples/0",
        "/v1/models/sea-tiny/samples/0/../../../../manifest.json",
        "/v1/models/sea-tiny/versions/../samples/..",
        "/v1/models/sea-tiny/samples/..%2f..%2fmanifest.json",
        "/v1/models/../../models/sea-tiny/manifest.json",
    ] {
        let (status, body) = raw_get(&addr, path).await;
        assert_eq!(status, 404, "{path}: {body}");
        assert!(!body.contains("sea-bundle"), "{path}: {body}");
    }
    common::stop(server).await;
}

/// GET `path` exactly as written (no client normalisation); the status and the body.
async fn raw_get(addr: &str, path: &str) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    tokio::time::timeout(common::CLIENT_TIMEOUT, s.read_to_end(&mut out))
        .await
        .unwrap()
        .unwrap();
    let text = String::from_utf8_lossy(&out).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, text)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bundle_without_samples_lists_none_and_the_key_guards_them() {
    let dir = common::copy_bundle("no-samples");
    edit_manifest(&dir, |m| {
        m.as_object_mut().unwrap().remove("samples");
    });
    std::fs::remove_dir_all(dir.join("samples")).unwrap();
    let (server, base) =
        common::start_with(common::serve_args_for(&dir, &["--api-key", "k"])).await;
    let c = common::http();
    let list = format!("{base}/v1/models/sea-tiny/samples");
    assert_eq!(
        c.get(&list).send().await.unwrap().status(),
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        c.get(format!("{list}/0")).send().await.unwrap().status(),
        StatusCode::UNAUTHORIZED
    );
    let v: Value = c
        .get(&list)
        .bearer_auth("k")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["samples"], serde_json::json!([]));
    let r = c
        .get(format!("{list}/0"))
        .bearer_auth("k")
        .send()
        .await
        .unwrap();
    not_found(r, "it ships none").await;
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn samples_outside_the_bundle_missing_large_or_not_images_are_refused() {
    let scratch = common::scratch("outside");
    let outside = scratch.join("outside.jpg");
    std::fs::write(&outside, common::golden_image()).unwrap();
    type Case = (
        &'static str,
        Box<dyn FnOnce(&Path)>,
        &'static [&'static str],
    );
    let set_file = |f: &'static str| {
        Box::new(move |d: &Path| edit_manifest(d, |m| m["samples"][0]["file"] = f.into()))
            as Box<dyn FnOnce(&Path)>
    };
    let outside_link = outside.clone();
    let cases: Vec<Case> = vec![
        (
            "parent",
            set_file("../manifest.json"),
            &["samples[0]", "../manifest.json", "inside the bundle"],
        ),
        (
            "inner-parent",
            set_file("samples/../../x.jpg"),
            &["samples[0]", "inside the bundle"],
        ),
        (
            "absolute",
            set_file("/etc/passwd"),
            &["samples[0]", "/etc/passwd", "inside the bundle"],
        ),
        (
            "dot",
            set_file("./manifest.json"),
            &["samples[0]", "inside the bundle"],
        ),
        ("empty", set_file(""), &["samples[0]", "inside the bundle"]),
        (
            "missing",
            set_file("samples/none.jpg"),
            &["samples/none.jpg", "cannot read"],
        ),
        ("directory", set_file("samples"), &["samples", "not a file"]),
        (
            "symlink",
            Box::new(move |d: &Path| {
                std::os::unix::fs::symlink(&outside_link, d.join("samples/link.jpg")).unwrap();
                edit_manifest(d, |m| m["samples"][0]["file"] = "samples/link.jpg".into());
            }),
            &["samples/link.jpg", "outside the bundle"],
        ),
        (
            "large",
            Box::new(|d: &Path| {
                let f = manifest(d)["samples"][0]["file"]
                    .as_str()
                    .unwrap()
                    .to_string();
                let mut bytes = std::fs::read(d.join(&f)).unwrap();
                bytes.resize((1 << 20) + 1, 0);
                std::fs::write(d.join(&f), bytes).unwrap();
            }),
            &["samples/", "1048577 bytes, at most 1048576"],
        ),
        (
            "not-an-image",
            Box::new(|d: &Path| {
                edit_manifest(d, |m| m["samples"][0]["file"] = "tokenizer.json".into());
            }),
            &["tokenizer.json", "not a JPEG, PNG or WebP image"],
        ),
        (
            "label",
            Box::new(|d: &Path| edit_manifest(d, |m| m["samples"][0]["label"] = " ".into())),
            &["manifest.json", "samples[0].label"],
        ),
        (
            "object",
            Box::new(|d: &Path| edit_manifest(d, |m| m["samples"][0]["object"] = "unicorn".into())),
            &["manifest.json", "unicorn"],
        ),
        (
            "too-many",
            Box::new(|d: &Path| {
                edit_manifest(d, |m| {
                    let one = m["samples"][0].clone();
                    m["samples"] = Value::Array(vec![one; 17]);
                })
            }),
            &["manifest.json", "17 entries, at most 16"],
        ),
    ];
    for (name, breakage, needles) in cases {
        let dir = common::copy_bundle(&format!("samples-{name}"));
        breakage(&dir);
        let err = bundle_errors::load_error(&dir);
        for needle in needles {
            assert!(err.contains(needle), "{name}: {err:?} lacks {needle:?}");
        }
    }
}
