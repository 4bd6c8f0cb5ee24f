//! Fits the stable-linear baseline to state/next-state pairs of linear systems and prints the
//! spectral norm `|A|_2` of the fit.
//!
//! ```text
//! cargo run -p lilad-baselines --example stable_linear
//! ```
//!
//! Two systems `x_{k+1} = A x_k`: a contraction (`|A|_2 < 1 - eta`), which least squares
//! recovers exactly, and a stable but non-normal map (spectral radius 0.9, `|A|_2 > 1`), which
//! the constraint `|A|_2 <= 1 - eta` keeps out of reach; there the fit is the best map within
//! the bound, with a duality gap certifying that no feasible map fits better.

use lilad_baselines::{StableLinearConfig, fit_stable_linear};

const D: usize = 2;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let config = StableLinearConfig::default();
    let systems: [(&str, [f64; D * D]); 2] = [
        ("contraction", [0.8, 0.1, -0.1, 0.7]),
        ("non-normal", [0.9, 0.5, 0.0, 0.8]),
    ];
    for (name, a) in systems {
        let (states, next_states) = pairs(&a, 200);
        let fit = fit_stable_linear(&states, &next_states, D, &config)?;
        println!("{name}: A = {a:?}, |A|_2 = {:.4}", spectral_norm(&a));
        println!(
            "  fit: {:.4?}, |A_fit|_2 = {:.4} (bound {:.2}), constrained {}, \
             objective {:.3e}, duality gap {:.1e}, {} iterations, converged {}",
            fit.matrix,
            fit.spectral_norm,
            fit.norm_bound,
            fit.constrained,
            fit.objective,
            fit.duality_gap,
            fit.iterations,
            fit.converged
        );
        let x = [1.0, -0.5];
        println!(
            "  A x = {:.4?}, A_fit x = {:.4?} for x = {x:?}",
            apply(&a, &x),
            fit.apply(&x)
        );
    }
    Ok(())
}

/// `n` pairs `(x, A x)` from states spread over `[-1, 1]^2` (a small LCG), `[n, 2]` each.
fn pairs(a: &[f64; D * D], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut seed: u64 = 12345;
    let mut uniform = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let states: Vec<f64> = (0..n * D).map(|_| uniform()).collect();
    let next_states = states.chunks(D).flat_map(|x| apply(a, x)).collect();
    (states, next_states)
}

fn apply(a: &[f64], x: &[f64]) -> Vec<f64> {
    (0..D)
        .map(|i| (0..D).map(|k| a[i * D + k] * x[k]).sum())
        .collect()
}

/// `|A|_2` of a 2 x 2 matrix: the square root of the largest eigenvalue of `A^T A`.
fn spectral_norm(a: &[f64; D * D]) -> f64 {
    let [p, q, r, s] = *a;
    let (t, u, v) = (p * p + r * r, p * q + r * s, q * q + s * s);
    let largest = 0.5 * (t + v) + (0.25 * (t - v).powi(2) + u * u).sqrt();
    largest.sqrt()
}
