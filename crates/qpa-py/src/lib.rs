//! `qpa._qpa`: the `qpa` command line inside a Python process. An abi3 extension links no libpython, so
//! one build loads under any CPython >= 3.9 (the GPU box's 3.12); the environments of `jax_env` are then
//! stepped in the same process. Training releases the GIL; the bridge takes it back for each env step.
//! `Policy` is a run's saved policy called on numpy observations (`qpa_cli::py_policy`).

use pyo3::prelude::*;

/// Run `qpa` with `argv` (program name first); returns the exit code.
#[pyfunction]
fn main(py: Python<'_>, argv: Vec<String>) -> PyResult<i32> {
    // a sweep's worker processes start as this interpreter with `-m qpa`: the venv's, as Python names it
    let python: Option<String> = py.import("sys")?.getattr("executable")?.extract()?;
    if let Some(python) = python.filter(|p| !p.is_empty()) {
        qpa_cli::distribute::set_python_interpreter(python.into());
    }
    Ok(py.detach(|| qpa_cli::cli::run(argv)))
}

#[pymodule]
fn _qpa(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(main, m)?)?;
    m.add_class::<qpa_cli::py_policy::Policy>()
}
