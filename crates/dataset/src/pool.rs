//! The multi-task pool: `M` parameter draws, `N` shuffled pairs each, `f32`.

use std::path::Path;

use lilad_systems::SystemSpec;
use rayon::prelude::*;

use crate::error::PoolError;
use crate::format::{self, PoolHeader, PoolWriter, RecordedHeader};
use crate::pairs::task_pairs;
use crate::recorded::{RecordedTask, Trajectory};

/// Sizes and seed of a pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PoolConfig {
    /// Number of parameter draws `M`.
    pub tasks: usize,
    /// Pairs per task `N`.
    pub pairs_per_task: usize,
    /// Pairs each rollout contributes.
    pub rollout_steps: usize,
    /// Seed: parameters of task `i` and its pairs come from streams keyed by it.
    pub seed: u64,
}

impl PoolConfig {
    /// The defaults of a system's `[pool]` table (the paper's Table 2 sizes).
    pub fn from_spec(spec: &SystemSpec) -> Self {
        let p = &spec.pool;
        Self {
            tasks: p.tasks,
            pairs_per_task: p.pairs_per_task,
            rollout_steps: p.rollout_steps,
            seed: p.seed,
        }
    }

    /// Bytes the pool's data take in memory (and, within a few kilobytes, on disk).
    pub fn data_bytes(&self, dim: usize) -> u64 {
        8 * (self.tasks as u64) * (self.pairs_per_task as u64) * dim as u64
    }
}

/// A pool of state/next-state pairs of `M` tasks.
///
/// # Shapes
/// `states` and `next_states` are `[M, N, d]` row-major; pair `j` of task `i` is
/// `(states[i, j, :], next_states[i, j, :])` with `next_states[i, j] = f_i(states[i, j])`.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskPool {
    pub(crate) header: PoolHeader,
    pub(crate) states: Vec<f32>,
    pub(crate) next_states: Vec<f32>,
    /// Held-out tasks of a recorded pool, as trajectories (empty for a generated pool).
    pub(crate) held_out: Vec<RecordedTask>,
}

/// A stable fingerprint of a system definition (CRC-32 of its canonical JSON).
pub(crate) fn fingerprint(spec: &SystemSpec) -> String {
    let json = serde_json::to_vec(spec).expect("a system spec serialises");
    format!("{:08x}", crc32fast::hash(&json))
}

fn header_for(spec: &SystemSpec, config: &PoolConfig) -> PoolHeader {
    assert!(
        config.tasks > 0 && config.pairs_per_task > 0 && config.rollout_steps > 0,
        "pool sizes must be positive"
    );
    PoolHeader {
        system: spec.name.clone(),
        spec_fingerprint: fingerprint(spec),
        dim: spec.dim(),
        tasks: config.tasks,
        pairs_per_task: config.pairs_per_task,
        rollout_steps: config.rollout_steps,
        seed: config.seed,
        parameter_names: spec.parameters.names.clone(),
        parameters: spec
            .draw_tasks(config.seed, config.tasks)
            .into_iter()
            .map(|t| t.params)
            .collect(),
        recorded: None,
    }
}

/// The fingerprint of a pool made from recorded pairs rather than a system definition.
pub const RECORDED_FINGERPRINT: &str = "recorded";

impl TaskPool {
    /// A pool of `M` tasks from recorded pairs whose parameters are unknown: `states` and
    /// `next_states` are `[M, pairs_per_task, dim]`, `next_states[i, j]` the state that
    /// followed `states[i, j]` in task `i`.
    ///
    /// # Shapes
    /// - states, next_states: `[M, pairs_per_task, dim]` row-major
    pub fn from_pairs(
        system: &str,
        dim: usize,
        pairs_per_task: usize,
        states: Vec<f32>,
        next_states: Vec<f32>,
    ) -> Result<Self, PoolError> {
        let invalid = |detail: String| PoolError::InvalidPairs {
            system: system.to_string(),
            detail,
        };
        let per_task = dim * pairs_per_task;
        if per_task == 0 {
            return Err(invalid(format!(
                "dim ({dim}) and pairs_per_task ({pairs_per_task}) must be at least 1"
            )));
        }
        if states.len() != next_states.len() || !states.len().is_multiple_of(per_task) {
            return Err(invalid(format!(
                "{} state values and {} next-state values are not both a whole number of tasks \
                 of {pairs_per_task} pairs of {dim}-dimensional states",
                states.len(),
                next_states.len()
            )));
        }
        let tasks = states.len() / per_task;
        if tasks == 0 {
            return Err(invalid("no pairs".into()));
        }
        for (values, what) in [(&states, "state"), (&next_states, "next state")] {
            if let Some(at) = values.iter().position(|v| !v.is_finite()) {
                return Err(invalid(format!(
                    "task {}, pair {}, {what} coordinate {} is not finite ({})",
                    at / per_task,
                    (at % per_task) / dim,
                    at % dim,
                    values[at]
                )));
            }
        }
        Ok(Self {
            header: PoolHeader {
                system: system.to_string(),
                spec_fingerprint: RECORDED_FINGERPRINT.to_string(),
                dim,
                tasks,
                pairs_per_task,
                rollout_steps: 1,
                seed: 0,
                parameter_names: Vec::new(),
                parameters: vec![Vec::new(); tasks],
                recorded: None,
            },
            states,
            next_states,
            held_out: Vec::new(),
        })
    }

    /// Generates a pool in memory, tasks in parallel. `progress` is called once per finished task.
    pub fn generate(spec: &SystemSpec, config: &PoolConfig, progress: impl Fn() + Sync) -> Self {
        let header = header_for(spec, config);
        let per_task = config.pairs_per_task * spec.dim();
        let mut states = vec![0f32; config.tasks * per_task];
        let mut next_states = vec![0f32; config.tasks * per_task];
        let tasks = spec.draw_tasks(config.seed, config.tasks);
        states
            .par_chunks_mut(per_task)
            .zip(next_states.par_chunks_mut(per_task))
            .zip(tasks.par_iter())
            .enumerate()
            .for_each(|(i, ((x, y), task))| {
                task_pairs(
                    spec,
                    task,
                    config.seed,
                    i as u64,
                    config.rollout_steps,
                    x,
                    y,
                );
                progress();
            });
        Self {
            header,
            states,
            next_states,
            held_out: Vec::new(),
        }
    }

    /// Generates a pool straight into a file, a few tasks at a time, so the pool is never
    /// held in memory. The file appears at `path` only once it is complete.
    pub fn generate_to_file(
        spec: &SystemSpec,
        config: &PoolConfig,
        path: &Path,
        progress: impl Fn() + Sync,
    ) -> Result<(), PoolError> {
        let header = header_for(spec, config);
        let mut writer = PoolWriter::create(path, &header)?;
        let tasks = spec.draw_tasks(config.seed, config.tasks);
        let per_task = config.pairs_per_task * spec.dim();
        let window = rayon::current_num_threads().max(1);
        let mut buffers =
            vec![(vec![0f32; per_task], vec![0f32; per_task]); window.min(config.tasks)];
        for start in (0..config.tasks).step_by(window) {
            let end = (start + window).min(config.tasks);
            buffers[..end - start]
                .par_iter_mut()
                .enumerate()
                .for_each(|(k, (x, y))| {
                    let i = start + k;
                    task_pairs(
                        spec,
                        &tasks[i],
                        config.seed,
                        i as u64,
                        config.rollout_steps,
                        x,
                        y,
                    );
                    progress();
                });
            for (x, y) in &buffers[..end - start] {
                writer.write_task(x, y)?;
            }
        }
        writer.finish()
    }

    /// Saves the pool atomically (temporary file, then rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), PoolError> {
        let mut writer = PoolWriter::create(path.as_ref(), &self.header)?;
        for i in 0..self.tasks() {
            writer.write_task(self.task_states(i), self.task_next_states(i))?;
        }
        for trajectory in self.held_out.iter().flat_map(|t| &t.trajectories) {
            let rows: Vec<f32> = trajectory.states.iter().map(|&v| v as f32).collect();
            writer.write_held_out(&rows)?;
        }
        writer.finish()
    }

    /// Loads and validates a pool: magic, version, length, checksums and finiteness.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, PoolError> {
        let path = path.as_ref();
        let format::PoolData {
            header,
            states,
            next_states,
            held_out: held_out_rows,
        } = format::read(path)?;
        let d = header.dim;
        let per_task = header.pairs_per_task * d;
        for (which, values) in [(0, &states), (d, &next_states)] {
            if let Some(k) = values.iter().position(|v| !v.is_finite()) {
                return Err(PoolError::NonFinite {
                    path: path.to_path_buf(),
                    task: k / per_task,
                    pair: (k % per_task) / d,
                    coordinate: which + k % d,
                    value: values[k],
                });
            }
        }
        let held_out =
            held_out_tasks(&header, &held_out_rows).map_err(|detail| PoolError::Corrupted {
                path: path.to_path_buf(),
                detail,
            })?;
        Ok(Self {
            header,
            states,
            next_states,
            held_out,
        })
    }

    /// Loads a pool and checks that it was made from this definition of `spec`.
    pub fn load_for(path: impl AsRef<Path>, spec: &SystemSpec) -> Result<Self, PoolError> {
        let path = path.as_ref();
        let pool = Self::load(path)?;
        let wrong = |detail: String| PoolError::WrongSystem {
            path: path.to_path_buf(),
            detail,
        };
        if pool.header.system != spec.name || pool.header.dim != spec.dim() {
            return Err(wrong(format!(
                "pool of system `{}` (dimension {}), expected `{}` (dimension {})",
                crate::quoted(&pool.header.system),
                pool.header.dim,
                spec.name,
                spec.dim()
            )));
        }
        if pool.header.spec_fingerprint != fingerprint(spec) {
            return Err(wrong(format!(
                "pool was generated from another definition of system `{}` (the system file changed since); \
                 generate it again from the system",
                spec.name
            )));
        }
        Ok(pool)
    }

    /// System name.
    pub fn system(&self) -> &str {
        &self.header.system
    }

    /// State dimension `d`.
    pub fn dim(&self) -> usize {
        self.header.dim
    }

    /// Number of tasks `M`.
    pub fn tasks(&self) -> usize {
        self.header.tasks
    }

    /// Pairs per task `N`.
    pub fn pairs_per_task(&self) -> usize {
        self.header.pairs_per_task
    }

    /// Seed the pool was generated with.
    pub fn seed(&self) -> u64 {
        self.header.seed
    }

    /// Parameter names.
    pub fn parameter_names(&self) -> &[String] {
        &self.header.parameter_names
    }

    /// Parameters of task `i`.
    pub fn parameters(&self, i: usize) -> &[f64] {
        &self.header.parameters[i]
    }

    /// States of task `i`, `[N, d]`.
    pub fn task_states(&self, i: usize) -> &[f32] {
        let n = self.header.pairs_per_task * self.header.dim;
        &self.states[i * n..(i + 1) * n]
    }

    /// Next states of task `i`, `[N, d]`.
    pub fn task_next_states(&self, i: usize) -> &[f32] {
        let n = self.header.pairs_per_task * self.header.dim;
        &self.next_states[i * n..(i + 1) * n]
    }

    /// All states, `[M, N, d]`.
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// All next states, `[M, N, d]`.
    pub fn next_states(&self) -> &[f32] {
        &self.next_states
    }

    /// Whether the pool was made from recorded trajectories ([`crate::recorded`]) rather than
    /// generated from a system definition.
    pub fn is_recorded(&self) -> bool {
        self.header.recorded.is_some()
    }

    /// What a recorded pool was made from (`None` for a generated pool).
    pub fn recorded(&self) -> Option<&RecordedHeader> {
        self.header.recorded.as_ref()
    }

    /// The held-out tasks of a recorded pool, as trajectories in the pool's (shifted)
    /// coordinates; empty for a generated pool.
    pub fn held_out(&self) -> &[RecordedTask] {
        &self.held_out
    }

    /// Splits task indices into training and held-out validation tasks (the last `validation`).
    pub fn train_validation_split(&self, validation: usize) -> (Vec<usize>, Vec<usize>) {
        let cut = self.tasks().saturating_sub(validation);
        ((0..cut).collect(), (cut..self.tasks()).collect())
    }
}

/// The held-out trajectories of `header`, cut from their rows read one after the other.
fn held_out_tasks(header: &PoolHeader, rows: &[f32]) -> Result<Vec<RecordedTask>, String> {
    let Some(recorded) = &header.recorded else {
        return Ok(Vec::new());
    };
    let d = header.dim;
    let mut rest = rows;
    let mut tasks = Vec::with_capacity(recorded.held_out.len());
    for task in &recorded.held_out {
        let mut trajectories = Vec::with_capacity(task.trajectories.len());
        for (name, length) in &task.trajectories {
            let (values, tail) = rest.split_at(length * d);
            rest = tail;
            if let Some(at) = values.iter().position(|v| !v.is_finite()) {
                return Err(format!(
                    "held-out trajectory {}/{name}, row {}, column {} is not finite",
                    task.name,
                    at / d,
                    at % d
                ));
            }
            trajectories.push(Trajectory {
                name: name.clone(),
                dim: d,
                states: values.iter().map(|&v| f64::from(v)).collect(),
            });
        }
        tasks.push(RecordedTask {
            name: task.name.clone(),
            trajectories,
        });
    }
    Ok(tasks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pool_with_a_nan_is_rejected_on_load() {
        let spec = SystemSpec::builtin("sp").unwrap();
        let config = PoolConfig {
            tasks: 3,
            pairs_per_task: 20,
            rollout_steps: 5,
            seed: 4,
        };
        let mut pool = TaskPool::generate(&spec, &config, || {});
        // Task 1, pair 7, next-state coordinate 1.
        pool.next_states[20 * 2 + 7 * 2 + 1] = f32::NAN;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.pool");
        pool.save(&path).unwrap();
        let err = TaskPool::load(&path).unwrap_err();
        assert!(
            matches!(
                err,
                PoolError::NonFinite {
                    task: 1,
                    pair: 7,
                    coordinate: 3,
                    ..
                }
            ),
            "unexpected error {err:?}"
        );
        assert!(err.to_string().contains("task 1, pair 7"), "{err}");
    }
}
