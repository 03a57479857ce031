//! The PPO rollout's bookkeeping, with a fake actor whose every output names the (env, step) it
//! was made for. A real policy's outputs are nearly the same for every row, so a row of one env
//! stored under another's index would go unnoticed; here it cannot. Checked, overlapped (one
//! env block per worker) and sequential, with envs idling after their first episode at
//! different steps (group advantages):
//! - the update scores each acted (env, step) exactly once per epoch, with its own stored
//!   observation, action and instruction, and never a placeholder row of an idle env;
//! - its new log-probs equal the stored ones row for row (approx KL exactly 0);
//! - an env acts for its first episode only, and the env-step count says so.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use rollout::{VecEnv, VecEnvConfig};
use tch::{nn, Device, Kind, Tensor};
use trainer::actors::{Acted, Actor, Draws, Observation, Scored, SftLog, VisionInput};
use trainer::config::{ActorKind, PpoSection, TrainConfig};
use trainer::rl::curriculum::{Candidates, Curriculum, CurriculumConfig, Rule};
use trainer::rl::PpoTrainer;

const LIFT: &str = "tabletop_goal/lift_blue_can"; // 36 steps at most
const PUT: &str = "tabletop_goal/put_red_cube_on_plate"; // 64 steps at most

/// (env, its k-th act of the rollout) as one number.
fn tag(env: usize, k: usize) -> i64 {
    (env * 1000 + k) as i64
}

fn logp_of(tags: &Tensor) -> Tensor {
    tags.to_kind(Kind::Float) / -1e4
}

#[derive(Default)]
struct Record {
    /// Per env: how many times it acted in this rollout.
    acts: BTreeMap<usize, usize>,
    /// tag -> the instruction it acted on.
    instruction: BTreeMap<i64, String>,
    /// tag -> how many times the update scored it.
    scored: BTreeMap<i64, usize>,
    /// Scored rows whose stored action or instruction is another row's.
    mismatched: Vec<String>,
}

struct Tagged {
    actor: nn::VarStore,
    critic: nn::VarStore,
    w: Tensor,
    c: Tensor,
    record: Record,
}

impl Tagged {
    fn new() -> Self {
        let actor = nn::VarStore::new(Device::Cpu);
        let critic = nn::VarStore::new(Device::Cpu);
        let w = actor.root().zeros("w", &[1]);
        let c = critic.root().zeros("c", &[1]);
        Self { actor, critic, w, c, record: Record::default() }
    }
}

impl Actor for Tagged {
    fn kind(&self) -> ActorKind {
        ActorKind::Openvla
    }
    fn device(&self) -> Device {
        Device::Cpu
    }
    fn act(
        &mut self,
        images: &Tensor,
        instructions: &[&str],
        envs: &[usize],
        _new_episode: &[bool],
        _temperature: f64,
        _draws: Draws<'_>,
    ) -> Result<Acted> {
        assert_eq!(images.size()[0], envs.len() as i64);
        let tags: Vec<i64> = envs
            .iter()
            .zip(instructions)
            .map(|(&e, i)| {
                let k = self.record.acts.entry(e).or_default();
                let t = tag(e, *k);
                *k += 1;
                self.record.instruction.insert(t, i.to_string());
                t
            })
            .collect();
        let tags = Tensor::from_slice(&tags);
        Ok(Acted {
            logp: logp_of(&tags),
            entropy: Tensor::zeros([envs.len() as i64], (Kind::Float, Device::Cpu)),
            values: Tensor::zeros([envs.len() as i64], (Kind::Float, Device::Cpu)),
            action: tags.unsqueeze(1).repeat([1, 7]),
            observation: Observation {
                vision: VisionInput::Patches(tags.to_kind(Kind::Float).unsqueeze(1)),
                episode: None,
            },
        })
    }
    fn score(
        &mut self,
        observation: &Observation,
        instructions: &[&str],
        actions: &Tensor,
        _temperature: f64,
    ) -> Result<Scored> {
        let VisionInput::Patches(stored) = &observation.vision else {
            bail!("the fake actor stores patches")
        };
        let from_obs = stored.squeeze_dim(1).to_kind(Kind::Int64);
        let obs_tags = Vec::<i64>::try_from(&from_obs)?;
        let action_tags = Vec::<i64>::try_from(actions.select(1, 0))?;
        for ((t, a), i) in obs_tags.iter().zip(&action_tags).zip(instructions) {
            *self.record.scored.entry(*t).or_default() += 1;
            if t != a || self.record.instruction.get(t).map(String::as_str) != Some(*i) {
                self.record.mismatched.push(format!("row {t}: action {a}, instruction {i:?}"));
            }
        }
        let b = obs_tags.len() as i64;
        let zeros = Tensor::zeros([b], (Kind::Float, Device::Cpu));
        Ok(Scored {
            // Through the variables, so that the optimisers have gradients to step.
            logp: logp_of(&from_obs) + 0.0 * self.w.sum(Kind::Float),
            entropy: &zeros + 0.0 * self.w.sum(Kind::Float),
            values: &zeros + 0.0 * self.c.sum(Kind::Float),
        })
    }
    fn values(&mut self, images: &Tensor, _instructions: &[&str], _envs: &[usize]) -> Result<Tensor> {
        Ok(Tensor::zeros([images.size()[0]], (Kind::Float, Device::Cpu)))
    }
    fn decode_actions(&self, actions: &Tensor, _tasks: &[&str]) -> Result<Vec<[f32; 7]>> {
        Ok(vec![[0.0; 7]; actions.size()[0] as usize])
    }
    fn prepare_for_rl(&mut self, _ppo: &PpoSection, _seed: u64) -> Result<()> {
        Ok(())
    }
    fn actor_vs(&self) -> &nn::VarStore {
        &self.actor
    }
    fn critic_vs(&self) -> &nn::VarStore {
        &self.critic
    }
    fn trained_mut(&mut self) -> (&mut nn::VarStore, &mut nn::VarStore) {
        (&mut self.actor, &mut self.critic)
    }
    fn save(&self, _dir: &Path) -> Result<()> {
        bail!("not needed")
    }
    fn behaviour_cloning(
        &mut self,
        _demos: &trainer::demos::DemoSet,
        _config: &trainer::config::SftConfig,
        _seed: u64,
        _log: SftLog<'_>,
        _checkpoints: &trainer::run::sft_checkpoint::SftCheckpoints,
        _group: &dist::ProcessGroup,
    ) -> Result<f64> {
        bail!("not needed")
    }
    fn set_in_rollout(&mut self, on: bool) {
        if on {
            self.record = Record::default();
        }
    }
}

fn check(overlap: bool) {
    const ENVS: usize = 8;
    let config = TrainConfig::load(
        None,
        &[
            "ppo.group_size=2".into(),
            "ppo.rollout_steps=70".into(),
            "ppo.minibatch_size=16".into(),
            "ppo.epochs=2".into(),
            "ppo.critic_warmup_iterations=0".into(),
            "ppo.target_kl=0.0".into(),
            "ppo.random_init_states=0".into(),
        ],
    )
    .unwrap();
    let ppo = config.ppo.clone();
    let mut env_config = VecEnvConfig::new(vec![LIFT.to_string(); ENVS], 32, 2);
    // Test binaries cannot serve as workers: use the real program.
    env_config.worker_exe = Some(env!("CARGO_BIN_EXE_vla-rl").into());
    let mut env = VecEnv::new(env_config).unwrap();
    let mut actor = Tagged::new();
    let curriculum = Curriculum::new(CurriculumConfig { rule: Rule::Uniform, ..CurriculumConfig::default() });
    let candidates = Candidates::new(vec![LIFT.to_string(), PUT.to_string()], 1);
    let mut trainer =
        PpoTrainer::new(&actor, ppo.clone(), config.actor_lr(), curriculum, candidates, 3).unwrap();
    trainer.overlap = overlap;
    let report = trainer.iterate(&mut actor, &mut env).unwrap();

    let r = &actor.record;
    let lengths: Vec<usize> = (0..ENVS).map(|e| r.acts[&e]).collect();
    // What this test needs: envs that idle from different steps on (a 36-step and a 64-step task).
    assert!(lengths.contains(&36) && lengths.contains(&64), "first-episode lengths {lengths:?}");
    assert_eq!(trainer.env_steps, lengths.iter().sum::<usize>() as u64, "env steps beyond first episodes");
    assert_eq!(report.episodes.len(), ENVS, "episodes after the first were run");
    assert!(r.mismatched.is_empty(), "overlap {overlap}: {:?}", &r.mismatched[..r.mismatched.len().min(5)]);
    for (e, &len) in lengths.iter().enumerate() {
        for k in 0..len {
            assert_eq!(r.scored.get(&tag(e, k)), Some(&ppo.epochs), "env {e} step {k}: scored times");
        }
    }
    assert_eq!(r.scored.len(), lengths.iter().sum::<usize>(), "rows scored that never acted");
    assert_eq!(report.update.approx_kl, 0.0, "new and stored log-probs differ: rows out of place");
}

#[test]
fn overlapped_rollout_rows_stay_with_their_env_and_step() {
    check(true);
}

#[test]
fn sequential_rollout_rows_stay_with_their_env_and_step() {
    check(false);
}
