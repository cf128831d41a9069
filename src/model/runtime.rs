//! ONNX Runtime as an explicit value: the shared library (`ort` with `load-dynamic`), its
//! process-wide environment and the execution provider sessions are built with (CPU, CUDA
//! or TensorRT; a new provider is one [`Device`] variant with an arm in each of
//! [`Device::name`], `DeviceChoice::from_str`, `providers` and `check_provider`). A requested GPU provider the library lacks is an error naming
//! the library and the providers it has — never a silent fall back to the CPU; only
//! `--device auto` falls back, and says so.
//!
//! Library search order: `--ort-lib` / `SEA_ORT_LIB`; the project-local `.ort/` (made by
//! `scripts/setup-ort.sh`) in the working directory or any ancestor of the executable;
//! then next to the executable. A miss is [`SeaError::Runtime`] listing every path tried.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::ep::{self, ExecutionProvider as _, ExecutionProviderDispatch};
use ort::session::Session;
use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};

use crate::error::{Result, SeaError};

const LIB_NAMES: [&str; 2] = ["libonnxruntime.so", "libonnxruntime.so.1.31.1"];

/// Where sessions run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
    /// The CUDA execution provider on GPU N.
    Cuda(u32),
    /// The TensorRT execution provider on GPU N (CUDA for what TensorRT does not take).
    TensorRt(u32),
}

impl Device {
    /// The name reported in model metadata, metrics and logs (`cpu`, `cuda:0`, ...).
    pub fn name(self) -> String {
        match self {
            Device::Cpu => "cpu".into(),
            Device::Cuda(n) => format!("cuda:{n}"),
            Device::TensorRt(n) => format!("tensorrt:{n}"),
        }
    }
}

/// What `--device` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// Exactly this provider; start-up fails if it cannot be used.
    Exact(Device),
    /// CUDA on GPU 0 when the library and a device allow it, else the CPU (logged).
    #[default]
    Auto,
}

impl std::str::FromStr for DeviceChoice {
    type Err = String;

    /// `cpu`, `cuda`, `cuda:N`, `tensorrt`, `tensorrt:N` or `auto`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (kind, index) = s.trim().split_once(':').unwrap_or((s.trim(), "0"));
        let n: u32 = index
            .parse()
            .map_err(|_| format!("{s:?}: the GPU index must be a number"))?;
        Ok(match kind {
            "cpu" if !s.contains(':') => DeviceChoice::Exact(Device::Cpu),
            "cuda" => DeviceChoice::Exact(Device::Cuda(n)),
            "tensorrt" => DeviceChoice::Exact(Device::TensorRt(n)),
            "auto" if !s.contains(':') => DeviceChoice::Auto,
            _ => {
                return Err(format!(
                    "{s:?}: expected cpu, cuda[:N], tensorrt[:N] or auto"
                ));
            }
        })
    }
}

/// How to find and configure the runtime.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    /// An explicit `libonnxruntime.so` (otherwise the search order above).
    pub library: Option<PathBuf>,
    pub device: DeviceChoice,
    pub gpu: GpuOptions,
    /// Whether intra-op threads spin between operators (ONNX Runtime's default: yes).
    pub spinning: bool,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions {
            library: None,
            device: DeviceChoice::Exact(Device::Cpu),
            gpu: GpuOptions::default(),
            spinning: true,
        }
    }
}

/// The CUDA provider's options (also under TensorRT, for the nodes CUDA runs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GpuOptions {
    /// Cap on the CUDA memory arena, in bytes (`None`: no cap). With a cap the arena grows
    /// by what each allocation needs instead of doubling, so it stays close to the model's
    /// real use.
    pub memory_limit: Option<u64>,
    pub conv_search: ConvSearch,
}

/// How cuDNN picks a convolution algorithm (`--cudnn-conv-algo-search`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ConvSearch {
    /// Benchmark every algorithm on the first run of each shape (ONNX Runtime's default):
    /// the fastest, at a slow first batch and a memory peak.
    #[default]
    Exhaustive,
    /// cuDNN's heuristics: no benchmark, usually as fast.
    Heuristic,
    /// cuDNN's default algorithm.
    Default,
}

/// The loaded ONNX Runtime library and the provider choice; cheap to clone.
#[derive(Debug, Clone)]
pub struct Runtime {
    env: Environment,
    library: PathBuf,
    device: Device,
    gpu: GpuOptions,
    spinning: bool,
    /// Why `--device auto` chose the CPU, when it did.
    fallback: Option<String>,
}

/// The library is loaded once per process (ONNX Runtime allows one environment).
static LOADED: OnceLock<(Environment, PathBuf)> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

impl Runtime {
    /// Loads the library (first call) and returns the runtime for `opts.device`.
    pub fn init(opts: &RuntimeOptions) -> Result<Runtime> {
        if opts.device == DeviceChoice::Exact(Device::Cpu) && opts.gpu != GpuOptions::default() {
            return Err(SeaError::Runtime(
                "--gpu-mem-limit-mb and --cudnn-conv-algo-search configure a GPU provider, and --device is cpu".into(),
            ));
        }
        let _guard = INIT.lock().unwrap_or_else(|p| p.into_inner());
        let (env, library) = match LOADED.get() {
            Some(loaded) => loaded.clone(),
            None => {
                let loaded = load(opts.library.as_deref())?;
                LOADED.get_or_init(|| loaded).clone()
            }
        };
        let (device, fallback) = match opts.device {
            DeviceChoice::Exact(d) => {
                check_provider(d, opts.gpu, &env, &library)?;
                (d, None)
            }
            DeviceChoice::Auto => match check_provider(Device::Cuda(0), opts.gpu, &env, &library) {
                Ok(()) => (Device::Cuda(0), None),
                Err(e) => {
                    tracing::warn!(reason = %e, "--device auto: using the CPU");
                    (Device::Cpu, Some(e.to_string()))
                }
            },
        };
        Ok(Runtime {
            env,
            library,
            device,
            gpu: opts.gpu,
            spinning: opts.spinning,
            fallback,
        })
    }

    /// Why `--device auto` fell back to the CPU (`None`: it did not, or was not asked).
    pub fn fallback(&self) -> Option<&str> {
        self.fallback.as_deref()
    }

    /// The execution provider sessions use.
    pub fn device(&self) -> Device {
        self.device
    }

    /// A session over the ONNX file at `path` on this runtime's device. A provider that
    /// cannot be registered (a CUDA library or the device missing) is [`SeaError::Runtime`].
    pub fn session(&self, path: &Path, intra_threads: usize) -> Result<Session> {
        let shown = path.display();
        let bundle =
            |e: ort::Error| SeaError::Bundle(format!("{shown}: cannot load ONNX model: {e}"));
        let builder = self.builder(intra_threads).map_err(bundle)?;
        let mut builder = register(builder, self.device, self.gpu, &self.library)?;
        builder.commit_from_file(path).map_err(bundle)
    }

    fn builder(&self, intra_threads: usize) -> ort::Result<SessionBuilder> {
        Ok(Session::builder(&self.env)?
            .with_optimization_level(GraphOptimizationLevel::Level3)?
            .with_intra_threads(intra_threads)?
            .with_intra_op_spinning(self.spinning)?
            .with_inter_threads(1)?)
    }
}

/// Registers `device`'s providers (before the CPU's) on `builder`.
fn register(
    builder: SessionBuilder,
    device: Device,
    gpu: GpuOptions,
    library: &Path,
) -> Result<SessionBuilder> {
    let providers = providers(device, gpu);
    if providers.is_empty() {
        return Ok(builder);
    }
    builder.with_execution_providers(providers).map_err(|e| {
        SeaError::Runtime(format!(
            "--device {}: ONNX Runtime ({}) cannot register the provider: {e} (the CUDA 13 runtime, cuBLAS, cuFFT and cuDNN 9 must be findable, and the GPU present)",
            device.name(),
            library.display()
        ))
    })
}

/// The execution providers of `device` (none for the CPU).
fn providers(device: Device, gpu: GpuOptions) -> Vec<ExecutionProviderDispatch> {
    let cuda = |n: u32| {
        let mut cuda = ep::CUDA::default()
            .with_device_id(n as i32)
            .with_conv_algorithm_search(match gpu.conv_search {
                ConvSearch::Exhaustive => ep::cuda::ConvAlgorithmSearch::Exhaustive,
                ConvSearch::Heuristic => ep::cuda::ConvAlgorithmSearch::Heuristic,
                ConvSearch::Default => ep::cuda::ConvAlgorithmSearch::Default,
            });
        if let Some(limit) = gpu.memory_limit {
            cuda = cuda
                .with_memory_limit(usize::try_from(limit).unwrap_or(usize::MAX))
                .with_arena_extend_strategy(ep::ArenaExtendStrategy::SameAsRequested);
        }
        cuda.build().error_on_failure()
    };
    match device {
        Device::Cpu => vec![],
        Device::Cuda(n) => vec![cuda(n)],
        // TensorRT first; CUDA for the nodes TensorRT does not take.
        Device::TensorRt(n) => vec![
            ep::TensorRT::default()
                .with_device_id(n as i32)
                .build()
                .error_on_failure(),
            cuda(n),
        ],
    }
}

/// Checks that `device`'s provider can be used: the library has it (the CPU build has none),
/// and it registers (its CUDA libraries load, the device exists).
fn check_provider(
    device: Device,
    gpu: GpuOptions,
    env: &Environment,
    library: &Path,
) -> Result<()> {
    let available = match device {
        Device::Cpu => return Ok(()),
        Device::Cuda(_) => ep::CUDA::is_available(),
        Device::TensorRt(_) => ep::TensorRT::is_available(),
    };
    match available {
        Ok(true) => {
            let builder = Session::builder(env).map_err(|e| SeaError::Runtime(e.to_string()))?;
            register(builder, device, gpu, library).map(drop)
        }
        Ok(false) => Err(SeaError::Runtime(format!(
            "--device {}: the ONNX Runtime library {} has no {} execution provider (it is the CPU build); install the GPU build with scripts/setup-ort.sh --gpu and pass --ort-lib .ort-gpu/libonnxruntime.so",
            device.name(),
            library.display(),
            match device {
                Device::TensorRt(_) => "TensorRT",
                _ => "CUDA",
            }
        ))),
        Err(e) => Err(SeaError::Runtime(format!(
            "--device {}: cannot list the providers of {}: {e}",
            device.name(),
            library.display()
        ))),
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
