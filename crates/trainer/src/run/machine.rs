//! Which machine a run folder's numbers came from. libtorch's thread count changes the
//! arithmetic (a seed's default SFT at one thread ends at another policy than at two: 11.0%
//! against 19.0% held out, docs/RESULTS.md), and the CPU sets the speed. The first process of a
//! run folder writes `<run>/machine.json`; a later one (a resume, a rerun stage) with another
//! thread count is warned that what it computes will not match an uninterrupted run.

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

/// Records `now` in `<run_dir>/machine.json` if the run folder has none yet; otherwise returns
/// a warning when the recorded thread count differs from `now`'s.
pub fn record(run_dir: &Path, now: &Machine) -> Result<Option<String>> {
    let path = run_dir.join("machine.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        atomic::write(&path, serde_json::to_string_pretty(now)?)?;
        return Ok(None);
    };
    let first: Machine =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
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

    #[test]
    fn the_first_process_records_and_a_later_one_with_other_threads_is_warned() {
        let dir = tempfile::tempdir().unwrap();
        let two = Machine { threads: 2, cpu: "x".into() };
        assert_eq!(record(dir.path(), &two).unwrap(), None);
        assert_eq!(record(dir.path(), &Machine { cpu: "another".into(), ..two.clone() }).unwrap(), None);
        let warning = record(dir.path(), &Machine { threads: 1, ..two.clone() }).unwrap().unwrap();
        assert!(warning.contains("began with 2 libtorch threads, this process has 1:"), "{warning}");
        assert!(warning.contains("OMP_NUM_THREADS=2"), "{warning}");
        // The record stays the first process's.
        let kept: Machine =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("machine.json")).unwrap()).unwrap();
        assert_eq!(kept, two);
    }
}
