//! `lilad predict --x0-file`: rollouts of many initial states under one encoded context.
//!
//! The states are read from the file and rolled out a chunk at a time
//! ([`AdaptedInContext::rollouts`]), and each chunk is written into the output arrays before
//! the next is read, so memory holds one chunk of states and its rollouts whatever their
//! number:
//!
//! ```text
//! --out FILE.npy            float64 [states, steps + 1, d]   x_0 .. x_steps
//! --gamma-out FILE.npy      float64 [states, steps]          gamma of each step (LILAD)
//! --lyapunov-out FILE.npy   float64 [states, steps + 1]      V(x_k | C) (LILAD)
//! ```
//!
//! Before any work: every initial state is checked (finite, and finite in the model's `f32`
//! coordinates: [`initial`]), `--steps` and the outputs' sizes against memory and disk
//! ([`limits`]), and a chunk is cut to fewer states than `--chunk` where a long horizon would
//! make it hold more than `--chunk-memory` (the rollouts are the same for any chunk).
//!
//! The arrays are one unit ([`output`]): written to temporaries and renamed into place when
//! every chunk is in, `--out` last, so an `--out` is only ever beside the `--gamma-out` and
//! `--lyapunov-out` of its own run; an error or an interruption (SIGINT, SIGTERM) before that
//! leaves the old files as they were and removes the temporaries. The certificates (LILAD) and
//! the rollouts that diverged (any model) are summarised in the JSON written on stdout.

mod initial;
mod limits;
mod output;

use std::path::Path;

use anyhow::{Result, bail};
use lilad_certify::{AdaptedInContext, InContextRollout};

pub use initial::{InitialStates, check_x0};
pub use lilad_certify::{CertificateSummary, DivergenceSummary, ModelRange};
pub use limits::check_steps;

use output::Outputs;

/// Where a batch goes and how it is cut.
pub struct BatchOutput<'a> {
    /// The states' array.
    pub out: &'a Path,
    /// `gamma`'s array, if asked for.
    pub gamma: Option<&'a Path>,
    /// `V`'s array, if asked for.
    pub lyapunov: Option<&'a Path>,
    /// States a chunk, as asked for (`--chunk`).
    pub chunk: usize,
    /// Memory a chunk's rollouts may hold, in MiB (`--chunk-memory`).
    pub chunk_memory: u64,
}

pub use limits::CHUNK_MEMORY;

/// A batch checked and ready: its initial states opened and checked, its outputs sized.
pub struct Batch<'a> {
    initial: InitialStates,
    range: ModelRange<'a>,
    output: BatchOutput<'a>,
    steps: usize,
    d: usize,
    /// States a chunk, as rolled out.
    chunk: usize,
    certified: bool,
}

/// What a batch's rollouts say.
pub struct Summaries {
    /// The certificates (LILAD).
    pub certificates: Option<CertificateSummary>,
    /// The rollouts that diverged.
    pub divergence: DivergenceSummary,
}

impl<'a> Batch<'a> {
    /// Checks everything a batch can be refused for before its work: the initial states of
    /// `x0_file` (`d`-dimensional, each in `range`), the outputs (a LILAD model's for
    /// `--gamma-out` and `--lyapunov-out`, sizes, free space) and `steps`.
    pub fn prepare(
        x0_file: &Path,
        d: usize,
        steps: usize,
        range: ModelRange<'a>,
        output: BatchOutput<'a>,
        certified: bool,
    ) -> Result<Self> {
        if !certified && (output.gamma.is_some() || output.lyapunov.is_some()) {
            bail!(
                "--gamma-out and --lyapunov-out need a LILAD model: an ICL model has no gamma or V"
            );
        }
        check_steps(steps, d)?;
        let initial = InitialStates::open(x0_file, d, &range)?;
        let budget = output.chunk_memory.saturating_mul(1 << 20);
        let chunk = limits::chunk_states(output.chunk, budget, steps, d);
        if chunk < output.chunk && chunk < initial.states() {
            eprintln!(
                "note: --steps {steps}: rolling out {chunk} states a chunk rather than --chunk {}, \
                 so that a chunk's rollouts hold at most about --chunk-memory {} MiB",
                output.chunk, output.chunk_memory
            );
        }
        let batch = Self {
            initial,
            range,
            output,
            steps,
            d,
            chunk,
            certified,
        };
        limits::check_outputs(steps, &batch.outputs())?;
        Ok(batch)
    }

    /// Initial states in the file.
    pub fn states(&self) -> usize {
        self.initial.states()
    }

    /// The arrays to write, `(option, path, shape)`, `--out` first.
    fn outputs(&self) -> Vec<(&'static str, &'a Path, Vec<usize>)> {
        // `check_steps` saw that `steps + 1` does not overflow.
        let (states, steps, d) = (self.states(), self.steps, self.d);
        let mut outputs = vec![("--out", self.output.out, vec![states, steps + 1, d])];
        if let Some(path) = self.output.gamma {
            outputs.push(("--gamma-out", path, vec![states, steps]));
        }
        if let Some(path) = self.output.lyapunov {
            outputs.push(("--lyapunov-out", path, vec![states, steps + 1]));
        }
        outputs
    }

    /// Rolls out every initial state (in the coordinates `adapted` takes and gives), writes
    /// the arrays and returns what the rollouts say. Progress goes to stderr, a line a chunk.
    pub fn roll_out(mut self, adapted: &AdaptedInContext<'_>) -> Result<Summaries> {
        crate::interrupt::install()?;
        let mut outputs = Outputs::create(&self.outputs())?;
        let mut certificates = CertificateSummary::default();
        let mut divergence = DivergenceSummary::default();
        let states = self.states();
        let mut first = 0;
        while first < states {
            let count = self.chunk.min(states - first);
            let x0 = self.initial.read(first, count, &self.range)?;
            let rollouts = adapted.rollouts(&x0, self.steps)?;
            self.write(&mut outputs, first, &rollouts)?;
            for (k, rollout) in rollouts.iter().enumerate() {
                divergence.add(first + k, rollout, self.d, self.range.shift);
                if let Some(certified) = &rollout.certified {
                    certificates.add(
                        first + k,
                        &certified.certificate,
                        certified.f32_certificate.as_ref(),
                    );
                }
            }
            first += count;
            if self.chunk < states {
                eprintln!("rolled out {first} of {states} states");
            }
        }
        outputs.commit()?;
        Ok(Summaries {
            certificates: self.certified.then_some(certificates),
            divergence,
        })
    }

    /// One chunk's rollouts (from row `first` on) into the arrays asked for.
    fn write(
        &self,
        outputs: &mut Outputs,
        first: usize,
        rollouts: &[InContextRollout],
    ) -> Result<()> {
        type Values<'r> = Box<dyn Iterator<Item = f64> + 'r>;
        let certified = || rollouts.iter().filter_map(|r| r.certified.as_ref());
        let mut values: Vec<Values<'_>> = vec![Box::new(
            rollouts.iter().flat_map(|r| r.states.iter().copied()),
        )];
        if self.output.gamma.is_some() {
            values.push(Box::new(certified().flat_map(|c| c.gamma.iter().copied())));
        }
        if self.output.lyapunov.is_some() {
            let v = certified().flat_map(|c| c.lyapunov.iter().map(|&v| f64::from(v)));
            values.push(Box::new(v));
        }
        outputs.write_rows(first, values)
    }
}
