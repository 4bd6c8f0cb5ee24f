//! Systems, their ground truth, and pools: generated for a system, or built from recorded
//! trajectories exactly as `lilad pool --from` builds them.

use std::path::{Path, PathBuf};

use lilad_dataset::{PoolConfig, RecordedError, RecordedTask, TaskPool, Trajectory, TrajectorySet};
use lilad_systems::{BUILTIN_SYSTEMS, SystemSpec};
use pyo3::prelude::*;

use crate::arrays;
use crate::errors::{OrRaise, value_error};

/// The built-in systems' names.
#[pyfunction]
pub fn builtin_systems() -> Vec<&'static str> {
    BUILTIN_SYSTEMS.to_vec()
}

/// A system's whole definition (`lilad systems`), by built-in name or TOML path, as JSON.
#[pyfunction]
pub fn system_json(system: &str) -> PyResult<String> {
    let spec = SystemSpec::load(system).or_raise()?;
    serde_json::to_string(&spec).or_raise()
}

/// `lilad simulate`: the ground truth from `x0` for `steps` steps, `[steps + 1, d]`, with
/// parameters `params` (the others at their means).
#[pyfunction]
#[pyo3(signature = (system, x0, steps, params=None))]
pub fn simulate(
    py: Python<'_>,
    system: &str,
    x0: &Bound<'_, PyAny>,
    steps: usize,
    params: Option<Vec<(String, f64)>>,
) -> PyResult<Py<PyAny>> {
    let spec = SystemSpec::load(system).or_raise()?;
    let parameters = spec
        .parameters_with(&params.unwrap_or_default())
        .or_raise()?;
    let task = spec.task(&parameters).or_raise()?;
    let x0 = arrays::read(x0, "x0")?;
    let d = spec.dim();
    if x0.shape.len() != 1 {
        return Err(value_error(format!(
            "x0: an array of shape {}, but {} takes one state [{d}]",
            arrays::shape_text(&x0.shape),
            spec.name
        )));
    }
    spec.check_state("x0", &x0.values).or_raise()?;
    let states = py.detach(|| task.rollout(&x0.values, steps));
    if let Some(k) = states.iter().position(|v| !v.is_finite()) {
        return Err(value_error(format!(
            "the trajectory left the finite numbers at step {} (state {:?}); reduce the \
             initial state or dt",
            k / d,
            &states[(k / d - 1) * d..(k / d) * d]
        )));
    }
    arrays::array(py, states, &[steps + 1, d])
}

/// A pool: a system's generated pairs, or a user's recorded trajectories.
#[pyclass(module = "lilad._lilad", frozen)]
pub struct Pool {
    pub pool: TaskPool,
    /// The file it was loaded from or last saved to (evaluation reads pools from files).
    pub path: std::sync::Mutex<Option<PathBuf>>,
}

impl Pool {
    fn new(pool: TaskPool, path: Option<PathBuf>) -> Self {
        Self {
            pool,
            path: std::sync::Mutex::new(path),
        }
    }

    /// The file of the pool, if it has one.
    pub fn file(&self) -> Option<PathBuf> {
        self.path
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

/// What `lilad pool` takes beside the trajectories.
struct Recorded<'a> {
    name: &'a str,
    shift: Option<Vec<f64>>,
    holdout: Option<usize>,
    seed: u64,
    pairs_per_task: Option<usize>,
    dt: Option<f64>,
    allow_offset: bool,
}

/// `lilad pool`'s steps on a read set: shift, the equilibrium check, the hold-out, the pool.
/// Warnings (an offset allowed) go to `warnings`.
fn recorded_pool(
    mut set: TrajectorySet,
    options: &Recorded<'_>,
    warnings: &mut Vec<String>,
) -> PyResult<TaskPool> {
    if let Some(shift) = &options.shift {
        if shift.len() != set.dim {
            return Err(value_error(format!(
                "shift has {} values, the states in {} have {}",
                shift.len(),
                set.source.display(),
                set.dim
            )));
        }
        arrays::check_finite("shift", shift.len(), shift)?;
        set.shift(shift);
    }
    if let Some(dt) = options.dt
        && !(dt.is_finite() && dt > 0.0)
    {
        return Err(value_error(format!(
            "dt must be a positive number of time units, got {dt}"
        )));
    }
    let check = set.equilibrium_check();
    if !check.settles_near_origin() {
        let message = format!(
            "{}: {}: pass it with shift (the last rows' mean, in the data's coordinates, is \
             shift=[{}]), or allow_offset=True to build the pool anyway",
            set.source.display(),
            check.finding(),
            check.settling_point(&set.shift, ", ")
        );
        if !options.allow_offset {
            return Err(value_error(message));
        }
        warnings.push(message);
    }
    let holdout = options.holdout.unwrap_or_else(|| set.default_holdout());
    set.to_pool(
        options.name,
        holdout,
        options.seed,
        options.pairs_per_task,
        options.dt,
    )
    .map_err(|err| {
        let pairs = options
            .pairs_per_task
            .map_or(String::new(), |n| format!(", pairs_per_task={n}"));
        value_error(format!("holdout={holdout}{pairs}: {err}"))
    })
}

/// One trajectory array `[T, d]`, checked as `lilad pool` checks a `.npy` file: `argument`
/// names it in errors.
fn trajectory(object: &Bound<'_, PyAny>, argument: &str, name: String) -> PyResult<Trajectory> {
    let (dim, states) = arrays::matrix(
        object,
        argument,
        None,
        "a trajectory is a 2-dimensional [T, d] array (one row per sample; reshape a single \
         state series with x.reshape(-1, 1))",
    )?;
    let trajectory = Trajectory { name, dim, states };
    if trajectory.rows() < 2 {
        return Err(value_error(
            RecordedError::TooShort {
                path: argument.into(),
                rows: trajectory.rows(),
            }
            .to_string(),
        ));
    }
    Ok(trajectory)
}

/// Tasks as Python hands them over: `(task name, [(trajectory name, array [T, d])])`.
type TaskArrays<'py> = Vec<(String, Vec<(String, Bound<'py, PyAny>)>)>;

/// Held-out tasks as Python receives them: `(task name, [(trajectory name, array [T, d])])`.
type HeldOut = Vec<(String, Vec<(String, Py<PyAny>)>)>;

#[pymethods]
impl Pool {
    /// `lilad generate`: the system's pool, its `[pool]` sizes unless given.
    #[staticmethod]
    #[pyo3(signature = (system, tasks=None, pairs_per_task=None, seed=None))]
    fn generate(
        py: Python<'_>,
        system: &str,
        tasks: Option<usize>,
        pairs_per_task: Option<usize>,
        seed: Option<u64>,
    ) -> PyResult<Self> {
        let spec = SystemSpec::load(system).or_raise()?;
        let defaults = PoolConfig::from_spec(&spec);
        let config = PoolConfig {
            tasks: tasks.unwrap_or(defaults.tasks),
            pairs_per_task: pairs_per_task.unwrap_or(defaults.pairs_per_task),
            seed: seed.unwrap_or(defaults.seed),
            ..defaults
        };
        if config.tasks == 0 || config.pairs_per_task == 0 {
            return Err(value_error(format!(
                "tasks and pairs_per_task must be at least 1 (got {} and {})",
                config.tasks, config.pairs_per_task
            )));
        }
        let pool = py.detach(|| TaskPool::generate(&spec, &config, || {}));
        Ok(Self::new(pool, None))
    }

    /// `lilad pool --from DIR`.
    #[staticmethod]
    #[pyo3(signature = (directory, name=None, shift=None, holdout=None, seed=0, pairs_per_task=None, dt=None, allow_offset=false))]
    #[allow(clippy::too_many_arguments)]
    fn from_dir(
        py: Python<'_>,
        directory: PathBuf,
        name: Option<String>,
        shift: Option<Vec<f64>>,
        holdout: Option<usize>,
        seed: u64,
        pairs_per_task: Option<usize>,
        dt: Option<f64>,
        allow_offset: bool,
    ) -> PyResult<(Self, Vec<String>)> {
        let set = py
            .detach(|| TrajectorySet::read_dir(&directory))
            .or_raise()?;
        let name = name.unwrap_or_else(|| directory_name(&directory));
        let options = Recorded {
            name: &name,
            shift,
            holdout,
            seed,
            pairs_per_task,
            dt,
            allow_offset,
        };
        let mut warnings = Vec::new();
        let pool = recorded_pool(set, &options, &mut warnings)?;
        Ok((Self::new(pool, None), warnings))
    }

    /// `lilad pool --from` on trajectories given as arrays: `tasks` is a list of
    /// `(task name, [(trajectory name, array [T, d])])`, in order; `source` is recorded as
    /// the data's origin.
    #[staticmethod]
    #[pyo3(signature = (tasks, source, name, shift=None, holdout=None, seed=0, pairs_per_task=None, dt=None, allow_offset=false))]
    #[allow(clippy::too_many_arguments)]
    fn from_arrays<'py>(
        tasks: TaskArrays<'py>,
        source: String,
        name: String,
        shift: Option<Vec<f64>>,
        holdout: Option<usize>,
        seed: u64,
        pairs_per_task: Option<usize>,
        dt: Option<f64>,
        allow_offset: bool,
    ) -> PyResult<(Self, Vec<String>)> {
        if tasks.is_empty() {
            return Err(value_error(
                "trajectories: no tasks; give one list of [T, d] arrays a task (an operating \
                 condition), two or more tasks",
            ));
        }
        let mut dim = None;
        let mut recorded = Vec::with_capacity(tasks.len());
        for (i, (task, trajectories)) in tasks.into_iter().enumerate() {
            if trajectories.is_empty() {
                return Err(value_error(format!(
                    "trajectories[{i}] (task `{task}`): no trajectory in this task"
                )));
            }
            let mut read = Vec::with_capacity(trajectories.len());
            for (j, (file, array)) in trajectories.into_iter().enumerate() {
                let argument = format!("trajectories[{i}][{j}]");
                let trajectory = trajectory(&array, &argument, file)?;
                match dim {
                    None => dim = Some(trajectory.dim),
                    Some(d) if d != trajectory.dim => {
                        return Err(value_error(format!(
                            "{argument}: {}-dimensional states, but trajectories[0][0] has \
                             {d}; every task must record the same state",
                            trajectory.dim
                        )));
                    }
                    Some(_) => {}
                }
                read.push(trajectory);
            }
            recorded.push(RecordedTask {
                name: task,
                trajectories: read,
            });
        }
        let dim = dim.expect("at least one trajectory");
        let set = TrajectorySet {
            source: PathBuf::from(source),
            dim,
            state_names: Vec::new(),
            tasks: recorded,
            shift: vec![0.0; dim],
        };
        let options = Recorded {
            name: &name,
            shift,
            holdout,
            seed,
            pairs_per_task,
            dt,
            allow_offset,
        };
        let mut warnings = Vec::new();
        let pool = recorded_pool(set, &options, &mut warnings)?;
        Ok((Self::new(pool, None), warnings))
    }

    /// A pool file (`lilad generate`, `lilad pool`).
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let pool = py.detach(|| TaskPool::load(&path)).or_raise()?;
        Ok(Self::new(pool, Some(path)))
    }

    /// Writes the pool to `path` (atomically), which it then evaluates from.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|err| {
                    anyhow::Error::new(err).context(format!("creating {}", dir.display()))
                })
                .or_raise()?;
        }
        py.detach(|| self.pool.save(&path)).or_raise()?;
        *self
            .path
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(path);
        Ok(())
    }

    /// The system (or recorded data set) name.
    #[getter]
    fn system(&self) -> String {
        self.pool.system().to_string()
    }

    /// State dimension `d`.
    #[getter]
    fn dim(&self) -> usize {
        self.pool.dim()
    }

    /// Training tasks `M`.
    #[getter]
    fn tasks(&self) -> usize {
        self.pool.tasks()
    }

    /// Pairs a task `N`.
    #[getter]
    fn pairs_per_task(&self) -> usize {
        self.pool.pairs_per_task()
    }

    /// The seed it was made with.
    #[getter]
    fn seed(&self) -> u64 {
        self.pool.seed()
    }

    /// The file it was loaded from or saved to.
    #[getter]
    fn path(&self) -> Option<PathBuf> {
        self.file()
    }

    /// States `[M, N, d]`.
    #[getter]
    fn states(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let values = self.pool.states().iter().map(|&v| f64::from(v)).collect();
        arrays::array(py, values, &self.shape())
    }

    /// Next states `[M, N, d]`.
    #[getter]
    fn next_states(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let values = self
            .pool
            .next_states()
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        arrays::array(py, values, &self.shape())
    }

    /// A recorded pool's header (its source, task and state names, shift, held-out tasks) as
    /// JSON; `None` for a generated pool.
    fn recorded_json(&self) -> PyResult<Option<String>> {
        self.pool
            .recorded()
            .map(|header| serde_json::to_string(header).or_raise())
            .transpose()
    }

    /// The held-out tasks: `(task, [(trajectory, array [T, d])])`, in the pool's
    /// coordinates (after the shift).
    fn held_out(&self, py: Python<'_>) -> PyResult<HeldOut> {
        self.pool
            .held_out()
            .iter()
            .map(|task| {
                let trajectories = task
                    .trajectories
                    .iter()
                    .map(|tr| {
                        Ok((
                            tr.name.clone(),
                            arrays::array(py, tr.states.clone(), &[tr.rows(), tr.dim])?,
                        ))
                    })
                    .collect::<PyResult<Vec<_>>>()?;
                Ok((task.name.clone(), trajectories))
            })
            .collect()
    }

    fn __repr__(&self) -> String {
        format!(
            "Pool(system={:?}, tasks={}, pairs_per_task={}, dim={}, held_out={})",
            self.pool.system(),
            self.pool.tasks(),
            self.pool.pairs_per_task(),
            self.pool.dim(),
            self.pool.held_out().len()
        )
    }
}

impl Pool {
    fn shape(&self) -> [usize; 3] {
        [
            self.pool.tasks(),
            self.pool.pairs_per_task(),
            self.pool.dim(),
        ]
    }
}

/// `lilad beta --json`: the decrease rate the pool's data allow.
#[pyfunction]
pub fn suggest_beta_json(pool: &Pool) -> PyResult<String> {
    serde_json::to_string(&lilad_dataset::suggest_beta(&pool.pool)).or_raise()
}

/// The last component of `path` (`.` and `..` resolved): a pool's default name, as
/// `lilad pool` names it.
fn directory_name(path: &Path) -> String {
    let resolved = path.canonicalize().unwrap_or_else(|_| path.to_owned());
    resolved
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| "recorded".into())
}
