//! The methods of the comparison ([`MethodId`]) and the columns of the tables ([`Column`]).

use std::cmp::Ordering;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A method of the comparison, by the name the command line, the tables and the files use.
/// Ordered as the paper's columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum MethodId {
    /// In-context learning: `G` trained on the data term alone, for the profile's ICL steps
    /// (fewer than LILAD's `G` takes: the *short* ICL).
    Icl,
    /// The matched ICL: `G` trained on the data term alone for exactly the steps LILAD's `G`
    /// takes, from the same start, on the same prompts and learning rates (the trainer's
    /// `TrainConfig::matched_icl`). The comparison that isolates LILAD's Lyapunov term and
    /// certificate.
    IclMatched,
    /// Model-agnostic meta-learning on an MLP.
    Maml,
    /// Nested-CVaR regression on an MLP.
    Cvar,
    /// Stable linear least squares, fitted on each test-time context.
    StableLinear,
    /// LILAD: `G` and `V`, the rollout certified.
    Lilad,
}

impl MethodId {
    /// Every method, in the paper's column order.
    pub const ALL: [MethodId; 6] = [
        Self::Icl,
        Self::IclMatched,
        Self::Maml,
        Self::Cvar,
        Self::StableLinear,
        Self::Lilad,
    ];

    /// The name: `icl`, `icl-matched`, `maml`, `cvar`, `stable-linear`, `lilad`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Icl => "icl",
            Self::IclMatched => "icl-matched",
            Self::Maml => "maml",
            Self::Cvar => "cvar",
            Self::StableLinear => "stable-linear",
            Self::Lilad => "lilad",
        }
    }

    /// The paper's column title.
    pub fn title(self) -> &'static str {
        Column::from(self).title()
    }

    /// The trained bundle's tag of an in-context method (either ICL, LILAD); `None` for the
    /// others.
    pub fn in_context(self) -> Option<lilad_trainer::Method> {
        match self {
            Self::Icl | Self::IclMatched => Some(lilad_trainer::Method::Icl),
            Self::Lilad => Some(lilad_trainer::Method::Lilad),
            _ => None,
        }
    }

    /// Whether it is a baseline trained on the pool (MAML, CVaR).
    pub fn is_trained_baseline(self) -> bool {
        matches!(self, Self::Maml | Self::Cvar)
    }
}

impl From<lilad_trainer::Method> for MethodId {
    fn from(method: lilad_trainer::Method) -> Self {
        match method {
            lilad_trainer::Method::Icl => Self::Icl,
            lilad_trainer::Method::Lilad => Self::Lilad,
        }
    }
}

impl fmt::Display for MethodId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MethodId {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
                format!("unknown method `{s}`; choose from {}", names.join(","))
            })
    }
}

/// A column of the tables: a method, or LILAD's own `G` rolled out without the certificate,
/// a diagnostic beside LILAD.
///
/// Ordered by name, the order of its maps' keys in `table1.json`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Column {
    /// ICL, the short one.
    Icl,
    /// The matched ICL.
    IclMatched,
    /// MAML.
    Maml,
    /// CVaR.
    Cvar,
    /// Stable-linear.
    StableLinear,
    /// LILAD.
    Lilad,
    /// LILAD's `G` without `gamma`: what training did to `G` apart from what the certificate
    /// changes.
    LiladUncertified,
}

impl Column {
    /// The name, as evaluations and files carry it (a method's own, or `lilad-uncertified`).
    pub fn name(self) -> &'static str {
        match self {
            Self::LiladUncertified => "lilad-uncertified",
            other => other.method().expect("a method's column").name(),
        }
    }

    /// The title in tables.
    pub fn title(self) -> &'static str {
        match self {
            Self::Icl => "ICL (short)",
            Self::IclMatched => "ICL (matched)",
            Self::Maml => "MAML",
            Self::Cvar => "CVaR",
            Self::StableLinear => "Stable-Linear",
            Self::Lilad => "LILAD",
            Self::LiladUncertified => "LILAD (G uncertified)",
        }
    }

    /// The title of the paper's Table 1 column it sits beside: the short ICL is the paper's
    /// ICL (each trains the ICL of its profile); the matched ICL and the diagnostic have none.
    pub fn paper_title(self) -> Option<&'static str> {
        match self {
            Self::Icl => Some("ICL"),
            Self::IclMatched | Self::LiladUncertified => None,
            other => Some(other.title()),
        }
    }

    /// The method of a method's column; `None` for the diagnostic.
    pub fn method(self) -> Option<MethodId> {
        match self {
            Self::Icl => Some(MethodId::Icl),
            Self::IclMatched => Some(MethodId::IclMatched),
            Self::Maml => Some(MethodId::Maml),
            Self::Cvar => Some(MethodId::Cvar),
            Self::StableLinear => Some(MethodId::StableLinear),
            Self::Lilad => Some(MethodId::Lilad),
            Self::LiladUncertified => None,
        }
    }

    /// Whether it is a diagnostic rather than a method of the comparison (never bold, never
    /// compared as a method).
    pub fn is_diagnostic(self) -> bool {
        self.method().is_none()
    }

    /// The column of an evaluation's method name.
    pub fn of_name(name: &str) -> Option<Self> {
        Self::all().find(|c| c.name() == name)
    }

    /// Every column, methods first in the paper's order.
    pub fn all() -> impl Iterator<Item = Column> {
        MethodId::ALL
            .into_iter()
            .map(Column::from)
            .chain([Self::LiladUncertified])
    }

    /// The columns of the tables for `methods` (in the paper's order), LILAD's `G`
    /// uncertified beside LILAD.
    pub fn of_methods(methods: &[MethodId]) -> Vec<Column> {
        let mut columns: Vec<Column> = MethodId::ALL
            .into_iter()
            .filter(|m| methods.contains(m))
            .map(Column::from)
            .collect();
        if methods.contains(&MethodId::Lilad) {
            columns.push(Self::LiladUncertified);
        }
        columns
    }
}

impl From<MethodId> for Column {
    fn from(method: MethodId) -> Self {
        match method {
            MethodId::Icl => Self::Icl,
            MethodId::IclMatched => Self::IclMatched,
            MethodId::Maml => Self::Maml,
            MethodId::Cvar => Self::Cvar,
            MethodId::StableLinear => Self::StableLinear,
            MethodId::Lilad => Self::Lilad,
        }
    }
}

impl PartialOrd for Column {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Column {
    fn cmp(&self, other: &Self) -> Ordering {
        self.name().cmp(other.name())
    }
}

impl fmt::Display for Column {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_read_back_and_columns_sort_by_name() {
        for m in MethodId::ALL {
            assert_eq!(m.name().parse::<MethodId>().unwrap(), m);
            assert_eq!(Column::of_name(m.name()), Some(Column::from(m)));
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
        }
        let err = "lilac".parse::<MethodId>().unwrap_err();
        assert!(
            err.contains("choose from icl,icl-matched,maml,cvar,stable-linear,lilad"),
            "{err}"
        );
        let mut columns: Vec<Column> = Column::all().collect();
        columns.sort();
        let names: Vec<&str> = columns.iter().map(|c| c.name()).collect();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
        assert_eq!(
            Column::of_methods(&[MethodId::Lilad, MethodId::Icl]),
            vec![Column::Icl, Column::Lilad, Column::LiladUncertified]
        );
        assert!(Column::LiladUncertified.is_diagnostic() && !Column::Lilad.is_diagnostic());
    }
}
