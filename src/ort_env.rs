//! Finding and initialising ONNX Runtime's shared library (`ort` with `load-dynamic`).
//!
//! Search order: `--ort-lib` / `SEA_ORT_LIB`; the project-local `.ort/` (made by
//! `scripts/setup-ort.sh`) in the working directory or any ancestor of the executable;
//! then next to the executable. A miss is an error listing every path tried.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;

use crate::error::{Result, SeaError};

const LIB_NAMES: [&str; 2] = ["libonnxruntime.so", "libonnxruntime.so.1.31.1"];

static ENV: OnceLock<Environment> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

/// Candidate library paths, in search order.
pub fn candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = explicit {
        out.push(p.to_path_buf());
        return out;
    }
    let mut dirs = vec![PathBuf::from(".ort")];
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf));
    if let Some(dir) = &exe_dir {
        dirs.extend(dir.ancestors().map(|a| a.join(".ort")));
        dirs.push(dir.clone());
        dirs.push(dir.join("lib"));
    }
    for d in dirs {
        for name in LIB_NAMES {
            out.push(d.join(name));
        }
    }
    out
}

/// The process-wide ONNX Runtime environment, initialised on first use.
pub fn environment(explicit: Option<&Path>) -> Result<Environment> {
    let _guard = INIT.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(env) = ENV.get() {
        return Ok(env.clone());
    }
    let tried = candidates(explicit);
    let lib = tried.iter().find(|p| p.is_file()).ok_or_else(|| {
        let list: Vec<String> = tried.iter().map(|p| format!("  {}", p.display())).collect();
        SeaError::Bundle(format!(
            "ONNX Runtime library not found; run scripts/setup-ort.sh or pass --ort-lib / SEA_ORT_LIB. Tried:\n{}",
            list.join("\n")
        ))
    })?;
    let builder = ort::init_from(lib).map_err(|e| {
        SeaError::Bundle(format!("{}: cannot load ONNX Runtime: {e}", lib.display()))
    })?;
    let env = builder.with_name("sea-serve").build().map_err(|e| {
        SeaError::Bundle(format!(
            "{}: cannot create ONNX Runtime environment: {e}",
            lib.display()
        ))
    })?;
    Ok(ENV.get_or_init(|| env).clone())
}
