//! The re-check in `f64`: `V` from the same weights in double precision, and the guarantee of
//! every certified rollout on those values.

use lilad_certify::{CertifiedModel, CertifyConfig, Precision};
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel};
use lilad_tensor::BackendKind;
use proptest::prelude::*;

mod common;
use common::values;

const D: usize = 2;
const BETA: f64 = 0.9;

fn sizes(output_dim: usize) -> InContextTransformerConfig {
    common::tiny(D, output_dim)
}

/// Untrained models, `V` with a quadratic part of `rank` rows.
fn models(seed: u64, rank: usize) -> (InContextTransformer, LyapunovModel) {
    let device = BackendKind::Flex.device();
    (
        sizes(D)
            .with_fixed_origin(seed.is_multiple_of(2))
            .init_seeded(seed, &device),
        LyapunovConfig::with_quadratic(sizes(1), rank)
            .with_eps(1e-2)
            .init_seeded(seed, &device),
    )
}

fn recheck() -> CertifyConfig {
    CertifyConfig {
        recheck: Precision::F64,
        ..CertifyConfig::default()
    }
}

#[test]
fn v_in_f64_is_v_in_f32_to_f32_rounding_and_zero_at_the_origin() {
    let mut differ = 0;
    for seed in 0..4u64 {
        let (g, v) = models(seed, (seed % 3) as usize);
        let model = CertifiedModel::new(&g, &v, BETA, recheck()).unwrap();
        let (cx, cy) = common::context(seed + 1, 6, D);
        let ctx = model.encode(&cx, &cy).unwrap();
        let mut states = values(seed + 2, 64 * D, 3.0);
        states[..D].fill(0.0);
        let single = model.lyapunov_values(&ctx, &states).unwrap();
        let double = model.lyapunov_values_f64(&ctx, &states).unwrap().unwrap();
        assert_eq!(double[0], 0.0, "V(0 | C) in f64");
        for (i, (&s, &d)) in single.iter().zip(&double).enumerate() {
            let gap = (f64::from(s) - d).abs();
            assert!(gap <= 1e-5 * (1.0 + d.abs()), "state {i}: f32 {s}, f64 {d}");
            differ += usize::from(f64::from(s) != d);
        }
    }
    // Rounded to f32, an f64 evaluation would agree everywhere; it does not.
    assert!(differ > 100, "only {differ} values differ from f32");
}

#[test]
fn without_the_recheck_there_are_no_f64_values() {
    let (g, v) = models(1, 0);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = common::context(2, 4, D);
    let ctx = model.encode(&cx, &cy).unwrap();
    assert_eq!(model.lyapunov_values_f64(&ctx, &[0.1, 0.2]).unwrap(), None);
    let rollout = model.rollout(&ctx, &[0.1, 0.2], 3).unwrap().remove(0);
    assert_eq!(rollout.certificate.precision, Precision::F32);
    assert!(rollout.lyapunov_f64.is_none() && rollout.f32_certificate.is_none());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// Whenever a certificate holds, the guarantee it states holds on `V` recomputed in
    /// `f64`, at every state: `V(x_k) <= max(beta^k V(x_0), B)` and
    /// `|x_k|^2 <= max(beta^k V(x_0), B) / eps`, for states from `1e-6` to `1e6` times the
    /// box `[-1, 1]^d`.
    #[test]
    fn a_certificate_that_holds_holds_on_v_in_f64(
        seed in any::<u64>(),
        exponent in -6.0f64..=6.0,
        rank in 0usize..=2,
    ) {
        let (g, v) = models(seed, rank);
        let model = CertifiedModel::new(&g, &v, BETA, recheck()).unwrap();
        let (cx, cy) = common::context(seed ^ 5, 8, D);
        let ctx = model.encode(&cx, &cy).unwrap();
        let x0 = values(seed ^ 6, 4 * D, 10f64.powf(exponent) as f32);
        let (band, eps) = (model.band(), v.warp().eps);
        let rollouts = model.rollout(&ctx, &x0, 20).unwrap();
        // The f32 values the steps computed are `V` afresh at those states, bit for bit.
        let fresh = CertifiedModel::new(&g, &v, BETA, CertifyConfig { reevaluate: true, ..recheck() })
            .unwrap()
            .rollout(&ctx, &x0, 20)
            .unwrap();
        for (ours, fresh) in rollouts.iter().zip(&fresh) {
            prop_assert!(common::same_bits(ours, fresh), "{:?}\n{:?}", ours, fresh);
            prop_assert_eq!(&ours.f32_certificate, &fresh.f32_certificate);
        }
        for rollout in rollouts {
            let c32 = rollout.f32_certificate.as_ref().unwrap();
            let c64 = &rollout.certificate;
            prop_assert_eq!(c64.precision, Precision::F64);
            if !c32.holds() {
                continue;
            }
            prop_assert!(c64.holds(), "f32 holds, f64 fails: {:?}", c64.violation);
            let v64 = rollout.lyapunov_f64.as_ref().unwrap();
            prop_assert_eq!(v64.len(), 21);
            for (k, (x, &vk)) in rollout.states.chunks(D).zip(v64).enumerate() {
                let envelope = (BETA.powi(k as i32) * v64[0]).max(band);
                prop_assert!(vk <= envelope, "state {}: V = {} > {}", k, vk, envelope);
                let norm2: f64 = x.iter().map(|&c| f64::from(c).powi(2)).sum();
                prop_assert!(
                    norm2 <= envelope / eps * (1.0 + 1e-5),
                    "state {}: |x|^2 = {} > {}", k, norm2, envelope / eps
                );
            }
        }
    }
}
