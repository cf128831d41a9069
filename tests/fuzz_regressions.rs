//! Replays the fuzz seeds and every input a fuzz run ever found a bug with
//! (`fuzz/seeds/<target>/*`, `fuzz/regressions/<target>/*`) through the fuzz harness, so a
//! fixed crash stays fixed. The fuzzing itself: `fuzz/run.sh`.

#[path = "../fuzz/harness.rs"]
mod harness;

use std::path::Path;

fn replay(target: &str, run: fn(&[u8])) -> usize {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut n = 0;
    for dir in ["seeds", "regressions"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else {
            continue;
        };
        for e in entries {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "md") {
                continue;
            }
            eprintln!("{target}: {}", p.display());
            run(&std::fs::read(&p).unwrap());
            n += 1;
        }
    }
    n
}

/// A fuzz target: its name, what it runs, and the fewest inputs it must have.
type Target = (&'static str, fn(&[u8]), usize);

/// Every target's seeds and regressions.
#[test]
fn every_target_replays() {
    let targets: [Target; 6] = [
        ("image", harness::image, 10),
        ("http_request", harness::http_request, 5),
        ("grpc_request", harness::grpc_request, 3),
        ("raw_frame", harness::raw_frame, 7),
        ("oip_request", harness::oip_request, 5),
        ("intent_text", harness::intent_text, 5),
    ];
    for (target, run, fewest) in targets {
        let n = replay(target, run);
        assert!(
            n >= fewest,
            "{target}: {n} inputs, expected at least {fewest}"
        );
    }
}

/// Each image regression is an input the pipeline must refuse (the bug was accepting it:
/// grey padding for a truncated JPEG, an allocation for a PNG bomb, a zero-sized image).
#[test]
fn image_regressions_stay_refused() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/image");
    let mut n = 0;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        assert!(
            harness::image_is_refused(&std::fs::read(&p).unwrap()),
            "{} is accepted again",
            p.display()
        );
        n += 1;
    }
    assert!(n >= 3);
}

/// The real-size seeds (fuzz/make-seeds.sh: sample photographs in every encoding the server
/// accepts, and the rarer variants) all decode: each is a decoder path that must keep working.
#[test]
fn photo_seeds_decode() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/image");
    let mut n = 0;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.file_name()
            .is_some_and(|f| f.to_string_lossy().starts_with("photo_"))
        {
            assert!(
                !harness::image_is_refused(&std::fs::read(&p).unwrap()),
                "{} is refused",
                p.display()
            );
            n += 1;
        }
    }
    assert!(n >= 16, "{n} photo seeds");
}
