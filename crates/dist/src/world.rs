//! Who this process is among the run's processes, from the launcher's environment variables.
//!
//! In order: torchrun's (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `LOCAL_WORLD_SIZE`, `MASTER_ADDR`,
//! `MASTER_PORT`); else Slurm's, for one process per task started by `srun`
//! (`SLURM_PROCID`, `SLURM_NTASKS`, `SLURM_LOCALID`, with `MASTER_ADDR` from the environment or
//! the first host of `SLURM_STEP_NODELIST`/`SLURM_JOB_NODELIST`, and `MASTER_PORT` from the
//! environment or 29500); else a single process. Slurm counts only inside a job step
//! (`SLURM_STEP_ID` set, as `srun` does): a batch script's own shell also carries
//! `SLURM_PROCID`/`SLURM_NTASKS`, and a plain `vla-rl` there is one process.

use anyhow::{bail, ensure, Context, Result};

/// The launcher a [`World`] was read from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Launcher {
    /// No launcher variables: one process, as before distribution existed.
    Single,
    /// `torchrun` (or anything else that sets `RANK` and `WORLD_SIZE`).
    Torchrun,
    /// `srun`, one task per process, mapped to torch.distributed's variables.
    Slurm,
}

/// This process's place in the run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct World {
    pub rank: usize,
    pub world_size: usize,
    /// The process's index on its node (its GPU with one GPU per process).
    pub local_rank: usize,
    pub local_world_size: usize,
    /// Where rank 0's store listens (`None` for a single process).
    pub master_addr: Option<String>,
    pub master_port: Option<u16>,
    pub launcher: Launcher,
}

/// Slurm's default port when `MASTER_PORT` is not set (torch.distributed's usual one).
pub const DEFAULT_MASTER_PORT: u16 = 29500;

impl World {
    pub fn single() -> Self {
        Self {
            rank: 0,
            world_size: 1,
            local_rank: 0,
            local_world_size: 1,
            master_addr: None,
            master_port: None,
            launcher: Launcher::Single,
        }
    }

    /// From this process's environment (module docs).
    pub fn from_env() -> Result<Self> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// From any source of variables (`var(name)`: its value if set), for tests.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let num = |name: &str| -> Result<Option<usize>> {
            var(name)
                .map(|v| v.trim().parse::<usize>().with_context(|| format!("{name}={v:?}: not a number")))
                .transpose()
        };
        let port = |name: &str| -> Result<Option<u16>> {
            var(name)
                .map(|v| v.trim().parse::<u16>().with_context(|| format!("{name}={v:?}: not a port")))
                .transpose()
        };
        if let Some(rank) = num("RANK")? {
            let world_size = num("WORLD_SIZE")?.context("RANK is set but WORLD_SIZE is not")?;
            let world = Self {
                rank,
                world_size,
                local_rank: num("LOCAL_RANK")?.unwrap_or(0),
                local_world_size: num("LOCAL_WORLD_SIZE")?.unwrap_or(1),
                master_addr: var("MASTER_ADDR"),
                master_port: port("MASTER_PORT")?,
                launcher: Launcher::Torchrun,
            };
            return world.checked();
        }
        let in_step = var("SLURM_STEP_ID").is_some();
        if let (true, Some(rank), Some(world_size)) = (in_step, num("SLURM_PROCID")?, num("SLURM_NTASKS")?) {
            if world_size <= 1 {
                return Ok(Self::single());
            }
            let master_addr = match var("MASTER_ADDR") {
                Some(addr) => addr,
                None => {
                    let list = var("SLURM_STEP_NODELIST")
                        .or_else(|| var("SLURM_JOB_NODELIST"))
                        .or_else(|| var("SLURM_NODELIST"));
                    let list = list.context(
                        "under srun without MASTER_ADDR or SLURM_*NODELIST: set MASTER_ADDR to rank 0's host",
                    )?;
                    first_host(&list).with_context(|| {
                        format!("SLURM_NODELIST={list:?}: set MASTER_ADDR to rank 0's host")
                    })?
                }
            };
            let world = Self {
                rank,
                world_size,
                local_rank: num("SLURM_LOCALID")?.unwrap_or(0),
                local_world_size: var("SLURM_NTASKS_PER_NODE")
                    .and_then(|v| v.split(['(', ',']).next().and_then(|n| n.trim().parse().ok()))
                    .unwrap_or(1),
                master_addr: Some(master_addr),
                master_port: Some(port("MASTER_PORT")?.unwrap_or(DEFAULT_MASTER_PORT)),
                launcher: Launcher::Slurm,
            };
            return world.checked();
        }
        Ok(Self::single())
    }

    fn checked(self) -> Result<Self> {
        ensure!(self.world_size >= 1, "WORLD_SIZE = 0");
        ensure!(
            self.rank < self.world_size,
            "rank {} is not below the world size {}",
            self.rank,
            self.world_size
        );
        if self.world_size > 1 {
            ensure!(self.master_addr.is_some(), "{} processes but no MASTER_ADDR", self.world_size);
            ensure!(self.master_port.is_some(), "{} processes but no MASTER_PORT", self.world_size);
        }
        Ok(self)
    }

    /// More than one process.
    pub fn is_distributed(&self) -> bool {
        self.world_size > 1
    }

    /// Rank 0: the one that writes the run's files.
    pub fn is_main(&self) -> bool {
        self.rank == 0
    }

    /// The variables torch.distributed's `env://` rendezvous reads (as torchrun sets them).
    pub fn env_vars(&self) -> Vec<(String, String)> {
        let mut vars = vec![
            ("RANK".to_string(), self.rank.to_string()),
            ("WORLD_SIZE".to_string(), self.world_size.to_string()),
            ("LOCAL_RANK".to_string(), self.local_rank.to_string()),
            ("LOCAL_WORLD_SIZE".to_string(), self.local_world_size.to_string()),
        ];
        if let Some(addr) = &self.master_addr {
            vars.push(("MASTER_ADDR".to_string(), addr.clone()));
        }
        if let Some(port) = self.master_port {
            vars.push(("MASTER_PORT".to_string(), port.to_string()));
        }
        vars
    }
}

/// The first host of a Slurm node list, in its simple forms: `node7`, `a,b`, `node[1-3,5]`,
/// `gpu[008-011],cpu[1-2]` (zero padding kept). A list it cannot read (two bracket groups in
/// one name, e.g. `rack[1-2]-node[1-4]`) is an error: set `MASTER_ADDR` then.
pub fn first_host(nodelist: &str) -> Result<String> {
    let list = nodelist.trim();
    // The first entry: up to the first comma outside brackets.
    let mut depth = 0usize;
    let mut end = list.len();
    for (i, c) in list.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth = depth.checked_sub(1).context("unbalanced ']'")?,
            ',' if depth == 0 => {
                end = i;
                break;
            }
            _ => {}
        }
    }
    let entry = &list[..end];
    ensure!(!entry.is_empty(), "an empty node list");
    let Some(open) = entry.find('[') else {
        ensure!(!entry.contains(']'), "unbalanced ']' in {entry:?}");
        return Ok(entry.to_string());
    };
    let close = entry.find(']').context("unbalanced '['")?;
    let (prefix, ranges, suffix) = (&entry[..open], &entry[open + 1..close], &entry[close + 1..]);
    if suffix.contains('[') || ranges.contains('[') {
        bail!("{entry:?}: more than one bracket group in a host name");
    }
    let first = ranges.split(',').next().unwrap_or("").split('-').next().unwrap_or("").trim();
    ensure!(!first.is_empty() && first.chars().all(|c| c.is_ascii_digit()), "{entry:?}: not a numeric range");
    Ok(format!("{prefix}{first}{suffix}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn world(vars: &[(&str, &str)]) -> Result<World> {
        let map: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        World::from_vars(|name| map.get(name).cloned())
    }

    #[test]
    fn no_launcher_variables_is_one_process() {
        assert_eq!(world(&[]).unwrap(), World::single());
        // A batch script's shell (no job step) is one process too.
        assert_eq!(world(&[("SLURM_PROCID", "0"), ("SLURM_NTASKS", "4")]).unwrap(), World::single());
    }

    #[test]
    fn torchrun_variables_win() {
        let w = world(&[
            ("RANK", "3"),
            ("WORLD_SIZE", "4"),
            ("LOCAL_RANK", "1"),
            ("LOCAL_WORLD_SIZE", "2"),
            ("MASTER_ADDR", "10.0.0.1"),
            ("MASTER_PORT", "29400"),
            ("SLURM_STEP_ID", "0"),
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "8"),
        ])
        .unwrap();
        assert_eq!((w.rank, w.world_size, w.local_rank, w.launcher), (3, 4, 1, Launcher::Torchrun));
        assert_eq!(w.master_addr.as_deref(), Some("10.0.0.1"));
        assert!(
            world(&[("RANK", "2"), ("WORLD_SIZE", "2"), ("MASTER_ADDR", "a"), ("MASTER_PORT", "1")]).is_err()
        );
        assert!(world(&[("RANK", "0"), ("WORLD_SIZE", "2")]).is_err(), "no MASTER_ADDR");
    }

    #[test]
    fn slurm_is_mapped_with_the_first_host() {
        let w = world(&[
            ("SLURM_STEP_ID", "0"),
            ("SLURM_PROCID", "5"),
            ("SLURM_NTASKS", "8"),
            ("SLURM_LOCALID", "1"),
            ("SLURM_NTASKS_PER_NODE", "4(x2)"),
            ("SLURM_STEP_NODELIST", "gpu[007-008]"),
        ])
        .unwrap();
        assert_eq!((w.rank, w.world_size, w.local_rank, w.local_world_size), (5, 8, 1, 4));
        assert_eq!(w.master_addr.as_deref(), Some("gpu007"));
        assert_eq!(w.master_port, Some(DEFAULT_MASTER_PORT));
        assert_eq!(w.launcher, Launcher::Slurm);
    }

    #[test]
    fn node_lists() {
        for (list, host) in [
            ("node7", "node7"),
            ("a,b", "a"),
            ("node[1-3,5]", "node1"),
            ("node[5,1-3]", "node5"),
            ("gpu[008-011],cpu[1-2]", "gpu008"),
            ("n[3]", "n3"),
            ("x[1-2]-ib", "x1-ib"),
        ] {
            assert_eq!(first_host(list).unwrap(), host, "{list}");
        }
        for bad in ["", "rack[1-2]-node[1-4]", "node[1-", "node]", "n[a-b]"] {
            assert!(first_host(bad).is_err(), "{bad:?}");
        }
    }
}
