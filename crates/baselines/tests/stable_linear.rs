//! Stable-linear least squares against known answers and an independent solver.

use lilad_baselines::{StableLinearConfig, StableLinearError, fit_stable_linear};
use proptest::prelude::*;

/// Deterministic pseudo-random numbers in [-1, 1] (a small LCG; independent of the solver).
fn noise(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn apply(a: &[f64], x: &[f64], d: usize) -> Vec<f64> {
    x.chunks(d)
        .flat_map(|x| (0..d).map(move |i| (0..d).map(|k| a[i * d + k] * x[k]).sum::<f64>()))
        .collect()
}

fn objective(a: &[f64], x: &[f64], y: &[f64], d: usize) -> f64 {
    apply(a, x, d)
        .iter()
        .zip(y)
        .map(|(p, t)| (p - t).powi(2))
        .sum()
}

/// Spectral norm from Gelfand's formula on `B = A^T A`: `lambda_max(B) = lim |B^(2^k)|_F^(2^-k)`,
/// by repeated squaring with normalisation. An upper bound that converges from above (also for
/// repeated singular values, where power iteration crawls); independent of faer's SVD.
fn spectral_norm(a: &[f64], d: usize) -> f64 {
    let mut b: Vec<f64> = (0..d * d)
        .map(|ij| (0..d).map(|m| a[m * d + ij / d] * a[m * d + ij % d]).sum())
        .collect();
    let mut log_lambda = 0.0;
    let mut weight = 1.0;
    for _ in 0..50 {
        let f = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        if f == 0.0 {
            return 0.0;
        }
        log_lambda += weight * f.ln();
        b.iter_mut().for_each(|v| *v /= f);
        b = (0..d * d)
            .map(|ij| (0..d).map(|m| b[ij / d * d + m] * b[m * d + ij % d]).sum())
            .collect();
        weight *= 0.5;
    }
    (0.5 * log_lambda).exp()
}

/// Plain projected gradient with a fixed step, no acceleration and a fixed iteration count,
/// projecting by rescaling through the (power-iteration) spectral norm when d = 1, or by
/// Dykstra-free clipping via the polar decomposition A = Q (A^T A)^{1/2} computed by Newton's
/// iteration when d = 2. Deliberately a different algorithm from the library's.
fn reference_solve(x: &[f64], y: &[f64], d: usize, r: f64) -> Vec<f64> {
    assert!(d <= 2);
    let n = x.len() / d;
    let mut gram = vec![0.0; d * d];
    let mut cross = vec![0.0; d * d];
    for j in 0..n {
        for i in 0..d {
            for k in 0..d {
                gram[i * d + k] += x[j * d + i] * x[j * d + k];
                cross[i * d + k] += y[j * d + i] * x[j * d + k];
            }
        }
    }
    let lipschitz = 2.0 * (gram.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let mut a = vec![0.0; d * d];
    for _ in 0..200_000 {
        let mut next = a.clone();
        for i in 0..d {
            for k in 0..d {
                let g: f64 = 2.0
                    * ((0..d).map(|m| a[i * d + m] * gram[m * d + k]).sum::<f64>()
                        - cross[i * d + k]);
                next[i * d + k] -= g / lipschitz;
            }
        }
        a = clip_2x2(&next, d, r);
    }
    a
}

/// Projection onto `|A|_2 <= r` for d <= 2 through the closed-form eigen-decomposition of the
/// symmetric 2 x 2 matrix `A^T A = V diag(l) V^T`: `P(A) = A V diag(min(1, r / sqrt(l))) V^T`.
fn clip_2x2(a: &[f64], d: usize, r: f64) -> Vec<f64> {
    if d == 1 {
        return vec![a[0].clamp(-r, r)];
    }
    let (p, q, s, t) = (a[0], a[1], a[2], a[3]);
    // A^T A = [[m, b], [b, c]].
    let (m, b, c) = (p * p + s * s, p * q + s * t, q * q + t * t);
    let angle = 0.5 * (2.0 * b).atan2(m - c);
    let (co, si) = (angle.cos(), angle.sin());
    let mut out = vec![0.0; 4];
    // The eigenvectors: columns of the rotation by `angle`.
    for (v0, v1) in [(co, si), (-si, co)] {
        let lambda = m * v0 * v0 + 2.0 * b * v0 * v1 + c * v1 * v1;
        let sigma = lambda.max(0.0).sqrt();
        let w = if sigma > r { r / sigma } else { 1.0 };
        // out += A v (w v^T)
        let av = [p * v0 + q * v1, s * v0 + t * v1];
        for i in 0..2 {
            out[i * 2] += w * av[i] * v0;
            out[i * 2 + 1] += w * av[i] * v1;
        }
    }
    out
}

#[test]
fn recovers_a_known_stable_map_exactly_from_its_own_data() {
    let d = 3;
    let a = [0.5, -0.2, 0.1, 0.3, 0.4, 0.0, -0.1, 0.2, 0.6];
    assert!(spectral_norm(&a, d) < 0.99);
    let x = noise(1, 40 * d);
    let y = apply(&a, &x, d);
    let fit = fit_stable_linear(&x, &y, d, &StableLinearConfig::default()).unwrap();
    assert!(!fit.constrained);
    assert_eq!(fit.rank, 3);
    for (p, q) in fit.matrix.iter().zip(&a) {
        assert!((p - q).abs() < 1e-12, "{p} vs {q}");
    }
    assert!(fit.objective < 1e-20 && fit.converged);
}

#[test]
fn an_unstable_map_is_clipped_to_the_norm_bound_at_the_constrained_optimum() {
    for (d, a) in [
        (1, vec![1.3]),
        (2, vec![1.1, 0.4, -0.3, 0.9]),
        (2, vec![0.2, 1.5, -0.7, 0.1]),
    ] {
        let x = noise(7 + d as u64, 60 * d);
        let y = apply(&a, &x, d);
        let config = StableLinearConfig {
            eta: 0.05,
            ..Default::default()
        };
        let fit = fit_stable_linear(&x, &y, d, &config).unwrap();
        assert!(fit.constrained && fit.converged, "{fit:?}");
        assert!(fit.spectral_norm <= 0.95, "norm {}", fit.spectral_norm);
        assert!((spectral_norm(&fit.matrix, d) - fit.spectral_norm).abs() < 1e-9);
        let reference = reference_solve(&x, &y, d, 0.95);
        let (f_fit, f_ref) = (
            objective(&fit.matrix, &x, &y, d),
            objective(&reference, &x, &y, d),
        );
        assert!(
            f_fit <= f_ref * (1.0 + 1e-9) + 1e-12,
            "library {f_fit} vs reference {f_ref}"
        );
        assert!(
            f_ref - f_fit <= f_ref * 1e-6,
            "the reference solver found {f_ref}, library {f_fit}"
        );
        for (p, q) in fit.matrix.iter().zip(&reference) {
            assert!((p - q).abs() < 1e-4, "{:?} vs {reference:?}", fit.matrix);
        }
        assert!(fit.duality_gap <= 1e-10 * (f_fit.max(y.iter().map(|v| v * v).sum())));
    }
}

#[test]
fn rank_deficient_data_give_the_minimum_norm_answer() {
    // All states on the line x2 = 2 x1: only A (1, 2)^T is determined.
    let d = 2;
    let t = noise(3, 30);
    let x: Vec<f64> = t.iter().flat_map(|&s| [s, 2.0 * s]).collect();
    let a_true = [0.3, 0.1, -0.2, 0.25];
    let y = apply(&a_true, &x, d);
    let fit = fit_stable_linear(&x, &y, d, &StableLinearConfig::default()).unwrap();
    assert_eq!(fit.rank, 1);
    assert!(fit.objective < 1e-20);
    // Minimum norm: each row is a multiple of (1, 2).
    for row in fit.matrix.chunks(2) {
        assert!((row[1] - 2.0 * row[0]).abs() < 1e-12, "{:?}", fit.matrix);
    }
    let image = apply(&fit.matrix, &[1.0, 2.0], d);
    let expected = apply(&a_true, &[1.0, 2.0], d);
    assert!(
        image
            .iter()
            .zip(&expected)
            .all(|(a, b)| (a - b).abs() < 1e-12)
    );
}

#[test]
fn bad_data_are_clear_errors() {
    let c = StableLinearConfig::default();
    assert_eq!(
        fit_stable_linear(&[], &[], 2, &c),
        Err(StableLinearError::Empty)
    );
    assert!(matches!(
        fit_stable_linear(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0], 2, &c),
        Err(StableLinearError::Shape { .. })
    ));
    let err = fit_stable_linear(&[1.0, 2.0], &[f64::NAN, 0.0], 2, &c).unwrap_err();
    assert!(
        matches!(err, StableLinearError::NonFinite { pair: 0, coordinate: 2, value } if value.is_nan())
    );
    assert!(err.to_string().contains("pair 0, coordinate 2"));
    assert_eq!(
        fit_stable_linear(&[0.0, 0.0], &[1.0, 0.0], 2, &c),
        Err(StableLinearError::ZeroStates)
    );
    let bad_eta = StableLinearConfig { eta: 1.0, ..c };
    assert!(
        fit_stable_linear(&[1.0, 0.0], &[1.0, 0.0], 2, &bad_eta)
            .unwrap_err()
            .to_string()
            .contains("[0, 1)")
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn the_fit_is_feasible_and_no_feasible_perturbation_beats_it(seed in any::<u64>(), scale in 0.5f64..3.0) {
        let d = 3;
        let a: Vec<f64> = noise(seed, d * d).iter().map(|v| v * scale).collect();
        let x = noise(seed ^ 1, 25 * d);
        let y: Vec<f64> = apply(&a, &x, d).iter().zip(noise(seed ^ 2, 25 * d)).map(|(v, e)| v + 0.01 * e).collect();
        let fit = fit_stable_linear(&x, &y, d, &StableLinearConfig::default()).unwrap();
        prop_assert!(fit.converged);
        prop_assert!(spectral_norm(&fit.matrix, d) <= 0.99 + 1e-9);
        let f = objective(&fit.matrix, &x, &y, d);
        for k in 0..20u64 {
            let step = noise(seed ^ (100 + k), d * d);
            let candidate: Vec<f64> = fit.matrix.iter().zip(&step).map(|(m, s)| m + 0.01 * s).collect();
            let norm = spectral_norm(&candidate, d);
            let feasible: Vec<f64> = if norm > 0.99 { candidate.iter().map(|v| v * 0.99 / norm).collect() } else { candidate };
            // The certificate: no feasible matrix is better by more than the duality gap.
            prop_assert!(objective(&feasible, &x, &y, d) >= f - fit.duality_gap - 1e-12 * (1.0 + f));
        }
    }
}
