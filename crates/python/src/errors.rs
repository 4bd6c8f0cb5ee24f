//! Library errors as Python exceptions.
//!
//! The message is the one the command line prints, its causes joined by `: ` (anyhow's
//! alternate form). A chain that holds an operating system's "not found" is a
//! `FileNotFoundError`; every other error is a `ValueError`: what the library refuses is the
//! caller's input, never a crash.

use pyo3::PyErr;
use pyo3::exceptions::{PyFileNotFoundError, PyValueError};

/// `err` as the exception Python raises.
pub fn to_py(err: anyhow::Error) -> PyErr {
    let message = format!("{err:#}");
    let not_found = err.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::NotFound)
    });
    if not_found {
        PyFileNotFoundError::new_err(message)
    } else {
        PyValueError::new_err(message)
    }
}

/// `Result` of the library as a Python result.
pub trait OrRaise<T> {
    /// The value, or the exception of [`to_py`].
    fn or_raise(self) -> pyo3::PyResult<T>;
}

impl<T, E: Into<anyhow::Error>> OrRaise<T> for Result<T, E> {
    fn or_raise(self) -> pyo3::PyResult<T> {
        self.map_err(|err| to_py(err.into()))
    }
}

/// A `ValueError` with `message`.
pub fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}
