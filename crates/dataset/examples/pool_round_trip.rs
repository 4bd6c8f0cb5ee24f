//! Generates a small multi-task pool, saves and loads it, draws a prompt batch and builds the
//! test protocol.
//!
//! ```text
//! cargo run -p lilad-dataset --example pool_round_trip [-- SYSTEM]
//! ```
//!
//! `SYSTEM` is a built-in name or a system file (`sp` by default). The pool is tiny (8 tasks of
//! 256 pairs) and lives in a temporary directory.

use lilad_dataset::{PoolConfig, PrefixLength, PromptSampler, StateScale, TaskPool, TestProtocol};
use lilad_systems::SystemSpec;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let system = std::env::args().nth(1).unwrap_or_else(|| "sp".to_string());
    let spec = SystemSpec::load(&system)?;

    // 8 parameter draws, 256 shuffled pairs each, cut from rollouts of 16 steps.
    let config = PoolConfig {
        tasks: 8,
        pairs_per_task: 256,
        rollout_steps: 16,
        seed: 1,
    };
    let pool = TaskPool::generate(&spec, &config, || {});
    println!(
        "pool of {}: {} tasks x {} pairs of {}-dimensional states ({} bytes of data)",
        pool.system(),
        pool.tasks(),
        pool.pairs_per_task(),
        pool.dim(),
        config.data_bytes(pool.dim())
    );
    println!(
        "task 0: parameters {:?}, first pair {:?} -> {:?}",
        pool.parameters(0),
        &pool.task_states(0)[..pool.dim()],
        &pool.task_next_states(0)[..pool.dim()]
    );

    // The checksummed file format, round trip.
    let dir = tempfile::tempdir()?;
    let path = dir.path().join(format!("{}.pool", pool.system()));
    pool.save(&path)?;
    let loaded = TaskPool::load_for(&path, &spec)?;
    assert_eq!(loaded, pool, "a saved pool loads back bit for bit");
    println!(
        "saved and loaded {} ({} bytes): identical",
        path.display(),
        std::fs::metadata(&path)?.len()
    );

    // Prompt batches for in-context training: 4 tasks of 9 to 17 pairs, batch k a pure function
    // of (seed, k).
    let (train, validation) = pool.train_validation_split(2);
    let sampler = PromptSampler::new(&pool, 4, PrefixLength::Uniform { min: 9, max: 17 }, 7)
        .with_tasks(train.clone());
    let batch = sampler.batch(0);
    assert_eq!(batch, sampler.batch(0));
    println!(
        "prompt batch 0: {} prompts x {} pairs x {} (tasks {:?}; {} training, {} validation tasks)",
        batch.tasks,
        batch.pairs,
        batch.dim,
        batch.task_ids,
        train.len(),
        validation.len()
    );
    println!(
        "state scale (RMS per coordinate): {:?}",
        StateScale::from_pool(&pool).scale
    );

    // The paper's test protocol, with 32-pair contexts.
    let protocol = TestProtocol::with_context_pairs(&spec, 32);
    let (converged, total) = protocol.ground_truth_converged(spec.converged_radius);
    println!(
        "test protocol: {} tasks, {} initial states, horizon {}, contexts of {} pairs; \
         {converged}/{total} ground-truth rollouts end within {} of the origin",
        protocol.tasks.len(),
        protocol.initial_state_count(),
        protocol.horizon,
        protocol.context_pairs,
        spec.converged_radius
    );
    let truth = protocol.ground_truth(0, 0);
    println!(
        "task 0 from {:?}: x_{} = {:?}",
        protocol.initial_state(0),
        protocol.horizon,
        &truth[truth.len() - protocol.dim..]
    );
    Ok(())
}
