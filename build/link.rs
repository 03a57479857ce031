//! Shared build script of the crates that link libtorch or libpython.
//!
//! Embeds an rpath to the torch wheel's `lib/` (from torch-sys, `DEP_TCH_LIBTORCH_LIB`) and to
//! the directory of libpython (from pyo3's build config), so binaries and test executables run
//! without `LD_LIBRARY_PATH`. It also records the clone's `.venv` so the embedded interpreter can
//! find the project's packages (`VLA_RL_VENV` at run time overrides it).
use std::path::{Path, PathBuf};

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    // This script's path from the crate using it (crates/* and reward_model/ sit at two depths).
    if let Some(root) = manifest.ancestors().find(|d| d.join("build/link.rs").is_file()) {
        println!("cargo:rerun-if-changed={}", root.join("build/link.rs").display());
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let mut rpaths: Vec<PathBuf> = Vec::new();
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        // Canonical: libtorch finds its CUDA runtime wheels through $ORIGIN-relative rpaths,
        // which must resolve from the real site-packages, not from the clone's symlink.
        rpaths.push(std::fs::canonicalize(&lib).unwrap_or_else(|_| PathBuf::from(lib)));
    }
    // Only crates that depend on pyo3 directly get its interpreter config (and embed libpython).
    if std::env::var_os("DEP_PYTHON_PYO3_CONFIG").is_some() {
        if let Some(dir) = pyo3_build_config::get().lib_dir() {
            rpaths.push(PathBuf::from(dir));
        }
    }
    for dir in rpaths {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    if let Some(venv) = find_venv(&manifest) {
        println!("cargo:rustc-env=VLA_RL_BUILD_VENV={}", venv.display());
    }
}

/// The `.venv` of the workspace this crate sits in (the nearest ancestor holding one).
fn find_venv(start: &Path) -> Option<PathBuf> {
    start.ancestors().map(|dir| dir.join(".venv")).find(|venv| venv.is_dir())
}
