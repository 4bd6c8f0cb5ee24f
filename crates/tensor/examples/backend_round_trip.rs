//! Picks a backend by name, makes a device, and round-trips a tensor through it.
//!
//! ```text
//! cargo run -p lilad-tensor --example backend_round_trip [-- BACKEND]
//! ```
//!
//! `BACKEND` is one of the backends compiled in (`ndarray`, `flex`, and `wgpu` with the cargo
//! feature `wgpu`); `flex` by default.

use lilad_tensor::{BackendKind, ParamInit, tensor_from_f32, tensor_to_vec, try_tensor_from_f32};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "flex".to_string());
    let backend: BackendKind = name.parse()?;
    let names: Vec<&str> = BackendKind::ALL.iter().map(|kind| kind.name()).collect();
    println!(
        "backends compiled in: {}; using {backend}",
        names.join(", ")
    );

    let device = backend.device();
    // A batch of 2 prompts of 3 pairs of 2-dimensional states, row-major [2, 3, 2].
    let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
    let x = tensor_from_f32(&values, [2, 3, 2], &device);
    println!("tensor of shape {:?} on {backend}", x.dims());
    let back = tensor_to_vec(x.clone());
    assert_eq!(back, values);
    println!("round trip: {back:?}");

    // Work on the device, then read the result back: x W for W = [[0, 1], [-1, 0]] (a quarter
    // turn of every state).
    let w = tensor_from_f32(&[0.0, 1.0, -1.0, 0.0], [1, 2, 2], &device);
    let turned = tensor_to_vec(x.matmul(w));
    println!("each state turned a quarter: {turned:?}");

    // A buffer that does not fit its shape is an error, not a silent reshape.
    let err = try_tensor_from_f32(&values, [5, 2], &device).unwrap_err();
    println!("mismatched shape: {err}");

    // An unknown backend name says which ones exist.
    let err = "cuda".parse::<BackendKind>().unwrap_err();
    println!("unknown name: {err}");

    // Parameter initialisation from a seed, on the host: the same values on every backend.
    let init = ParamInit::new(42);
    let weights = init.normal_values("head.weight", 4, 0.02);
    assert_eq!(
        weights,
        ParamInit::new(42).normal_values("head.weight", 4, 0.02)
    );
    println!("seed 42, `head.weight`, std 0.02: {weights:?}");

    let training = backend.autodiff_device();
    println!("autodiff device for training: {}", training.is_autodiff());
    Ok(())
}
