//! Parity with `models/sea-tiny/golden` (outputs of the PyTorch model at export time):
//! the model path from the golden preprocessed tensors, and the image path through the
//! server's own decoding and resizing; and a vision session's run asked to stop (the
//! batcher's preemption) fails, the next one does not; a lower-levels session computes the
//! same on ONNX Runtime threads at its lower OS priority.

use crate::common;

use ndarray::ArrayD;
use ndarray_npy::read_npy;
use sea_serve::model::outputs::ImageOutput;
use sea_serve::model::runtime::Runtime;
use sea_serve::model::{self, LoadOptions, ModelSpec, Runner};
use sea_serve::postprocess as pp;
use serde_json::Value;

fn npy(name: &str) -> Vec<f32> {
    let a: ArrayD<f32> = read_npy(common::bundle().join("golden").join(name)).expect(name);
    a.iter().copied().collect()
}

/// Thresholded maps agree within `tol` except where one side sits at β and the other was cut.
fn assert_maps_close(got: &[f32], want: &[f32], beta: f32, tol: f32) {
    assert_eq!(got.len(), want.len());
    let bad = got
        .iter()
        .zip(want)
        .filter(|(a, b)| {
            let d = (*a - *b).abs();
            let at_cut = (**a == 0.0 && (**b - beta).abs() < tol)
                || (**b == 0.0 && (**a - beta).abs() < tol);
            d > tol && !at_cut
        })
        .count();
    assert_eq!(bad, 0, "{bad} pixels differ by more than {tol}");
}

fn load() -> (ModelSpec, Vec<model::session::VisionSession>, Value) {
    load_file("vision")
}

/// The bundle with the vision file of manifest key `vision_file`, and the golden index.
fn load_file(vision_file: &str) -> (ModelSpec, Vec<model::session::VisionSession>, Value) {
    let runtime =
        Runtime::init(&common::runtime_options()).expect("ONNX Runtime (run scripts/setup-ort.sh)");
    let opts = LoadOptions {
        instances: 1,
        intra_threads: 1,
        vision_file: vision_file.into(),
        warmup_runs: 1,
        lower_instance: None,
    };
    let model::Loaded { spec, sessions, .. } =
        model::load(&runtime, &common::bundle(), &opts).expect("bundle loads");
    let index: Value = serde_json::from_str(
        &std::fs::read_to_string(common::bundle().join("golden/index.json")).unwrap(),
    )
    .unwrap();
    (spec, sessions, index)
}

/// The network's outputs for golden case `name`'s preprocessed input.
fn run_case(session: &mut model::session::VisionSession, name: &str) -> ImageOutput {
    session
        .run(&npy(&format!("{name}.input.npy")), 1)
        .unwrap()
        .remove(0)
}

fn top_labels(spec: &ModelSpec, scores: &[f64], k: usize) -> Vec<(String, String)> {
    let m = &spec.manifest;
    pp::top_k(scores, k)
        .into_iter()
        .map(|i| {
            (
                m.actions[spec.pairs[i].action].label.clone(),
                m.objects[spec.pairs[i].object].label.clone(),
            )
        })
        .collect()
}

fn golden_top(case: &Value) -> Vec<(String, String)> {
    case["top_k"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["action"].as_str().unwrap().to_string(),
                t["object"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

#[test]
fn text_embeddings_match_pytorch() {
    let (spec, _, _) = load();
    let golden = npy("text_embeds.npy");
    let d = spec.embed_dim;
    for (i, pair) in spec.pairs.iter().enumerate() {
        let want = pp::unit(&golden[i * d..(i + 1) * d]);
        assert!(
            common::max_abs_diff(&pair.text_embed, &want) < 1e-4,
            "pair {i} text embedding"
        );
    }
}

#[test]
fn model_path_matches_golden_outputs() {
    let (spec, mut sessions, index) = load();
    let beta = index["beta"].as_f64().unwrap() as f32;
    for case in index["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let out = run_case(&mut sessions[0], name);
        assert!(
            common::max_abs_diff(
                &out.action_logits,
                &npy(&format!("{name}.action_logits.npy"))
            ) <= 1e-4,
            "{name} action logits"
        );
        assert!(
            common::max_abs_diff(
                &out.object_logits,
                &npy(&format!("{name}.object_logits.npy"))
            ) <= 1e-4,
            "{name} object logits"
        );
        assert!(
            common::max_abs_diff(&out.patch_embeds, &npy(&format!("{name}.patch_embeds.npy")))
                <= 1e-4,
            "{name} patch embeds"
        );
        let scores = spec.scores(&out.action_logits, &out.object_logits).pairs;
        assert_eq!(
            top_labels(&spec, &scores, 5),
            golden_top(case),
            "{name} top-k"
        );
        let best = pp::top_k(&scores, 1)[0];
        for (t, i) in case["top_k"]
            .as_array()
            .unwrap()
            .iter()
            .zip(pp::top_k(&scores, 5))
        {
            assert!(
                (t["score"].as_f64().unwrap() - scores[i]).abs() < 1e-5,
                "{name} score"
            );
        }
        let (w, h) = (
            case["width"].as_u64().unwrap() as u32,
            case["height"].as_u64().unwrap() as u32,
        );
        let map = spec.heatmap(&out.patch_embeds, &spec.pairs[best].text_embed, w, h, beta);
        assert_maps_close(&map, &npy(&format!("{name}.heatmap_top1.npy")), beta, 1e-3);
    }
}

/// The float16 vision file (for GPUs) gives PyTorch's float32 outputs up to float16
/// rounding (measured on the CPU: logits within 0.0036, patch embeddings within 0.008) and
/// the same ranking.
#[test]
fn fp16_file_matches_golden_outputs_within_float16_rounding() {
    let (spec, mut sessions, index) = load_file("vision_fp16");
    for case in index["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let out = run_case(&mut sessions[0], name);
        for (got, file, tol) in [
            (&out.action_logits, "action_logits", 0.02),
            (&out.object_logits, "object_logits", 0.02),
            (&out.patch_embeds, "patch_embeds", 0.04),
        ] {
            let d = common::max_abs_diff(got, &npy(&format!("{name}.{file}.npy")));
            assert!(d <= tol && d > 0.0, "{name} {file}: {d}");
        }
        let scores = spec.scores(&out.action_logits, &out.object_logits).pairs;
        assert_eq!(
            top_labels(&spec, &scores, 1),
            golden_top(case)[..1],
            "{name}"
        );
    }
}

/// The server's decode (libjpeg-turbo, as PIL's) + SIMD bilinear resize against PIL's: the
/// resizers round differently, so the tensors agree within 1.5 8-bit levels (measured: 1;
/// 1.5/255/std ≈ 0.027 after normalisation) and 0.25 levels on average (measured 0.18);
/// top-1 is identical and heatmaps agree within 0.05 except at the β cut.
#[test]
fn image_path_matches_golden() {
    let (spec, mut sessions, index) = load();
    let beta = index["beta"].as_f64().unwrap() as f32;
    let limits = sea_serve::imaging::ImageLimits {
        max_pixels: 1 << 30,
        max_dimension: 1 << 15,
    };
    for case in index["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let bytes = std::fs::read(
            common::bundle()
                .join("golden")
                .join(case["image"].as_str().unwrap()),
        )
        .unwrap();
        let pre =
            sea_serve::imaging::preprocess(&bytes, limits, &spec.manifest.preprocess).unwrap();
        let want = npy(&format!("{name}.input.npy"));
        let d = common::max_abs_diff(&pre.tensor, &want);
        let mean = pre
            .tensor
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / want.len() as f32;
        eprintln!("{name}: preprocessed tensor max diff {d:.4}, mean {mean:.5}");
        assert!(
            d <= 1.5 / 255.0 / 0.224 && mean <= 0.25 / 255.0 / 0.224,
            "{name}: preprocessed tensor differs by {d} (mean {mean})"
        );
        let out = sessions[0].run(&pre.tensor, 1).unwrap().remove(0);
        let scores = spec.scores(&out.action_logits, &out.object_logits).pairs;
        assert_eq!(
            top_labels(&spec, &scores, 1)[0],
            golden_top(case)[0],
            "{name} top-1"
        );
        let best = pp::top_k(&scores, 1)[0];
        let map = spec.heatmap(
            &out.patch_embeds,
            &spec.pairs[best].text_embed,
            pre.width,
            pre.height,
            beta,
        );
        assert_maps_close(&map, &npy(&format!("{name}.heatmap_top1.npy")), beta, 0.05);
    }
}

#[test]
fn a_stopped_run_fails_and_the_next_one_runs_to_its_end() {
    let (_, mut sessions, _) = load();
    let session = &mut sessions[0];
    let interrupt = session
        .interrupt()
        .expect("an ONNX Runtime run can be stopped");
    let input = npy("case0.input.npy");
    interrupt.stop();
    let stopped = session.run(&input, 1).expect_err("a stopped run fails");
    assert!(stopped.to_string().contains("terminate"), "{stopped}");
    interrupt.reset();
    let out = session
        .run(&input, 1)
        .expect("the next run goes to its end");
    assert_eq!(out.len(), 1);
    let want = npy("case0.action_logits.npy");
    assert!(common::max_abs_diff(&out[0].action_logits, &want) <= 1e-4);
}

#[cfg(target_os = "linux")]
#[test]
fn a_lower_levels_session_computes_the_same_on_onnx_runtime_threads_at_its_lower_priority() {
    let runtime =
        Runtime::init(&common::runtime_options()).expect("ONNX Runtime (run scripts/setup-ort.sh)");
    let opts = LoadOptions {
        instances: 1,
        intra_threads: 2,
        vision_file: "vision".into(),
        warmup_runs: 1,
        lower_instance: Some(7),
    };
    let model::Loaded {
        mut sessions,
        lower,
        ..
    } = model::load(&runtime, &common::bundle(), &opts).expect("bundle loads");
    let mut lower = lower.expect("a lower-levels session");
    let (a, b) = (
        run_case(&mut sessions[0], "case0"),
        run_case(&mut lower, "case0"),
    );
    assert!(common::max_abs_diff(&a.action_logits, &b.action_logits) < 1e-6);
    assert!(common::max_abs_diff(&a.patch_embeds, &b.patch_embeds) < 1e-6);
    // Its intra-op thread started from the lowered thread that opened it: its name and
    // its nice value.
    let own = sea_serve::thread_priority::nice_of_this_thread();
    let niced = common::nice_of_threads("self", model::LOWER_ORT_THREADS);
    assert!(!niced.is_empty(), "no {} thread", model::LOWER_ORT_THREADS);
    assert!(
        niced.iter().all(|n| *n == (own + 7).min(19)),
        "{niced:?}, own {own}"
    );
}
