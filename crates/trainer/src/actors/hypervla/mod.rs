//! The HyperVLA actor: at the first frame of each env's episode the hypernetwork writes that
//! env's base policy from (instruction, first image); every step then runs only the shared ViT
//! and the small generated policy. Continuous actions: a Gaussian over the normalised motion
//! dimensions and a Bernoulli gripper (`hypervla::distribution`).

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use hypervla::model::Checkpoint;
use hypervla::{ActionDistribution, HyperVla, HyperVlaConfig};
use openvla::config::ActionStats;
use openvla::layers::WeightInit;
use openvla::ValueHead;
use tch::{nn, Device, Kind, Tensor};

use crate::actors::{self, Actor, Draws, EpisodeContext, Observation, VisionInput};
use crate::config::{ActorKind, HyperVlaTrain, PpoSection};

pub mod sft;

pub struct HyperPolicy {
    pub checkpoint: Checkpoint,
    pub critic_vs: nn::VarStore,
    pub value_head: ValueHead,
    /// Per env: its episode's generated policy (one [N, ...] tensor per generated tensor) and
    /// the first-image token it came from; regenerated at each env's new episode.
    cache: Option<EpisodeCache>,
    /// Whether the shared ViT trains (then frames are encoded with gradients and the update
    /// re-encodes them); `prepare_for_rl` freezes it unless `ppo.train_vision`.
    vision_trains: bool,
    /// ρ of the exploration noise's AR(1) process (`ppo.hypervla_noise_correlation`; 0: white).
    noise_correlation: f64,
}

/// Row e: env e's episode policy and first-image token (`filled[e]`: generated at least once),
/// and its exploration noise state n_{t-1} [A-1] (`hypervla::distribution`).
struct EpisodeCache {
    weights: Vec<Tensor>,
    image_tokens: Tensor,
    noise: Tensor,
    filled: Vec<bool>,
}

impl HyperPolicy {
    /// `init`: a HyperVLA checkpoint folder, or a built-in config written with random weights
    /// into `scratch` first.
    pub fn create(init: &str, scratch: &Path, value_mlp_dim: i64, device: Device, seed: u64) -> Result<Self> {
        let dir = if Path::new(init).join(hypervla::model::CONFIG_FILE).is_file() {
            PathBuf::from(init)
        } else {
            let config = HyperVlaConfig::builtin(init).with_context(|| {
                format!(
                    "model.hypervla = {init:?} is neither a HyperVLA checkpoint folder nor a built-in config"
                )
            })?;
            let dir = scratch.join(format!("init-{init}"));
            if !dir.join(hypervla::model::CONFIG_FILE).is_file() {
                // q01 = -1, q99 = 1: the identity for envs that take actions in [-1, 1], until
                // SFT sets the demos' statistics (as the tiny OpenVLA's `identity` key).
                let config = HyperVlaConfig {
                    action_stats: Some(ActionStats {
                        q01: vec![-1.0; 7],
                        q99: vec![1.0; 7],
                        mask: Some(vec![true, true, true, true, true, true, false]),
                        extra: Default::default(),
                    }),
                    ..config
                };
                tch::manual_seed(seed as i64);
                Checkpoint::build(&config, Device::Cpu, WeightInit::Random)?.save(&dir)?;
            }
            dir
        };
        let checkpoint = Checkpoint::load(&dir, device)
            .with_context(|| format!("loading the HyperVLA policy from {}", dir.display()))?;
        tch::manual_seed(seed as i64);
        let critic_vs = nn::VarStore::new(device);
        let value_head = ValueHead::new(&critic_vs.root(), checkpoint.model.config.base.width, value_mlp_dim);
        Ok(Self {
            checkpoint,
            critic_vs,
            value_head,
            cache: None,
            vision_trains: true,
            noise_correlation: 0.0,
        })
    }

    /// Exploration noise correlated in time with `rho` in [0, 1) (0: white noise), for rollouts
    /// and evaluation alike (`actor::create` sets it from `ppo.hypervla_noise_correlation`, which
    /// the config's validation keeps in range).
    pub fn set_noise_correlation(&mut self, rho: f64) {
        assert!((0.0..1.0).contains(&rho), "noise correlation {rho} outside [0, 1)");
        self.noise_correlation = rho;
    }

    pub fn model(&self) -> &HyperVla {
        &self.checkpoint.model
    }

    pub fn action_stats(&self) -> Result<&ActionStats> {
        self.model().config.action_stats.as_ref().with_context(|| {
            format!(
                "{}: the HyperVLA config has no action_stats (SFT writes them from the demos)",
                self.checkpoint.dir.display()
            )
        })
    }

    pub fn set_action_stats(&mut self, stats: ActionStats) {
        self.checkpoint.model.config.action_stats = Some(stats);
    }

    pub fn vision_frozen(&self) -> bool {
        !self.vision_trains
    }

    /// uint8 images -> (class tokens, patch features); no gradients when vision is frozen.
    pub fn frames(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let pixels = self.model().pixel_values(images)?;
        if self.vision_frozen() {
            tch::no_grad(|| self.model().encode_frames(&pixels))
        } else {
            self.model().encode_frames(&pixels)
        }
    }

    /// The generated policies of (instruction, first-image token) pairs, with gradients.
    pub fn generate(&mut self, instructions: &[&str], image_tokens: &Tensor) -> Result<Vec<Tensor>> {
        let text = self.checkpoint.tokenizer.batch(instructions, self.device())?;
        let model = &self.checkpoint.model;
        Ok(model.generate(&model.context(&text, image_tokens)))
    }

    pub fn device(&self) -> Device {
        self.checkpoint.model.device()
    }

    /// Regenerates the cached policies of the rows' envs that start an episode (or have no
    /// policy yet), from their instruction and this first frame; returns the rows' cache
    /// indices.
    fn refresh(
        &mut self,
        instructions: &[&str],
        envs: &[usize],
        new_episode: &[bool],
        class: &Tensor,
        draws: &mut Draws<'_>,
    ) -> Result<Tensor> {
        ensure!(
            envs.len() == instructions.len(),
            "{} env ids for {} instructions",
            envs.len(),
            instructions.len()
        );
        let need = envs.iter().max().map_or(0, |&m| m + 1);
        let filled = self.cache.as_ref().map_or(0, |c| c.filled.len());
        let stale: Vec<i64> = (0..envs.len() as i64)
            .filter(|&b| {
                let e = envs[b as usize];
                new_episode[b as usize] || e >= filled || !self.cache.as_ref().is_some_and(|c| c.filled[e])
            })
            .collect();
        let ids =
            Tensor::from_slice(&envs.iter().map(|&e| e as i64).collect::<Vec<_>>()).to_device(self.device());
        if stale.is_empty() {
            return Ok(ids);
        }
        let rows = Tensor::from_slice(&stale).to_device(self.device());
        let tokens = class.index_select(0, &rows);
        let instr: Vec<&str> = stale.iter().map(|&b| instructions[b as usize]).collect();
        let fresh = tch::no_grad(|| self.generate(&instr, &tokens))?;
        // A new episode's noise state starts from the stationary N(0, 1); white noise has none
        // (and draws nothing, so its random stream is as without the option).
        let action_dims = self.model().config.action_dim - 1;
        let fresh_noise = if self.noise_correlation > 0.0 {
            let rows: Vec<usize> = stale.iter().map(|&b| b as usize).collect();
            match draws.normals(&rows, action_dims as usize, self.device())? {
                Some(n) => n,
                None => Tensor::randn([stale.len() as i64, action_dims], (Kind::Float, self.device())),
            }
        } else {
            Tensor::zeros([stale.len() as i64, action_dims], (Kind::Float, self.device()))
        };
        if need > filled {
            // Room for envs not seen yet: grown with zero rows, marked unfilled.
            let grow = |t: &Tensor, old: Option<&Tensor>| {
                let mut shape = t.size();
                shape[0] = need as i64;
                let out = t.new_zeros(shape.as_slice(), (t.kind(), t.device()));
                if let Some(o) = old {
                    out.narrow(0, 0, o.size()[0]).copy_(o);
                }
                out
            };
            let old = self.cache.take();
            let weights =
                fresh.iter().enumerate().map(|(k, f)| grow(f, old.as_ref().map(|c| &c.weights[k]))).collect();
            let image_tokens = grow(&tokens, old.as_ref().map(|c| &c.image_tokens));
            let noise = grow(&fresh_noise, old.as_ref().map(|c| &c.noise));
            let mut marks = old.map_or_else(Vec::new, |c| c.filled);
            marks.resize(need, false);
            self.cache = Some(EpisodeCache { weights, image_tokens, noise, filled: marks });
        }
        let cache = self.cache.as_mut().expect("allocated");
        let at = ids.index_select(0, &rows);
        tch::no_grad(|| {
            for (w, f) in cache.weights.iter_mut().zip(&fresh) {
                let _ = w.index_copy_(0, &at, f);
            }
            let _ = cache.image_tokens.index_copy_(0, &at, &tokens);
            let _ = cache.noise.index_copy_(0, &at, &fresh_noise);
        });
        for &b in &stale {
            cache.filled[envs[b as usize]] = true;
        }
        Ok(ids)
    }
}

impl Actor for HyperPolicy {
    fn kind(&self) -> ActorKind {
        ActorKind::Hypervla
    }

    fn device(&self) -> Device {
        HyperPolicy::device(self)
    }

    fn act(
        &mut self,
        images: &Tensor,
        instructions: &[&str],
        envs: &[usize],
        new_episode: &[bool],
        temperature: f64,
        mut draws: Draws<'_>,
    ) -> Result<actors::Acted> {
        ensure!(new_episode.len() == instructions.len(), "one new_episode flag per row");
        tch::no_grad(|| {
            let (class, patches) = self.frames(images)?;
            let ids = self.refresh(instructions, envs, new_episode, &class, &mut draws)?;
            let rho = self.noise_correlation;
            let cache = self.cache.as_ref().expect("refreshed");
            let weights: Vec<Tensor> = cache.weights.iter().map(|w| w.index_select(0, &ids)).collect();
            let out = self.model().step(&weights, &patches);
            // Copies (index_select): the cache is updated in place, the buffer must not be.
            let noise = cache.noise.index_select(0, &ids);
            let dist = ActionDistribution::with_noise_state(
                &out.head,
                &self.model().log_std,
                temperature,
                Some(&noise),
                rho,
            );
            // Per-row streams: the continuous dimensions' normals, then the gripper's uniform.
            let rows: Vec<usize> = (0..instructions.len()).collect();
            let continuous = self.model().config.action_dim as usize - 1;
            let normals =
                if temperature > 0.0 { draws.normals(&rows, continuous, self.device())? } else { None };
            let action = match normals {
                Some(normals) => {
                    let uniforms = draws.uniforms(&rows, 1, self.device())?.context("per-row draws")?;
                    dist.sample_at(&normals, &uniforms)
                }
                None => dist.sample(),
            };
            if rho > 0.0 && temperature > 0.0 {
                let _ = cache.noise.shallow_clone().index_copy_(0, &ids, &dist.noise_state(&action));
            }
            let image_tokens = cache.image_tokens.index_select(0, &ids);
            let vision = if self.vision_frozen() {
                VisionInput::Patches(patches)
            } else {
                // Vision trains: the update re-encodes the frames (and uses the tokens as kept).
                VisionInput::Images(images.to_device(self.device()))
            };
            let observation = Observation { vision, episode: Some(EpisodeContext { image_tokens, noise }) };
            Ok(actors::Acted {
                logp: dist.log_prob(&action),
                entropy: dist.entropy(),
                values: self.value_head.forward(&out.hidden),
                action,
                observation,
            })
        })
    }

    fn score(
        &mut self,
        observation: &Observation,
        instructions: &[&str],
        actions: &Tensor,
        temperature: f64,
    ) -> Result<actors::Scored> {
        let context =
            observation.episode.as_ref().context("a HyperVLA sample without its episode context")?;
        let patches = match &observation.vision {
            VisionInput::Images(images) => self.frames(images)?.1,
            VisionInput::Patches(patches) => patches.shallow_clone(),
        };
        let weights = self.generate(instructions, &context.image_tokens)?;
        let out = self.model().step(&weights, &patches);
        let dist = ActionDistribution::with_noise_state(
            &out.head,
            &self.model().log_std,
            temperature,
            Some(&context.noise),
            self.noise_correlation,
        );
        Ok(actors::Scored {
            logp: dist.log_prob(actions),
            entropy: dist.entropy(),
            values: self.value_head.forward(&out.hidden.detach()),
        })
    }

    fn values(&mut self, images: &Tensor, _instructions: &[&str], envs: &[usize]) -> Result<Tensor> {
        tch::no_grad(|| {
            let (_, patches) = self.frames(images)?;
            let cache = self.cache.as_ref().context("values() before any act(): no episode policies yet")?;
            let rows = Tensor::from_slice(&envs.iter().map(|&i| i as i64).collect::<Vec<_>>())
                .to_device(self.device());
            let weights: Vec<Tensor> = cache.weights.iter().map(|w| w.index_select(0, &rows)).collect();
            Ok(self.value_head.forward(&self.model().step(&weights, &patches).hidden))
        })
    }

    fn decode_actions(&self, actions: &Tensor, _tasks: &[&str]) -> Result<Vec<[f32; 7]>> {
        let stats = self.action_stats()?;
        let a = self.model().config.action_dim as usize;
        ensure!(a == 7, "the environments take 7-D actions; the HyperVLA config has action_dim {a}");
        let flat = Vec::<f32>::try_from(actions.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))?;
        flat.chunks(a)
            .map(|row| {
                let normalised: Vec<f64> =
                    row[..a - 1].iter().map(|&x| f64::from(x).clamp(-1.0, 1.0)).collect();
                let mut full = normalised;
                full.push(0.0);
                let u = openvla::unnormalize(&full, stats)?;
                Ok(std::array::from_fn(|i| {
                    if i == a - 1 {
                        // Gripper bit 1 closes (+1), 0 opens (-1).
                        if row[i] > 0.5 {
                            1.0
                        } else {
                            -1.0
                        }
                    } else {
                        (u[i] as f32).clamp(-1.0, 1.0)
                    }
                }))
            })
            .collect()
    }

    fn prepare_for_rl(&mut self, ppo: &PpoSection, _seed: u64) -> Result<()> {
        let _ = tch::no_grad(|| self.checkpoint.model.log_std.shallow_clone().fill_(ppo.hypervla_log_std));
        if !ppo.train_vision {
            for (name, mut t) in self.checkpoint.vs.variables() {
                if HyperVla::is_vision_variable(&name) {
                    let _ = t.requires_grad_(false);
                }
            }
            self.vision_trains = false;
        }
        if ppo.hypervla_train == HyperVlaTrain::HeadBiases {
            for (name, mut t) in self.checkpoint.vs.variables() {
                if !(name == "log_std" || (name.starts_with("hypernet.heads.") && name.ends_with(".bias"))) {
                    let _ = t.requires_grad_(false);
                }
            }
        }
        Ok(())
    }

    fn actor_vs(&self) -> &nn::VarStore {
        &self.checkpoint.vs
    }

    fn critic_vs(&self) -> &nn::VarStore {
        &self.critic_vs
    }

    fn trained_mut(&mut self) -> (&mut nn::VarStore, &mut nn::VarStore) {
        // The cached episode policies were generated from the weights about to change.
        self.cache = None;
        (&mut self.checkpoint.vs, &mut self.critic_vs)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.checkpoint.save(dir)
    }

    fn behaviour_cloning(
        &mut self,
        demos: &crate::demos::DemoSet,
        config: &crate::config::SftConfig,
        seed: u64,
        log: actors::SftLog<'_>,
        checkpoints: &crate::run::sft_checkpoint::SftCheckpoints,
        group: &dist::ProcessGroup,
    ) -> Result<f64> {
        sft::train(self, demos, config, seed, log, checkpoints, group)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn images(b: i64, seed: i64) -> Tensor {
        tch::manual_seed(seed);
        Tensor::randint(256, [b, 64, 64, 3], (Kind::Uint8, Device::Cpu))
    }

    /// The episode cache: the rollout's log-probs (cached per-episode policies, no gradients)
    /// are what the update's regenerated policies give, and only new episodes regenerate.
    #[test]
    fn cached_episode_policies_score_like_regenerated_ones() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = HyperPolicy::create("hypervla-tiny", dir.path(), 32, Device::Cpu, 1).unwrap();
        tch::no_grad(|| {
            for (name, mut v) in policy.checkpoint.vs.variables() {
                if name.starts_with("hypernet.heads.") && name.ends_with(".weight") {
                    let _ = v.g_add_(&(v.randn_like() * 0.02));
                }
            }
        });
        let ppo = crate::config::TrainConfig::load(None, &[]).unwrap().ppo;
        policy.prepare_for_rl(&ppo, 0).unwrap();
        assert!(policy.vision_frozen());
        let instr = ["pick up the blue can", "open the top drawer", "pick up the blue can"];
        let first = policy.act(&images(3, 2), &instr, &[0, 1, 2], &[true; 3], 1.0, Draws::Global).unwrap();
        // Step 2: env 1 starts a new episode; envs 0 and 2 keep their first-frame context.
        let second =
            policy.act(&images(3, 3), &instr, &[0, 1, 2], &[false, true, false], 1.0, Draws::Global).unwrap();
        let tokens = |a: &actors::Acted| a.observation.episode.as_ref().unwrap().image_tokens.shallow_clone();
        assert!(tokens(&second).get(0).equal(&tokens(&first).get(0)));
        assert!(!tokens(&second).get(1).equal(&tokens(&first).get(1)));
        let scored = policy.score(&second.observation, &instr, &second.action, 1.0).unwrap();
        let diff = (&scored.logp - &second.logp).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "rollout and update log-probs differ by {diff}");
        scored.logp.sum(Kind::Float).backward();
        let trained = policy.checkpoint.vs.variables();
        assert!(trained["log_std"].grad().defined());
        assert!(!trained.iter().any(|(n, t)| HyperVla::is_vision_variable(n) && t.grad().defined()));
        // Decoded actions are in range, with the gripper at ±1.
        for a in policy.decode_actions(&second.action, &[""; 3]).unwrap() {
            assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)) && a[6].abs() == 1.0, "{a:?}");
        }
        let v = policy.values(&images(2, 4), &instr[..2], &[2, 0]).unwrap();
        assert_eq!(v.size(), [2]);
    }

    /// Correlated exploration: each env carries its noise state n = (a - μ) / σ from step to
    /// step, a new episode starts a fresh one, and the update scores the stored actions given
    /// the stored states exactly as the rollout sampled them.
    #[test]
    fn correlated_noise_state_is_carried_per_env_and_scored() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = HyperPolicy::create("hypervla-tiny", dir.path(), 32, Device::Cpu, 1).unwrap();
        policy.set_noise_correlation(0.9);
        let ppo = crate::config::TrainConfig::load(None, &[]).unwrap().ppo;
        policy.prepare_for_rl(&ppo, 0).unwrap();
        let instr = ["pick up the blue can", "open the top drawer", "pick up the blue can"];
        let first = policy.act(&images(3, 2), &instr, &[0, 1, 2], &[true; 3], 1.0, Draws::Global).unwrap();
        let second =
            policy.act(&images(3, 3), &instr, &[0, 1, 2], &[false, true, false], 1.0, Draws::Global).unwrap();
        // The first step's standardised noise, from its own policy and patches.
        let context = |a: &actors::Acted| {
            let c = a.observation.episode.as_ref().unwrap();
            (c.image_tokens.shallow_clone(), c.noise.shallow_clone())
        };
        let VisionInput::Patches(first_patches) = &first.observation.vision else { panic!("frozen vision") };
        let weights = tch::no_grad(|| policy.generate(&instr, &context(&first).0)).unwrap();
        let head = policy.model().step(&weights, first_patches).head;
        let mean = head.select(1, 0).narrow(1, 0, 6);
        let sigma = policy.model().log_std.exp();
        let carried = (first.action.narrow(1, 0, 6) - mean) / sigma;
        for env in [0, 2] {
            let diff = (context(&second).1.get(env) - carried.get(env)).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "env {env}: stored noise state off by {diff}");
        }
        assert!(
            !context(&second).1.get(1).allclose(&carried.get(1), 1e-3, 1e-3, false),
            "a new episode restarts"
        );
        let scored = policy.score(&second.observation, &instr, &second.action, 1.0).unwrap();
        let diff = (&scored.logp - &second.logp).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "rollout and update log-probs differ by {diff}");
        let white = Observation {
            vision: VisionInput::Patches(match &second.observation.vision {
                VisionInput::Patches(p) => p.shallow_clone(),
                VisionInput::Images(_) => panic!("frozen vision"),
            }),
            episode: Some(EpisodeContext {
                image_tokens: context(&second).0,
                noise: context(&second).1.zeros_like(),
            }),
        };
        let unconditioned = policy.score(&white, &instr, &second.action, 1.0).unwrap();
        assert!((&unconditioned.logp - &second.logp).abs().max().double_value(&[]) > 0.1);
        // White noise keeps no state.
        policy.set_noise_correlation(0.0);
        let third = policy.act(&images(3, 5), &instr, &[0, 1, 2], &[true; 3], 1.0, Draws::Global).unwrap();
        assert_eq!(context(&third).1.abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    /// `ppo.hypervla_train = "head_biases"`: the update's gradient reaches the heads' biases and
    /// log σ only; the heads' weights, the context encoder and the vision get none.
    #[test]
    fn head_bias_training_leaves_the_rest_of_the_hypernetwork_alone() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = HyperPolicy::create("hypervla-tiny", dir.path(), 32, Device::Cpu, 1).unwrap();
        let mut ppo = crate::config::TrainConfig::load(None, &[]).unwrap().ppo;
        ppo.hypervla_train = HyperVlaTrain::HeadBiases;
        policy.prepare_for_rl(&ppo, 0).unwrap();
        let instr = ["pick up the blue can", "open the top drawer"];
        let acted = policy.act(&images(2, 5), &instr, &[0, 1], &[true; 2], 1.0, Draws::Global).unwrap();
        let scored = policy.score(&acted.observation, &instr, &acted.action, 1.0).unwrap();
        scored.logp.sum(Kind::Float).backward();
        let vars = policy.checkpoint.vs.variables();
        let with_grad: Vec<&String> =
            vars.iter().filter(|(_, t)| t.grad().defined()).map(|(n, _)| n).collect();
        assert!(with_grad.contains(&&"log_std".to_string()), "{with_grad:?}");
        let biases = vars.keys().filter(|n| n.starts_with("hypernet.heads.") && n.ends_with(".bias")).count();
        assert!(biases > 0);
        assert_eq!(with_grad.len(), biases + 1, "only the head biases and log σ: {with_grad:?}");
        assert!(with_grad
            .iter()
            .all(|n| *n == "log_std" || (n.starts_with("hypernet.heads.") && n.ends_with(".bias"))));
    }
}
