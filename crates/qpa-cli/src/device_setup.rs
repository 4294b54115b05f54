//! `--device` to a burn device, with what the CUDA backend needs put in place first: the driver, NVRTC
//! and the CUDA headers located ([`qpa_learn::cuda_install`]), NVRTC loaded by its full path where it
//! lies outside the loader's path (the `nvidia` pip wheels PyTorch and JAX install), so no environment
//! variable is needed. A missing piece is an error naming it and where it was looked for.

use anyhow::Result;
use burn::tensor::Device;
use qpa_learn::device::DeviceChoice;

/// The burn device for `choice`, checked (see [`qpa_learn::device::select`]).
pub fn select(choice: DeviceChoice) -> Result<Device> {
    if choice == DeviceChoice::Cuda && cfg!(feature = "cuda") {
        let install = qpa_learn::cuda_install::locate(&qpa_learn::cuda_install::SearchPath::from_environment(&python_paths()))?;
        preload(&install)?;
    }
    Ok(qpa_learn::device::select(choice, false)?)
}

/// Python's `sys.path` (where the `nvidia` wheels are), empty in a build without Python.
fn python_paths() -> Vec<std::path::PathBuf> {
    #[cfg(feature = "python-bridge")]
    {
        use pyo3::prelude::*;
        let paths = Python::attach(|py| -> PyResult<Vec<String>> { py.import("sys")?.getattr("path")?.extract() });
        paths.unwrap_or_default().into_iter().filter(|p| !p.is_empty()).map(Into::into).collect()
    }
    #[cfg(not(feature = "python-bridge"))]
    Vec::new()
}

/// Load NVRTC (and its builtins) by full path, globally, so that the backend's lookup by name finds them
/// loaded. Through Python's `ctypes`; a build without Python relies on the loader's path alone.
fn preload(install: &qpa_learn::cuda_install::CudaInstall) -> Result<()> {
    #[cfg(feature = "python-bridge")]
    {
        use pyo3::prelude::*;
        use pyo3::types::PyDict;
        for lib in install.preload() {
            Python::attach(|py| -> PyResult<()> {
                let ctypes = py.import("ctypes")?;
                let kwargs = PyDict::new(py);
                kwargs.set_item("mode", ctypes.getattr("RTLD_GLOBAL")?)?;
                ctypes.getattr("CDLL")?.call((lib.to_string_lossy().into_owned(),), Some(&kwargs))?;
                Ok(())
            })
            .map_err(|e| anyhow::anyhow!("--device cuda: loading {} failed: {e}", lib.display()))?;
        }
    }
    #[cfg(not(feature = "python-bridge"))]
    let _ = install;
    Ok(())
}
