//! Every reader of a user's files against damaged copies of valid files: pools, trajectory CSV
//! and `.npy`, system and training TOMLs. Each format gets at least 2,000 mutants, seeded:
//! truncations, random byte flips, and (for the binary formats) declared lengths up to 2^40
//! elements with the checksums made to match. Each mutant must end in a clear error naming the
//! file, or in a load that passed the format's own checks; none may panic, or allocate more
//! than a small multiple of the file's size.
//!
//! One test, one format after the other: the allocation count is the whole process's.

// A counting global allocator is an `unsafe impl` forwarding to `System`: the only unsafe
// code of the tests.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The system allocator, counting the bytes live and the most live since the last reset.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to `System` with its own arguments; the counters only
// observe the sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        PEAK.fetch_max(live, Ordering::Relaxed);
        // SAFETY: `layout` is the caller's, as `GlobalAlloc::alloc` requires.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` was allocated by `alloc` above with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Mutants of `bytes`: a truncation at every offset in `cuts`, then `flips` copies with one
/// to three random bytes changed.
fn mutants(
    bytes: &[u8],
    cuts: impl IntoIterator<Item = usize>,
    flips: usize,
    seed: u64,
) -> Vec<Vec<u8>> {
    let mut out: Vec<Vec<u8>> = cuts
        .into_iter()
        .map(|n| bytes[..n.min(bytes.len())].to_vec())
        .collect();
    let mut stream = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..flips {
        let mut copy = bytes.to_vec();
        for _ in 0..1 + stream.random_range(0..3) {
            let at = stream.random_range(0..copy.len());
            copy[at] ^= 1 << stream.random_range(0..8);
        }
        out.push(copy);
    }
    out
}

/// Writes each mutant to `path` and reads it with `read`: no panic, an error naming the file
/// or a load, and at most `16 x` the file's size (and 8 MiB of buffers) allocated on top of
/// what was live before. Returns how many mutants were tried and how many loaded.
fn check<T, E: std::fmt::Display>(
    format: &str,
    path: &Path,
    mutants: Vec<Vec<u8>>,
    read: impl Fn(&Path) -> Result<T, E>,
) -> (usize, usize) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let mut loaded = 0;
    for (i, bytes) in mutants.iter().enumerate() {
        std::fs::write(path, bytes).unwrap();
        let before = LIVE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        let result = catch_unwind(AssertUnwindSafe(|| read(path)));
        let peak = PEAK.load(Ordering::Relaxed) - before;
        let result = result.unwrap_or_else(|_| panic!("{format} mutant {i} panicked"));
        assert!(
            peak <= 16 * bytes.len() + (8 << 20),
            "{format} mutant {i}: {peak} bytes allocated for a file of {}",
            bytes.len()
        );
        match result {
            Ok(_) => loaded += 1,
            Err(err) => {
                let message = format!("{err}");
                assert!(
                    message.contains(&name),
                    "{format} mutant {i}: `{message}` does not name the file"
                );
            }
        }
    }
    (mutants.len(), loaded)
}

/// A pool's header JSON rewritten with `edit`, its checksum recomputed: the declared sizes of
/// an adversarial file rather than random damage.
fn with_header(pool: &[u8], edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
    let header_len = u32::from_le_bytes(pool[12..16].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&pool[16..16 + header_len]).unwrap();
    edit(&mut header);
    let json = serde_json::to_vec(&header).unwrap();
    let mut out = pool[..12].to_vec();
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&crc32fast_hash(&json).to_le_bytes());
    out.extend_from_slice(&pool[16 + header_len + 4..]);
    out
}

/// CRC-32 (IEEE), bit by bit: the pool format's checksum, computed here independently.
fn crc32fast_hash(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn pool_mutants(dir: &Path) -> (usize, usize) {
    let spec = lilad_systems::SystemSpec::builtin("sp").unwrap();
    let mut config = lilad_dataset::PoolConfig::from_spec(&spec);
    config.tasks = 3;
    config.pairs_per_task = 6;
    let pool = lilad_dataset::TaskPool::generate(&spec, &config, || {});
    let path = dir.join("hostile.pool");
    pool.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut all = mutants(&bytes, 0..bytes.len(), 1500, 1);
    let huge = [0u64, 1, 3, 1 << 20, 1 << 32, 1 << 40, u64::MAX / 2];
    for &tasks in &huge {
        for &pairs in &huge {
            for &dim in &huge {
                all.push(with_header(&bytes, |h| {
                    h["tasks"] = tasks.into();
                    h["pairs_per_task"] = pairs.into();
                    h["dim"] = dim.into();
                }));
            }
        }
    }
    check("pool", &path, all, |p| lilad_dataset::TaskPool::load(p))
}

fn trajectory_mutants(dir: &Path) -> [(usize, usize); 2] {
    let mut csv = String::from("position,velocity\n");
    for t in 0..40 {
        csv.push_str(&format!(
            "{},{}\n",
            (t as f64 * 0.3).sin(),
            (t as f64 * 0.3).cos()
        ));
    }
    let csv_path = dir.join("hostile.csv");
    let bytes = csv.into_bytes();
    let csv_result = check(
        "csv",
        &csv_path,
        mutants(&bytes, 0..bytes.len(), 2000, 2),
        lilad_dataset::recorded::read_trajectory,
    );

    let npy_path = dir.join("hostile.npy");
    let values: Vec<f64> = (0..80).map(|i| (i as f64 * 0.1).sin()).collect();
    lilad_dataset::recorded::write_npy_matrix(&npy_path, 2, &values).unwrap();
    let bytes = std::fs::read(&npy_path).unwrap();
    let mut all = mutants(&bytes, 0..bytes.len(), 1500, 3);
    // The header's declared shape, up to 2^40 rows and beyond, the header's length kept (its
    // padding before the newline shortened or lengthened to fit).
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let shape_at = text.find("'shape': (").unwrap();
    let shape_end = shape_at + text[shape_at..].find(')').unwrap() + 1;
    let newline = text.find('\n').unwrap();
    for rows in [
        "0",
        "1",
        "1099511627776",
        "18446744073709551615",
        "-1",
        "40, 2, 3",
    ] {
        for cols in ["2", "0", "1099511627776"] {
            let shape = format!("'shape': ({rows}, {cols})");
            let mut header = format!("{}{shape}{}", &text[..shape_at], &text[shape_end..newline]);
            let target = newline;
            while header.len() > target && header.ends_with(' ') {
                header.pop();
            }
            while header.len() < target {
                header.push(' ');
            }
            let mut mutant = header.into_bytes();
            mutant.extend_from_slice(&bytes[newline..]);
            all.push(mutant);
        }
    }
    let npy_result = check(
        "npy",
        &npy_path,
        all,
        lilad_dataset::recorded::read_trajectory,
    );
    [csv_result, npy_result]
}

fn toml_mutants(dir: &Path) -> [(usize, usize); 2] {
    let system = include_str!("../../../data/systems/sp.toml")
        .as_bytes()
        .to_vec();
    let path = dir.join("hostile-system.toml");
    let system_result = check(
        "system toml",
        &path,
        mutants(
            &system,
            (0..system.len()).step_by((system.len() / 1000).max(1)),
            1200,
            4,
        ),
        |p| lilad_systems::SystemSpec::from_file(p),
    );
    let spec = lilad_systems::SystemSpec::builtin("sp").unwrap();
    let config = lilad_trainer::TrainConfig::profile(
        lilad_trainer::Profile::Smoke,
        lilad_trainer::Method::Lilad,
        spec.dim(),
        &spec.train,
    );
    let training = config.to_toml().into_bytes();
    let path = dir.join("hostile-train.toml");
    let training_result = check(
        "training toml",
        &path,
        mutants(
            &training,
            (0..training.len()).step_by((training.len() / 1000).max(1)),
            1200,
            5,
        ),
        lilad_trainer::TrainConfig::from_toml_file,
    );
    [system_result, training_result]
}

#[test]
fn damaged_files_are_clear_errors_or_valid_loads_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let mut report = Vec::new();
    report.push(("pool", pool_mutants(dir.path())));
    let [csv, npy] = trajectory_mutants(dir.path());
    report.extend([("csv", csv), ("npy", npy)]);
    let [system, training] = toml_mutants(dir.path());
    report.extend([("system toml", system), ("training toml", training)]);
    for (format, (tried, loaded)) in &report {
        eprintln!("{format}: {tried} mutants tried, {loaded} loaded after the format's checks");
        assert!(*tried >= 2000, "{format}: only {tried} mutants");
    }
}
