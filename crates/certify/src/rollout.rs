//! Certified and plain rollouts, and the certificate of a rollout.
//!
//! A certified rollout is `x_{k+1} = gamma(x_k) G(x_k | C)`; a plain (ICL) rollout is
//! `x_{k+1} = G(x_k | C)`. Rollouts from many initial states advance together: each step is
//! one batched query of `G`, one of `V` at the predictions and, where a prediction needs
//! attenuating, the batched search for `gamma`, against the same encoded context. `V` at a
//! step's states is the previous step's `V` at its next states, not queried twice.
//!
//! The [`Certificate`] does not trust the search's verdicts: it takes `V` at every state of
//! the finished trajectory and checks the guarantee the search aims at, with `B` the band
//! ([`CertifiedModel::band`]):
//! - every `V(x_k | C)` is finite (a rollout whose `V(x_0)` overflowed proves nothing);
//! - `V(x_{k+1}) <= max(beta V(x_k), B)` at every step: `V(x_{k+1}) / V(x_k) <= beta` at every
//!   step that ends outside the band, so [`Certificate::max_ratio`], taken over those steps,
//!   is at most `beta` exactly when this check holds;
//! - `|x_k|^2 <= max(beta^k V(x_0), B) / eps` at every `k`, up to a relative `1e-5` for the
//!   `f32` rounding of `|x|^2` and of `V`'s floor `eps |x|^2`.
//!
//! The second gives, by induction, `V(x_k) <= max(beta^k V(x_0), B)`: exponential decrease
//! to the band `{V <= B}` and no exit from it; with `V >= eps |x|^2` the third follows, and
//! it is checked on its own. With [`Precision::F64`] the same checks run on `V`
//! re-evaluated in `f64` and the verdict rests on those values.
//!
//! The `f32` values are those the steps computed at exactly these states: `V(x_0)` of the
//! first step, then `V(gamma G(x_k))` of each search. On the flex backend (the default) a
//! state's `V` is the same bit for bit in any batch, so these are `V` evaluated afresh at the
//! states (tested); on any backend they are the values the search's target was met on, and
//! the target's margin covers another evaluation of `V`.
//! [`CertifyConfig::reevaluate`](crate::CertifyConfig::reevaluate) evaluates them afresh
//! instead (one batched query): a check of the bookkeeping between the search and the
//! trajectory, at the cost of one more query of `V` a state.

use serde::Serialize;

use crate::error::CertifyError;
use crate::gamma::{CertifiedModel, EncodedContext, Precision, check_states};

/// Relative slack of the exponential-bound check for `f32` rounding.
const BOUND_SLACK: f64 = 1e-5;

/// What a rollout proves about itself.
///
/// `holds()` is the verdict: every `V(x_k)` finite, `V(x_{k+1}) <= max(beta V(x_k), band)` at
/// every step and `|x_k|^2 <= max(beta^k V(x_0), band) / eps` at every state, on `V` in
/// [`precision`](Self::precision); [`violation`](Self::violation) names the first state where
/// it fails.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Certificate {
    /// Steps in the rollout.
    pub steps: usize,
    /// Share of steps where `gamma < 1`.
    pub attenuated_fraction: f64,
    /// Steps where the safe fallback `gamma = 0` was taken for a non-finite model output.
    pub fallback_steps: usize,
    /// Smallest `gamma`.
    pub min_gamma: f64,
    /// Median `gamma`.
    pub median_gamma: f64,
    /// Largest `V(x_{k+1}) / V(x_k)` over the steps that end outside the band
    /// (`V(x_{k+1}) > band`; infinite where `V(x_k) = 0`), `0` where there are none: at most
    /// `beta` exactly when `decrease_holds` (and every `V` is finite).
    pub max_ratio: f64,
    /// `beta`.
    pub beta: f64,
    /// The band `B`: `V(x_{k+1}) <= max(beta V(x_k), B)` is the decrease checked.
    pub band: f64,
    /// Whether every `V` is finite and `V(x_{k+1}) <= max(beta V(x_k), band)` at every step.
    pub decrease_holds: bool,
    /// Whether every `V` is finite and `|x_k|^2 <= max(beta^k V(x_0), band) / eps` at every
    /// step.
    pub exponential_bound_holds: bool,
    /// The absolute `f32` resolution `r` of `V` (see [`CertifiedModel::resolution`]).
    pub resolution: f64,
    /// Steps that end in the band (`V(x_{k+1}) <= band`), where `V` need not decrease.
    pub band_steps: usize,
    /// Steps that end outside the band and have `gamma < 1`: where the certificate changed
    /// `G`'s prediction to give the decrease.
    pub attenuated_outside_band: usize,
    /// The precision of the `V` values the checks ran on.
    pub precision: Precision,
    /// The first state where a check fails, and which; `None` where the certificate holds.
    pub violation: Option<Violation>,
}

/// Where and why a certificate fails.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Violation {
    /// The state `x_k` at which the check fails (`0` is the initial state).
    pub state: usize,
    /// Which check.
    pub kind: ViolationKind,
}

/// The check a [`Violation`] fails.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "check")]
pub enum ViolationKind {
    /// `V(x_k)` is NaN or infinite.
    NonFiniteLyapunov,
    /// `V(x_k) > max(beta V(x_{k-1}), band)`.
    Increase {
        /// `V(x_k) / V(x_{k-1})`.
        ratio: f64,
    },
    /// `|x_k|^2 > max(beta^k V(x_0), band) / eps`.
    ExponentialBound {
        /// `|x_k|^2`.
        norm2: f64,
        /// `max(beta^k V(x_0), band) / eps`.
        bound: f64,
    },
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let k = self.state;
        match &self.kind {
            ViolationKind::NonFiniteLyapunov => {
                write!(f, "not certified: V is not finite at x_{k}")
            }
            ViolationKind::Increase { ratio } => write!(
                f,
                "not certified: V(x_{k}) / V(x_{}) = {ratio} exceeds beta outside the band",
                k - 1
            ),
            ViolationKind::ExponentialBound { norm2, bound } => write!(
                f,
                "not certified: |x_{k}|^2 = {norm2} exceeds the exponential bound {bound}"
            ),
        }
    }
}

impl Certificate {
    /// Whether the rollout is certified: both checks hold.
    pub fn holds(&self) -> bool {
        self.decrease_holds && self.exponential_bound_holds
    }

    /// Steps that end outside the band (the complement of `band_steps`).
    pub fn outside_band_steps(&self) -> usize {
        self.steps - self.band_steps
    }
}

/// One certified rollout.
///
/// # Shapes
/// `states`: `[steps + 1, d]`; `gamma`, `attenuated`: `[steps]`; `lyapunov` and
/// `lyapunov_f64`: `[steps + 1]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CertifiedRollout {
    /// The trajectory, `x_0` first.
    pub states: Vec<f32>,
    /// `gamma(x_k)` of each step.
    pub gamma: Vec<f64>,
    /// Whether step `k` was attenuated.
    pub attenuated: Vec<bool>,
    /// `V(x_k | C)` in `f32`, the values the `f32` certificate checks.
    pub lyapunov: Vec<f32>,
    /// `V(x_k | C)` re-evaluated in `f64` ([`Precision::F64`]).
    pub lyapunov_f64: Option<Vec<f64>>,
    /// The certificate: on `lyapunov_f64` where there is one, else on `lyapunov`.
    pub certificate: Certificate,
    /// The certificate on the `f32` values, beside an `f64` one.
    pub f32_certificate: Option<Certificate>,
}

/// Whether `steps` steps of `states` rollouts of dimension `d` fit in memory's address space:
/// `states * (steps + 1) * d` values, counted without overflow.
pub(crate) fn check_horizon(states: usize, steps: usize, d: usize) -> Result<(), CertifyError> {
    steps
        .checked_add(1)
        .and_then(|n| n.checked_mul(d))
        .and_then(|n| n.checked_mul(states.max(1)))
        .and_then(|n| n.checked_mul(std::mem::size_of::<f64>()))
        .filter(|&bytes| bytes <= isize::MAX as usize)
        .map(drop)
        .ok_or_else(|| {
            CertifyError::Config(format!(
                "{steps} steps of {states} rollouts of {d}-dimensional states do not fit in memory"
            ))
        })
}

impl CertifiedModel<'_> {
    /// Certified rollouts of `steps` steps from initial states `[S, d]`, advanced together.
    ///
    /// Each rollout is the same, bit for bit, as that state rolled out alone: every step of a
    /// batch is one query per chunk of at most [`GAMMA_CHUNK`](crate::GAMMA_CHUNK) states, and
    /// each state's result does not depend on the others in its query.
    pub fn rollout(
        &self,
        context: &EncodedContext,
        initial_states: &[f32],
        steps: usize,
    ) -> Result<Vec<CertifiedRollout>, CertifyError> {
        let d = self.dim();
        let s = check_states("initial states", initial_states, d)?;
        check_horizon(s, steps, d)?;
        let mut trajectories: Vec<Vec<f32>> =
            initial_states.chunks(d).map(<[f32]>::to_vec).collect();
        let mut gammas = vec![Vec::with_capacity(steps); s];
        let mut attenuated = vec![Vec::with_capacity(steps); s];
        let mut fallbacks = vec![0usize; s];
        // `V` at each state of each trajectory, as the steps evaluated it.
        let mut searched = vec![Vec::with_capacity(steps + 1); s];
        let mut current = initial_states.to_vec();
        // `V` at the current states, as the last step's search evaluated it.
        let mut v_current: Option<Vec<f32>> = None;
        for _ in 0..steps {
            let batch = self.gamma_given(context, &current, v_current.as_deref())?;
            for r in 0..s {
                trajectories[r].extend_from_slice(&batch.next_states[r * d..(r + 1) * d]);
                gammas[r].push(batch.gamma[r]);
                attenuated[r].push(batch.gamma[r] < 1.0);
                fallbacks[r] += batch.fallback[r] as usize;
                if searched[r].is_empty() {
                    searched[r].push(batch.v_state[r]);
                }
                searched[r].push(batch.v_next[r]);
            }
            current = batch.next_states;
            v_current = Some(batch.v_next);
        }
        let all_states = trajectories.concat();
        let lyapunov = if self.config.reevaluate || steps == 0 {
            // V afresh at every state of every trajectory, in chunks of queries on the pool.
            self.lyapunov_values(context, &all_states)?
        } else {
            searched.concat()
        };
        let lyapunov_f64 = self.lyapunov_values_f64(context, &all_states)?;
        let per_rollout = steps + 1;
        Ok(trajectories
            .into_iter()
            .zip(gammas)
            .zip(attenuated)
            .enumerate()
            .map(|(r, ((states, gamma), attenuated))| {
                let rows = r * per_rollout..(r + 1) * per_rollout;
                let lyapunov = lyapunov[rows.clone()].to_vec();
                let wide: Vec<f64> = lyapunov.iter().map(|&v| f64::from(v)).collect();
                let f32_certificate =
                    self.certificate(&states, &wide, &gamma, fallbacks[r], Precision::F32);
                let lyapunov_f64 = lyapunov_f64.as_ref().map(|v| v[rows].to_vec());
                let (certificate, f32_certificate) = match &lyapunov_f64 {
                    Some(v) => (
                        self.certificate(&states, v, &gamma, fallbacks[r], Precision::F64),
                        Some(f32_certificate),
                    ),
                    None => (f32_certificate, None),
                };
                CertifiedRollout {
                    states,
                    gamma,
                    attenuated,
                    lyapunov,
                    lyapunov_f64,
                    certificate,
                    f32_certificate,
                }
            })
            .collect())
    }

    /// [`rollout`](Self::rollout) for any number of initial states `[S, d]`, `chunk` states at
    /// a time: each chunk's rollouts are handed to `sink` with the index of the chunk's first
    /// state, in order, before the next chunk starts, so memory holds one chunk's rollouts
    /// whatever `S` is. The rollouts are those of [`rollout`](Self::rollout), bit for bit, for
    /// any `chunk`. An error of `sink` stops the rollouts and is returned.
    ///
    /// ```
    /// use lilad_certify::{CertifiedModel, CertifyConfig, CertifyError};
    /// use lilad_icl_transformer::InContextTransformerConfig;
    /// use lilad_lyapunov::LyapunovConfig;
    /// use lilad_tensor::BackendKind;
    ///
    /// let device = BackendKind::default().device();
    /// let sizes = |output_dim| {
    ///     InContextTransformerConfig::new(2, output_dim)
    ///         .with_d_model(16)
    ///         .with_n_layer(1)
    ///         .with_n_head(2)
    ///         .with_max_context(8)
    /// };
    /// let g = sizes(2).init_seeded(1, &device);
    /// let v = LyapunovConfig::new(sizes(1)).init_seeded(1, &device);
    /// let certified = CertifiedModel::new(&g, &v, 0.9, CertifyConfig::default()).unwrap();
    /// let context = certified
    ///     .encode(&[1.0, 0.0, 0.0, 1.0], &[0.9, 0.0, 0.0, 0.9])
    ///     .unwrap();
    /// // Five initial states, two at a time: chunks of 2, 2 and 1 rollouts.
    /// let x0 = [0.5, -0.5, 2.0, 1.0, -1.0, 0.0, 0.1, 0.1, 3.0, -2.0];
    /// let mut held = Vec::new();
    /// certified.rollout_chunks(&context, &x0, 10, 2, |first, rollouts| {
    ///     assert_eq!(first, held.len());
    ///     held.extend(rollouts.iter().map(|r| r.certificate.holds()));
    ///     Ok::<(), CertifyError>(())
    /// })?;
    /// assert_eq!(held, [true; 5]);
    /// # Ok::<(), CertifyError>(())
    /// ```
    pub fn rollout_chunks<E: From<CertifyError>>(
        &self,
        context: &EncodedContext,
        initial_states: &[f32],
        steps: usize,
        chunk: usize,
        mut sink: impl FnMut(usize, Vec<CertifiedRollout>) -> Result<(), E>,
    ) -> Result<(), E> {
        let d = self.dim();
        check_states("initial states", initial_states, d)?;
        if chunk == 0 {
            return Err(CertifyError::Config("a chunk needs at least one state".into()).into());
        }
        for (k, states) in initial_states.chunks(chunk * d).enumerate() {
            sink(k * chunk, self.rollout(context, states, steps)?)?;
        }
        Ok(())
    }

    /// Plain rollouts `x_{k+1} = G(x_k | C)` from initial states `[S, d]`: `[S, steps + 1, d]`.
    /// They may leave every bound (that is what the certificate is for); once a state is not
    /// finite it stays so.
    pub fn plain_rollout(
        &self,
        context: &EncodedContext,
        initial_states: &[f32],
        steps: usize,
    ) -> Result<Vec<f32>, CertifyError> {
        let d = self.dim();
        let s = check_states("initial states", initial_states, d)?;
        check_horizon(s, steps, d)?;
        let mut out = vec![0f32; s * (steps + 1) * d];
        let len = (steps + 1) * d;
        for (r, x0) in initial_states.chunks(d).enumerate() {
            out[r * len..r * len + d].copy_from_slice(x0);
        }
        let mut current = initial_states.to_vec();
        for k in 1..=steps {
            // Non-finite states are carried as NaN: G is only asked about finite ones.
            let finite: Vec<usize> = (0..s)
                .filter(|&r| current[r * d..(r + 1) * d].iter().all(|v| v.is_finite()))
                .collect();
            let queries: Vec<f32> = finite
                .iter()
                .flat_map(|&r| current[r * d..(r + 1) * d].to_vec())
                .collect();
            let predicted = self.predict(context, &queries)?;
            let mut next = vec![f32::NAN; s * d];
            for (j, &r) in finite.iter().enumerate() {
                next[r * d..(r + 1) * d].copy_from_slice(&predicted[j * d..(j + 1) * d]);
            }
            for r in 0..s {
                out[r * len + k * d..r * len + (k + 1) * d]
                    .copy_from_slice(&next[r * d..(r + 1) * d]);
            }
            current = next;
        }
        Ok(out)
    }

    /// Checks a trajectory `[T + 1, d]` (`T >= 0`) against `V` evaluated afresh, in `f64`
    /// with [`Precision::F64`].
    pub fn certify_trajectory(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<Certificate, CertifyError> {
        if check_states("trajectory", states, self.dim())? == 0 {
            return Err(CertifyError::Shape {
                what: "trajectory (it needs at least its initial state)",
                len: 0,
                dim: self.dim(),
            });
        }
        let steps = states.len() / self.dim() - 1;
        let gamma = vec![1.0; steps];
        Ok(match self.lyapunov_values_f64(context, states)? {
            Some(v) => self.certificate(states, &v, &gamma, 0, Precision::F64),
            None => {
                let v: Vec<f64> = self
                    .lyapunov_values(context, states)?
                    .into_iter()
                    .map(f64::from)
                    .collect();
                self.certificate(states, &v, &gamma, 0, Precision::F32)
            }
        })
    }

    /// The certificate of `states` `[steps + 1, d]` on `lyapunov` `[steps + 1]` (`V` in
    /// `precision`), `gamma` `[steps]`.
    fn certificate(
        &self,
        states: &[f32],
        lyapunov: &[f64],
        gamma: &[f64],
        fallback_steps: usize,
        precision: Precision,
    ) -> Certificate {
        let steps = gamma.len();
        debug_assert_eq!(lyapunov.len(), steps + 1);
        let checks = self.checks(states, lyapunov, gamma);
        let mut sorted = gamma.to_vec();
        sorted.sort_by(f64::total_cmp);
        Certificate {
            steps,
            attenuated_fraction: if steps == 0 {
                0.0
            } else {
                gamma.iter().filter(|&&g| g < 1.0).count() as f64 / steps as f64
            },
            fallback_steps,
            min_gamma: sorted.first().copied().unwrap_or(1.0),
            median_gamma: if steps == 0 { 1.0 } else { sorted[steps / 2] },
            max_ratio: checks.max_ratio,
            beta: self.beta,
            band: self.band(),
            decrease_holds: checks.finite && checks.max_ratio <= self.beta,
            exponential_bound_holds: checks.finite && checks.bound_holds,
            resolution: self.resolution(),
            band_steps: checks.band_steps,
            attenuated_outside_band: checks.attenuated_outside_band,
            precision,
            violation: checks.violation,
        }
    }

    /// The certificate's checks over a trajectory, in one pass.
    fn checks(&self, states: &[f32], lyapunov: &[f64], gamma: &[f64]) -> Checks {
        let (d, eps, band) = (self.dim(), self.lyapunov.warp().eps, self.band());
        let mut checks = Checks {
            finite: true,
            max_ratio: 0.0,
            bound_holds: true,
            band_steps: 0,
            attenuated_outside_band: 0,
            violation: None,
        };
        let v0 = lyapunov[0];
        for (k, (x, &v)) in states.chunks(d).zip(lyapunov).enumerate() {
            if !v.is_finite() {
                checks.finite = false;
                checks.fail(k, ViolationKind::NonFiniteLyapunov);
                continue;
            }
            if k > 0 && v > band {
                let now = lyapunov[k - 1];
                let ratio = if now > 0.0 { v / now } else { f64::INFINITY };
                checks.max_ratio = checks.max_ratio.max(ratio);
                checks.attenuated_outside_band += usize::from(gamma[k - 1] < 1.0);
                if ratio.is_nan() || ratio > self.beta {
                    checks.fail(k, ViolationKind::Increase { ratio });
                }
            } else if k > 0 {
                checks.band_steps += 1;
            }
            let norm2: f64 = x.iter().map(|&c| f64::from(c) * f64::from(c)).sum();
            let bound = (self.beta.powf(k as f64) * v0).max(band) / eps;
            if norm2.is_nan() || norm2 > bound * (1.0 + BOUND_SLACK) {
                checks.bound_holds = false;
                checks.fail(k, ViolationKind::ExponentialBound { norm2, bound });
            }
        }
        checks
    }
}

/// What [`CertifiedModel::checks`] finds.
struct Checks {
    finite: bool,
    max_ratio: f64,
    bound_holds: bool,
    band_steps: usize,
    attenuated_outside_band: usize,
    violation: Option<Violation>,
}

impl Checks {
    /// Records a failed check at state `state`, keeping the first.
    fn fail(&mut self, state: usize, kind: ViolationKind) {
        self.violation.get_or_insert(Violation { state, kind });
    }
}
