//! `sea-serve eval` end to end: the binary on a small AGD20K-layout folder built from the
//! bundle's golden images, and its error for a folder that is not one.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{GrayImage, Luma};

use crate::common;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn eval(data: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sea-serve"))
        .current_dir(repo())
        .args(["eval", "--bundle", "models/sea-tiny", "--data"])
        .arg(data)
        .args(extra)
        .output()
        .unwrap()
}

/// Seen/testset with the four golden cases (labels from golden/index.json), a GT map
/// (a bright rectangle) for each, and one extra image without GT.
fn dataset(root: &Path) -> Vec<(String, String, String)> {
    let golden = repo().join("models/sea-tiny/golden");
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(golden.join("index.json")).unwrap()).unwrap();
    let test = root.join("Seen/testset");
    let mut expected = Vec::new();
    for case in index["cases"].as_array().unwrap() {
        let (action, object) = (
            case["label"][0].as_str().unwrap(),
            case["label"][1].as_str().unwrap(),
        );
        let name = case["name"].as_str().unwrap();
        let img_dir = test.join("egocentric").join(action).join(object);
        let gt_dir = test.join("GT").join(action).join(object);
        std::fs::create_dir_all(&img_dir).unwrap();
        std::fs::create_dir_all(&gt_dir).unwrap();
        std::fs::copy(
            golden.join(format!("{name}.jpg")),
            img_dir.join(format!("{name}.jpg")),
        )
        .unwrap();
        let gt = GrayImage::from_fn(320, 240, |x, y| {
            Luma([if (100..220).contains(&x) && (60..180).contains(&y) {
                255
            } else {
                0
            }])
        });
        gt.save(gt_dir.join(format!("{name}.png"))).unwrap();
        let top = &case["top_k"][0];
        expected.push((
            name.to_string(),
            top["action"].as_str().unwrap().to_string(),
            top["object"].as_str().unwrap().to_string(),
        ));
        if expected.len() == 1 {
            std::fs::copy(
                golden.join(format!("{name}.jpg")),
                img_dir.join("no_gt.jpg"),
            )
            .unwrap();
        }
    }
    expected
}

#[test]
fn eval_reports_metrics_per_image_and_writes_the_worst() {
    let root = common::scratch("eval");
    let expected = dataset(&root);
    let worst = root.join("worst");
    let out = eval(
        &root,
        &[
            "--split",
            "seen",
            "--gt-intent",
            "--intent",
            "action",
            "--json",
            "--worst",
            "2",
            worst.to_str().unwrap(),
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["split"], "Seen");
    assert_eq!(r["images"], 4);
    assert_eq!(r["unscored"], 1);
    let rows = r["rows"].as_array().unwrap();
    for (name, action, object) in &expected {
        let row = rows
            .iter()
            .find(|row| {
                row["image"]
                    .as_str()
                    .unwrap()
                    .ends_with(&format!("{name}.jpg"))
            })
            .unwrap();
        assert_eq!(
            (&row["pred_action"], &row["pred_object"]),
            (&(*action).clone().into(), &(*object).clone().into())
        );
        for k in [
            "top1_KLD",
            "top1_SIM",
            "top1_NSS",
            "gt_KLD",
            "uniform_KLD",
            "centre_KLD",
            "T_a@1",
        ] {
            assert!(row[k].as_f64().unwrap().is_finite(), "{name} {k}");
        }
        // no masks/ folder and no parts.json here: no oracle rows, no part discrimination
        for k in ["object_mask_KLD", "part_mask_SIM", "part_discrimination"] {
            assert!(row.get(k).is_none(), "{name} {k}");
            assert!(r["overall"][k].is_null(), "{k}");
        }
        // Where the model's own top pair has the GT action, it is also the best pair of it.
        if row["pred_action"] == row["action"] {
            assert_eq!(row["action_KLD"], row["top1_KLD"], "{name}");
        } else {
            assert!(row["action_KLD"].as_f64().unwrap().is_finite(), "{name}");
        }
        let sim = row["top1_SIM"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&sim));
    }
    let mean_kld: f64 = rows
        .iter()
        .map(|r| r["top1_KLD"].as_f64().unwrap())
        .sum::<f64>()
        / 4.0;
    assert!((r["overall"]["top1_KLD"].as_f64().unwrap() - mean_kld).abs() < 1e-12);
    let per_action: u64 = r["per_action"]
        .as_object()
        .unwrap()
        .values()
        .map(|g| g["images"].as_u64().unwrap())
        .sum();
    assert_eq!(per_action, 4);
    let pictures: Vec<_> = std::fs::read_dir(&worst).unwrap().collect();
    assert_eq!(pictures.len(), 2);
    let first = image::open(
        worst.join(
            std::fs::read_dir(&worst)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .min()
                .unwrap(),
        ),
    )
    .unwrap();
    // image | predicted map | GT map, each at the image's size
    assert!(first.width().is_multiple_of(3) && first.width() / 3 >= 240 && first.height() >= 240);

    let table = eval(&root, &["--split", "seen"]);
    assert!(table.status.success());
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(
        text.contains("top-1 prediction")
            && text.lines().any(|l| l.starts_with("uniform "))
            && text.contains("T_a@1"),
        "{text}"
    );
    assert!(
        !text.contains("ground-truth pair"),
        "--gt-intent was not asked for"
    );
    assert!(
        !text.contains("part discrimination") && !text.contains("oracle"),
        "{text}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn eval_names_what_is_missing() {
    let root = common::scratch("eval-empty");
    let out = eval(&root, &["--split", "unseen"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no Unseen folder"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}
