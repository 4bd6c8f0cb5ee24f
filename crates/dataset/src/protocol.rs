//! The paper's test protocol.
//!
//! For a system: `T` test tasks (5 in the paper) drawn with the test seed, which differs from
//! the pool's; `S` fixed initial states (4 in the paper), the same for every test task; for each
//! task and initial state the ground-truth rollout of `horizon` steps; and for each task a
//! test-time context of `n` pairs from that task's own data, cut and shuffled exactly as pool
//! pairs are. Every method is evaluated against this one structure.

use lilad_systems::{SystemSpec, rollout_tasks};
use serde::Serialize;

use crate::evaluation::euclidean_norm;
use crate::pairs::task_pairs;

/// Index of the initial-state stream used for sampled test initial states; task contexts use
/// indices `0..T` of the same seed.
const INITIAL_STATE_STREAM: u64 = u64::MAX;

/// One test-time task.
///
/// # Shapes
/// - `context_x`, `context_y`: `[n, d]` (`f32`, as models see them).
/// - `ground_truth`: `[S, horizon + 1, d]` (`f64`), rollout `s` starting at initial state `s`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TestTask {
    /// Parameters of the task.
    pub params: Vec<f64>,
    /// Context states.
    pub context_x: Vec<f32>,
    /// Context next states.
    pub context_y: Vec<f32>,
    /// Ground-truth rollouts.
    pub ground_truth: Vec<f64>,
}

/// The test protocol of one system.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TestProtocol {
    /// System name.
    pub system: String,
    /// State dimension `d`.
    pub dim: usize,
    /// Steps of each rollout.
    pub horizon: usize,
    /// Pairs in each context `n`.
    pub context_pairs: usize,
    /// Initial states `[S, d]`.
    pub initial_states: Vec<f64>,
    /// Test tasks.
    pub tasks: Vec<TestTask>,
}

impl TestProtocol {
    /// The protocol as the system's `[test]` table defines it.
    pub fn new(spec: &SystemSpec) -> Self {
        Self::with_context_pairs(spec, spec.test.context_pairs)
    }

    /// The protocol with another context size (the tasks and initial states do not change).
    pub fn with_context_pairs(spec: &SystemSpec, context_pairs: usize) -> Self {
        Self::from_initial_states(spec, context_pairs, Self::box_initial_states(spec))
    }

    /// The out-of-box protocol: the same test tasks and contexts as
    /// [`with_context_pairs`](Self::with_context_pairs), rolled out from its initial states
    /// moved out of the training box ([`SystemSpec::out_of_box_initial_states`], the factor
    /// `test.ood_scale`). The ground truth is rolled out anew from them, and need not converge.
    pub fn out_of_box(spec: &SystemSpec, context_pairs: usize) -> Self {
        let initial_states = spec.out_of_box_initial_states(&Self::box_initial_states(spec));
        Self::from_initial_states(spec, context_pairs, initial_states)
    }

    /// The test initial states the system's `[test]` table gives or samples, `[S, d]`.
    fn box_initial_states(spec: &SystemSpec) -> Vec<f64> {
        let t = &spec.test;
        if t.initial_states.is_empty() {
            spec.sample_initial_states(t.seed, INITIAL_STATE_STREAM, t.sampled_initial_states)
        } else {
            t.initial_states.concat()
        }
    }

    /// The protocol of `spec`'s test tasks rolled out from `initial_states` (`[S, d]`).
    pub(crate) fn from_initial_states(
        spec: &SystemSpec,
        context_pairs: usize,
        initial_states: Vec<f64>,
    ) -> Self {
        let t = &spec.test;
        let d = spec.dim();
        let drawn = spec.draw_tasks(t.seed, t.tasks);
        let truth = rollout_tasks(&drawn, &initial_states, spec.horizon);
        let per_task = truth.len() / drawn.len().max(1);
        let tasks = drawn
            .into_iter()
            .zip(truth.chunks(per_task.max(1)))
            .enumerate()
            .map(|(i, (task, ground_truth))| {
                let mut context_x = vec![0f32; context_pairs * d];
                let mut context_y = vec![0f32; context_pairs * d];
                let steps = spec.pool.rollout_steps;
                task_pairs(
                    spec,
                    &task,
                    t.seed,
                    i as u64,
                    steps,
                    &mut context_x,
                    &mut context_y,
                );
                TestTask {
                    ground_truth: ground_truth.to_vec(),
                    params: task.params,
                    context_x,
                    context_y,
                }
            })
            .collect();
        Self {
            system: spec.name.clone(),
            dim: d,
            horizon: spec.horizon,
            context_pairs,
            initial_states,
            tasks,
        }
    }

    /// Number of initial states `S`.
    pub fn initial_state_count(&self) -> usize {
        self.initial_states.len() / self.dim
    }

    /// Initial state `s`, `[d]`.
    pub fn initial_state(&self, s: usize) -> &[f64] {
        &self.initial_states[s * self.dim..(s + 1) * self.dim]
    }

    /// Ground truth of task `task` from initial state `s`, `[horizon + 1, d]`.
    pub fn ground_truth(&self, task: usize, s: usize) -> &[f64] {
        let len = (self.horizon + 1) * self.dim;
        &self.tasks[task].ground_truth[s * len..(s + 1) * len]
    }

    /// How many ground-truth rollouts end within `radius` of the origin, of how many.
    pub fn ground_truth_converged(&self, radius: f64) -> (usize, usize) {
        let total = self.tasks.len() * self.initial_state_count();
        let converged = (0..self.tasks.len())
            .flat_map(|task| (0..self.initial_state_count()).map(move |s| (task, s)))
            .filter(|&(task, s)| {
                let truth = self.ground_truth(task, s);
                let last = &truth[truth.len() - self.dim..];
                euclidean_norm(last) <= radius
            })
            .count();
        (converged, total)
    }
}
