//! `--device` to a burn device, with what the CUDA backend needs put in place first: the driver, NVRTC
//! and the CUDA headers located ([`qpa_learn::cuda_install`]), NVRTC loaded by its full path where it
//! lies outside the loader's path (the `nvidia` pip wheels PyTorch and JAX install), so no environment
//! variable is needed; on `cuda` cuBLAS too (the default matmul way there; `QPA_MATMUL=cublas` is refused
//! for any other device). A missing piece is an error naming it and where it was looked for.

use crate::error::Result;
use burn::tensor::Device;
use qpa_learn::cuda_install::{SearchPath, locate, locate_cublas};
use qpa_learn::device::DeviceChoice;
use qpa_learn::nets::{MatmulWay, matmul_way_named, set_default_matmul_way};

/// The burn device for `choice`, checked (see [`qpa_learn::device::select`]). On `--device cuda` in a build
/// with `cuda` the networks' matmuls go to cuBLAS unless `QPA_MATMUL` names another way: its first update
/// takes seconds where cubecl's matmul compiles and tunes for minutes, and it is exact f32 where cubecl's
/// rounds to TF32 (`bench/results/2026-12-24-h200-cublas-sac.md`). Where cuBLAS is not found that default
/// falls back to cubecl's matmul with a warning; an explicit `QPA_MATMUL=cublas` is an error instead.
pub fn select(choice: DeviceChoice) -> Result<Device> {
    let named = matmul_way_named().map_err(crate::error::TrainError::msg)?;
    let way = named.unwrap_or(MatmulWay::Pieces);
    qpa_learn::device::check_matmul_way(way, choice)?;
    if choice == DeviceChoice::Cuda && qpa_learn::device::cuda_built() {
        let search = SearchPath::from_environment(&python_paths());
        preload(&locate(&search)?.preload())?;
        match named {
            Some(MatmulWay::Cublas) => load_cublas(&search).map_err(|e| crate::err!("QPA_MATMUL=cublas: {e}"))?,
            Some(_) => {}
            None => match load_cublas(&search) {
                Ok(()) => set_default_matmul_way(MatmulWay::Cublas),
                Err(e) => eprintln!(
                    "qpa: cuBLAS not loaded ({e}); the networks' matmuls use cubecl's, whose first update compiles \
                     and tunes for minutes (QPA_MATMUL=pieces silences this)"
                ),
            },
        }
    }
    Ok(qpa_learn::device::select(choice, false)?)
}

/// cuBLAS and cuBLASLt located ([`locate_cublas`]), loaded by full path, and checked to load.
fn load_cublas(search: &SearchPath) -> Result<()> {
    preload(&locate_cublas(search)?.preload())?;
    qpa_learn::nets::cublas_loads().map_err(crate::error::TrainError::msg)
}

/// Python's `sys.path` (where the `nvidia` wheels are), empty in a build without Python.
fn python_paths() -> Vec<std::path::PathBuf> {
    #[cfg(feature = "python")]
    {
        use pyo3::prelude::*;
        let paths = Python::attach(|py| -> PyResult<Vec<String>> { py.import("sys")?.getattr("path")?.extract() });
        paths.unwrap_or_default().into_iter().filter(|p| !p.is_empty()).map(Into::into).collect()
    }
    #[cfg(not(feature = "python"))]
    Vec::new()
}

/// Load `libs` (NVRTC and its builtins, cuBLAS) by full path, in order, globally, so that the backend's
/// lookup by name finds them loaded. Through Python's `ctypes`; a build without Python relies on the
/// loader's path alone.
fn preload(libs: &[std::path::PathBuf]) -> Result<()> {
    #[cfg(feature = "python")]
    {
        use pyo3::prelude::*;
        use pyo3::types::PyDict;
        for lib in libs {
            Python::attach(|py| -> PyResult<()> {
                let ctypes = py.import("ctypes")?;
                let kwargs = PyDict::new(py);
                kwargs.set_item("mode", ctypes.getattr("RTLD_GLOBAL")?)?;
                ctypes.getattr("CDLL")?.call((lib.to_string_lossy().into_owned(),), Some(&kwargs))?;
                Ok(())
            })
            .map_err(|e| crate::err!("--device cuda: loading {} failed: {e}", lib.display()))?;
        }
    }
    #[cfg(not(feature = "python"))]
    let _ = libs;
    Ok(())
}
