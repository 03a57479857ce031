//! Stages that several runs of a sweep share: what a stage's output depends on (its key), the
//! grouping of runs by key, and the linking of a finished stage's output into its users' run
//! folders.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use trainer::config::TrainConfig;

use super::plan::{resolve, Run};
use super::SWEEPS_DIR;

/// A stage that several runs share.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StageKind {
    /// Demonstrations and SFT (`vla-rl sft`): `demos/`, `sft/`.
    Sft,
    /// The RPRM (`vla-rl rprm collect` + `rprm train`): `rprm/model/`.
    Rprm,
}

impl StageKind {
    pub(super) fn tag(self) -> &'static str {
        match self {
            StageKind::Sft => "sft",
            StageKind::Rprm => "rprm",
        }
    }
}

/// A shared stage: run once in its own folder, linked into every user's run folder.
#[derive(Clone, Debug)]
pub struct Stage {
    pub kind: StageKind,
    pub seed: u64,
    /// [`stage_key`]: the config sections the stage's output depends on, as TOML.
    pub key: String,
    /// The first user's config with the stage's run_name.
    pub config: TrainConfig,
    pub common: Vec<String>,
    /// The runs (indices into [`Plan::runs`](super::Plan::runs)) that take the stage's output.
    pub users: Vec<usize>,
    /// An RPRM stage's SFT stage (its demos and SFT policy come from there).
    pub sft: Option<usize>,
}

impl Stage {
    pub fn dir(&self) -> PathBuf {
        self.config.run_dir()
    }

    pub fn done(&self) -> bool {
        has_stage(&self.dir(), &self.config, self.kind)
    }
}

/// The folders of a stage's output that a run of `config` takes, each with the file in it that
/// marks it complete (the same markers the pipeline's cache uses): for SFT the demos (unless
/// `demos.dir` gives them or the run reads none) and the SFT policy (unless `sft.steps` = 0), for
/// the RPRM its model.
fn outputs(config: &TrainConfig, kind: StageKind) -> Vec<(&'static str, &'static str)> {
    match kind {
        StageKind::Sft => {
            let demos =
                (config.demos.dir.is_empty() && config.reads_demos()).then_some(("demos", "index.json"));
            let sft = (config.sft.steps > 0).then_some(("sft", "config.json"));
            let vision =
                (config.sft.steps > 0 && config.vision.steps > 0).then_some(("vision", "config.json"));
            demos.into_iter().chain(vision).chain(sft).collect()
        }
        StageKind::Rprm => vec![("rprm/model", reward_model::model::META_FILE)],
    }
}

/// Whether the output folder `folder` in `dir` is complete (its marker file is there).
fn has_output(dir: &Path, (folder, marker): (&str, &str)) -> bool {
    dir.join(folder).join(marker).is_file()
}

/// Whether `dir` holds the stage's output: every folder of [`outputs`], complete.
pub(super) fn has_stage(dir: &Path, config: &TrainConfig, kind: StageKind) -> bool {
    outputs(config, kind).into_iter().all(|output| has_output(dir, output))
}

/// What a stage's output depends on, as TOML text; runs of equal keys could share it. `None`:
/// nothing to share.
///
/// SFT (`demos/`, `vision/`, `sft/`): `seed`, `tasks` and the `[model]`, `[env]`, `[demos]`,
/// `[vision]` (only when on, so keys from before it keep their hash) and `[sft]` sections
/// (everything `vla-rl sft` reads; `[env]` is more than it needs, kept to be safe).
/// Nothing to share when `sft.steps` = 0 and the demos are given in `demos.dir` or not read.
///
/// RPRM (`rprm/model/`): the SFT key plus `[rprm]` and `ppo.temperature` (its negative episodes
/// are sampled at the RL temperature). Only for a dense reward (`reward.kind` not sparse) trained
/// by the run (`reward.model` empty) from an SFT policy (`sft.steps` > 0).
pub fn stage_key(c: &TrainConfig, kind: StageKind) -> Result<Option<String>> {
    if kind == StageKind::Sft && outputs(c, kind).is_empty() {
        return Ok(None);
    }
    if kind == StageKind::Rprm
        && (c.reward.kind == reward_model::shaping::Kind::Sparse
            || !c.reward.model.is_empty()
            || c.sft.steps == 0)
    {
        return Ok(None);
    }
    let mut t = toml::Table::new();
    t.insert("seed".into(), toml::Value::try_from(c.seed)?);
    t.insert("tasks".into(), c.tasks.clone().into());
    t.insert("model".into(), toml::Value::try_from(&c.model)?);
    t.insert("env".into(), toml::Value::try_from(&c.env)?);
    t.insert("demos".into(), toml::Value::try_from(&c.demos)?);
    if !c.vision.is_off() {
        t.insert("vision".into(), toml::Value::try_from(&c.vision)?);
    }
    t.insert("sft".into(), toml::Value::try_from(&c.sft)?);
    if kind == StageKind::Rprm {
        t.insert("rprm".into(), toml::Value::try_from(&c.rprm)?);
        t.insert("ppo_temperature".into(), c.ppo.temperature.into());
    }
    Ok(Some(toml::to_string(&t)?))
}

/// FNV-1a: a hash that stays the same across Rust versions, for folder names.
fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// Groups the runs by [`stage_key`]; every key that two or more runs have becomes a shared stage.
pub(super) fn share_stages(sweep: &str, base: Option<&Path>, runs: &mut [Run]) -> Result<Vec<Stage>> {
    let mut stages: Vec<Stage> = Vec::new();
    for kind in [StageKind::Sft, StageKind::Rprm] {
        let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
        for (i, r) in runs.iter().enumerate() {
            if let Some(key) = stage_key(&r.config, kind)? {
                match groups.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, users)) => users.push(i),
                    None => groups.push((key, vec![i])),
                }
            }
        }
        for (key, users) in groups.into_iter().filter(|(_, u)| u.len() >= 2) {
            let first = &runs[users[0]];
            let name = format!(
                "{SWEEPS_DIR}/{sweep}/shared-s{}-{}-{:08x}",
                first.seed,
                kind.tag(),
                fnv1a(&key) as u32
            );
            let config = resolve(base, &first.common, &name, first.seed)?;
            // An RPRM key extends the SFT key, so its users share an SFT stage too.
            let sft = match kind {
                StageKind::Sft => None,
                StageKind::Rprm => Some(first.sft.expect("equal RPRM keys imply equal SFT keys")),
            };
            let index = stages.len();
            stages.push(Stage {
                kind,
                seed: first.seed,
                key,
                config,
                common: first.common.clone(),
                users,
                sft,
            });
            for &u in &stages[index].users {
                match kind {
                    StageKind::Sft => runs[u].sft = Some(index),
                    StageKind::Rprm => runs[u].rprm = Some(index),
                }
            }
        }
    }
    Ok(stages)
}

/// Hard-links (copies where linking fails, e.g. across file systems) the tree `src` to `dst`,
/// through a temporary name and a rename, so a killed sweep never leaves a half-linked stage
/// that the pipeline would take for cached. A partial `dst` is replaced; missing parents of
/// `dst` are created.
fn link_tree(src: &Path, dst: &Path) -> Result<()> {
    fn walk(src: &Path, dst: &Path) -> Result<()> {
        std::fs::create_dir_all(dst).with_context(|| format!("creating {}", dst.display()))?;
        for entry in std::fs::read_dir(src).with_context(|| format!("reading {}", src.display()))? {
            let entry = entry?;
            let (from, to) = (entry.path(), dst.join(entry.file_name()));
            if entry.file_type()?.is_dir() {
                walk(&from, &to)?;
            } else if std::fs::hard_link(&from, &to).is_err() {
                std::fs::copy(&from, &to)
                    .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
            }
        }
        Ok(())
    }
    let name = dst.file_name().with_context(|| format!("{}: no folder name", dst.display()))?;
    let tmp = dst.with_file_name(format!(".{}.linking", name.to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    walk(src, &tmp)?;
    if dst.exists() {
        std::fs::remove_dir_all(dst).with_context(|| format!("removing the partial {}", dst.display()))?;
    }
    std::fs::rename(&tmp, dst).with_context(|| format!("renaming {} to {}", tmp.display(), dst.display()))
}

/// Links a finished stage's output from `from` into the run folder `to`, where it is missing.
pub(super) fn link_stage(from: &Path, to: &Path, config: &TrainConfig, kind: StageKind) -> Result<()> {
    if has_stage(to, config, kind) {
        return Ok(());
    }
    ensure!(
        has_stage(from, config, kind),
        "the shared {} stage {} has no output to link into {}",
        kind.tag().to_uppercase(),
        from.display(),
        to.display()
    );
    for output in outputs(config, kind) {
        if !has_output(to, output) {
            link_tree(&from.join(output.0), &to.join(output.0))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::plan;
    use super::super::Plan;
    use super::*;

    #[test]
    fn runs_with_equal_stage_inputs_share_one_stage() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(
            dir.path(),
            r#"
name = "share"
seeds = [0, 1]
set = [RUNS_DIR]
[[arms]]
name = "sparse-a"
set = ["curriculum.rule=uniform"]
[[arms]]
name = "sparse-b"
[[arms]]
name = "dense-a"
set = ["reward.kind=rprm_potential", "curriculum.rule=uniform"]
[[arms]]
name = "dense-b"
set = ["reward.kind=rprm", "reward.coef=0.5"]
[[arms]]
name = "dense-hot"
set = ["reward.kind=rprm", "ppo.temperature=1.5"]
[[arms]]
name = "short-sft"
set = ["sft.steps=10"]
[[arms]]
name = "vision-sft"
set = ["vision.steps=10"]
"#,
        );
        let kinds: Vec<(StageKind, u64, usize)> =
            plan.stages.iter().map(|s| (s.kind, s.seed, s.users.len())).collect();
        // Per seed: one SFT of the five arms with the default SFT (short-sft and vision-sft have
        // their own, alone),
        // one RPRM of dense-a and dense-b (dense-hot samples its negatives hotter).
        assert_eq!(
            kinds,
            [
                (StageKind::Sft, 0, 5),
                (StageKind::Sft, 1, 5),
                (StageKind::Rprm, 0, 2),
                (StageKind::Rprm, 1, 2)
            ]
        );
        let name = |r: &Run| plan.arms[r.arm].name.as_str();
        let short = plan.runs.iter().find(|r| name(r) == "short-sft").unwrap();
        assert_eq!((short.sft, short.rprm), (None, None));
        let vision = plan.runs.iter().find(|r| name(r) == "vision-sft").unwrap();
        assert_eq!(vision.sft, None, "a vision stage is part of the SFT stage's key");
        let hot = plan.runs.iter().find(|r| name(r) == "dense-hot" && r.seed == 1).unwrap();
        assert_eq!((hot.sft, hot.rprm), (Some(1), None));
        let dense = plan.runs.iter().find(|r| name(r) == "dense-b" && r.seed == 1).unwrap();
        assert_eq!((dense.sft, dense.rprm), (Some(1), Some(3)));
        assert_eq!(plan.stages[3].sft, Some(1));
        let dir0 = plan.stages[0].dir();
        let folder = dir0.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            folder.starts_with("shared-s0-sft-") && folder.len() == "shared-s0-sft-".len() + 8,
            "{folder}"
        );
        assert_eq!(plan.stages[0].config.seed, 0);
        assert_eq!(plan.stages[1].config.seed, 1);
        // The key is the stage's inputs: the same file gives the same folders.
        let again = Plan::load(&plan.file, &[]).unwrap();
        assert_eq!(again.stages[2].dir(), plan.stages[2].dir());
        assert!(
            plan.stages[2].key.contains("[rprm.train]") && plan.stages[2].key.contains("ppo_temperature")
        );
    }

    /// RL from `model.init` on the sparse reward reads no demonstrations, so its arms share no
    /// stage (the run records none: a stage waiting for `demos/` would never be done); with a
    /// dense reward the RPRM reads them, and the arms share their recording.
    #[test]
    fn rl_from_a_policy_shares_demos_only_when_its_reward_reads_them() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(
            dir.path(),
            r#"
name = "from-init"
seeds = [0]
set = [RUNS_DIR, "sft.steps=0"]
[[arms]]
name = "sparse-a"
[[arms]]
name = "sparse-b"
set = ["curriculum.rule=uniform"]
[[arms]]
name = "dense-a"
set = ["reward.kind=rprm"]
[[arms]]
name = "dense-b"
set = ["reward.kind=rprm", "curriculum.rule=uniform"]
"#,
        );
        let stages: Vec<(StageKind, Vec<&str>)> = plan
            .stages
            .iter()
            .map(|s| (s.kind, s.users.iter().map(|&r| plan.arms[plan.runs[r].arm].name.as_str()).collect()))
            .collect();
        assert_eq!(stages, [(StageKind::Sft, vec!["dense-a", "dense-b"])]);
        assert_eq!(outputs(&plan.stages[0].config, StageKind::Sft), [("demos", "index.json")]);
    }
}
