//! numpy arrays in and out.
//!
//! An array comes in as float32 or float64, in any memory order, and is read once, in its
//! logical (row-major) order, into the `f64` values the library takes: a C-contiguous float64
//! array is copied as one slice, any other layout element by element. Nothing else is
//! accepted: another element type is a `TypeError`, as a `.npy` file of one is an error of
//! the command line. The library then owns its values, so the GIL can be released while it
//! works without another Python thread changing an array under it.
//!
//! Arrays going out are owned float64 arrays built from the library's vectors without a copy.

use std::path::PathBuf;

use lilad_dataset::RecordedError;
use numpy::{
    IntoPyArray, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

/// An array's values in row-major order, with its shape.
pub struct Values {
    /// The shape.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub values: Vec<f64>,
}

/// The values of `object`, a float32 or float64 numpy array; `argument` names it in errors.
pub fn read(object: &Bound<'_, PyAny>, argument: &str) -> PyResult<Values> {
    let Ok(array) = object.cast::<PyUntypedArray>() else {
        return Err(PyTypeError::new_err(format!(
            "{argument}: expected a numpy array of float32 or float64, got a {}",
            object.get_type().name()?
        )));
    };
    let dtype = array.dtype();
    let shape = array.shape().to_vec();
    let values = if dtype.is_equiv_to(&numpy::dtype::<f64>(object.py())) {
        let array: PyReadonlyArrayDyn<'_, f64> = object.extract()?;
        // `as_slice` is the memory order, which is the logical order only for C order.
        match array.as_slice() {
            Ok(slice) if array.is_c_contiguous() => slice.to_vec(),
            _ => array.as_array().iter().copied().collect(),
        }
    } else if dtype.is_equiv_to(&numpy::dtype::<f32>(object.py())) {
        let array: PyReadonlyArrayDyn<'_, f32> = object.extract()?;
        array.as_array().iter().map(|&v| f64::from(v)).collect()
    } else {
        return Err(PyTypeError::new_err(format!(
            "{argument}: holds elements of type {} ({dtype}); lilad reads float32 or float64 \
             (convert with x.astype(np.float64))",
            dtype.getattr("str")?
        )));
    };
    Ok(Values { shape, values })
}

/// A matrix `[rows, columns]` (`columns` checked when given), every value finite, at least
/// one row: `(columns, values)`. `what` says what a row is, for the error on another shape.
pub fn matrix(
    object: &Bound<'_, PyAny>,
    argument: &str,
    columns: Option<usize>,
    what: &str,
) -> PyResult<(usize, Vec<f64>)> {
    let Values { shape, values } = read(object, argument)?;
    if shape.len() != 2 {
        return Err(PyValueError::new_err(format!(
            "{argument}: holds a {}-dimensional array of shape {}; {what}",
            shape.len(),
            shape_text(&shape)
        )));
    }
    let (rows, width) = (shape[0], shape[1]);
    if rows == 0 || width == 0 {
        return Err(PyValueError::new_err(format!(
            "{argument}: the array of shape {} is empty; {what}",
            shape_text(&shape)
        )));
    }
    if let Some(expected) = columns.filter(|&c| c != width) {
        return Err(PyValueError::new_err(format!(
            "{argument}: rows of {width} columns, expected {expected}; {what}"
        )));
    }
    check_finite(argument, width, &values)?;
    Ok((width, values))
}

/// One state `[d]` or states `[S, d]`, every value finite: `(states, values)`, and whether it
/// was one state.
pub fn states(object: &Bound<'_, PyAny>, argument: &str, d: usize) -> PyResult<(bool, Vec<f64>)> {
    let Values { shape, values } = read(object, argument)?;
    let single = match shape.as_slice() {
        [n] if *n == d => true,
        [s, n] if *n == d && *s > 0 => false,
        _ => {
            return Err(PyValueError::new_err(format!(
                "{argument}: an array of shape {}, but the model takes one state [{d}] or \
                 states [S, {d}] (S >= 1)",
                shape_text(&shape)
            )));
        }
    };
    check_finite(argument, d, &values)?;
    Ok((single, values))
}

/// The first value that is not finite, as the command line names one in a `.npy` file.
pub fn check_finite(argument: &str, columns: usize, values: &[f64]) -> PyResult<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(at) => Err(PyValueError::new_err(
            RecordedError::NonFinite {
                path: PathBuf::from(argument),
                row: format!("row {} (0-based)", at / columns),
                column: format!("{} (0-based)", at % columns),
                value: values[at].to_string(),
            }
            .to_string(),
        )),
        None => Ok(()),
    }
}

/// `(a, b, c)`, as numpy prints a shape.
pub fn shape_text(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// `values` as a float64 array of `shape`.
pub fn array<'py>(py: Python<'py>, values: Vec<f64>, shape: &[usize]) -> PyResult<Py<PyAny>> {
    Ok(values
        .into_pyarray(py)
        .reshape(shape.to_vec())?
        .into_any()
        .unbind())
}
