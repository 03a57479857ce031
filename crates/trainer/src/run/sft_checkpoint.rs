//! SFT checkpoints: a long behaviour cloning that is killed continues where it stopped, and
//! ends with the weights the uninterrupted run would have had.
//!
//! Every `sft.checkpoint_every` optimiser steps rank 0 writes `<run>/sft-checkpoint/`:
//! - `weights.safetensors`: the trained variables (frozen ones come from the run's initial
//!   actor, which a rerun builds again),
//! - `optimizer.safetensors`: AdamW's moments,
//! - `state.json`: the steps done, AdamW's step count, the batch generator's state, the last
//!   losses (the reported final loss is their mean) and what the SFT was (`SftFingerprint`).
//!
//! The folder is replaced whole (`atomic::folder`), so a kill mid-write leaves the previous
//! checkpoint. The SFT stage removes it once `<run>/sft` is written. A rerun with other SFT
//! settings, another seed or other demonstrations is refused, naming what differs; only
//! `sft.steps` may change, under a constant learning rate (the steps before are the same).

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use dist::ProcessGroup;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;

use super::{atomic, checkpoint};
use crate::config::{LrSchedule, SftConfig};
use crate::demos::DemoIdentity;
use crate::optim::AdamW;
use crate::progress::LossTracker;

const FORMAT: &str = "vla_rl.sft_checkpoint.v1";

/// What an SFT run is: a checkpoint continues only the run that wrote it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SftFingerprint {
    pub actor: String,
    /// `model.init` (or the HyperVLA config): the variables SFT does not train come from it.
    pub init: String,
    pub seed: u64,
    /// The demonstrations SFT samples from. Checkpoints before the checksum was recorded
    /// hold `demo_frames` (a count) instead.
    #[serde(alias = "demo_frames", deserialize_with = "demos_or_frames")]
    pub demos: DemoIdentity,
    /// `[sft]` (`checkpoint_every` aside: changing it does not change the run).
    pub sft: SftConfig,
}

impl SftFingerprint {
    pub fn new(actor: impl ToString, init: &str, seed: u64, demos: DemoIdentity, sft: &SftConfig) -> Self {
        let sft = SftConfig { checkpoint_every: 0, ..sft.clone() };
        Self { actor: actor.to_string(), init: init.to_string(), seed, demos, sft }
    }

    /// The fields that differ, as `name = saved (this run: now)`, for a checkpoint after `step`
    /// steps. Under a constant learning rate no step depends on the number of steps, so a run
    /// with more steps (or fewer, down to `step`) continues the same trajectory: `sft.steps`
    /// may then differ.
    fn differences(&self, now: &Self, step: usize) -> Vec<String> {
        let constant = [self, now].iter().all(|f| f.sft.lr_schedule == LrSchedule::Constant);
        let steps_may_differ = constant && step <= now.sft.steps;
        let flat = |f: &Self| -> Vec<(String, serde_json::Value)> {
            let mut out = vec![
                ("model.actor".to_string(), f.actor.clone().into()),
                ("the initial actor (model.init)".to_string(), f.init.clone().into()),
                ("seed".to_string(), f.seed.into()),
                ("demonstration frames".to_string(), f.demos.frames.into()),
            ];
            // A checkpoint without a checksum (an older one) is compared by its frames alone.
            if !self.demos.checksum.is_empty() {
                out.push(("the demonstrations' checksum".to_string(), f.demos.checksum.clone().into()));
            }
            if let Ok(serde_json::Value::Object(map)) = serde_json::to_value(&f.sft) {
                out.extend(map.into_iter().map(|(k, v)| (format!("sft.{k}"), v)));
            }
            out
        };
        flat(self)
            .into_iter()
            .zip(flat(now))
            .filter(|((name, saved), (_, now))| saved != now && !(steps_may_differ && name == "sft.steps"))
            .map(|((name, saved), (_, now))| format!("{name} = {saved} (this run: {now})"))
            .collect()
    }
}

/// `demos` as written now, or an older checkpoint's `demo_frames` count.
fn demos_or_frames<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<DemoIdentity, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Either {
        Now(DemoIdentity),
        Frames(usize),
    }
    Ok(match Either::deserialize(d)? {
        Either::Now(demos) => demos,
        Either::Frames(frames) => DemoIdentity { frames, checksum: String::new() },
    })
}

#[derive(Serialize, Deserialize)]
struct State {
    format: String,
    /// Optimiser steps done.
    step: usize,
    optimizer_steps: i64,
    /// The generator that draws the batches (and image shifts), as it is after `step` steps.
    rng: ChaCha8Rng,
    recent_losses: Vec<f64>,
    fingerprint: SftFingerprint,
}

/// Where and how often an SFT run checkpoints (`none()`: never, e.g. in tests of the loop).
pub struct SftCheckpoints {
    dir: Option<PathBuf>,
    every: usize,
    fingerprint: Option<SftFingerprint>,
    /// Rank 0 writes; every rank reads.
    writes: bool,
}

/// An SFT loop's state: fresh, or as a checkpoint left it.
pub struct SftLoop {
    pub opt: AdamW,
    pub rng: ChaCha8Rng,
    pub tracker: LossTracker,
    /// The first step to run (0 unless resumed).
    pub start: usize,
}

impl SftCheckpoints {
    pub fn new(dir: PathBuf, every: usize, fingerprint: SftFingerprint, writes: bool) -> Self {
        Self { dir: Some(dir), every, fingerprint: Some(fingerprint), writes }
    }

    pub fn none() -> Self {
        Self { dir: None, every: 0, fingerprint: None, writes: false }
    }

    /// The loop's optimiser (over the trained variables of `stores`: the actor's, and an
    /// auxiliary head's if SFT trains one), generator and loss tracker: from the checkpoint if
    /// there is one (its weights copied into the stores), else fresh from `seed`. Every rank
    /// must find the same.
    pub fn start(
        &self,
        stores: &mut [&mut VarStore],
        config: &SftConfig,
        seed: u64,
        group: &ProcessGroup,
    ) -> Result<SftLoop> {
        let mut opt = {
            let shared: Vec<&VarStore> = stores.iter().map(|vs| &**vs).collect();
            AdamW::over(&shared, config.lr, config.weight_decay)
        };
        let state = match &self.dir {
            Some(dir) if dir.join("state.json").is_file() => Some(self.restore(dir, stores, &mut opt)?),
            _ => None,
        };
        let start = state.as_ref().map_or(0, |s| s.step);
        group.ensure_same(
            start as u64,
            "the step SFT resumes from (every rank must see <run>/sft-checkpoint)",
        )?;
        Ok(match state {
            Some(s) => {
                println!(
                    "      resuming SFT from step {} of {} ({})",
                    s.step,
                    config.steps,
                    self.dir.as_deref().unwrap_or(Path::new("")).display()
                );
                SftLoop {
                    opt,
                    rng: s.rng,
                    tracker: LossTracker::resumed(config.steps, s.step, s.recent_losses),
                    start,
                }
            }
            None => SftLoop {
                opt,
                rng: ChaCha8Rng::seed_from_u64(seed),
                tracker: LossTracker::new(config.steps),
                start: 0,
            },
        })
    }

    fn restore(&self, dir: &Path, stores: &mut [&mut VarStore], opt: &mut AdamW) -> Result<State> {
        let path = dir.join("state.json");
        let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let state: State =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if state.format != FORMAT {
            bail!("{}: format {:?}, expected {FORMAT:?}", path.display(), state.format);
        }
        if let Some(now) = &self.fingerprint {
            let differences = state.fingerprint.differences(now, state.step);
            if !differences.is_empty() {
                bail!(
                    "{} holds another SFT run's checkpoint (step {}):\n  {}\nrerun with those settings \
                     to continue it, or delete {} to start SFT over",
                    dir.display(),
                    state.step,
                    differences.join("\n  "),
                    dir.display()
                );
            }
        }
        checkpoint::copy_into_stores(&dir.join("weights.safetensors"), stores)
            .with_context(|| format!("loading the SFT checkpoint {}", dir.display()))?;
        let moments = dir.join("optimizer.safetensors");
        let moments =
            Tensor::read_safetensors(&moments).with_context(|| format!("reading {}", moments.display()))?;
        opt.load_state(moments, state.optimizer_steps)
            .with_context(|| format!("loading the SFT checkpoint {}", dir.display()))?;
        Ok(state)
    }

    /// After `done` steps of `steps`: rank 0 writes a checkpoint every `every` steps (none at the
    /// end: the SFT stage writes `<run>/sft` then).
    pub fn after_step(&self, done: usize, steps: usize, stores: &[&VarStore], state: &SftLoop) -> Result<()> {
        let (Some(dir), Some(fingerprint)) = (&self.dir, &self.fingerprint) else { return Ok(()) };
        if !self.writes || self.every == 0 || !done.is_multiple_of(self.every) || done >= steps {
            return Ok(());
        }
        let saved = State {
            format: FORMAT.to_string(),
            step: done,
            optimizer_steps: state.opt.steps,
            rng: state.rng.clone(),
            recent_losses: state.tracker.recent(),
            fingerprint: fingerprint.clone(),
        };
        let mut weights: Vec<(String, Tensor)> =
            stores.iter().flat_map(|vs| checkpoint::trained(vs)).collect();
        weights.sort_by(|a, b| a.0.cmp(&b.0));
        atomic::folder(dir, |tmp| {
            fs::create_dir_all(tmp).with_context(|| format!("creating {}", tmp.display()))?;
            checkpoint::write_tensors(&tmp.join("weights.safetensors"), &weights)?;
            checkpoint::write_tensors(&tmp.join("optimizer.safetensors"), &state.opt.state_tensors())?;
            let json = tmp.join("state.json");
            fs::write(&json, serde_json::to_string_pretty(&saved)?)
                .with_context(|| format!("writing {}", json.display()))?;
            for f in ["weights.safetensors", "optimizer.safetensors", "state.json"] {
                checkpoint::sync_file(&tmp.join(f))?;
            }
            Ok(())
        })
        .with_context(|| format!("writing the SFT checkpoint {} (step {done})", dir.display()))
    }

    /// Drops the checkpoint once the SFT policy is written (rank 0).
    pub fn remove(&self) -> Result<()> {
        match &self.dir {
            Some(dir) if self.writes && dir.exists() => {
                fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SftVision;

    fn sft() -> SftConfig {
        SftConfig {
            steps: 100,
            batch_size: 8,
            lr: 3e-4,
            weight_decay: 0.0,
            lr_schedule: LrSchedule::Constant,
            random_shift_px: 0,
            checkpoint_every: 10,
            goal_position_coef: 0.0,
            vision: SftVision::Train,
        }
    }

    fn frames(frames: usize) -> DemoIdentity {
        DemoIdentity { frames, checksum: format!("{:016x}", frames * 7) }
    }

    #[test]
    fn a_fingerprint_names_what_differs_and_ignores_the_checkpoint_interval() {
        let a = SftFingerprint::new("openvla", "tiny", 0, frames(500), &sft());
        let same = SftFingerprint::new(
            "openvla",
            "tiny",
            0,
            frames(500),
            &SftConfig { checkpoint_every: 3, ..sft() },
        );
        assert!(a.differences(&same, 50).is_empty());
        let b = SftFingerprint::new("openvla", "tiny", 1, frames(500), &SftConfig { lr: 1e-3, ..sft() });
        let d = a.differences(&b, 50);
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(d[0].starts_with("seed = 0 (this run: 1)"), "{d:?}");
        assert!(d[1].starts_with("sft.lr = 0.0003 (this run: 0.001)"), "{d:?}");
        let elsewhere = SftFingerprint::new("openvla", "ckpt/dir", 0, frames(500), &sft());
        assert_eq!(
            a.differences(&elsewhere, 50),
            [r#"the initial actor (model.init) = "tiny" (this run: "ckpt/dir")"#]
        );
        let redone = DemoIdentity { checksum: "00000000000000aa".into(), ..frames(500) };
        let other_demos = SftFingerprint::new("openvla", "tiny", 0, redone, &sft());
        assert_eq!(
            a.differences(&other_demos, 50),
            [r#"the demonstrations' checksum = "0000000000000dac" (this run: "00000000000000aa")"#]
        );
    }

    /// A checkpoint written before the checksum was recorded (`demo_frames`, a count) still
    /// reads, and is compared by its frame count.
    #[test]
    fn an_older_fingerprint_without_a_checksum_compares_its_frames() {
        let mut json =
            serde_json::to_value(SftFingerprint::new("openvla", "tiny", 0, frames(500), &sft())).unwrap();
        let map = json.as_object_mut().unwrap();
        map.remove("demos");
        map.insert("demo_frames".into(), 500.into());
        let old: SftFingerprint = serde_json::from_value(json).unwrap();
        assert_eq!(old.demos, DemoIdentity { frames: 500, checksum: String::new() });
        let now = |n| SftFingerprint::new("openvla", "tiny", 0, frames(n), &sft());
        assert!(old.differences(&now(500), 50).is_empty());
        assert_eq!(old.differences(&now(400), 50), ["demonstration frames = 500 (this run: 400)"]);
    }

    /// A constant-rate SFT may be continued to more steps (or fewer, not below the checkpoint);
    /// a cosine one may not: its rate at every step depends on the total.
    #[test]
    fn only_a_constant_rate_sft_may_change_its_step_count() {
        let at = |steps, lr_schedule| {
            SftFingerprint::new("openvla", "tiny", 0, frames(500), &SftConfig { steps, lr_schedule, ..sft() })
        };
        let constant = at(100, LrSchedule::Constant);
        assert!(constant.differences(&at(300, LrSchedule::Constant), 50).is_empty());
        assert!(constant.differences(&at(60, LrSchedule::Constant), 50).is_empty());
        assert_eq!(
            constant.differences(&at(40, LrSchedule::Constant), 50),
            ["sft.steps = 100 (this run: 40)"]
        );
        let cosine = at(100, LrSchedule::Cosine);
        assert_eq!(cosine.differences(&at(300, LrSchedule::Cosine), 50), ["sft.steps = 100 (this run: 300)"]);
    }

    /// Ten steps straight and five + five through a checkpoint on disk end with the same
    /// weights, moments and generator.
    #[test]
    fn a_resumed_loop_continues_the_uninterrupted_one_exactly() {
        let config = SftConfig { steps: 10, checkpoint_every: 5, ..sft() };
        let group = ProcessGroup::single();
        let model = |vs: &VarStore| tch::nn::linear(vs.root() / "fc", 4, 3, Default::default());
        let run = |vs: &mut VarStore, ckpt: &SftCheckpoints, stop: usize| -> Vec<u64> {
            let fc = model(vs);
            let mut l = ckpt.start(&mut [&mut *vs], &config, 7, &group).unwrap();
            let mut draws = Vec::new();
            for step in l.start..stop {
                use rand::Rng;
                let r: u64 = l.rng.random();
                draws.push(r);
                let x = Tensor::from_slice(&[(r % 97) as f32, 1.0, -2.0, 0.5]).view([1, 4]);
                let loss = tch::nn::Module::forward(&fc, &x).square().sum(tch::Kind::Float);
                l.opt.zero_grad();
                loss.backward();
                l.opt.lr = config.lr_at(step);
                l.opt.step();
                l.tracker.step(loss.double_value(&[]));
                ckpt.after_step(step + 1, config.steps, &[&*vs], &l).unwrap();
            }
            draws
        };
        let weights = |vs: &VarStore| {
            let mut v: Vec<(String, Vec<f32>)> = vs
                .variables()
                .into_iter()
                .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        tch::manual_seed(0);
        let mut whole = VarStore::new(tch::Device::Cpu);
        let whole_draws = run(&mut whole, &SftCheckpoints::none(), 10);

        let tmp = tempfile::tempdir().unwrap();
        let fp = SftFingerprint::new("openvla", "tiny", 7, frames(1), &config);
        let ckpt = SftCheckpoints::new(tmp.path().join("sft-checkpoint"), 5, fp.clone(), true);
        tch::manual_seed(0);
        let mut first = VarStore::new(tch::Device::Cpu);
        let mut draws = run(&mut first, &ckpt, 7); // "killed" after step 7; the checkpoint is of step 5
        draws.truncate(5);
        tch::manual_seed(0); // the rerun's initial weights are the run's initial actor again
        let mut second = VarStore::new(tch::Device::Cpu);
        draws.extend(run(&mut second, &ckpt, 10));
        assert_eq!(draws, whole_draws);
        assert_eq!(weights(&second), weights(&whole));

        // Another learning rate: refused, naming it.
        let other = SftConfig { lr: 1e-3, ..config.clone() };
        let refusing = SftCheckpoints::new(
            tmp.path().join("sft-checkpoint"),
            5,
            SftFingerprint::new("openvla", "tiny", 7, frames(1), &other),
            true,
        );
        let mut vs = VarStore::new(tch::Device::Cpu);
        let _ = model(&vs);
        let err = format!("{:#}", refusing.start(&mut [&mut vs], &other, 7, &group).err().unwrap());
        assert!(err.contains("sft.lr = 0.0003 (this run: 0.001)") && err.contains("delete"), "{err}");
        ckpt.remove().unwrap();
        assert!(!tmp.path().join("sft-checkpoint").exists());
    }
}
