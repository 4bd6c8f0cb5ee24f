//! The guarantee: for any weights, contexts and states the certified step decreases V.

use lilad_certify::{
    CertifiedModel, CertifyConfig, CertifyError, GAMMA_CHUNK, GammaBatch, GammaMode,
};
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel};
use lilad_tensor::BackendKind;
use proptest::prelude::*;

mod common;
use common::values as lcg;

const D: usize = 3;
const BETA: f64 = 0.9;

fn tiny(output_dim: usize) -> InContextTransformerConfig {
    InContextTransformerConfig::new(D, output_dim)
        .with_d_model(16)
        .with_n_layer(2)
        .with_n_head(2)
        .with_max_context(12)
}

/// Untrained models with seeded random weights, the paper's architecture.
fn paper_models(seed: u64) -> (InContextTransformer, LyapunovModel) {
    models_with(seed, 0, false, false)
}

/// Untrained models with seeded random weights, `V` with a quadratic part of `rank` rows (read
/// at each state for odd seeds, at the origin for even ones), `G` with a fixed origin for
/// seeds divisible by 3.
fn models_with_quadratic(seed: u64, rank: usize) -> (InContextTransformer, LyapunovModel) {
    models_with(seed, rank, seed.is_multiple_of(3), !seed.is_multiple_of(2))
}

fn models_with(
    seed: u64,
    rank: usize,
    fixed_origin: bool,
    per_state: bool,
) -> (InContextTransformer, LyapunovModel) {
    let device = BackendKind::Flex.device();
    let g = tiny(D)
        .with_fixed_origin(fixed_origin)
        .init_seeded(seed, &device);
    let v = LyapunovConfig::with_quadratic(tiny(1), rank)
        .with_quadratic_per_state(per_state)
        .with_eps(1e-2)
        .init_seeded(seed, &device);
    (g, v)
}

fn context(seed: u64, pairs: usize) -> (Vec<f32>, Vec<f32>) {
    common::context(seed, pairs, D)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn the_certified_step_decreases_v_for_any_weights_and_states(
        seed in any::<u64>(),
        pairs in 1usize..=12,
        scale in prop_oneof![Just(0.01f32), Just(1.0f32), Just(30.0f32), Just(1000.0f32)],
        largest_root in any::<bool>(),
        rank in 0usize..=3,
    ) {
        let (g, v) = models_with_quadratic(seed, rank);
        let mode = if largest_root { GammaMode::LargestRoot { grid: 8 } } else { GammaMode::Bisection };
        let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig { mode, ..Default::default() }).unwrap();
        let (cx, cy) = context(seed ^ 1, pairs);
        let ctx = model.encode(&cx, &cy).unwrap();
        let states = lcg(seed ^ 2, 16 * D, scale);
        let batch = model.gamma(&ctx, &states).unwrap();
        // Evaluate V afresh, in a different batch composition, at the certified next states.
        let v_next = model.lyapunov_values(&ctx, &batch.next_states).unwrap();
        let v_now = model.lyapunov_values(&ctx, &states).unwrap();
        for i in 0..16 {
            prop_assert!((0.0..=1.0).contains(&batch.gamma[i]));
            prop_assert!(
                (v_next[i] as f64) <= BETA * v_now[i] as f64,
                "state {i}: V(next) = {} > beta V(x) = {} (gamma {})", v_next[i], BETA * v_now[i] as f64, batch.gamma[i]
            );
        }
    }

    #[test]
    fn certified_rollouts_carry_a_certificate_that_holds(
        seed in any::<u64>(),
        scale in 0.1f32..50.0,
        rank in 0usize..=3,
    ) {
        let (g, v) = models_with_quadratic(seed, rank);
        let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
        let (cx, cy) = context(seed ^ 3, 8);
        let ctx = model.encode(&cx, &cy).unwrap();
        let x0s = lcg(seed ^ 4, 3 * D, scale);
        for rollout in model.rollout(&ctx, &x0s, 25).unwrap() {
            prop_assert!(rollout.certificate.holds(), "{:?}", rollout.certificate);
            prop_assert!(rollout.certificate.max_ratio <= BETA);
            prop_assert_eq!(rollout.states.len(), 26 * D);
            // The certificate's check agrees with an independent re-check of the trajectory.
            prop_assert!(model.certify_trajectory(&ctx, &rollout.states).unwrap().decrease_holds);
            // Attenuated steps counted where f32 resolves V, recounted from gamma and V.
            let c = &rollout.certificate;
            let resolved: Vec<bool> = rollout
                .lyapunov
                .windows(2)
                .map(|w| w[0] as f64 > c.resolution || w[1] as f64 > c.resolution)
                .collect();
            let attenuated = resolved
                .iter()
                .zip(&rollout.gamma)
                .filter(|&(&r, &g)| r && g < 1.0)
                .count();
            prop_assert_eq!(c.attenuated_resolved_steps, attenuated);
            prop_assert_eq!(c.resolved_steps(), resolved.iter().filter(|&&r| r).count());
        }
    }
}

#[test]
fn gamma_is_one_exactly_where_there_is_no_violation_and_the_bracket_is_tight() {
    let config = CertifyConfig::default();
    let mut seen = (0, 0);
    for seed in 0..6u64 {
        let (g, v) = paper_models(seed);
        let model = CertifiedModel::new(&g, &v, BETA, config).unwrap();
        let (cx, cy) = context(seed + 10, 6);
        let ctx = model.encode(&cx, &cy).unwrap();
        // Small states (where an untrained G's offset dominates, so V increases) and large ones.
        let states: Vec<f32> = lcg(seed + 20, 64 * D, 1.0)
            .chunks(D)
            .enumerate()
            .flat_map(|(i, x)| {
                x.iter()
                    .map(move |v| v * if i % 2 == 0 { 0.02 } else { 2.0 })
                    .collect::<Vec<_>>()
            })
            .collect();
        let batch = model.gamma(&ctx, &states).unwrap();
        // The unattenuated decrease, computed here from the two models' own outputs.
        let prediction = model.predict(&ctx, &states).unwrap();
        let v_pred = model.lyapunov_values(&ctx, &prediction).unwrap();
        let v_now = model.lyapunov_values(&ctx, &states).unwrap();
        let target = |i: usize| BETA * (1.0 - config.margin) * v_now[i] as f64;
        for i in 0..64 {
            if (v_pred[i] as f64) < target(i) {
                seen.0 += 1;
                assert_eq!(batch.gamma[i], 1.0, "state {i} needs no attenuation");
                assert!(!batch.attenuated[i] && batch.iterations[i] == 0);
                assert_eq!(
                    &batch.next_states[i * D..(i + 1) * D],
                    &prediction[i * D..(i + 1) * D]
                );
            } else {
                seen.1 += 1;
                assert!(batch.attenuated[i] && batch.gamma[i] < 1.0);
                let (lo, hi) = (batch.gamma[i], batch.gamma_upper[i]);
                assert!(hi - lo <= config.tolerance, "bracket [{lo}, {hi}]");
                // H(lo) < 0 <= H(hi), evaluated afresh.
                let at = |g: f64| -> f64 {
                    let p: Vec<f32> = prediction[i * D..(i + 1) * D]
                        .iter()
                        .map(|&v| g as f32 * v)
                        .collect();
                    model.lyapunov_values(&ctx, &p).unwrap()[0] as f64
                };
                assert!(at(lo) < target(i) * (1.0 + 1e-5), "H(lo) >= 0 at state {i}");
                assert!(at(hi) >= target(i) * (1.0 - 1e-5), "H(hi) < 0 at state {i}");
            }
        }
    }
    assert!(seen.0 > 0 && seen.1 > 0, "both cases must occur: {seen:?}");
}

#[test]
fn the_largest_root_mode_is_never_below_plain_bisection() {
    for seed in 0..6u64 {
        let (g, v) = paper_models(seed);
        let plain = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
        let largest = CertifiedModel::new(
            &g,
            &v,
            BETA,
            CertifyConfig {
                mode: GammaMode::LargestRoot { grid: 16 },
                ..Default::default()
            },
        )
        .unwrap();
        let (cx, cy) = context(seed + 30, 5);
        let ctx = plain.encode(&cx, &cy).unwrap();
        let states = lcg(seed + 40, 64 * D, 0.05);
        let (a, b) = (
            plain.gamma(&ctx, &states).unwrap(),
            largest.gamma(&ctx, &states).unwrap(),
        );
        assert!(
            a.attenuated.iter().any(|&x| x),
            "some state must need attenuation"
        );
        for i in 0..64 {
            assert!(
                b.gamma[i] >= a.gamma[i],
                "state {i}: {} < {}",
                b.gamma[i],
                a.gamma[i]
            );
            if a.attenuated[i] {
                assert!(
                    b.iterations[i] > a.iterations[i],
                    "the largest-root mode does more work"
                );
            }
        }
    }
}

#[test]
fn the_origin_stays_put_and_overflowing_states_fall_back_to_it() {
    let (g, v) = paper_models(3);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(5, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let states = [0.0, 0.0, 0.0, 3e30, -3e30, 1e30];
    let batch = model.gamma(&ctx, &states).unwrap();
    assert_eq!(batch.gamma[0], 0.0);
    assert_eq!(&batch.next_states[..D], &[0.0; D]);
    assert!(!batch.fallback[0], "the origin is not a fallback");
    assert!(batch.fallback[1] && batch.gamma[1] == 0.0, "{batch:?}");
    assert_eq!(&batch.next_states[D..], &[0.0; D]);
}

#[test]
fn bad_inputs_are_clear_errors() {
    let (g, v) = paper_models(1);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(2, 4);
    let too_long = context(2, 13);
    assert!(matches!(
        model.encode(&too_long.0, &too_long.1),
        Err(CertifyError::ContextSize { pairs: 13, max: 12 })
    ));
    assert!(matches!(
        model.encode(&cx[..5], &cy[..5]),
        Err(CertifyError::Shape { .. })
    ));
    let mut nan = cx.clone();
    nan[4] = f32::NAN;
    let err = model.encode(&nan, &cy).unwrap_err();
    assert!(
        err.to_string().contains("context x: value 4 is not finite"),
        "{err}"
    );
    let ctx = model.encode(&cx, &cy).unwrap();
    assert!(matches!(
        model.gamma(&ctx, &[1.0, f32::INFINITY, 0.0]),
        Err(CertifyError::NonFinite { .. })
    ));
    assert!(
        CertifiedModel::new(&g, &v, 1.0, CertifyConfig::default())
            .unwrap_err()
            .to_string()
            .contains("beta")
    );
    let bad = CertifyConfig {
        mode: GammaMode::LargestRoot { grid: 1 },
        ..Default::default()
    };
    assert!(CertifiedModel::new(&g, &v, BETA, bad).is_err());
    let (_, v4) = {
        let device = BackendKind::Flex.seeded_device(0, false);
        let c = InContextTransformerConfig::new(4, 1)
            .with_d_model(16)
            .with_n_layer(1)
            .with_n_head(2);
        ((), LyapunovConfig::new(c).init(&device))
    };
    assert!(matches!(
        CertifiedModel::new(&g, &v4, BETA, CertifyConfig::default()),
        Err(CertifyError::ModelMismatch {
            dynamics: 3,
            lyapunov: 4
        })
    ));
}

#[test]
fn plain_rollouts_follow_g() {
    let (g, v) = paper_models(8);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(9, 6);
    let ctx = model.encode(&cx, &cy).unwrap();
    let x0 = [0.3, -0.2, 0.5, 1.0, 0.0, -1.0];
    let traj = model.plain_rollout(&ctx, &x0, 4).unwrap();
    for r in 0..2 {
        let t = &traj[r * 5 * D..(r + 1) * 5 * D];
        for k in 0..4 {
            let next = model.predict(&ctx, &t[k * D..(k + 1) * D]).unwrap();
            for (a, b) in next.iter().zip(&t[(k + 1) * D..(k + 2) * D]) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()));
            }
        }
    }
}

#[test]
fn a_batch_of_several_chunks_is_certified_chunk_by_chunk_whatever_the_threads() {
    let (g, v) = models_with_quadratic(4, 2);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(7, 8);
    let ctx = model.encode(&cx, &cy).unwrap();
    // Two whole chunks and a part: small states, where the untrained G's offset makes V grow
    // and most states need bisection.
    let n = 2 * GAMMA_CHUNK + 37;
    let states = lcg(11, n * D, 0.02);
    let threads = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let one = threads(1).install(|| model.gamma(&ctx, &states).unwrap());
    let two = threads(2).install(|| model.gamma(&ctx, &states).unwrap());
    assert!(one == two, "the result depends on the number of threads");
    assert_eq!(one.gamma.len(), n);
    let attenuated = one.attenuated.iter().filter(|&&a| a).count();
    assert!(
        attenuated > 0 && attenuated < n,
        "{attenuated} of {n} attenuated"
    );
    let chunks: Vec<GammaBatch> = states
        .chunks(GAMMA_CHUNK * D)
        .map(|chunk| model.gamma(&ctx, chunk).unwrap())
        .collect();
    let joined = |field: fn(&GammaBatch) -> Vec<f32>| -> Vec<f32> {
        chunks.iter().flat_map(field).collect()
    };
    assert_eq!(one.next_states, joined(|c| c.next_states.clone()));
    assert_eq!(one.v_next, joined(|c| c.v_next.clone()));
    let gammas: Vec<f64> = chunks.iter().flat_map(|c| c.gamma.clone()).collect();
    assert_eq!(one.gamma, gammas);
    // The certified decrease, state by state, from a fresh evaluation of V.
    let v_next = model.lyapunov_values(&ctx, &one.next_states).unwrap();
    for (i, (&next, &state)) in v_next.iter().zip(&one.v_state).enumerate() {
        assert!(
            (next as f64) < BETA * state as f64 || state == 0.0,
            "state {i}: V {state} -> {next}"
        );
    }
}
