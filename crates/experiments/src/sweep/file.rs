//! The sweep file (`configs/sweeps/*.toml`): its fields, read and checked as far as the file
//! alone allows, and its arms, expanded from a `[grid]` or taken from a list of `[[arms]]`.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;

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
    /// Reads and parses a sweep file, and checks what needs nothing but the file: the name, the
    /// seeds (at least one, none twice), `parallel` and the overrides in `set`. The arms are
    /// checked by [`SweepFile::arms`], the configs they give by the plan.
    pub fn read(file: &Path) -> Result<SweepFile> {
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
        Ok(spec)
    }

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
pub(super) fn check_override(o: &str) -> Result<()> {
    let (key, _) = o.split_once('=').with_context(|| format!("{o:?}: expected section.field=value"))?;
    match key.trim() {
        "seed" => bail!("{o:?}: `seed` is set by the sweep (its `seeds`)"),
        "run_name" => bail!("{o:?}: `run_name` is set by the sweep (sweeps/<name>/<arm>-s<seed>)"),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use reward_model::shaping::Kind;
    use trainer::config::TrainConfig;
    use trainer::rl::curriculum::Rule;

    use super::super::fixtures::{err, plan, sweep_file};
    use super::super::Plan;

    #[test]
    fn a_list_of_arms_and_malformed_files() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(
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
        );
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
}
