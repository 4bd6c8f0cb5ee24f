//! [`ParamInit`]: parameter initialisation from a generator the caller owns.
//!
//! Parameter `name` of a model initialised with seed `s` is drawn on the host from the ChaCha8
//! stream `(s, fnv1a(name))`, then loaded onto the device:
//!
//! ```text
//! w = std * z,   z ~ N(0, 1) i.i.d. from ChaCha8(seed = s, stream = fnv1a(name))
//! ```
//!
//! Nothing is drawn from a backend's generator, which may be global to the process: the same
//! seed gives the same weights bit for bit whatever else runs in the process (another model
//! initialised on another thread, a test beside it), on every backend. Each parameter has its
//! own stream, so adding a parameter to a model leaves the others' values unchanged.

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Draws a model's initial parameters from `seed`, one stream per parameter name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamInit {
    seed: u64,
}

impl ParamInit {
    /// The initialiser of seed `seed`.
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// An initialiser of its own for a part named `name` (the Lyapunov model beside the
    /// dynamics model of one seed, for example): its streams differ from this one's for
    /// parameters of the same name.
    pub fn child(&self, name: &str) -> Self {
        // SplitMix64's finaliser over the pair, so nearby seeds and names do not collide.
        let mut z = self.seed ^ fnv1a(name).rotate_left(32);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        Self::new(z ^ (z >> 31))
    }

    /// `N(0, std^2)` values of parameter `name`, `count` of them.
    pub fn normal_values(&self, name: &str, count: usize, std: f64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(fnv1a(name));
        (0..count)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                (std * z) as f32
            })
            .collect()
    }

    /// Parameter `name` of `shape`, `N(0, std^2)`, on `device`.
    ///
    /// # Shapes
    ///
    /// - output: `shape`
    pub fn normal<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        std: f64,
        device: &Device,
    ) -> Param<Tensor<D>> {
        let values = self.normal_values(name, shape.iter().product(), std);
        Param::from_data(TensorData::new(values, shape), device)
    }

    /// A parameter of `shape` filled with `value` (biases, LayerNorm scales and shifts).
    ///
    /// # Shapes
    ///
    /// - output: `shape`
    pub fn constant<const D: usize>(
        &self,
        shape: [usize; D],
        value: f32,
        device: &Device,
    ) -> Param<Tensor<D>> {
        let values = vec![value; shape.iter().product()];
        Param::from_data(TensorData::new(values, shape), device)
    }
}

/// 64-bit FNV-1a of a parameter name: its stream.
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |hash, byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_keyed_by_seed_and_name() {
        let init = ParamInit::new(3);
        let a = init.normal_values("h.0.attn.c_attn.weight", 64, 1.0);
        assert_eq!(a, init.normal_values("h.0.attn.c_attn.weight", 64, 1.0));
        assert_ne!(a, init.normal_values("h.0.attn.c_proj.weight", 64, 1.0));
        assert_ne!(
            a,
            ParamInit::new(4).normal_values("h.0.attn.c_attn.weight", 64, 1.0)
        );
        // A longer draw starts with the shorter one.
        assert_eq!(
            &init.normal_values("h.0.attn.c_attn.weight", 128, 1.0)[..64],
            &a[..]
        );
    }

    #[test]
    fn a_child_draws_other_values() {
        let init = ParamInit::new(3);
        let child = init.child("lyapunov");
        assert_eq!(child, init.child("lyapunov"));
        assert_ne!(child.seed(), init.seed());
        assert_ne!(child, ParamInit::new(4).child("lyapunov"));
        assert_ne!(
            init.normal_values("w", 8, 1.0),
            child.normal_values("w", 8, 1.0)
        );
    }

    #[test]
    fn values_have_the_requested_spread() {
        let values = ParamInit::new(11).normal_values("w", 20_000, 0.02);
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        // Standard errors at n = 20000: 0.02 / sqrt(n) = 1.4e-4 for the mean, 1% for the std.
        assert!(mean.abs() < 6e-4, "mean {mean}");
        assert!((var.sqrt() / 0.02 - 1.0).abs() < 0.04, "std {}", var.sqrt());
    }

    #[test]
    fn fnv1a_matches_the_reference_values() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(fnv1a(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a("a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a("foobar"), 0x8594_4171_f739_67e8);
    }
}
