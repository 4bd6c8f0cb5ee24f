//! Builds a small Lyapunov model `V(x | C)`, checks `V(0 | C) = 0` and `V >= eps |x|^2` on a
//! few states, and saves and loads a [`TrainedModel`] bundle of `G` and `V`.
//!
//! ```text
//! cargo run -p lilad-lyapunov --example lyapunov_values
//! ```
//!
//! The models are untrained: the warping makes `V` positive definite for any weights, which is
//! what the checks show.

use lilad_dataset::StateScale;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{
    LyapunovConfig, LyapunovModel, Method, ModelError, TrainedInfo, TrainedModel,
};
use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};

const STATE_DIM: usize = 2;
const PAIRS: usize = 8;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let device = BackendKind::default().device();
    let transformer = InContextTransformerConfig::new(STATE_DIM, 1)
        .with_d_model(16)
        .with_n_layer(2)
        .with_n_head(2)
        .with_max_context(16);
    // V with a context-conditioned quadratic part of rank 2 and eps = 1e-2.
    let config = LyapunovConfig::with_quadratic(transformer.clone(), 2).with_eps(1e-2);
    let lyapunov = config.init_seeded(3, &device);
    let eps = lyapunov.warp().eps;
    println!(
        "V: {}, c = {}, delta = {}, eps = {eps}, quadratic rank {}",
        lyapunov.config().transformer.summary(),
        config.c,
        config.delta,
        config.quadratic_rank
    );

    // A context of pairs of a damped linear task.
    let x: Vec<f32> = (0..PAIRS)
        .flat_map(|j| {
            let a = j as f32 * 0.8;
            [a.cos(), a.sin()]
        })
        .collect();
    let y: Vec<f32> = x
        .chunks(2)
        .flat_map(|s| [0.9 * s[0] + 0.1 * s[1], 0.8 * s[1]])
        .collect();
    let shape = [1, PAIRS, STATE_DIM];
    let context = lyapunov.encode_context(
        tensor_from_f32(&x, shape, &device),
        tensor_from_f32(&y, shape, &device),
    )?;

    // The origin in the same batch as other states, near and far.
    let states: Vec<f32> = vec![0.0, 0.0, 1e-3, 0.0, 0.5, -0.5, 1.0, 2.0, -30.0, 10.0];
    let n = states.len() / STATE_DIM;
    for prefix in [0, 4, PAIRS] {
        let values = tensor_to_vec(lyapunov.values(
            &context,
            tensor_from_f32(&states, [1, n, STATE_DIM], &device),
            prefix,
        )?);
        println!("prefix {prefix}:");
        for (x, v) in states.chunks(STATE_DIM).zip(&values) {
            let floor = eps as f32 * x.iter().map(|v| v * v).sum::<f32>();
            println!("  V({x:?}) = {v:.6e}   eps |x|^2 = {floor:.6e}");
            assert!(*v >= floor * (1.0 - 1e-5), "V below its floor");
        }
        assert_eq!(values[0], 0.0, "V(0 | C) is exactly 0");
    }
    println!("V(0 | C) = 0 exactly and V >= eps |x|^2 at every state and prefix");

    // A bundle of G, V and the state scale, as the trainer writes it and certification loads it.
    let model = TrainedModel {
        info: TrainedInfo {
            method: Method::Lilad,
            system: "example".into(),
            beta: 0.95,
            beta_source: None,
            steps: 0,
            scale: StateScale::identity(STATE_DIM),
            checksums: None,
            shift: None,
        },
        dynamics: InContextTransformerConfig::new(STATE_DIM, STATE_DIM)
            .with_d_model(16)
            .with_n_layer(2)
            .with_n_head(2)
            .with_max_context(16)
            .with_fixed_origin(true)
            .init_seeded(3, &device),
        lyapunov: Some(lyapunov),
    };
    let dir = tempfile::tempdir()?;
    model.save(dir.path())?;
    let loaded = TrainedModel::load(dir.path(), &device)?;
    let values_of = |v: &LyapunovModel| -> Result<Vec<f32>, ModelError> {
        let context = v.encode_context(
            tensor_from_f32(&x, shape, &device),
            tensor_from_f32(&y, shape, &device),
        )?;
        let states = tensor_from_f32(&states, [1, n, STATE_DIM], &device);
        Ok(tensor_to_vec(v.values(&context, states, PAIRS)?))
    };
    let before = values_of(model.lyapunov.as_ref().expect("built with V"))?;
    let reloaded = values_of(loaded.lyapunov.as_ref().expect("a LILAD bundle has V"))?;
    assert_eq!(before, reloaded, "the loaded V computes the same values");
    println!(
        "saved and loaded a {} bundle ({}-dimensional states, beta {}) from {}: same V",
        loaded.info.method.name(),
        loaded.dim(),
        loaded.info.beta,
        dir.path().display()
    );
    Ok(())
}
