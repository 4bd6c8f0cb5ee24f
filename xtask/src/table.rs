//! Table 1: our evaluations beside the paper's numbers, as Markdown, CSV and JSON.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use lilad_dataset::{Evaluation, Summary};
use serde::{Deserialize, Serialize};

/// The methods in the paper's column order.
pub const METHODS: [&str; 5] = ["icl", "maml", "cvar", "stable-linear", "lilad"];

/// Column titles of [`METHODS`].
pub fn method_title(method: &str) -> &'static str {
    match method {
        "icl" => "ICL",
        "maml" => "MAML",
        "cvar" => "CVaR",
        "stable-linear" => "Stable-Linear",
        "lilad" => "LILAD",
        _ => "?",
    }
}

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

impl PaperTable {
    /// Reads the copy under `data/`.
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// The paper's `[mean, std]` for a system, metric and method, if reported.
    pub fn value(&self, system: &str, metric: Metric, method: &str) -> Option<[f64; 2]> {
        let row = self.systems.get(&paper_system_name(system))?;
        let column = self
            .methods
            .iter()
            .position(|m| m == method_title(method))?;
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

/// One system's results: every method evaluated on its test protocol.
#[derive(Clone, Debug, Serialize)]
pub struct SystemResults {
    /// System name.
    pub system: String,
    /// State dimension.
    pub dim: usize,
    /// Radius of the "converged" test.
    pub converged_radius: f64,
    /// Evaluations, keyed by method.
    pub evaluations: BTreeMap<String, Evaluation>,
    /// Methods the paper did not run on this system.
    pub beyond_paper: Vec<String>,
}

fn format_summary(s: Summary) -> String {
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
pub fn markdown(results: &[SystemResults], paper: &PaperTable, methods: &[&str]) -> String {
    let mut out = String::new();
    let header: Vec<&str> = methods.iter().map(|m| method_title(m)).collect();
    let _ = writeln!(out, "| Env | dim | Metric | {} |", header.join(" | "));
    let _ = writeln!(out, "|---|---|---|{}", "---|".repeat(methods.len()));
    for system in results {
        for metric in [Metric::Mae, Metric::Rmse] {
            let best = methods
                .iter()
                .filter_map(|m| system.evaluations.get(*m))
                .map(|e| metric.of(e).mean)
                .filter(|v| v.is_finite())
                .fold(f64::INFINITY, f64::min);
            let cells: Vec<String> = methods
                .iter()
                .map(|m| {
                    let Some(evaluation) = system.evaluations.get(*m) else {
                        return "—".into();
                    };
                    let summary = metric.of(evaluation);
                    let mut cell = format_summary(summary);
                    if summary.mean == best {
                        cell = format!("**{cell}**");
                    }
                    match paper.value(&system.system, metric, m) {
                        Some([mean, std]) => {
                            let _ = write!(cell, " (paper {mean} ± {std})");
                        }
                        None if system.beyond_paper.iter().any(|b| b == m) => {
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
        let cells: Vec<String> = methods
            .iter()
            .map(|m| {
                system.evaluations.get(*m).map_or("—".into(), |e| {
                    let n = e.rollouts.len();
                    let k = e.rollouts.iter().filter(|r| r.converged).count();
                    format!("{k}/{n}")
                })
            })
            .collect();
        let _ = writeln!(
            out,
            "| {} | {} | {} |",
            paper_system_name(&system.system),
            system.converged_radius,
            cells.join(" | ")
        );
    }
    out
}

/// The CSV table: one row per system, metric and method.
pub fn csv(results: &[SystemResults], paper: &PaperTable, methods: &[&str]) -> Result<String> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record([
        "system",
        "dim",
        "metric",
        "method",
        "mean",
        "std",
        "paper_mean",
        "paper_std",
        "converged_share",
    ])?;
    for system in results {
        for metric in [Metric::Mae, Metric::Rmse] {
            for m in methods {
                let Some(evaluation) = system.evaluations.get(*m) else {
                    continue;
                };
                let summary = metric.of(evaluation);
                let paper_value = paper.value(&system.system, metric, m);
                writer.write_record([
                    system.system.clone(),
                    system.dim.to_string(),
                    metric.name().to_string(),
                    m.to_string(),
                    summary.mean.to_string(),
                    summary.std.to_string(),
                    paper_value.map_or(String::new(), |v| v[0].to_string()),
                    paper_value.map_or(String::new(), |v| v[1].to_string()),
                    evaluation.converged_share.to_string(),
                ])?;
            }
        }
    }
    Ok(String::from_utf8(writer.into_inner()?)?)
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
            rollouts,
        }
    }

    fn paper() -> PaperTable {
        let path = crate::util::workspace_root().join("data/paper-table1.json");
        PaperTable::load(&path).unwrap()
    }

    #[test]
    fn the_paper_table_reads_back_its_own_numbers() {
        let paper = paper();
        assert_eq!(
            paper.value("sp", Metric::Mae, "lilad"),
            Some([0.004, 0.020])
        );
        assert_eq!(
            paper.value("dp", Metric::Rmse, "stable-linear"),
            Some([0.42, 0.25])
        );
        assert_eq!(paper.value("pde", Metric::Mae, "maml"), None);
    }

    #[test]
    fn the_best_mean_is_bold_and_the_paper_is_beside_ours() {
        let mut evaluations = BTreeMap::new();
        evaluations.insert("icl".to_string(), evaluation("icl", &[0.1, 0.3]));
        evaluations.insert("lilad".to_string(), evaluation("lilad", &[0.01, 0.03]));
        let results = vec![SystemResults {
            system: "sp".into(),
            dim: 2,
            converged_radius: 0.1,
            evaluations,
            beyond_paper: vec![],
        }];
        let md = markdown(&results, &paper(), &["icl", "lilad"]);
        let mae_row = md.lines().find(|l| l.contains("| MAE |")).unwrap();
        assert_eq!(
            mae_row,
            "| SP | 2 | MAE | 0.200 ± 0.100 (paper 0.018 ± 0.068) | **0.0200 ± 0.0100** (paper 0.004 ± 0.02) |"
        );
        assert!(md.contains("| SP | 0.1 | 0/2 | 2/2 |"), "{md}");
        let csv = csv(&results, &paper(), &["icl", "lilad"]).unwrap();
        assert_eq!(csv.lines().count(), 1 + 4);
        assert!(
            csv.contains("sp,2,MAE,lilad,0.02,0.01,0.004,0.02,1"),
            "{csv}"
        );
    }
}
