//! Which decrease rate `beta` a pool's data allow.
//!
//! A Lyapunov function with `eps |x|^2 <= V(x)` and `V(f(x)) <= beta V(x)` exists near the
//! origin only if `rho(A)^2 <= beta`, with `A = D f(0)` the linearisation of the discrete map
//! and `rho` its spectral radius (docs/systems.md). For recorded data `A` is unknown; per task,
//! the least-squares fit `x' ~ A x` over the pairs nearest the origin estimates it:
//!
//! ```text
//! A_i = argmin_A sum_{j near 0} |x'_j - A x_j|^2,     r_i = rho(A_i)^2
//! ```
//!
//! and the suggestion is halfway between the slowest task's `r` and 1,
//! `beta = (1 + max_i r_i) / 2`, so that every task decays strictly faster than `beta` demands
//! near the origin, with slack for the fit's error. The share of transitions whose distance to
//! the origin shrinks, `|x'| < |x|`, is reported beside it: where it is low, the system rotates
//! or overshoots, and `V` must be far from `|x|^2`.

use lilad_systems::{fit_linear_map, spectral_radius};
use serde::Serialize;

use crate::TaskPool;

/// The share of a task's pairs, nearest the origin first, that the linear fit uses.
pub const NEAR_ORIGIN_SHARE: f64 = 0.25;

/// What one task's data say about `beta`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskBeta {
    /// The task's name (its directory for a recorded pool, `task <i>` otherwise).
    pub task: String,
    /// Pairs the linear fit used.
    pub pairs_fitted: usize,
    /// Largest `|x|` among them.
    pub fit_radius: f64,
    /// `rho(A)^2` of the fitted map.
    pub rho_squared: f64,
    /// Share of all the task's pairs with `|x'| < |x|`.
    pub shrinking_share: f64,
}

/// The suggestion of [`suggest_beta`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BetaSuggestion {
    /// Every task's figures.
    pub tasks: Vec<TaskBeta>,
    /// The suggested `beta`, `None` when some task does not contract near the origin.
    pub beta: Option<f64>,
    /// Why, in words.
    pub reason: String,
}

/// Fits each task of `pool` near the origin and suggests a `beta`.
pub fn suggest_beta(pool: &TaskPool) -> BetaSuggestion {
    let names = pool.recorded().map(|r| r.task_names.clone());
    let tasks: Vec<TaskBeta> = (0..pool.tasks())
        .map(|i| {
            let name = names
                .as_ref()
                .and_then(|n| n.get(i).cloned())
                .unwrap_or_else(|| format!("task {i}"));
            task_beta(
                name,
                pool.task_states(i),
                pool.task_next_states(i),
                pool.dim(),
            )
        })
        .collect();
    let slowest = tasks
        .iter()
        .max_by(|a, b| a.rho_squared.total_cmp(&b.rho_squared))
        .expect("a pool has tasks");
    let r = slowest.rho_squared;
    let (beta, reason) = if r.is_finite() && r < 1.0 {
        // Rounded up to four decimals, so that the printed value is the one used.
        let beta = (((1.0 + r) / 2.0) * 1e4).ceil() / 1e4;
        let beta = beta.min(0.9999);
        (
            Some(beta),
            format!(
                "the slowest task near the origin, `{}`, has rho(A)^2 = {r:.4} (A fitted on its \
                 {} pairs with |x| <= {:.3}); beta = (1 + {r:.4}) / 2 leaves every task room to \
                 decrease V by the factor beta per step",
                slowest.task, slowest.pairs_fitted, slowest.fit_radius
            ),
        )
    } else {
        (
            None,
            format!(
                "task `{}` does not contract near the origin: its fitted linear map has \
                 rho(A)^2 = {r:.4} >= 1, so no beta < 1 can hold. Check that the data settle \
                 at the origin (pass the equilibrium with --shift when building the pool) and \
                 that the system is stable; a longer sampling interval makes rho(A)^2 smaller",
                slowest.task
            ),
        )
    };
    BetaSuggestion {
        tasks,
        beta,
        reason,
    }
}

/// The figures of one task's pairs `[n, d]`.
fn task_beta(task: String, states: &[f32], next_states: &[f32], d: usize) -> TaskBeta {
    let n = states.len() / d;
    // Each pair's |x| and |x'| once: the sort below compares them O(n log n) times.
    let norms = |values: &[f32]| -> Vec<f64> {
        values
            .chunks(d)
            .map(|v| v.iter().map(|&a| f64::from(a).powi(2)).sum::<f64>().sqrt())
            .collect()
    };
    let (state_norms, next_norms) = (norms(states), norms(next_states));
    let shrinking = (0..n).filter(|&j| next_norms[j] < state_norms[j]).count();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| state_norms[a].total_cmp(&state_norms[b]));
    // A quarter of the pairs, but enough to determine A well (several pairs per unknown row).
    let fitted = ((n as f64 * NEAR_ORIGIN_SHARE).ceil() as usize)
        .max(4 * d + 4)
        .min(n);
    let (mut x, mut y) = (
        Vec::with_capacity(fitted * d),
        Vec::with_capacity(fitted * d),
    );
    for &j in &order[..fitted] {
        x.extend(states[j * d..(j + 1) * d].iter().map(|&v| f64::from(v)));
        y.extend(
            next_states[j * d..(j + 1) * d]
                .iter()
                .map(|&v| f64::from(v)),
        );
    }
    let a = fit_linear_map(&x, &y, d);
    let rho = spectral_radius(&a, d);
    TaskBeta {
        task,
        pairs_fitted: fitted,
        fit_radius: order[..fitted].last().map_or(0.0, |&j| state_norms[j]),
        rho_squared: rho * rho,
        shrinking_share: shrinking as f64 / n.max(1) as f64,
    }
}
