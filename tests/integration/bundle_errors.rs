//! A broken bundle is refused at load with a message naming the file and the problem.

use crate::common;

use std::path::Path;

use sea_serve::model::runtime::Runtime;
use sea_serve::model::{self, LoadOptions};

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut m);
    std::fs::write(path, serde_json::to_string(&m).unwrap()).unwrap();
}

/// Why loading the bundle in `dir` fails (it must); removes `dir`.
pub(crate) fn load_error(dir: &Path) -> String {
    let runtime = Runtime::init(&common::runtime_options()).expect("ONNX Runtime");
    let opts = LoadOptions {
        instances: 1,
        intra_threads: 1,
        vision_file: "vision".into(),
        warmup_runs: 1,
        lower_instance: None,
    };
    let err = model::load(&runtime, dir, &opts)
        .err()
        .expect("the broken bundle must be refused")
        .to_string();
    let _ = std::fs::remove_dir_all(dir);
    err
}

#[test]
fn each_breakage_names_the_file_and_the_problem() {
    // (name, how to break the copy, what the error must mention)
    type Case = (
        &'static str,
        Box<dyn FnOnce(&Path)>,
        &'static [&'static str],
    );
    let cases: Vec<Case> = vec![
        (
            "beta",
            Box::new(|d| edit_manifest(d, |m| m["heatmap"]["beta"] = 1.5.into())),
            &["manifest.json", "beta"],
        ),
        (
            "pair",
            Box::new(|d| {
                edit_manifest(d, |m| {
                    m["pairs"]
                        .as_array_mut()
                        .unwrap()
                        .push(serde_json::json!(["juggle", "knife"]))
                })
            }),
            &["manifest.json", "juggle"],
        ),
        (
            "missing vision",
            Box::new(|d| std::fs::remove_file(d.join("vision.onnx")).unwrap()),
            &["vision.onnx", "missing"],
        ),
        (
            "missing tokenizer",
            Box::new(|d| std::fs::remove_file(d.join("tokenizer.json")).unwrap()),
            &["tokenizer.json"],
        ),
        (
            "tensor name",
            Box::new(|d| {
                edit_manifest(d, |m| {
                    m["files"]["vision"]["outputs"][0]["name"] = "logits".into()
                })
            }),
            &["vision.onnx", "logits"],
        ),
        (
            "vocabulary size",
            Box::new(|d| {
                edit_manifest(d, |m| {
                    m["actions"]
                        .as_array_mut()
                        .unwrap()
                        .push(serde_json::json!({"label": "juggle", "phrase": "juggle"}))
                })
            }),
            &["vision.onnx", "action_logits", "vocabulary size"],
        ),
        (
            "not onnx",
            Box::new(|d| std::fs::write(d.join("text.onnx"), b"not onnx").unwrap()),
            &["text.onnx"],
        ),
        (
            "not json",
            Box::new(|d| std::fs::write(d.join("manifest.json"), b"{").unwrap()),
            &["manifest.json", "invalid manifest"],
        ),
    ];
    for (name, breakage, expected) in cases {
        let dir = common::copy_bundle(&name.replace(' ', "-"));
        breakage(&dir);
        let msg = load_error(&dir);
        for needle in expected {
            assert!(
                msg.contains(needle),
                "{name}: {msg:?} does not mention {needle:?}"
            );
        }
    }
}
