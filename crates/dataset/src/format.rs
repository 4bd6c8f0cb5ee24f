//! The pool file format, version 1.
//!
//! ```text
//! magic        8 bytes   b"LILADPL\0"
//! version      u32 LE    1
//! header_len   u32 LE
//! header       header_len bytes of JSON (serde): system, dimension, sizes, seed, parameters
//! header_crc   u32 LE    CRC-32 of the header bytes
//! data         for each task: states [N, d] f32 LE, then next states [N, d] f32 LE;
//!              then, in a recorded pool, each held-out trajectory's rows [T, d] f32 LE
//! data_crc     u32 LE    CRC-32 of the data bytes
//! ```
//! A pool made from recorded trajectories ([`crate::recorded`]) says so in its header
//! (`recorded`: where the data came from, the equilibrium shift, the held-out trajectories and
//! their lengths); a generated pool has no such field (it is omitted, not written empty), so a
//! generated pool's bytes are fixed by its configuration alone.
//! The header fixes the data length, so a truncated file is caught before any data are read;
//! the two CRCs catch damaged bytes. Data stream through a fixed-size buffer in both
//! directions, so reading or writing never holds a second copy of the pool.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::{NamedTempFile, temporary_beside};
use crate::error::PoolError;

pub(crate) const MAGIC: &[u8; 8] = b"LILADPL\0";
pub(crate) const VERSION: u32 = 1;
/// Headers are small (parameters of each task); anything larger is damage.
const MAX_HEADER: u32 = 256 << 20;
/// Bytes converted per read or write call.
const CHUNK: usize = 1 << 20;

/// What a pool file says about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoolHeader {
    /// System name.
    pub system: String,
    /// Fingerprint of the system definition the pool was made from.
    pub spec_fingerprint: String,
    /// State dimension `d`.
    pub dim: usize,
    /// Number of tasks `M`.
    pub tasks: usize,
    /// Pairs per task `N`.
    pub pairs_per_task: usize,
    /// Pairs per rollout used to cut the pairs.
    pub rollout_steps: usize,
    /// Seed of the pool.
    pub seed: u64,
    /// Parameter names.
    pub parameter_names: Vec<String>,
    /// Parameters of each task, `[M][p]`.
    pub parameters: Vec<Vec<f64>>,
    /// What a pool made from recorded trajectories was made from (absent for generated pools).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorded: Option<RecordedHeader>,
}

/// The header of a pool made from recorded trajectories.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedHeader {
    /// The directory the trajectories were read from, as given.
    pub source: String,
    /// Names of the training tasks (their directories), `[M]`.
    pub task_names: Vec<String>,
    /// Names of the state coordinates (a CSV header), empty when the files had none.
    pub state_names: Vec<String>,
    /// The equilibrium subtracted from every state (all zeros when none was given).
    pub shift: Vec<f64>,
    /// Sampling interval of the rows, when the user gave it.
    pub sampling_interval: Option<f64>,
    /// Tasks held out for evaluation, with their trajectories' names and lengths; their rows
    /// follow the training tasks in the data.
    pub held_out: Vec<HeldOutHeader>,
}

/// One held-out task in a recorded pool's header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldOutHeader {
    /// The task (its directory name).
    pub name: String,
    /// Its trajectories: file name and number of rows.
    pub trajectories: Vec<(String, usize)>,
}

impl RecordedHeader {
    /// `f32` values of all held-out trajectories.
    pub(crate) fn held_out_values(&self, dim: usize) -> usize {
        dim * self
            .held_out
            .iter()
            .flat_map(|task| task.trajectories.iter().map(|(_, rows)| rows))
            .sum::<usize>()
    }
}

impl PoolHeader {
    /// `f32` values of one task: states and next states.
    pub(crate) fn task_values(&self) -> usize {
        2 * self.pairs_per_task * self.dim
    }

    /// Whether a recorded section names every task and shifts every coordinate (true for a
    /// generated pool, which has none).
    pub(crate) fn recorded_fits(&self) -> bool {
        self.recorded
            .as_ref()
            .is_none_or(|r| r.task_names.len() == self.tasks && r.shift.len() == self.dim)
    }

    /// `f32` values of the held-out trajectories (0 for a generated pool).
    pub(crate) fn held_out_values(&self) -> usize {
        self.recorded
            .as_ref()
            .map_or(0, |r| r.held_out_values(self.dim))
    }

    /// The data's size in bytes, `None` where a declared size overflows (a damaged or hostile
    /// header): checked before any other size is computed from the header, so that those
    /// cannot overflow.
    fn data_bytes(&self) -> Option<u64> {
        let task_values = 2usize
            .checked_mul(self.pairs_per_task)?
            .checked_mul(self.dim)?;
        let values = self.tasks.checked_mul(task_values)?;
        let held_out = match &self.recorded {
            None => 0,
            Some(recorded) => recorded
                .held_out
                .iter()
                .flat_map(|task| task.trajectories.iter().map(|(_, rows)| *rows))
                .try_fold(0usize, |sum, rows| sum.checked_add(rows))?
                .checked_mul(self.dim)?,
        };
        u64::try_from(values.checked_add(held_out)?)
            .ok()?
            .checked_mul(4)
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> PoolError + '_ {
    move |source| PoolError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes a pool task by task into a temporary file that replaces `path` only when complete.
pub(crate) struct PoolWriter {
    path: PathBuf,
    temporary: PathBuf,
    /// Removed on drop unless renamed into place by `finish`.
    out: BufWriter<NamedTempFile>,
    crc: crc32fast::Hasher,
    bytes: Vec<u8>,
    tasks_left: usize,
    task_values: usize,
    held_out_left: usize,
}

impl PoolWriter {
    pub(crate) fn create(path: &Path, header: &PoolHeader) -> Result<Self, PoolError> {
        let file = temporary_beside(path).map_err(io(path))?;
        let temporary = file.path().to_path_buf();
        let mut out = BufWriter::with_capacity(CHUNK, file);
        let json = serde_json::to_vec(header).expect("a pool header serialises");
        let mut preamble = Vec::with_capacity(json.len() + 20);
        preamble.extend_from_slice(MAGIC);
        preamble.extend_from_slice(&VERSION.to_le_bytes());
        preamble.extend_from_slice(&(json.len() as u32).to_le_bytes());
        preamble.extend_from_slice(&json);
        preamble.extend_from_slice(&crc32fast::hash(&json).to_le_bytes());
        out.write_all(&preamble).map_err(io(&temporary))?;
        Ok(Self {
            path: path.to_path_buf(),
            temporary,
            out,
            crc: crc32fast::Hasher::new(),
            bytes: Vec::with_capacity(CHUNK),
            tasks_left: header.tasks,
            task_values: header.task_values(),
            held_out_left: header.held_out_values(),
        })
    }

    /// Appends the next task's states and next states (`[N, d]` each).
    #[track_caller]
    pub(crate) fn write_task(
        &mut self,
        states: &[f32],
        next_states: &[f32],
    ) -> Result<(), PoolError> {
        assert!(
            self.tasks_left > 0,
            "more tasks written than the header announces"
        );
        assert_eq!(
            states.len() + next_states.len(),
            self.task_values,
            "task has the wrong number of values"
        );
        self.write_values(states)?;
        self.write_values(next_states)?;
        self.tasks_left -= 1;
        Ok(())
    }

    /// Appends the rows of the next held-out trajectory (`[T, d]`), after every task.
    #[track_caller]
    pub(crate) fn write_held_out(&mut self, rows: &[f32]) -> Result<(), PoolError> {
        assert!(
            self.tasks_left == 0 && rows.len() <= self.held_out_left,
            "held-out rows written before the tasks, or more than the header announces"
        );
        self.write_values(rows)?;
        self.held_out_left -= rows.len();
        Ok(())
    }

    fn write_values(&mut self, values: &[f32]) -> Result<(), PoolError> {
        for chunk in values.chunks(CHUNK / 4) {
            self.bytes.clear();
            self.bytes
                .extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
            self.crc.update(&self.bytes);
            self.out
                .write_all(&self.bytes)
                .map_err(io(&self.temporary))?;
        }
        Ok(())
    }

    /// Writes the checksum, syncs and moves the file into place.
    pub(crate) fn finish(mut self) -> Result<(), PoolError> {
        assert_eq!(
            (self.tasks_left, self.held_out_left),
            (0, 0),
            "fewer tasks or held-out rows written than the header announces"
        );
        let crc = std::mem::take(&mut self.crc).finalize();
        self.out
            .write_all(&crc.to_le_bytes())
            .map_err(io(&self.temporary))?;
        let file = self
            .out
            .into_inner()
            .map_err(|e| io(&self.temporary)(e.into_error()))?;
        // An unfinished pool never replaces anything: dropped before this, the temporary
        // file is removed.
        crate::atomic::persist(file, &self.path).map_err(io(&self.path))?;
        Ok(())
    }
}

/// What a pool file holds.
pub(crate) struct PoolData {
    pub(crate) header: PoolHeader,
    pub(crate) states: Vec<f32>,
    pub(crate) next_states: Vec<f32>,
    /// The held-out trajectories' rows, one after the other (empty for a generated pool).
    pub(crate) held_out: Vec<f32>,
}

/// Reads a pool file, checking everything.
pub(crate) fn read(path: &Path) -> Result<PoolData, PoolError> {
    let corrupted = |detail: String| PoolError::Corrupted {
        path: path.to_path_buf(),
        detail,
    };
    let file = File::open(path).map_err(io(path))?;
    let on_disk = file.metadata().map_err(io(path))?.len();
    let mut input = BufReader::with_capacity(CHUNK, file);

    let mut preamble = [0u8; 16];
    if input.read_exact(&mut preamble).is_err() || &preamble[..8] != MAGIC {
        return Err(PoolError::NotAPool {
            path: path.to_path_buf(),
        });
    }
    let version = u32::from_le_bytes(preamble[8..12].try_into().unwrap());
    if version != VERSION {
        return Err(PoolError::Version {
            path: path.to_path_buf(),
            found: version,
            expected: VERSION,
        });
    }
    let header_len = u32::from_le_bytes(preamble[12..16].try_into().unwrap());
    if header_len > MAX_HEADER || 16 + header_len as u64 + 4 > on_disk {
        return Err(corrupted(format!(
            "header length {header_len} does not fit a file of {on_disk} bytes"
        )));
    }
    let mut json = vec![0u8; header_len as usize + 4];
    input.read_exact(&mut json).map_err(io(path))?;
    let stored_crc = u32::from_le_bytes(json[header_len as usize..].try_into().unwrap());
    json.truncate(header_len as usize);
    if crc32fast::hash(&json) != stored_crc {
        return Err(corrupted("header checksum mismatch".into()));
    }
    let header: PoolHeader = serde_json::from_slice(&json).map_err(|e| {
        corrupted(format!(
            "header does not parse: {}",
            crate::quoted(&e.to_string())
        ))
    })?;
    if header.parameters.len() != header.tasks
        || header
            .parameters
            .iter()
            .any(|p| p.len() != header.parameter_names.len())
        || header.dim == 0
        || !header.recorded_fits()
    {
        return Err(corrupted("header sizes are inconsistent".into()));
    }
    let expected = header
        .data_bytes()
        .and_then(|data| data.checked_add(16 + header_len as u64 + 4 + 4));
    let Some(expected) = expected else {
        return Err(corrupted("header sizes overflow".into()));
    };
    if expected != on_disk {
        return Err(PoolError::Length {
            path: path.to_path_buf(),
            expected,
            found: on_disk,
        });
    }

    let per_array = header.pairs_per_task * header.dim;
    let mut states = vec![0f32; header.tasks * per_array];
    let mut next_states = vec![0f32; header.tasks * per_array];
    let mut crc = crc32fast::Hasher::new();
    let mut bytes = vec![0u8; CHUNK];
    let mut read_values = |values: &mut [f32]| -> Result<(), PoolError> {
        for chunk in values.chunks_mut(CHUNK / 4) {
            let buf = &mut bytes[..chunk.len() * 4];
            input.read_exact(buf).map_err(io(path))?;
            crc.update(buf);
            for (v, b) in chunk.iter_mut().zip(buf.chunks_exact(4)) {
                *v = f32::from_le_bytes(b.try_into().unwrap());
            }
        }
        Ok(())
    };
    for t in 0..header.tasks {
        let range = t * per_array..(t + 1) * per_array;
        read_values(&mut states[range.clone()])?;
        read_values(&mut next_states[range])?;
    }
    let mut held_out = vec![0f32; header.held_out_values()];
    read_values(&mut held_out)?;
    let mut trailer = [0u8; 4];
    input.read_exact(&mut trailer).map_err(io(path))?;
    if crc.finalize() != u32::from_le_bytes(trailer) {
        return Err(corrupted("data checksum mismatch".into()));
    }
    Ok(PoolData {
        header,
        states,
        next_states,
        held_out,
    })
}
