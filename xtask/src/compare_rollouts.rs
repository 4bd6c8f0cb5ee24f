//! `cargo xtask compare-pytorch --rollouts`: our certified rollouts against a PyTorch
//! reference of the same rollouts, timed one after the other on this machine.
//!
//! The models are the `gamma` benchmark's ([`GammaBench`]: untrained `G` and `V` from a seed,
//! a context of `context` pairs, initial states near the origin, where an untrained `G`'s
//! offset makes nearly every step need bisection). Their weights, the context and the initial
//! states go to a temporary folder; `benches/pytorch/rollout.py` rolls them out in its two
//! forms (plain: a full forward pass per query over its context; cached: the context's keys and
//! values once), both with lilad's search for `gamma` (ITP's points), and the cached form again
//! with the paper's bisection (cached-bisection); ours runs [`CertifiedModel::rollout`] on the
//! flex backend, on a rayon pool of the same number of threads as torch's.
//!
//! A case rolls out `states` initial states for up to `--rollout-steps` steps; when one step
//! of ours takes long enough that the steps would pass `--budget` seconds, fewer, the same
//! number for every form (a PyTorch form that passes the budget stops after the step that
//! passed it and reports its steps; the plain form, whose cost grows linearly with the states
//! past one batch of queries, rolls out a case's first 256). Each rate is certified
//! state-steps per second, the certificate included: both sides check it on the values of `V`
//! the steps computed, and both query `V` at a step's states only at the first step (after it,
//! they are the previous step's `V` at its next states). Before a time is
//! reported the first trajectories of the forms with our search are checked against ours
//! ([`check_agreement`]); the bisection's are another point of each bracket, so only how far
//! they lie from ours is reported.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use lilad_benches::{GAMMA_BETA, GammaBench, StepSize, named_parameters};
use lilad_certify::gamma::{ITP_KAPPA1, ITP_N0};
use lilad_certify::{CertifiedModel, CertifyConfig, EncodedContext};
use lilad_tensor::BackendKind;
use serde::{Deserialize, Serialize};

use crate::compare_pytorch::{Args, check_torch, script_succeeded, temp_dir, write_tensors};
use crate::workspace_root;
use lilad_cli::write_json_atomically;
use lilad_experiments::manifest::Machine;

/// The PyTorch reference, relative to the workspace root.
const SCRIPT: &str = "benches/pytorch/rollout.py";
/// Initial states of the cases.
pub const CASES: [usize; 4] = [1, 64, 1024, 8192];
/// The forms of `rollout.py` a comparison runs.
const FORMS: &str = "plain,cached,cached-bisection";
/// The form with the paper's bisection: another search than ours, not checked against it.
const BISECTION: &str = "cached-bisection";
/// Trajectories of each case checked against ours.
const KEEP: usize = 64;
/// A coordinate of two next states further apart than this, relative to the largest
/// coordinate, makes them apart. `f32` rounding moves `V` by about `1e-7` of its size, and
/// where `V` is nearly flat along `g G(x)` that moves the root `gamma` much more
/// (docs/notes/2026-12-22-batch-rollouts.md). A weight off by `1e-3` puts every state apart.
pub const AGREEMENT: f64 = 1e-3;
/// The share of steps whose next states may be apart: where `V(g G(x))` lies within rounding
/// of the target at a midpoint, the two implementations halve the other way and `gamma`
/// moves by up to that halving's width.
pub const STATES_APART: f64 = 0.05;

/// What the comparison of one case found.
#[derive(Debug, Serialize)]
struct CaseReport {
    states: usize,
    steps: usize,
    ours_seconds: f64,
    ours_rate: f64,
    forms: Vec<FormReport>,
}

#[derive(Debug, Serialize)]
struct FormReport {
    form: String,
    /// States it rolled out (the plain form: the case's first ones).
    states: usize,
    steps: usize,
    seconds: f64,
    rate: f64,
    /// Ours over theirs (rates).
    speedup: f64,
    /// [`trajectory_disagreement`] over the first trajectories and the steps it did.
    disagreement: Disagreement,
}

#[derive(Debug, Serialize)]
struct SizeReport {
    size: String,
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
    cases: Vec<CaseReport>,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: Machine,
    threads: usize,
    backend: String,
    torch_version: String,
    budget_seconds: f64,
    sizes: Vec<SizeReport>,
}

/// What `rollout.py` prints.
#[derive(Debug, Deserialize)]
pub(crate) struct PythonReport {
    pub(crate) torch_version: String,
    pub(crate) sizes: Vec<PythonSize>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct PythonSize {
    pub(crate) size: String,
    pub(crate) cases: Vec<PythonCase>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct PythonCase {
    pub(crate) states: usize,
    pub(crate) forms: std::collections::BTreeMap<String, PythonForm>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct PythonForm {
    pub(crate) states_run: usize,
    pub(crate) steps: usize,
    pub(crate) seconds: f64,
    pub(crate) trajectories: Vec<f32>,
}

/// Our side of one case: the steps and the time.
pub(crate) struct Ours {
    pub(crate) steps: usize,
    pub(crate) seconds: f64,
}

/// The setup of one model for the script (`<key>-rollout.json`).
#[derive(Serialize)]
struct Setup {
    model: ModelShape,
    state_dim: usize,
    pairs: usize,
    context_x: Vec<f32>,
    context_y: Vec<f32>,
    warp: Warp,
    beta: f64,
    margin: f64,
    /// The search's settings: the bracket width it stops at, the cap on its evaluations, the
    /// bisection's count of them and ITP's constants.
    tolerance: f64,
    max_iterations: usize,
    halvings: usize,
    itp_kappa1: f64,
    itp_n0: u32,
    cases: Vec<SetupCase>,
}

#[derive(Serialize)]
struct ModelShape {
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
}

#[derive(Serialize)]
struct Warp {
    c: f64,
    delta: f64,
    eps: f64,
}

#[derive(Serialize)]
pub(crate) struct SetupCase {
    pub(crate) states: usize,
    steps: usize,
    x0: Vec<f32>,
}

/// `compare-pytorch --rollouts`.
pub fn run(args: &Args, sizes: &[StepSize], threads: usize) -> Result<()> {
    ensure!(
        args.rollout_steps >= 1,
        "--rollout-steps must be at least 1"
    );
    ensure!(args.budget > 0.0, "--budget must be above 0 seconds");
    let (pool, dir) = start(args, threads)?;
    let (mut benches, mut ours) = (Vec::new(), Vec::new());
    for &size in sizes {
        let bench = GammaBench::new(size, BackendKind::Flex);
        let cases =
            pool.install(|| time_ours(&bench, size.key, &CASES, args.budget, args.rollout_steps))?;
        write_setup(dir.path(), size.key, &bench, &cases)?;
        benches.push(bench);
        ours.push(cases);
    }
    let keys: Vec<&str> = sizes.iter().map(|size| size.key).collect();
    let python = run_python(args, dir.path(), &keys, threads, FORMS)?;
    let mut reports = Vec::new();
    for (((&size, bench), ours), theirs) in sizes.iter().zip(&benches).zip(ours).zip(&python.sizes)
    {
        ensure!(
            theirs.size == size.key,
            "{SCRIPT} reported size `{}`",
            theirs.size
        );
        reports.push(pool.install(|| compare_size(size, bench, ours, theirs))?);
    }
    let report = Report {
        machine: Machine::this(),
        threads,
        backend: BackendKind::Flex.name().to_owned(),
        torch_version: python.torch_version,
        budget_seconds: args.budget,
        sizes: reports,
    };
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_json_atomically("--json", path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// Checks torch, says which, and makes our thread pool and the folder for the scripts' inputs.
pub(crate) fn start(args: &Args, threads: usize) -> Result<(rayon::ThreadPool, tempfile::TempDir)> {
    let torch_version = check_torch(&args.python)?;
    eprintln!(
        "ours, then PyTorch {torch_version} ({})",
        args.python.display()
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start the thread pool of ours")?;
    Ok((pool, temp_dir()?))
}

/// Our rollouts of `bench` from each count of initial states in `cases`, with their initial
/// states and steps: `max_steps`, fewer where one step shows they would pass `budget` seconds.
pub(crate) fn time_ours(
    bench: &GammaBench,
    key: &str,
    cases: &[usize],
    budget: f64,
    max_steps: usize,
) -> Result<Vec<(SetupCase, Ours)>> {
    let model = bench.certified()?;
    let context = bench.encode(&model)?;
    let d = bench.dynamics().config().state_dim;
    let mut timed = Vec::new();
    for &states in cases {
        let x0 = bench.states(states);
        // One step first: how many fit in the budget (and a warm-up).
        let start = Instant::now();
        model.rollout(&context, &x0, 1)?;
        let one = start.elapsed().as_secs_f64();
        let steps = ((budget / one.max(1e-9)) as usize).clamp(1, max_steps);
        let start = Instant::now();
        let rollouts = model.rollout(&context, &x0, steps)?;
        let seconds = start.elapsed().as_secs_f64();
        ensure!(
            rollouts.iter().all(|r| r.certificate.holds()),
            "a certificate of ours failed at {key} with {states} states"
        );
        eprintln!(
            "ours {key}: {states} states x {steps} steps in {seconds:.2} s ({:.0} state-steps/s)",
            (states * steps) as f64 / seconds
        );
        debug_assert_eq!(x0.len(), states * d);
        timed.push((SetupCase { states, steps, x0 }, Ours { steps, seconds }));
    }
    Ok(timed)
}

/// Writes `<key>-dynamics.json`, `<key>-lyapunov.json` and `<key>-rollout.json`.
pub(crate) fn write_setup(
    dir: &Path,
    key: &str,
    bench: &GammaBench,
    cases: &[(SetupCase, Ours)],
) -> Result<()> {
    let lyapunov = bench.lyapunov();
    ensure!(
        lyapunov.config().quadratic_rank == 0,
        "the PyTorch reference has V without a quadratic part"
    );
    write_tensors(
        &dir.join(format!("{key}-dynamics.json")),
        key,
        named_parameters(bench.dynamics()),
    )?;
    write_tensors(
        &dir.join(format!("{key}-lyapunov.json")),
        key,
        named_parameters(&lyapunov.net),
    )?;
    let config = bench.dynamics().config();
    let model = ModelShape {
        d_model: config.d_model,
        n_layer: config.n_layer,
        n_head: config.n_head,
        context: config.max_context,
    };
    let config = CertifyConfig::default();
    let warp = lyapunov.warp();
    let (context_x, context_y) = bench.context();
    let setup = Setup {
        model,
        state_dim: bench.dynamics().config().state_dim,
        pairs: bench.pairs(),
        context_x: context_x.to_vec(),
        context_y: context_y.to_vec(),
        warp: Warp {
            c: warp.c,
            delta: warp.delta,
            eps: warp.eps,
        },
        beta: GAMMA_BETA,
        margin: config.margin,
        tolerance: config.tolerance,
        max_iterations: config.max_iterations,
        halvings: config.bisection_steps(),
        itp_kappa1: ITP_KAPPA1,
        itp_n0: ITP_N0,
        cases: cases
            .iter()
            .map(|(case, _)| SetupCase {
                states: case.states,
                steps: case.steps,
                x0: case.x0.clone(),
            })
            .collect(),
    };
    let path = dir.join(format!("{key}-rollout.json"));
    std::fs::write(&path, serde_json::to_vec(&setup)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Runs the script on the setups `keys` in `dir` in `forms` and parses what it prints.
pub(crate) fn run_python(
    args: &Args,
    dir: &Path,
    keys: &[&str],
    threads: usize,
    forms: &str,
) -> Result<PythonReport> {
    let output = Command::new(&args.python)
        .arg(workspace_root().join(SCRIPT))
        .arg("--weights-dir")
        .arg(dir)
        .args(["--sizes", &keys.join(",")])
        .args(["--threads", &threads.to_string()])
        .args(["--budget", &args.budget.to_string()])
        .args(["--keep", &KEEP.to_string()])
        .args(["--forms", forms])
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("cannot run `{}`", args.python.display()))?;
    script_succeeded(&args.python, SCRIPT, output.status)?;
    serde_json::from_slice(&output.stdout)
        .with_context(|| format!("{SCRIPT} printed JSON this version does not read"))
}

/// One size's cases: rates, ratios and the agreement of each form with ours.
fn compare_size(
    size: StepSize,
    bench: &GammaBench,
    ours: Vec<(SetupCase, Ours)>,
    theirs: &PythonSize,
) -> Result<SizeReport> {
    let model = bench.certified()?;
    let context = bench.encode(&model)?;
    let mut cases = Vec::new();
    for ((case, ours), python) in ours.into_iter().zip(&theirs.cases) {
        ensure!(python.states == case.states, "{SCRIPT}: cases out of order");
        let ours_rate = (case.states * ours.steps) as f64 / ours.seconds;
        let mut forms = Vec::new();
        for (form, result) in &python.forms {
            let disagreement = if form == BISECTION {
                step_disagreement(&model, &context, &result.trajectories, result.steps)?
            } else {
                check_agreement(&model, &context, &result.trajectories, result.steps).with_context(
                    || {
                        format!(
                            "{} with {} states: the {form} PyTorch rollouts are not ours",
                            size.key, case.states
                        )
                    },
                )?
            };
            let rate = (result.states_run * result.steps) as f64 / result.seconds;
            forms.push(FormReport {
                form: form.clone(),
                states: result.states_run,
                steps: result.steps,
                seconds: result.seconds,
                rate,
                speedup: ours_rate / rate,
                disagreement,
            });
        }
        cases.push(CaseReport {
            states: case.states,
            steps: ours.steps,
            ours_seconds: ours.seconds,
            ours_rate,
            forms,
        });
    }
    Ok(SizeReport {
        size: size.key.to_owned(),
        d_model: size.d_model,
        n_layer: size.n_layer,
        n_head: size.n_head,
        context: size.context,
        cases,
    })
}

/// How far two sets of trajectories are apart over the steps both have.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Disagreement {
    /// The largest difference of a coordinate, relative to the largest coordinate.
    pub largest: f64,
    /// The share of states (after `x_0`) with a coordinate further apart than [`AGREEMENT`]
    /// of the largest coordinate.
    pub states_apart: f64,
}

/// [`Disagreement`] of `ours`, trajectories of `ours_steps + 1` states of `d` values, and
/// `theirs`, of `their_steps + 1`: the same number of trajectories.
pub fn trajectory_disagreement(
    ours: &[f32],
    ours_steps: usize,
    theirs: &[f32],
    their_steps: usize,
    d: usize,
) -> Result<Disagreement> {
    let (ours_len, their_len) = ((ours_steps + 1) * d, (their_steps + 1) * d);
    ensure!(
        ours.len().is_multiple_of(ours_len)
            && theirs.len().is_multiple_of(their_len)
            && ours.len() / ours_len == theirs.len() / their_len,
        "{} and {} values are not the same number of trajectories",
        ours.len(),
        theirs.len()
    );
    let common = ours_len.min(their_len);
    let pairs = || {
        ours.chunks(ours_len)
            .zip(theirs.chunks(their_len))
            .flat_map(move |(a, b)| a[d..common].chunks(d).zip(b[d..common].chunks(d)))
    };
    let scale = pairs()
        .flat_map(|(a, b)| a.iter().chain(b))
        .map(|&v| f64::from(v).abs())
        .fold(0.0, f64::max);
    let scale = if scale > 0.0 { scale } else { 1.0 };
    let (mut largest, mut apart, mut states) = (0f64, 0usize, 0usize);
    for (a, b) in pairs() {
        let difference = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| match (x.is_finite(), y.is_finite()) {
                (true, true) => (f64::from(x) - f64::from(y)).abs() / scale,
                _ => f64::INFINITY,
            })
            .fold(0.0, f64::max);
        largest = largest.max(difference);
        apart += (difference > AGREEMENT) as usize;
        states += 1;
    }
    Ok(Disagreement {
        largest,
        states_apart: apart as f64 / states.max(1) as f64,
    })
}

/// Our certified step from every state of `theirs` (trajectories of `steps + 1` states) against
/// their next state ([`trajectory_disagreement`] of the two), an error when more than
/// [`STATES_APART`] of the states are apart.
///
/// One step at a time, because whole trajectories drift apart by rounding: where `V(g G(x))`
/// lies within rounding of the target at a midpoint, the two halve the other way, and along a
/// direction the certified map does not contract such differences add up over the steps.
pub fn check_agreement(
    model: &CertifiedModel<'_>,
    context: &EncodedContext,
    theirs: &[f32],
    steps: usize,
) -> Result<Disagreement> {
    let found = step_disagreement(model, context, theirs, steps)?;
    ensure!(
        found.states_apart <= STATES_APART,
        "{:.1}% of the states differ by more than {AGREEMENT:.0e} of the largest coordinate \
         (up to {:.2e}), more than the {:.0}% that halvings decided the other way by rounding \
         explain: the two do not compute the same certified step",
        100.0 * found.states_apart,
        found.largest,
        100.0 * STATES_APART
    );
    Ok(found)
}

/// [`trajectory_disagreement`] of our certified step from every state of `theirs` and their
/// next state.
fn step_disagreement(
    model: &CertifiedModel<'_>,
    context: &EncodedContext,
    theirs: &[f32],
    steps: usize,
) -> Result<Disagreement> {
    let d = model.dim();
    let len = (steps + 1) * d;
    ensure!(
        len > 0 && theirs.len().is_multiple_of(len),
        "{} values are not trajectories of {} states",
        theirs.len(),
        steps + 1
    );
    let mut ours = theirs.to_vec();
    for (trajectory, mine) in theirs.chunks(len).zip(ours.chunks_mut(len)) {
        let next = model.gamma(context, &trajectory[..steps * d])?.next_states;
        mine[d..].copy_from_slice(&next);
    }
    trajectory_disagreement(&ours, steps, theirs, steps, d)
}

/// The tables: a row per case, ours and each PyTorch form in state-steps per second.
fn render(report: &Report) -> String {
    let mut out = format!(
        "Certified rollouts, state-steps per second ({} threads, {} backend, torch {}); {}\n",
        report.threads,
        report.backend,
        report.torch_version,
        report.machine.summary()
    );
    for size in &report.sizes {
        out += &format!(
            "\n{} ({}, {}, {}), context {}\n\n| states | steps | ours | plain (states x steps) | cached (states x steps) | cached, bisection | ours / plain | ours / cached | ours / bisection | states apart |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
            size.size, size.d_model, size.n_layer, size.n_head, size.context
        );
        for case in &size.cases {
            let form = |name: &str| case.forms.iter().find(|f| f.form == name);
            let cell = |f: Option<&FormReport>| {
                f.map_or("-".into(), |f| {
                    format!("{:.0} ({} x {})", f.rate, f.states, f.steps)
                })
            };
            let ratio =
                |f: Option<&FormReport>| f.map_or("-".into(), |f| format!("{:.2}x", f.speedup));
            // Over the forms checked against ours (the bisection's points are others).
            let worst = case
                .forms
                .iter()
                .filter(|f| f.form != BISECTION)
                .map(|f| f.disagreement.states_apart)
                .fold(0.0, f64::max);
            out += &format!(
                "| {} | {} | {:.0} | {} | {} | {} | {} | {} | {} | {:.1}% |\n",
                case.states,
                case.steps,
                case.ours_rate,
                cell(form("plain")),
                cell(form("cached")),
                cell(form(BISECTION)),
                ratio(form("plain")),
                ratio(form("cached")),
                ratio(form(BISECTION)),
                100.0 * worst,
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use lilad_icl_transformer::InContextTransformerConfig;
    use lilad_lyapunov::LyapunovConfig;

    fn tiny(output_dim: usize) -> InContextTransformerConfig {
        InContextTransformerConfig::new(2, output_dim)
            .with_d_model(16)
            .with_n_layer(2)
            .with_n_head(2)
            .with_max_context(8)
    }

    /// The gamma benchmark on `tiny` models, `G`'s head bias moved by `shift`.
    fn bench(shift: f32) -> GammaBench {
        let device = BackendKind::Flex.device();
        let mut g = tiny(2).init_seeded(3, &device);
        if let Some(bias) = g.head.bias.take() {
            g.head.bias = Some(Param::from_tensor(bias.val().add_scalar(shift)));
        }
        let v = LyapunovConfig::new(tiny(1)).init_seeded(3, &device);
        GammaBench::with_models(g, v, 8)
    }

    fn rollouts(bench: &GammaBench) -> Vec<f32> {
        let model = bench.certified().unwrap();
        let context = bench.encode(&model).unwrap();
        model
            .rollout(&context, &bench.states(16), 20)
            .unwrap()
            .into_iter()
            .flat_map(|r| r.states)
            .collect()
    }

    #[test]
    fn the_agreement_check_fails_when_one_weight_is_perturbed() {
        let ours = bench(0.0);
        let (model, theirs) = (ours.certified().unwrap(), rollouts(&ours));
        let context = ours.encode(&model).unwrap();
        let same = check_agreement(&model, &context, &theirs, 20).unwrap();
        assert_eq!((same.largest, same.states_apart), (0.0, 0.0));
        // The rollouts of models with one bias of G's head moved by 1e-3.
        let perturbed = rollouts(&bench(1e-3));
        let err = check_agreement(&model, &context, &perturbed, 20).unwrap_err();
        assert!(err.to_string().contains("do not compute the same"), "{err}");
        // Rounding-sized noise (one f32 step of each value) passes.
        let rounded: Vec<f32> = theirs.iter().map(|v| v.next_up()).collect();
        let found = check_agreement(&model, &context, &rounded, 20).unwrap();
        assert!(found.states_apart <= STATES_APART, "{found:?}");
    }

    #[test]
    fn trajectories_of_other_lengths_compare_over_the_steps_both_did() {
        // Two trajectories of 1-dimensional states: ours 3 steps, theirs 1 step.
        let ours = [1.0, 0.5, 0.25, 0.125, 2.0, 1.0, 0.5, 0.25];
        let theirs = [1.0, 0.5, 2.0, 1.0];
        let found = trajectory_disagreement(&ours, 3, &theirs, 1, 1).unwrap();
        assert_eq!((found.largest, found.states_apart), (0.0, 0.0));
        // One of the two compared states is 0.1 off, relative to the largest coordinate 1.1.
        let off = [1.0, 0.5, 2.0, 1.1];
        let found = trajectory_disagreement(&ours, 3, &off, 1, 1).unwrap();
        assert!((found.largest - 0.1 / 1.1).abs() < 1e-6, "{found:?}");
        assert_eq!(found.states_apart, 0.5);
        assert!(trajectory_disagreement(&ours, 3, &theirs[..3], 1, 1).is_err());
        let nan = [1.0, f32::NAN, 2.0, 1.0];
        let found = trajectory_disagreement(&ours, 3, &nan, 1, 1).unwrap();
        assert_eq!((found.largest, found.states_apart), (f64::INFINITY, 0.5));
    }
}
