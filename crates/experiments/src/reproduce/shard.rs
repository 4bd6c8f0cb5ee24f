//! The experiment matrix cut into cells and shards: which process trains which models.
//!
//! A *cell* is the unit a shard trains: one model, except that a LILAD warm-started from the
//! ICL `G` of its seed shares a cell with that ICL, so that the dependency travels with it. A
//! cell's expected cost is its models' steps times the work of a step at
//! their sizes; [`assign`] deals the cells to `N` shards, the costliest first, each to the
//! shard with the least cost so far. The split depends on the plan alone, so every process of
//! a job array computes the same one without talking to the others.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use anyhow::{Result, bail};

use crate::method::MethodId;

/// Shard `index` (from 1) of `count`: the cells [`assign`] gives it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// From 1 to `count`.
    pub index: usize,
    /// At least 1.
    pub count: usize,
}

impl Shard {
    /// Shard `index` of `count`, checked: `--shard` names what is wrong and the fix.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 {
            bail!("--shard {index}/0: the number of shards N in I/N is at least 1");
        }
        if index == 0 || index > count {
            bail!(
                "--shard {index}/{count}: the shard I in I/N counts from 1 to N, so 1 to {count} \
                 here"
            );
        }
        Ok(Self { index, count })
    }

    /// The shard of a Slurm array task, from the variables Slurm sets in it
    /// (`SLURM_ARRAY_TASK_ID`, `SLURM_ARRAY_TASK_COUNT`, `SLURM_ARRAY_TASK_MIN`), read through
    /// `var`: task `MIN + k` is shard `k + 1`.
    pub fn from_slurm(var: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let read = |name: &str| -> Result<Option<usize>> {
            match var(name) {
                None => Ok(None),
                Some(value) => match value.trim().parse() {
                    Ok(n) => Ok(Some(n)),
                    Err(_) => bail!("--shard slurm: {name} is `{value}`, not a whole number"),
                },
            }
        };
        let (Some(id), Some(count)) = (
            read("SLURM_ARRAY_TASK_ID")?,
            read("SLURM_ARRAY_TASK_COUNT")?,
        ) else {
            bail!(
                "--shard slurm: SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT are not set; they \
                 are set inside a Slurm job array (sbatch --array, as `lilad slurm submit` \
                 submits it); elsewhere give the shard as --shard I/N"
            );
        };
        let min = read("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let Some(k) = id.checked_sub(min) else {
            bail!("--shard slurm: SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}");
        };
        Self::new(k + 1, count)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// How `--shard` was given: a shard, or `slurm` (read from the array task's variables).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShardArg {
    /// `I/N`.
    Fixed(Shard),
    /// `slurm`.
    Slurm,
}

impl ShardArg {
    /// The shard: the one given, or the Slurm array task's read through `var`.
    pub fn resolve(self, var: impl Fn(&str) -> Option<String>) -> Result<Shard> {
        match self {
            ShardArg::Fixed(shard) => Ok(shard),
            ShardArg::Slurm => Shard::from_slurm(var),
        }
    }
}

impl FromStr for ShardArg {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("slurm") {
            return Ok(ShardArg::Slurm);
        }
        let parsed = s
            .split_once('/')
            .and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)));
        match parsed {
            Some((index, count)) => Ok(ShardArg::Fixed(Shard::new(index, count)?)),
            None => bail!(
                "--shard `{s}`: give I/N (shard I of N, from 1/N to N/N) or `slurm` (inside a \
                 Slurm job array)"
            ),
        }
    }
}

/// One model of the plan, as the shards and `--status` see it.
#[derive(Clone, Debug, PartialEq)]
pub struct CellModel {
    /// The system's name.
    pub system: String,
    /// The training seed, from 1.
    pub seed: usize,
    /// The method it trains.
    pub method: MethodId,
    /// The cache entry, `<root>/models/<system>-<method>-<hash>/`.
    pub dir: PathBuf,
    /// The expected cost: steps times the work of a step. It compares models, not clocks:
    /// about seconds on one core at the quick profile's sizes, where it was calibrated;
    /// larger models run their products faster per unit (docs/cluster.md).
    pub cost: f64,
    /// Whether the run selected the method (a warm-started LILAD's ICL is trained unselected).
    pub selected: bool,
}

/// The cells of a plan of models, each the indices of its models in plan order: each model a
/// cell of its own, except that a model whose entry in `after` names an earlier one (the
/// model it starts from) joins that one's cell.
pub fn cells(after: &[Option<usize>]) -> Vec<Vec<usize>> {
    let mut cell_of: Vec<usize> = Vec::with_capacity(after.len());
    let mut cells: Vec<Vec<usize>> = Vec::new();
    for (i, from) in after.iter().enumerate() {
        match from.filter(|&a| a < i) {
            Some(a) => {
                let cell = cell_of[a];
                cells[cell].push(i);
                cell_of.push(cell);
            }
            None => {
                cell_of.push(cells.len());
                cells.push(vec![i]);
            }
        }
    }
    cells
}

/// The shard (from 1) of `count` that trains each model of a plan whose models cost `costs`
/// and start from the models `after` names: the models' cells ([`cells`]) dealt by
/// [`assign`].
pub fn shard_of_models(costs: &[f64], after: &[Option<usize>], count: usize) -> Vec<usize> {
    let cells = cells(after);
    let cell_costs: Vec<f64> = cells
        .iter()
        .map(|cell| cell.iter().map(|&i| costs[i]).sum())
        .collect();
    let mut shard = vec![0; costs.len()];
    for (cell, s) in cells.iter().zip(assign(&cell_costs, count)) {
        for &i in cell {
            shard[i] = s + 1;
        }
    }
    shard
}

/// The shard (from 0) of each of the cells of costs `costs` among `count` shards: the
/// costliest cell first (ties in plan order), each to the shard whose cells cost least so far
/// (ties to the lowest). Deterministic: the same costs give the same shards.
pub fn assign(costs: &[f64], count: usize) -> Vec<usize> {
    let count = count.max(1);
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|&a, &b| costs[b].total_cmp(&costs[a]).then(a.cmp(&b)));
    let mut load = vec![0.0f64; count];
    let mut shard = vec![0; costs.len()];
    for i in order {
        let lightest = (0..count)
            .min_by(|&a, &b| load[a].total_cmp(&load[b]).then(a.cmp(&b)))
            .unwrap_or(0);
        load[lightest] += costs[i];
        shard[i] = lightest;
    }
    shard
}

/// Where a cell's model stands in the cache.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ModelState {
    /// Finished: a run loads it.
    Cached,
    /// A process holds its lock, training (or loading) it: `host pid` as the holder wrote it,
    /// when it did.
    Locked {
        /// `<host> <pid>`.
        holder: Option<String>,
    },
    /// Not trained.
    Missing {
        /// A checkpoint of an interrupted training is there: its next training resumes.
        resumable: bool,
    },
}

impl fmt::Display for ModelState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelState::Cached => f.write_str("cached"),
            ModelState::Locked { holder: Some(h) } => write!(f, "being trained by {h}"),
            ModelState::Locked { holder: None } => f.write_str("being trained (holder unknown)"),
            ModelState::Missing { resumable: true } => f.write_str("missing (checkpoint there)"),
            ModelState::Missing { resumable: false } => f.write_str("missing"),
        }
    }
}

/// A model of the plan with where it stands and the shard of `count` that trains it.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelStatus {
    /// The model.
    pub model: CellModel,
    /// Where it stands.
    pub state: ModelState,
    /// The shard that trains it, from 1.
    pub shard: usize,
}
