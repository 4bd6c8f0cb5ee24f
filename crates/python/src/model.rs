//! Trained models, adapted to a context and rolled out: `lilad predict`.
//!
//! [`Adapted`] keeps the context as the model takes it (`f32` pairs in recorded coordinates)
//! and encodes it at each `predict`, the way `lilad predict` encodes it once a run: the
//! library's adapted model borrows its method, which a Python object cannot hold beside it.
//! Encoding a context is one forward pass, small beside any rollout.

use std::path::PathBuf;
use std::sync::Arc;

use lilad_certify::{
    CertificateSummary, CertifyConfig, DivergenceSummary, GammaMode, InContextMethod, ModelRange,
    Precision,
};
use lilad_dataset::ContextPairs;
use lilad_lyapunov::TrainedModel;
use lilad_tensor::BackendKind;
use pyo3::prelude::*;

use crate::arrays;
use crate::errors::{OrRaise, value_error};

/// States a call rolls out together (`lilad predict --x0-file`'s default `--chunk`): memory
/// holds one chunk's intermediate rollouts; the rollouts are the same for any chunk.
const CHUNK: usize = 8192;

/// A trained ICL or LILAD model (a run's `model/` directory).
#[pyclass(module = "lilad._lilad", frozen)]
pub struct Model {
    pub model: Arc<TrainedModel>,
    /// The directory it was loaded from.
    pub path: Option<PathBuf>,
}

/// A backend by name, as `--backend` takes it; the command's default without one.
pub fn backend(name: Option<&str>) -> PyResult<BackendKind> {
    match name {
        None => Ok(BackendKind::default()),
        Some(name) => name
            .parse::<BackendKind>()
            .map_err(|err| value_error(format!("backend: {err}"))),
    }
}

#[pymethods]
impl Model {
    /// `lilad predict --model DIR`'s loading: the bundle checked against its checksums.
    /// Returns the model and the warning the command prints for a bundle it could not check.
    #[staticmethod]
    #[pyo3(signature = (directory, backend=None))]
    fn load(
        py: Python<'_>,
        directory: PathBuf,
        backend: Option<&str>,
    ) -> PyResult<(Self, Option<String>)> {
        let device = self::backend(backend)?.device();
        if !directory.exists() {
            return Err(pyo3::exceptions::PyFileNotFoundError::new_err(format!(
                "model: {}: no such directory",
                directory.display()
            )));
        }
        let model = py
            .detach(|| TrainedModel::load(&directory, &device))
            .map_err(|err| {
                anyhow::Error::new(err).context(format!("model {}", directory.display()))
            })
            .or_raise()?;
        let warning = model
            .unchecked()
            .map(|unchecked| format!("{}: {unchecked}", directory.display()));
        Ok((
            Self {
                model: Arc::new(model),
                path: Some(directory),
            },
            warning,
        ))
    }

    /// `ICL` or `LILAD`'s name: `icl` or `lilad`.
    #[getter]
    fn method(&self) -> &'static str {
        self.model.info.method.name()
    }

    /// State dimension `d`.
    #[getter]
    fn dim(&self) -> usize {
        self.model.dim()
    }

    /// The most context pairs the model conditions on.
    #[getter]
    fn max_context(&self) -> usize {
        self.model.dynamics.config().max_context
    }

    /// The directory it was loaded from (or trained into).
    #[getter]
    fn path(&self) -> Option<PathBuf> {
        self.path.clone()
    }

    /// `trained.json` (method, system, beta, steps, scale, shift, checksums) as JSON.
    fn info_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.model.info).or_raise()
    }

    /// The model adapted to `context` `[N, 2 d]` (pairs `x, f(x)` a row, in recorded
    /// coordinates), `lilad predict`'s gamma search, precision and `--reevaluate`. Returns the
    /// adapted model and the notes `lilad predict` prints (a context cut to `max_context`, a
    /// shift).
    #[pyo3(signature = (context, gamma_mode="bisection", recheck="f32", reevaluate=false))]
    fn adapt(
        &self,
        py: Python<'_>,
        context: &Bound<'_, PyAny>,
        gamma_mode: &str,
        recheck: &str,
        reevaluate: bool,
    ) -> PyResult<(Adapted, Vec<String>)> {
        let d = self.model.dim();
        let (_, values) = arrays::matrix(
            context,
            "context",
            Some(2 * d),
            &format!(
                "a context is a 2-dimensional [N, {}] array, one pair a row: x then f(x), \
                 {d} columns each",
                2 * d
            ),
        )?;
        let mode: GammaMode = gamma_mode
            .parse()
            .map_err(|err| value_error(format!("gamma_mode: {err}")))?;
        let recheck: Precision = recheck
            .parse()
            .map_err(|err| value_error(format!("recheck: {err}")))?;
        // `lilad predict` reads the pairs as f64 and hands them on as f32.
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for row in values.chunks(2 * d) {
            x.extend(row[..d].iter().map(|&v| v as f32));
            y.extend(row[d..].iter().map(|&v| v as f32));
        }
        let adapted = Adapted {
            model: Arc::clone(&self.model),
            x,
            y,
            certify: CertifyConfig {
                mode,
                recheck,
                reevaluate,
                ..CertifyConfig::default()
            },
        };
        // Encoded once here, so that a context the model refuses is an error of `adapt`.
        let context_pairs = py
            .detach(|| adapted.with_adapted(|adapted| Ok(adapted.context_pairs())))
            .or_raise()?;
        let mut notes = Vec::new();
        let n = values.len() / (2 * d);
        if n > context_pairs {
            notes.push(format!(
                "the model conditions on at most {context_pairs} pairs; using the first \
                 {context_pairs} of {n}"
            ));
        }
        if let Some(shift) = &self.model.info.shift {
            notes.push(format!(
                "the model works in x - x*, x* = ({}) (its pool's shift): the context, x0 and \
                 the states returned are in the recorded coordinates, V and the certificate \
                 about x - x*",
                shift
                    .iter()
                    .map(f64::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok((adapted, notes))
    }

    fn __repr__(&self) -> String {
        format!(
            "Model(method={:?}, system={:?}, dim={}, path={:?})",
            self.model.info.method.name(),
            self.model.info.system,
            self.model.dim(),
            self.path
        )
    }
}

/// A model adapted to one context.
#[pyclass(module = "lilad._lilad", frozen)]
pub struct Adapted {
    model: Arc<TrainedModel>,
    /// Context states `[N, d]` as `lilad predict` hands them on (recorded coordinates).
    x: Vec<f32>,
    /// Context next states `[N, d]`.
    y: Vec<f32>,
    certify: CertifyConfig,
}

impl Adapted {
    /// `work` on the library's adapted model, `lilad predict`'s method in recorded
    /// coordinates.
    fn with_adapted<T>(
        &self,
        work: impl FnOnce(&lilad_certify::AdaptedInContext<'_>) -> anyhow::Result<T>,
    ) -> anyhow::Result<T> {
        let model = self.model.as_ref();
        let method = InContextMethod::new(model, model.info.method.name(), self.certify)
            .in_recorded_coordinates();
        let adapted = method.adapt_in_context(ContextPairs {
            x: &self.x,
            y: &self.y,
            dim: model.dim(),
        })?;
        work(&adapted)
    }
}

/// What `predict` returns before the Python layer dresses it: the states, `gamma`, `V`, `V`
/// in `f64`, the certificates, the rollouts summed up (JSON) and the pairs conditioned on.
type Prediction = (
    Py<PyAny>,
    Option<Py<PyAny>>,
    Option<Py<PyAny>>,
    Option<Py<PyAny>>,
    Option<String>,
    String,
    usize,
);

/// What to do with a state out of the model's range.
const FIX_STATE: &str = "drop the state or bring it within that range";

#[pymethods]
impl Adapted {
    /// Context pairs the model conditions on.
    #[getter]
    fn context_pairs(&self) -> PyResult<usize> {
        self.with_adapted(|adapted| Ok(adapted.context_pairs()))
            .or_raise()
    }

    /// Rollouts of `steps` steps from `x0` (`[d]` or `[S, d]`): states `[S, steps + 1, d]`;
    /// for LILAD `gamma` `[S, steps]`, `V` `[S, steps + 1]` (and in `f64` with recheck f64),
    /// and the certificates as JSON (each `{"certificate", "f32_certificate"}`); the summary
    /// `lilad predict --x0-file` prints (`{"certificates", "divergence"}`, JSON); the pairs
    /// the model conditioned on.
    ///
    /// Every state is checked against the model's `f32` range before any work, as `lilad
    /// predict` checks its `--x0` and `--x0-file`.
    fn predict(&self, py: Python<'_>, x0: &Bound<'_, PyAny>, steps: usize) -> PyResult<Prediction> {
        let d = self.model.dim();
        let (single, x0) = arrays::states(x0, "x0", d)?;
        let range = ModelRange::of(&self.model);
        for (row, state) in x0.chunks(d).enumerate() {
            let place = |k: usize| {
                if single {
                    format!("x0: value {k} (0-based)")
                } else {
                    format!("x0: row {row}, column {k} (0-based; x0[{row}, {k}])")
                }
            };
            range.check(state, place, FIX_STATE).map_err(value_error)?;
        }
        let s = x0.len() / d;
        let certified = self.model.lyapunov.is_some();
        let out = py
            .detach(|| {
                let mut out = Rolled::default();
                let pairs = self.with_adapted(|adapted| {
                    adapted.rollout_chunks(&x0, steps, CHUNK, |_, rollouts| {
                        out.add(rollouts, d, self.model.info.shift.as_deref());
                        Ok::<(), anyhow::Error>(())
                    })?;
                    Ok(adapted.context_pairs())
                })?;
                out.pairs = pairs;
                anyhow::Ok(out)
            })
            .or_raise()?;
        let summary = serde_json::to_string(&Summaries {
            certificates: certified.then_some(&out.summary),
            divergence: &out.divergence,
        })
        .or_raise()?;
        let states = arrays::array(py, out.states, &[s, steps + 1, d])?;
        if !certified {
            return Ok((states, None, None, None, None, summary, out.pairs));
        }
        let gamma = arrays::array(py, out.gamma, &[s, steps])?;
        let lyapunov = arrays::array(py, out.lyapunov, &[s, steps + 1])?;
        let lyapunov_f64 = match out.lyapunov_f64 {
            Some(values) => Some(arrays::array(py, values, &[s, steps + 1])?),
            None => None,
        };
        let certificates = serde_json::to_string(&out.certificates).or_raise()?;
        Ok((
            states,
            Some(gamma),
            Some(lyapunov),
            lyapunov_f64,
            Some(certificates),
            summary,
            out.pairs,
        ))
    }
}

/// One rollout's certificates, as JSON.
#[derive(serde::Serialize)]
struct Certificates {
    certificate: lilad_certify::Certificate,
    #[serde(skip_serializing_if = "Option::is_none")]
    f32_certificate: Option<lilad_certify::Certificate>,
}

/// The summaries of a call, as `lilad predict --x0-file` writes them in its JSON.
#[derive(serde::Serialize)]
struct Summaries<'a> {
    /// LILAD's; none for ICL.
    certificates: Option<&'a CertificateSummary>,
    divergence: &'a DivergenceSummary,
}

/// The rollouts of a call, row after row: the arrays `lilad predict --x0-file` writes.
#[derive(Default)]
struct Rolled {
    states: Vec<f64>,
    gamma: Vec<f64>,
    /// `V` as `--lyapunov-out` writes it: the `f32` values as float64.
    lyapunov: Vec<f64>,
    lyapunov_f64: Option<Vec<f64>>,
    certificates: Vec<Certificates>,
    summary: CertificateSummary,
    divergence: DivergenceSummary,
    pairs: usize,
}

impl Rolled {
    /// Adds the rollouts of a chunk, in row order; `shift` is the model's `x*`, from which
    /// divergence is measured.
    fn add(
        &mut self,
        rollouts: Vec<lilad_certify::InContextRollout>,
        d: usize,
        shift: Option<&[f64]>,
    ) {
        for rollout in rollouts {
            let row = self.divergence.rollouts;
            self.divergence.add(row, &rollout, d, shift);
            self.states.extend_from_slice(&rollout.states);
            if let Some(c) = rollout.certified {
                self.summary
                    .add(row, &c.certificate, c.f32_certificate.as_ref());
                self.gamma.extend_from_slice(&c.gamma);
                self.lyapunov
                    .extend(c.lyapunov.iter().map(|&v| f64::from(v)));
                if let Some(values) = &c.lyapunov_f64 {
                    self.lyapunov_f64
                        .get_or_insert_with(Vec::new)
                        .extend_from_slice(values);
                }
                self.certificates.push(Certificates {
                    certificate: c.certificate,
                    f32_certificate: c.f32_certificate,
                });
            }
        }
    }
}
