//! Sweeps: one budget, many arms (sets of config overrides), each run once per seed, every run a
//! normal run folder under `<runs_dir>/sweeps/<name>/`, then one report over the arms
//! (docs/TRAINER.md, "Sweeps").
//!
//! A sweep file (`configs/sweeps/*.toml`, [`SweepFile`]) names the arms either as a `[grid]`
//! (the cartesian product of field = [values]) or as a list of `[[arms]]`. Each run is a
//! subprocess of the same binary (`vla-rl train ... --resume`), so a killed sweep resumes every
//! unfinished run and skips the finished ones (`eval_after.json` present).
//!
//! Runs of one seed whose demos/SFT inputs are identical share them: the stage runs once into
//! `shared-s<seed>-sft-<hash>/` (`vla-rl sft`) and its `demos/` and `sft/` are hard-linked into
//! each run folder before the run starts, where the pipeline finds them cached. The RPRM of the
//! dense-reward arms is shared the same way (`vla-rl rprm collect` + `rprm train` into
//! `shared-s<seed>-rprm-<hash>/`, its `rprm/model/` linked). See [`stage_key`] for what
//! "identical" means.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;

use crate::curves::{self, Curve, Held, RunRecord};
use trainer::config::TrainConfig;

/// Sweeps live in `<runs_dir>/sweeps/<name>/`.
pub const SWEEPS_DIR: &str = "sweeps";

/// The sweep file, as written (every field but `name` and `seeds` may be left out).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// The sweep's name: its runs go to `<runs_dir>/sweeps/<name>/<arm>-s<seed>/` (letters,
    /// digits, `.`, `_`, `+`, `-`).
    pub name: String,
    /// A run config every arm starts from, laid over the built-in defaults like `--config`
    /// (a path relative to the working directory). Absent: the built-in defaults alone.
    #[serde(default)]
    pub base: Option<PathBuf>,
    /// Every arm runs once per seed (the run config's `seed`).
    pub seeds: Vec<u64>,
    /// Runs at once (`--parallel` overrides it); each is pinned to its share of the cores.
    #[serde(default = "one")]
    pub parallel: usize,
    /// `--set` overrides of every arm, applied before the arm's own (the budget, say).
    #[serde(default)]
    pub set: Vec<String>,
    /// The arms as a cartesian product: `"section.field" = [values]`, each value the text after
    /// `=` of a `--set` (so `'"sparse"'` is the TOML string "sparse"; numbers and booleans may
    /// be written bare). The first field varies slowest; an arm's name joins its values with
    /// `-`.
    #[serde(default)]
    pub grid: Option<Grid>,
    /// The arms as a list (instead of `grid`): `[[arms]]` with `name` and `set`.
    #[serde(default)]
    pub arms: Vec<ArmSpec>,
}

fn one() -> usize {
    1
}

/// One `[[arms]]` entry.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// The arm's name; its runs' folders are `<name>-s<seed>`.
    pub name: String,
    /// Its `--set` overrides, applied after the sweep's `set`.
    #[serde(default)]
    pub set: Vec<String>,
}

/// `[grid]`: (field, values as `--set` text), in the file's order. A custom visitor because
/// `toml::Table` sorts its keys, and the order decides the arms' order and names.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Grid(pub Vec<(String, Vec<String>)>);

impl<'de> Deserialize<'de> for Grid {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = Grid;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a table of \"section.field\" = [values]")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Grid, A::Error> {
                use serde::de::Error;
                let mut fields = Vec::new();
                while let Some((key, value)) = map.next_entry::<String, toml::Value>()? {
                    let values = match value {
                        toml::Value::Array(values) => values,
                        toml::Value::Table(_) => {
                            return Err(A::Error::custom(format!(
                                "grid: `{key}` is a table; quote dotted field names, e.g. \"{key}.field\" = [...]"
                            )))
                        }
                        other => {
                            return Err(A::Error::custom(format!(
                                "grid: \"{key}\" = {other}: expected a list of values"
                            )))
                        }
                    };
                    let values = values
                        .into_iter()
                        .map(|v| match v {
                            toml::Value::String(s) => s,
                            other => other.to_string(),
                        })
                        .collect();
                    fields.push((key, values));
                }
                Ok(Grid(fields))
            }
        }
        d.deserialize_map(Visitor)
    }
}

/// An arm: its name and its overrides (`key=value`, after the sweep's `set`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Arm {
    pub name: String,
    pub overrides: Vec<String>,
}

impl SweepFile {
    /// The arms, in order: the grid's product (first field slowest) or the list.
    pub fn arms(&self) -> Result<Vec<Arm>> {
        let arms = match (&self.grid, self.arms.is_empty()) {
            (Some(_), false) => bail!("give either a [grid] or a list of [[arms]], not both"),
            (None, true) => {
                bail!("no arms: give a [grid] of \"section.field\" = [values] or a list of [[arms]]")
            }
            (Some(grid), true) => expand(grid)?,
            (None, false) => {
                self.arms.iter().map(|a| Arm { name: a.name.clone(), overrides: a.set.clone() }).collect()
            }
        };
        let mut seen = std::collections::HashSet::new();
        for arm in &arms {
            check_name("arm name", &arm.name)?;
            ensure!(
                seen.insert(arm.name.as_str()),
                "two arms are named {:?}; with a [grid], values that only differ in characters other than \
                 letters, digits and ._+- give the same name: use [[arms]] with names instead",
                arm.name
            );
            for o in &arm.overrides {
                check_override(o).with_context(|| format!("arm {:?}", arm.name))?;
            }
        }
        Ok(arms)
    }
}

fn expand(grid: &Grid) -> Result<Vec<Arm>> {
    ensure!(!grid.0.is_empty(), "[grid] is empty");
    let mut arms = vec![Arm { name: String::new(), overrides: Vec::new() }];
    for (key, values) in &grid.0 {
        ensure!(!values.is_empty(), "grid: \"{key}\" has no values");
        ensure!(
            !key.is_empty() && !key.contains('=') && !key.contains(char::is_whitespace),
            "grid: {key:?} is not a field name (section.field)"
        );
        arms = arms
            .iter()
            .flat_map(|arm| {
                values.iter().map(move |v| {
                    let part = name_part(v);
                    let mut overrides = arm.overrides.clone();
                    overrides.push(format!("{key}={v}"));
                    let name = if arm.name.is_empty() { part } else { format!("{}-{part}", arm.name) };
                    Arm { name, overrides }
                })
            })
            .collect();
    }
    Ok(arms)
}

/// An arm-name piece from a value's `--set` text: a TOML string's content, else the text;
/// characters a folder name should not have become `_`.
fn name_part(raw: &str) -> String {
    let text = match toml::from_str::<toml::Table>(&format!("v = {raw}")).ok().and_then(|mut t| t.remove("v"))
    {
        Some(toml::Value::String(s)) => s,
        _ => raw.trim().to_string(),
    };
    let part: String =
        text.chars().map(|c| if c.is_ascii_alphanumeric() || "._+-".contains(c) { c } else { '_' }).collect();
    if part.is_empty() {
        "_".into()
    } else {
        part
    }
}

fn check_name(what: &str, name: &str) -> Result<()> {
    ensure!(
        !name.is_empty()
            && !name.starts_with('.')
            && name.chars().all(|c| c.is_ascii_alphanumeric() || "._+-".contains(c)),
        "{what} {name:?}: use letters, digits and . _ + - only (it names a folder)"
    );
    Ok(())
}

/// `key=value`, and not one of the fields the sweep sets itself.
fn check_override(o: &str) -> Result<()> {
    let (key, _) = o.split_once('=').with_context(|| format!("{o:?}: expected section.field=value"))?;
    match key.trim() {
        "seed" => bail!("{o:?}: `seed` is set by the sweep (its `seeds`)"),
        "run_name" => bail!("{o:?}: `run_name` is set by the sweep (sweeps/<name>/<arm>-s<seed>)"),
        _ => Ok(()),
    }
}

/// A stage that several runs share.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StageKind {
    /// Demonstrations and SFT (`vla-rl sft`): `demos/`, `sft/`.
    Sft,
    /// The RPRM (`vla-rl rprm collect` + `rprm train`): `rprm/model/`.
    Rprm,
}

impl StageKind {
    fn tag(self) -> &'static str {
        match self {
            StageKind::Sft => "sft",
            StageKind::Rprm => "rprm",
        }
    }
}

/// One run of the sweep: an arm at a seed.
#[derive(Clone, Debug)]
pub struct Run {
    pub arm: usize,
    pub seed: u64,
    /// The resolved config (run_name and seed included).
    pub config: TrainConfig,
    /// Its overrides without run_name and seed: the sweep's `set`, the arm's, the command line's.
    pub common: Vec<String>,
    /// The shared stages it takes its SFT and RPRM from (indices into [`Plan::stages`]).
    pub sft: Option<usize>,
    pub rprm: Option<usize>,
}

impl Run {
    pub fn dir(&self) -> PathBuf {
        self.config.run_dir()
    }

    pub fn finished(&self) -> bool {
        self.dir().join("eval_after.json").is_file()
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
    /// The runs (indices into [`Plan::runs`]) that take the stage's output.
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

/// Whether `dir` holds the stage's output: for SFT the demos (unless `demos.dir` gives them) and
/// the SFT policy (unless `sft.steps` = 0), for the RPRM `rprm/model/rprm.json`. The same markers
/// the pipeline's cache uses.
fn has_stage(dir: &Path, config: &TrainConfig, kind: StageKind) -> bool {
    match kind {
        StageKind::Sft => {
            (!config.demos.dir.is_empty() || dir.join("demos/index.json").is_file())
                && (config.sft.steps == 0 || dir.join("sft/config.json").is_file())
        }
        StageKind::Rprm => dir.join("rprm/model").join(reward_model::model::META_FILE).is_file(),
    }
}

/// What a stage's output depends on, as TOML text; runs of equal keys could share it. `None`:
/// nothing to share.
///
/// SFT (`demos/`, `sft/`): `seed`, `tasks` and the `[model]`, `[env]`, `[demos]`, `[sft]`
/// sections (everything `vla-rl sft` reads; `[env]` is more than it needs, kept to be safe).
/// Nothing to share when `demos.dir` is given and `sft.steps` = 0.
///
/// RPRM (`rprm/model/`): the SFT key plus `[rprm]` and `ppo.temperature` (its negative episodes
/// are sampled at the RL temperature). Only for a dense reward (`reward.kind` not sparse) trained
/// by the run (`reward.model` empty) from an SFT policy (`sft.steps` > 0).
pub fn stage_key(c: &TrainConfig, kind: StageKind) -> Result<Option<String>> {
    if kind == StageKind::Sft && !c.demos.dir.is_empty() && c.sft.steps == 0 {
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

/// A sweep file expanded into runs and shared stages, every config resolved and validated.
#[derive(Clone, Debug)]
pub struct Plan {
    pub file: PathBuf,
    pub name: String,
    pub base: Option<PathBuf>,
    pub seeds: Vec<u64>,
    /// The sweep file's `set` and the command line's overrides, as given.
    pub set: Vec<String>,
    pub extra: Vec<String>,
    pub parallel: usize,
    /// `<runs_dir>/sweeps/<name>`.
    pub dir: PathBuf,
    pub arms: Vec<Arm>,
    /// Seed-major (all arms of the first seed first): the first results compare every arm.
    pub runs: Vec<Run>,
    pub stages: Vec<Stage>,
}

impl Plan {
    /// Reads a sweep file and resolves every run's config: the built-in defaults, `base`, the
    /// sweep's `set`, the arm's overrides, then `extra` (the command line's `--set`). Any bad
    /// field fails here, naming the file, the arm and the field.
    pub fn load(file: &Path, extra: &[String]) -> Result<Plan> {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("reading sweep file {}", file.display()))?;
        let spec: SweepFile =
            toml::from_str(&text).with_context(|| format!("parsing sweep file {}", file.display()))?;
        let at = || format!("sweep file {}", file.display());
        check_name("name", &spec.name).with_context(at)?;
        ensure!(!spec.seeds.is_empty(), "{}: seeds is empty", at());
        let mut seeds = spec.seeds.clone();
        seeds.sort_unstable();
        seeds.dedup();
        ensure!(seeds.len() == spec.seeds.len(), "{}: seeds {:?} repeat a seed", at(), spec.seeds);
        ensure!(spec.parallel >= 1, "{}: parallel must be ≥ 1", at());
        for o in &spec.set {
            check_override(o).with_context(|| format!("{}: set", at()))?;
        }
        for o in extra {
            check_override(o).context("--set")?;
        }
        if let Some(base) = &spec.base {
            ensure!(
                base.is_file(),
                "{}: base = {:?}: no such file (relative to the working directory, {})",
                at(),
                base.display(),
                std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_default()
            );
        }
        let arms = spec.arms().with_context(at)?;
        let mut runs = Vec::new();
        for &seed in &spec.seeds {
            for (a, arm) in arms.iter().enumerate() {
                let common: Vec<String> =
                    spec.set.iter().chain(&arm.overrides).chain(extra).cloned().collect();
                let run_name = format!("{SWEEPS_DIR}/{}/{}-s{seed}", spec.name, arm.name);
                let config = resolve(spec.base.as_deref(), &common, &run_name, seed)
                    .with_context(|| format!("{}: arm {:?} (seed {seed})", at(), arm.name))?;
                runs.push(Run { arm: a, seed, config, common, sft: None, rprm: None });
            }
        }
        let runs_dir = runs[0].config.runs_dir.clone();
        if let Some(r) = runs.iter().find(|r| r.config.runs_dir != runs_dir) {
            bail!(
                "{}: arm {:?} has runs_dir {:?}, arm {:?} {:?}: a sweep's runs share one runs_dir",
                at(),
                arms[r.arm].name,
                r.config.runs_dir,
                arms[runs[0].arm].name,
                runs_dir
            );
        }
        let stages = share_stages(&spec.name, spec.base.as_deref(), &mut runs)?;
        Ok(Plan {
            file: file.to_path_buf(),
            name: spec.name.clone(),
            base: spec.base.clone(),
            seeds: spec.seeds.clone(),
            set: spec.set.clone(),
            extra: extra.to_vec(),
            parallel: spec.parallel,
            dir: runs_dir.join(SWEEPS_DIR).join(&spec.name),
            arms,
            runs,
            stages,
        })
    }

    /// Fails if a run folder last ran with another config than the plan gives it (its
    /// `config.toml`): the sweep file changed after the run started, and skipping (finished) or
    /// resuming it would mix two configs under one arm. Names every such run and field.
    pub fn check_unchanged(&self) -> Result<()> {
        let mut changed = Vec::new();
        for r in &self.runs {
            let fields = drift(&r.dir(), &r.config)?;
            if !fields.is_empty() {
                changed.push(format!("  {}: {}", r.dir().display(), fields.join(", ")));
            }
        }
        ensure!(
            changed.is_empty(),
            "{}: these runs ran with another config than the sweep file now gives them (was -> now):\n{}\n\
             restore the file, remove those run folders to run them again, or give the sweep another name",
            self.file.display(),
            changed.join("\n")
        );
        Ok(())
    }

    /// The runs of arm `a`, in seed order.
    pub fn runs_of(&self, a: usize) -> impl Iterator<Item = &Run> {
        self.runs.iter().filter(move |r| r.arm == a)
    }

    /// The child command of a run or stage: `sub` (e.g. `["train"]`), `--config base`, every
    /// override as `--set`, then the run_name and the seed.
    fn args(&self, sub: &[&str], common: &[String], config: &TrainConfig) -> Vec<String> {
        let mut args: Vec<String> = sub.iter().map(|s| s.to_string()).collect();
        if let Some(base) = &self.base {
            args.extend(["--config".to_string(), base.display().to_string()]);
        }
        for o in common.iter().chain(&identity(&config.run_name, config.seed)) {
            args.extend(["--set".to_string(), o.clone()]);
        }
        args
    }

    fn run_args(&self, r: &Run) -> Vec<String> {
        let mut args = self.args(&["train"], &r.common, &r.config);
        args.push("--resume".into());
        args
    }

    /// The commands a stage still needs (an RPRM stage whose episodes are recorded only trains).
    fn stage_commands(&self, s: &Stage) -> Vec<Vec<String>> {
        match s.kind {
            StageKind::Sft => vec![self.args(&["sft"], &s.common, &s.config)],
            StageKind::Rprm => {
                let mut commands = Vec::new();
                if !s.dir().join("rprm/rollouts/index.json").is_file() {
                    commands.push(self.args(&["rprm", "collect"], &s.common, &s.config));
                }
                commands.push(self.args(&["rprm", "train"], &s.common, &s.config));
                commands
            }
        }
    }

    /// The plan as `--dry-run` prints it: every stage and run, its state and its command.
    pub fn describe(&self, exe: &str) -> String {
        let mut out = format!(
            "sweep {}: {} arms x {} seeds = {} runs in {} (parallel {})\n",
            self.name,
            self.arms.len(),
            self.seeds.len(),
            self.runs.len(),
            self.dir.display(),
            self.parallel
        );
        if !self.stages.is_empty() {
            out += "shared stages:\n";
        }
        for s in &self.stages {
            let state = if s.done() { "done" } else { "to run" };
            let _ = writeln!(
                out,
                "  {} s{} ({} runs) -> {}: {state}",
                s.kind.tag().to_uppercase(),
                s.seed,
                s.users.len(),
                s.dir().display()
            );
            for c in self.stage_commands(s) {
                let _ = writeln!(out, "      {exe} {}", shell_join(&c));
            }
        }
        out += "runs:\n";
        for r in &self.runs {
            let changed = drift(&r.dir(), &r.config).unwrap_or_else(|e| vec![format!("{e:#}")]);
            let state = if !changed.is_empty() {
                format!("ran with another config ({}): the sweep refuses to run", changed.join(", "))
            } else if r.finished() {
                "finished (skipped)".into()
            } else if r.dir().join("checkpoints").is_dir() {
                "to resume".into()
            } else {
                "to run".into()
            };
            let _ =
                writeln!(out, "  {} s{} -> {}: {state}", self.arms[r.arm].name, r.seed, r.dir().display());
            let _ = writeln!(out, "      {exe} {}", shell_join(&self.run_args(r)));
        }
        out
    }
}

/// The fields (`section.field: was -> now`) where the run folder's `config.toml` differs from
/// `config`; none when the folder has no config yet.
fn drift(dir: &Path, config: &TrainConfig) -> Result<Vec<String>> {
    fn diff(key: &str, was: Option<&toml::Value>, now: Option<&toml::Value>, out: &mut Vec<String>) {
        let show = |v: Option<&toml::Value>| v.map_or("(none)".to_string(), |v| v.to_string());
        match (was, now) {
            (Some(toml::Value::Table(a)), Some(toml::Value::Table(b))) => {
                let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
                for k in keys {
                    let key = if key.is_empty() { k.clone() } else { format!("{key}.{k}") };
                    diff(&key, a.get(k), b.get(k), out);
                }
            }
            (a, b) if a != b => out.push(format!("{key}: {} -> {}", show(a), show(b))),
            _ => {}
        }
    }
    let path = dir.join("config.toml");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(Vec::new()) };
    let was: toml::Value = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let now = toml::Value::try_from(config)?;
    let mut out = Vec::new();
    diff("", Some(&was), Some(&now), &mut out);
    Ok(out)
}

fn identity(run_name: &str, seed: u64) -> [String; 2] {
    [format!("run_name={run_name:?}"), format!("seed={seed}")]
}

fn resolve(base: Option<&Path>, common: &[String], run_name: &str, seed: u64) -> Result<TrainConfig> {
    let overrides: Vec<String> = common.iter().cloned().chain(identity(run_name, seed)).collect();
    TrainConfig::load(base, &overrides)
}

/// Groups the runs by [`stage_key`]; every key that two or more runs have becomes a shared stage.
fn share_stages(sweep: &str, base: Option<&Path>, runs: &mut [Run]) -> Result<Vec<Stage>> {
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
/// that the pipeline would take for cached. A partial `dst` is replaced.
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
fn link_stage(from: &Path, to: &Path, config: &TrainConfig, kind: StageKind) -> Result<()> {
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
    match kind {
        StageKind::Sft => {
            if config.demos.dir.is_empty() && !to.join("demos/index.json").is_file() {
                link_tree(&from.join("demos"), &to.join("demos"))?;
            }
            if config.sft.steps > 0 && !to.join("sft/config.json").is_file() {
                link_tree(&from.join("sft"), &to.join("sft"))?;
            }
        }
        StageKind::Rprm => {
            std::fs::create_dir_all(to.join("rprm"))?;
            link_tree(&from.join("rprm/model"), &to.join("rprm/model"))?;
        }
    }
    Ok(())
}

/// Quotes what a shell would split or expand, for commands printed to be pasted.
fn shell_join(args: &[String]) -> String {
    args.iter()
        .map(|a| {
            if !a.is_empty() && a.chars().all(|c| c.is_ascii_alphanumeric() || "_./=:,+-@%".contains(c)) {
                a.clone()
            } else {
                format!("'{}'", a.replace('\'', "'\\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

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
fn allowed_cpus() -> Vec<usize> {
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
fn spawn(exe: &Path, args: &[String], log: &Path, cpus: Option<&[usize]>) -> Result<Child> {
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

/// `vla-rl sweep run` settings.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Runs at once.
    pub parallel: usize,
    /// The report's rollout-success threshold and window (see [`ReportOptions`]).
    pub report: ReportOptions,
}

#[derive(Clone, Copy, Debug)]
pub struct ReportOptions {
    /// Env steps to the first window whose pooled rollout success reaches this.
    pub threshold: f64,
    /// Iterations pooled per point of the curves.
    pub window: usize,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self { threshold: 0.3, window: 10 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Target {
    Stage(usize),
    Run(usize),
}

enum State {
    Waiting,
    Running { child: Child, slot: usize, started: Instant, rest: VecDeque<Vec<String>> },
    Succeeded,
    Failed(String),
}

struct Job {
    target: Target,
    label: String,
    deps: Vec<usize>,
    state: State,
}

/// Runs every unfinished run of the plan (and the shared stages they need), `opts.parallel` at
/// once, each a subprocess of `exe`; a failure is reported and the others go on. Then writes the
/// report. Fails, after all that, if any run failed.
pub fn run(plan: &Plan, exe: &Path, opts: &RunOptions) -> Result<()> {
    ensure!(opts.parallel >= 1, "--parallel must be ≥ 1");
    std::fs::create_dir_all(&plan.dir).with_context(|| format!("creating {}", plan.dir.display()))?;
    let copy = plan.dir.join("sweep.toml");
    // Copying a file onto itself would truncate it.
    if std::fs::canonicalize(&plan.file).ok() != std::fs::canonicalize(&copy).ok() {
        std::fs::copy(&plan.file, &copy)
            .with_context(|| format!("copying {} to {}", plan.file.display(), copy.display()))?;
    }
    plan.check_unchanged()?;
    let mut jobs = schedule(plan);
    let finished_before = plan.runs.iter().filter(|r| r.finished()).count();
    println!(
        "sweep {}: {} runs ({} finished already, skipped), {} shared stages to run, {} at once -> {}",
        plan.name,
        plan.runs.len(),
        finished_before,
        jobs.iter().filter(|j| matches!(j.target, Target::Stage(_))).count(),
        opts.parallel,
        plan.dir.display()
    );
    let slots = (opts.parallel > 1).then(|| split_cpus(&allowed_cpus(), opts.parallel));
    let cpus_of = |slot: usize| slots.as_ref().map(|s| s[slot].as_slice());
    let mut free = vec![true; opts.parallel];
    let bar = trainer::progress::progress(plan.runs.len() as u64, "runs");
    bar.set_position(finished_before as u64);
    let mut ended = finished_before;
    let total = plan.runs.len();
    loop {
        // Jobs whose stage failed cannot run.
        for j in 0..jobs.len() {
            if !matches!(jobs[j].state, State::Waiting) {
                continue;
            }
            if let Some(&d) = jobs[j].deps.iter().find(|&&d| matches!(jobs[d].state, State::Failed(_))) {
                let why = anyhow::anyhow!("not started: its shared stage ({}) failed", jobs[d].label);
                settle(&mut jobs[j], Err(why), &mut ended, total, &bar);
            }
        }
        for j in 0..jobs.len() {
            let Some(slot) = free.iter().position(|&f| f) else { break };
            let ready = matches!(jobs[j].state, State::Waiting)
                && jobs[j].deps.iter().all(|&d| matches!(jobs[d].state, State::Succeeded));
            if !ready {
                continue;
            }
            match start(plan, exe, jobs[j].target, cpus_of(slot)) {
                Ok((child, rest)) => {
                    free[slot] = false;
                    jobs[j].state = State::Running { child, slot, started: Instant::now(), rest };
                }
                Err(e) => settle(&mut jobs[j], Err(e), &mut ended, total, &bar),
            }
        }
        let running: Vec<&str> = jobs
            .iter()
            .filter(|j| matches!(j.state, State::Running { .. }))
            .map(|j| j.label.as_str())
            .collect();
        if running.is_empty() && !jobs.iter().any(|j| matches!(j.state, State::Waiting)) {
            break;
        }
        bar.set_message(format!("running: {}", running.join(", ")));
        std::thread::sleep(Duration::from_millis(200));
        for job in jobs.iter_mut() {
            let State::Running { child, slot, started, rest } = &mut job.state else { continue };
            let Some(status) = child.try_wait().context("waiting for a run")? else { continue };
            let (slot, wall) = (*slot, started.elapsed());
            if status.success() {
                if let Some(next) = rest.pop_front() {
                    match spawn(exe, &next, &log_path(plan, job.target), cpus_of(slot)) {
                        Ok(c) => *child = c,
                        Err(e) => {
                            free[slot] = true;
                            settle(job, Err(e), &mut ended, total, &bar);
                        }
                    }
                    continue;
                }
            }
            free[slot] = true;
            let outcome = finish(plan, job.target, status, wall);
            settle(job, outcome, &mut ended, total, &bar);
        }
    }
    bar.finish_and_clear();
    let summaries = write_report(plan, &opts.report)?;
    println!("\n{}", summary_table(&summaries, &opts.report));
    println!("report: {}", plan.dir.join("summary.md").display());
    let failed: Vec<String> = jobs
        .iter()
        .filter_map(|j| match &j.state {
            State::Failed(why) => Some(format!("  {}: {why}", j.label)),
            _ => None,
        })
        .collect();
    if !failed.is_empty() {
        bail!("{} of the sweep's jobs failed:\n{}", failed.len(), failed.join("\n"));
    }
    Ok(())
}

/// Ends a job: prints its line (a run's with its place among the runs) and sets its state.
fn settle(
    job: &mut Job,
    outcome: Result<String>,
    ended: &mut usize,
    total: usize,
    bar: &indicatif::ProgressBar,
) {
    let prefix = match job.target {
        Target::Run(_) => {
            *ended += 1;
            bar.set_position(*ended as u64);
            format!("[{ended}/{total}] ")
        }
        Target::Stage(_) => String::new(),
    };
    job.state = match outcome {
        Ok(line) => {
            bar.suspend(|| println!("{prefix}{}: {line}", job.label));
            State::Succeeded
        }
        Err(e) => {
            let why = format!("{e:#}");
            bar.suspend(|| println!("{prefix}FAILED {}: {why}", job.label));
            State::Failed(why)
        }
    };
}

/// The jobs still to do, stages first: a stage is needed when a run still to do (or a needed RPRM
/// stage) lacks its output; a run waits for the stages it takes output from.
fn schedule(plan: &Plan) -> Vec<Job> {
    let todo: Vec<bool> = plan.runs.iter().map(|r| !r.finished()).collect();
    let lacks = |r: &Run, kind| !has_stage(&r.dir(), &r.config, kind);
    let mut needed = vec![false; plan.stages.len()];
    // RPRM stages first: a needed one may need its SFT stage.
    for (i, s) in plan.stages.iter().enumerate().filter(|(_, s)| s.kind == StageKind::Rprm) {
        needed[i] = !s.done() && s.users.iter().any(|&u| todo[u] && lacks(&plan.runs[u], StageKind::Rprm));
    }
    for (i, s) in plan.stages.iter().enumerate().filter(|(_, s)| s.kind == StageKind::Sft) {
        let for_runs = s.users.iter().any(|&u| todo[u] && lacks(&plan.runs[u], StageKind::Sft));
        let for_rprm =
            plan.stages.iter().enumerate().any(|(k, r)| {
                needed[k] && r.sft == Some(i) && !has_stage(&r.dir(), &r.config, StageKind::Sft)
            });
        needed[i] = !s.done() && (for_runs || for_rprm);
    }
    let mut jobs: Vec<Job> = Vec::new();
    let mut job_of_stage = vec![None; plan.stages.len()];
    for kind in [StageKind::Sft, StageKind::Rprm] {
        for (i, s) in plan.stages.iter().enumerate().filter(|(i, s)| s.kind == kind && needed[*i]) {
            let deps = s.sft.and_then(|k| job_of_stage[k]).into_iter().collect();
            job_of_stage[i] = Some(jobs.len());
            jobs.push(Job {
                target: Target::Stage(i),
                label: format!("shared {} s{} ({} runs)", kind.tag().to_uppercase(), s.seed, s.users.len()),
                deps,
                state: State::Waiting,
            });
        }
    }
    for (i, r) in plan.runs.iter().enumerate().filter(|(i, _)| todo[*i]) {
        let mut deps = Vec::new();
        for (stage, kind) in [(r.sft, StageKind::Sft), (r.rprm, StageKind::Rprm)] {
            if let Some(job) = stage.and_then(|s| job_of_stage[s]) {
                if lacks(r, kind) {
                    deps.push(job);
                }
            }
        }
        jobs.push(Job {
            target: Target::Run(i),
            label: format!("{} s{}", plan.arms[r.arm].name, r.seed),
            deps,
            state: State::Waiting,
        });
    }
    jobs
}

fn log_path(plan: &Plan, target: Target) -> PathBuf {
    match target {
        Target::Stage(s) => plan.stages[s].dir().join("log.txt"),
        Target::Run(r) => plan.runs[r].dir().join("log.txt"),
    }
}

/// Prepares the job's folder (links the shared stages it takes) and starts its first command.
fn start(
    plan: &Plan,
    exe: &Path,
    target: Target,
    cpus: Option<&[usize]>,
) -> Result<(Child, VecDeque<Vec<String>>)> {
    let mut commands: VecDeque<Vec<String>> = match target {
        Target::Stage(s) => {
            let stage = &plan.stages[s];
            let dir = stage.dir();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            // The key names what the folder holds; a folder of another key is never reused.
            let key_file = dir.join("stage_key.toml");
            match std::fs::read_to_string(&key_file) {
                Ok(k) if k != stage.key => bail!(
                    "{} holds a stage of another config than this sweep's ({}); remove the folder",
                    dir.display(),
                    key_file.display()
                ),
                Ok(_) => {}
                Err(_) => std::fs::write(&key_file, &stage.key)
                    .with_context(|| format!("writing {}", key_file.display()))?,
            }
            if let Some(sft) = stage.sft {
                link_stage(&plan.stages[sft].dir(), &dir, &stage.config, StageKind::Sft)?;
            }
            plan.stage_commands(stage).into()
        }
        Target::Run(r) => {
            let run = &plan.runs[r];
            let dir = run.dir();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for (stage, kind) in [(run.sft, StageKind::Sft), (run.rprm, StageKind::Rprm)] {
                if let Some(s) = stage {
                    link_stage(&plan.stages[s].dir(), &dir, &run.config, kind)?;
                }
            }
            VecDeque::from([plan.run_args(run)])
        }
    };
    let first = commands.pop_front().expect("every job has a command");
    Ok((spawn(exe, &first, &log_path(plan, target), cpus)?, commands))
}

/// A job's outcome line (or why it failed); a run's wall time goes into its `sweep.json`.
fn finish(plan: &Plan, target: Target, status: std::process::ExitStatus, wall: Duration) -> Result<String> {
    let log = log_path(plan, target);
    let last_line = || {
        std::fs::read_to_string(&log)
            .ok()
            .and_then(|t| t.lines().rev().find(|l| !l.trim().is_empty()).map(str::to_string))
            .unwrap_or_default()
    };
    match target {
        Target::Stage(s) => {
            let stage = &plan.stages[s];
            ensure!(
                status.success(),
                "{status} after {}; log {}: {}",
                duration(wall),
                log.display(),
                last_line()
            );
            ensure!(
                stage.done(),
                "exited 0 but left no output in {} (log {})",
                stage.dir().display(),
                log.display()
            );
            Ok(format!("done in {} -> {}", duration(wall), stage.dir().display()))
        }
        Target::Run(r) => {
            let run = &plan.runs[r];
            let dir = run.dir();
            let record = dir.join("sweep.json");
            let previous = read_wall(&dir).unwrap_or(0.0);
            let total = previous + wall.as_secs_f64();
            let meta = serde_json::json!({ "wall_s": total, "exit": status.code() });
            std::fs::write(&record, serde_json::to_string_pretty(&meta)?)
                .with_context(|| format!("writing {}", record.display()))?;
            ensure!(
                status.success(),
                "{status} after {}; log {}: {}",
                duration(wall),
                log.display(),
                last_line()
            );
            ensure!(run.finished(), "exited 0 without eval_after.json (log {})", log.display());
            let rec = curves::read_run(&dir)?;
            let rate = |h: Option<Held>| {
                h.map_or("-".into(), |h| {
                    format!(
                        "{:.1}% ({}/{})",
                        100.0 * h.successes as f64 / h.episodes as f64,
                        h.successes,
                        h.episodes
                    )
                })
            };
            Ok(format!(
                "held-out {} -> {} | {}",
                rate(rec.before),
                rate(rec.after),
                duration(Duration::from_secs_f64(total))
            ))
        }
    }
}

/// The seconds the sweep waited on a run (its attempts that ended while the sweep watched).
fn read_wall(dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join("sweep.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["wall_s"].as_f64()
}

fn duration(d: Duration) -> String {
    let s = d.as_secs_f64().round() as u64;
    match s {
        s if s >= 3600 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        s if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{s}s"),
    }
}

/// Held-out success of an arm's finished runs.
#[derive(Clone, Debug, PartialEq)]
pub struct PooledRate {
    /// Mean over seeds of each seed's success rate.
    pub mean: f64,
    /// Successes and episodes summed over seeds, and their Wilson 95% interval.
    pub successes: u64,
    pub episodes: u64,
    pub low: f64,
    pub high: f64,
}

impl PooledRate {
    fn from_runs(held: &[Held]) -> Option<Self> {
        let (total, _, low, high) = curves::pooled(held.iter().copied())?;
        let rates: Vec<f64> = held.iter().map(|h| h.successes as f64 / h.episodes as f64).collect();
        let mean = rates.iter().sum::<f64>() / rates.len() as f64;
        Some(Self { mean, successes: total.successes, episodes: total.episodes, low, high })
    }

    fn cell(&self) -> String {
        format!(
            "{:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * self.mean,
            100.0 * self.low,
            100.0 * self.high,
            self.successes,
            self.episodes
        )
    }
}

/// One arm's row of the report; everything in it is over the arm's finished runs.
#[derive(Debug)]
pub struct ArmSummary {
    pub arm: String,
    pub overrides: Vec<String>,
    pub seeds: usize,
    /// Runs with eval_after.json.
    pub done: usize,
    pub before: Option<PooledRate>,
    pub after: Option<PooledRate>,
    /// Env steps at the end of the first window whose rollout success (pooled over seeds)
    /// reaches the threshold.
    pub steps_to_threshold: Option<f64>,
    /// Mean over the finished runs that have it (`sweep.json`).
    pub wall_s: Option<f64>,
    pub curve: Curve,
}

/// Aggregates an arm's run folders: only finished runs (eval_after.json) count, so before and
/// after, the curve and the threshold all describe the same runs.
pub fn summarize_arm(arm: &Arm, runs: &[PathBuf], opts: &ReportOptions) -> Result<ArmSummary> {
    let finished: Vec<&PathBuf> = runs.iter().filter(|d| d.join("eval_after.json").is_file()).collect();
    let records: Vec<RunRecord> = finished.iter().map(|d| curves::read_run(d)).collect::<Result<_>>()?;
    let pick = |f: fn(&RunRecord) -> Option<Held>| -> Vec<Held> { records.iter().filter_map(f).collect() };
    let curve = curves::pool(&arm.name, &records, opts.window);
    let walls: Vec<f64> = finished.iter().filter_map(|d| read_wall(d)).collect();
    Ok(ArmSummary {
        arm: arm.name.clone(),
        overrides: arm.overrides.clone(),
        seeds: runs.len(),
        done: finished.len(),
        before: PooledRate::from_runs(&pick(|r| r.before)),
        after: PooledRate::from_runs(&pick(|r| r.after)),
        steps_to_threshold: curve.first_reaching(opts.threshold),
        wall_s: (!walls.is_empty()).then(|| walls.iter().sum::<f64>() / walls.len() as f64),
        curve,
    })
}

/// `<sweep>/summary.csv`, `summary.md` and `success.png` (when a finished run has something to
/// plot), from the runs finished so far.
pub fn write_report(plan: &Plan, opts: &ReportOptions) -> Result<Vec<ArmSummary>> {
    let summaries: Vec<ArmSummary> = plan
        .arms
        .iter()
        .enumerate()
        .map(|(a, arm)| {
            let dirs: Vec<PathBuf> = plan.runs_of(a).map(Run::dir).collect();
            summarize_arm(arm, &dirs, opts).with_context(|| format!("arm {:?}", arm.name))
        })
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(&plan.dir).with_context(|| format!("creating {}", plan.dir.display()))?;
    let csv_path = plan.dir.join("summary.csv");
    std::fs::write(&csv_path, summary_csv(&summaries, opts))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let png = plan.dir.join("success.png");
    let plotted: Vec<Curve> = summaries
        .iter()
        .map(|s| Curve {
            label: format!("{} ({} seed{})", s.arm, s.done, if s.done == 1 { "" } else { "s" }),
            points: s.curve.points.clone(),
            held_out: s.curve.held_out.clone(),
        })
        .collect();
    let figure = if plotted.iter().any(|c| !c.points.is_empty() || !c.held_out.is_empty()) {
        let title = format!("sweep {}: success vs env steps, seeds pooled (shaded: Wilson 95%)", plan.name);
        curves::plot_curves(&plotted, opts.window, &title, &png)?;
        true
    } else {
        // A stale figure would contradict the table.
        let _ = std::fs::remove_file(&png);
        false
    };
    let md_path = plan.dir.join("summary.md");
    std::fs::write(&md_path, summary_md(plan, &summaries, opts, figure))
        .with_context(|| format!("writing {}", md_path.display()))?;
    Ok(summaries)
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn summary_csv(summaries: &[ArmSummary], opts: &ReportOptions) -> String {
    let mut out = String::from(
        "arm,seeds,seeds_done,before_mean,before_low,before_high,before_successes,before_episodes,\
         after_mean,after_low,after_high,after_successes,after_episodes,threshold,env_steps_to_threshold,\
         wall_s_mean,overrides\n",
    );
    let rate = |r: &Option<PooledRate>| match r {
        Some(r) => format!("{:.4},{:.4},{:.4},{},{}", r.mean, r.low, r.high, r.successes, r.episodes),
        None => ",,,,".into(),
    };
    for s in summaries {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{}",
            csv_field(&s.arm),
            s.seeds,
            s.done,
            rate(&s.before),
            rate(&s.after),
            opts.threshold,
            s.steps_to_threshold.map_or(String::new(), |x| format!("{x:.0}")),
            s.wall_s.map_or(String::new(), |w| format!("{w:.0}")),
            csv_field(&s.overrides.join(" ")),
        );
    }
    out
}

/// The report's table (markdown), also printed at the end of a sweep.
pub fn summary_table(summaries: &[ArmSummary], opts: &ReportOptions) -> String {
    let mut out = format!(
        "| arm | seeds done | held-out before RL | held-out after RL | env steps to {:.0}% | wall / run |\n\
         |---|---|---|---|---|---|\n",
        100.0 * opts.threshold
    );
    let cell = |r: &Option<PooledRate>| r.as_ref().map_or("-".into(), PooledRate::cell);
    for s in summaries {
        let _ = writeln!(
            out,
            "| {} | {}/{} | {} | {} | {} | {} |",
            s.arm,
            s.done,
            s.seeds,
            cell(&s.before),
            cell(&s.after),
            s.steps_to_threshold.map_or("-".into(), plot::compact_number),
            s.wall_s.map_or("-".into(), |w| duration(Duration::from_secs_f64(w))),
        );
    }
    out
}

fn summary_md(plan: &Plan, summaries: &[ArmSummary], opts: &ReportOptions, figure: bool) -> String {
    let code = |v: &[String]| {
        if v.is_empty() {
            "(none)".to_string()
        } else {
            v.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", ")
        }
    };
    let mut out = format!("# Sweep `{}`\n\n", plan.name);
    let _ = writeln!(
        out,
        "Sweep file `{}`; base config {}; seeds {:?}; every arm: {}{}.\n",
        plan.file.display(),
        plan.base.as_ref().map_or("the built-in defaults".into(), |b| format!("`{}`", b.display())),
        plan.seeds,
        code(&plan.set),
        if plan.extra.is_empty() { String::new() } else { format!("; command line: {}", code(&plan.extra)) },
    );
    out += &summary_table(summaries, opts);
    let _ = writeln!(
        out,
        "\nEvery column is over an arm's finished runs (`eval_after.json` present). Held-out success: \
         the mean over seeds, with the Wilson 95% interval of the episodes pooled over seeds \
         (successes/episodes). Env steps to {:.0}%: the end of the first window of {} PPO iterations whose \
         rollout success, pooled over seeds, reaches it (\"-\": never). Wall / run: the mean time the \
         sweep waited on a run (shared stages not included; attempts cut short by killing the sweep \
         not counted).\n",
        100.0 * opts.threshold,
        opts.window
    );
    out += "## Arms\n\n";
    for s in summaries {
        let _ = writeln!(out, "- `{}`: {}", s.arm, code(&s.overrides));
    }
    if !plan.stages.is_empty() {
        out += "\n## Shared stages\n\n";
        for s in &plan.stages {
            let users: Vec<String> = s
                .users
                .iter()
                .map(|&u| format!("{}-s{}", plan.arms[plan.runs[u].arm].name, plan.runs[u].seed))
                .collect();
            let _ = writeln!(
                out,
                "- {} s{}: `{}` ({}), linked into {}",
                s.kind.tag().to_uppercase(),
                s.seed,
                s.dir().display(),
                if s.done() { "done" } else { "not done" },
                users.join(", ")
            );
        }
    }
    if figure {
        out += "\n![success vs env steps per arm, seeds pooled](success.png)\n";
    }
    out
}

/// Resolves every arm's `tasks` (needs the Python environment package, so not part of
/// [`Plan::load`]): an unknown task fails before anything runs.
pub fn check_tasks(plan: &Plan) -> Result<()> {
    let mut seen = std::collections::HashSet::new();
    for r in &plan.runs {
        if seen.insert(r.config.tasks.clone()) {
            rollout::tasks::resolve(&r.config.tasks).with_context(|| {
                format!("{}: arm {:?}: tasks", plan.file.display(), plan.arms[r.arm].name)
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use reward_model::shaping::Kind;
    use trainer::rl::curriculum::Rule;

    use super::*;

    /// A sweep file in a temp dir whose runs go to that dir.
    fn sweep_file(dir: &Path, body: &str) -> PathBuf {
        let path = dir.join("sweep.toml");
        let runs = format!("runs_dir={:?}", dir.join("runs").to_str().unwrap());
        let text = body.replace("RUNS_DIR", &format!("{runs:?}"));
        std::fs::write(&path, text).unwrap();
        path
    }

    fn err(dir: &Path, body: &str) -> String {
        format!("{:#}", Plan::load(&sweep_file(dir, body), &[]).unwrap_err())
    }

    #[test]
    fn a_grid_expands_in_file_order_with_names_from_values() {
        let dir = tempfile::tempdir().unwrap();
        let file = sweep_file(
            dir.path(),
            r#"
name = "rc"
seeds = [0, 1]
set = ["ppo.iterations=3", RUNS_DIR]
[grid]
"reward.kind" = ['"sparse"', '"rprm_potential"']
"curriculum.rule" = ['"uniform"', '"failure_weighted"', '"target50"']
"ppo.group_size" = [4, 8]
"#,
        );
        let plan = Plan::load(&file, &["eval.episodes_per_task=7".into()]).unwrap();
        let names: Vec<&str> = plan.arms.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(names.len(), 12);
        assert_eq!(
            &names[..4],
            [
                "sparse-uniform-4",
                "sparse-uniform-8",
                "sparse-failure_weighted-4",
                "sparse-failure_weighted-8"
            ]
        );
        assert_eq!(names[11], "rprm_potential-target50-8");
        assert_eq!(
            plan.arms[1].overrides,
            ["reward.kind=\"sparse\"", "curriculum.rule=\"uniform\"", "ppo.group_size=8"]
        );
        // Seed-major: every arm of seed 0, then of seed 1.
        assert_eq!(plan.runs.len(), 24);
        let r = &plan.runs[13];
        assert_eq!((plan.arms[r.arm].name.as_str(), r.seed), ("sparse-uniform-8", 1));
        let c = &r.config;
        assert_eq!((c.reward.kind, c.curriculum.rule), (Kind::Sparse, Rule::Uniform));
        assert_eq!((c.ppo.group_size, c.ppo.iterations, c.eval.episodes_per_task, c.seed), (8, 3, 7, 1));
        assert_eq!(c.run_name, "sweeps/rc/sparse-uniform-8-s1");
        assert_eq!(r.dir(), dir.path().join("runs/sweeps/rc/sparse-uniform-8-s1"));
        assert_eq!(plan.dir, dir.path().join("runs/sweeps/rc"));
        // The arm's value beats the sweep's `set`, the command line beats both.
        let plan = Plan::load(&file, &["ppo.group_size=2".into()]).unwrap();
        assert!(plan.runs.iter().all(|r| r.config.ppo.group_size == 2));
    }

    #[test]
    fn a_list_of_arms_and_malformed_files() {
        let dir = tempfile::tempdir().unwrap();
        let plan = Plan::load(
            &sweep_file(
                dir.path(),
                r#"
name = "list"
seeds = [3]
set = [RUNS_DIR]
[[arms]]
name = "fast"
set = ["ppo.actor_lr=1e-3", "curriculum.rule=uniform"]
[[arms]]
name = "default"
"#,
            ),
            &[],
        )
        .unwrap();
        assert_eq!(plan.arms.len(), 2);
        let fast = &plan.runs[0].config;
        assert_eq!((fast.ppo.actor_lr, fast.curriculum.rule, fast.seed), (1e-3, Rule::Uniform, 3));
        assert_eq!(plan.runs[1].config.ppo.actor_lr, TrainConfig::load(None, &[]).unwrap().ppo.actor_lr);

        let head = "name = \"x\"\nseeds = [0]\nset = [RUNS_DIR]\n";
        let both = format!("{head}[grid]\n\"ppo.epochs\" = [1]\n[[arms]]\nname = \"a\"\n");
        assert!(err(dir.path(), &both).contains("not both"));
        assert!(err(dir.path(), head).contains("no arms"));
        let twice = format!("{head}[[arms]]\nname = \"a\"\n[[arms]]\nname = \"a\"\n");
        assert!(err(dir.path(), &twice).contains("two arms are named \"a\""));
        let slash = format!("{head}[[arms]]\nname = \"a/b\"\n");
        assert!(err(dir.path(), &slash).contains("\"a/b\""));
        let collide = format!("{head}[grid]\n\"tasks\" = ['\"a b\"', '\"a_b\"']\n");
        assert!(err(dir.path(), &collide).contains("a_b"));
        let unknown = format!("{head}parallell = 2\n[[arms]]\nname = \"a\"\n");
        let e = err(dir.path(), &unknown);
        assert!(e.contains("parallell") && e.contains("sweep.toml"), "{e}");
        let table = format!("{head}[grid]\nreward.kind = ['\"sparse\"']\n");
        assert!(err(dir.path(), &table).contains("quote dotted field names"));
        let seeded = format!("{head}[[arms]]\nname = \"a\"\nset = [\"seed=4\"]\n");
        let e = err(dir.path(), &seeded);
        assert!(e.contains("arm \"a\"") && e.contains("`seed` is set by the sweep"), "{e}");
        let repeated = "name = \"x\"\nseeds = [0, 0]\n[[arms]]\nname = \"a\"\n";
        assert!(err(dir.path(), repeated).contains("repeat a seed"));
        let missing = "name = \"x\"\nbase = \"no/such.toml\"\nseeds = [0]\n[[arms]]\nname = \"a\"\n";
        assert!(err(dir.path(), missing).contains("no/such.toml"));
    }

    #[test]
    fn a_bad_field_fails_up_front_naming_the_arm_and_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let head = "name = \"x\"\nseeds = [0]\nset = [RUNS_DIR]\n";
        let e = err(dir.path(), &format!("{head}[grid]\n\"ppo.iteratons\" = [2, 3]\n"));
        assert!(e.contains("arm \"2\"") && e.contains("iteratons") && e.contains("sweep.toml"), "{e}");
        let e = err(
            dir.path(),
            &format!("{head}[[arms]]\nname = \"good\"\n[[arms]]\nname = \"typo\"\nset = [\"curriculum.rule=\\\"target5\\\"\"]\n"),
        );
        assert!(e.contains("arm \"typo\"") && e.contains("target5"), "{e}");
        let e = err(dir.path(), &format!("{head}[grid]\n\"reward.kind\" = ['\"dense\"']\n"));
        assert!(e.contains("arm \"dense\"") && e.contains("reward.kind"), "{e}");
        // The sweep's `set` is checked per arm too, and the message names the field.
        let e =
            err(dir.path(), "name = \"x\"\nseeds = [0]\nset = [\"env.num_env=2\"]\n[[arms]]\nname = \"a\"\n");
        assert!(e.contains("arm \"a\"") && e.contains("num_env"), "{e}");
    }

    #[test]
    fn runs_with_equal_stage_inputs_share_one_stage() {
        let dir = tempfile::tempdir().unwrap();
        let plan = Plan::load(
            &sweep_file(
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
"#,
            ),
            &[],
        )
        .unwrap();
        let kinds: Vec<(StageKind, u64, usize)> =
            plan.stages.iter().map(|s| (s.kind, s.seed, s.users.len())).collect();
        // Per seed: one SFT of the five arms with the default SFT (short-sft has its own, alone),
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

    #[test]
    fn a_run_folder_of_another_config_is_refused_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let body = "name = \"d\"\nseeds = [0]\nset = [RUNS_DIR, \"ppo.iterations=8\"]\n[[arms]]\nname = \"a\"\n[[arms]]\nname = \"b\"\n";
        let plan = Plan::load(&sweep_file(dir.path(), body), &[]).unwrap();
        plan.check_unchanged().unwrap();
        // As the pipeline writes it when a run starts.
        for r in &plan.runs {
            write(r.dir().join("config.toml"), &toml::to_string_pretty(&r.config).unwrap());
        }
        plan.check_unchanged().unwrap();
        let plan =
            Plan::load(&sweep_file(dir.path(), &body.replace("=8", "=10")), &["eval.seed=5".into()]).unwrap();
        let e = format!("{:#}", plan.check_unchanged().unwrap_err());
        assert!(e.contains("d/a-s0: ") && e.contains("d/b-s0: "), "{e}");
        assert!(e.contains("ppo.iterations: 8 -> 10") && e.contains("eval.seed: 1000000000000 -> 5"), "{e}");
        assert!(
            plan.describe("vla-rl").contains("ran with another config (eval.seed"),
            "{}",
            plan.describe("vla-rl")
        );
    }

    #[test]
    fn cores_are_split_among_slots() {
        assert_eq!(split_cpus(&[0, 1, 2, 3], 2), [vec![0, 1], vec![2, 3]]);
        assert_eq!(split_cpus(&[0, 1, 2], 2), [vec![0], vec![1, 2]]);
        assert_eq!(split_cpus(&[4, 5], 1), [vec![4, 5]]);
        assert_eq!(split_cpus(&[0, 1], 3), [vec![0], vec![1], vec![0]]);
    }

    fn write(path: PathBuf, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    fn eval(successes: u64, episodes: u64) -> String {
        format!(
            r#"{{"tasks":{{}},"overall":{{"episodes":{episodes},"successes":{successes},"rate":0.0,"low":0.0,"high":1.0}}}}"#
        )
    }

    fn metrics(lines: &[(u64, u64, u64)]) -> String {
        lines
            .iter()
            .enumerate()
            .map(|(i, (steps, episodes, successes))| {
                format!(
                    "{{\"iteration\":{},\"env_steps\":{steps},\"episodes\":{episodes},\"success_rate\":{}}}\n",
                    i + 1,
                    *successes as f64 / *episodes as f64
                )
            })
            .collect()
    }

    #[test]
    fn the_report_pools_finished_seeds() {
        let dir = tempfile::tempdir().unwrap();
        let plan = Plan::load(
            &sweep_file(
                dir.path(),
                "name = \"rep\"\nseeds = [0, 1]\nset = [RUNS_DIR]\n[grid]\n\"curriculum.rule\" = ['\"uniform\"', '\"target50\"']\n",
            ),
            &[],
        )
        .unwrap();
        let run = |arm: &str, seed: u64| plan.dir.join(format!("{arm}-s{seed}"));
        // uniform: both seeds finished. Windows of 2: (1+3)/(10+10) + (2+2)/(8+12) = 8/40 first,
        // then (5)/(10) + (9)/(10) = 14/20.
        write(run("uniform", 0).join("metrics.jsonl"), &metrics(&[(100, 10, 1), (200, 10, 3), (300, 10, 5)]));
        write(run("uniform", 1).join("metrics.jsonl"), &metrics(&[(100, 8, 2), (200, 12, 2), (300, 10, 9)]));
        write(run("uniform", 0).join("eval_before.json"), &eval(2, 20));
        write(run("uniform", 1).join("eval_before.json"), &eval(6, 20));
        write(run("uniform", 0).join("eval_after.json"), &eval(10, 20));
        write(run("uniform", 1).join("eval_after.json"), &eval(15, 20));
        write(run("uniform", 0).join("sweep.json"), "{\"wall_s\": 100.0}");
        write(run("uniform", 1).join("sweep.json"), "{\"wall_s\": 300.0}");
        // target50: seed 1 still running (no eval_after): left out of everything.
        write(run("target50", 0).join("metrics.jsonl"), &metrics(&[(100, 10, 0), (200, 10, 1)]));
        write(run("target50", 0).join("eval_before.json"), &eval(4, 20));
        write(run("target50", 0).join("eval_after.json"), &eval(4, 20));
        write(run("target50", 1).join("metrics.jsonl"), &metrics(&[(100, 10, 10), (200, 10, 10)]));
        write(run("target50", 1).join("eval_before.json"), &eval(20, 20));

        let opts = ReportOptions { threshold: 0.3, window: 2 };
        let s = write_report(&plan, &opts).unwrap();
        assert_eq!((s[0].arm.as_str(), s[0].seeds, s[0].done), ("uniform", 2, 2));
        let after = s[0].after.as_ref().unwrap();
        assert_eq!((after.successes, after.episodes), (25, 40));
        assert!((after.mean - 0.625).abs() < 1e-12);
        assert_eq!((after.low, after.high), trainer::stats::wilson_interval(25, 40, 1.959964));
        let before = s[0].before.as_ref().unwrap();
        assert_eq!((before.successes, before.episodes, before.mean), (8, 40, 0.2));
        assert_eq!(s[0].curve.points.len(), 2);
        assert_eq!(s[0].curve.points[0].1, 8.0 / 40.0);
        // 20% in the first window, 70% in the second (ending at 300 env steps).
        assert_eq!(s[0].steps_to_threshold, Some(300.0));
        assert_eq!(s[0].wall_s, Some(200.0));
        assert_eq!((s[1].done, s[1].steps_to_threshold, s[1].wall_s), (1, None, None));
        assert_eq!(s[1].before.as_ref().unwrap().successes, 4, "the unfinished seed's 20/20 is not counted");

        let csv = std::fs::read_to_string(plan.dir.join("summary.csv")).unwrap();
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 3, "{csv}");
        assert!(
            rows[1].starts_with("uniform,2,2,0.2000,") && rows[1].contains(",25,40,0.3,300,200,"),
            "{csv}"
        );
        assert!(rows[2].starts_with("target50,2,1,") && rows[2].contains(",0.3,,,"), "{csv}");
        let md = std::fs::read_to_string(plan.dir.join("summary.md")).unwrap();
        assert!(md.contains("| uniform | 2/2 | 20.0% [") && md.contains("(25/40) | 300 | 3m20s |"), "{md}");
        assert!(md.contains("| target50 | 1/2 |") && md.contains("success.png"), "{md}");
        assert!(plan.dir.join("success.png").is_file());
        // A lower threshold is reached in the first window.
        let s = write_report(&plan, &ReportOptions { threshold: 0.2, window: 2 }).unwrap();
        assert_eq!(s[0].steps_to_threshold, Some(200.0));
    }

    /// Stands in for `vla-rl`: does what each subcommand leaves in its run folder, fails for arms
    /// named `bad*`, and logs its calls to `<run>/calls`.
    const FAKE_VLA_RL: &str = r#"#!/bin/sh
runs=runs; name=
for a in "$@"; do
  case "$a" in
    runs_dir=*) runs=$(printf %s "${a#runs_dir=}" | tr -d '"');;
    run_name=*) name=$(printf %s "${a#run_name=}" | tr -d '"');;
  esac
done
d="$runs/$name"
case "$1" in rprm) echo "$1 $2";; *) echo "$1";; esac >> "$d/calls"
case "$1" in
  sft) mkdir -p "$d/demos" "$d/sft" && echo '{}' > "$d/demos/index.json" && echo '{}' > "$d/sft/config.json";;
  rprm)
    test -f "$d/sft/config.json" || { echo "no sft in $d" >&2; exit 5; }
    case "$2" in
      collect) mkdir -p "$d/rprm/rollouts" && echo '{}' > "$d/rprm/rollouts/index.json";;
      train) mkdir -p "$d/rprm/model" && echo '{}' > "$d/rprm/model/rprm.json";;
    esac;;
  train)
    case "$name" in */bad*) echo "boom: the run broke" >&2; exit 3;; esac
    test -f "$d/sft/config.json" -a -f "$d/rprm/model/rprm.json" || { echo "stages not linked" >&2; exit 4; }
    printf '{"iteration":1,"env_steps":74,"episodes":4,"success_rate":0.5}\n' > "$d/metrics.jsonl"
    echo '{"tasks":{},"overall":{"episodes":10,"successes":2,"rate":0.2,"low":0,"high":1}}' > "$d/eval_before.json"
    echo '{"tasks":{},"overall":{"episodes":10,"successes":6,"rate":0.6,"low":0,"high":1}}' > "$d/eval_after.json";;
esac
"#;

    #[test]
    fn a_failed_run_does_not_stop_the_others_and_a_rerun_skips_finished_runs() {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let dir = tempfile::tempdir().unwrap();
        let exe = dir.path().join("fake-vla-rl");
        std::fs::write(&exe, FAKE_VLA_RL).unwrap();
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
        let file = sweep_file(
            dir.path(),
            r#"
name = "fake"
seeds = [0]
set = [RUNS_DIR, "reward.kind=rprm_potential"]
[[arms]]
name = "uniform"
set = ["curriculum.rule=uniform"]
[[arms]]
name = "bad"
[[arms]]
name = "target50"
"#,
        );
        let plan = Plan::load(&file, &[]).unwrap();
        assert_eq!(plan.stages.len(), 2);
        assert!(
            plan.describe("vla-rl").contains("uniform s0 ->") && plan.describe("vla-rl").contains(": to run")
        );
        let opts = RunOptions { parallel: 2, report: ReportOptions::default() };
        let e = format!("{:#}", run(&plan, &exe, &opts).unwrap_err());
        assert!(
            e.contains("1 of the sweep's jobs failed") && e.contains("bad s0") && e.contains("boom"),
            "{e}"
        );
        let calls = |d: PathBuf| std::fs::read_to_string(d.join("calls")).unwrap_or_default();
        let (sft, rprm) = (plan.stages[0].dir(), plan.stages[1].dir());
        assert_eq!(calls(sft.clone()), "sft\n");
        assert_eq!(calls(rprm.clone()), "rprm collect\nrprm train\n");
        let uniform = plan.dir.join("uniform-s0");
        assert!(
            uniform.join("eval_after.json").is_file()
                && plan.dir.join("target50-s0/eval_after.json").is_file()
        );
        let inode = |p: PathBuf| std::fs::metadata(p).unwrap().ino();
        assert_eq!(inode(uniform.join("sft/config.json")), inode(sft.join("sft/config.json")), "hard-linked");
        assert_eq!(inode(uniform.join("rprm/model/rprm.json")), inode(rprm.join("rprm/model/rprm.json")));
        assert!(std::fs::read_to_string(uniform.join("log.txt")).unwrap().contains("=== "));
        assert!(read_wall(&uniform).is_some());
        let csv = std::fs::read_to_string(plan.dir.join("summary.csv")).unwrap();
        assert!(csv.contains("\nbad,1,0,") && csv.contains("\nuniform,1,1,0.2000,"), "{csv}");

        // The rerun retries only the failed run; finished runs and done stages are not touched.
        let plan = Plan::load(&file, &[]).unwrap();
        assert!(
            plan.describe("vla-rl").contains("uniform s0 ->")
                && plan.describe("vla-rl").contains("finished (skipped)")
        );
        assert!(run(&plan, &exe, &RunOptions { parallel: 1, ..opts }).is_err());
        assert_eq!(calls(uniform), "train\n");
        assert_eq!(calls(sft), "sft\n");
        assert_eq!(calls(rprm), "rprm collect\nrprm train\n");
        assert_eq!(calls(plan.dir.join("bad-s0")), "train\ntrain\n");
    }
}
