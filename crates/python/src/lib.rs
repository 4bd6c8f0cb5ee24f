//! `lilad._lilad`: the Python extension module under the `lilad` package.
//!
//! Each function is a thin layer over the library crates, called the way the `lilad` command
//! calls them, so that the same inputs give the same numbers bit for bit. The pure-Python
//! layer (`python/lilad/__init__.py`) gives the calls their documented signatures, turns the
//! JSON documents returned here into Python data and drives the progress bars.
//!
//! - Arrays come in as float32 or float64 numpy arrays of any memory order (`arrays.rs`) and
//!   go out as owned float64 arrays.
//! - A user's mistake raises `ValueError` (`FileNotFoundError` for a missing file,
//!   `TypeError` for a wrong element type) with the message the command line gives, never a
//!   panic (`errors.rs`).
//! - Long calls release the GIL; training also watches for Ctrl-C (`run.rs`).

mod arrays;
mod errors;
mod model;
mod pool;
mod run;
mod train;

use pyo3::prelude::*;

/// The module `lilad._lilad`.
#[pymodule]
fn _lilad(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(pool::builtin_systems, m)?)?;
    m.add_function(wrap_pyfunction!(pool::system_json, m)?)?;
    m.add_function(wrap_pyfunction!(pool::simulate, m)?)?;
    m.add_class::<pool::Pool>()?;
    m.add_function(wrap_pyfunction!(pool::suggest_beta_json, m)?)?;
    m.add_class::<model::Model>()?;
    m.add_class::<model::Adapted>()?;
    m.add_function(wrap_pyfunction!(train::train, m)?)?;
    m.add_function(wrap_pyfunction!(train::train_baseline, m)?)?;
    m.add_function(wrap_pyfunction!(train::evaluate_json, m)?)?;
    m.add_function(wrap_pyfunction!(train::reproduce_table1, m)?)?;
    Ok(())
}
