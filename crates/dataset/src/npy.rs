//! Row blocks of a `.npy` matrix read from the file on demand, for files too large to hold.
//!
//! [`NpyRows`] reads the header once (float32 or float64, either byte order, C or Fortran
//! order, a 2-dimensional shape) and then any block of rows with one seek a column at most:
//! memory holds the block, whatever the file's size. The errors are those of
//! [`read_npy_rows`](crate::recorded::read_npy_rows), with every quote of the header capped
//! ([`quoted`]).

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::error::{RecordedError, quoted};
use crate::recorded::{NPY_TYPES, check_npy_header_length};

/// A `.npy` matrix `[rows, columns]` of float32 or float64, its rows read a block at a time.
///
/// ```
/// # let dir = tempfile::tempdir()?;
/// # let path = dir.path().join("x0.npy");
/// let x0 = ndarray::Array2::from_shape_fn((5, 2), |(i, j)| (10 * i + j) as f64);
/// ndarray_npy::write_npy(&path, &x0)?;
/// let mut rows = lilad_dataset::npy::NpyRows::open(&path, "one state a row")?;
/// assert_eq!((rows.rows(), rows.columns()), (5, 2));
/// assert_eq!(rows.read(3, 2)?, [30.0, 31.0, 40.0, 41.0]);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct NpyRows {
    path: PathBuf,
    file: File,
    rows: usize,
    columns: usize,
    /// Bytes an element: 4 (float32) or 8 (float64).
    size: u64,
    big_endian: bool,
    /// Column-major data: column `j` is contiguous.
    fortran: bool,
    /// Byte offset of element 0.
    data: u64,
}

/// What the header's dictionary says.
struct Header {
    descr: String,
    fortran: bool,
    shape: Vec<usize>,
}

impl NpyRows {
    /// Opens `path` and reads its header; `shape` (what the rows are, the shape and the fix)
    /// goes into the error for an array that is not 2-dimensional or has no columns.
    pub fn open(path: &Path, shape: &str) -> Result<Self, RecordedError> {
        let npy = |detail: String| RecordedError::Npy {
            path: path.to_owned(),
            detail,
        };
        let mut file = File::open(path).map_err(|source| io(path, source))?;
        let (header, data) = read_header(path, &mut file)?;
        let &[rows, columns] = header.shape.as_slice() else {
            return Err(npy(format!(
                "holds a {}-dimensional array; {shape}",
                header.shape.len()
            )));
        };
        if columns == 0 {
            return Err(npy(format!("has no columns; {shape}")));
        }
        let (size, big_endian) = match header.descr.as_str() {
            "<f4" => (4, false),
            "<f8" => (8, false),
            ">f4" => (4, true),
            ">f8" => (8, true),
            "=f4" | "|f4" => (4, cfg!(target_endian = "big")),
            "=f8" | "|f8" => (8, cfg!(target_endian = "big")),
            other => {
                return Err(npy(format!(
                    "holds elements of type '{}'; {NPY_TYPES}",
                    quoted(other)
                )));
            }
        };
        let length = file.metadata().map_err(|source| io(path, source))?.len();
        let needed = (rows as u64)
            .checked_mul(columns as u64)
            .and_then(|n| n.checked_mul(size))
            .and_then(|n| n.checked_add(data));
        if needed != Some(length) {
            return Err(npy(format!(
                "its header's shape [{rows}, {columns}] of {size}-byte elements needs {} bytes \
                 after the header, the file holds {}: the file is damaged or was not written \
                 by np.save",
                needed.map_or("more than 2^64".to_string(), |n| (n - data).to_string()),
                length - data
            )));
        }
        Ok(Self {
            path: path.to_owned(),
            file,
            rows,
            columns,
            size,
            big_endian,
            fortran: header.fortran,
            data,
        })
    }

    /// Rows of the array.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns of the array.
    pub fn columns(&self) -> usize {
        self.columns
    }

    /// Rows `first..first + count`, row-major `[count, columns]`.
    ///
    /// # Panics
    /// When the rows are not all in the array.
    #[track_caller]
    pub fn read(&mut self, first: usize, count: usize) -> Result<Vec<f64>, RecordedError> {
        assert!(
            first.checked_add(count).is_some_and(|end| end <= self.rows),
            "rows {first}..+{count} of {}",
            self.rows
        );
        let (rows, columns, size) = (self.rows as u64, self.columns as u64, self.size);
        let mut values = vec![0.0; count * self.columns];
        if self.fortran {
            let mut column = Vec::with_capacity(count);
            for j in 0..self.columns {
                column.clear();
                let at = self.data + (j as u64 * rows + first as u64) * size;
                self.read_values(at, count, &mut column)?;
                for (i, v) in column.iter().enumerate() {
                    values[i * self.columns + j] = *v;
                }
            }
        } else {
            values.clear();
            let at = self.data + first as u64 * columns * size;
            self.read_values(at, count * self.columns, &mut values)?;
        }
        Ok(values)
    }

    /// `count` elements from byte `at`, appended to `out`.
    fn read_values(
        &mut self,
        at: u64,
        count: usize,
        out: &mut Vec<f64>,
    ) -> Result<(), RecordedError> {
        let mut bytes = vec![0u8; count * self.size as usize];
        self.file
            .seek(SeekFrom::Start(at))
            .and_then(|_| self.file.read_exact(&mut bytes))
            .map_err(|source| io(&self.path, source))?;
        let big = self.big_endian;
        if self.size == 4 {
            out.extend(bytes.chunks_exact(4).map(|b| {
                let b: [u8; 4] = b.try_into().expect("4 bytes");
                f64::from(if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                })
            }));
        } else {
            out.extend(bytes.chunks_exact(8).map(|b| {
                let b: [u8; 8] = b.try_into().expect("8 bytes");
                if big {
                    f64::from_be_bytes(b)
                } else {
                    f64::from_le_bytes(b)
                }
            }));
        }
        Ok(())
    }
}

fn io(path: &Path, source: std::io::Error) -> RecordedError {
    RecordedError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The header of the `.npy` file `file` and the byte offset of its data. The preamble is 6
/// bytes of magic, 2 of version, then the header's length (a little-endian `u16` in version
/// 1, a `u32` after) and the header: a Python dict literal ending in a newline, ASCII before
/// version 3 and UTF-8 in it.
fn read_header(path: &Path, file: &mut File) -> Result<(Header, u64), RecordedError> {
    let npy = |detail: String| RecordedError::Npy {
        path: path.to_owned(),
        detail,
    };
    check_npy_header_length(path, file)?;
    let mut preamble = [0u8; 8];
    file.read_exact(&mut preamble)
        .map_err(|_| npy("not a .npy file (too short for the preamble)".into()))?;
    let (version, lengths) = match preamble {
        [b'\x93', b'N', b'U', b'M', b'P', b'Y', version @ 1..=3, _] => {
            (version, 2 + 2 * (version > 1) as usize)
        }
        _ => {
            return Err(npy(
                "not a .npy file (it does not start with \\x93NUMPY and a version 1 to 3): \
                 save the array with np.save"
                    .into(),
            ));
        }
    };
    let mut length = [0u8; 4];
    file.read_exact(&mut length[..lengths])
        .map_err(|_| npy("not a .npy file (too short for the preamble)".into()))?;
    let length = u32::from_le_bytes(length);
    // `check_npy_header_length` saw that the header ends within the file.
    let mut text = vec![0u8; length as usize];
    file.read_exact(&mut text)
        .map_err(|source| io(path, source))?;
    let Some((b'\n', text)) = text.split_last() else {
        return Err(npy(
            "its header does not end in a newline: the file is damaged".into(),
        ));
    };
    let text = match std::str::from_utf8(text) {
        Ok(text) if version == 3 || text.is_ascii() => text,
        _ => {
            return Err(npy(
                "its header is not ASCII text: the file is damaged".into()
            ));
        }
    };
    let header = parse_header(text).map_err(npy)?;
    Ok((header, 8 + lengths as u64 + u64::from(length)))
}

/// The header's dictionary: `{'descr': '<f8', 'fortran_order': False, 'shape': (5, 2), }`.
fn parse_header(text: &str) -> Result<Header, String> {
    use py_literal::Value;
    let damaged = |what: &str, value: &dyn std::fmt::Display| {
        format!(
            "its header's {what} is {}: the file is damaged",
            quoted(&value.to_string())
        )
    };
    let dict = match text.parse::<Value>() {
        Ok(Value::Dict(dict)) => dict,
        Ok(other) => return Err(damaged("dictionary", &other)),
        Err(err) => {
            return Err(format!(
                "its header is not the dictionary np.save writes ({}): the file is damaged",
                quoted(&err.to_string())
            ));
        }
    };
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    for (key, value) in dict {
        match (key.as_string().map(String::as_str), value) {
            (Some("descr"), Value::String(v)) => descr = Some(v),
            (Some("fortran_order"), Value::Boolean(v)) => fortran = Some(v),
            (Some("shape"), Value::Tuple(v)) => {
                let dims: Option<Vec<usize>> = v
                    .iter()
                    .map(|d| d.as_integer().and_then(|d| usize::try_from(d).ok()))
                    .collect();
                shape = Some(dims.ok_or_else(|| damaged("shape", &Value::Tuple(v)))?);
            }
            (Some("descr"), value) => {
                return Err(format!(
                    "holds elements of type {}; {NPY_TYPES}",
                    quoted(&value.to_string())
                ));
            }
            (_, value) => {
                return Err(damaged(
                    &format!("entry {}", quoted(&key.to_string())),
                    &value,
                ));
            }
        }
    }
    match (descr, fortran, shape) {
        (Some(descr), Some(fortran), Some(shape)) => Ok(Header {
            descr,
            fortran,
            shape,
        }),
        _ => Err(
            "its header lacks one of descr, fortran_order and shape: the file is damaged".into(),
        ),
    }
}
