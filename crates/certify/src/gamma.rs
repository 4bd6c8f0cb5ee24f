//! The attenuator `gamma(x)` for a batch of states.
//!
//! The guarantee a step must give is `V(x_{k+1} | C) <= max(beta V(x_k | C), B)`: a decrease
//! by `beta` outside the band `{V <= B}`, and no exit from it
//! ([`CertifiedModel::band`], `B = 4 r` with `r` the `f32` resolution of `V`,
//! [`CertifiedModel::resolution`]). The search aims inside it, at
//! ```text
//! t(x) = max(beta (1 - margin) V(x | C), B) - 2 r,      H(g) = V(g G(x | C) | C) - t(x)
//! ```
//! - `H(1) < 0`: no attenuation, `gamma = 1`.
//! - otherwise `H(0) = V(0 | C) - t(x) <= -(B - 2 r) < 0` (`V(0 | C) = 0` exactly), so `H`
//!   changes sign on `[0, 1]` (the paper's intermediate-value argument) and the search keeps
//!   `H(lo) < 0 <= H(hi)` until `hi - lo <= tolerance` or `-H(lo) <= tolerance t(x)`,
//!   returning `lo`: the certified step satisfies `V(x_{k+1}) < t(x_k)` strictly, evaluated.
//! - A non-finite `G(x)` or `V` (a state so large that `f32` overflows): the safe step to the
//!   origin, `gamma = 0` and the next state exactly `0` whatever `G(x)` is, reported in
//!   [`GammaBatch::fallback`].
//!
//! Why `t` sits below the guarantee: the relative `margin` (default `1e-4`) absorbs errors
//! relative to `V`, and the absolute `2 r` an error of up to `r` in each of the two values
//! (`(1 + beta) r <= 2 r`), so the guarantee still holds for any evaluation of `V` within
//! `r + (margin / 2) V` of this one (docs/certify.md has the arithmetic): another batch,
//! another backend, or the `f64` re-check ([`Precision::F64`]). `B - 2 r = 2 r > 0` keeps `t` positive, which the bisection needs at
//! states where `V` is `0` or tiny.
//!
//! # The search
//!
//! Each point the search evaluates narrows the bracket by the sign of `H` there, so whatever
//! point is chosen, `H(lo) < 0 <= H(hi)` holds with `V(lo G(x))` evaluated: the choice of
//! points decides only the cost. The points are those of the ITP method (interpolate,
//! truncate, project; Oliveira and Takahashi, ACM TOMS 47(1), 2021): the regula falsi
//! estimate of the root, moved towards the midpoint and projected into a shrinking interval
//! about it. On a smooth `H` that converges superlinearly, and it never takes more than one
//! evaluation beyond bisection's `ceil(log2(1 / tolerance))`, whatever `H` is. A state leaves
//! the search as soon as its bracket is within the tolerance, or `V(lo G(x))` is within the
//! tolerance of the target relative to it: where `V(g G(x)) / g` does not decrease in `g` (`V`
//! convex along the ray, `V(0) = 0`), `V(lo G(x)) <= (lo / root) t` puts `lo` within the
//! tolerance of the root too, and the last evaluations, in which the rounding of `V` starts to
//! decide the sign of `H`, are saved.
//!
//! Every state of a batch is searched together on one encoded context: each round is one
//! batched query of `V` against the cached context, of the states not yet done (no per-state
//! loop over the model, no re-encoding of the prompt).
//!
//! A batch is cut into chunks of at most [`GAMMA_CHUNK`] states, and into one chunk a thread
//! of the rayon pool where that leaves at least 64 states each, certified in parallel: the CPU
//! backends run an element-wise kernel on one thread per graph, so one batched query leaves
//! the other cores idle between matrix products. A state's results do not depend on the chunk
//! it is in, so neither the chunks nor the number of threads change any value.
//!
//! # The largest root
//!
//! The paper asks for the largest `gamma` in `[0, 1)` with `H(gamma) = 0`; bisection from
//! `[0, 1]` finds *a* root. [`GammaMode::LargestRoot`] first evaluates `H` on the grid
//! `1 - k / K`, `k = 1..K-1`, takes the bracket below the largest grid point where `H < 0`,
//! and bisects there; it also runs plain bisection and keeps the larger `gamma`, so it is
//! never below it. Cost: `K - 1` extra evaluations per state and a second search, at most
//! `K - 1 + 2 (ceil(log2(1 / tolerance)) + 1)` evaluations. Between
//! grid points it can still miss a narrower interval where `H < 0`; no finite search can
//! rule that out for a general `V`.

use lilad_icl_transformer::{ContextCache, InContextTransformer};
use lilad_lyapunov::{LyapunovContext, LyapunovModel};
use lilad_tensor::{
    BackendKind, DType, Device, Tensor, TensorData, tensor_from_f32, tensor_to_vec,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::CertifyError;

/// The most states one batched query takes ([`CertifiedModel::gamma`], `predict`,
/// `lyapunov_values`); larger batches are cut into chunks of at most this many, run in
/// parallel.
pub const GAMMA_CHUNK: usize = 1024;

/// The fewest states a chunk is cut to so that every thread of the pool has one.
const MIN_CHUNK: usize = 64;

/// States per chunk of a batch of `n`: as many as spread the batch over the pool's threads,
/// within `[MIN_CHUNK, GAMMA_CHUNK]`. A state's results do not depend on the chunk it is in
/// (see [`batched_queries`]), so this choice, the only one here that depends on the number of
/// threads, changes no value.
fn chunk_states(n: usize) -> usize {
    n.div_ceil(rayon::current_num_threads().max(1))
        .clamp(MIN_CHUNK, GAMMA_CHUNK)
}

/// How `gamma` is searched for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum GammaMode {
    /// The search on `[0, 1]` (the ITP method; see the module docs: every step keeps the
    /// bracket, as bisection's do).
    Bisection,
    /// Coarse scan from 1 downward over `grid` points, then the search in the top bracket
    /// (and never below the search on `[0, 1]`).
    LargestRoot {
        /// Number of grid intervals `K` (at least 2).
        grid: usize,
    },
}

/// `bisection`, or `largest-root` with an optional grid size (`largest-root:16`, 16 by
/// default): the spelling of the command line and of the Python package.
impl std::str::FromStr for GammaMode {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let usage = "expected `bisection` or `largest-root[:K]` with K >= 2 grid intervals";
        match text.split_once(':') {
            None if text == "bisection" => Ok(GammaMode::Bisection),
            None if text == "largest-root" => Ok(GammaMode::LargestRoot { grid: 16 }),
            Some(("largest-root", grid)) => match grid.parse::<usize>() {
                Ok(grid) if grid >= 2 => Ok(GammaMode::LargestRoot { grid }),
                _ => Err(format!(
                    "`{text}`: the grid `{grid}` is not a whole number >= 2; {usage}"
                )),
            },
            _ => Err(format!("`{text}`: {usage}")),
        }
    }
}

/// The precision of the `V` a certificate's verdict rests on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// `V` as the models run, in `f32` on their backend.
    #[default]
    F32,
    /// `V` re-evaluated in `f64` on the CPU from the same weights, at every state of every
    /// certified rollout.
    F64,
}

/// `f32` or `f64`.
impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "f32" => Ok(Precision::F32),
            "f64" => Ok(Precision::F64),
            _ => Err(format!("`{text}`: expected `f32` or `f64`")),
        }
    }
}

impl Precision {
    /// `f32` or `f64`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F64 => "f64",
        }
    }
}

/// Settings of the attenuator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CertifyConfig {
    /// Width of the final bracket `hi - lo`; the search also stops once `V(lo G(x))` is within
    /// this of its target, relative to the target.
    pub tolerance: f64,
    /// Cap on the search's evaluations of `V` a state (bisection needs
    /// `ceil(log2(1 / tolerance))`, the search at most one more).
    pub max_iterations: usize,
    /// Relative safety margin: the target is `beta (1 - margin) V(x)`.
    pub margin: f64,
    /// Search mode.
    pub mode: GammaMode,
    /// The precision of `V` the rollouts' certificates rest on: with [`Precision::F64`] every
    /// state of a certified rollout is re-evaluated in `f64` and the certificate is checked
    /// on those values (the `f32` one is kept beside it).
    #[serde(default)]
    pub recheck: Precision,
    /// Whether a rollout's `f32` certificate re-evaluates `V` at every state, in one batched
    /// query, instead of checking the values the steps computed there. On the flex backend
    /// (the default) the two are the same bits (a state's `V` does not depend on its batch;
    /// tested), so this checks the bookkeeping between the search and the trajectory, at the
    /// cost of one more query of `V` a state.
    #[serde(default)]
    pub reevaluate: bool,
}

impl Default for CertifyConfig {
    fn default() -> Self {
        Self {
            tolerance: 1e-5,
            max_iterations: 40,
            margin: 1e-4,
            mode: GammaMode::Bisection,
            recheck: Precision::F32,
            reevaluate: false,
        }
    }
}

impl CertifyConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), CertifyError> {
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Err(CertifyError::Config(format!(
                "tolerance must lie in (0, 1), got {}",
                self.tolerance
            )));
        }
        if self.max_iterations == 0 {
            return Err(CertifyError::Config(
                "max_iterations must be at least 1".into(),
            ));
        }
        if !(0.0..0.5).contains(&self.margin) {
            return Err(CertifyError::Config(format!(
                "margin must lie in [0, 0.5), got {}",
                self.margin
            )));
        }
        if let GammaMode::LargestRoot { grid } = self.mode
            && grid < 2
        {
            return Err(CertifyError::Config(format!(
                "the largest-root grid needs at least 2 intervals, got {grid}"
            )));
        }
        Ok(())
    }

    /// The evaluations bisection from `[0, 1]` takes to the tolerance,
    /// `ceil(log2(1 / tolerance))` capped at `max_iterations`: the paper's search, and the
    /// count the search's bound is one beyond.
    pub fn bisection_steps(&self) -> usize {
        self.steps_for(1.0)
    }

    /// Bisection steps a bracket of width `width` needs to reach the tolerance (capped).
    fn steps_for(&self, width: f64) -> usize {
        ((width / self.tolerance).log2().ceil().max(0.0) as usize).min(self.max_iterations)
    }
}

/// A trained `G`, `V` and `beta`: the certified dynamics.
#[derive(Debug)]
pub struct CertifiedModel<'a> {
    /// The dynamics model `G`.
    pub dynamics: &'a InContextTransformer,
    /// The Lyapunov model `V`.
    pub lyapunov: &'a LyapunovModel,
    /// Decrease coefficient.
    pub beta: f64,
    /// Attenuator settings.
    pub config: CertifyConfig,
    /// `V` in `f64` on the CPU, with [`Precision::F64`].
    lyapunov_f64: Option<LyapunovModel>,
}

/// A test-time context encoded once for both models.
#[derive(Debug, Clone)]
pub struct EncodedContext {
    pub(crate) dynamics: ContextCache,
    pub(crate) lyapunov: LyapunovContext,
    /// The context encoded for `V` in `f64`, with [`Precision::F64`].
    pub(crate) lyapunov_f64: Option<LyapunovContext>,
    /// Prefix the queries are conditioned on: all pairs of the context.
    pub prefix: usize,
}

/// `gamma` and what goes with it, for a batch of `n` states.
#[derive(Clone, Debug, PartialEq)]
pub struct GammaBatch {
    /// `gamma(x)`, `[n]`.
    pub gamma: Vec<f64>,
    /// Upper end of the final bracket (`1` where no attenuation was needed).
    pub gamma_upper: Vec<f64>,
    /// Whether attenuation was needed.
    pub attenuated: Vec<bool>,
    /// Whether the safe fallback `gamma = 0` was taken for a non-finite model output.
    pub fallback: Vec<bool>,
    /// Evaluations of `V` the search took (0 where no attenuation was needed).
    pub iterations: Vec<u32>,
    /// `G(x | C)`, `[n, d]`.
    pub prediction: Vec<f32>,
    /// The certified next states `gamma(x) G(x | C)`, `[n, d]`.
    pub next_states: Vec<f32>,
    /// `V(x | C)`, `[n]`.
    pub v_state: Vec<f32>,
    /// `V(gamma G(x | C) | C)` as evaluated during the search, `[n]`.
    pub v_next: Vec<f32>,
}

impl GammaBatch {
    /// The batches one after the other.
    fn concat(parts: Vec<GammaBatch>) -> GammaBatch {
        let mut parts = parts.into_iter();
        let mut out = parts.next().expect("at least one chunk");
        for part in parts {
            out.gamma.extend(part.gamma);
            out.gamma_upper.extend(part.gamma_upper);
            out.attenuated.extend(part.attenuated);
            out.fallback.extend(part.fallback);
            out.iterations.extend(part.iterations);
            out.prediction.extend(part.prediction);
            out.next_states.extend(part.next_states);
            out.v_state.extend(part.v_state);
            out.v_next.extend(part.v_next);
        }
        out
    }
}

impl<'a> CertifiedModel<'a> {
    /// The certified dynamics of `dynamics` under `lyapunov`.
    pub fn new(
        dynamics: &'a InContextTransformer,
        lyapunov: &'a LyapunovModel,
        beta: f64,
        config: CertifyConfig,
    ) -> Result<Self, CertifyError> {
        config.validate()?;
        if !(beta > 0.0 && beta < 1.0) {
            return Err(CertifyError::Config(format!(
                "beta must lie in (0, 1), got {beta}"
            )));
        }
        let (g, v) = (
            dynamics.config().state_dim,
            lyapunov.config().transformer.state_dim,
        );
        if g != v || dynamics.config().output_dim != g {
            return Err(CertifyError::ModelMismatch {
                dynamics: g,
                lyapunov: v,
            });
        }
        let lyapunov_f64 = (config.recheck == Precision::F64)
            .then(|| lyapunov.to_f64(&BackendKind::Ndarray.device()));
        Ok(Self {
            dynamics,
            lyapunov,
            beta,
            config,
            lyapunov_f64,
        })
    }

    /// The absolute resolution `r` of `V` in `f32`: the warp subtracts `c tanh(Vraw(0))` from
    /// `c tanh(Vraw(x))`, two numbers up to `c` in size, so `V` carries an absolute rounding
    /// error of a few `c * 2^-23` whatever its size; `8 c eps_f32` bounds that with room for
    /// the sums after it. The re-check in `f64` ([`Precision::F64`]) measures the real error.
    pub fn resolution(&self) -> f64 {
        8.0 * self.lyapunov.warp().c * f64::from(f32::EPSILON)
    }

    /// The band `B = 4 r` of the guarantee `V(x_{k+1}) <= max(beta V(x_k), B)`: below it
    /// `V` need not decrease, only stay below `B` (see the module docs for why `4 r`).
    pub fn band(&self) -> f64 {
        4.0 * self.resolution()
    }

    /// The search's target `t(x) = max(beta (1 - margin) V(x), B) - 2 r` at a state with
    /// `V(x) = v`: strictly positive, and the certified step has `V(x_{k+1}) < t(x_k)`.
    pub fn target(&self, v: f32) -> f64 {
        let r = self.resolution();
        (self.beta * (1.0 - self.config.margin) * f64::from(v)).max(self.band()) - 2.0 * r
    }

    /// State dimension `d`.
    pub fn dim(&self) -> usize {
        self.dynamics.config().state_dim
    }

    fn device(&self) -> Device {
        self.dynamics.device()
    }

    /// Largest context the two models accept.
    pub fn max_context(&self) -> usize {
        self.dynamics
            .config()
            .max_context
            .min(self.lyapunov.config().transformer.max_context)
    }

    /// Encodes a context of `n` pairs (`[n, d]` each) once for both models.
    pub fn encode(
        &self,
        context_x: &[f32],
        context_y: &[f32],
    ) -> Result<EncodedContext, CertifyError> {
        let d = self.dim();
        let pairs = check_states("context x", context_x, d)?;
        if check_states("context y", context_y, d)? != pairs {
            return Err(CertifyError::Shape {
                what: "context y",
                len: context_y.len(),
                dim: d,
            });
        }
        if pairs == 0 || pairs > self.max_context() {
            return Err(CertifyError::ContextSize {
                pairs,
                max: self.max_context(),
            });
        }
        let device = self.device();
        let x = tensor_from_f32(context_x, [1, pairs, d], &device);
        let y = tensor_from_f32(context_y, [1, pairs, d], &device);
        let lyapunov_f64 = match &self.lyapunov_f64 {
            Some(v) => {
                let device = v.net.device();
                Some(v.encode_context(
                    tensor_f64(context_x, [1, pairs, d], &device),
                    tensor_f64(context_y, [1, pairs, d], &device),
                )?)
            }
            None => None,
        };
        Ok(EncodedContext {
            dynamics: self.dynamics.encode_context(x.clone(), y.clone())?,
            lyapunov: self.lyapunov.encode_context(x, y)?,
            lyapunov_f64,
            prefix: pairs,
        })
    }

    /// `V(x | C)` in `f64` for states `[n, d]` (with [`Precision::F64`]; `None` otherwise),
    /// the `f32` states read exactly, in queries of [`GAMMA_CHUNK`] states.
    pub fn lyapunov_values_f64(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<Option<Vec<f64>>, CertifyError> {
        let (Some(v), Some(encoded)) = (&self.lyapunov_f64, &context.lyapunov_f64) else {
            return Ok(None);
        };
        let (d, device) = (self.dim(), v.net.device());
        let mut out = Vec::with_capacity(states.len() / d.max(1));
        for chunk in states.chunks(GAMMA_CHUNK * d) {
            let rows = chunk.len() / d;
            let x = tensor_f64(chunk, [1, rows, d], &device);
            let values = v.values(encoded, x, context.prefix)?;
            let values = values.into_data().convert::<f64>().try_into_vec::<f64>();
            out.extend(values.expect("a tensor converted to f64 holds f64 values"));
        }
        Ok(Some(out))
    }

    /// `G(x | C)` for states `[n, d]`, in batched queries ([`GAMMA_CHUNK`] states each).
    pub fn predict(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<Vec<f32>, CertifyError> {
        let n = check_states("states", states, self.dim())?;
        if n == 0 {
            return Ok(Vec::new());
        }
        let (d, device) = (self.dim(), self.device());
        batched_queries(states, d, d, |queries, rows| {
            let x = tensor_from_f32(queries, [1, rows, d], &device);
            Ok(tensor_to_vec(self.dynamics.query(
                &context.dynamics,
                x,
                context.prefix,
            )?))
        })
    }

    /// `V(x | C)` for states `[n, d]`, in batched queries ([`GAMMA_CHUNK`] states each).
    pub fn lyapunov_values(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<Vec<f32>, CertifyError> {
        let n = states.len() / self.dim().max(1);
        if n == 0 {
            return Ok(Vec::new());
        }
        let (d, device) = (self.dim(), self.device());
        batched_queries(states, d, 1, |queries, rows| {
            let x: Tensor<3> = tensor_from_f32(queries, [1, rows, d], &device);
            Ok(tensor_to_vec(self.lyapunov.values(
                &context.lyapunov,
                x,
                context.prefix,
            )?))
        })
    }

    /// `V(g_i * p_i)` for a list of (scale, prediction index) pairs, in one batched query.
    fn values_at_scaled(
        &self,
        context: &EncodedContext,
        prediction: &[f32],
        points: &[(f64, usize)],
    ) -> Result<Vec<f32>, CertifyError> {
        let d = self.dim();
        let mut states = Vec::with_capacity(points.len() * d);
        for &(g, i) in points {
            states.extend(prediction[i * d..(i + 1) * d].iter().map(|&p| g as f32 * p));
        }
        self.lyapunov_values(context, &states)
    }

    /// `gamma(x)` for a batch of states `[n, d]` under one encoded context (in chunks of
    /// [`GAMMA_CHUNK`] states, in parallel, beyond that).
    pub fn gamma(
        &self,
        context: &EncodedContext,
        states: &[f32],
    ) -> Result<GammaBatch, CertifyError> {
        self.gamma_given(context, states, None)
    }

    /// [`gamma`](Self::gamma) with `V(x | C)` of the states given where known (`[n]`): a
    /// rollout's previous step evaluated `V` at exactly these `f32` states
    /// ([`GammaBatch::v_next`]), and a state's `V` is the same bit for bit in any batch, so
    /// the step need not query it again.
    pub(crate) fn gamma_given(
        &self,
        context: &EncodedContext,
        states: &[f32],
        v_state: Option<&[f32]>,
    ) -> Result<GammaBatch, CertifyError> {
        let d = self.dim();
        // Also rejects non-finite states.
        let n = check_states("states", states, d)?;
        if let Some(v) = v_state {
            assert_eq!(v.len(), n, "one known V a state");
        }
        let per_chunk = chunk_states(n);
        if n <= per_chunk {
            return self.gamma_chunk(context, states, n, v_state);
        }
        let chunks = states
            .par_chunks(per_chunk * d)
            .enumerate()
            .map(|(k, chunk)| {
                let known = v_state.map(|v| &v[k * per_chunk..(k * per_chunk + chunk.len() / d)]);
                self.gamma_chunk(context, chunk, chunk.len() / d, known)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(GammaBatch::concat(chunks))
    }

    /// [`gamma`](Self::gamma) for `n` checked states in one batched query per step.
    fn gamma_chunk(
        &self,
        context: &EncodedContext,
        states: &[f32],
        n: usize,
        v_state: Option<&[f32]>,
    ) -> Result<GammaBatch, CertifyError> {
        let d = self.dim();
        let prediction = self.predict(context, states)?;
        let v_state = match v_state {
            Some(v) => v.to_vec(),
            None => self.lyapunov_values(context, states)?,
        };
        let v_full = self.lyapunov_values(context, &prediction)?;
        let target: Vec<f64> = v_state.iter().map(|&v| self.target(v)).collect();

        let mut out = GammaBatch {
            gamma: vec![1.0; n],
            gamma_upper: vec![1.0; n],
            attenuated: vec![false; n],
            fallback: vec![false; n],
            iterations: vec![0; n],
            next_states: prediction.clone(),
            prediction,
            v_next: v_full.clone(),
            v_state,
        };
        let mut todo = Vec::new();
        for i in 0..n {
            let finite = out.prediction[i * d..(i + 1) * d]
                .iter()
                .all(|v| v.is_finite())
                && out.v_state[i].is_finite()
                && v_full[i].is_finite();
            if !finite {
                // An overflow: the step to the origin is the only safe one.
                out.fallback[i] = true;
                out.attenuated[i] = true;
                out.gamma[i] = 0.0;
                out.gamma_upper[i] = 0.0;
                out.v_next[i] = 0.0;
            } else if (v_full[i] as f64) >= target[i] {
                out.attenuated[i] = true;
                todo.push(i);
            }
        }
        if !todo.is_empty() {
            // From `[0, 1]`: `V(0 G(x)) = V(0) = 0`, and `V(G(x))` is known.
            let whole: Vec<Bracket> = todo
                .iter()
                .map(|&i| Bracket {
                    lo: 0.0,
                    hi: 1.0,
                    v_lo: 0.0,
                    v_hi: v_full[i],
                })
                .collect();
            let plain = self.search(context, &out.prediction, &target, &todo, whole)?;
            let result = match self.config.mode {
                GammaMode::Bisection => plain,
                GammaMode::LargestRoot { grid } => {
                    let brackets = self.top_brackets(
                        context,
                        &out.prediction,
                        (&target, &v_full),
                        &todo,
                        grid,
                    )?;
                    let top = self.search(context, &out.prediction, &target, &todo, brackets)?;
                    plain
                        .into_iter()
                        .zip(top)
                        .map(|(p, t)| {
                            if t.0 >= p.0 {
                                (t.0, t.1, t.2, p.3 + t.3 + grid as u32 - 1)
                            } else {
                                (p.0, p.1, p.2, p.3 + t.3 + grid as u32 - 1)
                            }
                        })
                        .collect()
                }
            };
            for (&i, (lo, hi, v_lo, steps)) in todo.iter().zip(result) {
                out.gamma[i] = lo;
                out.gamma_upper[i] = hi;
                out.v_next[i] = v_lo;
                out.iterations[i] = steps;
            }
        }
        for i in 0..n {
            let next = &mut out.next_states[i * d..(i + 1) * d];
            if out.fallback[i] {
                // Exactly the origin: `0 * G(x)` would be NaN where `G(x)` is infinite.
                next.fill(0.0);
            } else {
                // The same `f32` products the search evaluated `V` at.
                let g = out.gamma[i] as f32;
                next.iter_mut().for_each(|v| *v *= g);
            }
        }
        Ok(out)
    }

    /// Searches every listed state inside its bracket with `H(lo) < 0 <= H(hi)` until
    /// `hi - lo <= tolerance` or `-H(lo) <= tolerance t` (the ITP method, see the module docs),
    /// querying only the states not yet done. Returns `(lo, hi, V(lo G(x)), evaluations)` per state.
    fn search(
        &self,
        context: &EncodedContext,
        prediction: &[f32],
        target: &[f64],
        todo: &[usize],
        brackets: Vec<Bracket>,
    ) -> Result<Vec<(f64, f64, f32, u32)>, CertifyError> {
        let tolerance = self.config.tolerance;
        let mut searches: Vec<Itp> = todo
            .iter()
            .zip(brackets)
            .map(|(&i, b)| Itp::new(b, target[i], &self.config))
            .collect();
        loop {
            let active: Vec<usize> = (0..searches.len())
                .filter(|&k| !searches[k].done(tolerance))
                .collect();
            if active.is_empty() {
                break;
            }
            let points: Vec<(f64, usize)> = active
                .iter()
                .map(|&k| (searches[k].next_point(tolerance), todo[k]))
                .collect();
            let values = self.values_at_scaled(context, prediction, &points)?;
            for ((&k, (g, _)), v) in active.iter().zip(&points).zip(values) {
                searches[k].update(*g, v);
            }
        }
        Ok(searches
            .into_iter()
            .map(|s| (s.b.lo, s.b.hi, s.b.v_lo, s.evaluations))
            .collect())
    }

    /// For each state, the bracket below the largest grid point `1 - k / K` where `H < 0`
    /// (`v_full`: `V(G(x))`, the value at `1`).
    fn top_brackets(
        &self,
        context: &EncodedContext,
        prediction: &[f32],
        (target, v_full): (&[f64], &[f32]),
        todo: &[usize],
        grid: usize,
    ) -> Result<Vec<Bracket>, CertifyError> {
        let point = |j: usize| 1.0 - (j + 1) as f64 / grid as f64;
        let points: Vec<(f64, usize)> = todo
            .iter()
            .flat_map(|&i| (0..grid - 1).map(move |j| (point(j), i)))
            .collect();
        let values = self.values_at_scaled(context, prediction, &points)?;
        Ok(todo
            .iter()
            .enumerate()
            .map(|(s, &i)| {
                let row = &values[s * (grid - 1)..(s + 1) * (grid - 1)];
                // Scanning from 1 downward: the first grid point with H < 0.
                match row
                    .iter()
                    .position(|&v| v.is_finite() && (v as f64) < target[i])
                {
                    Some(0) => Bracket {
                        lo: point(0),
                        hi: 1.0,
                        v_lo: row[0],
                        v_hi: v_full[i],
                    },
                    Some(j) => Bracket {
                        lo: point(j),
                        hi: point(j - 1),
                        v_lo: row[j],
                        v_hi: row[j - 1],
                    },
                    None => Bracket {
                        lo: 0.0,
                        hi: point(grid - 2),
                        v_lo: 0.0,
                        v_hi: row[grid - 2],
                    },
                }
            })
            .collect())
    }
}

/// A bracket `[lo, hi]` of one state's search, `H(lo) < 0 <= H(hi)`, with `V` at both ends
/// (`v_hi` may be non-finite, `H(hi)` then counts as `+inf`).
#[derive(Clone, Copy, Debug)]
struct Bracket {
    lo: f64,
    hi: f64,
    v_lo: f32,
    v_hi: f32,
}

/// `kappa_1` of the ITP method, relative to the first bracket's width.
pub const ITP_KAPPA1: f64 = 0.2;
/// `n_0` of the ITP method: evaluations allowed beyond bisection's count.
pub const ITP_N0: u32 = 1;

/// One state's ITP search (interpolate, truncate, project; Oliveira and Takahashi, ACM TOMS
/// 2021). Each point is the regula falsi estimate, moved towards the midpoint by
/// `kappa_1 (hi - lo)^2` and then projected into the interval of radius `rho_j` about the
/// midpoint, `rho_j = (tolerance / 2) 2^(n_max - j) - (hi - lo) / 2`. The projection keeps
/// the bracket within `tolerance` after `n_max = n_half + n_0` evaluations, `n_half` being
/// bisection's count, whatever `H` is; on a smooth `H` the interpolation converges
/// superlinearly and the search stops far sooner.
#[derive(Clone, Debug)]
struct Itp {
    b: Bracket,
    target: f64,
    kappa1: f64,
    n_max: u32,
    evaluations: u32,
}

impl Itp {
    fn new(b: Bracket, target: f64, config: &CertifyConfig) -> Self {
        let width = b.hi - b.lo;
        let n_half = config.steps_for(width) as u32;
        Self {
            b,
            target,
            kappa1: ITP_KAPPA1 / width.max(f64::MIN_POSITIVE),
            n_max: (n_half + ITP_N0).min(config.max_iterations as u32),
            evaluations: 0,
        }
    }

    /// Whether the bracket is within `tolerance`, `V(lo G(x))` within `tolerance` of the target
    /// relative to it (`lo` is then as near the root in `V` as the bracket's width asks of it
    /// in `g`), or the evaluations are spent. `H(lo) < 0` holds in each case.
    fn done(&self, tolerance: f64) -> bool {
        self.b.hi - self.b.lo <= tolerance
            || self.target - f64::from(self.b.v_lo) <= tolerance * self.target
            || self.evaluations >= self.n_max
    }

    /// The next point to evaluate `H` at, strictly inside the bracket.
    fn next_point(&self, tolerance: f64) -> f64 {
        let Bracket { lo, hi, v_lo, v_hi } = self.b;
        let half = 0.5 * (lo + hi);
        let f_lo = f64::from(v_lo) - self.target;
        let f_hi = if v_hi.is_finite() {
            f64::from(v_hi) - self.target
        } else {
            f64::INFINITY
        };
        // Interpolation: regula falsi (the midpoint where `H(hi)` is not finite).
        let falsi = if f_hi.is_finite() && f_hi > f_lo {
            (hi * f_lo - lo * f_hi) / (f_lo - f_hi)
        } else {
            half
        };
        // Truncation: towards the midpoint by `kappa_1 width^2`.
        let sigma = if half >= falsi { 1.0 } else { -1.0 };
        let delta = self.kappa1 * (hi - lo) * (hi - lo);
        let truncated = if delta <= (half - falsi).abs() {
            falsi + sigma * delta
        } else {
            half
        };
        // Projection: within `rho_j` of the midpoint.
        let exponent = self.n_max.saturating_sub(self.evaluations) as i32;
        let rho = (0.5 * tolerance * 2f64.powi(exponent) - 0.5 * (hi - lo)).max(0.0);
        let point = if (truncated - half).abs() <= rho {
            truncated
        } else {
            half - sigma * rho
        };
        if point > lo && point < hi {
            point
        } else {
            half
        }
    }

    /// Narrows the bracket with `V(g G(x)) = v`.
    fn update(&mut self, g: f64, v: f32) {
        self.evaluations += 1;
        if v.is_finite() && f64::from(v) < self.target {
            (self.b.lo, self.b.v_lo) = (g, v);
        } else {
            (self.b.hi, self.b.v_hi) = (g, v);
        }
    }
}

/// `query(rows, count)` over `states` `[n, d]`, `outputs` values a state, concatenated: in
/// queries of at most [`GAMMA_CHUNK`] states, in parallel on the rayon pool beyond one, and a
/// single state queried as two copies of itself, of which the first row's outputs are kept.
///
/// Why the copy: `gemm` computes a product of one row on its vector path, whose sums run in
/// another order than those of a product of several rows, so a state alone would come out
/// different in the last bits from the same state in a batch. Two rows take the path of any
/// batch, and every other operation of a query is row by row, so a state's `G` and `V` are
/// the same bit for bit whatever batch or chunk it is queried in (tests/batch.rs): a batch
/// rollout is each state rolled out alone.
pub(crate) fn batched_queries<E: Send>(
    states: &[f32],
    d: usize,
    outputs: usize,
    query: impl Fn(&[f32], usize) -> Result<Vec<f32>, E> + Sync,
) -> Result<Vec<f32>, E> {
    let one = |chunk: &[f32]| {
        let n = chunk.len() / d;
        let mut out = if n == 1 {
            query(&chunk.repeat(2), 2)?
        } else {
            query(chunk, n)?
        };
        out.truncate(n * outputs);
        Ok(out)
    };
    let per_chunk = chunk_states(states.len() / d);
    if states.is_empty() {
        Ok(Vec::new())
    } else if states.len() <= per_chunk * d {
        one(states)
    } else {
        Ok(states
            .par_chunks(per_chunk * d)
            .map(one)
            .collect::<Result<Vec<_>, E>>()?
            .concat())
    }
}

/// Number of states in a buffer, checking it is whole.
pub(crate) fn check_states(
    what: &'static str,
    values: &[f32],
    dim: usize,
) -> Result<usize, CertifyError> {
    if dim == 0 || !values.len().is_multiple_of(dim) {
        return Err(CertifyError::Shape {
            what,
            len: values.len(),
            dim,
        });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(CertifyError::NonFinite {
            what,
            index,
            value: values[index],
        });
    }
    Ok(values.len() / dim)
}

/// A `f64` tensor of `shape` on `device` from `f32` values, read exactly.
fn tensor_f64<const D: usize>(values: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    let values: Vec<f64> = values.iter().map(|&v| f64::from(v)).collect();
    Tensor::from_data(TensorData::new(values, shape), (device, DType::F64))
}
