//! Demonstrations (format `vla_rl_envs.demos.v1`, envs/README.md) as SFT samples: one per step,
//! the observed image, the instruction and the 7 action tokens of the expert's action.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use openvla::config::ActionStats;
use openvla::ActionTokenizer;
use safetensors::SafeTensors;
use serde::Deserialize;
use tch::{Kind, Tensor};

#[derive(Deserialize)]
struct Index {
    format: String,
    episodes: Vec<IndexEntry>,
}

#[derive(Deserialize)]
struct IndexEntry {
    path: String,
    task: String,
    success: bool,
}

/// All steps of the successful episodes of a demo folder.
pub struct DemoSet {
    /// uint8 [N, H, W, 3].
    pub images: Tensor,
    /// f32 [N, 7], in the environment's action units.
    pub actions: Tensor,
    /// Instruction of each sample, as an index into `instructions`.
    pub instruction_ids: Vec<usize>,
    pub instructions: Vec<String>,
    pub episodes: usize,
}

impl DemoSet {
    pub fn load(dir: &Path) -> Result<Self> {
        let index_path = dir.join("index.json");
        let index: Index = serde_json::from_str(
            &std::fs::read_to_string(&index_path)
                .with_context(|| format!("reading {}", index_path.display()))?,
        )
        .with_context(|| format!("parsing {}", index_path.display()))?;
        ensure!(
            index.format == "vla_rl_envs.demos.v1",
            "{}: unknown format {:?}",
            index_path.display(),
            index.format
        );
        let (mut images, mut actions, mut instruction_ids) = (Vec::new(), Vec::new(), Vec::new());
        let mut instructions: Vec<String> = Vec::new();
        let mut episodes = 0;
        for entry in index.episodes.iter().filter(|e| e.success) {
            let path = dir.join(&entry.path);
            let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            let (_, metadata) = SafeTensors::read_metadata(&bytes)
                .with_context(|| format!("{}: not a safetensors file", path.display()))?;
            let file =
                SafeTensors::deserialize(&bytes).with_context(|| format!("{}: corrupt", path.display()))?;
            let instruction = metadata
                .metadata()
                .as_ref()
                .and_then(|m| m.get("instruction").cloned())
                .with_context(|| format!("{}: no instruction in the metadata", path.display()))?;
            let image = tensor(&file, "images", Kind::Uint8, &path)?;
            let action = tensor(&file, "actions", Kind::Float, &path)?;
            let steps = image.size()[0];
            ensure!(
                action.size() == [steps, 7],
                "{}: actions {:?} for {steps} images",
                path.display(),
                action.size()
            );
            if action.isfinite().logical_not().any().int64_value(&[]) != 0 {
                bail!("{} (task {}): actions contain NaN or Inf", path.display(), entry.task);
            }
            let id = match instructions.iter().position(|i| *i == instruction) {
                Some(id) => id,
                None => {
                    instructions.push(instruction);
                    instructions.len() - 1
                }
            };
            instruction_ids.extend(std::iter::repeat_n(id, steps as usize));
            images.push(image);
            actions.push(action);
            episodes += 1;
        }
        if episodes == 0 {
            bail!("{}: no successful episodes", dir.display());
        }
        Ok(Self {
            images: Tensor::cat(&images, 0),
            actions: Tensor::cat(&actions, 0),
            instruction_ids,
            instructions,
            episodes,
        })
    }

    pub fn len(&self) -> usize {
        self.instruction_ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.instruction_ids.is_empty()
    }

    /// q01/q99 of each action dimension (OpenVLA's normalisation statistics); the gripper (last
    /// dimension) is not normalised.
    pub fn action_stats(&self) -> ActionStats {
        let quantile = |q: f64| -> Vec<f64> {
            let qs = self.actions.quantile_scalar(q, 0, false, "linear");
            Vec::<f64>::try_from(qs.to_kind(Kind::Double)).expect("7 floats")
        };
        ActionStats {
            q01: quantile(0.01),
            q99: quantile(0.99),
            mask: Some(vec![true, true, true, true, true, true, false]),
            extra: BTreeMap::new(),
        }
    }

    /// The 7 action tokens of every sample, [N, 7] int64.
    pub fn action_tokens(&self, stats: &ActionStats, tokenizer: &ActionTokenizer) -> Result<Tensor> {
        let actions = Vec::<f32>::try_from(self.actions.flatten(0, -1))?;
        let tokens: Vec<i64> = actions
            .chunks(7)
            .flat_map(|a| {
                let a: Vec<f64> = a.iter().map(|&x| f64::from(x)).collect();
                tokenizer.encode(&normalize(&a, stats))
            })
            .collect();
        Ok(Tensor::from_slice(&tokens).view([-1, 7]))
    }
}

/// Inverse of `openvla::unnormalize`: OpenVLA's `2 (a - q01) / (q99 - q01 + 1e-8) - 1`, clipped
/// to [-1, 1], on the dimensions the mask selects.
pub fn normalize(action: &[f64], stats: &ActionStats) -> Vec<f64> {
    action
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            let on = stats.mask.as_ref().is_none_or(|m| m[i]);
            if on {
                (2.0 * (a - stats.q01[i]) / (stats.q99[i] - stats.q01[i] + 1e-8) - 1.0).clamp(-1.0, 1.0)
            } else {
                a
            }
        })
        .collect()
}

fn tensor(file: &SafeTensors<'_>, name: &str, kind: Kind, path: &Path) -> Result<Tensor> {
    let view = file.tensor(name).with_context(|| format!("{}: no tensor `{name}`", path.display()))?;
    let expected = match kind {
        Kind::Uint8 => safetensors::Dtype::U8,
        _ => safetensors::Dtype::F32,
    };
    ensure!(
        view.dtype() == expected,
        "{}: `{name}` is {:?}, expected {expected:?}",
        path.display(),
        view.dtype()
    );
    let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
    Ok(Tensor::from_data_size(view.data(), &shape, kind))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_inverts_unnormalize_inside_the_range() {
        let stats = ActionStats {
            q01: vec![-0.5, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0],
            q99: vec![0.5, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            mask: Some(vec![true, true, true, true, true, true, false]),
            extra: BTreeMap::new(),
        };
        let a = [0.25, 1.5, -0.3, 0.0, 0.0, 0.0, -1.0];
        let back = openvla::unnormalize(&normalize(&a, &stats), &stats).unwrap();
        for (x, y) in a.iter().zip(&back) {
            assert!((x - y).abs() < 1e-6, "{a:?} -> {back:?}");
        }
    }
}
