//! Stages that write a cached artifact (demonstrations, the SFT policy, the RPRM's episodes and
//! model, evaluation results) write it whole or not at all: into a hidden temporary beside the
//! destination, renamed into place when complete. A stage killed midway leaves no half-written
//! folder that a later run would take as cached; its temporary is removed at the next start.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

const PREFIX: &str = ".tmp-";

fn temporary(dest: &Path) -> Result<PathBuf> {
    let parent = dest.parent().context("a destination without a parent folder")?;
    let name = dest.file_name().context("a destination without a name")?.to_string_lossy();
    fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    Ok(parent.join(format!("{PREFIX}{name}-{}", std::process::id())))
}

/// Builds the folder `dest` with `build` (which writes into the folder it is given), then
/// renames it into place, replacing what was at `dest`.
pub fn folder(dest: &Path, build: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temporary(dest)?;
    if tmp.exists() {
        fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    if let Err(e) = build(&tmp) {
        // Nothing half-written stays behind a failed build either.
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if dest.exists() {
        fs::remove_dir_all(dest).with_context(|| format!("removing the incomplete {}", dest.display()))?;
    }
    fs::rename(&tmp, dest).with_context(|| format!("moving {} to {}", tmp.display(), dest.display()))
}

/// Writes the file `dest` whole (a temporary, then a rename).
pub fn write(dest: &Path, contents: impl AsRef<[u8]>) -> Result<()> {
    let tmp = temporary(dest)?;
    fs::write(&tmp, contents).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, dest).with_context(|| format!("moving {} to {}", tmp.display(), dest.display()))
}

/// Removes the temporaries that killed stages left in `dir` (not recursive). Called while the
/// run folder's lock is held, so no live job is writing them.
pub fn clean(dir: &Path) -> Result<()> {
    let Ok(entries) = fs::read_dir(dir) else { return Ok(()) };
    for e in entries.filter_map(|e| e.ok()) {
        let path = e.path();
        if !e.file_name().to_string_lossy().starts_with(PREFIX) {
            continue;
        }
        eprintln!("removing {} (left by an interrupted stage)", path.display());
        let removed = if path.is_dir() { fs::remove_dir_all(&path) } else { fs::remove_file(&path) };
        removed.with_context(|| format!("removing {}", path.display()))?;
    }
    Ok(())
}
