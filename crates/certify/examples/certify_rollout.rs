//! Certified rollouts from a saved model: adapt to a test-time context, roll out
//! `x_{k+1} = gamma(x_k) G(x_k | C)`, print `gamma` at every step and the certificate.
//!
//! ```text
//! cargo run -p lilad-certify --example certify_rollout [-- [MODEL_DIR [SYSTEM]] [--steps N]]
//! ```
//!
//! `MODEL_DIR` is a trained LILAD model (the `model/` directory of a training run, for example
//! of `cargo xtask train --system sp --method lilad --profile smoke --out runs/sp`, or of the
//! `lilad-trainer` example `train_smoke`); its context comes from the test protocol of the
//! system it was trained on, or of `SYSTEM` (a built-in name or a system file). Without a
//! model directory the example builds a small untrained `G` and `V` for the simple pendulum,
//! saves them as a bundle in a temporary directory and loads them back: the certificate holds
//! for any weights, so it holds for these.

use std::path::PathBuf;

use lilad_certify::{CertifyConfig, InContextMethod};
use lilad_dataset::{ContextPairs, StateScale, TestProtocol};
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{LyapunovConfig, Method, TrainedInfo, TrainedModel};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut positional = Vec::new();
    let mut steps = 30;
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        if arg == "--steps" {
            steps = args.next().ok_or("--steps needs a number")?.parse()?;
        } else {
            positional.push(arg);
        }
    }
    let device = BackendKind::default().device();

    // The bundle: a trained model directory, or a small untrained one saved and loaded back.
    let scratch = tempfile::tempdir()?;
    let model_dir = match positional.first() {
        Some(dir) => PathBuf::from(dir),
        None => {
            let dir = scratch.path().join("model");
            untrained_bundle(SystemSpec::builtin("sp")?.beta, &device).save(&dir)?;
            println!(
                "no model directory given: an untrained G and V, saved to {}",
                dir.display()
            );
            dir
        }
    };
    let model = TrainedModel::load(&model_dir, &device)?;
    if model.lyapunov.is_none() {
        return Err(format!(
            "{} holds an {} model without V: certification needs a LILAD model",
            model_dir.display(),
            model.info.method.name()
        )
        .into());
    }
    let system = positional.get(1).unwrap_or(&model.info.system);
    let spec = SystemSpec::load(system).map_err(|err| {
        format!("{err} (pass the system the model was trained on after the model directory)")
    })?;
    println!(
        "{} model of {} ({}-dimensional states, {} steps trained), beta = {}",
        model.info.method.name(),
        model.info.system,
        model.dim(),
        model.info.steps,
        model.info.beta
    );

    // Test-time context: the first test task of the system's protocol, as in the table.
    let protocol = TestProtocol::new(&spec);
    let task = &protocol.tasks[0];
    let context = ContextPairs {
        x: &task.context_x,
        y: &task.context_y,
        dim: protocol.dim,
    };
    let method = InContextMethod::new(&model, "lilad", CertifyConfig::default());
    let adapted = method.adapt_in_context(context)?;
    println!(
        "adapted to test task 0 (parameters {:?}) from {} context pairs",
        task.params,
        adapted.context_pairs()
    );

    // Certified rollouts from every test initial state, advanced together.
    let rollouts = adapted.rollouts(&protocol.initial_states, steps)?;
    let d = protocol.dim;
    let first = rollouts[0]
        .certified
        .as_ref()
        .expect("LILAD rollouts are certified");
    println!("rollout 0 from {:?}:", protocol.initial_state(0));
    println!("step  gamma      V(x_k)        |x_k|");
    for k in 0..=steps {
        let x = &rollouts[0].states[k * d..(k + 1) * d];
        let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        let gamma = first
            .gamma
            .get(k)
            .map_or("-".to_string(), |g| format!("{g:.6}"));
        println!("{k:4}  {gamma:9}  {:.6e}  {norm:.6e}", first.lyapunov[k]);
    }
    for (s, rollout) in rollouts.iter().enumerate() {
        let c = &rollout.certified.as_ref().expect("certified").certificate;
        let truth = protocol.ground_truth(0, s);
        let error = rollout.states[d..]
            .iter()
            .zip(&truth[d..(steps + 1) * d])
            .map(|(a, b)| (a - b).abs())
            .sum::<f64>()
            / (steps * d) as f64;
        println!(
            "rollout {s}: certified {}, decrease {} (max V ratio {:.3e} <= beta {} at the {}/{} \
             steps outside the band), bound {}, attenuated {:.0}% of steps, min gamma {:.4}; MAE \
             to the truth {error:.4}",
            c.holds(),
            c.decrease_holds,
            c.max_ratio,
            c.beta,
            c.outside_band_steps(),
            c.steps,
            c.exponential_bound_holds,
            100.0 * c.attenuated_fraction,
            c.min_gamma
        );
    }
    Ok(())
}

/// A small untrained `G` and `V` for the simple pendulum, whose decrease rate is `beta`. `G` has
/// the paper's linear output layer, so `G(0 | C) != 0`: left alone its rollouts stop at its
/// offset, and the certificate attenuates every step there.
fn untrained_bundle(beta: f64, device: &lilad_tensor::Device) -> TrainedModel {
    let sizes = |output_dim| {
        InContextTransformerConfig::new(2, output_dim)
            .with_d_model(16)
            .with_n_layer(2)
            .with_n_head(2)
            .with_max_context(32)
    };
    TrainedModel {
        info: TrainedInfo {
            method: Method::Lilad,
            system: "sp".into(),
            beta,
            beta_source: None,
            steps: 0,
            scale: StateScale::identity(2),
            checksums: None,
            shift: None,
        },
        dynamics: sizes(2).init_seeded(1, device),
        lyapunov: Some(LyapunovConfig::with_quadratic(sizes(1), 2).init_seeded(1, device)),
    }
}
