//! Initialisation draws from the caller's seed alone: the same seed gives the same weights bit
//! for bit whatever else runs in the process, and different seeds give different weights.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Distribution;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_tensor::{BackendKind, Tensor, tensor_to_vec};

/// Every float parameter of a module, in visiting order.
struct Collect(Vec<Vec<f32>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(tensor_to_vec(param.val()));
    }
}

fn weights<M: Module>(module: &M) -> Vec<Vec<f32>> {
    let mut collect = Collect(Vec::new());
    module.visit(&mut collect);
    collect.0
}

fn config() -> InContextTransformerConfig {
    InContextTransformerConfig::new(3, 3)
        .with_d_model(16)
        .with_n_layer(2)
        .with_n_head(2)
        .with_max_context(8)
}

#[test]
fn the_same_seed_gives_the_same_weights_on_every_thread_and_backend() {
    let reference = weights(&config().init_seeded(42, &BackendKind::Flex.device()));
    // Eight threads initialise the same model at once, while others draw random tensors from
    // the backends' own generators and initialise models of other seeds.
    let results: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
        let noise: Vec<_> = (0..4)
            .map(|k| {
                scope.spawn(move || {
                    let device = BackendKind::Flex.seeded_device(k, k % 2 == 0);
                    for _ in 0..20 {
                        let _ = Tensor::<2>::random([64, 64], Distribution::Default, &device);
                        let _ = config().init_seeded(k, &device);
                    }
                })
            })
            .collect();
        let same: Vec<_> = (0..8)
            .map(|k| {
                scope.spawn(move || {
                    let backend = BackendKind::CPU[k % 2];
                    let device = if k % 4 < 2 {
                        backend.device()
                    } else {
                        backend.autodiff_device()
                    };
                    weights(&config().init_seeded(42, &device))
                })
            })
            .collect();
        noise.into_iter().for_each(|h| h.join().unwrap());
        same.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (k, w) in results.iter().enumerate() {
        assert!(w == &reference, "thread {k} initialised other weights");
    }
    // Not a constant: another seed draws other weights, and the weights are not all zero.
    let other = weights(&config().init_seeded(43, &BackendKind::Flex.device()));
    assert!(other != reference);
    let wte = &reference[0];
    assert!(wte.iter().any(|&v| v != 0.0));
}

#[test]
fn weights_have_gpt2_spread() {
    let model = config()
        .with_d_model(64)
        .init_seeded(5, &BackendKind::Flex.device());
    let c_attn = tensor_to_vec(model.h[0].attn.c_attn.weight.val());
    let n = c_attn.len() as f64;
    let std = (c_attn.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n).sqrt();
    assert!((std / 0.02 - 1.0).abs() < 0.05, "c_attn std {std}");
    // The residual projections are scaled by 1 / sqrt(2 n_layer) = 1/2.
    let c_proj = tensor_to_vec(model.h[1].mlp.c_proj.weight.val());
    let n = c_proj.len() as f64;
    let std = (c_proj.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n).sqrt();
    assert!((std / 0.01 - 1.0).abs() < 0.05, "mlp.c_proj std {std}");
    assert!(
        tensor_to_vec(model.h[0].attn.c_attn.bias.as_ref().unwrap().val())
            .iter()
            .all(|&b| b == 0.0)
    );
}
