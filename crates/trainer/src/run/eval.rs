//! Success per task on held-out init states, with Wilson 95% intervals.

use std::collections::BTreeMap;
use std::collections::VecDeque;

use anyhow::Result;
use rollout::{ResetSpec, VecEnv};
use serde::Serialize;
use tch::Tensor;

use crate::actors::Actor;
use crate::progress::progress;
use crate::run::record::EpisodeRecorder;
use crate::stats::wilson_interval;

#[derive(Clone, Debug, Default, Serialize)]
pub struct TaskResult {
    pub episodes: u64,
    pub successes: u64,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalReport {
    pub tasks: BTreeMap<String, TaskResult>,
    pub overall: TaskResult,
    /// Episodes cut by an env fault (a worker crashed or hung) and run again from the same init
    /// state, and those cut twice, which count in no rate: a fault is not the policy's failure.
    pub rerun: u64,
    pub lost: u64,
    /// One strip of frames of the first episode, uint8 [steps, H, W, 3] flattened.
    #[serde(skip)]
    pub frames: Vec<Vec<u8>>,
}

fn result(successes: u64, episodes: u64) -> TaskResult {
    let (low, high) = wilson_interval(successes, episodes, 1.959964);
    TaskResult { episodes, successes, rate: successes as f64 / episodes.max(1) as f64, low, high }
}

/// Runs `episodes_per_task` episodes of every task, episode e from the random init state of seed
/// `seed + e`. Training only ever sees the fixed init states, so these are held out, and unlike a
/// handful of fixed held-out states (which a greedy policy in a deterministic simulator would
/// replay identically) every episode is an independent draw, as the Wilson interval assumes.
/// An episode cut by an env fault is run again from the same init state; cut again, it is
/// reported as lost.
pub fn evaluate(
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    episodes_per_task: usize,
    seed: u64,
    temperature: f64,
    mut record: Option<&mut EpisodeRecorder>,
) -> Result<EvalReport> {
    let mut queue: VecDeque<ResetSpec> = VecDeque::new();
    let mut retried: std::collections::BTreeSet<(String, u64)> = Default::default();
    let (mut rerun, mut lost) = (0u64, 0u64);
    for task in tasks {
        for e in 0..episodes_per_task {
            queue.push_back(ResetSpec { task: task.clone(), init_state: None, seed: seed + e as u64 });
        }
    }
    let total = queue.len();
    let n = env.num_envs();
    // Each env holds the episode it runs and the one it starts next (handed to the engine in
    // advance for auto-reset); envs with nothing left to run repeat an uncounted episode.
    let mut current: Vec<Option<ResetSpec>> = (0..n).map(|_| queue.pop_front()).collect();
    let mut upcoming: Vec<Option<ResetSpec>> = (0..n).map(|_| queue.pop_front()).collect();
    let starts: Vec<ResetSpec> =
        current.iter().enumerate().map(|(i, c)| c.clone().unwrap_or_else(|| filler(env, i))).collect();
    env.reset(&starts)?;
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
        let acted = policy.act(&batch, &instr, &all_envs, &new_episode, temperature)?;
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
    let mut report = EvalReport { frames, rerun, lost, ..Default::default() };
    let (mut s_all, mut e_all) = (0, 0);
    for (task, (s, e)) in counts {
        s_all += s;
        e_all += e;
        report.tasks.insert(task, result(s, e));
    }
    report.overall = result(s_all, e_all);
    Ok(report)
}

fn filler(env: &VecEnv, i: usize) -> ResetSpec {
    ResetSpec { task: env.task(i).to_string(), init_state: Some(0), seed: 0 }
}

/// The before/after table, one row per task plus the overall row.
pub fn table(before: &EvalReport, after: &EvalReport) -> String {
    let mut out = String::from("| task | before | after |\n|---|---|---|\n");
    let cell = |r: Option<&TaskResult>| match r {
        Some(r) => format!(
            "{:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * r.rate,
            100.0 * r.low,
            100.0 * r.high,
            r.successes,
            r.episodes
        ),
        None => "-".into(),
    };
    for task in before.tasks.keys().chain(after.tasks.keys().filter(|t| !before.tasks.contains_key(*t))) {
        out += &format!("| {task} | {} | {} |\n", cell(before.tasks.get(task)), cell(after.tasks.get(task)));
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
