//! The stress sweep's results and tables: every method on the test tasks with the initial states
//! scaled, the contexts shortened or noisy, over a longer horizon
//! ([`lilad_dataset::stress`]); `stress.{md,csv,json}` and `figures/figure3.{png,svg}`.
//!
//! `cargo xtask stress` runs the sweep alone (the models trained or loaded from the cache as
//! `reproduce-table1` does); `reproduce-table1` runs it after each system's table.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
#[cfg(feature = "figures")]
use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_dataset::{
    BootstrapConfig, Comparison, Evaluation, StressAxis, StressSweep, Summary, compare,
};
use serde::Serialize;

use crate::figures::{LineFigure, LinePanel, line_panels};
#[cfg(feature = "figures")]
use crate::files::write_atomic;
use crate::method::Column;
use crate::table::{CertificateSummary, comparison_cell, paper_system_name};

/// Each method's evaluations of a sweep: `[seed][protocol]`, the protocols in the sweep's order.
pub type SweepEvaluations = BTreeMap<Column, Vec<Vec<Evaluation>>>;

/// One system's stress sweep.
#[derive(Clone, Debug, Serialize)]
pub struct StressResults {
    /// System name.
    pub system: String,
    /// Steps of every rollout.
    pub horizon: usize,
    /// The factor of the protocol's horizon.
    pub horizon_factor: usize,
    /// Pairs of the base context (the model's own).
    pub context_pairs: usize,
    /// Training seeds each method was evaluated under.
    pub seeds: usize,
    /// Radius of the "converged" test.
    pub converged_radius: f64,
    /// The cells, axis by axis.
    pub cells: Vec<CellResults>,
}

/// One cell of a sweep.
#[derive(Clone, Debug, Serialize)]
pub struct CellResults {
    /// The axis moved.
    pub axis: StressAxis,
    /// Its value.
    pub value: f64,
    /// Ground-truth rollouts that converge, of how many.
    pub truth_converged: (usize, usize),
    /// Every method's score, keyed by method (table column).
    pub methods: BTreeMap<Column, CellScore>,
    /// LILAD's MAE against ICL's, paired, with its interval (when both ran): the matched
    /// ICL's where it ran ([`crate::table::reference_icl`]), the comparison naming which.
    pub lilad_vs_icl: Option<Comparison>,
}

/// A method's rollouts in one cell, over every seed.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CellScore {
    /// Rollouts (tasks x initial states x seeds).
    pub rollouts: usize,
    /// Rollouts that diverged.
    pub diverged: usize,
    /// Rollouts that ended within the converged radius.
    pub converged: usize,
    /// MAE over the rollouts.
    pub mae: Summary,
    /// Rollouts whose certificate held (LILAD).
    pub certified: Option<usize>,
    /// Share of the steps where `f32` resolves `V` that the certificate attenuated (LILAD).
    pub attenuated_share: Option<f64>,
}

impl CellScore {
    fn of(seeds: &[Evaluation]) -> Self {
        let pooled = Evaluation::pooled(seeds);
        let certificates = CertificateSummary::of(&pooled);
        let has = certificates.rollouts > 0;
        Self {
            rollouts: pooled.rollouts.len(),
            diverged: pooled.diverged,
            converged: pooled.rollouts.iter().filter(|r| r.converged).count(),
            mae: pooled.mae,
            certified: has.then_some(certificates.certified),
            attenuated_share: has.then(|| certificates.attenuated_share()),
        }
    }
}

/// The results of one system's sweep from its evaluations.
pub fn results(
    system: &str,
    horizon_factor: usize,
    converged_radius: f64,
    sweep: &StressSweep,
    evaluations: &SweepEvaluations,
    bootstrap: &BootstrapConfig,
) -> Result<StressResults> {
    let seeds = evaluations.values().next().map_or(0, Vec::len);
    let of_protocol = |method: Column, protocol: usize| -> Option<Vec<Evaluation>> {
        let seeds = evaluations.get(&method)?;
        Some(seeds.iter().map(|s| s[protocol].clone()).collect())
    };
    let evaluated: Vec<Column> = evaluations.keys().copied().collect();
    let reference = crate::table::reference_icl(&evaluated);
    let cells = sweep
        .cells
        .iter()
        .map(|cell| {
            let methods = evaluations
                .keys()
                .map(|&m| {
                    let seeds = of_protocol(m, cell.protocol).expect("a key of the map");
                    (m, CellScore::of(&seeds))
                })
                .collect();
            let lilad_vs_icl = match (
                of_protocol(Column::Lilad, cell.protocol),
                of_protocol(reference, cell.protocol),
            ) {
                (Some(lilad), Some(icl)) => Some(compare(&lilad, &icl, bootstrap)?),
                _ => None,
            };
            Ok(CellResults {
                axis: cell.axis,
                value: cell.value,
                truth_converged: sweep.protocols[cell.protocol]
                    .ground_truth_converged(converged_radius),
                methods,
                lilad_vs_icl,
            })
        })
        .collect::<Result<Vec<_>>>()
        .with_context(|| format!("comparing LILAD with ICL in {system}'s stress sweep"))?;
    Ok(StressResults {
        system: system.to_string(),
        horizon: sweep.horizon,
        horizon_factor,
        context_pairs: sweep.context_pairs,
        seeds,
        converged_radius,
        cells,
    })
}

/// A cell's value as its axis writes it: `x3`, `16`, `5%`.
fn value_label(axis: StressAxis, value: f64) -> String {
    match axis {
        StressAxis::Scale => format!("x{value}"),
        StressAxis::ContextPairs => format!("{value}"),
        StressAxis::Noise => format!("{}%", 100.0 * value),
    }
}

/// `k/n`.
fn share(k: usize, n: usize) -> String {
    format!("{k}/{n}")
}

/// The Markdown tables: per system, the MAE of each method in each cell with LILAD's paired
/// difference to ICL, then the diverged and converged rollouts with LILAD's certificates; at
/// the end, every cell where a method other than LILAD diverged, and whether LILAD ever did.
pub fn markdown(results: &[StressResults], columns: &[Column]) -> String {
    let mut out = String::new();
    let header: Vec<&str> = columns.iter().map(|m| m.title()).collect();
    let _ = writeln!(
        out,
        "# Stress sweep\n\nThe test tasks again, one setting moved at a time from the base (scale 1, \
         the model's own context, no noise): the initial states scaled (SEIR: its infected \
         compartments, on its manifold), the contexts cut to fewer pairs, Gaussian noise on the \
         context states at a share of each coordinate's RMS; every rollout {} times the \
         protocol's horizon. Diverged: leaves the floating-point range or ends farther from the \
         origin than it started; converged: ends within the system's radius.",
        results.first().map_or(0, |r| r.horizon_factor)
    );
    for system in results {
        let name = paper_system_name(&system.system);
        let _ = writeln!(
            out,
            "\n## {name}: {} steps, a base context of {} pairs, {} seed{}\n",
            system.horizon,
            system.context_pairs,
            system.seeds,
            if system.seeds == 1 { "" } else { "s" }
        );
        mae_table(&mut out, system, columns, &header);
        rollouts_table(&mut out, system, columns, &header);
    }
    verdict_markdown(&mut out, results, columns);
    out
}

/// One system's MAE table: each method's MAE per cell and LILAD's paired difference to the
/// reference ICL ([`crate::table::reference_icl`]).
fn mae_table(out: &mut String, system: &StressResults, columns: &[Column], header: &[&str]) {
    let _ = writeln!(
        out,
        "| axis | value | {} | LILAD vs {} (MAE) |",
        header
            .iter()
            .map(|h| format!("{h} MAE"))
            .collect::<Vec<_>>()
            .join(" | "),
        crate::table::reference_icl(columns).title()
    );
    let _ = writeln!(out, "|---|---|{}---|", "---|".repeat(columns.len()));
    for cell in &system.cells {
        let maes: Vec<String> = columns
            .iter()
            .map(|m| {
                cell.methods
                    .get(m)
                    .map_or("—".into(), |s| crate::table::format_summary(s.mae))
            })
            .collect();
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} |",
            cell.axis.name(),
            value_label(cell.axis, cell.value),
            maes.join(" | "),
            cell.lilad_vs_icl
                .as_ref()
                .map_or("—".into(), comparison_cell)
        );
    }
}

/// One system's rollouts table: per cell, the rollouts whose truth converged, each method's
/// diverged and converged rollouts, LILAD's certificates and its attenuated share.
fn rollouts_table(out: &mut String, system: &StressResults, columns: &[Column], header: &[&str]) {
    let _ = writeln!(
        out,
        "\n| axis | value | truth converged | {} | LILAD certified | attenuated |",
        header
            .iter()
            .map(|h| format!("{h} diverged / converged"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(out, "|---|---|---|{}---|---|", "---|".repeat(columns.len()));
    for cell in &system.cells {
        let counts: Vec<String> = columns
            .iter()
            .map(|m| {
                cell.methods.get(m).map_or("—".into(), |s| {
                    format!(
                        "{} / {}",
                        share(s.diverged, s.rollouts),
                        share(s.converged, s.rollouts)
                    )
                })
            })
            .collect();
        let lilad = cell.methods.get(&Column::Lilad);
        let certified = lilad
            .and_then(|s| Some(share(s.certified?, s.rollouts)))
            .unwrap_or_else(|| "—".into());
        let attenuated = lilad
            .and_then(|s| s.attenuated_share)
            .map_or("—".into(), |a| format!("{:.1}%", 100.0 * a));
        let (k, n) = cell.truth_converged;
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {certified} | {attenuated} |",
            cell.axis.name(),
            value_label(cell.axis, cell.value),
            share(k, n),
            counts.join(" | ")
        );
    }
}

/// The closing lines: LILAD's divergences and failed certificates (none, or each cell), and
/// every cell where another method diverged.
fn verdict_markdown(out: &mut String, results: &[StressResults], columns: &[Column]) {
    let mut lilad_faults = Vec::new();
    let mut others = Vec::new();
    let (mut certified, mut rollouts) = (0, 0);
    for system in results {
        let name = paper_system_name(&system.system);
        for cell in &system.cells {
            let at = format!(
                "{name} {} {}",
                cell.axis.name(),
                value_label(cell.axis, cell.value)
            );
            for &m in columns {
                let Some(s) = cell.methods.get(&m) else {
                    continue;
                };
                if m == Column::Lilad {
                    certified += s.certified.unwrap_or(0);
                    rollouts += s.rollouts;
                    let failed = s.rollouts - s.certified.unwrap_or(0);
                    if s.diverged > 0 || failed > 0 {
                        lilad_faults.push(format!(
                            "{at}: {} diverged, {failed} certificates failed",
                            share(s.diverged, s.rollouts)
                        ));
                    }
                } else if s.diverged > 0 && !m.is_diagnostic() {
                    others.push(format!(
                        "{at}: {} {}",
                        m.title(),
                        share(s.diverged, s.rollouts)
                    ));
                }
            }
        }
    }
    if !columns.contains(&Column::Lilad) {
        return;
    }
    let _ = writeln!(out, "\n## Where a method diverged\n");
    if lilad_faults.is_empty() {
        let _ = writeln!(
            out,
            "LILAD diverged in no cell, and every certificate held ({certified}/{rollouts})."
        );
    } else {
        let _ = writeln!(out, "LILAD diverged or its certificate failed:\n");
        for f in &lilad_faults {
            let _ = writeln!(out, "- {f}");
        }
    }
    if others.is_empty() {
        let _ = writeln!(out, "\nNo other method diverged in any cell.");
    } else {
        let _ = writeln!(out, "\nOther methods diverged:\n");
        for o in &others {
            let _ = writeln!(out, "- {o}");
        }
    }
}

/// The CSV: one row per system, cell and method; LILAD's rows carry its paired difference to
/// ICL.
pub fn csv(results: &[StressResults], columns: &[Column]) -> Result<String> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record([
        "system",
        "axis",
        "value",
        "horizon",
        "method",
        "rollouts",
        "diverged",
        "converged",
        "truth_converged",
        "mae_mean",
        "mae_std",
        "certified",
        "attenuated_share",
        "relative_to_icl",
        "low",
        "high",
        "verdict",
    ])?;
    for system in results {
        for cell in &system.cells {
            for &m in columns {
                let Some(s) = cell.methods.get(&m) else {
                    continue;
                };
                let comparison = cell.lilad_vs_icl.as_ref().filter(|_| m == Column::Lilad);
                let opt = |v: Option<String>| v.unwrap_or_default();
                writer.write_record([
                    system.system.clone(),
                    cell.axis.name().to_string(),
                    cell.value.to_string(),
                    system.horizon.to_string(),
                    m.to_string(),
                    s.rollouts.to_string(),
                    s.diverged.to_string(),
                    s.converged.to_string(),
                    cell.truth_converged.0.to_string(),
                    s.mae.mean.to_string(),
                    s.mae.std.to_string(),
                    opt(s.certified.map(|c| c.to_string())),
                    opt(s.attenuated_share.map(|a| a.to_string())),
                    opt(comparison.map(|c| c.relative.to_string())),
                    opt(comparison.map(|c| c.low.to_string())),
                    opt(comparison.map(|c| c.high.to_string())),
                    opt(comparison.map(|c| c.verdict.word().to_string())),
                ])?;
            }
        }
    }
    Ok(String::from_utf8(writer.into_inner()?)?)
}

/// Writes `<root>/stress.{md,csv,json}` from the systems swept so far.
pub fn write_tables(root: &Path, results: &[StressResults], columns: &[Column]) -> Result<()> {
    write_atomic(
        &root.join("stress.md"),
        markdown(results, columns).as_bytes(),
    )?;
    write_atomic(&root.join("stress.csv"), csv(results, columns)?.as_bytes())?;
    let json = serde_json::json!({
        "metrics": "per cell and method, over every seed's rollouts: MAE over steps 1..=horizon and all coordinates (mean and population std), diverged and converged rollouts, LILAD's certificates; LILAD against ICL paired over tasks (and seeds): the matched ICL, trained as long as LILAD's G, where it ran",
        "systems": results,
    });
    write_atomic(
        &root.join("stress.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(())
}

#[cfg(feature = "figures")]
/// Figure 3: for each system (a row) and axis, the MAE (log scale) and the diverged share of
/// every method against the axis's values; written to `<root>/figures/figure3.{png,svg}`.
pub fn figure3(root: &Path, results: &[StressResults], columns: &[Column]) -> Result<Vec<PathBuf>> {
    let mut panels = Vec::new();
    for system in results {
        let name = paper_system_name(&system.system);
        for axis in StressAxis::ALL {
            let cells: Vec<&CellResults> = system.cells.iter().filter(|c| c.axis == axis).collect();
            let x_ticks: Vec<String> = cells.iter().map(|c| value_label(axis, c.value)).collect();
            let series = |f: &dyn Fn(&CellScore) -> f64| -> Vec<Vec<f64>> {
                columns
                    .iter()
                    .map(|m| {
                        cells
                            .iter()
                            .map(|c| c.methods.get(m).map_or(f64::NAN, f))
                            .collect()
                    })
                    .collect()
            };
            panels.push(LinePanel {
                title: format!("{name}: MAE"),
                x_label: axis.name().to_string(),
                y_label: "MAE".into(),
                x_ticks: x_ticks.clone(),
                log_y: true,
                lines: series(&|s| s.mae.mean),
            });
            panels.push(LinePanel {
                title: format!("{name}: diverged"),
                x_label: axis.name().to_string(),
                y_label: "diverged share".into(),
                x_ticks,
                log_y: false,
                lines: series(&|s| s.diverged as f64 / s.rollouts.max(1) as f64),
            });
        }
    }
    let horizon_factor = results.first().map_or(0, |r| r.horizon_factor);
    let figure = LineFigure {
        series: columns.iter().map(|m| m.title().to_string()).collect(),
        panels,
        columns: 2 * StressAxis::ALL.len(),
        front: columns.iter().position(|&m| m == Column::Lilad),
        caption: vec![
            format!(
                "Figure 3: the stress sweep. Each row a system, each pair of panels an axis: the \
                 mean MAE (log scale) and the share of diverged rollouts, over {horizon_factor}x \
                 the protocol's horizon."
            ),
            "Axes: initial-state scale, context length in pairs, Gaussian context noise as a share \
             of each coordinate's RMS; the others at their base."
                .to_string(),
        ],
    };
    line_panels(&root.join("figures").join("figure3"), &figure)
}
