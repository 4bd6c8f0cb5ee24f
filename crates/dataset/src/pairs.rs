//! State/next-state pairs of one task.
//!
//! A task contributes `N` pairs cut from `R = ceil(N / L)` rollouts of `L = rollout_steps`
//! steps, each from a fresh random initial state: `R L >= N` consecutive pairs `(x_k, x_{k+1})`.
//! A random permutation of those `R L` pairs is drawn first and each pair is written straight to
//! its shuffled slot as it is simulated (slots `>= N` are dropped), so the temporal order is
//! gone, the `N` pairs are a uniform random subset, and memory stays at one trajectory.

use lilad_systems::rng::{Purpose, stream};
use lilad_systems::{SystemSpec, Task};
use rand::seq::SliceRandom;

/// Writes `pairs` shuffled pairs of `task` into `states` and `next_states` (each `[pairs, d]`).
///
/// `seed` and `index` key the random streams (initial states and shuffle), so the same
/// arguments always give the same pairs.
#[track_caller]
pub fn task_pairs(
    spec: &SystemSpec,
    task: &Task,
    seed: u64,
    index: u64,
    rollout_steps: usize,
    states: &mut [f32],
    next_states: &mut [f32],
) {
    let d = spec.dim();
    assert_eq!(
        states.len(),
        next_states.len(),
        "state and next-state buffers differ in length"
    );
    assert_eq!(
        states.len() % d,
        0,
        "pair buffer length {} is not a multiple of d = {d}",
        states.len()
    );
    assert!(rollout_steps > 0, "rollout_steps must be at least 1");
    let pairs = states.len() / d;
    let rollouts = pairs.div_ceil(rollout_steps);
    let total = rollouts * rollout_steps;

    let mut slot: Vec<u32> = (0..total as u32).collect();
    slot.shuffle(&mut stream(seed, Purpose::Shuffle, index));

    let x0s = spec.sample_initial_states(seed, index, rollouts);
    let mut stepper = task.stepper();
    let mut trajectory = vec![0.0f64; (rollout_steps + 1) * d];
    for (r, x0) in x0s.chunks(d).enumerate() {
        task.rollout_into(&mut stepper, x0, &mut trajectory);
        for k in 0..rollout_steps {
            let s = slot[r * rollout_steps + k] as usize;
            if s < pairs {
                let (x, y) = (
                    &trajectory[k * d..(k + 1) * d],
                    &trajectory[(k + 1) * d..(k + 2) * d],
                );
                for (dst, v) in states[s * d..(s + 1) * d].iter_mut().zip(x) {
                    *dst = *v as f32;
                }
                for (dst, v) in next_states[s * d..(s + 1) * d].iter_mut().zip(y) {
                    *dst = *v as f32;
                }
            }
        }
    }
}
