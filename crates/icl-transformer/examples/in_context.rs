//! Builds a small in-context transformer `G(x | C)`, runs it on a prompt, and queries a
//! context encoded once.
//!
//! ```text
//! cargo run -p lilad-icl-transformer --example in_context
//! ```
//!
//! The model is untrained (GPT-2 initialisation from a seed), so its predictions are not
//! meaningful; what the example shows is the interface: one forward pass gives a prediction per
//! prompt prefix, and the cache answers any batch of queries against any prefix with the same
//! numbers as the full pass.

use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};

const STATE_DIM: usize = 2;
const PAIRS: usize = 9;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let device = BackendKind::default().device();
    // A small G: width 32, 2 blocks of 4 heads, contexts of up to 16 pairs, zero at the origin.
    let config = InContextTransformerConfig::new(STATE_DIM, STATE_DIM)
        .with_d_model(32)
        .with_n_layer(2)
        .with_n_head(4)
        .with_max_context(16)
        .with_fixed_origin(true);
    let model = config.init_seeded(7, &device);
    println!("G: {}", model.config().summary());

    // One prompt of a linear task y = A x, A a damped rotation.
    let (x, y) = prompt();
    let shape = [1, PAIRS, STATE_DIM];
    let context_x = tensor_from_f32(&x, shape, &device);
    let context_y = tensor_from_f32(&y, shape, &device);

    // Output j is G(x_j | pairs 0..j): a prediction for every prefix in one pass.
    let (full, cache) = model.forward_with_cache(context_x.clone(), context_y.clone())?;
    let full = tensor_to_vec(full); // [1, PAIRS, STATE_DIM]
    for j in [0, 4, PAIRS - 1] {
        let at = j * STATE_DIM..(j + 1) * STATE_DIM;
        println!(
            "prefix {j}: G(x_{j}) = {:?}, true next state {:?}",
            &full[at.clone()],
            &y[at]
        );
    }

    // The context encoded once: the query x_8 against prefix 8 gives the full pass's output 8.
    let query = tensor_from_f32(&x[(PAIRS - 1) * STATE_DIM..], [1, 1, STATE_DIM], &device);
    let cached = tensor_to_vec(model.query(&cache, query, PAIRS - 1)?);
    let diff = max_abs_diff(&cached, &full[(PAIRS - 1) * STATE_DIM..]);
    println!(
        "cached query at prefix {}: {cached:?} (max difference to the full pass {diff:.1e})",
        PAIRS - 1
    );
    assert!(diff <= 1e-5);

    // Any number of queries against the cache, here a grid of states under the whole context.
    let grid: Vec<f32> = (0..5).flat_map(|i| [i as f32 * 0.25 - 0.5, 0.3]).collect();
    let encoded = model.encode_context(context_x, context_y)?;
    let queries = tensor_from_f32(&grid, [1, 5, STATE_DIM], &device);
    let predictions = tensor_to_vec(model.query(&encoded, queries, encoded.pairs())?);
    for (x, g) in grid.chunks(STATE_DIM).zip(predictions.chunks(STATE_DIM)) {
        println!("G({x:?} | {} pairs) = {g:?}", encoded.pairs());
    }

    // With fixed_origin the origin maps to itself under every context.
    let origin = tensor_from_f32(&[0.0; STATE_DIM], [1, 1, STATE_DIM], &device);
    let at_origin = tensor_to_vec(model.query(&encoded, origin, 3)?);
    println!("G(0 | 3 pairs) = {at_origin:?}");
    assert!(at_origin.iter().all(|&v| v == 0.0));

    // Save and load as a directory (config.json and the weights).
    let dir = tempfile::tempdir()?;
    model.save(dir.path())?;
    let loaded = InContextTransformer::load(dir.path(), &device)?;
    assert_eq!(loaded.config(), model.config());
    println!("saved to and loaded from {}", dir.path().display());
    Ok(())
}

/// `PAIRS` states on a circle and their images under `A = 0.9 R(0.3)`, `[PAIRS, 2]` each.
fn prompt() -> (Vec<f32>, Vec<f32>) {
    let (c, s) = (0.9 * 0.3f32.cos(), 0.9 * 0.3f32.sin());
    let mut x = Vec::new();
    let mut y = Vec::new();
    for j in 0..PAIRS {
        let angle = j as f32 * 0.7;
        let (a, b) = (angle.cos(), angle.sin());
        x.extend([a, b]);
        y.extend([c * a - s * b, s * a + c * b]);
    }
    (x, y)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}
