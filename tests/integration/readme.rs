//! The README stays true to the code: every `SEA_*` variable of `serve` and every error the
//! code can return has its row in the error table (HTTP status, machine code, gRPC code).

use clap::CommandFactory;
use sea_serve::SeaError;
use sea_serve::api::edge::grpc::status_of as grpc_status_of;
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
        SeaError::RateLimited {
            message: s(),
            retry_after_s: 1,
        },
        SeaError::NotReady(s()),
        SeaError::DeadlineExceeded { waited_ms: 1 },
        SeaError::Stale {
            age_ms: 2,
            max_age_ms: 1,
        },
        SeaError::Superseded,
        SeaError::ReadTimeout(s()),
        SeaError::Unauthorized(s()),
        SeaError::Forbidden(s()),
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
            | SeaError::RateLimited { .. }
            | SeaError::NotReady(_)
            | SeaError::DeadlineExceeded { .. }
            | SeaError::Stale { .. }
            | SeaError::Superseded
            | SeaError::ReadTimeout(_)
            | SeaError::Unauthorized(_)
            | SeaError::Forbidden(_)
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
fn every_error_has_its_row_in_the_error_table() {
    let readme = readme();
    // `| 400 | `code` | INVALID_ARGUMENT | when |` → (status, code, gRPC code).
    let rows: Vec<Vec<&str>> = readme
        .lines()
        .filter(|l| l.starts_with("| ") && l.contains("| `"))
        .map(|l| l.split('|').map(str::trim).collect())
        .collect();
    for e in every_error() {
        let status = status_of(&e).as_u16().to_string();
        let code = format!("`{}`", e.code());
        let grpc = upper_snake(&format!("{:?}", grpc_status_of(e.clone()).code()));
        let row = rows
            .iter()
            .find(|r| r.get(2) == Some(&code.as_str()))
            .unwrap_or_else(|| panic!("the README's error table has no row for {code}"));
        assert_eq!(
            (row[1], row[3]),
            (status.as_str(), grpc.as_str()),
            "the README's row for {code}"
        );
    }
}

/// `InvalidArgument` → `INVALID_ARGUMENT`.
fn upper_snake(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

#[test]
fn the_client_knows_every_error_and_reads_its_metadata() {
    for e in every_error() {
        let status = grpc_status_of(e.clone());
        // What the Rust client makes of the status the server sends.
        let got = sea_client::Error::from(status.clone());
        assert_eq!(got.code().as_str(), e.code(), "{e}");
        // A stream frame's error carries only the code: the client's status for it.
        assert_eq!(
            got.code().status(),
            status.code(),
            "{e}: sea_client::Code::status"
        );
        assert!(
            !matches!(got.code(), sea_client::Code::Other(_)),
            "sea_client::Code lacks {}",
            e.code()
        );
        let wait = e
            .retry_after_s()
            .map(|s| std::time::Duration::from_secs(s.into()));
        let sea_client::Error::Status {
            status: code,
            retry_after,
            ..
        } = got
        else {
            panic!("{e}: not a status")
        };
        assert_eq!((code, retry_after), (status.code(), wait), "{e}");
    }
}
