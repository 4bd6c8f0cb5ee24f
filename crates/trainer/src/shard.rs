//! Data-parallel gradients within one step: the batch of prompts is cut into shards, each
//! shard's loss and gradient are computed at the same time on its own thread, and the
//! gradients are summed.
//!
//! Every loss term is a mean over the batch's prompts (and over the same number of prefixes
//! in each), so for shards `s` of `b_s` of the batch's `b` prompts
//!
//! ```text
//! L = sum_s w_s L_s        grad L = sum_s w_s grad L_s        w_s = b_s / b
//! ```
//!
//! where `L_s` is the same mean over shard `s` alone. The sum equals the one-graph gradient up
//! to floating-point rounding; the shards are summed in their order, so a run gives the same
//! numbers whatever the number of threads.
//!
//! Each shard works on a [fork](burn::module::Module::fork) of the models: the same weights and
//! parameter ids under fresh autodiff leaves, so the shards record disjoint graphs whose
//! backward passes do not wait for each other. Why it pays on a CPU: burn's CPU backends run
//! element-wise kernels on the calling thread and parallelise only large matrix products, so
//! one graph keeps a single core busy for about half of a step (docs/notes/2026-12-18-performance-history.md).

use std::ops::Range;

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use lilad_tensor::Tensor;
use rayon::prelude::*;

/// One shard of a batch: a run of consecutive prompts and its weight in the batch's mean.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchShard {
    /// The prompts of the shard, as indices into the batch.
    pub prompts: Range<usize>,
    /// `b_s / b`: the shard's share of the batch's prompts.
    pub weight: f64,
}

impl BatchShard {
    /// The shard's prompts of a `[batch, ...]` tensor.
    ///
    /// # Shapes
    ///
    /// - tensor: `[batch, pairs, dim]`
    /// - output: `[prompts.len(), pairs, dim]`
    pub fn of(&self, tensor: &Tensor<3>) -> Tensor<3> {
        tensor
            .clone()
            .narrow(0, self.prompts.start, self.prompts.len())
    }
}

/// `batch` prompts cut into `min(shards, batch)` runs of consecutive prompts whose sizes differ
/// by at most one (the first `batch % shards` shards are the larger).
///
/// `shards = 0` counts as one shard.
pub fn batch_shards(batch: usize, shards: usize) -> Vec<BatchShard> {
    let count = shards.clamp(1, batch.max(1));
    let (base, larger) = (batch / count, batch % count);
    let mut start = 0;
    (0..count)
        .map(|s| {
            let len = base + usize::from(s < larger);
            let shard = BatchShard {
                prompts: start..start + len,
                weight: len as f64 / batch.max(1) as f64,
            };
            start += len;
            shard
        })
        .collect()
}

/// Runs `shard_step` on every shard in parallel and sums the gradients it returns.
///
/// `shard_step` computes shard `s`'s loss on its own forks of the models, multiplies it by
/// `s.weight` before the backward pass, and returns that pass's gradients of the trained
/// model together with whatever it measured (`T`). The gradients are summed in shard order and
/// keyed by `model`'s parameters (the forks share its parameter ids); the measurements come
/// back in shard order.
pub fn sum_gradients<M, T, E>(
    model: &M,
    shards: &[BatchShard],
    shard_step: impl Fn(&BatchShard) -> Result<(GradientsParams, T), E> + Sync,
) -> Result<(GradientsParams, Vec<T>), E>
where
    M: Module,
    T: Send,
    E: Send,
{
    let parts = shards
        .par_iter()
        .map(&shard_step)
        .collect::<Result<Vec<_>, E>>()?;
    let mut sum = GradientsAccumulator::<M>::new();
    let mut measured = Vec::with_capacity(parts.len());
    for (grads, values) in parts {
        sum.accumulate(model, grads);
        measured.push(values);
    }
    Ok((sum.grads(), measured))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn shards_cover_the_batch_in_order_with_weights_summing_to_one(
            batch in 1usize..200,
            shards in 0usize..20,
        ) {
            let cut = batch_shards(batch, shards);
            prop_assert_eq!(cut.len(), shards.clamp(1, batch));
            let mut next = 0;
            for shard in &cut {
                prop_assert_eq!(shard.prompts.start, next);
                prop_assert!(!shard.prompts.is_empty());
                prop_assert!((shard.weight - shard.prompts.len() as f64 / batch as f64).abs() < 1e-15);
                next = shard.prompts.end;
            }
            prop_assert_eq!(next, batch);
            let sizes: Vec<usize> = cut.iter().map(|s| s.prompts.len()).collect();
            prop_assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1);
            prop_assert!((cut.iter().map(|s| s.weight).sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }
}
