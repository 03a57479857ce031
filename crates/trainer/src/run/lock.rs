//! One writer per run folder: the job holds an advisory lock (`flock`) on `<run>/.lock` for its
//! whole life, so a second job on the same folder is refused, naming the holder, instead of
//! interleaving its iterations into the first one's `metrics.jsonl`. The kernel drops the lock
//! when its process dies (even by `kill -9`), so a dead job's lock never needs clearing.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::Path;

use anyhow::{bail, Context, Result};

/// Held until dropped.
pub struct RunLock {
    _file: File,
}

impl RunLock {
    pub fn acquire(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(".lock");
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: flock on a file descriptor this function owns; no memory is shared.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            bail!(
                "{} is in use by another job ({}): one job per run folder; wait for it, stop it, or \
                 choose another run_name",
                run_dir.display(),
                holder.trim()
            );
        }
        let command: Vec<String> = std::env::args().collect();
        file.set_len(0)?;
        file.rewind()?;
        write!(file, "pid {}: {}", std::process::id(), command.join(" "))
            .and_then(|()| file.flush())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self { _file: file })
    }
}
