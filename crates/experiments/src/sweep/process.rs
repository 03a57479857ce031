//! The processes a sweep starts: each run or stage a subprocess of `vla-rl`, its output
//! appended to a log, pinned to its share of the cores (libc's sched_setaffinity), and killed
//! when the sweep dies.

use std::io::Write as _;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result};

use super::plan::shell_join;

/// Splits `cpus` among `parallel` slots: contiguous shares when there are enough, else one core
/// each, round robin.
pub fn split_cpus(cpus: &[usize], parallel: usize) -> Vec<Vec<usize>> {
    let n = cpus.len();
    (0..parallel)
        .map(|k| {
            if parallel <= n {
                cpus[k * n / parallel..(k + 1) * n / parallel].to_vec()
            } else {
                vec![cpus[k % n]]
            }
        })
        .collect()
}

/// The cores this process may run on.
pub(super) fn allowed_cpus() -> Vec<usize> {
    // SAFETY: sched_getaffinity writes at most size_of::<cpu_set_t>() bytes into `set`.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0 {
            let cpus: Vec<usize> =
                (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect();
            if !cpus.is_empty() {
                return cpus;
            }
        }
    }
    (0..std::thread::available_parallelism().map_or(1, |n| n.get())).collect()
}

/// Starts `exe args`, appending its stdout and stderr to `log`, pinned to `cpus` (if given),
/// killed when the sweep dies (PR_SET_PDEATHSIG), so a rerun never races an orphan.
pub(super) fn spawn(exe: &Path, args: &[String], log: &Path, cpus: Option<&[usize]>) -> Result<Child> {
    use std::os::unix::process::CommandExt;
    let mut out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let pinned = cpus.map_or(String::new(), |c| format!(", cpus {c:?}"));
    writeln!(out, "\n=== {} {} (unix time {now}{pinned}) ===", exe.display(), shell_join(args))?;
    let err = out.try_clone()?;
    let mut command = Command::new(exe);
    command.args(args).stdin(Stdio::null()).stdout(out).stderr(err);
    // SAFETY: CPU_SET only writes inside the zeroed set.
    let set = cpus.map(|cpus| unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        set
    });
    if let Some(cpus) = cpus {
        // libgomp follows the affinity mask already; this also covers a libtorch that does not.
        if std::env::var_os("OMP_NUM_THREADS").is_none() {
            command.env("OMP_NUM_THREADS", cpus.len().to_string());
        }
    }
    let parent = std::process::id();
    // SAFETY: between fork and exec the closure makes only async-signal-safe system calls.
    unsafe {
        command.pre_exec(move || {
            if let Some(set) = &set {
                if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            if libc::getppid() as u32 != parent {
                return Err(std::io::Error::other("the sweep exited before its run started"));
            }
            Ok(())
        });
    }
    command.spawn().with_context(|| format!("starting {} {}", exe.display(), shell_join(args)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cores_are_split_among_slots() {
        assert_eq!(split_cpus(&[0, 1, 2, 3], 2), [vec![0, 1], vec![2, 3]]);
        assert_eq!(split_cpus(&[0, 1, 2], 2), [vec![0], vec![1, 2]]);
        assert_eq!(split_cpus(&[4, 5], 1), [vec![4, 5]]);
        assert_eq!(split_cpus(&[0, 1], 3), [vec![0], vec![1], vec![0]]);
    }
}
