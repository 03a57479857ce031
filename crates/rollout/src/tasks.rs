//! Task selection: `--tasks` takes a suite (`tabletop_spatial`), a set (`tabletop_40`,
//! `libero_40`) or a comma-separated list of task names, resolved against the Python registry.

use anyhow::{anyhow, bail, Result};
use pyo3::prelude::*;
use std::collections::BTreeMap;

use crate::python;

/// One task as the environment package describes it.
#[derive(Clone, Debug)]
pub struct TaskInfo {
    pub name: String,
    pub suite: String,
    pub instruction: String,
    pub max_steps: u32,
}

/// Suite name -> task names, from `vla_rl_envs.suites()`.
pub fn suites() -> Result<BTreeMap<String, Vec<String>>> {
    python::init()?;
    Python::attach(|py| {
        let envs =
            py.import("vla_rl_envs").map_err(|e| anyhow!("importing vla_rl_envs: {e} (run `make setup`)"))?;
        let suites = envs.call_method0("suites").map_err(|e| anyhow!("vla_rl_envs.suites(): {e}"))?;
        Ok(suites.extract()?)
    })
}

/// A task's step limit under the engine's cap `max_episode_steps` (`VecEnvConfig`; 0: none):
/// where the workers end its episodes as truncated.
pub fn capped_max_steps(task_max_steps: u32, max_episode_steps: u32) -> u32 {
    match max_episode_steps {
        0 => task_max_steps,
        cap => task_max_steps.min(cap),
    }
}

pub fn task_info(name: &str) -> Result<TaskInfo> {
    python::init()?;
    Python::attach(|py| {
        let envs = py.import("vla_rl_envs")?;
        let info = envs.call_method1("task_info", (name,)).map_err(|e| anyhow!("{e}"))?;
        Ok(TaskInfo {
            name: info.get_item("name")?.extract()?,
            suite: info.get_item("suite")?.extract()?,
            instruction: info.get_item("instruction")?.extract()?,
            max_steps: info.get_item("max_steps")?.extract()?,
        })
    })
}

/// The real-LIBERO suite a task belongs to (`libero_spatial/<bddl name>` -> `libero_spatial`),
/// `None` for the built-in suite's tasks. LIBERO has no scripted experts: its demonstrations are
/// imported (`vla-rl demos import-libero`) or its policy comes from a fine-tuned checkpoint.
pub fn libero_suite(task: &str) -> Option<&str> {
    task.split_once('/').map(|(suite, _)| suite).filter(|s| s.starts_with("libero_"))
}

/// Resolves a `--tasks` value to task names, in a stable order, without duplicates.
pub fn resolve(spec: &str) -> Result<Vec<String>> {
    let suites = suites()?;
    let all: Vec<&String> = suites.values().flatten().collect();
    let mut tasks: Vec<String> = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some(names) = suites.get(part) {
            tasks.extend(names.iter().cloned());
        } else if all.contains(&&part.to_string()) {
            tasks.push(part.to_string());
        } else if part.starts_with("libero") && !suites.contains_key("libero_40") {
            // LIBERO's suites are in the registry once `make libero` has set it up; say why not.
            bail!("`{part}` is a real-LIBERO task or suite: {}", libero_unavailable()?);
        } else {
            bail!(
                "unknown task or suite `{part}`; suites: {} (`vla-rl envs list` shows every task)",
                suites.keys().cloned().collect::<Vec<_>>().join(", ")
            );
        }
    }
    if tasks.is_empty() {
        bail!("--tasks is empty");
    }
    let mut seen = std::collections::HashSet::new();
    tasks.retain(|t| seen.insert(t.clone()));
    Ok(tasks)
}

/// Why real LIBERO cannot be used here, from `vla_rl_envs.libero.available()`: a reason that ends
/// with the fix ("run `make libero`").
fn libero_unavailable() -> Result<String> {
    python::init()?;
    Python::attach(|py| {
        let libero =
            py.import("vla_rl_envs.libero").map_err(|e| anyhow!("importing vla_rl_envs.libero: {e}"))?;
        let (ok, why): (bool, String) = libero
            .call_method0("available")
            .map_err(|e| anyhow!("vla_rl_envs.libero.available(): {e}"))?
            .extract()?;
        Ok(if ok { format!("LIBERO is set up ({why}) but lists no such task or suite") } else { why })
    })
}

/// Where the recording noise goes (`demos.noise_dims`, `--noise-dims`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseDims {
    /// All six motion dims (translation and rotation).
    #[default]
    Motion,
    /// The three translations only: a rotation error of noise 0.05 (0.3 degrees) is invisible
    /// in the image, so its correction, the rotation label, is noise the policy cannot predict.
    Translation,
}

/// Which layouts the demos start from (`demos.init_states`, `--init-states`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitStates {
    /// Every demo from its own random layout (seed * 1e6 + e).
    Random,
    /// Episode e from fixed init state e % 50.
    Fixed,
}

impl NoiseDims {
    /// As the recorder (`vla_rl_envs.record`) names it.
    pub fn name(self) -> &'static str {
        match self {
            NoiseDims::Motion => "motion",
            NoiseDims::Translation => "translation",
        }
    }
}

impl InitStates {
    /// As the recorder (`vla_rl_envs.record`) names it.
    pub fn name(self) -> &'static str {
        match self {
            InitStates::Random => "random",
            InitStates::Fixed => "fixed",
        }
    }
}

/// The variant of `all` that `name` calls `s`; the error lists the names (`what {s:?}:
/// expected a or b`).
fn parse_named<T: Copy>(s: &str, all: &[T], name: fn(T) -> &'static str, what: &str) -> Result<T> {
    all.iter().copied().find(|v| name(*v) == s).ok_or_else(|| {
        let names: Vec<&str> = all.iter().map(|v| name(*v)).collect();
        anyhow!("{what} {s:?}: expected {}", names.join(" or "))
    })
}

impl std::str::FromStr for NoiseDims {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        parse_named(s, &[NoiseDims::Motion, NoiseDims::Translation], NoiseDims::name, "noise dims")
    }
}

impl std::str::FromStr for InitStates {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        parse_named(s, &[InitStates::Random, InitStates::Fixed], InitStates::name, "init states")
    }
}

/// How `record_demos` records: the recorder's arguments (`vla_rl_envs.record.record`).
#[derive(Clone, Copy, Debug)]
pub struct Recording {
    pub episodes_per_task: usize,
    pub image_size: u32,
    pub seed: u64,
    /// Std of the Gaussian noise on the executed motion (the labels stay the expert's).
    pub noise_std: f64,
    /// The motion dims it perturbs.
    pub noise_dims: NoiseDims,
    /// Per reaching step, the chance of a spurious close of 2-5 steps (the labels stay open).
    pub gripper_noise: f64,
    /// Fixed (episode e from fixed init state e % 50) or random (from the random init state of
    /// seed `seed * 1000000 + e`).
    pub init_states: InitStates,
}

/// Records scripted-expert demonstrations of `tasks` into `out` (format `vla_rl_envs.demos.v1`,
/// envs/README.md), with a progress bar.
pub fn record_demos(tasks: &[String], how: &Recording, out: &std::path::Path) -> Result<()> {
    python::init()?;
    Python::attach(|py| -> Result<()> {
        let record = py.import("vla_rl_envs.record").map_err(|e| anyhow!("{e}"))?;
        let kwargs = pyo3::types::PyDict::new(py);
        kwargs.set_item("image_size", how.image_size)?;
        kwargs.set_item("seed", how.seed)?;
        kwargs.set_item("noise_std", how.noise_std)?;
        kwargs.set_item("noise_dims", how.noise_dims.name())?;
        kwargs.set_item("gripper_noise", how.gripper_noise)?;
        kwargs.set_item("init_states", how.init_states.name())?;
        kwargs.set_item("progress", true)?;
        record
            .call_method(
                "record",
                (tasks.to_vec(), how.episodes_per_task, out.to_string_lossy().as_ref()),
                Some(&kwargs),
            )
            .map_err(|e| anyhow!("recording demonstrations into {}: {e}", out.display()))?;
        Ok(())
    })
}

/// Imports LIBERO's demonstration files (HDF5, LIBERO's originals or OpenVLA's no-noops
/// regeneration; files or folders of them) into `out` in the demonstrations format, images at
/// `image_size`, with a progress bar (`vla_rl_envs.libero_demos`, envs/README.md). Returns the
/// number of episodes.
pub fn import_libero_demos(
    paths: &[std::path::PathBuf],
    out: &std::path::Path,
    image_size: u32,
    protocol: crate::LiberoProtocol,
) -> Result<usize> {
    python::init()?;
    Python::attach(|py| -> Result<usize> {
        let module = py.import("vla_rl_envs.libero_demos").map_err(|e| anyhow!("{e}"))?;
        let paths: Vec<String> = paths.iter().map(|p| p.to_string_lossy().into_owned()).collect();
        let kwargs = pyo3::types::PyDict::new(py);
        kwargs.set_item("image_size", image_size)?;
        kwargs.set_item("protocol", protocol.as_str())?;
        kwargs.set_item("progress", true)?;
        let index = module
            .call_method("import_files", (paths, out.to_string_lossy().as_ref()), Some(&kwargs))
            .map_err(|e| anyhow!("importing LIBERO demonstrations: {e}"))?;
        Ok(index.len()?)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_back_from_their_names_and_a_typo_lists_them() {
        for d in [NoiseDims::Motion, NoiseDims::Translation] {
            assert_eq!(d.name().parse::<NoiseDims>().unwrap(), d);
        }
        for i in [InitStates::Random, InitStates::Fixed] {
            assert_eq!(i.name().parse::<InitStates>().unwrap(), i);
        }
        let e = "rotation".parse::<NoiseDims>().unwrap_err().to_string();
        assert_eq!(e, r#"noise dims "rotation": expected motion or translation"#);
        let e = "Fixed".parse::<InitStates>().unwrap_err().to_string();
        assert_eq!(e, r#"init states "Fixed": expected random or fixed"#);
    }
}
