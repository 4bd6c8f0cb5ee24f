//! Table 1: our evaluations beside the paper's numbers, as Markdown, CSV and JSON.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use lilad_dataset::{BootstrapConfig, Comparison, Evaluation, Summary, compare};
use serde::{Deserialize, Serialize};

use crate::files::write_atomic;
use crate::method::{Column, MethodId};

/// The paper's name of a builtin system.
pub fn paper_system_name(system: &str) -> String {
    match system {
        "sp" => "SP".into(),
        "dp" => "DP".into(),
        "mg" => "MG".into(),
        "seir" => "SEIR".into(),
        "pde" => "PDE-SM".into(),
        other => other.to_uppercase(),
    }
}

/// The paper's Table 1 as kept in `data/paper-table1.json`.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct PaperTable {
    /// Where the numbers come from.
    pub source: String,
    /// Column titles.
    pub methods: Vec<String>,
    /// Per system: dim and `[mean, std]` per method, `null` where not reported.
    pub systems: BTreeMap<String, PaperRow>,
}

/// One system of the paper's table.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct PaperRow {
    /// State dimension.
    pub dim: usize,
    /// MAE `[mean, std]` per method.
    #[serde(rename = "MAE")]
    pub mae: Vec<Option<[f64; 2]>>,
    /// RMSE `[mean, std]` per method.
    #[serde(rename = "RMSE")]
    pub rmse: Vec<Option<[f64; 2]>>,
}

/// The paper's Table 1 as `data/paper-table1.json` holds it, compiled in. The crate includes it
/// from `crates/experiments/data/`, a symbolic link to the repository's file, so a packaged
/// crate carries it (as `lilad-systems` carries its systems).
const PAPER_TABLE: &str = include_str!("../data/paper-table1.json");

impl PaperTable {
    /// The paper's table, compiled in (`data/paper-table1.json`).
    pub fn builtin() -> Self {
        serde_json::from_str(PAPER_TABLE).expect("data/paper-table1.json is valid")
    }

    /// Reads a copy of the paper's table from `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// The paper's `[mean, std]` for a system, metric and column, if reported.
    pub fn value(&self, system: &str, metric: Metric, method: Column) -> Option<[f64; 2]> {
        let row = self.systems.get(&paper_system_name(system))?;
        let title = method.paper_title()?;
        let column = self.methods.iter().position(|m| m == title)?;
        let values = match metric {
            Metric::Mae => &row.mae,
            Metric::Rmse => &row.rmse,
        };
        values.get(column).copied().flatten()
    }
}

/// A metric of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    /// Mean absolute error.
    Mae,
    /// Root mean square error.
    Rmse,
}

impl Metric {
    /// Row label.
    pub fn name(self) -> &'static str {
        match self {
            Metric::Mae => "MAE",
            Metric::Rmse => "RMSE",
        }
    }

    fn of(self, evaluation: &Evaluation) -> Summary {
        match self {
            Metric::Mae => evaluation.mae,
            Metric::Rmse => evaluation.rmse,
        }
    }
}

/// Every method's evaluations on one protocol, keyed by method (table column): one per training
/// seed, in seed order (a method without training, stable-linear, has the same evaluation under
/// every seed).
pub type SeedEvaluations = BTreeMap<Column, Vec<Evaluation>>;

/// One system's results: every method evaluated on its test protocol.
#[derive(Clone, Debug, Serialize)]
pub struct SystemResults {
    /// System name.
    pub system: String,
    /// State dimension.
    pub dim: usize,
    /// Radius of the "converged" test.
    pub converged_radius: f64,
    /// Training seeds each method was evaluated under.
    pub seeds: usize,
    /// Evaluations, keyed by method, one per seed.
    pub evaluations: SeedEvaluations,
    /// The paired comparisons of the evaluations ([`comparisons`]).
    pub comparisons: Vec<Comparison>,
    /// Methods the paper did not run on this system.
    pub beyond_paper: Vec<Column>,
    /// Ground-truth rollouts of the test protocol that converge, of how many.
    pub truth_converged: (usize, usize),
    /// The same test tasks and contexts from initial states outside the training box.
    pub out_of_box: OutOfBox,
    /// The steps each in-context model trained, keyed by method: what LILAD costs over the
    /// matched ICL, in steps (the wall times are the manifest's, `training_seconds`).
    pub training: BTreeMap<Column, TrainingSteps>,
}

/// The steps an in-context model trained.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainingSteps {
    /// Data-loss steps of `G`, those of the ICL a warm start begins from included (every
    /// seed's: they are the configuration's).
    pub dynamics: u64,
    /// Steps of `V` under each seed (LILAD's warm start, its alternation's `V` phases and the
    /// fit, which may stop early); zero for ICL.
    pub lyapunov: Vec<u64>,
}

impl SystemResults {
    /// The in-box evaluations, each method's seeds pooled.
    pub fn pooled(&self) -> BTreeMap<Column, Evaluation> {
        pooled(&self.evaluations)
    }
}

/// The out-of-box evaluation of one system.
#[derive(Clone, Debug, Serialize)]
pub struct OutOfBox {
    /// The factor the test initial states were scaled by (`[test] ood_scale`).
    pub scale: f64,
    /// The coordinates it scaled (empty: all).
    pub scaled: Vec<String>,
    /// Ground-truth rollouts from the scaled states that converge, of how many.
    pub truth_converged: (usize, usize),
    /// Evaluations, keyed by method, one per seed.
    pub evaluations: SeedEvaluations,
    /// The paired comparisons of the evaluations ([`comparisons`]).
    pub comparisons: Vec<Comparison>,
}

/// Each method's evaluations with its seeds pooled ([`Evaluation::pooled`]).
pub fn pooled(evaluations: &SeedEvaluations) -> BTreeMap<Column, Evaluation> {
    evaluations
        .iter()
        .map(|(&method, seeds)| (method, Evaluation::pooled(seeds)))
        .collect()
}

/// The ICL the comparisons among `columns` are against: the matched ICL where it is there
/// (its `G` trained as long as LILAD's), the short ICL otherwise.
pub fn reference_icl(columns: &[Column]) -> Column {
    if columns.contains(&Column::IclMatched) {
        Column::IclMatched
    } else {
        Column::Icl
    }
}

/// The pairs a table compares, `(A, B)` for "A against B", of those among `columns`, with
/// `R` the [`reference_icl`]: every other method against `R` (the short ICL too, which is
/// what the extra steps of `G` give), LILAD against every method but the short ICL (whose
/// `G` trained less), and two diagnostics: LILAD's `G` uncertified against `R` (what the
/// Lyapunov term did to `G`) and LILAD against it (what the certificate costs or gains).
pub fn comparison_pairs(columns: &[Column]) -> Vec<(Column, Column)> {
    let reference = reference_icl(columns);
    let mut pairs: Vec<(Column, Column)> = Vec::new();
    for m in MethodId::ALL.map(Column::from) {
        if m != reference {
            pairs.push((m, reference));
        }
    }
    for m in MethodId::ALL.map(Column::from) {
        if ![Column::Icl, Column::IclMatched, Column::Lilad].contains(&m) {
            pairs.push((Column::Lilad, m));
        }
    }
    pairs.push((Column::LiladUncertified, reference));
    pairs.push((Column::Lilad, Column::LiladUncertified));
    pairs.retain(|(a, b)| columns.contains(a) && columns.contains(b));
    pairs
}

/// The paired comparisons of [`comparison_pairs`] among the methods evaluated.
pub fn comparisons(
    evaluations: &SeedEvaluations,
    columns: &[Column],
    bootstrap: &BootstrapConfig,
) -> Result<Vec<Comparison>> {
    comparison_pairs(columns)
        .into_iter()
        .filter_map(|(a, b)| Some((evaluations.get(&a)?, evaluations.get(&b)?)))
        .map(|(a, b)| Ok(compare(a, b, bootstrap)?))
        .collect()
}

/// What LILAD's certificates say over one evaluation's rollouts.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CertificateSummary {
    /// Rollouts whose certificate holds.
    pub certified: usize,
    /// Rollouts.
    pub rollouts: usize,
    /// Steps that end outside the certificate's band and were attenuated (`gamma < 1`).
    pub attenuated_outside_band: usize,
    /// Steps that end outside the certificate's band.
    pub outside_band: usize,
    /// Rollouts whose certificate was re-checked on `V` in `f64` (`--recheck f64`).
    pub rechecked: usize,
    /// Of those, the rollouts whose `f64` verdict differs from the `f32` one.
    pub recheck_differs: usize,
}

impl CertificateSummary {
    /// The summary of the certificates in an evaluation's rollout details (zero rollouts
    /// without any).
    pub fn of(evaluation: &Evaluation) -> Self {
        let mut summary = Self::default();
        for rollout in &evaluation.rollouts {
            let Some(details) = &rollout.details else {
                continue;
            };
            let certificate = &details["certificate"];
            let count = |field: &str| certificate[field].as_u64().unwrap_or(0) as usize;
            summary.rollouts += 1;
            summary.certified += details["certified"].as_bool().unwrap_or(false) as usize;
            summary.attenuated_outside_band += count("attenuated_outside_band");
            summary.outside_band += count("steps") - count("band_steps");
            if let Some(f32_certified) = details["f32_certified"].as_bool() {
                summary.rechecked += 1;
                summary.recheck_differs +=
                    usize::from(Some(f32_certified) != details["certified"].as_bool());
            }
        }
        summary
    }

    /// The summary over several evaluations' rollouts (one per seed).
    pub fn of_seeds(evaluations: &[Evaluation]) -> Self {
        evaluations
            .iter()
            .map(Self::of)
            .fold(Self::default(), |a, b| Self {
                certified: a.certified + b.certified,
                rollouts: a.rollouts + b.rollouts,
                attenuated_outside_band: a.attenuated_outside_band + b.attenuated_outside_band,
                outside_band: a.outside_band + b.outside_band,
                rechecked: a.rechecked + b.rechecked,
                recheck_differs: a.recheck_differs + b.recheck_differs,
            })
    }

    /// Share of the steps outside the band that were attenuated.
    pub fn attenuated_share(&self) -> f64 {
        self.attenuated_outside_band as f64 / self.outside_band.max(1) as f64
    }
}

/// `mean ± std` to three significant digits (`diverged` for a non-finite mean).
pub fn format_summary(s: Summary) -> String {
    if s.mean.is_finite() {
        format!("{} ± {}", significant(s.mean), significant(s.std))
    } else {
        "diverged".into()
    }
}

/// Three significant digits, like the paper.
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    if v.abs() >= 1e4 || v.abs() < 1e-4 {
        format!("{v:.2e}")
    } else {
        format!("{v:.digits$}")
    }
}

/// The Markdown table: for each system and metric, ours (and the paper's in parentheses), the
/// best of ours in bold; then the converged shares.
pub fn markdown(results: &[SystemResults], paper: &PaperTable, methods: &[Column]) -> String {
    let mut out = String::new();
    let header: Vec<&str> = methods.iter().map(|m| m.title()).collect();
    let _ = writeln!(out, "| Env | dim | Metric | {} |", header.join(" | "));
    let _ = writeln!(out, "|---|---|---|{}", "---|".repeat(methods.len()));
    for system in results {
        let pooled = system.pooled();
        for metric in [Metric::Mae, Metric::Rmse] {
            let best = best_mean(&pooled, methods, metric);
            let cells: Vec<String> = methods
                .iter()
                .map(|&m| {
                    let Some(evaluation) = pooled.get(&m) else {
                        return "—".into();
                    };
                    let summary = metric.of(evaluation);
                    let mut cell = format_summary(summary);
                    if summary.mean == best && !m.is_diagnostic() {
                        cell = format!("**{cell}**");
                    }
                    if let Some(spread) = seed_spread(&system.evaluations[&m], metric) {
                        cell.push(' ');
                        cell.push_str(&spread);
                    }
                    match paper.value(&system.system, metric, m) {
                        Some([mean, std]) => {
                            let _ = write!(cell, " (paper {mean} ± {std})");
                        }
                        None if system.beyond_paper.contains(&m) => {
                            cell.push_str(" (beyond the paper)");
                        }
                        None => {}
                    }
                    cell
                })
                .collect();
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} |",
                paper_system_name(&system.system),
                system.dim,
                metric.name(),
                cells.join(" | ")
            );
        }
    }
    let _ = writeln!(
        out,
        "\nShare of the rollouts that end within the system's converged radius of the origin:\n"
    );
    let _ = writeln!(out, "| Env | radius | {} |", header.join(" | "));
    let _ = writeln!(out, "|---|---|{}", "---|".repeat(methods.len()));
    for system in results {
        let pooled = system.pooled();
        let cells: Vec<String> = methods
            .iter()
            .map(|m| pooled.get(m).map_or("—".into(), converged_cell))
            .collect();
        let _ = writeln!(
            out,
            "| {} | {} | {} |",
            paper_system_name(&system.system),
            system.converged_radius,
            cells.join(" | ")
        );
    }
    certificates_markdown(&mut out, results);
    training_markdown(&mut out, results, methods);
    out_of_box_markdown(&mut out, results, methods);
    comparisons_markdown(&mut out, results);
    out
}

/// The steps of each in-context model: `G`'s data-loss steps, and `V`'s (the mean over seeds).
fn training_markdown(out: &mut String, results: &[SystemResults], methods: &[Column]) {
    let columns: Vec<Column> = methods
        .iter()
        .copied()
        .filter(|m| results.iter().any(|r| r.training.contains_key(m)))
        .collect();
    if columns.is_empty() {
        return;
    }
    let header: Vec<String> = columns
        .iter()
        .map(|m| match m {
            Column::Lilad => format!("{} (G; V)", m.title()),
            _ => m.title().to_string(),
        })
        .collect();
    let _ = writeln!(
        out,
        "\nTraining steps of the in-context models: data-loss steps of `G`, and for LILAD the \
         steps of `V` (mean over seeds; the wall times are in `manifest.json`):\n"
    );
    let _ = writeln!(out, "| Env | {} |", header.join(" | "));
    let _ = writeln!(out, "|---|{}", "---|".repeat(columns.len()));
    for system in results {
        let cells: Vec<String> = columns
            .iter()
            .map(|m| match system.training.get(m) {
                None => "—".into(),
                Some(steps) if *m == Column::Lilad => {
                    let seeds = steps.lyapunov.len().max(1) as f64;
                    let v = steps.lyapunov.iter().sum::<u64>() as f64 / seeds;
                    format!("{}; {v:.0}", steps.dynamics)
                }
                Some(steps) => steps.dynamics.to_string(),
            })
            .collect();
        let _ = writeln!(
            out,
            "| {} | {} |",
            paper_system_name(&system.system),
            cells.join(" | ")
        );
    }
}

/// The spread of a method's per-seed means of `metric`, `(seeds min–max)`; `None` for one seed.
fn seed_spread(seeds: &[Evaluation], metric: Metric) -> Option<String> {
    if seeds.len() < 2 {
        return None;
    }
    let means = seeds.iter().map(|e| metric.of(e).mean);
    let (lo, hi) = means.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), m| {
        (lo.min(m), hi.max(m))
    });
    Some(format!("(seeds {}–{})", significant(lo), significant(hi)))
}

/// A relative difference as a signed percentage: two significant digits from 0.01% up to 10%,
/// whole percents above, `+<0.01%` (or `-<0.01%`) for a difference too small to print, `0%` for
/// none.
pub fn percent(v: f64) -> String {
    if !v.is_finite() {
        return if v.is_nan() {
            "n/a".into()
        } else {
            format!("{}∞", if v > 0.0 { "+" } else { "-" })
        };
    }
    let p = 100.0 * v;
    if p == 0.0 {
        "0%".into()
    } else if p.abs() < 0.01 {
        // Not rounded to a zero that reads as no difference at all.
        format!("{}<0.01%", if p > 0.0 { "+" } else { "-" })
    } else if p.abs() < 1.0 {
        format!("{p:+.2}%")
    } else if p.abs() < 10.0 {
        format!("{p:+.1}%")
    } else {
        format!("{p:+.0}%")
    }
}

/// `+2.1% [-3.0%, +7.5%] no different`: a comparison's estimate, interval and verdict.
pub fn comparison_cell(c: &Comparison) -> String {
    format!(
        "{} [{}, {}] {}",
        percent(c.relative),
        percent(c.low),
        percent(c.high),
        c.verdict.word()
    )
}

/// `LILAD vs ICL`, a comparison's row title.
fn comparison_title(c: &Comparison) -> String {
    let title = |name: &str| Column::of_name(name).map_or("?", Column::title);
    format!("{} vs {}", title(&c.method), title(&c.baseline))
}

/// The paired comparisons, one table per protocol: a row per comparison, a column per system.
fn comparisons_markdown(out: &mut String, results: &[SystemResults]) {
    let Some(first) = results.iter().find(|s| !s.comparisons.is_empty()) else {
        return;
    };
    let (seeds, tasks) = (first.comparisons[0].seeds, first.comparisons[0].tasks);
    let confidence = 100.0 * first.comparisons[0].bootstrap.confidence;
    let over = if seeds > 1 {
        format!("{tasks} test tasks and {seeds} training seeds")
    } else {
        format!("{tasks} test tasks")
    };
    let _ = writeln!(
        out,
        "\nPaired comparisons: A's mean MAE over B's, minus one, on the same tasks, contexts and \
         initial states, with a {confidence:.0}% bootstrap interval that resamples the {over}; \
         better or worse only where the interval excludes 0:"
    );
    if seeds < 3 || tasks < 20 {
        // A percentile bootstrap over a handful of tasks covers less than its nominal level,
        // and one seed leaves the training seed's own spread out of the interval.
        let _ = writeln!(
            out,
            "\nWith {over} these intervals are rough: a bootstrap over few tasks covers less \
             than its nominal level{}. `--seeds 3 --test-tasks 50` decides a comparison.",
            if seeds == 1 {
                ", and one training seed leaves out how much the seed alone moves a method"
            } else {
                ""
            }
        );
    }
    type Protocol = fn(&SystemResults) -> &Vec<Comparison>;
    let protocols: [(&str, Protocol); 2] = [
        ("in the box", |s| &s.comparisons),
        ("out of the box", |s| &s.out_of_box.comparisons),
    ];
    let names: Vec<String> = results
        .iter()
        .map(|s| paper_system_name(&s.system))
        .collect();
    for (protocol, of) in protocols {
        let rows: Vec<String> = {
            let mut rows: Vec<String> = Vec::new();
            for system in results {
                for c in of(system) {
                    let title = comparison_title(c);
                    if !rows.contains(&title) {
                        rows.push(title);
                    }
                }
            }
            rows
        };
        if rows.is_empty() {
            continue;
        }
        let _ = writeln!(out, "\n| {protocol} | {} |", names.join(" | "));
        let _ = writeln!(out, "|---|{}", "---|".repeat(names.len()));
        for row in rows {
            let cells: Vec<String> = results
                .iter()
                .map(|system| {
                    of(system)
                        .iter()
                        .find(|c| comparison_title(c) == row)
                        .map_or("—".into(), comparison_cell)
                })
                .collect();
            let _ = writeln!(out, "| {row} | {} |", cells.join(" | "));
        }
    }
}

/// The smallest finite mean of `metric` among the methods (not the diagnostics) of
/// `evaluations`: the one a table prints in bold.
fn best_mean(
    evaluations: &BTreeMap<Column, Evaluation>,
    methods: &[Column],
    metric: Metric,
) -> f64 {
    methods
        .iter()
        .filter(|m| !m.is_diagnostic())
        .filter_map(|m| evaluations.get(m))
        .map(|e| metric.of(e).mean)
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min)
}

/// `k/n` of converged rollouts.
fn converged_cell(evaluation: &Evaluation) -> String {
    let k = evaluation.rollouts.iter().filter(|r| r.converged).count();
    format!("{k}/{}", evaluation.rollouts.len())
}

/// LILAD's certificates in and out of the box.
fn certificates_markdown(out: &mut String, results: &[SystemResults]) {
    let rows: Vec<(String, [CertificateSummary; 2])> = results
        .iter()
        .filter_map(|system| {
            let in_box = system.evaluations.get(&Column::Lilad)?;
            let out_of_box = system.out_of_box.evaluations.get(&Column::Lilad);
            Some((
                paper_system_name(&system.system),
                [
                    CertificateSummary::of_seeds(in_box),
                    out_of_box
                        .map(|e| CertificateSummary::of_seeds(e))
                        .unwrap_or_default(),
                ],
            ))
        })
        .collect();
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "\nLILAD's certificates: rollouts certified, and the share of the steps outside the \
         band `{{V <= B}}` that the certificate attenuated (`gamma < 1`):\n"
    );
    let _ = writeln!(
        out,
        "| Env | certified | attenuated | certified (out of the box) | attenuated (out of the box) |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|");
    for (name, [in_box, out_of_box]) in &rows {
        let cell = |c: CertificateSummary| {
            if c.rollouts == 0 {
                ["—".to_string(), "—".to_string()]
            } else {
                [
                    format!("{}/{}", c.certified, c.rollouts),
                    format!("{:.1}%", 100.0 * c.attenuated_share()),
                ]
            }
        };
        let [a, b] = cell(*in_box);
        let [c, d] = cell(*out_of_box);
        let _ = writeln!(out, "| {name} | {a} | {b} | {c} | {d} |");
    }
    let summaries = rows.iter().flat_map(|(_, cells)| cells);
    let rechecked: usize = summaries.clone().map(|c| c.rechecked).sum();
    let differs: usize = summaries.map(|c| c.recheck_differs).sum();
    if rechecked > 0 {
        let _ = writeln!(
            out,
            "\nThe certificates rest on `V` re-evaluated in `f64`; the `f32` verdict differs on \
             {differs} of {rechecked} rollouts."
        );
    }
}

/// The out-of-box table: MAE, converged and diverged rollouts of every method.
fn out_of_box_markdown(out: &mut String, results: &[SystemResults], methods: &[Column]) {
    if results.iter().all(|s| s.out_of_box.evaluations.is_empty()) {
        return;
    }
    let header: Vec<&str> = methods.iter().map(|m| m.title()).collect();
    let _ = writeln!(
        out,
        "\nOut of the training box: the same test tasks and contexts, rolled out from the test \
         initial states scaled by `ood_scale` (MAE against the ground truth from those states; \
         converged: ends within the radius; diverged: leaves the floating-point range or ends \
         farther out than it started):\n"
    );
    let _ = writeln!(
        out,
        "| Env | scale | truth converged | | {} |",
        header.join(" | ")
    );
    let _ = writeln!(out, "|---|---|---|---|{}", "---|".repeat(methods.len()));
    for system in results {
        let ood = &system.out_of_box;
        if ood.evaluations.is_empty() {
            continue;
        }
        let pooled = pooled(&ood.evaluations);
        let best = best_mean(&pooled, methods, Metric::Mae);
        let row = |cell: &dyn Fn(Column, &Evaluation) -> String| {
            let cells: Vec<String> = methods
                .iter()
                .map(|&m| pooled.get(&m).map_or("—".into(), |e| cell(m, e)))
                .collect();
            cells.join(" | ")
        };
        let scale = if ood.scaled.is_empty() {
            format!("{}", ood.scale)
        } else {
            format!("{} ({})", ood.scale, ood.scaled.join(", "))
        };
        let (k, n) = ood.truth_converged;
        let lines = [
            (
                "MAE",
                row(&|m, e| {
                    let mut cell = format_summary(e.mae);
                    if e.mae.mean == best && !m.is_diagnostic() {
                        cell = format!("**{cell}**");
                    }
                    if let Some(spread) = seed_spread(&ood.evaluations[&m], Metric::Mae) {
                        cell.push(' ');
                        cell.push_str(&spread);
                    }
                    cell
                }),
            ),
            ("converged", row(&|_, e| converged_cell(e))),
            (
                "diverged",
                row(&|_, e| format!("{}/{}", e.diverged, e.rollouts.len())),
            ),
        ];
        for (i, (label, cells)) in lines.iter().enumerate() {
            let (env, scale, truth) = if i == 0 {
                (
                    paper_system_name(&system.system),
                    scale.clone(),
                    format!("{k}/{n}"),
                )
            } else {
                (String::new(), String::new(), String::new())
            };
            let _ = writeln!(out, "| {env} | {scale} | {truth} | {label} | {cells} |");
        }
    }
}

/// The CSV table: one row per protocol (`in_box`, `out_of_box`), system, metric and method
/// (the mean and std over every seed's rollouts, the smallest and largest per-seed mean), then
/// one row per paired comparison (metric `MAE relative`: the method against `baseline`).
pub fn csv(results: &[SystemResults], paper: &PaperTable, methods: &[Column]) -> Result<String> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record(CSV_HEADER)?;
    for system in results {
        let protocols = [
            ("in_box", &system.evaluations, &system.comparisons),
            (
                "out_of_box",
                &system.out_of_box.evaluations,
                &system.out_of_box.comparisons,
            ),
        ];
        for (protocol, evaluations, comparisons) in protocols {
            let pooled = pooled(evaluations);
            let row = CsvRow {
                protocol,
                system,
                paper,
            };
            for metric in [Metric::Mae, Metric::Rmse] {
                for &m in methods {
                    if let Some(evaluation) = pooled.get(&m) {
                        let seeds = &evaluations[&m];
                        writer.write_record(row.method(metric, m, evaluation, seeds))?;
                    }
                }
            }
            for c in comparisons.iter() {
                writer.write_record(row.comparison(c))?;
            }
        }
    }
    Ok(String::from_utf8(writer.into_inner()?)?)
}

/// The CSV table's columns.
const CSV_HEADER: [&str; 19] = [
    "protocol",
    "system",
    "dim",
    "metric",
    "method",
    "mean",
    "std",
    "paper_mean",
    "paper_std",
    "converged_share",
    "diverged",
    "seeds",
    "seed_mean_min",
    "seed_mean_max",
    "baseline",
    "relative",
    "low",
    "high",
    "verdict",
];

/// The columns a CSV row of one protocol and system starts with.
struct CsvRow<'a> {
    protocol: &'static str,
    system: &'a SystemResults,
    paper: &'a PaperTable,
}

impl CsvRow<'_> {
    /// The first three columns.
    fn start(&self) -> Vec<String> {
        vec![
            self.protocol.to_string(),
            self.system.system.clone(),
            self.system.dim.to_string(),
        ]
    }

    /// A method's row: its mean and std over every seed's rollouts, the paper's beside it (the
    /// paper reports only the in-box protocol), the smallest and largest per-seed mean.
    fn method(
        &self,
        metric: Metric,
        m: Column,
        evaluation: &Evaluation,
        seeds: &[Evaluation],
    ) -> Vec<String> {
        let summary = metric.of(evaluation);
        let paper_value = (self.protocol == "in_box")
            .then(|| self.paper.value(&self.system.system, metric, m))
            .flatten();
        let seed_means: Vec<f64> = seeds.iter().map(|e| metric.of(e).mean).collect();
        let extreme = |f: fn(f64, f64) -> f64, start: f64| {
            seed_means.iter().copied().fold(start, f).to_string()
        };
        let mut record = self.start();
        record.extend([
            metric.name().to_string(),
            m.to_string(),
            summary.mean.to_string(),
            summary.std.to_string(),
            paper_value.map_or(String::new(), |v| v[0].to_string()),
            paper_value.map_or(String::new(), |v| v[1].to_string()),
            evaluation.converged_share.to_string(),
            evaluation.diverged.to_string(),
            seed_means.len().to_string(),
            extreme(f64::min, f64::INFINITY),
            extreme(f64::max, f64::NEG_INFINITY),
        ]);
        record.extend(std::iter::repeat_n(String::new(), 5));
        record
    }

    /// A paired comparison's row (metric `MAE relative`: the method against `baseline`).
    fn comparison(&self, c: &Comparison) -> Vec<String> {
        let mut record = self.start();
        record.extend(["MAE relative".to_string(), c.method.clone()]);
        record.extend(std::iter::repeat_n(String::new(), 6));
        record.extend([
            c.seeds.to_string(),
            String::new(),
            String::new(),
            c.baseline.clone(),
            c.relative.to_string(),
            c.low.to_string(),
            c.high.to_string(),
            c.verdict.word().to_string(),
        ]);
        record
    }
}

/// Writes `<root>/table1.md`, `table1.csv` and `table1.json` (every rollout's errors, each
/// certificate) from the systems finished so far, each atomically.
pub fn write_tables(
    root: &Path,
    results: &[SystemResults],
    paper: &PaperTable,
    methods: &[Column],
) -> Result<()> {
    write_atomic(
        &root.join("table1.md"),
        markdown(results, paper, methods).as_bytes(),
    )?;
    write_atomic(
        &root.join("table1.csv"),
        csv(results, paper, methods)?.as_bytes(),
    )?;
    let json = serde_json::json!({
        "paper_source": paper.source,
        "metrics": "MAE and RMSE per rollout over steps 1..=horizon and all coordinates; mean and population std over tasks x initial states",
        "systems": results,
    });
    write_atomic(
        &root.join("table1.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lilad_dataset::RolloutScore;

    fn evaluation(method: &str, maes: &[f64]) -> Evaluation {
        let rollouts: Vec<RolloutScore> = maes
            .iter()
            .enumerate()
            .map(|(i, &mae)| RolloutScore {
                task: i,
                initial_state: 0,
                mae,
                rmse: 2.0 * mae,
                final_norm: mae,
                converged: mae < 0.05,
                diverged: false,
                details: None,
            })
            .collect();
        let rmses: Vec<f64> = maes.iter().map(|m| 2.0 * m).collect();
        Evaluation {
            method: method.into(),
            system: "sp".into(),
            mae: Summary::of(maes),
            rmse: Summary::of(&rmses),
            converged_share: rollouts.iter().filter(|r| r.converged).count() as f64
                / rollouts.len() as f64,
            diverged: rollouts.iter().filter(|r| r.diverged).count(),
            rollouts,
        }
    }

    fn paper() -> PaperTable {
        PaperTable::builtin()
    }

    #[test]
    fn the_paper_table_reads_back_its_own_numbers() {
        let paper = paper();
        assert_eq!(
            paper.value("sp", Metric::Mae, Column::Lilad),
            Some([0.004, 0.020])
        );
        assert_eq!(
            paper.value("dp", Metric::Rmse, Column::StableLinear),
            Some([0.42, 0.25])
        );
        assert_eq!(paper.value("pde", Metric::Mae, Column::Maml), None);
    }

    #[test]
    fn the_best_mean_is_bold_and_the_paper_is_beside_ours() {
        let mut evaluations = BTreeMap::new();
        evaluations.insert(Column::Icl, vec![evaluation("icl", &[0.1, 0.3])]);
        evaluations.insert(Column::Lilad, vec![evaluation("lilad", &[0.01, 0.03])]);
        let results = vec![SystemResults {
            system: "sp".into(),
            dim: 2,
            converged_radius: 0.1,
            seeds: 1,
            evaluations,
            comparisons: vec![],
            beyond_paper: vec![],
            training: BTreeMap::new(),
            truth_converged: (2, 2),
            out_of_box: OutOfBox {
                scale: 2.5,
                scaled: vec![],
                truth_converged: (2, 2),
                evaluations: BTreeMap::new(),
                comparisons: vec![],
            },
        }];
        let md = markdown(&results, &paper(), &[Column::Icl, Column::Lilad]);
        let mae_row = md.lines().find(|l| l.contains("| MAE |")).unwrap();
        assert_eq!(
            mae_row,
            "| SP | 2 | MAE | 0.200 ± 0.100 (paper 0.018 ± 0.068) | **0.0200 ± 0.0100** (paper 0.004 ± 0.02) |"
        );
        assert!(md.contains("| SP | 0.1 | 0/2 | 2/2 |"), "{md}");
        let csv = csv(&results, &paper(), &[Column::Icl, Column::Lilad]).unwrap();
        assert_eq!(csv.lines().count(), 1 + 4);
        assert!(
            csv.contains("in_box,sp,2,MAE,lilad,0.02,0.01,0.004,0.02,1,0"),
            "{csv}"
        );
    }

    /// A LILAD evaluation whose rollouts carry certificates: `attenuated` of `outside` steps
    /// outside the band each, one rollout uncertified.
    fn certified(maes: &[f64], attenuated: u64, outside: u64) -> Evaluation {
        let mut e = evaluation("lilad", maes);
        for (i, rollout) in e.rollouts.iter_mut().enumerate() {
            rollout.details = Some(serde_json::json!({
                "certified": i != 0,
                "certificate": {
                    "steps": outside + 5,
                    "band_steps": 5,
                    "attenuated_outside_band": attenuated,
                },
            }));
        }
        e
    }

    #[test]
    fn the_certificates_and_the_out_of_box_table_are_reported() {
        let mut in_box = BTreeMap::new();
        in_box.insert(Column::Icl, vec![evaluation("icl", &[0.1, 0.3])]);
        in_box.insert(Column::Lilad, vec![certified(&[0.01, 0.03], 1, 10)]);
        let mut out = BTreeMap::new();
        let mut icl = evaluation("icl", &[f64::INFINITY, 0.3]);
        icl.rollouts[0].diverged = true;
        icl.diverged = 1;
        out.insert(Column::Icl, vec![icl]);
        out.insert(Column::Lilad, vec![certified(&[0.02, 0.04], 3, 10)]);
        out.insert(
            Column::LiladUncertified,
            vec![evaluation("lilad-uncertified", &[0.01, 0.02])],
        );
        let results = vec![SystemResults {
            system: "sp".into(),
            dim: 2,
            converged_radius: 0.1,
            seeds: 1,
            evaluations: in_box,
            comparisons: vec![],
            beyond_paper: vec![],
            training: BTreeMap::new(),
            truth_converged: (2, 2),
            out_of_box: OutOfBox {
                scale: 2.5,
                scaled: vec![],
                truth_converged: (1, 2),
                evaluations: out,
                comparisons: vec![],
            },
        }];
        let summary = CertificateSummary::of(&results[0].evaluations[&Column::Lilad][0]);
        assert_eq!(
            summary,
            CertificateSummary {
                certified: 1,
                rollouts: 2,
                attenuated_outside_band: 2,
                outside_band: 20,
                rechecked: 0,
                recheck_differs: 0,
            }
        );
        let columns = [Column::Icl, Column::Lilad, Column::LiladUncertified];
        let md = markdown(&results, &paper(), &columns);
        assert!(md.contains("| SP | 1/2 | 10.0% | 1/2 | 30.0% |"), "{md}");
        // ICL's infinite MAE is "diverged"; the diagnostic column is never bold, though its
        // MAE is the smallest.
        assert!(
            md.contains(
                "| SP | 2.5 | 1/2 | MAE | diverged | **0.0300 ± 0.0100** | 0.0150 ± 0.00500 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("|  |  |  | diverged | 1/2 | 0/2 | 0/2 |"),
            "{md}"
        );
        let csv = csv(&results, &paper(), &columns).unwrap();
        // Out of the box: no paper value, ICL's converged share 0 and one diverged rollout.
        assert!(
            csv.contains("out_of_box,sp,2,MAE,icl,inf,NaN,,,0,1,1,inf,inf,,,,,\n"),
            "{csv}"
        );
    }

    /// With the matched ICL evaluated, every comparison with an ICL is with it, and LILAD is
    /// never compared with the short ICL; without it, the short ICL is the reference.
    #[test]
    fn comparisons_are_against_the_matched_icl_where_it_was_evaluated() {
        let all: Vec<Column> = Column::all().collect();
        let pairs = comparison_pairs(&all);
        for (a, b) in &pairs {
            assert_ne!((*a, *b), (Column::Lilad, Column::Icl));
            assert_ne!(*b, Column::Icl, "{a} vs {b}");
        }
        for wanted in [
            (Column::Lilad, Column::IclMatched),
            (Column::LiladUncertified, Column::IclMatched),
            (Column::Icl, Column::IclMatched),
            (Column::Maml, Column::IclMatched),
            (Column::Lilad, Column::Maml),
            (Column::Lilad, Column::LiladUncertified),
        ] {
            assert!(pairs.contains(&wanted), "{wanted:?} in {pairs:?}");
        }
        let short = [Column::Icl, Column::Lilad, Column::LiladUncertified];
        assert_eq!(
            comparison_pairs(&short),
            vec![
                (Column::Lilad, Column::Icl),
                (Column::LiladUncertified, Column::Icl),
                (Column::Lilad, Column::LiladUncertified)
            ]
        );
        assert_eq!(reference_icl(&short), Column::Icl);
        // The short ICL sits beside the paper's ICL; the matched one beside nothing.
        let paper = paper();
        assert!(paper.value("sp", Metric::Mae, Column::Icl).is_some());
        assert!(paper.value("sp", Metric::Mae, Column::IclMatched).is_none());
    }

    /// The training-steps table: `G`'s steps per method, LILAD's `V` steps as the seeds' mean.
    #[test]
    fn the_training_steps_are_a_table_of_their_own() {
        let mut evaluations = SeedEvaluations::new();
        evaluations.insert(Column::Icl, vec![evaluation("icl", &[0.1])]);
        let mut results = vec![SystemResults {
            system: "sp".into(),
            dim: 2,
            converged_radius: 0.1,
            seeds: 2,
            evaluations: evaluations.clone(),
            comparisons: vec![],
            beyond_paper: vec![],
            truth_converged: (1, 1),
            out_of_box: OutOfBox {
                scale: 2.5,
                scaled: vec![],
                truth_converged: (1, 1),
                evaluations,
                comparisons: vec![],
            },
            training: BTreeMap::new(),
        }];
        let steps = |dynamics, lyapunov: &[u64]| TrainingSteps {
            dynamics,
            lyapunov: lyapunov.to_vec(),
        };
        let training = &mut results[0].training;
        training.insert(Column::Icl, steps(4000, &[0, 0]));
        training.insert(Column::IclMatched, steps(5000, &[0, 0]));
        training.insert(Column::Lilad, steps(5000, &[1700, 2000]));
        let columns = [
            Column::Icl,
            Column::IclMatched,
            Column::Lilad,
            Column::LiladUncertified,
        ];
        let md = markdown(&results, &paper(), &columns);
        assert!(
            md.contains("| Env | ICL (short) | ICL (matched) | LILAD (G; V) |\n|---|---|---|---|\n| SP | 4000 | 5000 | 5000; 1850 |"),
            "{md}"
        );
    }
}
