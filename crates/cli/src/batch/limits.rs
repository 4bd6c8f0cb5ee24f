//! What a rollout may ask of memory and disk, checked before any work.
//!
//! A chunk's rollouts are held whole until written: `--chunk` states are cut to fewer for a
//! long horizon ([`chunk_states`]) so that a chunk holds about `--chunk-memory` (by default
//! [`CHUNK_MEMORY`]), and a
//! `--steps` whose single rollout, or whose output files, cannot be held is refused with the
//! numbers ([`check_steps`], [`check_outputs`]).

use std::path::Path;

use anyhow::{Result, bail};

/// Memory a chunk's rollouts may hold by default, in MiB (`--chunk-memory`).
pub const CHUNK_MEMORY: u64 = 256;

/// Bytes one rollout of `steps` steps of a `d`-dimensional state holds until written: per
/// state, the trajectory in `f64` and in the model's `f32` with the copies the rollout makes
/// (about 40 bytes a value), and per step `gamma` (`f64`), `V` (`f32`) and the attenuation
/// flag. `None` where the count overflows.
fn rollout_bytes(steps: usize, d: usize) -> Option<u64> {
    let per_step = 40 * d as u64 + 24;
    (steps as u64).checked_add(1)?.checked_mul(per_step)
}

/// `--steps` refused where the rollout cannot be counted or held: `steps + 1` states overflow,
/// or one rollout needs more memory than the machine has available (where it says).
pub fn check_steps(steps: usize, d: usize) -> Result<()> {
    if steps.checked_add(1).is_none() {
        bail!(
            "--steps {steps}: a rollout holds steps + 1 states, which overflows; give a horizon \
             below {}",
            usize::MAX
        );
    }
    let Some(bytes) = rollout_bytes(steps, d) else {
        bail!("--steps {steps}: one rollout would hold more than 2^64 bytes; roll out fewer steps");
    };
    if let Some(available) = available_memory()
        && bytes > available
    {
        bail!(
            "--steps {steps}: one rollout holds about {} in memory, the machine has {} \
             available; roll out fewer steps (a second run can continue from the last state)",
            size(bytes),
            size(available)
        );
    }
    Ok(())
}

/// States a chunk: `requested`, or fewer where a chunk's rollouts would hold more than
/// `budget` bytes; at least 1. The rollouts do not depend on it.
pub fn chunk_states(requested: usize, budget: u64, steps: usize, d: usize) -> usize {
    let each = rollout_bytes(steps, d).unwrap_or(u64::MAX).max(1);
    let fits = usize::try_from(budget / each).unwrap_or(usize::MAX);
    requested.min(fits).max(1)
}

/// Bytes of a float64 `.npy` array of `shape`, its header included (`np.save` pads the header
/// of a shape of a few numbers to 128 bytes); `None` past `u64`.
fn npy_bytes(shape: &[usize]) -> Option<u64> {
    shape
        .iter()
        .try_fold(8u64, |bytes, &n| bytes.checked_mul(n as u64))?
        .checked_add(128)
}

/// The outputs `(option, path, shape)` refused where a file could not hold them (its size
/// past what a file's length can say) or their file systems have less free space than they
/// need (where the system says; every file counted whole, whether or not it replaces one).
pub fn check_outputs(steps: usize, outputs: &[(&str, &Path, Vec<usize>)]) -> Result<()> {
    let mut needs: Vec<(u64, &Path, u64)> = Vec::new();
    for (option, path, shape) in outputs {
        let bytes = npy_bytes(shape).filter(|&b| i64::try_from(b).is_ok());
        let Some(bytes) = bytes else {
            bail!(
                "--steps {steps}: {option} {} would be a float64 array {shape:?}, more bytes \
                 than a file can hold; roll out fewer steps or states",
                path.display()
            );
        };
        let Some((system, _)) = free_space(folder(path)) else {
            continue;
        };
        match needs.iter_mut().find(|(s, _, _)| *s == system) {
            Some((_, _, need)) => *need = need.saturating_add(bytes),
            None => needs.push((system, folder(path), bytes)),
        }
    }
    for (_, dir, need) in needs {
        if let Some((_, free)) = free_space(dir)
            && need > free
        {
            bail!(
                "--steps {steps}: the outputs need {} on the file system of {}, which has {} \
                 free; roll out fewer steps or states, or write them elsewhere",
                size(need),
                dir.display(),
                size(free)
            );
        }
    }
    Ok(())
}

/// The folder a file is written in.
fn folder(path: &Path) -> &Path {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    }
}

/// `(file system id, bytes free to this user)` of the file system holding `dir`.
#[cfg(unix)]
fn free_space(dir: &Path) -> Option<(u64, u64)> {
    let stat = nix::sys::statvfs::statvfs(dir).ok()?;
    #[allow(clippy::useless_conversion)] // the widths differ between platforms
    let (blocks, fragment) = (
        u64::from(stat.blocks_available()),
        u64::from(stat.fragment_size()),
    );
    #[allow(clippy::useless_conversion)]
    Some((
        u64::from(stat.filesystem_id()),
        blocks.saturating_mul(fragment),
    ))
}

#[cfg(not(unix))]
fn free_space(_: &Path) -> Option<(u64, u64)> {
    None
}

/// Memory available to a new allocation (Linux's `MemAvailable`), where the system says.
fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// `bytes` for a person: `1.5 GiB`.
fn size(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["bytes", "KiB", "MiB", "GiB", "TiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} bytes")
    } else {
        format!("{value:.1} {}", UNITS[unit])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_horizon_shrinks_the_chunk_to_the_budget_and_never_below_one_state() {
        let budget = CHUNK_MEMORY << 20;
        assert_eq!(chunk_states(8192, budget, 100, 2), 8192);
        let long = chunk_states(8192, budget, 1_000_000, 2);
        assert!((1..8192).contains(&long));
        assert!(long as u64 * rollout_bytes(1_000_000, 2).unwrap() <= budget);
        assert_eq!(chunk_states(8192, budget, usize::MAX - 1, 2), 1);
        assert_eq!(chunk_states(8192, budget, usize::MAX, 2), 1);
        assert_eq!(chunk_states(8192, 1 << 20, 1000, 2), 10);
    }

    #[test]
    fn outputs_past_a_files_length_are_refused_naming_steps() {
        let err = check_outputs(
            usize::MAX - 1,
            &[("--out", Path::new("x.npy"), vec![2, usize::MAX, 2])],
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("--steps") && err.contains("--out x.npy"),
            "{err}"
        );
        assert_eq!(size(512), "512 bytes");
        assert_eq!(size(3 << 30), "3.0 GiB");
    }
}
