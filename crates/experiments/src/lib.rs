//! The experiment pipeline of LILAD: what `lilad reproduce-table1`, `stress`, `train` and
//! `evaluate` run, as a library.
//!
//! - [`reproduce`]: the whole matrix, every method on every system under one or more seeds:
//!   the job plan and the model cache, the trainings side by side ([`workers`]), every
//!   evaluation, the paired comparisons and the stress sweep, then `table1.{md,csv,json}`,
//!   `stress.{md,csv,json}`, the figures and the manifest.
//!   [`reproduce::train_shard`] trains one shard of the matrix, [`reproduce::status`] says
//!   where each model stands, [`slurm`] hands the shards to Slurm as a job array.
//! - [`table`] and [`stress`]: those tables from the evaluations.
//! - [`training`]: pools from the cache, ICL and LILAD runs into cache entries or a run
//!   directory; [`baselines`]: MAML, CVaR and stable-linear as the table runs them.
//! - [`evaluate`]: trained models on a recorded pool's held-out trajectories.
//! - [`figures`] (feature `figures`, on by default): Figures 1 to 3.
//! - [`manifest`]: what a run records of itself; [`MethodId`] and [`Column`]: the methods and
//!   the tables' columns.
//!
//! Everything reports through an [`Observer`] (the command line draws bars and log lines from
//! it; [`Silent`] shows nothing) and takes plain option structs. The built-in systems and the
//! paper's table are compiled in; a system file's path loads a user's variant.
//!
//! ```
//! use lilad_experiments::{Column, MethodId};
//!
//! let columns = Column::of_methods(&[MethodId::Icl, MethodId::Lilad]);
//! let titles: Vec<&str> = columns.iter().map(|c| c.title()).collect();
//! assert_eq!(titles, ["ICL (short)", "LILAD", "LILAD (G uncertified)"]);
//! assert_eq!("stable-linear".parse::<MethodId>(), Ok(MethodId::StableLinear));
//! ```

pub mod baselines;
pub mod evaluate;
#[cfg(feature = "figures")]
pub mod figures;
mod files;
pub mod lock;
pub mod manifest;
mod method;
mod observer;
pub mod reproduce;
pub mod slurm;
pub mod stress;
pub mod table;
pub mod training;
pub mod user_runs;
pub mod workers;

pub use method::{Column, MethodId};
pub use observer::{Counter, Observer, Silent, Stages};
