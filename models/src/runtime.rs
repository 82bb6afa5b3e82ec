//! ONNX Runtime set-up: load the shared library (ort `load-dynamic`), create one
//! environment with one shared intra-op thread pool, and register the requested
//! execution provider without any silent fallback to CPU.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Mutex;

use ort::environment::{Environment, GlobalThreadPoolOptions};
use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};

use crate::error::RuntimeError;

/// Where `make setup` puts the library, relative to the workspace root.
pub const WORKSPACE_ORT_LIB: &str = ".ort/lib/libonnxruntime.so";

/// The library's file name, as looked for beside the binary.
const ORT_LIB_NAME: &str = "libonnxruntime.so";

/// The environment variable naming the library (ort's own convention).
pub const ORT_LIB_ENV: &str = "ORT_DYLIB_PATH";

/// Finds the ONNX Runtime library when none was given, at run time (a path
/// baked in at build time would point into the build's checkout, which an
/// installed or copied binary may not have, or worse, silently share):
///
/// 1. `ORT_DYLIB_PATH`, when set and not empty;
/// 2. `libonnxruntime.so` beside the running executable;
/// 3. `.ort/lib/libonnxruntime.so` in the nearest directory at or above the
///    executable's (`target/release/x` finds the workspace's `.ort/lib`).
///
/// Returns the first that exists, or an error listing every place looked at.
pub fn locate_library() -> Result<PathBuf, RuntimeError> {
    let env = std::env::var_os(ORT_LIB_ENV).filter(|v| !v.is_empty()).map(PathBuf::from);
    let exe = std::env::current_exe().ok();
    locate_library_from(env, exe.as_deref())
}

fn locate_library_from(env: Option<PathBuf>, exe: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    // An explicit variable is used as given: a wrong one is an error about that
    // path (raised when loading), not a reason to pick another library.
    if let Some(path) = env {
        return Ok(path);
    }
    let mut searched = Vec::new();
    if let Some(dir) = exe.and_then(Path::parent) {
        let beside = dir.join(ORT_LIB_NAME);
        if beside.is_file() {
            return Ok(beside);
        }
        searched.push(beside);
        for ancestor in dir.ancestors() {
            let candidate = ancestor.join(WORKSPACE_ORT_LIB);
            if candidate.is_file() {
                return Ok(candidate);
            }
            searched.push(candidate);
        }
    }
    Err(RuntimeError::NoLibrary { searched })
}

/// An ONNX Runtime execution provider, as given to `--device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    /// The default CPU provider.
    Cpu,
    /// CUDA on the given GPU ordinal.
    Cuda(i32),
    /// TensorRT on the given GPU ordinal.
    TensorRt(i32),
}

impl FromStr for Device {
    type Err = RuntimeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || RuntimeError::BadDevice(s.to_owned());
        let (kind, ordinal) = match s.split_once(':') {
            Some((k, n)) => (k, n.parse::<i32>().ok().filter(|n| *n >= 0).ok_or_else(bad)?),
            None => (s, 0),
        };
        match kind.to_ascii_lowercase().as_str() {
            "cpu" if !s.contains(':') => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(ordinal)),
            "tensorrt" | "trt" => Ok(Device::TensorRt(ordinal)),
            _ => Err(bad()),
        }
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            Device::Cuda(n) => write!(f, "cuda:{n}"),
            Device::TensorRt(n) => write!(f, "tensorrt:{n}"),
        }
    }
}

/// How to set up ONNX Runtime.
#[derive(Debug, Clone)]
pub struct RuntimeConfig {
    /// Path of `libonnxruntime.so`; `None`: found by [`locate_library`].
    pub library: Option<PathBuf>,
    /// Execution provider.
    pub device: Device,
    /// Threads of the one intra-op pool shared by every session (0 = one per core).
    pub intra_threads: usize,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self { library: None, device: Device::Cpu, intra_threads: 0 }
    }
}

/// A loaded ONNX Runtime: the environment every session of the process shares.
#[derive(Clone)]
pub struct Runtime {
    env: Environment,
    device: Device,
    version: String,
    library: PathBuf,
    /// Threads of the shared intra-op pool (0 resolved to the cores).
    shared_threads: usize,
}

impl fmt::Debug for Runtime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Runtime").field("device", &self.device).field("version", &self.version).field("library", &self.library).finish()
    }
}

impl Runtime {
    /// Loads the library and builds the environment. Call first thing: with
    /// `load-dynamic`, any other ort call before this would panic on a bad path.
    ///
    /// ONNX Runtime allows one environment per process: the first call builds
    /// it, later calls with the same configuration share it, and a call with a
    /// different configuration is an error.
    pub fn init(config: &RuntimeConfig) -> Result<Self, RuntimeError> {
        static PROCESS: Mutex<Option<(RuntimeConfig, Runtime)>> = Mutex::new(None);
        let library = match &config.library {
            Some(path) => path.clone(),
            None => locate_library()?,
        };
        let library = std::path::absolute(&library).unwrap_or(library);
        let config = &RuntimeConfig { library: Some(library), ..config.clone() };
        let mut process = PROCESS.lock().map_err(|_| RuntimeError::Environment("set-up panicked earlier".into()))?;
        if let Some((existing, runtime)) = process.as_ref() {
            // The provider is chosen per session, so only the library and the pool are shared.
            if existing.library == config.library && existing.intra_threads == config.intra_threads {
                return Ok(Runtime { device: config.device, ..runtime.clone() });
            }
            return Err(RuntimeError::Environment(format!(
                "already set up in this process with {existing:?}; one environment per process, cannot switch to {config:?}"
            )));
        }
        let runtime = Self::build(config)?;
        *process = Some((config.clone(), runtime.clone()));
        Ok(runtime)
    }

    /// `config.library` is set (by [`init`](Self::init)) and absolute.
    fn build(config: &RuntimeConfig) -> Result<Self, RuntimeError> {
        let path = config.library.clone().unwrap_or_default();
        if !path.is_file() {
            return Err(RuntimeError::Library { path, message: "no such file".into() });
        }
        let lib_err = |message: String| RuntimeError::Library { path: path.clone(), message };
        let builder = ort::init_from(&path).map_err(|e| lib_err(e.to_string()))?;
        let version = ort::info().to_owned();
        // One pool for all four sessions: separate spinning pools fight over the
        // cores. Spinning is off because requests arrive in bursts, not back to back.
        let pool = GlobalThreadPoolOptions::default()
            .with_intra_threads(config.intra_threads)
            .and_then(|p| p.with_inter_threads(1))
            .and_then(|p| p.with_spin_control(false))
            .map_err(|e| RuntimeError::Environment(e.to_string()))?;
        let env =
            builder.with_name("tacsushi").with_global_thread_pool(pool).build().map_err(|e| RuntimeError::Environment(e.to_string()))?;
        let shared_threads = match config.intra_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        Ok(Self { env, device: config.device, version, library: path, shared_threads })
    }

    /// The library actually loaded (absolute), for start-up logs.
    pub fn library(&self) -> &Path {
        &self.library
    }

    /// Threads of the intra-op pool shared by sessions that have none of
    /// their own ([`RuntimeConfig::intra_threads`], 0 resolved to the cores).
    pub fn shared_threads(&self) -> usize {
        self.shared_threads
    }

    /// The execution provider sessions run on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// ONNX Runtime's build string, for logs.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// The memory the execution provider computes in, for binding outputs that
    /// stay on the device (IoBinding): host memory for CPU, the GPU's memory for
    /// CUDA and TensorRT (TensorRT runs on CUDA memory).
    pub fn device_memory(&self) -> Result<MemoryInfo<'static>, RuntimeError> {
        let (device, id) = match self.device {
            Device::Cpu => return self.host_memory(),
            Device::Cuda(id) | Device::TensorRt(id) => (AllocationDevice::CUDA, id),
        };
        MemoryInfo::new(device, id, AllocatorType::Device, MemoryType::Default).map_err(|e| self.provider_err(e.to_string()))
    }

    /// Host (CPU) memory, for outputs that are read on the host.
    pub fn host_memory(&self) -> Result<MemoryInfo<'static>, RuntimeError> {
        MemoryInfo::new(AllocationDevice::CPU, 0, AllocatorType::Device, MemoryType::Default).map_err(|e| self.provider_err(e.to_string()))
    }

    /// A session builder with the project's options: full graph optimisation,
    /// the shared pool, and the requested provider registered with
    /// `error_on_failure` so a missing GPU stops start-up instead of falling back.
    pub fn session_builder(&self) -> Result<SessionBuilder, RuntimeError> {
        let env_err = |e: String| RuntimeError::Environment(e);
        let builder = ort::session::Session::builder(&self.env)
            .map_err(|e| env_err(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| env_err(e.to_string()))?
            .with_intra_op_spinning(false)
            .map_err(|e| env_err(e.to_string()))?;
        self.register_provider(builder)
    }

    /// [`session_builder`](Self::session_builder), with the session's own
    /// intra-op pool of `threads` threads when `Some` (the shared pool when `None`).
    pub fn session_builder_threads(&self, threads: Option<usize>) -> Result<SessionBuilder, RuntimeError> {
        let builder = self.session_builder()?;
        let Some(n) = threads else { return Ok(builder) };
        let env_err = |e: String| RuntimeError::Environment(e);
        builder
            .with_independent_thread_pool()
            .map_err(|e| env_err(e.to_string()))?
            .with_intra_threads(n.max(1))
            .map_err(|e| env_err(e.to_string()))
    }

    #[allow(clippy::needless_return)]
    fn register_provider(&self, builder: SessionBuilder) -> Result<SessionBuilder, RuntimeError> {
        match self.device {
            Device::Cpu => Ok(builder),
            Device::Cuda(_id) => {
                #[cfg(feature = "cuda")]
                {
                    let ep = ort::ep::CUDA::default().with_device_id(_id).build().error_on_failure();
                    return builder.with_execution_providers([ep]).map_err(|e| self.provider_err(e.to_string()));
                }
                #[cfg(not(feature = "cuda"))]
                Err(RuntimeError::NotCompiled { device: self.device.to_string(), feature: "cuda" })
            }
            Device::TensorRt(_id) => {
                #[cfg(feature = "tensorrt")]
                {
                    let ep = ort::ep::TensorRT::default().with_device_id(_id).build().error_on_failure();
                    return builder.with_execution_providers([ep]).map_err(|e| self.provider_err(e.to_string()));
                }
                #[cfg(not(feature = "tensorrt"))]
                Err(RuntimeError::NotCompiled { device: self.device.to_string(), feature: "tensorrt" })
            }
        }
    }

    fn provider_err(&self, message: String) -> RuntimeError {
        RuntimeError::Provider { device: self.device.to_string(), message }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_devices() {
        assert_eq!("cpu".parse::<Device>().unwrap(), Device::Cpu);
        assert_eq!("cuda".parse::<Device>().unwrap(), Device::Cuda(0));
        assert_eq!("cuda:1".parse::<Device>().unwrap(), Device::Cuda(1));
        assert_eq!("tensorrt:2".parse::<Device>().unwrap(), Device::TensorRt(2));
        for bad in ["gpu", "cuda:-1", "cuda:x", "cpu:0", ""] {
            assert!(bad.parse::<Device>().is_err(), "{bad}");
        }
        assert_eq!(Device::Cuda(3).to_string(), "cuda:3");
    }

    #[test]
    fn missing_library_is_an_error_naming_path_and_fix() {
        let cfg = RuntimeConfig { library: Some("/nonexistent/libonnxruntime.so".into()), ..Default::default() };
        let msg = Runtime::init(&cfg).unwrap_err().to_string();
        assert!(msg.contains("/nonexistent/libonnxruntime.so") && msg.contains("make demo"), "{msg}");
    }

    /// A fake install: `root/target/release/server`, with the library wherever `lib` says.
    fn layout(name: &str, lib: Option<&str>) -> (PathBuf, PathBuf) {
        let root = std::env::temp_dir().join(format!("tacsushi-locate-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join("target/release")).unwrap();
        if let Some(lib) = lib {
            std::fs::create_dir_all(root.join(lib).parent().unwrap()).unwrap();
            std::fs::write(root.join(lib), b"not really a library").unwrap();
        }
        let exe = root.join("target/release/server");
        (root, exe)
    }

    #[test]
    fn the_library_is_found_from_the_running_binary_not_the_build_checkout() {
        // The workspace the binary sits in.
        let (root, exe) = layout("workspace", Some(".ort/lib/libonnxruntime.so"));
        assert_eq!(locate_library_from(None, Some(&exe)).unwrap(), root.join(".ort/lib/libonnxruntime.so"));
        // Beside the binary wins over the workspace's.
        std::fs::write(root.join("target/release/libonnxruntime.so"), b"x").unwrap();
        assert_eq!(locate_library_from(None, Some(&exe)).unwrap(), root.join("target/release/libonnxruntime.so"));
        // The variable wins over both, as given, even when it does not exist
        // (loading then fails naming it).
        let env = PathBuf::from("/elsewhere/libonnxruntime.so");
        assert_eq!(locate_library_from(Some(env.clone()), Some(&exe)).unwrap(), env);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn no_library_anywhere_names_the_flag_the_variable_and_the_set_up() {
        let (root, exe) = layout("none", None);
        let msg = locate_library_from(None, Some(&exe)).unwrap_err().to_string();
        for want in
            ["--ort-lib", "ORT_DYLIB_PATH", "make demo", "scripts/setup.sh", &root.join(".ort/lib/libonnxruntime.so").display().to_string()]
        {
            assert!(msg.contains(want), "{want:?} missing from: {msg}");
        }
        let _ = std::fs::remove_dir_all(&root);
    }
}
