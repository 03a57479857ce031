//! RL checkpoints: everything the PPO loop needs to continue exactly where it stopped.
//!
//! `runs/<run>/checkpoints/iter-000012/` holds
//! - `policy.safetensors`: the actor's weights (the checkpoint's VarStore, HF names),
//! - `critic.safetensors`: the value head,
//! - `actor_optimizer.safetensors`, `critic_optimizer.safetensors`: AdamW moments,
//! - `state.json`: iteration, env steps, optimiser step counts, the curriculum's statistics,
//!   the seed (all randomness of iteration k derives from (seed, k), so no generator state is
//!   needed) and the action statistics.
//!
//! A checkpoint is written into a hidden temporary folder, synced, then renamed into place, so
//! a crash mid-write leaves the previous checkpoint intact; the last `keep` are kept.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tch::{nn, Tensor};

use crate::actors::Actor;
use crate::rl::{Restored, Snapshot, TrainerState, STATE_FORMAT};

pub fn iteration_dir(root: &Path, iteration: usize) -> PathBuf {
    root.join(format!("iter-{iteration:06}"))
}

/// The complete checkpoints under `root`, oldest first (temporary folders are ignored).
pub fn all(root: &Path) -> Vec<PathBuf> {
    let Ok(entries) = fs::read_dir(root) else { return Vec::new() };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("iter-"))
                && p.join("state.json").is_file()
        })
        .collect();
    dirs.sort();
    dirs
}

/// The newest complete checkpoint under `root`.
pub fn latest(root: &Path) -> Option<PathBuf> {
    all(root).pop()
}

/// Loads the newest checkpoint under `root` that loads, newest first: a damaged one (a disk
/// error, a file cut short) is reported and the one before it is tried. `None`: there is none.
pub fn load_newest(root: &Path, policy: &mut dyn Actor) -> Result<Option<(PathBuf, Restored)>> {
    let dirs = all(root);
    let mut failures = Vec::new();
    for dir in dirs.iter().rev() {
        match load(dir, policy) {
            Ok(restored) => {
                if !failures.is_empty() {
                    eprintln!("      falling back to {} (newer checkpoints do not load)", dir.display());
                }
                return Ok(Some((dir.clone(), restored)));
            }
            Err(e) => {
                eprintln!("      {e:#}");
                failures.push(format!("{e:#}"));
            }
        }
    }
    if failures.is_empty() {
        Ok(None)
    } else {
        bail!("no checkpoint under {} loads:\n  {}", root.display(), failures.join("\n  "))
    }
}

fn all_finite(vs: &nn::VarStore) -> Option<String> {
    tch::no_grad(|| {
        vs.variables()
            .into_iter()
            .find(|(_, t)| t.isfinite().all().int64_value(&[]) == 0)
            .map(|(name, _)| name)
    })
}

/// The variables training changes (frozen ones, e.g. the input embeddings, come from the run's
/// starting checkpoint and are not repeated in every RL checkpoint).
pub(crate) fn trained(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect()
}

pub(crate) fn write_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let named: Vec<(&str, Tensor)> =
        tensors.iter().map(|(n, t)| (n.as_str(), t.to_device(tch::Device::Cpu))).collect();
    Tensor::write_safetensors(&named, path).with_context(|| format!("writing {}", path.display()))
}

pub(crate) fn sync_file(path: &Path) -> Result<()> {
    fs::File::open(path).and_then(|f| f.sync_all()).with_context(|| format!("syncing {}", path.display()))
}

/// Writes a checkpoint atomically and keeps the newest `keep`. Refuses non-finite weights.
pub fn save(root: &Path, parts: Snapshot<'_>, keep: usize) -> Result<PathBuf> {
    for (what, vs) in [("actor", parts.actor), ("critic", parts.critic)] {
        if let Some(name) = all_finite(vs) {
            bail!("not writing a checkpoint: the {what}'s `{name}` holds NaN or Inf");
        }
    }
    fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    let dest = iteration_dir(root, parts.state.iteration);
    let tmp = root.join(format!(".tmp-iter-{:06}-{}", parts.state.iteration, std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let vars = |vs: &nn::VarStore| {
        let mut v = trained(vs);
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let files = [
        ("policy.safetensors", vars(parts.actor)),
        ("critic.safetensors", vars(parts.critic)),
        ("actor_optimizer.safetensors", parts.actor_optimizer),
        ("critic_optimizer.safetensors", parts.critic_optimizer),
    ];
    for (file, tensors) in &files {
        write_tensors(&tmp.join(file), tensors)?;
        sync_file(&tmp.join(file))?;
    }
    let state = tmp.join("state.json");
    fs::write(&state, serde_json::to_string_pretty(&parts.state)?)
        .with_context(|| format!("writing {}", state.display()))?;
    sync_file(&state)?;
    if dest.exists() {
        fs::remove_dir_all(&dest).with_context(|| format!("removing {}", dest.display()))?;
    }
    fs::rename(&tmp, &dest).with_context(|| format!("moving {} to {}", tmp.display(), dest.display()))?;
    fs::File::open(root).and_then(|f| f.sync_all()).with_context(|| format!("syncing {}", root.display()))?;
    prune(root, keep)?;
    Ok(dest)
}

fn prune(root: &Path, keep: usize) -> Result<()> {
    let mut dirs: Vec<PathBuf> = fs::read_dir(root)?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("iter-")))
        .collect();
    dirs.sort();
    let excess = dirs.len().saturating_sub(keep.max(1));
    for old in &dirs[..excess] {
        fs::remove_dir_all(old).with_context(|| format!("removing old checkpoint {}", old.display()))?;
    }
    Ok(())
}

/// Copies a checkpoint's weights into the policy's trained variables (after `prepare_for_rl`;
/// names and shapes must match) and returns the trainer's state and optimiser moments.
pub fn load(dir: &Path, policy: &mut dyn Actor) -> Result<Restored> {
    load_into(dir, policy).with_context(|| format!("loading the RL checkpoint {}", dir.display()))
}

fn load_into(dir: &Path, policy: &mut dyn Actor) -> Result<Restored> {
    let (actor, critic) = policy.trained_mut();
    let state_path = dir.join("state.json");
    let state: TrainerState = serde_json::from_str(
        &fs::read_to_string(&state_path).with_context(|| format!("reading {}", state_path.display()))?,
    )
    .with_context(|| format!("parsing {}", state_path.display()))?;
    if state.format != STATE_FORMAT {
        bail!("{}: format {:?}, expected {STATE_FORMAT:?}", state_path.display(), state.format);
    }
    for (file, vs) in [("policy.safetensors", actor), ("critic.safetensors", critic)] {
        let path = dir.join(file);
        copy_into(&path, vs)?;
    }
    let read = |file: &str| -> Result<Vec<(String, Tensor)>> {
        let path = dir.join(file);
        Tensor::read_safetensors(&path).with_context(|| format!("reading {}", path.display()))
    };
    Ok(Restored {
        actor_optimizer: read("actor_optimizer.safetensors")?,
        critic_optimizer: read("critic_optimizer.safetensors")?,
        state,
    })
}

/// Copies the tensors of `path` into `vs`'s trained variables (names and shapes must match).
pub(crate) fn copy_into(path: &Path, vs: &mut nn::VarStore) -> Result<()> {
    copy_into_stores(path, &mut [vs])
}

/// `copy_into` for the trained variables of several stores together (names must differ).
pub(crate) fn copy_into_stores(path: &Path, stores: &mut [&mut nn::VarStore]) -> Result<()> {
    let saved: std::collections::BTreeMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("reading {}", path.display()))?
        .into_iter()
        .collect();
    let vars: std::collections::BTreeMap<String, Tensor> = stores.iter().flat_map(|vs| trained(vs)).collect();
    let mut problems = Vec::new();
    for (name, var) in &vars {
        match saved.get(name) {
            None => problems.push(format!("missing {name}")),
            Some(t) if t.size() != var.size() => {
                problems.push(format!("{name}: shape {:?}, expected {:?}", t.size(), var.size()))
            }
            Some(_) => {}
        }
    }
    problems.extend(saved.keys().filter(|n| !vars.contains_key(*n)).map(|n| format!("unexpected {n}")));
    if !problems.is_empty() {
        // Problems read "missing NAME", "unexpected NAME" or "NAME: shape ...".
        let vision = |p: &String| {
            let name = p.trim_start_matches("missing ").trim_start_matches("unexpected ");
            openvla::OpenVla::is_vision_variable(name)
        };
        let hint = if problems.iter().all(vision) {
            "\n(only vision/projector weights differ: was it written with another ppo.train_vision?)"
        } else {
            ""
        };
        bail!("{} does not match the model:\n  {}{hint}", path.display(), problems.join("\n  "));
    }
    tch::no_grad(|| {
        for (name, mut var) in vars {
            var.copy_(&saved[&name]);
        }
    });
    Ok(())
}
