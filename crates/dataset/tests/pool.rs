//! Pools: reproducibility, the pairs themselves, the file format and its failure modes.

use std::path::Path;

use lilad_dataset::{PoolConfig, PoolError, TaskPool};
use lilad_systems::{BUILTIN_SYSTEMS, SystemSpec};

fn small(seed: u64) -> PoolConfig {
    PoolConfig {
        tasks: 6,
        pairs_per_task: 150,
        rollout_steps: 20,
        seed,
    }
}

fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn same_seed_gives_bit_identical_pools_on_one_and_two_threads() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let one = on_threads(1, || TaskPool::generate(&spec, &small(3), || {}));
        let two = on_threads(2, || TaskPool::generate(&spec, &small(3), || {}));
        assert!(one == two, "{name}: pools differ between 1 and 2 threads");
        let other = TaskPool::generate(&spec, &small(4), || {});
        assert_ne!(one.states(), other.states(), "{name}: the seed must matter");
    }
}

#[test]
fn streaming_generation_writes_the_same_file_as_generate_then_save() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SystemSpec::builtin("mg").unwrap();
    let (a, b) = (dir.path().join("a.pool"), dir.path().join("b.pool"));
    on_threads(2, || {
        TaskPool::generate_to_file(&spec, &small(8), &a, || {})
    })
    .unwrap();
    TaskPool::generate(&spec, &small(8), || {})
        .save(&b)
        .unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn pairs_are_true_transitions_and_shuffled() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let pool = TaskPool::generate(&spec, &small(5), || {});
        let d = spec.dim();
        let tasks = spec.draw_tasks(5, pool.tasks());
        for (i, task) in tasks.iter().enumerate() {
            assert_eq!(pool.parameters(i), &task.params[..]);
            let (xs, ys) = (pool.task_states(i), pool.task_next_states(i));
            let mut chained = 0;
            for j in 0..pool.pairs_per_task() {
                let x: Vec<f64> = xs[j * d..(j + 1) * d].iter().map(|&v| v as f64).collect();
                let fx = task.step(&x);
                for (k, (&y, f)) in ys[j * d..(j + 1) * d].iter().zip(&fx).enumerate() {
                    // x was rounded to f32, so compare with f32-level tolerance.
                    assert!(
                        (y as f64 - f).abs() <= 1e-5 * (1.0 + f.abs()),
                        "{name} task {i} pair {j} coord {k}"
                    );
                }
                if j + 1 < pool.pairs_per_task()
                    && ys[j * d..(j + 1) * d] == xs[(j + 1) * d..(j + 2) * d]
                {
                    chained += 1;
                }
            }
            // In temporal order every pair would chain into the next; shuffled, almost none do.
            assert!(
                chained * 10 < pool.pairs_per_task(),
                "{name}: {chained} consecutive pairs chain"
            );
        }
    }
}

#[test]
fn save_load_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub").join("seir.pool");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let spec = SystemSpec::builtin("seir").unwrap();
    let pool = TaskPool::generate(&spec, &small(2), || {});
    pool.save(&path).unwrap();
    assert!(
        TaskPool::load(&path).unwrap() == pool,
        "loaded pool differs from the saved one"
    );
    assert!(TaskPool::load_for(&path, &spec).unwrap() == pool);
    // Atomic save: nothing but the pool is left in the directory.
    let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("seir.pool")]);
}

fn saved(dir: &Path) -> (std::path::PathBuf, Vec<u8>) {
    let path = dir.join("p.pool");
    TaskPool::generate(&SystemSpec::builtin("sp").unwrap(), &small(1), || {})
        .save(&path)
        .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    (path, bytes)
}

#[test]
fn truncated_file() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = saved(dir.path());
    for keep in [bytes.len() - 1, bytes.len() / 2, 40, 10, 0] {
        std::fs::write(&path, &bytes[..keep]).unwrap();
        let err = TaskPool::load(&path).unwrap_err();
        assert!(
            matches!(
                err,
                PoolError::Length { .. } | PoolError::NotAPool { .. } | PoolError::Corrupted { .. }
            ),
            "keeping {keep} bytes: {err:?}"
        );
        assert!(err.to_string().contains("p.pool"), "{err}");
    }
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let message = TaskPool::load(&path).unwrap_err().to_string();
    assert!(message.contains("truncated"), "{message}");
}

#[test]
fn corrupted_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = saved(dir.path());
    // A flipped bit in the data, in the header, and in the trailer.
    for position in [bytes.len() / 2, 30, bytes.len() - 2] {
        let mut damaged = bytes.clone();
        damaged[position] ^= 0x10;
        std::fs::write(&path, &damaged).unwrap();
        let message = TaskPool::load(&path).unwrap_err().to_string();
        assert!(
            message.contains("corrupted") && message.contains("checksum"),
            "byte {position}: {message}"
        );
    }
}

#[test]
fn not_a_pool_and_other_versions() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = saved(dir.path());
    std::fs::write(&path, b"x,y\n1,2\n3,4\n5,6\n7,8\n").unwrap();
    assert!(
        TaskPool::load(&path)
            .unwrap_err()
            .to_string()
            .contains("not a lilad pool file")
    );
    let mut future = bytes.clone();
    future[8] = 9;
    std::fs::write(&path, &future).unwrap();
    let message = TaskPool::load(&path).unwrap_err().to_string();
    assert!(
        message.contains("version 9") && message.contains("regenerate"),
        "{message}"
    );
    assert!(matches!(
        TaskPool::load(dir.path().join("missing.pool")),
        Err(PoolError::Io { .. })
    ));
}

#[test]
fn a_pool_of_another_system_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path());
    let message = TaskPool::load_for(&path, &SystemSpec::builtin("dp").unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        message.contains("pool of system `sp`") && message.contains("expected `dp`"),
        "{message}"
    );
    let mut edited = SystemSpec::builtin("sp").unwrap();
    edited.discretisation.dt = 0.25;
    let message = TaskPool::load_for(&path, &edited).unwrap_err().to_string();
    assert!(
        message.contains("another definition") && message.contains("generate it again"),
        "{message}"
    );
}

#[test]
fn data_size_is_what_the_config_says() {
    let spec = SystemSpec::builtin("pde").unwrap();
    let paper = PoolConfig::from_spec(&spec);
    assert_eq!((paper.tasks, paper.pairs_per_task), (60, 200_000));
    // 60 tasks x 200K pairs x 2 states x 100 coordinates x 4 bytes.
    assert_eq!(paper.data_bytes(spec.dim()), 9_600_000_000);
}
