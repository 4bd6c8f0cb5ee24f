//! [`TaskSet`]: the training tasks of a learned baseline, borrowed from a [`TaskPool`] or from
//! any buffers, and the pieces MAML and CVaR share: the state scale, pair sampling and the
//! rollout of a fixed MLP.
//!
//! # Shapes
//!
//! - task `i`: states and next states `[n_i, d]` row-major `f32`.

use lilad_dataset::{EvaluationError, MethodRollout, StateScale, TaskPool};
use lilad_tensor::{Device, Tensor, tensor_from_f32, tensor_to_vec};
use rand::Rng;
use rand::seq::index;

use crate::error::BaselineError;
use crate::mlp::{Mlp, MlpParams};

/// One task's pairs.
#[derive(Clone, Copy, Debug)]
pub struct TaskPairs<'a> {
    /// States `[n, d]`.
    pub x: &'a [f32],
    /// Next states `[n, d]`.
    pub y: &'a [f32],
}

/// The training tasks of a learned baseline.
#[derive(Clone, Debug)]
pub struct TaskSet<'a> {
    dim: usize,
    tasks: Vec<TaskPairs<'a>>,
}

impl<'a> TaskSet<'a> {
    /// Tasks from buffers, each `[n_i, dim]`; checks the shapes and that every value is finite.
    pub fn new(dim: usize, tasks: Vec<TaskPairs<'a>>) -> Result<Self, BaselineError> {
        if dim == 0 {
            return Err(BaselineError::Data("the state dimension is zero".into()));
        }
        if tasks.is_empty() {
            return Err(BaselineError::Data("no training task given".into()));
        }
        for (i, t) in tasks.iter().enumerate() {
            if t.x.len() != t.y.len() || !t.x.len().is_multiple_of(dim) || t.x.is_empty() {
                return Err(BaselineError::Data(format!(
                    "task {i}: states ({}) and next states ({}) are not both [n, {dim}] with n > 0",
                    t.x.len(),
                    t.y.len()
                )));
            }
            if let Some(v) = t.x.iter().chain(t.y).find(|v| !v.is_finite()) {
                return Err(BaselineError::Data(format!(
                    "task {i} holds a non-finite value {v}"
                )));
            }
        }
        Ok(Self { dim, tasks })
    }

    /// Tasks `task_ids` of `pool`.
    pub fn from_pool(pool: &'a TaskPool, task_ids: &[usize]) -> Result<Self, BaselineError> {
        if let Some(&bad) = task_ids.iter().find(|&&i| i >= pool.tasks()) {
            return Err(BaselineError::Data(format!(
                "task index {bad} is out of range: the pool holds {} tasks",
                pool.tasks()
            )));
        }
        let tasks = task_ids
            .iter()
            .map(|&i| TaskPairs {
                x: pool.task_states(i),
                y: pool.task_next_states(i),
            })
            .collect();
        Self::new(pool.dim(), tasks)
    }

    /// State dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of tasks.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    /// Whether there is no task (never, for a set that was built).
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }

    /// Task `i`.
    pub fn task(&self, i: usize) -> TaskPairs<'a> {
        self.tasks[i]
    }

    /// Pairs in task `i`.
    pub fn pairs(&self, i: usize) -> usize {
        self.tasks[i].x.len() / self.dim
    }

    /// The fewest pairs any task holds.
    pub fn min_pairs(&self) -> usize {
        (0..self.len()).map(|i| self.pairs(i)).min().unwrap_or(0)
    }

    /// Root mean square of each coordinate over all states (1 where it is zero), as
    /// [`StateScale::from_pool`] computes it for a whole pool.
    pub fn state_scale(&self) -> StateScale {
        let d = self.dim;
        let mut sums = vec![0f64; d];
        let mut count = 0usize;
        for t in &self.tasks {
            for x in t.x.chunks_exact(d) {
                for (s, v) in sums.iter_mut().zip(x) {
                    *s += f64::from(*v) * f64::from(*v);
                }
                count += 1;
            }
        }
        let scale = sums
            .iter()
            .map(|s| {
                let rms = (s / count as f64).sqrt() as f32;
                if rms.is_finite() && rms > f32::MIN_POSITIVE {
                    rms
                } else {
                    1.0
                }
            })
            .collect();
        StateScale { scale }
    }

    /// `count` distinct pairs of task `i` drawn at random (all of them, shuffled, if it holds
    /// fewer), scaled by `scale`: `(x, y)`, `[count, d]` each.
    pub(crate) fn sample_pairs(
        &self,
        i: usize,
        count: usize,
        scale: &StateScale,
        rng: &mut impl Rng,
    ) -> (Vec<f32>, Vec<f32>) {
        let n = self.pairs(i);
        let d = self.dim;
        let picks = index::sample(rng, n, count.min(n));
        let (mut x, mut y) = (Vec::with_capacity(count * d), Vec::with_capacity(count * d));
        let t = self.tasks[i];
        for j in picks.iter() {
            x.extend_from_slice(&t.x[j * d..(j + 1) * d]);
            y.extend_from_slice(&t.y[j * d..(j + 1) * d]);
        }
        scale.apply(&mut x);
        scale.apply(&mut y);
        (x, y)
    }
}

/// Scaled `[n, d]` tensors of a context, or an error naming `method`.
pub(crate) fn context_tensors(
    method: &str,
    x: &[f32],
    y: &[f32],
    dim: usize,
    scale: &StateScale,
    device: &Device,
) -> Result<(Tensor<2>, Tensor<2>), EvaluationError> {
    if dim != scale.scale.len() {
        return Err(EvaluationError::method(
            method,
            format!(
                "the context has dimension {dim}, the model {}",
                scale.scale.len()
            ),
        ));
    }
    if x.is_empty() || x.len() != y.len() || !x.len().is_multiple_of(dim) {
        return Err(EvaluationError::method(
            method,
            format!(
                "the context's states ({}) and next states ({}) are not both [n, {dim}] with n > 0",
                x.len(),
                y.len()
            ),
        ));
    }
    let n = x.len() / dim;
    let (mut x, mut y) = (x.to_vec(), y.to_vec());
    scale.apply(&mut x);
    scale.apply(&mut y);
    Ok((
        tensor_from_f32(&x, [n, dim], device),
        tensor_from_f32(&y, [n, dim], device),
    ))
}

/// Iterates `x_{t+1} = M_params(x_t)` (in scaled coordinates) from each initial state, for
/// all initial states at once, and returns the rollouts in the original coordinates.
///
/// # Shapes
///
/// - `initial_states`: `[S, d]`
/// - result: `S` rollouts of `[steps + 1, d]`
pub(crate) fn mlp_rollout(
    method: &str,
    mlp: &Mlp,
    params: &MlpParams,
    scale: &StateScale,
    initial_states: &[f64],
    steps: usize,
    device: &Device,
) -> Result<Vec<MethodRollout>, EvaluationError> {
    let d = scale.scale.len();
    if !initial_states.len().is_multiple_of(d) {
        return Err(EvaluationError::method(
            method,
            format!(
                "{} initial-state values are not [S, {d}]",
                initial_states.len()
            ),
        ));
    }
    let count = initial_states.len() / d;
    let mut x: Vec<f32> = initial_states.iter().map(|&v| v as f32).collect();
    scale.apply(&mut x);
    let params = params.inner();
    let mut state = tensor_from_f32(&x, [count, d], &device.clone().inner());
    // trajectory[t] = [S, d] scaled states at step t.
    let mut trajectory = Vec::with_capacity(steps);
    for _ in 0..steps {
        state = mlp.forward_with(&params, state);
        trajectory.push(tensor_to_vec(state.clone()));
    }
    let mut rollouts: Vec<Vec<f64>> = initial_states
        .chunks_exact(d)
        .map(|x0| {
            let mut states = Vec::with_capacity((steps + 1) * d);
            states.extend_from_slice(x0);
            states
        })
        .collect();
    for step in &mut trajectory {
        scale.invert(step);
        for (s, rollout) in rollouts.iter_mut().enumerate() {
            rollout.extend(step[s * d..(s + 1) * d].iter().map(|&v| f64::from(v)));
        }
    }
    Ok(rollouts
        .into_iter()
        .map(|states| MethodRollout {
            states,
            details: None,
        })
        .collect())
}
