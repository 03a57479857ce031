//! Supervised data parallelism (SFT, the RPRM): every rank holds the whole data set and draws
//! each optimiser step's global batch exactly as one process does (same generator, same
//! indices); rank r takes a contiguous slice of those indices ([`BatchShard`]), the ranks
//! average their gradients before clipping ([`ProcessGroup::mean_gradients`]), and every rank
//! takes the step one process takes on the whole batch.

use anyhow::{ensure, Context, Result};
use tch::{nn, Tensor};

use crate::{ProcessGroup, ReduceOp};

/// Rank `rank`'s contiguous slice `start..end` of a global batch of `global` samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchShard {
    pub start: usize,
    pub end: usize,
    pub global: usize,
    pub ranks: usize,
}

impl BatchShard {
    /// Near-equal slices in rank order, the first `global % ranks` ranks one sample more (equal
    /// when the batch size divides over the ranks, as [`check_batch_size`] requires of a full
    /// batch; a data set smaller than the batch size gives a shorter, maybe uneven, batch).
    pub fn new(global: usize, rank: usize, ranks: usize) -> Self {
        let (base, extra) = (global / ranks, global % ranks);
        let start = rank * base + rank.min(extra);
        let end = start + base + usize::from(rank < extra);
        Self { start, end, global, ranks }
    }

    /// The whole batch (one process).
    pub fn all(global: usize) -> Self {
        Self::new(global, 0, 1)
    }

    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }

    /// This rank's part of the batch's indices.
    pub fn take<'a, T>(&self, batch: &'a [T]) -> &'a [T] {
        &batch[self.start..self.end]
    }

    /// The factor of this rank's mean loss (a mean over its samples, each of the same size)
    /// whose gradient, averaged over the ranks, is the gradient of the global batch's mean:
    /// n_r·W/N, exactly 1 for equal slices.
    pub fn loss_scale(&self) -> f64 {
        (self.len() * self.ranks) as f64 / self.global as f64
    }

    /// Back-propagates this rank's mean loss scaled by [`Self::loss_scale`] (unscaled when that
    /// is 1, so one process's gradients are bit for bit what they were without ranks).
    pub fn backward(&self, loss: &Tensor) {
        let scale = self.loss_scale();
        if scale == 1.0 {
            loss.backward()
        } else {
            (loss * scale).backward()
        }
    }

    /// The weight n_r/N of this rank's mean of a statistic in the global batch's mean.
    pub fn weight(&self) -> f64 {
        self.len() as f64 / self.global as f64
    }
}

/// A global batch of `batch_size` (the config key `field`) over `ranks` ranks, drawn from
/// `available` samples: the batch size must divide over the ranks, and every rank must get at
/// least one sample of a batch cut short by a small data set.
pub fn check_batch_size(field: &str, batch_size: usize, available: usize, ranks: usize) -> Result<()> {
    ensure!(
        batch_size.is_multiple_of(ranks),
        "{field} = {batch_size} does not divide over {ranks} ranks: it is the global batch, each rank \
         takes {field} / {ranks} of it; choose a multiple of {ranks}"
    );
    ensure!(
        batch_size.min(available) >= ranks,
        "{field} = {batch_size} from {available} samples: a batch of {} cannot give each of {ranks} \
         ranks a sample",
        batch_size.min(available)
    );
    Ok(())
}

/// The gradients an optimiser over `stores` steps with: the trainable variables that hold one,
/// store by store, each in name order (the same list on every rank: the same model and loss).
pub fn gradients(stores: &[&nn::VarStore]) -> Vec<Tensor> {
    let mut out = Vec::new();
    for vs in stores {
        let mut vars: Vec<(String, Tensor)> =
            vs.variables().into_iter().filter(|(_, t)| t.requires_grad() && t.grad().defined()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        out.extend(vars.into_iter().map(|(_, t)| t.grad()));
    }
    out
}

impl ProcessGroup {
    /// Averages the gradients of `stores`' trainable variables over the ranks, in place (flat
    /// buckets), after checking every rank reduces the same number of elements; `what` names
    /// the training in errors. No-op for one process.
    pub fn mean_gradients(&self, stores: &[&nn::VarStore], what: &str) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        let grads = gradients(stores);
        let numel: usize = grads.iter().map(Tensor::numel).sum();
        self.ensure_same(((grads.len() as u64) << 40) ^ numel as u64, &format!("{what}'s gradient list"))?;
        self.all_reduce_mean(&grads).with_context(|| format!("all-reducing {what}'s gradients"))
    }

    /// The global batch's means of per-rank means `values`, each rank's weighted by its share
    /// (`BatchShard::weight`), in place. No-op for one process.
    pub fn global_means(&self, values: &mut [f64], shard: &BatchShard) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        let w = shard.weight();
        values.iter_mut().for_each(|v| *v *= w);
        self.all_reduce_f64(values, ReduceOp::Sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_batch_in_order_and_scale_to_its_mean() {
        for (global, ranks) in [(8, 2), (7, 2), (5, 3), (4, 4), (6, 1)] {
            let shards: Vec<BatchShard> = (0..ranks).map(|r| BatchShard::new(global, r, ranks)).collect();
            assert_eq!(shards[0].start, 0);
            assert_eq!(shards[ranks - 1].end, global);
            assert!(shards.windows(2).all(|w| w[0].end == w[1].start));
            let lens: Vec<usize> = shards.iter().map(BatchShard::len).collect();
            assert!(lens.iter().max().unwrap() - lens.iter().min().unwrap() <= 1, "{lens:?}");
            // The mean over ranks of scale_r · mean_r is the mean over the whole batch.
            let x: Vec<f64> = (0..global).map(|i| (i * i) as f64).collect();
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            let reduced =
                shards.iter().map(|s| s.loss_scale() * mean(s.take(&x))).sum::<f64>() / ranks as f64;
            assert!((reduced - mean(&x)).abs() < 1e-12, "{global} over {ranks}: {reduced} vs {}", mean(&x));
            let w: f64 = shards.iter().map(BatchShard::weight).sum();
            assert!((w - 1.0).abs() < 1e-12);
            if global.is_multiple_of(ranks) {
                assert!(shards.iter().all(|s| s.loss_scale() == 1.0));
            }
        }
        assert_eq!(BatchShard::all(5), BatchShard { start: 0, end: 5, global: 5, ranks: 1 });
    }

    #[test]
    fn the_batch_size_must_divide_over_the_ranks() {
        assert!(check_batch_size("sft.batch_size", 8, 100, 2).is_ok());
        let e = check_batch_size("sft.batch_size", 6, 100, 4).unwrap_err().to_string();
        assert!(e.contains("sft.batch_size = 6 does not divide over 4 ranks"), "{e}");
        let e = check_batch_size("rprm.train.batch_size", 8, 3, 4).unwrap_err().to_string();
        assert!(e.contains("from 3 samples"), "{e}");
    }
}
