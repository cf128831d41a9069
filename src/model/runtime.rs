//! ONNX Runtime as an explicit value: the shared library (`ort` with `load-dynamic`), its
//! process-wide environment and the execution provider sessions are built with. A new
//! provider (CUDA, TensorRT) is one new [`Device`] variant and one arm in
//! [`Runtime::session`].
//!
//! Library search order: `--ort-lib` / `SEA_ORT_LIB`; the project-local `.ort/` (made by
//! `scripts/setup-ort.sh`) in the working directory or any ancestor of the executable;
//! then next to the executable. A miss is [`SeaError::Runtime`] listing every path tried.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;

use crate::error::{Result, SeaError};

const LIB_NAMES: [&str; 2] = ["libonnxruntime.so", "libonnxruntime.so.1.31.1"];

/// Where sessions run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
}

impl Device {
    /// The name reported in model metadata and logs.
    pub fn name(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
        }
    }
}

/// How to find and configure the runtime.
#[derive(Debug, Clone, Default)]
pub struct RuntimeOptions {
    /// An explicit `libonnxruntime.so` (otherwise the search order above).
    pub library: Option<PathBuf>,
    pub device: Device,
}

/// The loaded ONNX Runtime library and the provider choice; cheap to clone.
#[derive(Debug, Clone)]
pub struct Runtime {
    env: Environment,
    library: PathBuf,
    device: Device,
}

/// The library is loaded once per process (ONNX Runtime allows one environment).
static LOADED: OnceLock<(Environment, PathBuf)> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

impl Runtime {
    /// Loads the library (first call) and returns the runtime for `opts.device`.
    pub fn init(opts: &RuntimeOptions) -> Result<Runtime> {
        let _guard = INIT.lock().unwrap_or_else(|p| p.into_inner());
        let (env, library) = match LOADED.get() {
            Some(loaded) => loaded.clone(),
            None => {
                let loaded = load(opts.library.as_deref())?;
                LOADED.get_or_init(|| loaded).clone()
            }
        };
        Ok(Runtime {
            env,
            library,
            device: opts.device,
        })
    }

    /// The execution provider sessions use.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The shared library in use.
    pub fn library(&self) -> &Path {
        &self.library
    }

    /// A session over the ONNX file at `path` on this runtime's device.
    pub fn session(&self, path: &Path, intra_threads: usize) -> ort::Result<Session> {
        let builder = Session::builder(&self.env)?
            .with_optimization_level(GraphOptimizationLevel::Level3)?
            .with_intra_threads(intra_threads)?
            .with_inter_threads(1)?;
        let mut builder = match self.device {
            Device::Cpu => builder,
        };
        builder.commit_from_file(path)
    }
}

/// Candidate library paths, in search order.
pub fn candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    if let Some(p) = explicit {
        return vec![p.to_path_buf()];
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
    dirs.iter()
        .flat_map(|d| LIB_NAMES.iter().map(move |n| d.join(n)))
        .collect()
}

fn load(explicit: Option<&Path>) -> Result<(Environment, PathBuf)> {
    let tried = candidates(explicit);
    let lib = tried.iter().find(|p| p.is_file()).ok_or_else(|| {
        let list: Vec<String> = tried.iter().map(|p| format!("  {}", p.display())).collect();
        SeaError::Runtime(format!(
            "ONNX Runtime library not found; run scripts/setup-ort.sh or pass --ort-lib / SEA_ORT_LIB. Tried:\n{}",
            list.join("\n")
        ))
    })?;
    let builder = ort::init_from(lib).map_err(|e| {
        SeaError::Runtime(format!("{}: cannot load ONNX Runtime: {e}", lib.display()))
    })?;
    let env = builder.with_name("sea-serve").build().map_err(|e| {
        SeaError::Runtime(format!(
            "{}: cannot create ONNX Runtime environment: {e}",
            lib.display()
        ))
    })?;
    Ok((env, lib.clone()))
}
