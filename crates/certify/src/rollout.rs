//! Certified and plain rollouts, and the certificate of a rollout.
//!
//! A certified rollout is `x_{k+1} = gamma(x_k) G(x_k | C)`; a plain (ICL) rollout is
//! `x_{k+1} = G(x_k | C)`. Rollouts from many initial states advance together: each step is
//! one batched query of `G` and one batched bisection of `V` against the same encoded context.
//!
//! The [`Certificate`] does not trust the search: it evaluates `V` afresh at every state of
//! the finished trajectory (one batched query) and checks
//! - `V(x_{k+1} | C) <= beta V(x_k | C)` at every step, and
//! - `|x_k|^2 <= beta^k V(x_0 | C) / eps` (the exponential bound that follows from it and
//!   `V >= eps |x|^2`), up to a relative `1e-5` for `f32` rounding of `|x|^2` and `V`.

use serde::Serialize;

use crate::error::CertifyError;
use crate::gamma::{CertifiedModel, EncodedContext, check_states};

/// Relative slack of the exponential-bound check for `f32` rounding.
const BOUND_SLACK: f64 = 1e-5;

/// What a rollout proves about itself.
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
    /// Largest observed `V(x_{k+1}) / V(x_k)` over resolved steps (0 / 0 counts as 0).
    pub max_ratio: f64,
    /// `beta`.
    pub beta: f64,
    /// Whether `V(x_{k+1}) <= beta V(x_k) + resolution` held at every step where `V` is
    /// resolved (at least one of the two values above `resolution`).
    pub decrease_holds: bool,
    /// Whether `|x_k|^2 <= beta^k V(x_0) / eps` held at every step.
    pub exponential_bound_holds: bool,
    /// The absolute `f32` resolution of `V` (see [`CertifiedModel::resolution`]).
    pub resolution: f64,
    /// Steps where both `V(x_k)` and `V(x_{k+1})` are below `resolution`: the state is in
    /// the sublevel set `{V <= resolution}`, where `f32` cannot resolve a decrease.
    pub unresolved_steps: usize,
    /// Steps where `V` is resolved (`steps - unresolved_steps`) and `gamma < 1`: where the
    /// certificate changed `G`'s prediction while `f32` could still tell.
    pub attenuated_resolved_steps: usize,
}

impl Certificate {
    /// Whether the rollout is certified: both checks hold.
    pub fn holds(&self) -> bool {
        self.decrease_holds && self.exponential_bound_holds
    }

    /// Steps where `f32` resolves `V` (the complement of `unresolved_steps`).
    pub fn resolved_steps(&self) -> usize {
        self.steps - self.unresolved_steps
    }
}

/// One certified rollout.
///
/// # Shapes
/// `states`: `[steps + 1, d]`; `gamma`, `attenuated`: `[steps]`; `lyapunov`: `[steps + 1]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CertifiedRollout {
    /// The trajectory, `x_0` first.
    pub states: Vec<f32>,
    /// `gamma(x_k)` of each step.
    pub gamma: Vec<f64>,
    /// Whether step `k` was attenuated.
    pub attenuated: Vec<bool>,
    /// `V(x_k | C)`, evaluated afresh for the certificate.
    pub lyapunov: Vec<f32>,
    /// The certificate.
    pub certificate: Certificate,
}

impl CertifiedModel<'_> {
    /// Certified rollouts of `steps` steps from initial states `[S, d]`, advanced together.
    ///
    /// Each rollout is the same, bit for bit, as that state rolled out alone: every step of a
    /// batch is one query per chunk of [`GAMMA_CHUNK`](crate::GAMMA_CHUNK) states, and each state's result does
    /// not depend on the others in its query.
    pub fn rollout(
        &self,
        context: &EncodedContext,
        initial_states: &[f32],
        steps: usize,
    ) -> Result<Vec<CertifiedRollout>, CertifyError> {
        let d = self.dim();
        let s = check_states("initial states", initial_states, d)?;
        let mut trajectories: Vec<Vec<f32>> =
            initial_states.chunks(d).map(<[f32]>::to_vec).collect();
        let mut gammas = vec![Vec::with_capacity(steps); s];
        let mut attenuated = vec![Vec::with_capacity(steps); s];
        let mut fallbacks = vec![0usize; s];
        let mut current = initial_states.to_vec();
        for _ in 0..steps {
            let batch = self.gamma(context, &current)?;
            for r in 0..s {
                trajectories[r].extend_from_slice(&batch.next_states[r * d..(r + 1) * d]);
                gammas[r].push(batch.gamma[r]);
                attenuated[r].push(batch.gamma[r] < 1.0);
                fallbacks[r] += batch.fallback[r] as usize;
            }
            current = batch.next_states;
        }
        // V afresh at every state of every trajectory, in chunks of queries on the pool.
        let lyapunov = self.lyapunov_values(context, &trajectories.concat())?;
        let per_rollout = steps + 1;
        Ok(trajectories
            .into_iter()
            .zip(gammas)
            .zip(attenuated)
            .zip(fallbacks)
            .zip(lyapunov.chunks(per_rollout))
            .map(
                |((((states, gamma), attenuated), fallback_steps), lyapunov)| {
                    let certificate = self.certificate(&states, lyapunov, &gamma, fallback_steps);
                    CertifiedRollout {
                        states,
                        gamma,
                        attenuated,
                        lyapunov: lyapunov.to_vec(),
                        certificate,
                    }
                },
            )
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

    /// Checks a trajectory `[T + 1, d]` against `V` evaluated afresh.
    pub fn certify_trajectory(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<Certificate, CertifyError> {
        check_states("trajectory", states, self.dim())?;
        let lyapunov = self.lyapunov_values(context, states)?;
        let steps = lyapunov.len().saturating_sub(1);
        Ok(self.certificate(states, &lyapunov, &vec![1.0; steps], 0))
    }

    fn certificate(
        &self,
        states: &[f32],
        lyapunov: &[f32],
        gamma: &[f64],
        fallback_steps: usize,
    ) -> Certificate {
        let d = self.dim();
        let eps = self.lyapunov.warp().eps;
        let steps = gamma.len();
        let mut max_ratio: f64 = 0.0;
        let mut decrease_holds = true;
        let resolution = self.resolution();
        let mut unresolved_steps = 0;
        let mut attenuated_resolved_steps = 0;
        for k in 0..steps {
            let (now, next) = (lyapunov[k] as f64, lyapunov[k + 1] as f64);
            if now <= resolution && next <= resolution {
                // Both values are below what f32 resolves of V: the states lie in the
                // sublevel set {V <= resolution}, a ratio of rounding errors says nothing.
                unresolved_steps += 1;
                decrease_holds &= next.is_finite();
                continue;
            }
            let ratio = if now > 0.0 {
                next / now
            } else if next == 0.0 {
                0.0
            } else {
                f64::INFINITY
            };
            max_ratio = max_ratio.max(ratio);
            attenuated_resolved_steps += (gamma[k] < 1.0) as usize;
            decrease_holds &= next <= self.beta * now + resolution && next.is_finite();
        }
        let v0 = lyapunov[0] as f64;
        let exponential_bound_holds = states.chunks(d).enumerate().all(|(k, x)| {
            let norm2: f64 = x.iter().map(|&v| (v as f64) * (v as f64)).sum();
            norm2 <= self.beta.powi(k as i32) * v0 / eps * (1.0 + BOUND_SLACK)
        });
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
            max_ratio,
            beta: self.beta,
            decrease_holds,
            exponential_bound_holds,
            resolution,
            unresolved_steps,
            attenuated_resolved_steps,
        }
    }

    /// The absolute resolution of `V` in `f32`: the warp subtracts `c tanh(Vraw(0))` from
    /// `c tanh(Vraw(x))`, two numbers up to `c` in size, so `V` carries an absolute rounding
    /// error of a few `c * 2^-23`. `8 c eps_f32` bounds it with room for the sums after.
    pub fn resolution(&self) -> f64 {
        8.0 * self.lyapunov.warp().c * f64::from(f32::EPSILON)
    }
}
