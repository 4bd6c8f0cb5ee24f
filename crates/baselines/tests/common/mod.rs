//! Linear tasks `y = A_i x` for the learned baselines' tests.

#![allow(dead_code)]

use lilad_baselines::{TaskPairs, TaskSet};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// `count` tasks of `pairs` pairs each in dimension 2: `A_i = A_0 + spread N(0, 1)`,
/// `x ~ N(0, I)`, `y = A_i x`. Returns `(x, y)` per task.
pub fn linear_tasks(
    seed: u64,
    count: usize,
    pairs: usize,
    spread: f32,
) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = move || -> f32 { StandardNormal.sample(&mut rng) };
    let a0 = [0.9f32, 0.2, -0.3, 0.8];
    (0..count)
        .map(|_| {
            let a: Vec<f32> = a0.iter().map(|v| v + spread * normal()).collect();
            let x: Vec<f32> = (0..2 * pairs).map(|_| normal()).collect();
            let y = x
                .chunks(2)
                .flat_map(|s| [a[0] * s[0] + a[1] * s[1], a[2] * s[0] + a[3] * s[1]])
                .collect();
            (x, y)
        })
        .collect()
}

/// A [`TaskSet`] borrowing `tasks`.
pub fn task_set(tasks: &[(Vec<f32>, Vec<f32>)]) -> TaskSet<'_> {
    TaskSet::new(2, tasks.iter().map(|(x, y)| TaskPairs { x, y }).collect()).unwrap()
}
