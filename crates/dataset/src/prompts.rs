//! Prompt batches for in-context training.
//!
//! A prompt of task `i` is `P` of its pairs `(x_1, y_1), ..., (x_P, y_P)` in random order. One
//! forward pass of an in-context model predicts `y_{j+1}` from the prefix of `j` pairs and the
//! query `x_{j+1}`, for every `j = 0..P-1` (the paper's prefixes `P_j`, the empty one included).
//! As in Algorithm 1 the prompt length is drawn per batch (`P = p + 1` with random `p < n`), so
//! a batch stays rectangular.
//!
//! Batch `k` is a pure function of `(seed, k)`: a resumed training run that restarts at batch
//! `k` sees exactly the prompts an uninterrupted run would.

use lilad_systems::rng::{Purpose, stream};
use rand::Rng;
use rand::seq::index;

use crate::pool::TaskPool;

/// How many pairs a prompt has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PrefixLength {
    /// Always `P` pairs.
    Fixed(usize),
    /// `P` uniform in `min..=max`, drawn per batch.
    Uniform {
        /// Shortest prompt.
        min: usize,
        /// Longest prompt.
        max: usize,
    },
}

impl PrefixLength {
    fn max(&self) -> usize {
        match *self {
            PrefixLength::Fixed(p) => p,
            PrefixLength::Uniform { max, .. } => max,
        }
    }

    fn min(&self) -> usize {
        match *self {
            PrefixLength::Fixed(p) => p,
            PrefixLength::Uniform { min, .. } => min,
        }
    }
}

/// One batch of prompts.
///
/// # Shapes
/// - `x`, `y`: `[tasks, pairs, dim]` row-major, `y[b, j] = f_{task_ids[b]}(x[b, j])`.
/// - `task_ids`: `[tasks]`, indices into the pool.
///
/// Output `j` of an in-context model is conditioned on pairs `0..j` (exclusive) and the query
/// `x[b, j]`, and is compared with `y[b, j]`.
#[derive(Clone, Debug, PartialEq)]
pub struct PromptBatch {
    /// Prompts in the batch (`B`).
    pub tasks: usize,
    /// Pairs per prompt (`P`).
    pub pairs: usize,
    /// State dimension (`d`).
    pub dim: usize,
    /// States.
    pub x: Vec<f32>,
    /// Next states.
    pub y: Vec<f32>,
    /// Pool task of each prompt.
    pub task_ids: Vec<usize>,
}

/// Draws prompt batches from a pool.
#[derive(Clone, Debug)]
pub struct PromptSampler<'a> {
    pool: &'a TaskPool,
    task_ids: Vec<usize>,
    tasks_per_batch: usize,
    length: PrefixLength,
    seed: u64,
}

impl<'a> PromptSampler<'a> {
    /// A sampler over all tasks of `pool`.
    ///
    /// # Panics
    /// If the prompt length is 0, exceeds the pool's pairs per task, or `min > max`.
    #[track_caller]
    pub fn new(
        pool: &'a TaskPool,
        tasks_per_batch: usize,
        length: PrefixLength,
        seed: u64,
    ) -> Self {
        assert!(tasks_per_batch > 0, "a batch needs at least one task");
        assert!(
            length.min() >= 1 && length.min() <= length.max(),
            "prompt length needs 1 <= min <= max, got {length:?}"
        );
        assert!(
            length.max() <= pool.pairs_per_task(),
            "prompts of {} pairs need at least that many pairs per task; the pool has {}",
            length.max(),
            pool.pairs_per_task()
        );
        Self {
            pool,
            task_ids: (0..pool.tasks()).collect(),
            tasks_per_batch,
            length,
            seed,
        }
    }

    /// Restricts the sampler to some tasks (a training or validation split).
    #[track_caller]
    pub fn with_tasks(mut self, task_ids: Vec<usize>) -> Self {
        assert!(!task_ids.is_empty(), "a sampler needs at least one task");
        assert!(
            task_ids.iter().all(|&t| t < self.pool.tasks()),
            "task index out of range"
        );
        self.task_ids = task_ids;
        self
    }

    /// Batch number `k`.
    pub fn batch(&self, k: u64) -> PromptBatch {
        let mut rng = stream(self.seed, Purpose::Prompts, k);
        let pairs = match self.length {
            PrefixLength::Fixed(p) => p,
            PrefixLength::Uniform { min, max } => rng.random_range(min..=max),
        };
        let available = self.task_ids.len();
        // Distinct tasks when there are enough, with replacement otherwise.
        let task_ids: Vec<usize> = if self.tasks_per_batch <= available {
            index::sample(&mut rng, available, self.tasks_per_batch)
                .into_iter()
                .map(|i| self.task_ids[i])
                .collect()
        } else {
            (0..self.tasks_per_batch)
                .map(|_| self.task_ids[rng.random_range(0..available)])
                .collect()
        };
        let d = self.pool.dim();
        let mut x = Vec::with_capacity(self.tasks_per_batch * pairs * d);
        let mut y = Vec::with_capacity(self.tasks_per_batch * pairs * d);
        for &t in &task_ids {
            let (xs, ys) = (self.pool.task_states(t), self.pool.task_next_states(t));
            for j in index::sample(&mut rng, self.pool.pairs_per_task(), pairs) {
                x.extend_from_slice(&xs[j * d..(j + 1) * d]);
                y.extend_from_slice(&ys[j * d..(j + 1) * d]);
            }
        }
        PromptBatch {
            tasks: self.tasks_per_batch,
            pairs,
            dim: d,
            x,
            y,
            task_ids,
        }
    }
}
