//! What a batch of rollouts says: LILAD's certificates summed up, and for every model the
//! rollouts that diverged.
//!
//! `lilad predict --x0-file` writes both in its JSON, and a caller that rolls out states in
//! chunks adds each rollout as it comes ([`CertificateSummary::add`],
//! [`DivergenceSummary::add`]), in the order of its initial states: a row is its index there.

use crate::{Certificate, InContextRollout};
use serde::Serialize;

/// Rows a summary lists at most.
const LISTED: usize = 100;

/// What the certificates of a batch say, in the JSON.
#[derive(Serialize, Default)]
pub struct CertificateSummary {
    /// Rollouts whose certificate holds (both checks).
    pub held: usize,
    /// Rollouts where it does not.
    pub failed: usize,
    /// The first of them (up to 100), by row of the initial-states file (0-based).
    pub failed_states: Vec<usize>,
    /// Mean share of attenuated steps.
    pub mean_attenuated_fraction: f64,
    /// Smallest `gamma` of any step.
    pub min_gamma: f64,
    /// Largest `V(x_{k+1}) / V(x_k)` of any step that ends outside the band.
    pub max_ratio: f64,
    /// Steps where the safe fallback `gamma = 0` was taken, in all.
    pub fallback_steps: usize,
    /// Steps that end in the band `{V <= band}`, in all.
    pub band_steps: usize,
    /// The band `B` of the guarantee `V(x_{k+1}) <= max(beta V(x_k), B)`.
    pub band: f64,
    /// The precision of `V` the verdicts rest on (`f64` with `--recheck f64`).
    pub precision: &'static str,
    /// With `--recheck f64`: where the `f64` verdicts differ from the `f32` ones.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recheck: Option<RecheckSummary>,
}

/// Where the certificates on `V` in `f64` say otherwise than on `V` in `f32`.
#[derive(Serialize, Default)]
pub struct RecheckSummary {
    /// Rollouts whose two verdicts differ.
    pub differ: usize,
    /// The first of them (up to 100), by row, with the check that fails.
    pub first: Vec<RecheckDifference>,
}

/// A rollout whose certificate on `V` in `f64` says otherwise than on `V` in `f32`.
#[derive(Serialize)]
pub struct RecheckDifference {
    /// Row of the initial-states file (0-based).
    pub row: usize,
    /// Whether the `f64` certificate holds.
    pub f64_holds: bool,
    /// The first failed check of the certificate that fails.
    pub violation: Option<String>,
}

impl CertificateSummary {
    /// Adds the certificate of the rollout from row `index` (and the `f32` one it re-checked,
    /// beside an `f64` one).
    pub fn add(&mut self, index: usize, c: &Certificate, f32_certificate: Option<&Certificate>) {
        self.band = c.band;
        self.precision = c.precision.name();
        if let Some(f32_certificate) = f32_certificate {
            let recheck = self.recheck.get_or_insert_with(RecheckSummary::default);
            if f32_certificate.holds() != c.holds() {
                recheck.differ += 1;
                let failing = if c.holds() { f32_certificate } else { c };
                if recheck.first.len() < LISTED {
                    recheck.first.push(RecheckDifference {
                        row: index,
                        f64_holds: c.holds(),
                        violation: failing.violation.as_ref().map(ToString::to_string),
                    });
                }
            }
        }
        if c.holds() {
            self.held += 1;
        } else {
            self.failed += 1;
            if self.failed_states.len() < LISTED {
                self.failed_states.push(index);
            }
        }
        let n = (self.held + self.failed) as f64;
        self.mean_attenuated_fraction +=
            (c.attenuated_fraction - self.mean_attenuated_fraction) / n;
        self.min_gamma = if n == 1.0 {
            c.min_gamma
        } else {
            self.min_gamma.min(c.min_gamma)
        };
        self.max_ratio = self.max_ratio.max(c.max_ratio);
        self.fallback_steps += c.fallback_steps;
        self.band_steps += c.band_steps;
    }
}

/// The rollouts that diverged, by the evaluation's definition
/// ([`lilad_dataset::evaluation::diverged`]): a state left the floating-point range, or the
/// last state lies farther from the equilibrium than the first. For a model trained on a
/// shifted pool the distances are to its `x*`, where its equilibrium is.
#[derive(Serialize, Default)]
pub struct DivergenceSummary {
    /// Rollouts that diverged.
    pub diverged: usize,
    /// Rollouts in all.
    pub rollouts: usize,
    /// The first of them (up to 100).
    pub diverged_states: Vec<DivergedState>,
}

/// One rollout that diverged.
#[derive(Serialize)]
pub struct DivergedState {
    /// Its row of the initial-states file (0-based, as its index in `--out`).
    pub row: usize,
    /// The first step whose state is not finite (NaN or infinite in `--out`); `None` where
    /// every state is finite and the rollout ended farther out than it started.
    pub first_non_finite_step: Option<usize>,
}

impl DivergenceSummary {
    /// Adds the rollout from row `index`, `[steps + 1, d]` in the recorded coordinates
    /// (`shift` subtracted to measure from the equilibrium).
    pub fn add(
        &mut self,
        index: usize,
        rollout: &InContextRollout,
        d: usize,
        shift: Option<&[f64]>,
    ) {
        self.rollouts += 1;
        let diverged = match shift {
            Some(shift) => {
                let moved: Vec<f64> = rollout
                    .states
                    .iter()
                    .zip(shift.iter().cycle())
                    .map(|(v, s)| v - s)
                    .collect();
                lilad_dataset::evaluation::diverged(&moved, d)
            }
            None => lilad_dataset::evaluation::diverged(&rollout.states, d),
        };
        if !diverged {
            return;
        }
        self.diverged += 1;
        if self.diverged_states.len() < LISTED {
            let first = rollout.states.iter().position(|v| !v.is_finite());
            self.diverged_states.push(DivergedState {
                row: index,
                first_non_finite_step: first.map(|at| at / d),
            });
        }
    }

    /// `divergence: 3 of 10 rollouts DIVERGED (...)`: the line a report prints.
    pub fn line(&self) -> String {
        let rows: Vec<String> = self
            .diverged_states
            .iter()
            .take(10)
            .map(|s| s.row.to_string())
            .collect();
        let more = if self.diverged > rows.len() {
            ", ..."
        } else {
            ""
        };
        if self.diverged == 0 {
            format!("divergence: none of {} rollouts diverged", self.rollouts)
        } else {
            format!(
                "divergence: {} of {} rollouts DIVERGED (a state not finite, or the last farther \
                 from the equilibrium than the first); rows {}{more} (0-based), listed in the JSON",
                self.diverged,
                self.rollouts,
                rows.join(", ")
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(states: &[f64]) -> InContextRollout {
        InContextRollout {
            states: states.to_vec(),
            certified: None,
        }
    }

    #[test]
    fn divergence_is_the_evaluations_rule_measured_from_the_equilibrium() {
        let mut summary = DivergenceSummary::default();
        // Out of range at step 2; farther out; closer in; closer to x* = (10, 0); farther from
        // x* though closer to the origin.
        summary.add(
            0,
            &rollout(&[1.0, 0.0, 2.0, 0.0, f64::INFINITY, 0.0, f64::NAN, 0.0]),
            2,
            None,
        );
        summary.add(1, &rollout(&[1.0, 0.0, 1.5, 0.0]), 2, None);
        summary.add(2, &rollout(&[1.0, 0.0, 0.5, 0.0]), 2, None);
        summary.add(3, &rollout(&[12.0, 0.0, 10.5, 0.0]), 2, Some(&[10.0, 0.0]));
        summary.add(4, &rollout(&[9.5, 0.0, 7.0, 0.0]), 2, Some(&[10.0, 0.0]));
        assert_eq!((summary.diverged, summary.rollouts), (3, 5));
        let listed: Vec<_> = summary
            .diverged_states
            .iter()
            .map(|s| (s.row, s.first_non_finite_step))
            .collect();
        assert_eq!(listed, [(0, Some(2)), (1, None), (4, None)]);
        assert!(
            summary.line().contains("3 of 5 rollouts DIVERGED"),
            "{}",
            summary.line()
        );
    }
}
