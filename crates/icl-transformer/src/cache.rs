//! [`ContextCache`]: a context encoded once, to be queried at any prefix.
//!
//! Encoding a prompt's context runs its tokens through every layer once and
//! keeps, per layer, the tokens' projections (their keys and values). A query against prefix `p`
//! then needs only the first `p` cached tokens of each layer and the pair
//! `p - 1` (which its own token reads), so any number of queries at any
//! prefix cost one pass of the query tokens alone.

use burn::tensor::{Device, Tensor};

use crate::attention::KeyValue;

/// Per-layer projections (keys and values) of a batch of encoded contexts.
///
/// Holds tensors on the model's device; on an autodiff device they keep the
/// graph back to the model's weights and the context inputs.
#[derive(Debug, Clone)]
pub struct ContextCache {
    /// Row `p` is pair `p - 1` as `[x, y]`, row 0 is zeros: the pair read by
    /// a token at prefix `p`. `[batch, pairs + 1, 2 * state_dim]`.
    pub(crate) previous_pairs: Tensor<3>,
    /// Projections of the context tokens, one entry per layer.
    pub(crate) layers: Vec<KeyValue>,
    pub(crate) batch: usize,
    pub(crate) pairs: usize,
}

impl ContextCache {
    /// Number of contexts in the batch.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Number of context pairs encoded; queries may use any prefix `0..=pairs()`
    /// (up to the model's `max_context`).
    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// The device the cached tensors live on.
    pub fn device(&self) -> Device {
        self.previous_pairs.device()
    }

    /// The precision the context was encoded in (that of the context's states).
    pub fn dtype(&self) -> burn::tensor::DType {
        self.previous_pairs.dtype()
    }

    /// The same cache cut off from the autodiff graph: queries against it
    /// still differentiate with respect to the queries and the model's
    /// weights, but no gradient flows back into the context encoding.
    pub fn detach(self) -> Self {
        Self {
            previous_pairs: self.previous_pairs.detach(),
            layers: self
                .layers
                .into_iter()
                .map(|kv| KeyValue {
                    qkv: kv.qkv.detach(),
                })
                .collect(),
            ..self
        }
    }
}
