//! Training runs: LILAD learns, frozen means frozen, resume is exact, checkpoints are atomic,
//! bad configurations and diverging runs stop with clear errors.

use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use lilad_dataset::{PoolConfig, PrefixLength, PromptSampler, StateScale, TaskPool};
use lilad_lyapunov::TrainedModel;
use lilad_systems::SystemSpec;
use lilad_tensor::{BackendKind, Tensor, tensor_from_f32, tensor_to_vec};
use lilad_trainer::{
    CONFIG_FILE, Event, LOCK_FILE, LyapunovFit, LyapunovLossConfig, MatrixLayout, Method,
    MetricsRecord, Phase, Profile, RunOptions, RunOutcome, TrainConfig, TrainError, Trainer,
    ViolationForm, data_loss, read_metrics, run, violation_loss,
};

/// Every float parameter of a module, in visiting order.
struct Collect(Vec<Vec<f32>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(tensor_to_vec(param.val()));
    }
}

fn parameters<M: Module>(module: &M) -> Vec<Vec<f32>> {
    let mut collect = Collect(Vec::new());
    module.visit(&mut collect);
    collect.0
}

/// The pendulum's own training settings (its system file's `[train]`).
fn sp_defaults() -> lilad_trainer::TrainDefaults {
    SystemSpec::builtin("sp").unwrap().train
}

fn pendulum_pool(tasks: usize, pairs: usize) -> (TaskPool, f64) {
    let spec = SystemSpec::builtin("sp").unwrap();
    let config = PoolConfig {
        tasks,
        pairs_per_task: pairs,
        rollout_steps: 20,
        seed: 3,
    };
    (TaskPool::generate(&spec, &config, || {}), spec.beta)
}

/// A tiny LILAD configuration.
fn tiny(method: Method, steps: u64) -> TrainConfig {
    // Algorithm 1 itself: both models from their seeded initialisation (the warm start has
    // tests of its own below).
    let mut config = TrainConfig::from_scratch(Profile::Smoke, method, 2, &sp_defaults());
    config.steps = steps;
    config.pool_tasks = 12;
    config.pairs_per_task = 100;
    config.validation_tasks = 3;
    config.validation_batches = 2;
    config.batch_tasks = 8;
    config.model.context = 12;
    config.checkpoint_every = 5;
    config.validate_every = 1000;
    config
}

fn device() -> lilad_tensor::Device {
    BackendKind::default().autodiff_device()
}

#[test]
fn a_few_hundred_lilad_steps_lower_the_validation_loss_and_the_violation_rate() {
    let (pool, beta) = pendulum_pool(12, 100);
    let mut config = tiny(Method::Lilad, 300);
    config.model.d_model = 32;
    config.dynamics.learning_rate = 3e-3;
    config.lyapunov.learning_rate = 3e-3;
    let mut trainer = Trainer::new(config, &pool, beta, device()).unwrap();
    let initial_loss = trainer.validate().unwrap().data_loss;
    // Validation after every pair of phases (G then V, 10 steps each). The untrained G predicts
    // almost 0, which no V can fault, so the violation rate is compared between the first and
    // the last pairs of phases, once G predicts something.
    let mut rates = Vec::new();
    let mut last_loss = initial_loss;
    while !trainer.is_done() {
        trainer.train_step().unwrap();
        if trainer.step_index().is_multiple_of(20) {
            let v = trainer.validate().unwrap();
            rates.push(v.violation_rate.unwrap());
            last_loss = v.data_loss;
        }
    }
    assert!(
        last_loss < 0.5 * initial_loss,
        "validation data loss went from {initial_loss} to {last_loss}"
    );
    let mean = |r: &[f32]| r.iter().sum::<f32>() / r.len() as f32;
    let (early, late) = (mean(&rates[..3]), mean(&rates[rates.len() - 3..]));
    assert!(
        late < 0.75 * early,
        "violation rate went from {early} to {late} ({rates:?})"
    );
}

#[test]
fn the_frozen_model_is_bit_identical_across_its_partners_phase() {
    let (pool, beta) = pendulum_pool(12, 100);
    let mut config = tiny(Method::Lilad, 40);
    config.switch_every = 4;
    let mut trainer = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
    let mut phases_seen = [false, false];
    while !trainer.is_done() {
        let k = trainer.step_index();
        let dynamics_before = parameters(trainer.dynamics());
        let lyapunov_before = parameters(trainer.lyapunov().unwrap());
        let metrics = trainer.train_step().unwrap();
        let dynamics_after = parameters(trainer.dynamics());
        let lyapunov_after = parameters(trainer.lyapunov().unwrap());
        let expected = if config.is_lyapunov_step(k) {
            Phase::Lyapunov
        } else {
            Phase::Dynamics
        };
        assert_eq!(metrics.phase, expected, "step {k}");
        match metrics.phase {
            Phase::Dynamics => {
                phases_seen[0] = true;
                assert!(
                    lyapunov_before == lyapunov_after,
                    "V changed in G's step {k}"
                );
                assert!(
                    dynamics_before != dynamics_after,
                    "G did not move at step {k}"
                );
            }
            Phase::Lyapunov => {
                assert!(
                    dynamics_before == dynamics_after,
                    "G changed in V's step {k}"
                );
                // With no (or a vanishing) violation in the batch V's gradient is too small to
                // move an f32 weight; it has to move over the phase as a whole.
                phases_seen[1] |= lyapunov_before != lyapunov_after;
            }
        }
    }
    assert_eq!(phases_seen, [true, true], "G moved in its phases, V in its");
}

/// Every float parameter's gradient in `grads`, in `module`'s visiting order.
struct CollectGradients<'g>(&'g burn::optim::GradientsParams, Vec<Vec<f32>>);

impl ModuleVisitor for CollectGradients<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grad = self
            .0
            .get::<D>(param.id)
            .expect("every parameter has a gradient");
        self.1.push(tensor_to_vec(grad));
    }
}

fn gradients<M: Module>(module: &M, grads: &burn::optim::GradientsParams) -> Vec<Vec<f32>> {
    let mut collect = CollectGradients(grads, Vec::new());
    module.visit(&mut collect);
    collect.1
}

/// The Euclidean norm.
fn norm<'a>(values: impl Iterator<Item = &'a f32>) -> f64 {
    values.map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

/// Asserts that every parameter's gradient in `a` lies within `relative` of its own norm in
/// `b`, plus `of_whole` of the norm of all of `b`.
#[track_caller]
fn assert_gradients_close(
    a: &[Vec<f32>],
    b: &[Vec<f32>],
    relative: f64,
    of_whole: f64,
    what: &str,
) {
    assert_eq!(a.len(), b.len(), "{what}: parameter counts");
    let whole_norm = norm(b.iter().flatten());
    for (i, (a, b)) in a.iter().zip(b).enumerate() {
        let difference = norm(
            a.iter()
                .zip(b)
                .map(|(x, y)| x - y)
                .collect::<Vec<_>>()
                .iter(),
        );
        let bound = relative * norm(b.iter()) + of_whole * whole_norm;
        assert!(
            difference <= bound,
            "{what}, parameter {i}: the gradients differ by {difference:e} > {bound:e}"
        );
    }
}

#[test]
fn a_step_cut_into_uneven_shards_has_the_gradient_and_the_losses_of_one_graph() {
    let (pool, beta) = pendulum_pool(12, 100);
    for method in [Method::Icl, Method::Lilad] {
        let mut config = tiny(method, 10);
        config.batch_shards = 1;
        // Steps too small to move an f32 weight of the initial scale (only weights at 0 move,
        // by about 1e-15): both runs keep the same models to that, so the gradients of V's
        // phase (steps 5..10) are compared on the same weights too.
        config.dynamics.learning_rate = 1e-15;
        config.lyapunov.learning_rate = 1e-15;
        let mut whole = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
        // burn initialises parameters lazily, from the backend's one seeded generator: read
        // them now, before the second trainer seeds it again.
        let initial = (
            parameters(whole.dynamics()),
            whole.lyapunov().map(parameters),
        );
        // 8 prompts in shards of 3, 3 and 2.
        config.batch_shards = 3;
        let mut sharded = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
        let sharded_initial = (
            parameters(sharded.dynamics()),
            sharded.lyapunov().map(parameters),
        );
        assert!(
            initial == sharded_initial,
            "both runs start from the same weights"
        );
        for k in 0..config.steps {
            let (whole_grads, whole_metrics) = whole.next_step_gradients().unwrap();
            let (sharded_grads, sharded_metrics) = sharded.next_step_gradients().unwrap();
            assert_eq!(
                whole_metrics.phase, sharded_metrics.phase,
                "{method:?} step {k}"
            );
            let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * b.abs().max(1e-6);
            assert!(
                close(sharded_metrics.loss, whole_metrics.loss)
                    && close(sharded_metrics.data_loss, whole_metrics.data_loss),
                "{method:?} step {k}: {sharded_metrics:?} against {whole_metrics:?}"
            );
            match (sharded_metrics.violation, whole_metrics.violation) {
                (Some(a), Some(b)) => assert!(close(a, b), "{method:?} step {k}: {a} against {b}"),
                (a, b) => assert_eq!(a, b),
            }
            let (a, b) = match whole_metrics.phase {
                Phase::Dynamics => (
                    gradients(sharded.dynamics(), &sharded_grads),
                    gradients(whole.dynamics(), &whole_grads),
                ),
                Phase::Lyapunov => (
                    gradients(sharded.lyapunov().unwrap(), &sharded_grads),
                    gradients(whole.lyapunov().unwrap(), &whole_grads),
                ),
            };
            // Per tensor, relative to its own size and (for gradients that nearly cancel, a
            // few 1e-9 against 1e-4 elsewhere) to the size of the whole gradient.
            assert_gradients_close(&a, &b, 1e-4, 1e-6, &format!("{method:?} step {k}"));
            whole.train_step().unwrap();
            sharded.train_step().unwrap();
            let largest_difference = |a: Vec<Vec<f32>>, b: Vec<Vec<f32>>| {
                a.iter()
                    .flatten()
                    .zip(b.iter().flatten())
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max)
            };
            let moved =
                largest_difference(parameters(whole.dynamics()), parameters(sharded.dynamics()));
            assert!(
                moved < 1e-12,
                "{method:?} step {k}: G's weights differ by {moved}"
            );
        }
    }
}

#[test]
fn icl_trains_no_lyapunov_model() {
    let (pool, beta) = pendulum_pool(12, 100);
    let mut trainer = Trainer::new(tiny(Method::Icl, 3), &pool, beta, device()).unwrap();
    assert!(trainer.lyapunov().is_none());
    for k in 0..3 {
        let m = trainer.train_step().unwrap();
        assert_eq!((m.step, m.phase, m.violation), (k, Phase::Dynamics, None));
    }
    assert_eq!(trainer.validate().unwrap().violation_rate, None);
}

/// [`run`] on the default device with no observer.
fn run_quietly(
    config: &TrainConfig,
    pool: &TaskPool,
    beta: f64,
    options: &RunOptions,
) -> Result<RunOutcome, TrainError> {
    run(config, pool, beta, device(), options, &mut |_| {})
}

fn options(dir: &Path, resume: bool, stop_after: Option<u64>) -> RunOptions {
    RunOptions {
        dir: dir.to_owned(),
        resume,
        stop_after,
        stop: None,
        beta_source: None,
        initial_dynamics: None,
    }
}

#[test]
fn a_directory_another_run_holds_is_refused_and_free_once_it_ends() {
    let (pool, beta) = pendulum_pool(12, 100);
    let config = tiny(Method::Icl, 6);
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    std::fs::create_dir_all(&dir).unwrap();
    // Another process's run, as the operating system sees it: the directory's lock is held.
    let other = std::fs::File::create(dir.join(LOCK_FILE)).unwrap();
    other.lock().unwrap();
    let err = run_quietly(&config, &pool, beta, &options(&dir, false, None)).unwrap_err();
    assert!(matches!(err, TrainError::Busy { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("another run is training") && text.contains(&dir.display().to_string()),
        "{text}"
    );
    // Nothing was written for the refused run.
    assert!(!dir.join(CONFIG_FILE).exists());
    drop(other);
    let outcome = run_quietly(&config, &pool, beta, &options(&dir, false, None)).unwrap();
    assert!(!outcome.already_done);
    // A finished run releases the lock: the same directory is reused at once.
    let again = run_quietly(&config, &pool, beta, &options(&dir, false, None)).unwrap();
    assert!(again.already_done);
}

#[test]
fn a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let (pool, beta) = pendulum_pool(12, 100);
    let config = tiny(Method::Lilad, 14);
    let root = tempfile::tempdir().unwrap();
    let (whole, split) = (root.path().join("whole"), root.path().join("split"));

    let reference = run_quietly(&config, &pool, beta, &options(&whole, false, None))
        .unwrap()
        .model;

    // Killed after 8 steps: the checkpoint of step 5 survives, steps 5..8 are redone.
    let err = run_quietly(&config, &pool, beta, &options(&split, false, Some(8))).unwrap_err();
    assert!(matches!(err, TrainError::Checkpoint { .. }), "{err}");
    // Without resuming, an unfinished run is not silently restarted.
    let err = run_quietly(&config, &pool, beta, &options(&split, false, None)).unwrap_err();
    assert!(matches!(err, TrainError::Unfinished { .. }), "{err}");
    assert!(err.to_string().contains("unfinished run"), "{err}");

    let mut first = None;
    let resumed = run(
        &config,
        &pool,
        beta,
        device(),
        &options(&split, true, None),
        &mut |e| {
            if let Event::Started { first_step, .. } = e {
                first = Some(first_step);
            }
        },
    )
    .unwrap()
    .model;
    assert_eq!(first, Some(5));
    assert!(parameters(&reference.dynamics) == parameters(&resumed.dynamics));
    assert!(
        parameters(reference.lyapunov.as_ref().unwrap())
            == parameters(resumed.lyapunov.as_ref().unwrap())
    );
    // The metrics hold each step once, in order, as for the uninterrupted run.
    let steps: Vec<u64> = read_metrics(&split)
        .unwrap()
        .iter()
        .map(|r| r.step.step)
        .collect();
    assert_eq!(steps, (0..14).collect::<Vec<_>>());
    let whole_losses: Vec<f32> = read_metrics(&whole)
        .unwrap()
        .iter()
        .map(|r| r.step.loss)
        .collect();
    let split_losses: Vec<f32> = read_metrics(&split)
        .unwrap()
        .iter()
        .map(|r| r.step.loss)
        .collect();
    assert_eq!(whole_losses, split_losses);

    // A finished run is not trained again.
    let again = run_quietly(&config, &pool, beta, &options(&split, true, None)).unwrap();
    assert!(again.already_done);
}

/// A run whose stop flag is set (by an observer here, by Ctrl-C in the Python package) ends
/// before its next step with [`TrainError::Stopped`] naming the checkpoint, and resumes to the
/// weights of an uninterrupted run.
#[test]
fn a_stopped_run_names_its_checkpoint_and_resumes_exactly() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    let (pool, beta) = pendulum_pool(12, 100);
    let config = tiny(Method::Icl, 8);
    let root = tempfile::tempdir().unwrap();
    let (whole, split) = (root.path().join("whole"), root.path().join("split"));
    let reference = run_quietly(&config, &pool, beta, &options(&whole, false, None))
        .unwrap()
        .model;

    let stop = Arc::new(AtomicBool::new(false));
    let stopped = RunOptions {
        stop: Some(Arc::clone(&stop)),
        ..options(&split, false, None)
    };
    let err = run(&config, &pool, beta, device(), &stopped, &mut |e| {
        if let Event::Step(record) = e
            && record.step.step == 6
        {
            stop.store(true, Ordering::Relaxed);
        }
    })
    .unwrap_err();
    match &err {
        TrainError::Stopped {
            step, checkpoint, ..
        } => {
            assert_eq!(*step, 7);
            assert!(checkpoint.is_some(), "{err}");
        }
        other => panic!("not a stop: {other}"),
    }
    assert!(
        err.to_string()
            .contains("training stopped at step 7 as asked"),
        "{err}"
    );
    let resumed = run_quietly(&config, &pool, beta, &options(&split, true, None))
        .unwrap()
        .model;
    assert!(parameters(&reference.dynamics) == parameters(&resumed.dynamics));
}

fn with_fit(config: &TrainConfig, stop_at_violation: Option<f64>) -> TrainConfig {
    TrainConfig {
        lyapunov_fit: Some(LyapunovFit {
            max_steps: 12,
            learning_rate: 3e-3,
            final_fraction: 0.5,
            validate_every: 4,
            stop_at_violation,
        }),
        ..config.clone()
    }
}

#[test]
fn the_lyapunov_fit_trains_v_alone_stops_at_its_target_and_resumes_exactly() {
    let (pool, beta) = pendulum_pool(12, 100);
    let plain = tiny(Method::Lilad, 10);
    let root = tempfile::tempdir().unwrap();
    // The run's outcome, its metrics, and the steps of the run the V fit ended early, if it did.
    let train = |config: &TrainConfig, name: &str, stop_after: Option<u64>, resume: bool| {
        let dir = root.path().join(name);
        let mut stopped = Vec::new();
        let outcome = run(
            config,
            &pool,
            beta,
            device(),
            &options(&dir, resume, stop_after),
            &mut |event| {
                if let Event::FitStopped { steps } = event {
                    stopped.push(steps);
                }
            },
        );
        (outcome, read_metrics(&dir).unwrap(), stopped)
    };
    let losses = |m: &[MetricsRecord]| -> Vec<f32> { m.iter().map(|r| r.step.loss).collect() };
    let v_of = |model: &TrainedModel| parameters(model.lyapunov.as_ref().unwrap());
    let (reference, reference_metrics, _) = train(&plain, "plain", None, false);
    let reference = reference.unwrap().model;

    // No target: all 12 fit steps train V, and G does not move: it is the alternation's, bit
    // for bit, while V is another.
    let full_config = with_fit(&plain, None);
    let (full, full_metrics, stopped) = train(&full_config, "full", None, false);
    assert!(stopped.is_empty(), "{stopped:?}");
    let full = full.unwrap().model;
    assert_eq!(full.info.steps, 22);
    assert_eq!(losses(&full_metrics[..10]), losses(&reference_metrics));
    assert!(
        full_metrics[10..]
            .iter()
            .all(|r| r.step.phase == Phase::Lyapunov)
    );
    assert!(parameters(&full.dynamics) == parameters(&reference.dynamics));
    assert!(v_of(&full) != v_of(&reference));
    // Validated at the end of the alternation, then every 4 steps of the fit (the last at the
    // end).
    let validations: Vec<(u64, f32)> = full_metrics
        .iter()
        .filter_map(|r| Some((r.step.step + 1, r.validation.as_ref()?.violation_rate?)))
        .collect();
    let validated: Vec<u64> = validations.iter().map(|&(done, _)| done).collect();
    assert_eq!(validated, [10, 14, 18, 22]);

    // A target every validation meets ends the run where the alternation ends: no fit step.
    let (met, metrics, stopped) = train(&with_fit(&plain, Some(1.0)), "met", None, false);
    let met = met.unwrap().model;
    assert_eq!((met.info.steps, metrics.len()), (10, 10));
    assert_eq!(stopped, [10]);
    assert!(v_of(&met) == v_of(&reference));

    // The target the full fit met at its third validation: the run ends at the first
    // validation at or below it, with the full fit's weights at that step.
    let target = validations[2].1;
    let stop = validations
        .iter()
        .find(|&&(_, rate)| rate <= target)
        .map(|&(done, _)| done)
        .unwrap();
    let stopped_config = with_fit(&plain, Some(f64::from(target)));
    let (stopped, metrics, _) = train(&stopped_config, "stopped", None, false);
    let stopped = stopped.unwrap().model;
    assert_eq!((stopped.info.steps, metrics.len() as u64), (stop, stop));
    assert_eq!(losses(&metrics), losses(&full_metrics[..stop as usize]));

    // Killed inside the fit (the checkpoint of step 15 survives), then resumed: the weights
    // and the metrics of the uninterrupted run.
    let (err, _, _) = train(&full_config, "split", Some(17), false);
    assert!(err.is_err());
    let (resumed, resumed_metrics, _) = train(&full_config, "split", None, true);
    let resumed = resumed.unwrap().model;
    assert_eq!(resumed.info.steps, 22);
    assert!(parameters(&resumed.dynamics) == parameters(&full.dynamics));
    assert!(v_of(&resumed) == v_of(&full));
    assert_eq!(losses(&resumed_metrics), losses(&full_metrics));
}

#[test]
fn a_half_written_checkpoint_is_never_picked_up() {
    let (pool, beta) = pendulum_pool(12, 100);
    let config = tiny(Method::Lilad, 5);
    let root = tempfile::tempdir().unwrap();
    let dir = root.path();
    let mut trainer = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
    for _ in 0..3 {
        trainer.train_step().unwrap();
    }
    let good = trainer.save_checkpoint(dir).unwrap();
    // A crash while writing the next one leaves a staging directory and a temporary LATEST.
    let checkpoints = dir.join(lilad_trainer::CHECKPOINTS_DIR);
    std::fs::create_dir_all(checkpoints.join(".tmp-step-00000004/dynamics")).unwrap();
    std::fs::write(
        checkpoints.join(".tmp-step-00000004/dynamics/model.bpk"),
        b"trunc",
    )
    .unwrap();
    std::fs::write(checkpoints.join("LATEST.tmp"), b"step-000").unwrap();
    assert_eq!(
        Trainer::latest_checkpoint(dir).as_deref(),
        Some(good.as_path())
    );

    let mut restored = Trainer::new(config, &pool, beta, device()).unwrap();
    restored.load_checkpoint(&good).unwrap();
    assert_eq!(restored.step_index(), 3);
    assert!(parameters(restored.dynamics()) == parameters(trainer.dynamics()));
}

#[test]
fn a_diverging_run_names_the_step_and_keeps_the_last_checkpoint() {
    let (pool, beta) = pendulum_pool(12, 100);
    let mut config = tiny(Method::Icl, 10);
    config.checkpoint_every = 1;
    config.grad_clip = 0.0;
    config.dynamics.warmup_steps = 0;
    config.dynamics.final_fraction = 1.0;
    config.dynamics.learning_rate = 1e30;
    let root = tempfile::tempdir().unwrap();
    let err = run_quietly(&config, &pool, beta, &options(root.path(), false, None)).unwrap_err();
    let TrainError::NonFinite {
        step, checkpoint, ..
    } = &err
    else {
        panic!("expected a non-finite loss, got {err}");
    };
    let checkpoint = checkpoint.clone().expect("a checkpoint was written before");
    let message = err.to_string();
    assert!(message.contains(&format!("step {step}")), "{message}");
    assert!(
        message.contains(&checkpoint.display().to_string()),
        "{message}"
    );
    assert_eq!(
        Trainer::latest_checkpoint(root.path()),
        Some(checkpoint.clone())
    );
    let mut restored = Trainer::new(config, &pool, beta, device()).unwrap();
    restored.load_checkpoint(&checkpoint).unwrap();
    assert_eq!(restored.step_index(), *step);
}

#[test]
fn every_profile_is_valid_for_every_builtin_system() {
    for name in lilad_systems::BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        for profile in [Profile::Smoke, Profile::Quick, Profile::Paper] {
            for method in [Method::Icl, Method::Lilad] {
                let config = TrainConfig::profile(profile, method, spec.dim(), &spec.train);
                config
                    .validate()
                    .unwrap_or_else(|e| panic!("{name} {profile:?}: {e}"));
                // A profile round-trips through its TOML.
                assert_eq!(
                    toml::from_str::<TrainConfig>(&config.to_toml()).unwrap(),
                    config
                );
            }
        }
    }
}

/// The profiles read `G`'s matrix by columns exactly where the product that applies it without
/// forming it runs (the state wider than the stream), and a configuration file without the
/// field reads as rows, the layout such a configuration describes.
#[test]
fn the_matrix_layout_is_columns_where_the_state_is_wider_than_the_stream() {
    for name in lilad_systems::BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let dim = spec.dim();
        for profile in [Profile::Smoke, Profile::Quick, Profile::Paper] {
            let config = TrainConfig::profile(profile, Method::Lilad, dim, &spec.train);
            let expected = if dim > config.model.d_model {
                MatrixLayout::Columns
            } else {
                MatrixLayout::Rows
            };
            assert_eq!(config.model.matrix_layout, expected, "{name} {profile:?}");
            assert_eq!(config.dynamics_config(dim).layout(), expected);
        }
    }
    let pde = TrainConfig::profile(
        Profile::Quick,
        Method::Icl,
        100,
        &SystemSpec::builtin("pde").unwrap().train,
    );
    assert_eq!(pde.model.matrix_layout, MatrixLayout::Columns);
    let text = pde.to_toml();
    assert!(text.contains("matrix_layout = \"columns\""), "{text}");
    let before_the_field: TrainConfig =
        toml::from_str(&text.replace("matrix_layout = \"columns\"\n", "")).unwrap();
    assert_eq!(before_the_field.model.matrix_layout, MatrixLayout::Rows);
}

#[test]
fn config_errors_name_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("train.toml");
    let config = TrainConfig::profile(Profile::Quick, Method::Lilad, 2, &sp_defaults());

    let text = config
        .to_toml()
        .replace("switch_every = 10", "switch_evry = 10");
    std::fs::write(&path, text).unwrap();
    let message = TrainConfig::from_toml_file(&path).unwrap_err().to_string();
    assert!(
        message.contains("train.toml") && message.contains("switch_evry"),
        "{message}"
    );

    let text = config.to_toml().replace("lambda = 1.0", "lambda = -2.0");
    std::fs::write(&path, text).unwrap();
    let message = TrainConfig::from_toml_file(&path).unwrap_err().to_string();
    assert!(
        message.contains("train.toml") && message.contains("`lambda`"),
        "{message}"
    );

    let mut bad = config.clone();
    bad.model.n_head = 3;
    let message = bad.validate().unwrap_err().to_string();
    assert!(
        message.contains("`model`") && message.contains("n_head"),
        "{message}"
    );

    let mut bad = config.clone();
    bad.model.context = bad.pairs_per_task;
    let message = bad.validate().unwrap_err().to_string();
    assert!(message.contains("model.context"), "{message}");

    // The fit's table: a bad field is named, and ICL has no V to fit.
    let mut bad = with_fit(&config, Some(0.02));
    bad.lyapunov_fit.as_mut().unwrap().stop_at_violation = Some(5.0);
    let text = bad.to_toml();
    assert!(text.contains("[lyapunov_fit]"), "{text}");
    std::fs::write(&path, text).unwrap();
    let message = TrainConfig::from_toml_file(&path).unwrap_err().to_string();
    assert!(
        message.contains("train.toml") && message.contains("lyapunov_fit.stop_at_violation"),
        "{message}"
    );
    let mut bad = with_fit(&config, Some(0.02));
    bad.lyapunov_fit.as_mut().unwrap().learning_rate = 0.0;
    let message = bad.validate().unwrap_err().to_string();
    assert!(
        message.contains("`lyapunov_fit.learning_rate`"),
        "{message}"
    );
    let mut bad = with_fit(&config, Some(0.02));
    bad.method = Method::Icl;
    let message = bad.validate().unwrap_err().to_string();
    assert!(message.contains("`lyapunov_fit`"), "{message}");
}

#[test]
fn a_pool_too_small_for_the_prompts_is_an_error() {
    let (pool, beta) = pendulum_pool(12, 10);
    let config = tiny(Method::Icl, 1);
    let Err(err) = Trainer::new(config, &pool, beta, device()) else {
        panic!("a pool of 10 pairs per task cannot hold prompts of 13");
    };
    assert!(err.to_string().contains("pairs per task"), "{err}");
}

/// Tasks `x' = A_i x` with `A_i = [[0.9, b_i], [0, 0.8]]`, `b_i` in `[0.5, 1.5]`: `rho(A)^2 =
/// 0.81 < beta`, yet `|A x| > |x|` for some `x`, so the `eps |x|^2` floor alone does not
/// certify them; states uniform in `[-1, 1]^2`.
fn linear_pool(tasks: usize, pairs: usize) -> TaskPool {
    let mut lcg = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        lcg = lcg
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((lcg >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let (mut states, mut next) = (Vec::new(), Vec::new());
    for i in 0..tasks {
        let b = 0.5 + i as f32 / (tasks - 1) as f32;
        for _ in 0..pairs {
            let (x1, x2) = (uniform(), uniform());
            states.extend([x1, x2]);
            next.extend([0.9 * x1 + b * x2, 0.8 * x2]);
        }
    }
    TaskPool::from_pairs("linear", 2, pairs, states, next).unwrap()
}

#[test]
fn v_trained_on_true_transitions_certifies_a_stable_linear_system() {
    let pool = linear_pool(12, 200);
    let beta = 0.95;
    let mut config = tiny(Method::Lilad, 300);
    config.pairs_per_task = 200;
    config.model.d_model = 32;
    config.lyapunov.learning_rate = 3e-3;
    config.warp.quadratic_rank = 2;
    config.lyapunov_loss = LyapunovLossConfig {
        violation: ViolationForm::Relative,
        margin: 0.0,
        true_transitions: 1.0,
    };
    let mut trainer = Trainer::new(config, &pool, beta, device()).unwrap();
    let rate = |trainer: &Trainer| {
        let diagnostics = trainer.validate().unwrap().lyapunov.unwrap();
        diagnostics.true_violation_rate
    };
    let before = rate(&trainer);
    while !trainer.is_done() {
        trainer.train_step().unwrap();
    }
    let after = rate(&trainer);
    // The untrained V is close to eps |x|^2 + a constant-free network part: it faults many
    // true transitions; trained on them it faults few.
    assert!(
        before > 0.2,
        "the untrained V faults only {before} of the true transitions"
    );
    assert!(
        after < 0.05,
        "violation rate on true transitions {before} -> {after}"
    );
}

/// A step's gradient computed the plain way: both models tracked, the paper's loss of the
/// step's phase, one graph. The trainer leaves the frozen model untracked; the trained model's
/// gradient must be the same.
fn reference_gradients(trainer: &Trainer, pool: &TaskPool, k: u64) -> Vec<Vec<f32>> {
    let config = trainer.config();
    let device = device();
    let mut batch = PromptSampler::new(
        pool,
        config.batch_tasks,
        PrefixLength::Fixed(config.model.context + 1),
        config.seed,
    )
    .with_tasks(pool.train_validation_split(config.validation_tasks).0)
    .batch(k);
    let scale = StateScale::from_pool(pool);
    scale.apply(&mut batch.x);
    scale.apply(&mut batch.y);
    let shape = [batch.tasks, batch.pairs, batch.dim];
    let x = tensor_from_f32(&batch.x, shape, &device);
    let y = tensor_from_f32(&batch.y, shape, &device);
    let dynamics = trainer.dynamics().clone().fork(&device);
    let lyapunov = trainer.lyapunov().unwrap().clone().fork(&device);
    let lyapunov_step = config.is_lyapunov_step(k);
    let mut predictions = dynamics.forward(x.clone(), y.clone()).unwrap();
    if lyapunov_step {
        predictions = predictions.detach();
    }
    let settings = &config.lyapunov_loss;
    let target = trainer.beta() * (1.0 - settings.margin);
    let values = lyapunov
        .training_values_with_truth(x, y.clone(), predictions.clone())
        .unwrap();
    let term = |at_next: Tensor<2>| {
        violation_loss(at_next, values.at_state.clone(), target, settings.violation)
    };
    let violation = term(values.at_next.clone());
    if lyapunov_step {
        let truth = term(values.at_truth.clone().unwrap());
        let loss = violation + truth.mul_scalar(settings.true_transitions);
        let grads = GradientsParams::from_grads(loss.backward(), &lyapunov);
        gradients(&lyapunov, &grads)
    } else {
        let loss =
            data_loss(predictions, y, config.data_loss) + violation.mul_scalar(config.lambda);
        let grads = GradientsParams::from_grads(loss.backward(), &dynamics);
        gradients(&dynamics, &grads)
    }
}

#[test]
fn the_frozen_partner_untracked_leaves_each_phase_gradient_unchanged() {
    let (pool, beta) = pendulum_pool(12, 100);
    let mut config = tiny(Method::Lilad, 12);
    config.batch_shards = 1;
    config.switch_every = 3;
    config.lyapunov_switch_every = Some(3);
    // A training target far below beta and a heavy lambda: the untrained G's predictions
    // violate it, so the violation's path through V into G carries a large part of G's
    // gradient and a step that lost it would fail the comparison.
    config.lambda = 30.0;
    config.lyapunov_loss = LyapunovLossConfig {
        violation: ViolationForm::Relative,
        margin: 0.999,
        true_transitions: 0.5,
    };
    let mut trainer = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
    let mut phases_seen = [false, false];
    while !trainer.is_done() {
        let k = trainer.step_index();
        let (grads, metrics) = trainer.next_step_gradients().unwrap();
        // V's phase trains on the violation alone; G's must carry a real share of it.
        let violation = config.lambda * metrics.violation.unwrap() as f64;
        assert!(
            metrics.phase == Phase::Lyapunov || violation > 0.05 * metrics.data_loss as f64,
            "step {k}: lambda x violation {violation} against data {}: too small to test its path",
            metrics.data_loss
        );
        let trained = match metrics.phase {
            Phase::Dynamics => gradients(trainer.dynamics(), &grads),
            Phase::Lyapunov => gradients(trainer.lyapunov().unwrap(), &grads),
        };
        let reference = reference_gradients(&trainer, &pool, k);
        assert!(
            norm(reference.iter().flatten()) > 0.0,
            "step {k}: a zero gradient checks nothing"
        );
        let what = format!("step {k} ({:?})", metrics.phase);
        assert_gradients_close(&trained, &reference, 1e-5, 1e-7, &what);
        phases_seen[(metrics.phase == Phase::Lyapunov) as usize] = true;
        trainer.train_step().unwrap();
    }
    assert_eq!(phases_seen, [true, true]);
}

/// A finished tiny ICL run in `dir`: the model whose `G` a warm start takes.
fn icl_model(pool: &TaskPool, beta: f64, dir: &Path) -> TrainedModel {
    let config = tiny(Method::Icl, 6);
    run(
        &config,
        pool,
        beta,
        device(),
        &options(dir, false, None),
        &mut |_| {},
    )
    .unwrap()
    .model
}

/// The tiny LILAD configuration started from a trained `G`: `warm` V steps, then the
/// alternation, `steps` in all.
fn warm(steps: u64, warm: u64) -> TrainConfig {
    let mut config = tiny(Method::Lilad, steps);
    config.warm_start = Some(lilad_trainer::WarmStart {
        lyapunov_steps: warm,
    });
    config
}

#[test]
fn a_warm_start_trains_v_alone_on_the_given_g_then_alternates_from_it() {
    let (pool, beta) = pendulum_pool(12, 100);
    let root = tempfile::tempdir().unwrap();
    let icl = icl_model(&pool, beta, &root.path().join("icl"));
    let config = warm(12, 4);
    let mut trainer = Trainer::new(config.clone(), &pool, beta, device()).unwrap();
    // Without the G it is to start from, the run does not step.
    let err = trainer.train_step().unwrap_err();
    assert!(err.to_string().contains("warm_start"), "{err}");
    let dynamics = lilad_icl_transformer::InContextTransformer::load(
        root.path()
            .join("icl/model")
            .join(lilad_lyapunov::DYNAMICS_DIR),
        &device(),
    )
    .unwrap();
    trainer.start_from(dynamics, icl.scale()).unwrap();
    assert!(parameters(trainer.dynamics()) == parameters(&icl.dynamics));
    let mut v_before = parameters(trainer.lyapunov().unwrap());
    for k in 0..4 {
        let metrics = trainer.train_step().unwrap();
        assert_eq!(metrics.phase, Phase::Lyapunov, "step {k}");
        let v_after = parameters(trainer.lyapunov().unwrap());
        assert!(v_after != v_before, "V steps at step {k}");
        v_before = v_after;
    }
    assert!(
        parameters(trainer.dynamics()) == parameters(&icl.dynamics),
        "G is the ICL model's, bit for bit, through the V steps"
    );
    // Then the alternation, G first, its schedule starting over.
    let metrics = trainer.train_step().unwrap();
    assert_eq!(metrics.phase, Phase::Dynamics);
    assert_eq!(metrics.lr_dynamics, config.dynamics.at(0, 8));
    assert!(parameters(trainer.dynamics()) != parameters(&icl.dynamics));
    // The cycle counts from the end of the warm start: switch_every G steps, then V.
    let phases: Vec<bool> = (0..12).map(|k| config.is_lyapunov_step(k)).collect();
    let cycle = config.switch_every as usize;
    assert!(phases[..4].iter().all(|&v| v));
    assert!(
        phases[4..4 + cycle.min(8)].iter().all(|&v| !v),
        "{phases:?}"
    );
}

#[test]
fn a_warm_start_refuses_a_g_of_other_sizes_or_scale_and_a_late_or_unasked_start() {
    let (pool, beta) = pendulum_pool(12, 100);
    let root = tempfile::tempdir().unwrap();
    let icl = icl_model(&pool, beta, &root.path().join("icl"));
    let load = || {
        lilad_icl_transformer::InContextTransformer::load(
            root.path()
                .join("icl/model")
                .join(lilad_lyapunov::DYNAMICS_DIR),
            &device(),
        )
        .unwrap()
    };
    let mut wider = warm(12, 4);
    wider.model.d_model *= 2;
    let mut trainer = Trainer::new(wider, &pool, beta, device()).unwrap();
    let err = trainer.start_from(load(), icl.scale()).unwrap_err();
    assert!(err.to_string().contains("the G to start from is"), "{err}");

    let mut trainer = Trainer::new(warm(12, 4), &pool, beta, device()).unwrap();
    let other = StateScale::identity(2);
    let err = trainer.start_from(load(), &other).unwrap_err();
    assert!(err.to_string().contains("another scale"), "{err}");
    trainer.start_from(load(), icl.scale()).unwrap();
    trainer.train_step().unwrap();
    let err = trainer.start_from(load(), icl.scale()).unwrap_err();
    assert!(err.to_string().contains("before the first step"), "{err}");

    let mut plain = Trainer::new(tiny(Method::Lilad, 12), &pool, beta, device()).unwrap();
    let err = plain.start_from(load(), icl.scale()).unwrap_err();
    assert!(err.to_string().contains("[warm_start]"), "{err}");

    // The configuration checks: ICL has no warm start, and the alternation needs a step.
    let mut icl_warm = tiny(Method::Icl, 12);
    icl_warm.warm_start = warm(12, 4).warm_start;
    assert!(
        icl_warm
            .validate()
            .unwrap_err()
            .to_string()
            .contains("warm_start")
    );
    let err = warm(12, 12).validate().unwrap_err();
    assert!(
        err.to_string().contains("warm_start.lyapunov_steps"),
        "{err}"
    );

    // A run of a warm start without a model to start from, or a model without a warm start.
    let err = run(
        &warm(12, 4),
        &pool,
        beta,
        device(),
        &options(&root.path().join("a"), false, None),
        &mut |_| {},
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("no model to take it from"),
        "{err}"
    );
    let mut with_model = options(&root.path().join("b"), false, None);
    with_model.initial_dynamics = Some(root.path().join("icl/model"));
    let err = run(
        &tiny(Method::Lilad, 12),
        &pool,
        beta,
        device(),
        &with_model,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("no [warm_start] table"), "{err}");
}

#[test]
fn a_resumed_warm_start_ends_with_the_weights_of_an_uninterrupted_one() {
    let (pool, beta) = pendulum_pool(12, 100);
    let root = tempfile::tempdir().unwrap();
    icl_model(&pool, beta, &root.path().join("icl"));
    let config = warm(14, 3);
    let opts = |dir: &str, resume: bool, stop: Option<u64>| {
        let mut o = options(&root.path().join(dir), resume, stop);
        o.initial_dynamics = Some(root.path().join("icl/model"));
        o
    };
    let whole = run(
        &config,
        &pool,
        beta,
        device(),
        &opts("whole", false, None),
        &mut |_| {},
    )
    .unwrap()
    .model;
    // Killed after 8 steps (the checkpoint of step 5 kept), then resumed.
    run(
        &config,
        &pool,
        beta,
        device(),
        &opts("split", false, Some(8)),
        &mut |_| {},
    )
    .unwrap_err();
    let resumed = run(
        &config,
        &pool,
        beta,
        device(),
        &opts("split", true, None),
        &mut |_| {},
    )
    .unwrap()
    .model;
    assert!(parameters(&whole.dynamics) == parameters(&resumed.dynamics));
    assert!(
        parameters(whole.lyapunov.as_ref().unwrap())
            == parameters(resumed.lyapunov.as_ref().unwrap())
    );
}

/// The matched ICL of `lilad` with `lambda = 0` and its runs: `G` takes the steps LILAD's `G`
/// takes, on their prompts and learning rates, and nothing else.
#[test]
fn the_matched_icl_is_lilads_g_with_lambda_zero_bit_for_bit() {
    let (pool, beta) = pendulum_pool(12, 100);
    let root = tempfile::tempdir().unwrap();
    let icl = root.path().join("icl");
    icl_model(&pool, beta, &icl);
    // From the seeded G (Algorithm 1) and from a trained one (the warm start), each with a
    // fit after the alternation, which the matched ICL skips too.
    for (name, mut lilad) in [("scratch", tiny(Method::Lilad, 14)), ("warm", warm(14, 4))] {
        lilad.lambda = 0.0;
        lilad.lyapunov_fit = with_fit(&lilad, None).lyapunov_fit;
        let matched = TrainConfig::matched_icl(&lilad);
        matched.validate().unwrap();
        let start = lilad.warm_start.is_some().then(|| icl.join("model"));
        let train = |config: &TrainConfig, dir: &str| {
            let mut options = options(&root.path().join(name).join(dir), false, None);
            options.initial_dynamics = start.clone();
            run_quietly(config, &pool, beta, &options).unwrap().model
        };
        let lilad_model = train(&lilad, "lilad");
        let matched_model = train(&matched, "matched");
        assert!(matched_model.lyapunov.is_none(), "{name}");
        assert!(
            parameters(&lilad_model.dynamics) == parameters(&matched_model.dynamics),
            "{name}: the matched ICL's G is LILAD's G with lambda = 0"
        );
        // It ran LILAD's G steps, each once, at LILAD's learning rates, and no other step.
        let g_steps = |dir: &str| -> Vec<(u64, f64)> {
            read_metrics(&root.path().join(name).join(dir))
                .unwrap()
                .iter()
                .filter(|r| r.step.phase == Phase::Dynamics)
                .map(|r| (r.step.step, r.step.lr_dynamics))
                .collect()
        };
        let matched_records = read_metrics(&root.path().join(name).join("matched")).unwrap();
        assert_eq!(matched_records.len(), g_steps("matched").len(), "{name}");
        assert_eq!(g_steps("matched"), g_steps("lilad"), "{name}");
        assert_eq!(
            g_steps("matched").len() as u64,
            matched.dynamics_steps(),
            "{name}"
        );
        assert!(matched.dynamics_steps() < lilad.steps, "{name}");
    }
}

/// A matched ICL stopped part-way resumes to the weights of an uninterrupted run: the
/// checkpoints its skipped steps jump over are still written.
#[test]
fn a_matched_icl_resumes_exactly_across_the_steps_it_skips() {
    let (pool, beta) = pendulum_pool(12, 100);
    let root = tempfile::tempdir().unwrap();
    let icl = root.path().join("icl");
    icl_model(&pool, beta, &icl);
    let mut matched = TrainConfig::matched_icl(&warm(24, 4));
    matched.checkpoint_every = 3;
    let with_start = |dir: &Path, resume: bool, stop_after: Option<u64>| {
        let mut options = options(dir, resume, stop_after);
        options.initial_dynamics = Some(icl.join("model"));
        options
    };
    let (whole, split) = (root.path().join("whole"), root.path().join("split"));
    let reference = run_quietly(&matched, &pool, beta, &with_start(&whole, false, None))
        .unwrap()
        .model;
    let ran = read_metrics(&whole).unwrap().len() as u64;
    assert_eq!(ran, matched.dynamics_steps());
    let err = run_quietly(
        &matched,
        &pool,
        beta,
        &with_start(&split, false, Some(ran / 2)),
    )
    .unwrap_err();
    assert!(matches!(err, TrainError::Checkpoint { .. }), "{err}");
    let mut first = None;
    let resumed = run(
        &matched,
        &pool,
        beta,
        device(),
        &with_start(&split, true, None),
        &mut |e| {
            if let Event::Started { first_step, .. } = e {
                first = Some(first_step);
            }
        },
    )
    .unwrap()
    .model;
    let first = first.unwrap();
    assert!(
        first > 4 && !matched.skips_step(first),
        "resumed at {first}"
    );
    assert!(parameters(&reference.dynamics) == parameters(&resumed.dynamics));
    let steps = |dir: &Path| -> Vec<u64> {
        read_metrics(dir)
            .unwrap()
            .iter()
            .map(|r| r.step.step)
            .collect()
    };
    assert_eq!(steps(&split), steps(&whole));
}

#[test]
fn only_icl_runs_on_lilads_schedule() {
    let mut lilad = tiny(Method::Lilad, 12);
    lilad.lilad_schedule = true;
    let err = lilad.validate().unwrap_err().to_string();
    assert!(err.contains("lilad_schedule"), "{err}");
    // A matched ICL's configuration reads back from its TOML; a plain one has no such key.
    let matched = TrainConfig::matched_icl(&warm(12, 4));
    let toml = matched.to_toml();
    assert!(toml.contains("lilad_schedule = true"), "{toml}");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("matched.toml");
    std::fs::write(&path, &toml).unwrap();
    assert_eq!(TrainConfig::from_toml_file(&path).unwrap(), matched);
    assert!(!tiny(Method::Icl, 12).to_toml().contains("lilad_schedule"));
}
