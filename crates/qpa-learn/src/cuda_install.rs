//! Where the CUDA backend's run-time pieces are on this machine. burn's CUDA backend (cubecl, through
//! cudarc) opens the driver (`libcuda.so.1`) and NVRTC (`libnvrtc.so.13`) by name when the first kernel
//! compiles, and hands NVRTC the CUDA headers under `$CUDA_PATH/include` (else `/usr/local/cuda`,
//! `/opt/cuda`, `/usr` with an `nvcc`); a piece that is missing surfaces there as a panic deep inside a
//! kernel launch. [`locate`] finds them first, so `--device cuda` either starts with every piece in place or
//! stops with an error naming what is missing and every place it looked.
//!
//! NVRTC usually comes as the `nvidia` pip wheels that PyTorch and JAX install (`site-packages/nvidia/cu13/lib`
//! for CUDA 13, `nvidia/cuda_nvrtc/lib` for CUDA 12's layout), which no loader path names: the caller loads
//! the located files by full path before the backend starts (qpa-cli does, through Python's `ctypes`), and
//! the backend's own lookup by name then finds them already loaded.
//!
//! cuBLAS (`QPA_MATMUL=cublas`: `libcublas.so.13`, which needs `libcublasLt.so.13`) is found the same way by
//! [`locate_cublas`], both from one directory (one release: a `libcublas` of one CUDA release beside the
//! `libcublasLt` of another fails to start), only when it is asked for.

use std::path::{Path, PathBuf};

use crate::error::{LearnError, Result};

/// The NVRTC major version the CUDA build's bindings are pinned to (cudarc feature `cuda-13000`).
pub const NVRTC_MAJOR: u32 = 13;

/// The headers burn's CUDA kernels include (relative to a CUDA root's `include/`): half and bfloat types,
/// and the tensor-core matmul's `mma.h`, which needs `crt/mma.h` (the pip runtime wheel lacks it).
pub const REQUIRED_HEADERS: &[&str] = &["cuda_fp16.h", "cuda_bf16.h", "mma.h", "crt/mma.h"];

/// Everything the CUDA backend loads or reads at run time, as found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CudaInstall {
    /// The driver library, `libcuda.so.1`.
    pub driver: PathBuf,
    /// NVRTC, `libnvrtc.so.13`.
    pub nvrtc: PathBuf,
    /// NVRTC's builtins (`libnvrtc-builtins.so.13.*`), which NVRTC opens itself; loaded first where found.
    pub nvrtc_builtins: Option<PathBuf>,
    /// The CUDA root whose `include/` NVRTC compiles against: the one cubecl will pick.
    pub cuda_root: PathBuf,
}

impl CudaInstall {
    /// The libraries to load by full path before the backend starts, in load order.
    pub fn preload(&self) -> Vec<PathBuf> {
        self.nvrtc_builtins.iter().cloned().chain([self.nvrtc.clone()]).collect()
    }
}

/// cuBLAS as found: both libraries of one directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CublasLibs {
    /// `libcublas.so.13`.
    pub cublas: PathBuf,
    /// `libcublasLt.so.13`, which `libcublas` loads by name.
    pub cublas_lt: PathBuf,
}

impl CublasLibs {
    /// The libraries to load by full path, in load order (cuBLASLt first, so that cuBLAS's own lookup of it
    /// by name finds it loaded).
    pub fn preload(&self) -> Vec<PathBuf> {
        vec![self.cublas_lt.clone(), self.cublas.clone()]
    }
}

/// The places [`locate`] looks, in order: a test builds one by hand, [`SearchPath::from_environment`] reads
/// the machine's.
#[derive(Debug, Clone, Default)]
pub struct SearchPath {
    /// Directories searched for the driver and NVRTC, in order.
    pub lib_dirs: Vec<PathBuf>,
    /// `$CUDA_PATH` when set: then it is the only CUDA root (cubecl reads nothing else).
    pub cuda_path: Option<PathBuf>,
    /// The CUDA roots cubecl tries when `CUDA_PATH` is unset, in its order.
    pub default_roots: Vec<PathBuf>,
}

impl SearchPath {
    /// This machine's: `LD_LIBRARY_PATH`, NVRTC's pip wheels under each of `python_paths` (Python's
    /// `sys.path`), the CUDA roots' `lib64`, the directories of the loader's cache (`ldconfig -p`) and the
    /// usual driver directories.
    pub fn from_environment(python_paths: &[PathBuf]) -> Self {
        let cuda_path = std::env::var_os("CUDA_PATH").filter(|v| !v.is_empty()).map(PathBuf::from);
        // cubecl's order; /usr only where an nvcc is there (cubecl's test for a toolkit installed as system packages)
        let mut default_roots: Vec<PathBuf> = ["/usr/local/cuda", "/opt/cuda"].iter().map(PathBuf::from).collect();
        if Path::new("/usr/bin/nvcc").exists() {
            default_roots.push("/usr".into());
        }
        let mut lib_dirs: Vec<PathBuf> = std::env::var_os("LD_LIBRARY_PATH")
            .map(|v| std::env::split_paths(&v).filter(|p| !p.as_os_str().is_empty()).collect())
            .unwrap_or_default();
        for p in python_paths {
            lib_dirs.push(p.join("nvidia").join(format!("cu{NVRTC_MAJOR}")).join("lib"));
            lib_dirs.push(p.join("nvidia").join("cuda_nvrtc").join("lib"));
        }
        for root in cuda_path.iter().chain(&default_roots) {
            lib_dirs.push(root.join("lib64"));
            lib_dirs.push(root.join("targets/x86_64-linux/lib"));
        }
        lib_dirs.extend(loader_cache_dirs());
        lib_dirs.extend(
            ["/usr/local/nvidia/lib64", "/usr/local/nvidia/lib", "/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib/wsl/lib"]
                .iter()
                .map(PathBuf::from),
        );
        let mut seen = std::collections::HashSet::new();
        lib_dirs.retain(|d| seen.insert(d.clone()));
        SearchPath { lib_dirs, cuda_path, default_roots }
    }
}

/// The directories of the libraries in the dynamic loader's cache (`ldconfig -p`); none where it cannot run.
fn loader_cache_dirs() -> Vec<PathBuf> {
    let Ok(out) = std::process::Command::new("ldconfig").arg("-p").output() else {
        return Vec::new();
    };
    let mut dirs: Vec<PathBuf> = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        if let Some((_, path)) = line.split_once("=> ")
            && let Some(dir) = Path::new(path.trim()).parent()
            && !dirs.iter().any(|d| d == dir)
        {
            dirs.push(dir.to_path_buf());
        }
    }
    dirs
}

/// The first `name` in `dirs`.
fn find_in(dirs: &[PathBuf], name: &str) -> Option<PathBuf> {
    dirs.iter().map(|d| d.join(name)).find(|p| p.is_file())
}

/// The first file in `dir` whose name starts with `prefix` (sorted, so the choice does not depend on the
/// directory's order).
fn find_prefixed(dir: &Path, prefix: &str) -> Option<PathBuf> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect();
    names.sort();
    names.into_iter().next()
}

/// The directories of `dirs` that exist, for an error message (the search tries more: every place a
/// library could be, most of which a given machine does not have).
fn listed(dirs: &[PathBuf]) -> String {
    let existing: Vec<String> = dirs.iter().filter(|d| d.is_dir()).map(|d| d.display().to_string()).collect();
    if existing.is_empty() {
        return format!("none of the {} directories searched exists", dirs.len());
    }
    existing.join(", ")
}

/// Find the driver, NVRTC and the CUDA headers along `search`; an error names every missing piece and where
/// it was looked for.
pub fn locate(search: &SearchPath) -> Result<CudaInstall> {
    let mut missing: Vec<String> = Vec::new();
    let driver = find_in(&search.lib_dirs, "libcuda.so.1");
    if driver.is_none() {
        missing.push("the NVIDIA driver library libcuda.so.1 (is this a machine with an NVIDIA GPU and its driver?)".to_string());
    }
    let nvrtc_name = format!("libnvrtc.so.{NVRTC_MAJOR}");
    let nvrtc = find_in(&search.lib_dirs, &nvrtc_name);
    if nvrtc.is_none() {
        missing.push(format!(
            "NVRTC {nvrtc_name} (CUDA {NVRTC_MAJOR}'s run-time compiler: `pip install nvidia-cuda-nvrtc` for CUDA \
             {NVRTC_MAJOR}, which PyTorch's CUDA {NVRTC_MAJOR} wheels already install, or a CUDA {NVRTC_MAJOR} toolkit)"
        ));
    }
    if !missing.is_empty() {
        missing.push(format!(
            "(libraries are looked for in LD_LIBRARY_PATH, the nvidia/cu{NVRTC_MAJOR}/lib of Python's sys.path, the CUDA roots' \
             lib64, the loader's cache and the driver's usual directories; of these, this machine has: {})",
            listed(&search.lib_dirs)
        ));
    }
    let nvrtc_builtins = nvrtc.as_ref().and_then(|p| find_prefixed(p.parent()?, &format!("libnvrtc-builtins.so.{NVRTC_MAJOR}")));
    let cuda_root = match &search.cuda_path {
        Some(root) => Some(root.clone()),
        None => search.default_roots.iter().find(|r| r.exists()).cloned(),
    };
    match &cuda_root {
        None => missing.push(format!(
            "the CUDA headers NVRTC compiles the kernels against (a CUDA {NVRTC_MAJOR} toolkit: its include/ needs {}): \
             CUDA_PATH is unset and none of {} exists; install the toolkit or set CUDA_PATH to its root",
            REQUIRED_HEADERS.join(", "),
            search.default_roots.iter().map(|r| r.display().to_string()).collect::<Vec<_>>().join(", ")
        )),
        Some(root) => {
            let include = root.join("include");
            let absent: Vec<&str> = REQUIRED_HEADERS.iter().copied().filter(|h| !include.join(h).is_file()).collect();
            if !absent.is_empty() {
                let whose = if search.cuda_path.is_some() { "CUDA_PATH's" } else { "the default CUDA root's" };
                missing.push(format!(
                    "the CUDA headers {} in {} ({whose} include/; a CUDA {NVRTC_MAJOR} toolkit has them): set CUDA_PATH \
                     to a toolkit's root",
                    absent.join(", "),
                    include.display()
                ));
            }
        }
    }
    match (driver, nvrtc, cuda_root) {
        (Some(driver), Some(nvrtc), Some(cuda_root)) if missing.is_empty() => Ok(CudaInstall { driver, nvrtc, nvrtc_builtins, cuda_root }),
        _ => Err(LearnError::Device(format!("--device cuda cannot start: missing {}", missing.join("; ")))),
    }
}

/// Find cuBLAS along `search`'s library directories: the first that holds both `libcublas.so.13` and
/// `libcublasLt.so.13`; an error names the files and the directories looked in.
pub fn locate_cublas(search: &SearchPath) -> Result<CublasLibs> {
    let (cublas, lt) = (format!("libcublas.so.{NVRTC_MAJOR}"), format!("libcublasLt.so.{NVRTC_MAJOR}"));
    let found = search.lib_dirs.iter().find(|d| d.join(&cublas).is_file() && d.join(&lt).is_file());
    match found {
        Some(dir) => Ok(CublasLibs { cublas: dir.join(&cublas), cublas_lt: dir.join(&lt) }),
        None => Err(LearnError::Device(format!(
            "QPA_MATMUL=cublas: cuBLAS not found: no directory holds both {cublas} and {lt} (CUDA {NVRTC_MAJOR}'s \
             cuBLAS: `pip install nvidia-cublas` for CUDA {NVRTC_MAJOR}, which PyTorch's CUDA {NVRTC_MAJOR} wheels already \
             install, or a CUDA {NVRTC_MAJOR} toolkit); looked in LD_LIBRARY_PATH, the nvidia/cu{NVRTC_MAJOR}/lib of Python's \
             sys.path, the CUDA roots' lib64 and the loader's cache, of which this machine has: {}",
            listed(&search.lib_dirs)
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"").unwrap();
    }

    fn toolkit(root: &Path) {
        for h in REQUIRED_HEADERS {
            touch(&root.join("include").join(h));
        }
    }

    #[test]
    fn a_machine_with_the_driver_the_pip_nvrtc_and_a_toolkit_is_found_with_the_builtins_to_preload() {
        let tmp = std::env::temp_dir().join(format!("qpa-cuda-found-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let (drv, site, root) = (tmp.join("driver"), tmp.join("site-packages"), tmp.join("cuda"));
        touch(&drv.join("libcuda.so.1"));
        let wheel = site.join("nvidia/cu13/lib");
        touch(&wheel.join("libnvrtc.so.13"));
        touch(&wheel.join("libnvrtc-builtins.so.13.0"));
        toolkit(&root);
        let mut search = SearchPath { lib_dirs: vec![drv.clone()], cuda_path: None, default_roots: vec![tmp.join("none"), root.clone()] };
        search.lib_dirs.push(wheel.clone());
        let found = locate(&search).unwrap();
        assert_eq!(found.driver, drv.join("libcuda.so.1"));
        assert_eq!(found.nvrtc, wheel.join("libnvrtc.so.13"));
        assert_eq!(found.cuda_root, root, "the first default root that exists, as cubecl picks it");
        assert_eq!(found.preload(), vec![wheel.join("libnvrtc-builtins.so.13.0"), wheel.join("libnvrtc.so.13")]);
        // from_environment turns a sys.path entry into the wheel's lib directory
        let env = SearchPath::from_environment(std::slice::from_ref(&site));
        assert!(env.lib_dirs.contains(&wheel), "{:?}", env.lib_dirs);
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    #[test]
    fn cublas_is_taken_from_the_first_directory_with_both_of_its_libraries() {
        let tmp = std::env::temp_dir().join(format!("qpa-cublas-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        // a toolkit's lib64 with cuBLASLt alone, then the pip wheel with both, then another full one
        let (lone, wheel, other) = (tmp.join("lib64"), tmp.join("site/nvidia/cu13/lib"), tmp.join("other"));
        touch(&lone.join("libcublasLt.so.13"));
        for d in [&wheel, &other] {
            touch(&d.join("libcublas.so.13"));
            touch(&d.join("libcublasLt.so.13"));
        }
        let search = SearchPath { lib_dirs: vec![lone.clone(), wheel.clone(), other], cuda_path: None, default_roots: vec![] };
        let found = locate_cublas(&search).unwrap();
        assert_eq!(found.preload(), vec![wheel.join("libcublasLt.so.13"), wheel.join("libcublas.so.13")]);
        let err = locate_cublas(&SearchPath { lib_dirs: vec![lone.clone()], ..Default::default() }).unwrap_err().to_string();
        assert!(err.contains("QPA_MATMUL=cublas") && err.contains("libcublas.so.13") && err.contains(&lone.display().to_string()), "{err}");
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    #[test]
    fn a_machine_without_nvrtc_or_headers_is_refused_naming_each_missing_piece_and_where_it_looked() {
        let tmp = std::env::temp_dir().join(format!("qpa-cuda-missing-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let drv = tmp.join("driver");
        touch(&drv.join("libcuda.so.1"));
        // a CUDA root with the pip runtime wheel's headers only: no crt/mma.h
        let root = tmp.join("cuda");
        touch(&root.join("include/cuda_fp16.h"));
        touch(&root.join("include/cuda_bf16.h"));
        touch(&root.join("include/mma.h"));
        let search = SearchPath { lib_dirs: vec![drv.clone()], cuda_path: Some(root.clone()), default_roots: vec![] };
        let err = locate(&search).unwrap_err().to_string();
        assert!(err.contains("--device cuda cannot start"), "{err}");
        assert!(err.contains("libnvrtc.so.13") && err.contains(&format!("this machine has: {}", drv.display())), "{err}");
        assert!(err.contains("crt/mma.h") && err.contains("CUDA_PATH's include/"), "{err}");
        assert!(!err.contains("libcuda.so.1 ("), "the driver was found: {err}");
        // nothing at all: the driver too, and the default roots listed
        let none = SearchPath { lib_dirs: vec![], cuda_path: None, default_roots: vec![tmp.join("nowhere")] };
        let err = locate(&none).unwrap_err().to_string();
        assert!(err.contains("libcuda.so.1") && err.contains("none of the 0 directories searched exists"), "{err}");
        assert!(err.contains("CUDA_PATH is unset") && err.contains(&tmp.join("nowhere").display().to_string()), "{err}");
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
