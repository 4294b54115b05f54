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

/// An autodiff-enabled device for `choice`, checked. `allow_software` lets tests run the GPU code path on
/// a software rasteriser on purpose.
pub fn select(choice: DeviceChoice, allow_software: bool) -> Result<Device> {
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
             (see README, GPU install) or pass --device cpu"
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

#[allow(unused_variables)]
fn gpu_device(vulkan: bool) -> Result<Device> {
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
