//! The embedded Python interpreter: bootstrapping it onto the project's `.venv`, and moving NumPy
//! arrays into tch tensors as whole buffers.
//!
//! pyo3 embeds the base interpreter the venv was made from, so the venv's site-packages are not on
//! `sys.path` by themselves; [`init`] adds them with `site.addsitedir` (which also runs the `.pth`
//! files that point at the cached environment and at the editable `envs/` package).

use std::path::PathBuf;
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use pyo3::buffer::PyUntypedBuffer;
use pyo3::prelude::*;
use tch::{Kind, Tensor};

/// Where the project's `.venv` is: `VLA_RL_VENV` if set, else the one found at build time.
pub fn venv_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("VLA_RL_VENV") {
        return Ok(PathBuf::from(dir));
    }
    option_env!("VLA_RL_BUILD_VENV").map(PathBuf::from).ok_or_else(|| {
        anyhow!("no Python environment: run `make setup` (or set VLA_RL_VENV to a venv folder)")
    })
}

/// Prepares the interpreter once per process: venv site-packages on `sys.path`, and MuJoCo's
/// offscreen rendering through EGL unless the user chose another backend (`MUJOCO_GL`).
pub fn init() -> Result<()> {
    static INIT: OnceLock<Result<(), String>> = OnceLock::new();
    INIT.get_or_init(|| init_once().map_err(|e| format!("{e:#}"))).clone().map_err(|e| anyhow!(e))
}

fn init_once() -> Result<()> {
    let venv = venv_dir()?;
    let lib = venv.join("lib");
    let site = std::fs::read_dir(&lib)
        .with_context(|| format!("reading {}: run `make setup`", lib.display()))?
        .filter_map(|entry| entry.ok())
        .map(|entry| entry.path().join("site-packages"))
        .find(|path| path.is_dir())
        .with_context(|| format!("no site-packages under {}: run `make setup`", lib.display()))?;
    Python::attach(|py| -> PyResult<()> {
        let os = py.import("os")?;
        let environ = os.getattr("environ")?;
        environ.call_method1("setdefault", ("MUJOCO_GL", "egl"))?;
        environ.call_method1("setdefault", ("PYOPENGL_PLATFORM", "egl"))?;
        py.import("site")?.call_method1("addsitedir", (site.to_string_lossy().as_ref(),))?;
        Ok(())
    })
    .map_err(|e| anyhow!("setting up the embedded Python on {}: {e}", site.display()))
}

/// Copies a C-contiguous NumPy array (or any object with the buffer protocol) into a new tensor of
/// the same shape and dtype: one memcpy of the whole buffer, no per-element work in Python.
pub fn numpy_to_tensor(array: &Bound<'_, PyAny>) -> Result<Tensor> {
    let buffer = PyUntypedBuffer::get(array).map_err(|e| anyhow!("not a buffer: {e}"))?;
    let format = buffer.format().to_string_lossy().into_owned();
    let kind = kind_of_format(&format, buffer.item_size())?;
    if !buffer.is_c_contiguous() {
        bail!("array of shape {:?} is not C-contiguous: use np.ascontiguousarray", buffer.shape());
    }
    let shape: Vec<i64> = buffer.shape().iter().map(|&d| d as i64).collect();
    // SAFETY: the buffer is C-contiguous, holds `shape` items of `kind`, and stays alive (we hold
    // the view) until `copy` has finished reading it.
    let view =
        unsafe { Tensor::from_blob(buffer.buf_ptr() as *const u8, &shape, &[], kind, tch::Device::Cpu) };
    Ok(view.copy())
}

/// The tch kind of a struct-module format character (as NumPy exports them).
fn kind_of_format(format: &str, item_size: usize) -> Result<Kind> {
    let code = format.trim_start_matches(['<', '=', '@', '!']);
    let kind = match (code, item_size) {
        ("B", 1) => Kind::Uint8,
        ("b", 1) => Kind::Int8,
        ("?", 1) => Kind::Bool,
        ("h", 2) => Kind::Int16,
        ("i", 4) | ("l", 4) => Kind::Int,
        ("l", 8) | ("q", 8) => Kind::Int64,
        ("e", 2) => Kind::Half,
        ("f", 4) => Kind::Float,
        ("d", 8) => Kind::Double,
        _ => bail!("unsupported buffer format {format:?} ({item_size} bytes per item)"),
    };
    Ok(kind)
}
