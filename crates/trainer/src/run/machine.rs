//! Which machine a run folder's numbers came from. libtorch's thread count changes the
//! arithmetic (a seed's default SFT at one thread ends at another policy than at two: 11.0%
//! against 19.0% held out, docs/RESULTS.md), and the CPU sets the speed. The first process of a
//! run folder writes `<run>/machine.json`; a later one (a resume, a rerun stage) with another
//! thread count is warned that what it computes will not match an uninterrupted run, unless the
//! folder holds nothing the thread count shaped yet (then the record becomes the later one's).

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::atomic;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// libtorch's intra-op threads (`OMP_NUM_THREADS`, else the cores).
    pub threads: i64,
    /// `cpu_line()`.
    pub cpu: String,
}

impl Machine {
    pub fn this() -> Self {
        Self { threads: i64::from(tch::get_num_threads()), cpu: cpu_line() }
    }
}

/// The CPU's model name and the flags that matter for libtorch's kernels.
pub fn cpu_line() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_else(|| "?".into())
    };
    let flags = field("flags");
    let keep: Vec<&str> = flags
        .split_whitespace()
        .filter(|f| {
            ["sse4_2", "avx", "avx2", "fma", "f16c"].contains(f)
                || f.starts_with("avx512")
                || f.starts_with("amx")
        })
        .collect();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{} ({cores} cores available; flags: {})", field("model name"), keep.join(" "))
}

/// What a run folder may hold that libtorch's thread count shaped: the vision stage, SFT (and
/// its checkpoint), the RPRM, RL's checkpoints and metrics, evaluations (`eval*.json`). The
/// demos (the simulator's and numpy's) and the initial weights (one generator) are not.
fn shaped_by_threads(run_dir: &Path) -> bool {
    let shaped = ["vision", "sft-checkpoint", "sft", "rprm", "checkpoints", "metrics.jsonl"];
    let Ok(entries) = std::fs::read_dir(run_dir) else { return false };
    entries.flatten().any(|e| {
        let name = e.file_name().to_string_lossy().into_owned();
        let non_empty = std::fs::read_dir(e.path()).map_or(true, |mut d| d.next().is_some());
        (shaped.contains(&name.as_str()) || name.starts_with("eval")) && non_empty
    })
}

/// Records `now` in `<run_dir>/machine.json` if the run folder has none yet, or if nothing in
/// it depends on the recorded thread count (its SFT was deleted to be redone, say); otherwise
/// returns a warning when the recorded thread count differs from `now`'s.
pub fn record(run_dir: &Path, now: &Machine) -> Result<Option<String>> {
    let path = run_dir.join("machine.json");
    let first: Option<Machine> = match std::fs::read_to_string(&path) {
        Ok(text) => Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?),
        Err(_) => None,
    };
    let Some(first) = first.filter(|f| f.threads == now.threads || shaped_by_threads(run_dir)) else {
        atomic::write(&path, serde_json::to_string_pretty(now)?)?;
        return Ok(None);
    };
    let threads = |n: i64| format!("{n} libtorch thread{}", if n == 1 { "" } else { "s" });
    Ok((first.threads != now.threads).then(|| {
        format!(
            "warning: {} began with {}, this process has {}: what it computes now (SFT, RL, \
             evaluations) will not match the uninterrupted run's numbers; OMP_NUM_THREADS={} \
             continues it exactly",
            run_dir.display(),
            threads(first.threads),
            now.threads,
            first.threads
        )
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recorded(dir: &Path) -> Machine {
        serde_json::from_str(&std::fs::read_to_string(dir.join("machine.json")).unwrap()).unwrap()
    }

    #[test]
    fn the_first_process_records_and_a_later_one_with_other_threads_is_warned() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("sft")).unwrap();
        std::fs::write(dir.path().join("sft/config.json"), "{}").unwrap();
        let two = Machine { threads: 2, cpu: "x".into() };
        assert_eq!(record(dir.path(), &two).unwrap(), None);
        assert_eq!(record(dir.path(), &Machine { cpu: "another".into(), ..two.clone() }).unwrap(), None);
        let warning = record(dir.path(), &Machine { threads: 1, ..two.clone() }).unwrap().unwrap();
        assert!(warning.contains("began with 2 libtorch threads, this process has 1:"), "{warning}");
        assert!(warning.contains("OMP_NUM_THREADS=2"), "{warning}");
        // The record stays the first process's.
        assert_eq!(recorded(dir.path()), two);
    }

    /// Once nothing in the folder depends on the first thread count (only demos, the initial
    /// weights and an empty checkpoints folder are left), a process with another one takes the
    /// record over silently; an evaluation file keeps it.
    #[test]
    fn a_folder_of_nothing_thread_shaped_is_recorded_anew() {
        let dir = tempfile::tempdir().unwrap();
        for sub in ["demos", "init-tiny", "checkpoints"] {
            std::fs::create_dir_all(dir.path().join(sub)).unwrap();
        }
        std::fs::write(dir.path().join("demos/index.json"), "[]").unwrap();
        let (one, two) = (Machine { threads: 1, cpu: "x".into() }, Machine { threads: 2, cpu: "x".into() });
        assert_eq!(record(dir.path(), &one).unwrap(), None);
        assert_eq!(record(dir.path(), &two).unwrap(), None);
        assert_eq!(recorded(dir.path()), two);
        std::fs::write(dir.path().join("eval-sft-t1.json"), "{}").unwrap();
        assert!(record(dir.path(), &one).unwrap().unwrap().contains("began with 2 libtorch threads"));
        assert_eq!(recorded(dir.path()), two);
    }
}
