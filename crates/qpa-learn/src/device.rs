//! Device selection: the one place that turns `--device cpu|wgpu|vulkan` into a burn device, and refuses a
//! software adapter (llvmpipe, lavapipe, SwiftShader) where a GPU was asked for: wgpu falls back to one
//! silently on a machine without a Vulkan loader.

use burn::tensor::Device;

use crate::error::{LearnError, Result};

/// The compute backends a build may offer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// burn's flex CPU backend (always built).
    Cpu,
    /// wgpu with the WGSL compiler (cargo feature `wgpu`).
    Wgpu,
    /// wgpu pinned to Vulkan, SPIR-V compiler (cargo feature `vulkan`).
    Vulkan,
}

impl std::str::FromStr for DeviceChoice {
    type Err = LearnError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "wgpu" => Ok(DeviceChoice::Wgpu),
            "vulkan" => Ok(DeviceChoice::Vulkan),
            other => Err(LearnError::Device(format!("unknown device `{other}` (expected cpu, wgpu or vulkan)"))),
        }
    }
}

const SOFTWARE_ADAPTERS: &[&str] = &["llvmpipe", "lavapipe", "swiftshader", "software"];

/// Set (to anything) to let `--device wgpu|vulkan` run on a software adapter: checking the GPU code path on
/// a machine without a GPU (Mesa's lavapipe), slowly.
pub const ALLOW_SOFTWARE_VAR: &str = "QPA_ALLOW_SOFTWARE_ADAPTER";

/// An autodiff-enabled device for `choice`, checked. `allow_software` (or [`ALLOW_SOFTWARE_VAR`] set) lets
/// the GPU code path run on a software rasteriser on purpose.
pub fn select(choice: DeviceChoice, allow_software: bool) -> Result<Device> {
    let allow_software = allow_software || std::env::var_os(ALLOW_SOFTWARE_VAR).is_some();
    let device = match choice {
        DeviceChoice::Cpu => return Ok(Device::flex().autodiff()),
        DeviceChoice::Wgpu => gpu_device(false)?,
        DeviceChoice::Vulkan => gpu_device(true)?,
    };
    let name = describe(&device);
    let lower = name.to_lowercase();
    if !allow_software && SOFTWARE_ADAPTERS.iter().any(|s| lower.contains(s)) {
        return Err(LearnError::Device(format!(
            "the {choice:?} adapter is a software renderer ({name}): install the GPU's Vulkan loader \
             (see README, GPU install) or pass --device cpu ({ALLOW_SOFTWARE_VAR}=1 runs it anyway)"
        )));
    }
    Ok(device.autodiff())
}

/// The adapter's name as burn reports it.
pub fn describe(device: &Device) -> String {
    #[cfg(any(feature = "wgpu", feature = "vulkan"))]
    if let Some(id) = device.identity() {
        return format!("{id:?}");
    }
    format!("{device:?}")
}

/// The environment variable that pins a GPU run to one discrete GPU by index (set by `qpa sweep --gpus`
/// and the Ray driver for each group's process); unset, the adapter is wgpu's default.
pub const GPU_INDEX_VAR: &str = "QPA_GPU";

/// The adapter `QPA_GPU` names, or the default one.
#[allow(dead_code)]
fn gpu_kind() -> Result<burn::tensor::DeviceKind> {
    match std::env::var(GPU_INDEX_VAR) {
        Ok(v) => v
            .trim()
            .parse::<usize>()
            .map(burn::tensor::DeviceKind::DiscreteGpu)
            .map_err(|_| LearnError::Device(format!("{GPU_INDEX_VAR}={v}: expected a GPU index (0, 1, ...)"))),
        Err(_) => Ok(burn::tensor::DeviceKind::DefaultDevice),
    }
}

/// Where a GPU build made with the `kernel-cache` feature keeps compiled kernels and autotune results
/// between processes; unset: `$XDG_CACHE_HOME/qpa/kernels` or `~/.cache/qpa/kernels`; `off`: nothing is kept.
/// A `cubecl.toml` (or `burn.toml` with a `[cubecl]` section) in the working directory or above wins over
/// both, as cubecl reads it.
pub const KERNEL_CACHE_VAR: &str = "QPA_KERNEL_CACHE";

/// The kernel cache directory [`KERNEL_CACHE_VAR`] chooses (`None`: off).
pub fn kernel_cache_dir() -> Option<std::path::PathBuf> {
    match std::env::var(KERNEL_CACHE_VAR) {
        Ok(v) if v == "off" => None,
        Ok(v) if !v.is_empty() => Some(v.into()),
        _ => {
            let base = std::env::var_os("XDG_CACHE_HOME")
                .map(std::path::PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")))?;
            Some(base.join("qpa").join("kernels"))
        }
    }
}

/// Give cubecl qpa's defaults before the first GPU device exists: kernels and autotune results persist
/// in [`kernel_cache_dir`] (with `kernel-cache`). Does nothing where a cubecl config file is present or
/// cubecl was configured already.
#[cfg(feature = "kernel-cache")]
fn configure_cubecl() {
    use cubecl_runtime::config::{CubeClRuntimeConfig, RuntimeConfig, cache::CacheConfig};
    let user_file = std::env::current_dir().ok().is_some_and(|cwd| {
        cwd.ancestors().any(|d| ["cubecl.toml", "CubeCL.toml", "burn.toml", "Burn.toml"].iter().any(|f| d.join(f).is_file()))
    });
    if user_file {
        return;
    }
    let mut config = CubeClRuntimeConfig::default().override_from_env();
    match kernel_cache_dir() {
        Some(dir) => {
            if let Err(e) = std::fs::create_dir_all(&dir) {
                eprintln!("qpa: kernel cache {} unusable ({e}); kernels are compiled afresh", dir.display());
                config.autotune.disable_cache = true;
            } else {
                config.environment.path = CacheConfig::Directory(dir);
                config.compilation.cache = true;
            }
        }
        None => config.autotune.disable_cache = true,
    }
    let _ = CubeClRuntimeConfig::try_set(config);
}

#[cfg(not(feature = "kernel-cache"))]
fn configure_cubecl() {}

#[allow(unused_variables)]
fn gpu_device(vulkan: bool) -> Result<Device> {
    configure_cubecl();
    #[cfg(feature = "vulkan")]
    if vulkan {
        return Ok(Device::vulkan(gpu_kind()?));
    }
    #[cfg(feature = "wgpu")]
    if !vulkan {
        return Ok(Device::wgpu(gpu_kind()?));
    }
    Err(LearnError::Device(format!(
        "this build has no {} backend: rebuild with `--features {}`",
        if vulkan { "vulkan" } else { "wgpu" },
        if vulkan { "vulkan" } else { "wgpu" }
    )))
}
