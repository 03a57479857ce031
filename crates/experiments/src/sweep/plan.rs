//! A sweep file planned into runs: every run's config resolved and validated up front, the
//! stages they share, the command of each run and stage, and the plan as `--dry-run` prints it.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use trainer::config::TrainConfig;

use super::file::{check_override, Arm, SweepFile};
use super::stage::{share_stages, Stage, StageKind};
use super::SWEEPS_DIR;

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
        finished(&self.dir())
    }

    /// The shared stages it takes output from, (index into [`Plan::stages`], kind), SFT first.
    pub(super) fn shared_stages(&self) -> impl Iterator<Item = (usize, StageKind)> {
        [(self.sft, StageKind::Sft), (self.rprm, StageKind::Rprm)]
            .into_iter()
            .filter_map(|(stage, kind)| Some((stage?, kind)))
    }
}

/// Whether the run folder `dir` holds a finished run (its `eval_after.json`, the pipeline's last
/// output).
pub(super) fn finished(dir: &Path) -> bool {
    dir.join("eval_after.json").is_file()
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
        let spec = SweepFile::read(file)?;
        let at = || format!("sweep file {}", file.display());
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

    pub(super) fn run_args(&self, r: &Run) -> Vec<String> {
        let mut args = self.args(&["train"], &r.common, &r.config);
        args.push("--resume".into());
        args
    }

    /// The commands a stage still needs (an RPRM stage whose episodes are recorded only trains).
    pub(super) fn stage_commands(&self, s: &Stage) -> Vec<Vec<String>> {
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

pub(super) fn resolve(
    base: Option<&Path>,
    common: &[String],
    run_name: &str,
    seed: u64,
) -> Result<TrainConfig> {
    let overrides: Vec<String> = common.iter().cloned().chain(identity(run_name, seed)).collect();
    TrainConfig::load(base, &overrides)
}

/// Quotes what a shell would split or expand, for commands printed to be pasted.
pub(super) fn shell_join(args: &[String]) -> String {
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
    use super::super::fixtures::{err, plan, sweep_file, write};
    use super::*;

    /// The sweep files the repository ships resolve: every arm's config, stages and names.
    #[test]
    fn the_shipped_sweep_files_plan() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/sweeps");
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        assert!(files.len() >= 2, "{files:?}");
        for f in &files {
            let plan = Plan::load(f, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
            assert!(!plan.runs.is_empty(), "{}", f.display());
        }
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
    fn a_run_folder_of_another_config_is_refused_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let body = "name = \"d\"\nseeds = [0]\nset = [RUNS_DIR, \"ppo.iterations=8\"]\n[[arms]]\nname = \"a\"\n[[arms]]\nname = \"b\"\n";
        let plan = plan(dir.path(), body);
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
}
