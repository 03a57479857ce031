//! Success per task and per suite, with Wilson 95% intervals: on held-out random init states,
//! or for LIBERO tasks under an OpenVLA protocol on the benchmark's own init states, in order, as
//! OpenVLA's `run_libero_eval.py` (envs/README.md, "Evaluation protocol").

use std::collections::BTreeMap;
use std::collections::VecDeque;

use anyhow::Result;
use dist::checksum::hash_bytes;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout::{LiberoProtocol, ResetSpec, VecEnv};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::actors::{Actor, Draws};
use crate::progress::progress;
use crate::run::record::EpisodeRecorder;
use crate::stats::wilson_interval;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    pub episodes: u64,
    pub successes: u64,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EvalReport {
    pub tasks: BTreeMap<String, TaskResult>,
    /// The tasks of each suite pooled (suite = the task name's part before `/`).
    pub suites: BTreeMap<String, TaskResult>,
    pub overall: TaskResult,
    /// Episodes cut by an env fault (a worker crashed or hung) and run again from the same init
    /// state, and those cut twice, which count in no rate: a fault is not the policy's failure.
    pub rerun: u64,
    pub lost: u64,
    /// One strip of frames of the first episode, uint8 [steps, H, W, 3] flattened.
    #[serde(skip)]
    pub frames: Vec<Vec<u8>>,
}

/// Which of the held-out episodes a process runs, with several ranks: episode i of the whole
/// list (every task's episodes in task order) when i mod `ranks` = `rank`. Counts summed over
/// the ranks are the single process's (`EvalReport::merge`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub rank: usize,
    pub ranks: usize,
}

impl Shard {
    /// One process runs every episode.
    pub const ALL: Shard = Shard { rank: 0, ranks: 1 };
}

impl EvalReport {
    /// The report of the union of the shards' episodes (their counts summed), with the first
    /// part's frames (rank 0 runs episode 0, the one a single process films).
    pub fn merge(parts: Vec<EvalReport>) -> EvalReport {
        let mut counts: BTreeMap<String, (u64, u64)> = BTreeMap::new();
        let (mut rerun, mut lost) = (0, 0);
        let mut frames = None;
        for part in parts {
            for (task, r) in part.tasks {
                let c = counts.entry(task).or_default();
                c.0 += r.successes;
                c.1 += r.episodes;
            }
            rerun += part.rerun;
            lost += part.lost;
            frames.get_or_insert(part.frames);
        }
        EvalReport { rerun, lost, frames: frames.unwrap_or_default(), ..summarize(&counts) }
    }
}

fn result(successes: u64, episodes: u64) -> TaskResult {
    let (low, high) = wilson_interval(successes, episodes, 1.959964);
    TaskResult { episodes, successes, rate: successes as f64 / episodes.max(1) as f64, low, high }
}

/// The init states of a LIBERO task: its benchmark's 50 (`vla_rl_envs.libero`).
pub const LIBERO_INIT_STATES: usize = 50;

/// Whether `task` is a real-LIBERO task (as `vla_rl_envs` tells them apart).
pub fn is_libero(task: &str) -> bool {
    task.starts_with("libero")
}

/// The episodes of an evaluation, task by task. Built-in tasks (and LIBERO with the `native`
/// protocol): `episodes_per_task` episodes, episode e from the random init state of seed
/// `seed + e`; training only ever sees the fixed init states, so these are held out, and unlike a
/// handful of fixed held-out states (which a greedy policy in a deterministic simulator would
/// replay identically) every episode is an independent draw, as the Wilson interval assumes.
/// LIBERO tasks under an OpenVLA protocol: OpenVLA's episodes, episode e from the benchmark's
/// init state e (`initial_states[episode_idx]`), e < min(`episodes_per_task`, 50); their seed
/// `seed + e` only numbers them.
pub fn episode_plan(
    tasks: &[String],
    episodes_per_task: usize,
    seed: u64,
    protocol: LiberoProtocol,
) -> Vec<ResetSpec> {
    let mut plan = Vec::new();
    for task in tasks {
        let benchmark = protocol.is_openvla() && is_libero(task);
        let n = if benchmark { episodes_per_task.min(LIBERO_INIT_STATES) } else { episodes_per_task };
        for e in 0..n {
            let init_state = benchmark.then_some(e as u32);
            plan.push(ResetSpec { task: task.clone(), init_state, seed: seed + e as u64 });
        }
    }
    plan
}

/// The episodes of `plan` that `shard` runs: episode i when i mod ranks = rank.
fn shard_of(plan: &[ResetSpec], shard: Shard) -> Vec<ResetSpec> {
    plan.iter().enumerate().filter(|(i, _)| i % shard.ranks == shard.rank).map(|(_, s)| s.clone()).collect()
}

/// What [`episode_plan`] does differently for the LIBERO tasks among `tasks`, for the log line.
pub fn protocol_note(tasks: &[String], protocol: LiberoProtocol) -> String {
    if !tasks.iter().any(|t| is_libero(t)) {
        return String::new();
    }
    if protocol.is_openvla() {
        format!(
            "; LIBERO tasks: protocol {}, the benchmark's init states in order (at most {LIBERO_INIT_STATES})",
            protocol.as_str()
        )
    } else {
        format!("; LIBERO tasks: protocol {}", protocol.as_str())
    }
}

/// How an evaluation draws its actions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampling {
    /// 0: greedy; > 0: sampled at this temperature.
    pub temperature: f64,
    /// Mixed into every episode's random stream ([`episode_stream`]): the held-out evaluations
    /// use 0, so an episode gets the same draws whichever policy runs it (the same episodes,
    /// the same noise: paired comparisons); the RPRM's policy rollouts use the run's seed.
    pub salt: u64,
}

impl Sampling {
    /// A held-out evaluation's sampling at `temperature`.
    pub fn held_out(temperature: f64) -> Self {
        Sampling { temperature, salt: 0 }
    }
}

/// The random stream an episode samples its actions from, from its task, init state, seed and
/// `salt` alone: the episode draws the same on whichever env, worker or rank runs it, beside
/// whatever other episodes (and a rerun after an env fault draws as the cut run did).
pub fn episode_stream(spec: &ResetSpec, salt: u64) -> ChaCha8Rng {
    let mut h = hash_bytes(salt, spec.task.as_bytes());
    h = hash_bytes(h, &spec.seed.to_le_bytes());
    h = hash_bytes(h, &spec.init_state.map_or(u64::MAX, u64::from).to_le_bytes());
    ChaCha8Rng::seed_from_u64(h)
}

/// Runs the episodes of [`episode_plan`] (the protocol is the env's, `env.libero_protocol`).
/// An episode cut by an env fault is run again from the same init state; cut again, it is
/// reported as lost. `shard`: which of these episodes this process runs. Sampled actions come
/// from each episode's own stream ([`episode_stream`]), not libtorch's generator: the report
/// is the same for any `env.num_envs`, worker count or rank count, at any temperature.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    episodes_per_task: usize,
    seed: u64,
    sampling: Sampling,
    shard: Shard,
    mut record: Option<&mut EpisodeRecorder>,
) -> Result<EvalReport> {
    let plan = episode_plan(tasks, episodes_per_task, seed, env.layout().libero_protocol);
    let mut queue: VecDeque<ResetSpec> = shard_of(&plan, shard).into();
    let mut retried: std::collections::BTreeSet<(String, u64)> = Default::default();
    let (mut rerun, mut lost) = (0u64, 0u64);
    let total = queue.len();
    let n = env.num_envs();
    // Each env holds the episode it runs and the one it starts next (handed to the engine in
    // advance for auto-reset); envs with nothing left to run repeat an uncounted episode.
    let mut current: Vec<Option<ResetSpec>> = (0..n).map(|_| queue.pop_front()).collect();
    let mut upcoming: Vec<Option<ResetSpec>> = (0..n).map(|_| queue.pop_front()).collect();
    let starts: Vec<ResetSpec> =
        current.iter().enumerate().map(|(i, c)| c.clone().unwrap_or_else(|| filler(env, i))).collect();
    env.reset(&starts)?;
    let mut streams: Vec<ChaCha8Rng> = starts.iter().map(|s| episode_stream(s, sampling.salt)).collect();
    let mut counts: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let bar = progress(total as u64, "eval");
    let image_len = env.layout().image_len();
    let side = env.layout().image_size as i64;
    let mut frames = Vec::new();
    let mut recording = true;
    let mut done = 0;
    let mut new_episode = vec![true; n];
    let all_envs: Vec<usize> = (0..n).collect();
    while done < total {
        let mut images = vec![0u8; n * image_len];
        env.copy_images(&mut images);
        if recording {
            frames.push(images[..image_len].to_vec());
        }
        let batch = Tensor::from_slice(&images).view([n as i64, side, side, 3]);
        let instructions: Vec<String> = (0..n).map(|i| env.instruction(i).to_string()).collect();
        if let Some(r) = record.as_deref_mut() {
            (0..n).filter(|&i| current[i].is_some()).for_each(|i| r.observe(env, i));
        }
        let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
        let acted = policy.act(
            &batch,
            &instr,
            &all_envs,
            &new_episode,
            sampling.temperature,
            Draws::PerRow(&mut streams),
        )?;
        let tasks: Vec<&str> = (0..n).map(|i| env.task(i)).collect();
        let actions = policy.decode_actions(&acted.action, &tasks)?;
        let next: Vec<ResetSpec> =
            (0..n).map(|i| upcoming[i].clone().unwrap_or_else(|| filler(env, i))).collect();
        let steps = env.step(&actions, &next)?;
        new_episode = steps.iter().map(|s| s.reset).collect();
        for (i, s) in steps.iter().enumerate() {
            if let (Some(r), Some(spec)) = (record.as_deref_mut(), &current[i]) {
                r.act(i, &actions[i], s.reward);
                if s.reset && s.fault.is_some() {
                    r.discard(i);
                } else if s.reset {
                    let number = (spec.seed - seed) as usize;
                    r.finish(i, &spec.task, &instructions[i], spec.seed, number, s.success)?;
                }
            }
            if !s.reset {
                continue;
            }
            // The episode env i has just started draws from its own stream.
            streams[i] = episode_stream(&next[i], sampling.salt);
            if i == 0 {
                recording = false;
            }
            if let Some(spec) = current[i].take() {
                if let Some(fault) = &s.fault {
                    if retried.insert((spec.task.clone(), spec.seed)) {
                        eprintln!(
                            "[eval] {} seed {}: cut by an env fault ({fault}); running it again",
                            spec.task, spec.seed
                        );
                        rerun += 1;
                        queue.push_front(spec);
                        // The env already started its next episode; the rerun waits for a free env.
                    } else {
                        eprintln!(
                            "[eval] {} seed {}: cut by an env fault again ({fault}); reported as lost",
                            spec.task, spec.seed
                        );
                        lost += 1;
                        done += 1;
                        bar.inc(1);
                    }
                } else {
                    let c = counts.entry(spec.task).or_default();
                    c.0 += u64::from(s.success);
                    c.1 += 1;
                    done += 1;
                    bar.inc(1);
                }
            }
            current[i] = upcoming[i].take();
            upcoming[i] = queue.pop_front();
        }
    }
    bar.finish_and_clear();
    Ok(EvalReport { frames, rerun, lost, ..summarize(&counts) })
}

/// Per task, per suite and overall rates with Wilson 95% intervals from (successes, episodes)
/// per task.
pub fn summarize(counts: &BTreeMap<String, (u64, u64)>) -> EvalReport {
    let mut report = EvalReport::default();
    let mut suites: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let (mut s_all, mut e_all) = (0, 0);
    for (task, &(s, e)) in counts {
        s_all += s;
        e_all += e;
        let suite = suites.entry(task.split('/').next().unwrap_or(task).to_string()).or_default();
        suite.0 += s;
        suite.1 += e;
        report.tasks.insert(task.clone(), result(s, e));
    }
    report.suites = suites.into_iter().map(|(k, (s, e))| (k, result(s, e))).collect();
    report.overall = result(s_all, e_all);
    report
}

/// One policy's table: a row per task, per suite (when there are several suites or a suite
/// has several tasks) and overall: rate [Wilson 95% interval] (successes/episodes).
pub fn report_table(report: &EvalReport) -> String {
    let mut out = String::from("| task | success |\n|---|---|\n");
    for (task, r) in &report.tasks {
        out += &format!("| {task} | {} |\n", cell(Some(r)));
    }
    if show_suites(report) {
        for (suite, r) in &report.suites {
            out += &format!("| **{suite}** | {} |\n", cell(Some(r)));
        }
    }
    out += &format!("| **all** | {} |\n", cell(Some(&report.overall)));
    out
}

fn show_suites(report: &EvalReport) -> bool {
    report.suites.len() > 1 || report.tasks.len() > report.suites.len()
}

fn cell(r: Option<&TaskResult>) -> String {
    match r {
        Some(r) => format!(
            "{:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * r.rate,
            100.0 * r.low,
            100.0 * r.high,
            r.successes,
            r.episodes
        ),
        None => "-".into(),
    }
}

fn filler(env: &VecEnv, i: usize) -> ResetSpec {
    ResetSpec { task: env.task(i).to_string(), init_state: Some(0), seed: 0 }
}

/// The before/after table, one row per task plus the overall row.
pub fn table(before: &EvalReport, after: &EvalReport) -> String {
    let mut out = String::from("| task | before | after |\n|---|---|---|\n");
    for task in before.tasks.keys().chain(after.tasks.keys().filter(|t| !before.tasks.contains_key(*t))) {
        out += &format!("| {task} | {} | {} |\n", cell(before.tasks.get(task)), cell(after.tasks.get(task)));
    }
    if show_suites(before) || show_suites(after) {
        for suite in
            before.suites.keys().chain(after.suites.keys().filter(|s| !before.suites.contains_key(*s)))
        {
            out += &format!(
                "| **{suite}** | {} | {} |\n",
                cell(before.suites.get(suite)),
                cell(after.suites.get(suite))
            );
        }
    }
    out += &format!("| **all** | {} | {} |\n", cell(Some(&before.overall)), cell(Some(&after.overall)));
    for (when, r) in [("before", before), ("after", after)] {
        if r.rerun > 0 || r.lost > 0 {
            out += &format!(
                "\n{when}: {} episode(s) cut by env faults were run again; {} lost (in no rate)\n",
                r.rerun, r.lost
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shards_split_the_episodes_exactly() {
        let tasks = vec!["a".to_string(), "b".to_string(), "c".to_string()];
        let plan = episode_plan(&tasks, 5, 100, LiberoProtocol::Openvla);
        let key = |s: &ResetSpec| (s.task.clone(), s.seed);
        let all: Vec<_> = shard_of(&plan, Shard::ALL).iter().map(key).collect();
        assert_eq!(all.len(), 15);
        assert_eq!(all[0], ("a".to_string(), 100));
        assert_eq!(all[14], ("c".to_string(), 104));
        for ranks in [2, 4, 16] {
            let mut union: Vec<_> = (0..ranks)
                .flat_map(|rank| shard_of(&plan, Shard { rank, ranks }).iter().map(key).collect::<Vec<_>>())
                .collect();
            let sizes: Vec<usize> =
                (0..ranks).map(|rank| shard_of(&plan, Shard { rank, ranks }).len()).collect();
            assert!(
                sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
                "{ranks} ranks: {sizes:?}"
            );
            union.sort();
            let mut want = all.clone();
            want.sort();
            assert_eq!(union, want, "{ranks} ranks");
        }
    }

    #[test]
    fn merged_counts_are_the_union_s() {
        let part = |rows: &[(&str, u64, u64)], rerun, lost| {
            let counts: BTreeMap<String, (u64, u64)> =
                rows.iter().map(|&(t, s, e)| (t.to_string(), (s, e))).collect();
            EvalReport { rerun, lost, frames: vec![vec![7u8]], ..summarize(&counts) }
        };
        let merged =
            EvalReport::merge(vec![part(&[("a", 1, 3), ("b", 0, 2)], 1, 0), part(&[("a", 2, 2)], 0, 1)]);
        let whole = part(&[("a", 3, 5), ("b", 0, 2)], 1, 1);
        assert_eq!(merged.tasks, whole.tasks);
        assert_eq!(merged.overall, whole.overall);
        assert_eq!((merged.rerun, merged.lost, merged.frames.len()), (1, 1, 1));
        // What travels between ranks: the counts, not the frames.
        let back: EvalReport = serde_json::from_str(&serde_json::to_string(&merged).unwrap()).unwrap();
        assert_eq!((back.tasks, back.overall, back.frames.len()), (whole.tasks, whole.overall, 0));
    }

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn libero_under_openvla_runs_the_benchmark_init_states_in_order() {
        let tasks = names(&["libero_spatial/a", "tabletop_goal/lift_blue_can"]);
        for protocol in [LiberoProtocol::Openvla, LiberoProtocol::OpenvlaCenterCrop] {
            let plan = episode_plan(&tasks, 200, 1000, protocol);
            let libero: Vec<&ResetSpec> = plan.iter().filter(|s| s.task == tasks[0]).collect();
            // OpenVLA's 50 trials: initial_states[episode_idx] for episode_idx < 50.
            assert_eq!(libero.len(), 50);
            for (e, s) in libero.iter().enumerate() {
                assert_eq!((s.init_state, s.seed), (Some(e as u32), 1000 + e as u64));
            }
            // The built-in task keeps its held-out random init states.
            let builtin: Vec<&ResetSpec> = plan.iter().filter(|s| s.task == tasks[1]).collect();
            assert_eq!(builtin.len(), 200);
            assert!(builtin
                .iter()
                .enumerate()
                .all(|(e, s)| s.init_state.is_none() && s.seed == 1000 + e as u64));
        }
        // Fewer episodes: the first init states; `native`: random ones, like the built-in suite.
        let few = episode_plan(&tasks[..1], 7, 0, LiberoProtocol::Openvla);
        assert_eq!(
            few.iter().map(|s| s.init_state).collect::<Vec<_>>(),
            (0..7).map(Some).collect::<Vec<_>>()
        );
        let native = episode_plan(&tasks[..1], 60, 5, LiberoProtocol::Native);
        assert_eq!(native.len(), 60);
        assert!(native.iter().enumerate().all(|(e, s)| s.init_state.is_none() && s.seed == 5 + e as u64));
    }

    #[test]
    fn suites_pool_their_tasks_with_wilson_intervals() {
        let counts: BTreeMap<String, (u64, u64)> = [
            ("libero_spatial/a", (40, 50)),
            ("libero_spatial/b", (10, 50)),
            ("libero_goal/c", (0, 50)),
            ("libero_10/d", (50, 50)),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let r = summarize(&counts);
        assert_eq!(r.suites.keys().collect::<Vec<_>>(), ["libero_10", "libero_goal", "libero_spatial"]);
        let spatial = &r.suites["libero_spatial"];
        assert_eq!((spatial.successes, spatial.episodes), (50, 100));
        let (low, high) = wilson_interval(50, 100, 1.959964);
        assert_eq!((spatial.rate, spatial.low, spatial.high), (0.5, low, high));
        // Wilson 95% for 50/100: 40.4% .. 59.6%.
        assert!((low - 0.4038).abs() < 1e-3 && (high - 0.5962).abs() < 1e-3, "{low} {high}");
        // All or nothing still has an interval of positive width.
        let (goal, ten) = (&r.suites["libero_goal"], &r.suites["libero_10"]);
        assert!(goal.low.abs() < 1e-12 && (goal.high - 0.0713).abs() < 1e-3, "{goal:?}");
        assert!((ten.high - 1.0).abs() < 1e-12 && (ten.low - 0.9287).abs() < 1e-3, "{ten:?}");
        assert_eq!((r.overall.successes, r.overall.episodes), (100, 200));
        let t = report_table(&r);
        assert!(t.contains("| **libero_spatial** | 50.0% [40.4, 59.6] (50/100) |"), "{t}");
        assert!(t.contains("| libero_spatial/a | 80.0% ["), "{t}");
        assert!(t.contains("| **all** | 50.0% ["), "{t}");
        let both = table(&r, &r);
        assert!(
            both.contains("| **libero_goal** | 0.0% [0.0, 7.1] (0/50) | 0.0% [0.0, 7.1] (0/50) |"),
            "{both}"
        );
        // One task: no suite row (it would repeat the task's).
        let one = summarize(&[("tabletop_goal/lift_blue_can".to_string(), (3, 4))].into_iter().collect());
        assert!(!report_table(&one).contains("**tabletop_goal**"));
    }
}
