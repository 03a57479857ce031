//! Which action statistics turn the OpenVLA actor's tokens into a task's environment actions
//! (`model.unnorm_key`, docs/CHECKPOINTS.md, "Action statistics"), and how the gripper value of
//! those statistics becomes the environments' command.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use rollout::tasks::libero_suite;

/// The key the trainer's SFT writes its demonstrations' statistics under.
pub const TRAINER_KEY: &str = "vla_rl";

/// Keys whose statistics are in the environments' own units: the trainer's SFT (`vla_rl`, and
/// `tabletop` in folders written before it), and the built-in random configs' `identity`.
const ENV_UNIT_KEYS: [&str; 3] = [TRAINER_KEY, "tabletop", "identity"];

/// What the last (gripper) dimension of an un-normalised action means.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gripper {
    /// The environments' command (-1 open, +1 close), as the demonstrations store it: used as is.
    Env,
    /// OpenVLA's training data (its RLDS LIBERO transform flips and clips the gripper to 0 =
    /// close, 1 = open): binarised to ±1 and flipped back, as OpenVLA's LIBERO evaluation does
    /// (`openvla::libero_gripper`).
    OpenVla,
}

impl Gripper {
    /// The convention of the statistics stored under `key`.
    pub fn of_key(key: &str) -> Gripper {
        if ENV_UNIT_KEYS.contains(&key) {
            Gripper::Env
        } else {
            Gripper::OpenVla
        }
    }
}

/// The statistics key of `task` among `stats` (`dir` names the folder in errors):
/// 1. a folder of the trainer's own (its one key in environment units) uses that key for every
///    task, whatever `requested` says;
/// 2. `requested` (`model.unnorm_key`) otherwise, which must be there;
/// 3. a LIBERO task takes its suite's key, `<suite>` or else `<suite>_no_noops`, as OpenVLA's
///    `run_libero_eval.py` (experiments/robot/libero/run_libero_eval.py, lines 101 and 110-112);
///    a folder without either is an error naming the task, the keys and `--set model.unnorm_key`;
/// 4. any other task, the only key (as upstream `predict_action`).
pub fn key_for_task<V>(
    stats: &BTreeMap<String, V>,
    requested: Option<&str>,
    task: &str,
    dir: &Path,
) -> Result<String> {
    let keys: Vec<&str> = stats.keys().map(String::as_str).collect();
    if let [only] = keys.as_slice() {
        if Gripper::of_key(only) == Gripper::Env {
            return Ok(only.to_string());
        }
    }
    if requested.is_some() {
        return openvla::checkpoint::choose_unnorm_key(stats, requested, dir, "--set model.unnorm_key=KEY");
    }
    let Some(suite) = libero_suite(task) else {
        return openvla::checkpoint::choose_unnorm_key(stats, None, dir, "--set model.unnorm_key=KEY")
            .map_err(|e| e.context(format!("task {task}: set the key with --set model.unnorm_key=KEY")));
    };
    let no_noops = format!("{suite}_no_noops");
    for key in [suite, no_noops.as_str()] {
        if stats.contains_key(key) {
            return Ok(key.to_string());
        }
    }
    let list = if keys.is_empty() { "(none)".to_string() } else { keys.join(", ") };
    bail!(
        "task {task}: {} has no action statistics for its suite (`{suite}` or `{no_noops}`); it has: \
         {list}. Un-normalise every task with one of them: --set model.unnorm_key=KEY",
        dir.display()
    )
}

/// Checks before anything runs that every task has its key in the checkpoint folder `dir`.
pub fn check_tasks<V>(
    stats: &BTreeMap<String, V>,
    requested: Option<&str>,
    tasks: &[String],
    dir: &Path,
) -> Result<()> {
    for task in tasks {
        key_for_task(stats, requested, task, dir)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(keys: &[&str]) -> BTreeMap<String, ()> {
        keys.iter().map(|k| (k.to_string(), ())).collect()
    }

    const SPATIAL: &str = "libero_spatial/pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate";
    const OBJECT: &str = "libero_object/pick_up_the_ketchup_and_place_it_in_the_basket";

    #[test]
    fn libero_tasks_take_their_suites_key_as_openvla_does() {
        let dir = Path::new("ckpt");
        let s = stats(&["libero_spatial_no_noops", "libero_object_no_noops", "bridge_orig"]);
        assert_eq!(key_for_task(&s, None, SPATIAL, dir).unwrap(), "libero_spatial_no_noops");
        assert_eq!(key_for_task(&s, None, OBJECT, dir).unwrap(), "libero_object_no_noops");
        // The plain suite name wins over the _no_noops one (upstream tries it first).
        let s = stats(&["libero_spatial", "libero_spatial_no_noops"]);
        assert_eq!(key_for_task(&s, None, SPATIAL, dir).unwrap(), "libero_spatial");
        assert_eq!(
            key_for_task(&s, Some("libero_spatial_no_noops"), SPATIAL, dir).unwrap(),
            "libero_spatial_no_noops"
        );
    }

    #[test]
    fn a_missing_suite_key_names_the_task_the_keys_and_the_override() {
        let s = stats(&["libero_spatial_no_noops"]);
        let err = format!("{:#}", key_for_task(&s, None, OBJECT, Path::new("ckpt")).unwrap_err());
        for part in
            [OBJECT, "libero_spatial_no_noops", "--set model.unnorm_key", "libero_object_no_noops", "ckpt"]
        {
            assert!(err.contains(part), "{part}: {err}");
        }
        assert!(check_tasks(&s, None, &[SPATIAL.into(), OBJECT.into()], Path::new("ckpt")).is_err());
        // The override applies to every task; a key that is not there is refused.
        assert_eq!(
            key_for_task(&s, Some("libero_spatial_no_noops"), OBJECT, Path::new("c")).unwrap(),
            "libero_spatial_no_noops"
        );
        let err = key_for_task(&s, Some("libero_10"), OBJECT, Path::new("c")).unwrap_err().to_string();
        assert!(err.contains("libero_10") && err.contains("libero_spatial_no_noops"), "{err}");
    }

    #[test]
    fn the_trainers_own_statistics_serve_every_task_in_environment_units() {
        for key in ["vla_rl", "tabletop", "identity"] {
            let s = stats(&[key]);
            assert_eq!(
                key_for_task(&s, Some("libero_spatial_no_noops"), OBJECT, Path::new("c")).unwrap(),
                key
            );
            assert_eq!(Gripper::of_key(key), Gripper::Env);
        }
        assert_eq!(Gripper::of_key("libero_10_no_noops"), Gripper::OpenVla);
        assert_eq!(Gripper::of_key("bridge_orig"), Gripper::OpenVla);
        // Built-in tasks: the only key, else the override is asked for.
        assert_eq!(
            key_for_task(&stats(&["bridge_orig"]), None, "tabletop_goal/lift_blue_can", Path::new("c"))
                .unwrap(),
            "bridge_orig"
        );
        let err = format!(
            "{:#}",
            key_for_task(&stats(&["a", "b"]), None, "tabletop_goal/lift_blue_can", Path::new("c"))
                .unwrap_err()
        );
        assert!(err.contains("model.unnorm_key") && err.contains("a, b"), "{err}");
    }
}
