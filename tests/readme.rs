//! The README stays true to the code: every `SEA_*` variable of `serve` and every error the
//! code can return (its HTTP status and machine code) appear in it.

use clap::CommandFactory;
use sea_serve::SeaError;
use sea_serve::api::edge::http::status_of;
use sea_serve::config::Cli;

fn readme() -> String {
    std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .unwrap()
}

/// One of each error (a new variant does not compile here until it is listed).
fn every_error() -> Vec<SeaError> {
    let s = String::new;
    let all = vec![
        SeaError::BadImage(s()),
        SeaError::BadRequest(s()),
        SeaError::TooLarge(s()),
        SeaError::UnsupportedMediaType(s()),
        SeaError::BadOptions(s()),
        SeaError::UnknownLabel(s()),
        SeaError::UnknownPair(s()),
        SeaError::BadText(s()),
        SeaError::UnknownWords(s()),
        SeaError::NoTextEncoder(s()),
        SeaError::Overloaded { retry_after_s: 1 },
        SeaError::OverBudget { retry_after_s: 1 },
        SeaError::NotReady(s()),
        SeaError::DeadlineExceeded { waited_ms: 1 },
        SeaError::Stale {
            age_ms: 2,
            max_age_ms: 1,
        },
        SeaError::Superseded,
        SeaError::ReadTimeout(s()),
        SeaError::Unauthorized(s()),
        SeaError::NotFound(s()),
        SeaError::ModelControl(s()),
        SeaError::Bundle(s()),
        SeaError::Runtime(s()),
        SeaError::InferenceFailed(s()),
        SeaError::Internal(s()),
    ];
    for e in &all {
        match e {
            SeaError::BadImage(_)
            | SeaError::BadRequest(_)
            | SeaError::TooLarge(_)
            | SeaError::UnsupportedMediaType(_)
            | SeaError::BadOptions(_)
            | SeaError::UnknownLabel(_)
            | SeaError::UnknownPair(_)
            | SeaError::BadText(_)
            | SeaError::UnknownWords(_)
            | SeaError::NoTextEncoder(_)
            | SeaError::Overloaded { .. }
            | SeaError::OverBudget { .. }
            | SeaError::NotReady(_)
            | SeaError::DeadlineExceeded { .. }
            | SeaError::Stale { .. }
            | SeaError::Superseded
            | SeaError::ReadTimeout(_)
            | SeaError::Unauthorized(_)
            | SeaError::NotFound(_)
            | SeaError::ModelControl(_)
            | SeaError::Bundle(_)
            | SeaError::Runtime(_)
            | SeaError::InferenceFailed(_)
            | SeaError::Internal(_) => {}
        }
    }
    all
}

#[test]
fn every_env_variable_is_documented() {
    let readme = readme();
    let cli = Cli::command();
    let serve = cli.find_subcommand("serve").unwrap();
    let mut missing = Vec::new();
    for arg in serve.get_arguments() {
        if let Some(env) = arg.get_env() {
            let env = env.to_string_lossy().to_string();
            if !readme.contains(&format!("`{env}`")) {
                missing.push(env);
            }
        }
    }
    assert!(missing.is_empty(), "README lacks {missing:?}");
}

#[test]
fn every_error_status_and_code_is_documented() {
    let readme = readme();
    for e in every_error() {
        let status = status_of(&e).as_u16().to_string();
        assert!(
            readme.contains(&status),
            "README lacks status {status} ({e:?})"
        );
        let code = format!("`{}`", e.code());
        assert!(readme.contains(&code), "README lacks code {code}");
    }
}
