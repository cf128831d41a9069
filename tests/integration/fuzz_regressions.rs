//! Replays the fuzz seeds, the minimised corpus of the fuzz runs and every input a fuzz run
//! ever found a bug with (`fuzz/seeds/<target>/*`, `fuzz/corpora/<target>/*`,
//! `fuzz/regressions/<target>/*`) through the fuzz harness and its oracles, so a fixed crash
//! stays fixed and what the fuzzer reached keeps working. The fuzzing itself: `fuzz/run.sh`.

#[path = "../../fuzz/harness.rs"]
mod harness;

use std::path::Path;

/// The input files in `fuzz/<dir>/<target>` (none if it does not exist), README files aside.
fn inputs(dir: &str, target: &str) -> Vec<std::path::PathBuf> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join(dir)
        .join(target);
    let Ok(entries) = std::fs::read_dir(path) else {
        return Vec::new();
    };
    entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_none_or(|x| x != "md"))
        .collect()
}

fn replay(target: &str, run: fn(&[u8])) -> usize {
    let files = [
        inputs("seeds", target),
        inputs("corpora", target),
        inputs("regressions", target),
    ]
    .concat();
    for p in &files {
        eprintln!("{target}: {}", p.display());
        run(&std::fs::read(p).unwrap());
    }
    files.len()
}

/// A fuzz target: its name, what it runs, and the fewest inputs it must have.
type Target = (&'static str, fn(&[u8]), usize);

/// Every target's seeds, committed corpus and regressions (the least counts include the
/// corpus, so a lost corpus folder fails).
#[test]
fn every_target_replays() {
    let targets: [Target; 7] = [
        ("image", harness::image, 600),
        ("http_request", harness::http_request, 4000),
        ("grpc_request", harness::grpc_request, 500),
        ("raw_frame", harness::raw_frame, 100),
        ("oip_request", harness::oip_request, 2500),
        ("intent_text", harness::intent_text, 700),
        ("repository_request", harness::repository_request, 2700),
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
    let files = inputs("regressions", "image");
    for p in &files {
        assert!(
            harness::image_is_refused(&std::fs::read(p).unwrap()),
            "{} is accepted again",
            p.display()
        );
    }
    assert!(files.len() >= 3);
}

/// The real-size seeds (fuzz/make-seeds.sh: sample photographs in every encoding the server
/// accepts, and the rarer variants) all decode: each is a decoder path that must keep working.
#[test]
fn photo_seeds_decode() {
    let photos: Vec<_> = inputs("seeds", "image")
        .into_iter()
        .filter(|p| {
            p.file_name()
                .is_some_and(|f| f.to_string_lossy().starts_with("photo_"))
        })
        .collect();
    for p in &photos {
        assert!(
            !harness::image_is_refused(&std::fs::read(p).unwrap()),
            "{} is refused",
            p.display()
        );
    }
    assert!(photos.len() >= 16, "{} photo seeds", photos.len());
}

/// The repository seeds are answered as Triton's clients expect: the overrides sea-serve
/// does not support are refused on both transports, everything else is accepted.
#[test]
fn repository_seeds_refuse_exactly_the_overrides() {
    use sea_serve::api::oip::rest::{parse_index, parse_load};
    let seed = |name: &str| {
        let bytes = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fuzz/seeds/repository_request")
                .join(name),
        )
        .unwrap();
        bytes[1..].to_vec()
    };
    assert!(!parse_index(&seed("index_empty")).unwrap());
    assert!(parse_index(&seed("index_ready")).unwrap());
    assert_eq!(
        parse_index(&seed("index_ready_not_bool"))
            .unwrap_err()
            .code(),
        "bad_request"
    );
    assert!(parse_load(&seed("load_empty")).is_ok());
    assert!(parse_load(&seed("load_other_parameter")).is_ok());
    for name in ["load_config_override", "load_file_override"] {
        let e = parse_load(&seed(name)).unwrap_err();
        assert!(e.to_string().contains("not supported"), "{name}: {e}");
    }
}

/// Each repository regression is a body that is not JSON and must be refused as such (the
/// bug was accepting it because the invalid part sat in a member serde skips).
#[test]
fn repository_regressions_stay_refused() {
    use sea_serve::api::oip::rest::parse_load;
    let files = inputs("regressions", "repository_request");
    for p in &files {
        let bytes = std::fs::read(p).unwrap();
        let e = parse_load(&bytes[1..]).unwrap_err();
        assert_eq!(e.code(), "bad_request", "{}: {e}", p.display());
    }
    assert!(!files.is_empty());
}
