//! OpenVLA's action tokenizer: 256 uniform bins on [-1, 1] mapped onto the last 256 ids of the
//! Llama tokenizer (ids 31744..=31999), plus un-normalisation and LIBERO gripper handling.
//!
//! Arithmetic follows the reference numpy code operation by operation (f64), so encode/decode
//! agree bit-for-bit with it, including `np.digitize` at the bin edges.
use anyhow::{ensure, Result};

use crate::config::ActionStats;

#[derive(Debug, Clone)]
pub struct ActionTokenizer {
    /// Vocabulary of the text tokenizer (32000), not the padded embedding rows.
    pub vocab_size: i64,
    pub bins: Vec<f64>,
    pub bin_centers: Vec<f64>,
}

impl ActionTokenizer {
    pub fn new(vocab_size: i64, n_bins: usize) -> ActionTokenizer {
        // np.linspace(-1, 1, n): i * step + start, last element exactly `stop`.
        let step = 2.0 / (n_bins as f64 - 1.0);
        let mut bins: Vec<f64> = (0..n_bins).map(|i| i as f64 * step + -1.0).collect();
        if let Some(l) = bins.last_mut() {
            *l = 1.0;
        }
        let bin_centers = bins.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        ActionTokenizer { vocab_size, bins, bin_centers }
    }

    /// The OpenVLA-7B tokenizer (32000 ids, 256 bins).
    pub fn openvla() -> ActionTokenizer {
        ActionTokenizer::new(32000, 256)
    }

    /// Lowest action token id (31744 for OpenVLA).
    pub fn first_token_id(&self) -> i64 {
        self.vocab_size - self.bins.len() as i64
    }

    /// token = vocab_size - digitize(clip(a, -1, 1), bins).
    pub fn encode(&self, actions: &[f64]) -> Vec<i64> {
        actions
            .iter()
            .map(|&a| {
                let a = a.clamp(-1.0, 1.0);
                // np.digitize(right=False) on increasing bins = number of bins <= a.
                let d = self.bins.partition_point(|&b| b <= a) as i64;
                self.vocab_size - d
            })
            .collect()
    }

    /// Bin centre of clip(vocab_size - id - 1, 0, n_bins - 2).
    pub fn decode(&self, token_ids: &[i64]) -> Vec<f64> {
        let max = self.bin_centers.len() as i64 - 1;
        token_ids
            .iter()
            .map(|&t| self.bin_centers[(self.vocab_size - t - 1).clamp(0, max) as usize])
            .collect()
    }
}

/// where(mask, 0.5 * (a + 1) * (q99 - q01) + q01, a); a missing mask means all dimensions.
pub fn unnormalize(actions: &[f64], stats: &ActionStats) -> Result<Vec<f64>> {
    let n = actions.len();
    ensure!(
        stats.q01.len() == n && stats.q99.len() == n,
        "action statistics have {} / {} dims (q01 / q99), action has {n}",
        stats.q01.len(),
        stats.q99.len()
    );
    if let Some(m) = &stats.mask {
        ensure!(m.len() == n, "action statistics mask has {} dims, action has {n}", m.len());
    }
    Ok((0..n)
        .map(|i| {
            let on = stats.mask.as_ref().is_none_or(|m| m[i]);
            if on {
                0.5 * (actions[i] + 1.0) * (stats.q99[i] - stats.q01[i]) + stats.q01[i]
            } else {
                actions[i]
            }
        })
        .collect())
}

/// LIBERO post-processing of the last (gripper) dimension, as the OpenVLA LIBERO eval: g in
/// [0, 1] -> sign(2g - 1) (`normalize_gripper_action`, binarized), then -g
/// (`invert_gripper_action`: OpenVLA's +1 = open, LIBERO's -1 = open).
pub fn libero_gripper(action: &mut [f64]) {
    if let Some(g) = action.last_mut() {
        let x = 2.0 * (*g - 0.0) / (1.0 - 0.0) - 1.0;
        // np.sign: 0 stays 0.
        let s = if x > 0.0 {
            1.0
        } else if x < 0.0 {
            -1.0
        } else {
            0.0
        };
        *g = -s;
    }
}

/// Token rows [B, D] (Int64 tensor) -> actions: decoded bin centres, un-normalised with `stats`
/// if given, then LIBERO gripper post-processing if asked.
pub fn actions_from_tokens(
    tokenizer: &ActionTokenizer,
    tokens: &tch::Tensor,
    stats: Option<&ActionStats>,
    libero: bool,
) -> Result<Vec<Vec<f64>>> {
    let (_, d) = tokens.size2().map_err(|e| anyhow::anyhow!("action tokens must be [B, D]: {e}"))?;
    let flat: Vec<i64> =
        Vec::try_from(tokens.to_device(tch::Device::Cpu).to_kind(tch::Kind::Int64).flatten(0, 1))?;
    flat.chunks(d as usize)
        .map(|row| {
            let a = tokenizer.decode(row);
            let mut a = match stats {
                Some(s) => unnormalize(&a, s)?,
                None => a,
            };
            if libero {
                libero_gripper(&mut a);
            }
            Ok(a)
        })
        .collect()
}
