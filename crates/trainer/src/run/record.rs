//! Policy episodes written in the demonstrations' format (`rollout::demos`), so whatever reads
//! demos reads them too: the RPRM trains on them as negative examples (failed rollouts) and the
//! label command plots them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use rollout::demos::{write_episode, write_index, EpisodeData, IndexEntry};
use rollout::VecEnv;

#[derive(Default)]
struct Episode {
    images: Vec<u8>,
    proprio: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
}

/// Collects each env's current episode step by step and writes it when it ends.
pub struct EpisodeRecorder {
    dir: PathBuf,
    image_size: u32,
    proprio_len: usize,
    open: Vec<Episode>,
    index: Vec<IndexEntry>,
}

impl EpisodeRecorder {
    pub fn new(dir: &Path, env: &VecEnv) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let layout = env.layout();
        Ok(Self {
            dir: dir.to_path_buf(),
            image_size: layout.image_size,
            proprio_len: layout.proprio_len,
            open: (0..env.num_envs()).map(|_| Episode::default()).collect(),
            index: Vec::new(),
        })
    }

    /// Env `i`'s observation before it acts (call before `VecEnv::step`).
    pub fn observe(&mut self, env: &VecEnv, i: usize) {
        let obs = env.obs(i);
        let e = &mut self.open[i];
        e.images.extend_from_slice(obs.image);
        e.proprio.extend_from_slice(&obs.proprio[..self.proprio_len]);
    }

    /// The action env `i` took from its last observation and the reward it got.
    pub fn act(&mut self, i: usize, action: &[f32; 7], reward: f32) {
        let e = &mut self.open[i];
        e.actions.extend_from_slice(action);
        e.rewards.push(reward);
    }

    /// Env `i`'s episode ended: written as `<dir>/<task>/<number:04d>.safetensors`.
    pub fn finish(
        &mut self,
        i: usize,
        task: &str,
        instruction: &str,
        seed: u64,
        number: usize,
        success: bool,
    ) -> Result<()> {
        let e = std::mem::take(&mut self.open[i]);
        if e.rewards.is_empty() {
            return Ok(());
        }
        let rel = format!("{task}/{number:04}.safetensors");
        let (suite, _) = task.split_once('/').unwrap_or((task, ""));
        let metadata: HashMap<String, String> = [
            ("task", task.to_string()),
            ("suite", suite.to_string()),
            ("instruction", instruction.to_string()),
            ("success", success.to_string()),
            ("init_state", "random".to_string()),
            ("seed", seed.to_string()),
            ("image_size", self.image_size.to_string()),
            ("noise_std", "0".to_string()),
            ("source", "policy".to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let data = EpisodeData {
            images: &e.images,
            image_hw: self.image_size as usize,
            actions: &e.actions,
            proprio: &e.proprio,
            proprio_len: self.proprio_len,
            rewards: &e.rewards,
            metadata,
        };
        write_episode(&self.dir.join(&rel), &data)?;
        self.index.push(IndexEntry { path: rel, task: task.to_string(), length: e.rewards.len(), success });
        Ok(())
    }

    /// Env `i`'s episode was cut by an env fault: nothing of it is written.
    pub fn discard(&mut self, i: usize) {
        self.open[i] = Default::default();
    }

    /// Writes `index.json` (episodes in path order); returns how many were written.
    pub fn write_index(&mut self) -> Result<usize> {
        self.index.sort_by(|a, b| a.path.cmp(&b.path));
        write_index(&self.dir, &self.index)?;
        Ok(self.index.len())
    }
}
