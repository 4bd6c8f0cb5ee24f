//! [`FusedAdam`] against burn's `Adam` on every CPU backend: from the same parameters and the
//! same random gradients, step after step, with and without gradient clipping, the same
//! parameters bit for bit; a parameter shared with another module is stepped without touching
//! the other's values; optimiser records move between the two.

use burn::module::{Module, Param};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use lilad_tensor::{BackendKind, Device, FusedAdam, Tensor, tensor_from_f32, tensor_to_vec};
use proptest::prelude::*;

mod common;
use common::values;

/// Two parameters of different ranks, as a model has.
#[derive(Module, Debug)]
struct Weights {
    matrix: Param<Tensor<2>>,
    vector: Param<Tensor<1>>,
}

impl Weights {
    fn new(seed: u64, rows: usize, cols: usize, device: &Device) -> Self {
        Self {
            matrix: Param::from_tensor(tensor_from_f32(
                &values(seed, rows * cols, 1.0),
                [rows, cols],
                device,
            )),
            vector: Param::from_tensor(tensor_from_f32(
                &values(seed ^ 7, cols, 1.0),
                [cols],
                device,
            )),
        }
    }

    /// Every value, as bits.
    fn bits(&self) -> Vec<u32> {
        let matrix = tensor_to_vec(self.matrix.val());
        let vector = tensor_to_vec(self.vector.val());
        matrix.iter().chain(&vector).map(|v| v.to_bits()).collect()
    }
}

/// Gradients of step `step` for `weights`, on the inner device; some exactly zero, some large.
fn gradients(weights: &Weights, seed: u64, step: u64, rows: usize, cols: usize) -> GradientsParams {
    let device = weights.matrix.val().device().inner();
    let spread = |mut v: Vec<f32>| {
        for (i, x) in v.iter_mut().enumerate() {
            match i % 7 {
                0 => *x = 0.0,
                1 => *x *= 50.0,
                _ => {}
            }
        }
        v
    };
    let mut grads = GradientsParams::new();
    let key = seed.wrapping_add(step.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    grads.register(
        weights.matrix.id,
        tensor_from_f32(
            &spread(values(key, rows * cols, 0.5)),
            [rows, cols],
            &device,
        ),
    );
    grads.register(
        weights.vector.id,
        tensor_from_f32(&spread(values(key ^ 3, cols, 0.5)), [cols], &device),
    );
    grads
}

/// burn's Adam and the fused one, with the same clipping.
fn optimisers(clip: Option<f32>) -> (ModuleOptimizer, ModuleOptimizer) {
    let burns = AdamConfig::new()
        .with_grad_clipping(clip.map(GradientClippingConfig::Norm))
        .init();
    let fused = ModuleOptimizer::from(FusedAdam::default());
    let fused = match clip {
        Some(clip) => fused.with_grad_clipping(GradientClippingConfig::Norm(clip).init()),
        None => fused,
    };
    (burns, fused)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn fused_adam_gives_burns_adam_parameters_bit_for_bit(
        seed in any::<u64>(),
        rows in 1usize..6,
        cols in 1usize..70,
        steps in 1u64..6,
        learning_rate in 1e-5f64..1e-1,
        clip in proptest::option::of(0.05f32..2.0),
    ) {
        for &backend in BackendKind::CPU {
            let device = backend.autodiff_device();
            let (mut burns_optim, mut fused_optim) = optimisers(clip);
            let mut burns = Weights::new(seed, rows, cols, &device);
            let mut fused = burns.clone();
            for step in 0..steps {
                // The learning rate moves from step to step, as the schedules move it.
                let lr = learning_rate * (1.0 + step as f64) / steps as f64;
                let grads = gradients(&burns, seed, step, rows, cols);
                burns = burns_optim.step(lr, burns, grads);
                let grads = gradients(&fused, seed, step, rows, cols);
                fused = fused_optim.step(lr, fused, grads);
                prop_assert_eq!(
                    fused.bits(),
                    burns.bits(),
                    "{:?}, step {}: the fused Adam's parameters differ from burn's",
                    backend,
                    step
                );
            }
        }
    }
}

#[test]
fn a_shared_parameter_is_stepped_without_changing_the_other_holders_values() {
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let (_, mut optim) = optimisers(Some(1.0));
        let mut weights = Weights::new(11, 3, 5, &device);
        // Two steps: the second runs the fused step (the first is burn's composition).
        for step in 0..2 {
            let kept = weights.clone();
            let before = kept.bits();
            let grads = gradients(&weights, 11, step, 3, 5);
            weights = optim.step(1e-2, weights, grads);
            assert_eq!(
                kept.bits(),
                before,
                "{backend:?}: the step wrote into a tensor another module holds"
            );
            assert_ne!(
                weights.bits(),
                before,
                "{backend:?}: the step moved nothing"
            );
        }
    }
}

#[test]
fn optimiser_records_move_between_burns_adam_and_the_fused_one() {
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let (mut burns_optim, mut fused_optim) = optimisers(None);
        let mut burns = Weights::new(5, 2, 9, &device);
        let mut fused = burns.clone();
        for step in 0..3 {
            let grads = gradients(&burns, 5, step, 2, 9);
            burns = burns_optim.step(1e-2, burns, grads);
            let grads = gradients(&fused, 5, step, 2, 9);
            fused = fused_optim.step(1e-2, fused, grads);
        }
        // Each continues from the other's record.
        let (burns_fresh, fused_fresh) = optimisers(None);
        let mut fused_from_burns = fused_fresh.load_record(burns_optim.to_record());
        let mut burns_from_fused = burns_fresh.load_record(fused_optim.to_record());
        let grads = gradients(&burns, 5, 3, 2, 9);
        let a = fused_from_burns.step(1e-2, burns.clone(), grads);
        let grads = gradients(&fused, 5, 3, 2, 9);
        let b = burns_from_fused.step(1e-2, fused.clone(), grads);
        let grads = gradients(&burns, 5, 3, 2, 9);
        let reference = burns_optim.step(1e-2, burns, grads);
        assert_eq!(
            a.bits(),
            reference.bits(),
            "{backend:?}: fused from burn's record"
        );
        assert_eq!(
            b.bits(),
            reference.bits(),
            "{backend:?}: burn's from the fused record"
        );
    }
}
