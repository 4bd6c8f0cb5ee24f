//! A few dozen training steps of ICL or LILAD in the smoke profile on a tiny pool of the simple
//! pendulum, into a run directory with metrics, checkpoints and the trained model.
//!
//! ```text
//! cargo run -p lilad-trainer --example train_smoke [-- [icl|lilad] [OUT_DIR]]
//! ```
//!
//! LILAD by default; it starts from the `G` of an ICL model (the profile's warm start), so
//! that ICL trains first, into `OUT_DIR/icl`. `OUT_DIR` keeps the run (a temporary directory otherwise); its `model/`
//! directory is what `cargo run -p lilad-certify --example certify_rollout -- OUT_DIR/model`
//! certifies. The numbers say only that the pipeline runs: the smoke profile is far too short
//! to train a useful model.

use std::path::PathBuf;

use lilad_dataset::{PoolConfig, TaskPool};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Event, MODEL_DIR, Method, Profile, RunOptions, TrainConfig, run};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let method: Method = match args.next() {
        Some(name) => name.parse()?,
        None => Method::Lilad,
    };
    let scratch = tempfile::tempdir()?;
    let kept = args.next().map(PathBuf::from);
    let dir = kept.clone().unwrap_or_else(|| scratch.path().join("run"));

    let spec = SystemSpec::builtin("sp")?;
    let mut config = TrainConfig::profile(Profile::Smoke, method, spec.dim(), &spec.train);
    config.steps = 40;
    config.validate_every = 20;
    config.checkpoint_every = 20;
    println!(
        "{} on {}: {} steps, G and V of width {}, {} block(s), contexts of {} pairs",
        method.name(),
        spec.name,
        config.steps,
        config.model.d_model,
        config.model.n_layer,
        config.model.context
    );

    // The profile's pool sizes: 12 tasks of 200 pairs.
    let pool_config = PoolConfig {
        tasks: config.pool_tasks,
        pairs_per_task: config.pairs_per_task,
        rollout_steps: spec.pool.rollout_steps,
        seed: spec.pool.seed,
    };
    let pool = TaskPool::generate(&spec, &pool_config, || {});
    println!(
        "pool: {} tasks x {} pairs",
        pool.tasks(),
        pool.pairs_per_task()
    );

    let device = BackendKind::default().autodiff_device();
    // LILAD's G starts from a trained ICL model's: train that first.
    let initial_dynamics = match config.warm_start {
        Some(_) => {
            let icl = TrainConfig::profile(Profile::Smoke, Method::Icl, spec.dim(), &spec.train);
            let icl_dir = dir.join("icl");
            let options = RunOptions {
                dir: icl_dir.clone(),
                resume: false,
                stop_after: None,
                stop: None,
                beta_source: None,
                initial_dynamics: None,
            };
            run(
                &icl,
                &pool,
                spec.beta,
                device.clone(),
                &options,
                &mut |_| {},
            )?;
            println!(
                "ICL's G to start from: {} steps into {}",
                icl.steps,
                icl_dir.display()
            );
            Some(icl_dir.join(MODEL_DIR))
        }
        None => None,
    };
    let options = RunOptions {
        dir: dir.clone(),
        resume: false,
        stop_after: None,
        stop: None,
        beta_source: None,
        initial_dynamics,
    };
    let outcome = run(&config, &pool, spec.beta, device, &options, &mut |event| {
        if let Event::Step(record) = event {
            let step = &record.step;
            if step.step % 5 == 4 || record.validation.is_some() {
                let violation = step
                    .violation
                    .map_or(String::new(), |v| format!(", violation {v:.4}"));
                println!(
                    "step {:3} ({}): loss {:.4}, data {:.4}{violation}",
                    step.step + 1,
                    step.phase.name(),
                    step.loss,
                    step.data_loss
                );
            }
            if let Some(validation) = &record.validation {
                let rate = validation
                    .violation_rate
                    .map_or(String::new(), |r| format!(", violation rate {r:.3}"));
                println!("  validation: data {:.4}{rate}", validation.data_loss);
            }
        }
    })?;
    let model_dir = dir.join(MODEL_DIR);
    println!(
        "{} model ({} steps, V: {}) in {}{}",
        outcome.model.info.method.name(),
        outcome.model.info.steps,
        outcome.model.lyapunov.is_some(),
        model_dir.display(),
        if kept.is_some() {
            ""
        } else {
            " (a temporary directory, removed at exit: pass OUT_DIR to keep the run)"
        }
    );
    Ok(())
}
