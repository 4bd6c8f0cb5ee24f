//! The stress sweep: the test protocol's tasks evaluated again with one setting moved at a time.
//!
//! A system's `[stress]` table ([`StressAxes`]) gives three axes; each cell moves one of them
//! and keeps the other two at their base (scale 1, the model's own context, no noise):
//!
//! - **scale** `s`: the test initial states with the coordinates of `test.ood_scaled` times `s`
//!   ([`SystemSpec::scaled_initial_states`]; the SEIR model stays on its manifold), the ground
//!   truth rolled out anew from them;
//! - **context length** `n`: each task's context drawn with `n` pairs, as the protocol draws its
//!   own ([`task_pairs`]), so the cell at the model's own length is the base;
//! - **context noise** `a`: every coordinate `k` of the context's states and next states plus
//!   `N(0, (a r_k)^2)`, where `r_k = sqrt(mean(x_k^2))` over the task's context states and next
//!   states; the ground truth does not change.
//!
//! Every rollout runs `horizon_factor` times the protocol's horizon. Cells that coincide with the
//! base (scale 1, the model's context, noise 0) share its protocol, and the protocols come in an
//! order where those with the same contexts are adjacent, so that
//! [`evaluate_protocols`](crate::evaluate_protocols) adapts to a context once.

use lilad_systems::rng::{Purpose, stream};
use lilad_systems::{StressAxes, SystemSpec};
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::pairs::task_pairs;
use crate::protocol::TestProtocol;

/// The setting a stress cell moves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StressAxis {
    /// Initial-state scale.
    Scale,
    /// Context length, in pairs.
    ContextPairs,
    /// Context noise, a fraction of each coordinate's RMS.
    Noise,
}

impl StressAxis {
    /// The three axes, in the order tables show them.
    pub const ALL: [StressAxis; 3] = [Self::Scale, Self::ContextPairs, Self::Noise];

    /// The axis's name in tables and files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Scale => "scale",
            Self::ContextPairs => "context pairs",
            Self::Noise => "context noise",
        }
    }
}

/// One cell of the sweep: an axis, its value there, and the protocol that evaluates it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StressCell {
    /// The axis moved.
    pub axis: StressAxis,
    /// Its value: a scale factor, a number of pairs, or a noise fraction.
    pub value: f64,
    /// Index into [`StressSweep::protocols`].
    pub protocol: usize,
}

/// A system's stress sweep: the cells of every axis and the protocols they are evaluated on.
#[derive(Clone, Debug, PartialEq)]
pub struct StressSweep {
    /// Steps of every rollout: `horizon_factor` times the system's horizon.
    pub horizon: usize,
    /// Pairs of the base context (the model's own).
    pub context_pairs: usize,
    /// Every cell, axis by axis, each axis's values in the order the table gives them (context
    /// lengths sorted, the model's own among them).
    pub cells: Vec<StressCell>,
    /// The distinct protocols, the base first.
    pub protocols: Vec<TestProtocol>,
}

/// Stream index of the noise of cell `cell` on task `task`.
fn noise_stream(cell: usize, task: usize) -> u64 {
    ((cell as u64) << 32) | task as u64
}

impl StressSweep {
    /// The sweep of `spec`'s `[stress]` axes over its test protocol (`spec.test`: tasks, seed,
    /// initial states) with base contexts of `context_pairs` pairs.
    pub fn new(spec: &SystemSpec, context_pairs: usize) -> Self {
        let axes: &StressAxes = &spec.stress;
        let mut long = spec.clone();
        long.horizon = spec.horizon * axes.horizon_factor;
        let base = TestProtocol::with_context_pairs(&long, context_pairs);
        let box_states = base.initial_states.clone();
        let mut sweep = Self {
            horizon: long.horizon,
            context_pairs,
            cells: Vec::new(),
            protocols: vec![base],
        };
        for &scale in &axes.scales {
            let protocol = if scale == 1.0 {
                0
            } else {
                let states = long.scaled_initial_states(&box_states, scale);
                sweep.push(TestProtocol::from_initial_states(
                    &long,
                    context_pairs,
                    states,
                ))
            };
            sweep.cell(StressAxis::Scale, scale, protocol);
        }
        let mut lengths = axes.context_pairs.clone();
        lengths.push(context_pairs);
        lengths.sort_unstable();
        lengths.dedup();
        for pairs in lengths {
            let protocol = if pairs == context_pairs {
                0
            } else {
                let contexts = with_contexts(&long, &sweep.protocols[0], pairs);
                sweep.push(contexts)
            };
            sweep.cell(StressAxis::ContextPairs, pairs as f64, protocol);
        }
        for (i, &level) in axes.noise.iter().enumerate() {
            let protocol = if level == 0.0 {
                0
            } else {
                let noisy = with_context_noise(&sweep.protocols[0], level, spec.test.seed, i);
                sweep.push(noisy)
            };
            sweep.cell(StressAxis::Noise, level, protocol);
        }
        sweep
    }

    fn push(&mut self, protocol: TestProtocol) -> usize {
        self.protocols.push(protocol);
        self.protocols.len() - 1
    }

    fn cell(&mut self, axis: StressAxis, value: f64, protocol: usize) {
        self.cells.push(StressCell {
            axis,
            value,
            protocol,
        });
    }

    /// The cells of one axis, in order.
    pub fn axis(&self, axis: StressAxis) -> impl Iterator<Item = &StressCell> {
        self.cells.iter().filter(move |c| c.axis == axis)
    }
}

/// `base` with every task's context drawn anew with `pairs` pairs, as
/// [`TestProtocol::with_context_pairs`] draws them; tasks, initial states and ground truth kept.
pub fn with_contexts(spec: &SystemSpec, base: &TestProtocol, pairs: usize) -> TestProtocol {
    let d = spec.dim();
    let mut protocol = base.clone();
    let drawn = spec.draw_tasks(spec.test.seed, base.tasks.len());
    for (i, (task, drawn)) in protocol.tasks.iter_mut().zip(&drawn).enumerate() {
        task.context_x = vec![0f32; pairs * d];
        task.context_y = vec![0f32; pairs * d];
        let steps = spec.pool.rollout_steps;
        let seed = spec.test.seed;
        task_pairs(
            spec,
            drawn,
            seed,
            i as u64,
            steps,
            &mut task.context_x,
            &mut task.context_y,
        );
    }
    protocol.context_pairs = pairs;
    protocol
}

/// `base` with Gaussian noise of standard deviation `level` times each coordinate's RMS (over
/// the task's context states and next states) added to every context value, drawn from the
/// stream of `(seed, cell, task)`; tasks, initial states and ground truth kept.
pub fn with_context_noise(base: &TestProtocol, level: f64, seed: u64, cell: usize) -> TestProtocol {
    let d = base.dim;
    let mut protocol = base.clone();
    for (t, task) in protocol.tasks.iter_mut().enumerate() {
        let rms = coordinate_rms(&task.context_x, &task.context_y, d);
        let mut rng = stream(seed, Purpose::Other, noise_stream(cell, t));
        let unit = Normal::new(0.0, 1.0).expect("a unit normal");
        for values in [&mut task.context_x, &mut task.context_y] {
            for (j, v) in values.iter_mut().enumerate() {
                let noise: f64 = unit.sample(&mut rng);
                *v = (f64::from(*v) + level * rms[j % d] * noise) as f32;
            }
        }
    }
    protocol
}

/// Root mean square of each coordinate over the states of `x` and `y` (`[n, d]` each).
pub fn coordinate_rms(x: &[f32], y: &[f32], d: usize) -> Vec<f64> {
    let mut sums = vec![0f64; d];
    for row in x.chunks(d).chain(y.chunks(d)) {
        for (sum, &v) in sums.iter_mut().zip(row) {
            *sum += f64::from(v) * f64::from(v);
        }
    }
    let n = ((x.len() + y.len()) / d.max(1)).max(1) as f64;
    sums.into_iter().map(|s| (s / n).sqrt()).collect()
}
