//! What the sweep's tests share: a sweep file whose runs go to a temp dir, and files to write.

use std::path::{Path, PathBuf};

use super::Plan;

/// A sweep file in a temp dir whose runs go to that dir.
pub(super) fn sweep_file(dir: &Path, body: &str) -> PathBuf {
    let path = dir.join("sweep.toml");
    let runs = format!("runs_dir={:?}", dir.join("runs").to_str().unwrap());
    let text = body.replace("RUNS_DIR", &format!("{runs:?}"));
    std::fs::write(&path, text).unwrap();
    path
}

/// The plan of a sweep file made by [`sweep_file`], with no command-line overrides.
pub(super) fn plan(dir: &Path, body: &str) -> Plan {
    Plan::load(&sweep_file(dir, body), &[]).unwrap()
}

/// Why the plan of such a sweep file fails to load.
pub(super) fn err(dir: &Path, body: &str) -> String {
    format!("{:#}", Plan::load(&sweep_file(dir, body), &[]).unwrap_err())
}

pub(super) fn write(path: PathBuf, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}
