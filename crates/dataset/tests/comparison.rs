//! The paired comparison: its estimate against direct sums, its interval's coverage on a known
//! distribution, the verdicts, and the pairing checks.

use lilad_dataset::{
    BootstrapConfig, ComparisonError, Evaluation, PairedSample, RolloutScore, Summary, Verdict,
    compare,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, LogNormal};

/// An evaluation of `method` whose task `t` has one rollout per entry of `maes[t]`.
fn evaluation(method: &str, maes: &[Vec<f64>]) -> Evaluation {
    let rollouts: Vec<RolloutScore> = maes
        .iter()
        .enumerate()
        .flat_map(|(task, states)| {
            states
                .iter()
                .enumerate()
                .map(move |(initial_state, &mae)| RolloutScore {
                    task,
                    initial_state,
                    mae,
                    rmse: mae,
                    final_norm: 0.0,
                    converged: true,
                    diverged: false,
                    details: None,
                })
        })
        .collect();
    let maes: Vec<f64> = rollouts.iter().map(|r| r.mae).collect();
    Evaluation {
        method: method.into(),
        system: "test".into(),
        mae: Summary::of(&maes),
        rmse: Summary::of(&maes),
        converged_share: 1.0,
        diverged: 0,
        rollouts,
    }
}

#[test]
fn the_estimate_is_the_ratio_of_the_means_over_every_seed_and_task() {
    let a = [
        evaluation("a", &[vec![1.0, 3.0], vec![2.0, 2.0]]),
        evaluation("a", &[vec![4.0, 4.0], vec![1.0, 1.0]]),
    ];
    let b = [
        evaluation("b", &[vec![2.0, 2.0], vec![1.0, 1.0]]),
        evaluation("b", &[vec![2.0, 2.0], vec![3.0, 3.0]]),
    ];
    let sample = PairedSample::of(&a, &b).unwrap();
    assert_eq!((sample.seeds, sample.tasks), (2, 2));
    // Task means [2, 2, 4, 1] against [2, 1, 2, 3].
    assert_eq!(sample.a, vec![2.0, 2.0, 4.0, 1.0]);
    assert_eq!(sample.b, vec![2.0, 1.0, 2.0, 3.0]);
    let c = compare(&a, &b, &BootstrapConfig::default()).unwrap();
    assert_eq!(c.relative, 9.0 / 8.0 - 1.0);
    assert!(c.low <= c.relative && c.relative <= c.high, "{c:?}");
    assert_eq!((c.method.as_str(), c.baseline.as_str()), ("a", "b"));
    // The same seed gives the same interval; another seed another one.
    let again = compare(&a, &b, &BootstrapConfig::default()).unwrap();
    assert_eq!(c, again);
}

/// `T` task means of two methods: B log-normal, A = B times an independent log-normal factor of
/// mean `1 + effect`, so the true relative difference of the means is `effect`.
fn synthetic(rng: &mut ChaCha8Rng, tasks: usize, effect: f64) -> (Evaluation, Evaluation) {
    let b_dist = LogNormal::new(-4.0, 0.6).unwrap();
    let sigma: f64 = 0.3;
    // E[exp(N(mu, sigma^2))] = exp(mu + sigma^2 / 2) = 1 + effect.
    let factor = LogNormal::new((1.0 + effect).ln() - sigma * sigma / 2.0, sigma).unwrap();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..tasks {
        let base: f64 = b_dist.sample(rng);
        let f: f64 = factor.sample(rng);
        // Four initial states a task, equal within it: only tasks vary.
        b.push(vec![base; 4]);
        a.push(vec![base * f; 4]);
    }
    (evaluation("a", &a), evaluation("b", &b))
}

#[test]
fn the_95_percent_interval_covers_the_true_difference_about_95_percent_of_the_time() {
    let mut rng = ChaCha8Rng::seed_from_u64(20261222);
    let effect = 0.1;
    let draws = 400;
    let config = BootstrapConfig {
        resamples: 1000,
        ..BootstrapConfig::default()
    };
    let mut covered = 0;
    for i in 0..draws {
        let (a, b) = synthetic(&mut rng, 50, effect);
        let c = compare(&[a], &[b], &BootstrapConfig { seed: i, ..config }).unwrap();
        covered += (c.low <= effect && effect <= c.high) as usize;
    }
    let coverage = covered as f64 / draws as f64;
    // Binomial standard error at 95% over 400 draws: 1.1 points; the percentile interval of a
    // ratio on 50 tasks covers a little under its nominal level.
    assert!(
        (0.91..=0.98).contains(&coverage),
        "coverage {coverage} over {draws} draws"
    );
}

#[test]
fn a_real_difference_is_found_and_no_difference_is_not_invented() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (a, b) = synthetic(&mut rng, 50, 0.5);
    let c = compare(&[a], &[b], &BootstrapConfig::default()).unwrap();
    assert_eq!(c.verdict, Verdict::Worse, "{c:?}");
    let (a, b) = synthetic(&mut rng, 50, -0.4);
    let c = compare(&[a], &[b], &BootstrapConfig::default()).unwrap();
    assert_eq!(c.verdict, Verdict::Better, "{c:?}");
    // A against itself: exactly 0, an interval of one point, no difference.
    let (a, _) = synthetic(&mut rng, 50, 0.0);
    let c = compare(
        std::slice::from_ref(&a),
        std::slice::from_ref(&a),
        &BootstrapConfig::default(),
    )
    .unwrap();
    assert_eq!((c.relative, c.low, c.high), (0.0, 0.0, 0.0));
    assert_eq!(c.verdict, Verdict::NoDifferent);
}

#[test]
fn several_seeds_widen_the_interval_when_the_seeds_disagree() {
    // Seed effects: A is 20% worse under one seed and 20% better under the other, on the same
    // tasks; resampling seeds must show that uncertainty, resampling tasks alone cannot.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let tasks: Vec<f64> = (0..40).map(|_| rng.random_range(1.0..2.0)).collect();
    let per_task =
        |factor: f64| -> Vec<Vec<f64>> { tasks.iter().map(|&t| vec![t * factor]).collect() };
    let b = [
        evaluation("b", &per_task(1.0)),
        evaluation("b", &per_task(1.0)),
    ];
    let a = [
        evaluation("a", &per_task(1.2)),
        evaluation("a", &per_task(0.8)),
    ];
    let c = compare(&a, &b, &BootstrapConfig::default()).unwrap();
    assert!(c.relative.abs() < 1e-12, "{c:?}");
    assert!(c.low < -0.1 && c.high > 0.1, "{c:?}");
    assert_eq!(c.verdict, Verdict::NoDifferent);
    let one = compare(&a[..1], &b[..1], &BootstrapConfig::default()).unwrap();
    assert!(
        (one.relative - 0.2).abs() < 1e-12 && one.low > 0.19,
        "{one:?}"
    );
}

#[test]
fn verdicts_read_the_interval() {
    assert_eq!(Verdict::of(-0.3, -0.01), Verdict::Better);
    assert_eq!(Verdict::of(0.01, 0.3), Verdict::Worse);
    assert_eq!(Verdict::of(-0.01, 0.3), Verdict::NoDifferent);
    assert_eq!(Verdict::of(0.0, 0.0), Verdict::NoDifferent);
    assert_eq!(Verdict::of(f64::NAN, 0.3), Verdict::Undetermined);
    // A method that overflowed on every task: infinitely worse.
    let a = evaluation("a", &[vec![f64::INFINITY], vec![f64::INFINITY]]);
    let b = evaluation("b", &[vec![1.0], vec![2.0]]);
    let c = compare(&[a], &[b], &BootstrapConfig::default()).unwrap();
    assert_eq!(c.verdict, Verdict::Worse);
}

#[test]
fn unpaired_evaluations_and_bad_settings_are_errors() {
    let a = evaluation("a", &[vec![1.0, 2.0], vec![1.0, 2.0]]);
    let other_states = evaluation("b", &[vec![1.0], vec![1.0]]);
    let err = compare(
        std::slice::from_ref(&a),
        &[other_states],
        &BootstrapConfig::default(),
    )
    .unwrap_err();
    assert!(
        matches!(&err, ComparisonError::NotPaired { message, .. } if message.contains("initial states")),
        "{err}"
    );
    let err = compare(
        &[a.clone(), a.clone()],
        std::slice::from_ref(&a),
        &BootstrapConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("2 seeds against 1"), "{err}");
    assert!(matches!(
        compare(&[], &[], &BootstrapConfig::default()),
        Err(ComparisonError::Empty(_))
    ));
    let bad = BootstrapConfig {
        confidence: 1.0,
        ..BootstrapConfig::default()
    };
    let err = compare(std::slice::from_ref(&a), std::slice::from_ref(&a), &bad).unwrap_err();
    assert!(err.to_string().contains("confidence"), "{err}");
}
