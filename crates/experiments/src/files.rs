//! Durable writes of the pipeline's outputs.

use std::path::Path;

use anyhow::{Context, Result};

/// Writes `contents` to `path` atomically and durably
/// ([`lilad_dataset::atomic::write_atomic`]: a temporary file in the same directory, synced,
/// then a rename), so an interrupted run leaves the old file or the new one, never half of one.
/// The error names `path`.
pub(crate) fn write_atomic(path: &Path, contents: &[u8]) -> Result<()> {
    lilad_dataset::atomic::write_atomic(path, contents)
        .with_context(|| format!("writing {}", path.display()))
}
