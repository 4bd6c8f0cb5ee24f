//! The guarantee: for any weights, contexts and states the certified step decreases V.

use lilad_certify::{
    CertifiedModel, CertifyConfig, CertifyError, EncodedContext, GAMMA_CHUNK, GammaBatch,
    GammaMode, ViolationKind,
};
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel};
use lilad_tensor::BackendKind;
use proptest::prelude::*;

mod common;
use common::values as lcg;

const D: usize = 3;
const BETA: f64 = 0.9;
/// A final bracket's width over the tolerance, at most: `f64` rounding of the search's points
/// can leave it a few units in the last place above.
const WIDTH: f64 = 1.0 + 1e-9;

fn tiny(output_dim: usize) -> InContextTransformerConfig {
    common::tiny(D, output_dim)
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
            // The step's guarantee, and below it the search's target, strictly.
            let guarantee = (BETA * v_now[i] as f64).max(model.band());
            prop_assert!(
                (v_next[i] as f64) <= guarantee,
                "state {i}: V(next) = {} > max(beta V(x), B) = {guarantee} (gamma {})", v_next[i], batch.gamma[i]
            );
            prop_assert!(batch.fallback[i] || (v_next[i] as f64) < model.target(v_now[i]));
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
            // Attenuated steps counted outside the band, recounted from gamma and V.
            let c = &rollout.certificate;
            let outside: Vec<bool> = rollout
                .lyapunov
                .windows(2)
                .map(|w| w[1] as f64 > c.band)
                .collect();
            let attenuated = outside
                .iter()
                .zip(&rollout.gamma)
                .filter(|&(&o, &g)| o && g < 1.0)
                .count();
            prop_assert_eq!(c.attenuated_outside_band, attenuated);
            prop_assert_eq!(c.outside_band_steps(), outside.iter().filter(|&&o| o).count());
            prop_assert_eq!(c.violation.as_ref(), None);
        }
    }
}

/// `V(g p | C)` of one state `p` queried alone, `g` cast to `f32` before it scales `p`, as the
/// search scales a prediction.
fn v_at(model: &CertifiedModel<'_>, ctx: &EncodedContext, p: &[f32], g: f64) -> f64 {
    let scaled: Vec<f32> = p.iter().map(|&v| g as f32 * v).collect();
    f64::from(model.lyapunov_values(ctx, &scaled).unwrap()[0])
}

/// The paper's bisection of `H(g) = V(g p) - t` from `[0, 1]`, written out here on
/// [`CertifiedModel::lyapunov_values`]: `halvings` midpoints, the lower end returned.
fn bisection(
    model: &CertifiedModel<'_>,
    ctx: &EncodedContext,
    p: &[f32],
    t: f64,
    halvings: u32,
) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..halvings {
        let mid = 0.5 * (lo + hi);
        let v = v_at(model, ctx, p, mid);
        if v.is_finite() && v < t {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// The search's `gamma` against the bisection's on the same `H`, across scales of states:
    /// both satisfy the certified inequality `V(gamma G(x)) < t(x)` (evaluated afresh, the
    /// state alone) at every attenuated state, so the search's holds wherever the bisection's
    /// does and never fails; it stops with its bracket within the tolerance or `V` within the
    /// tolerance of the target, in at most one evaluation more than the bisection's.
    #[test]
    fn the_search_certifies_wherever_bisection_does_and_never_fails(
        seed in any::<u64>(),
        pairs in 1usize..=12,
        scale in prop_oneof![Just(1e-3f32), Just(0.05f32), Just(1.0f32), Just(30.0f32), Just(1e3f32)],
        rank in 0usize..=3,
    ) {
        let (g, v) = models_with_quadratic(seed, rank);
        let config = CertifyConfig::default();
        let halvings = (1.0 / config.tolerance).log2().ceil() as u32;
        let model = CertifiedModel::new(&g, &v, BETA, config).unwrap();
        let (cx, cy) = context(seed ^ 5, pairs);
        let ctx = model.encode(&cx, &cy).unwrap();
        let states = lcg(seed ^ 6, 12 * D, scale);
        let batch = model.gamma(&ctx, &states).unwrap();
        for i in (0..12).filter(|&i| batch.attenuated[i] && !batch.fallback[i]) {
            let p = &batch.prediction[i * D..(i + 1) * D];
            let t = model.target(batch.v_state[i]);
            let at = |gamma: f64| v_at(&model, &ctx, p, gamma);
            let ours = at(batch.gamma[i]);
            prop_assert!(ours < t, "state {i}: V(gamma G(x)) = {ours} >= t(x) = {t}");
            let gap = t - f64::from(batch.v_next[i]);
            prop_assert!(
                batch.gamma_upper[i] - batch.gamma[i] <= WIDTH * config.tolerance
                    || gap <= config.tolerance * t
            );
            prop_assert!(batch.iterations[i] <= halvings + 1);
            // The bisection keeps the same invariant: both hold, at every state.
            let theirs = bisection(&model, &ctx, p, t, halvings);
            prop_assert!(at(theirs) < t, "state {i}: the bisection's gamma {theirs} fails");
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
        // The documented target, from the documented constants.
        let r = 8.0 * v.warp().c * f64::from(f32::EPSILON);
        assert_eq!(model.resolution(), r);
        assert_eq!(model.band(), 4.0 * r);
        let target =
            |i: usize| (BETA * (1.0 - config.margin) * v_now[i] as f64).max(4.0 * r) - 2.0 * r;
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
                // Tight in gamma, or V(lo G(x)) within the tolerance of the target.
                let gap = target(i) - f64::from(batch.v_next[i]);
                assert!(
                    hi - lo <= WIDTH * config.tolerance
                        || (0.0..=config.tolerance * target(i)).contains(&gap),
                    "bracket [{lo}, {hi}], t - V(lo G(x)) = {gap}"
                );
                // H(lo) < 0 <= H(hi), evaluated afresh.
                let at = |g: f64| v_at(&model, &ctx, &prediction[i * D..(i + 1) * D], g);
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
fn the_origin_stays_in_the_band_and_overflowing_states_fall_back_to_it() {
    let (g, v) = paper_models(3);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(5, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let states = [0.0, 0.0, 0.0, 3e30, -3e30, 1e30];
    let batch = model.gamma(&ctx, &states).unwrap();
    assert!(!batch.fallback[0], "the origin is not a fallback");
    let v_next = model
        .lyapunov_values(&ctx, &batch.next_states[..D])
        .unwrap()[0];
    assert!(
        (v_next as f64) < model.band() - 2.0 * model.resolution(),
        "V(next) = {v_next} at the origin"
    );
    assert!(batch.fallback[1] && batch.gamma[1] == 0.0, "{batch:?}");
    assert_eq!(&batch.next_states[D..], &[0.0; D]);
}

/// A `G` of the form `M(x, C) x` (a fixed origin) with the head's bias, `M`'s offset, set to 3
/// in every entry: `G(x)` is about `9e38` in each component at `x = (1e38, 1e38, 1e38)`, past
/// `f32`'s range.
#[test]
fn the_fallback_gives_the_origin_where_g_overflows() {
    let (mut g, v) = models_with(6, 0, true, false);
    let device = g.device();
    let width = g.config().head_width();
    g.head.bias = Some(burn::module::Param::from_tensor(
        lilad_tensor::tensor_from_f32(&vec![3.0; width], [width], &device),
    ));
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(6, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let states = [1e38, 1e38, 1e38, -1e38, -1e38, -1e38];
    let prediction = model.predict(&ctx, &states).unwrap();
    assert!(
        prediction.iter().all(|p| p.is_infinite()),
        "the test needs G to overflow: {prediction:?}"
    );
    let batch = model.gamma(&ctx, &states).unwrap();
    assert_eq!(batch.fallback, [true, true]);
    assert_eq!(batch.next_states, [0.0; 2 * D]);
    // The rollout goes on from the origin (a NaN state would be an error here).
    let rollouts = model.rollout(&ctx, &states[..D], 3).unwrap();
    assert_eq!(rollouts[0].certificate.fallback_steps, 1);
    assert!(rollouts[0].states[D..].iter().all(|x| x.is_finite()));
}

#[test]
fn a_rollout_whose_v_overflows_at_x0_is_not_certified() {
    let (g, v) = paper_models(3);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(5, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let x0 = [3e30, -3e30, 1e30];
    assert!(model.lyapunov_values(&ctx, &x0).unwrap()[0].is_infinite());
    let rollout = model.rollout(&ctx, &x0, 5).unwrap().remove(0);
    // The values the steps computed (an infinite V(x_0), then the fallback's origin) are
    // V afresh.
    let reevaluating = CertifyConfig {
        reevaluate: true,
        ..CertifyConfig::default()
    };
    let fresh = CertifiedModel::new(&g, &v, BETA, reevaluating).unwrap();
    let fresh = fresh.rollout(&ctx, &x0, 5).unwrap().remove(0);
    assert!(
        common::same_bits(&rollout, &fresh),
        "{rollout:?}\n{fresh:?}"
    );
    let c = &rollout.certificate;
    assert!(
        !c.holds() && !c.decrease_holds && !c.exponential_bound_holds,
        "{c:?}"
    );
    let violation = c.violation.as_ref().expect("a violation");
    assert_eq!(violation.state, 0);
    assert_eq!(violation.kind, ViolationKind::NonFiniteLyapunov);
    assert_eq!(
        violation.to_string(),
        "not certified: V is not finite at x_0"
    );
}

/// A state `t u` along `u` whose `V` lies in `(lo, hi)`, by bisection on `t`.
fn state_with_v_between(
    model: &CertifiedModel<'_>,
    ctx: &lilad_certify::EncodedContext,
    lo: f64,
    hi: f64,
) -> Vec<f32> {
    let u = [0.6f32, -0.3, 0.2];
    let (mut a, mut b) = (0.0f32, 1.0f32);
    for _ in 0..60 {
        let t = 0.5 * (a + b);
        let x: Vec<f32> = u.iter().map(|c| c * t).collect();
        let value = model.lyapunov_values(ctx, &x).unwrap()[0] as f64;
        if value <= lo {
            a = t;
        } else if value >= hi {
            b = t;
        } else {
            return x;
        }
    }
    panic!("no state with V in ({lo}, {hi})");
}

/// `V` kept constant just above the band: no decrease, so no certificate, and the ratio says
/// the same as the verdict.
#[test]
fn a_constant_v_above_the_band_is_not_certified() {
    let (g, v) = paper_models(2);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(4, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    // Above B but below resolution / (1 - beta), where a decrease tolerated up to an absolute
    // resolution would pass a constant V.
    let band = model.band();
    let x = state_with_v_between(&model, &ctx, 1.2 * band, model.resolution() / (1.0 - BETA));
    let trajectory = x.repeat(4);
    let c = model.certify_trajectory(&ctx, &trajectory).unwrap();
    assert!(!c.decrease_holds && !c.holds(), "{c:?}");
    assert_eq!(c.max_ratio, 1.0);
    assert!(c.max_ratio > c.beta);
    assert_eq!(c.band_steps, 0);
    assert!(matches!(
        c.violation.as_ref().map(|v| (&v.kind, v.state)),
        Some((ViolationKind::Increase { .. }, 1))
    ));
    // Inside the band, a constant V is what the guarantee allows.
    let inside = state_with_v_between(&model, &ctx, 0.1 * band, 0.9 * band).repeat(4);
    let c = model.certify_trajectory(&ctx, &inside).unwrap();
    assert!(c.decrease_holds, "{c:?}");
    assert_eq!((c.band_steps, c.max_ratio), (3, 0.0));
}

#[test]
fn an_empty_trajectory_is_an_error_not_a_panic() {
    let (g, v) = paper_models(1);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(2, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let err = model.certify_trajectory(&ctx, &[]).unwrap_err();
    assert!(err.to_string().contains("initial state"), "{err}");
    let c = model.certify_trajectory(&ctx, &[0.1, 0.2, 0.3]).unwrap();
    assert_eq!(c.steps, 0);
}

#[test]
fn a_horizon_that_cannot_fit_in_memory_is_an_error_not_an_abort() {
    let (g, v) = paper_models(1);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(2, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    for steps in [usize::MAX, usize::MAX / 2] {
        let err = model.rollout(&ctx, &[0.1, 0.2, 0.3], steps).unwrap_err();
        assert!(err.to_string().contains("do not fit in memory"), "{err}");
        let err = model
            .plain_rollout(&ctx, &[0.1, 0.2, 0.3], steps)
            .unwrap_err();
        assert!(err.to_string().contains("do not fit in memory"), "{err}");
    }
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
            (next as f64) < model.target(state),
            "state {i}: V {state} -> {next}"
        );
    }
}

#[test]
fn a_rollout_is_its_steps_taken_one_at_a_time_with_v_queried_afresh() {
    // The rollout carries each step's V at the next states into the next step; taking the
    // steps one at a time with `gamma`, which queries V at the states itself, must give the
    // same rollout bit for bit, and the V the certificate checks must equal V queried afresh
    // at each state (`v_state`) and the search's at the next (`v_next`).
    for seed in 0..4u64 {
        let (g, v) = paper_models(seed);
        let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
        let (cx, cy) = context(seed + 50, 6);
        let ctx = model.encode(&cx, &cy).unwrap();
        let (s, steps) = (24, 12);
        // Small states, where the untrained G's offset makes V grow: most steps attenuate.
        let x0 = lcg(seed + 60, s * D, 0.05);
        let rollouts = model.rollout(&ctx, &x0, steps).unwrap();
        let mut current = x0;
        let mut attenuated = 0;
        for k in 0..steps {
            let batch = model.gamma(&ctx, &current).unwrap();
            for (r, rollout) in rollouts.iter().enumerate() {
                let next = &batch.next_states[r * D..(r + 1) * D];
                assert_eq!(
                    &rollout.states[(k + 1) * D..(k + 2) * D],
                    next,
                    "{seed} {r} {k}"
                );
                assert_eq!(rollout.gamma[k], batch.gamma[r]);
                assert_eq!(rollout.lyapunov[k], batch.v_state[r]);
                assert_eq!(rollout.lyapunov[k + 1], batch.v_next[r]);
            }
            attenuated += batch.attenuated.iter().filter(|&&a| a).count();
            current = batch.next_states;
        }
        assert!(attenuated > 0, "seed {seed}: some step must attenuate");
    }
}

#[test]
fn the_search_takes_fewer_evaluations_than_bisection_and_at_most_one_more() {
    let config = CertifyConfig::default();
    // Bisection from [0, 1] to the tolerance.
    let bisection = (1.0 / config.tolerance).log2().ceil() as u32;
    let (mut total, mut count) = (0u32, 0u32);
    for seed in 0..6u64 {
        let (g, v) = paper_models(seed);
        let model = CertifiedModel::new(&g, &v, BETA, config).unwrap();
        let (cx, cy) = context(seed + 30, 5);
        let ctx = model.encode(&cx, &cy).unwrap();
        let batch = model.gamma(&ctx, &lcg(seed + 40, 64 * D, 0.05)).unwrap();
        for i in (0..64).filter(|&i| batch.attenuated[i] && !batch.fallback[i]) {
            let steps = batch.iterations[i];
            assert!(steps <= bisection + 1, "state {i}: {steps} evaluations");
            let t = model.target(batch.v_state[i]);
            let gap = t - f64::from(batch.v_next[i]);
            assert!(
                batch.gamma_upper[i] - batch.gamma[i] <= WIDTH * config.tolerance
                    || (0.0..=config.tolerance * t).contains(&gap)
            );
            total += steps;
            count += 1;
        }
    }
    assert!(count > 0);
    let mean = f64::from(total) / f64::from(count);
    // About 6 on these states (bisection 17): the interpolation and the stop at the target.
    assert!(
        mean < 0.4 * f64::from(bisection),
        "{mean} evaluations a state on average"
    );
}
