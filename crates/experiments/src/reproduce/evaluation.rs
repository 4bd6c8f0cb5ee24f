//! A run's evaluations: every method under every seed on the table's protocols and the stress
//! sweep, and the system's results for the tables.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Context, Result};
use lilad_certify::InContextMethod;
use lilad_dataset::{
    BootstrapConfig, DynamicsMethod, Evaluation, StressSweep, TestProtocol, evaluate_protocols,
};
use lilad_lyapunov::TrainedModel;

use super::plan::SystemModels;
use super::{Reproduction, SystemRun};
use crate::method::{Column, MethodId};
use crate::stress::{StressResults, SweepEvaluations};
use crate::table::{self, PaperTable, SeedEvaluations, SystemResults};

/// One system's evaluations under both protocols, keyed by column, one per training seed.
#[derive(Default)]
struct Evaluations {
    in_box: SeedEvaluations,
    out_of_box: SeedEvaluations,
}

/// `<stage> <column>`, with its seed after the first (`evaluate icl (seed 2)`).
fn seed_stage(stage: &str, column: Column, seed: usize) -> String {
    match seed {
        0 => format!("{stage} {column}"),
        k => format!("{stage} {column} (seed {})", k + 1),
    }
}

impl Reproduction<'_> {
    /// One system's evaluations (each method in the table's order, under every seed), its
    /// figures (of the first seed's models) and its results for the tables and for the stress
    /// sweep, those the run evaluates.
    pub(super) fn evaluate_system(
        &mut self,
        run: &SystemRun,
        models: Vec<SystemModels>,
        paper: &PaperTable,
    ) -> Result<(Option<SystemResults>, Option<StressResults>)> {
        let (in_context, baselines): (Vec<_>, Vec<_>) = models
            .into_iter()
            .map(|m| (m.in_context, m.baselines))
            .unzip();
        let (evaluations, sweep) = self.evaluate_methods(run, &in_context, &baselines)?;
        let table = match self.options.table {
            true => {
                self.figures(run, &in_context[0])?;
                Some(self.system_results(run, paper, evaluations, &in_context)?)
            }
            false => None,
        };
        let stress = match &run.stress {
            Some(stress) => Some(crate::stress::results(
                &run.spec.name,
                run.spec.stress.horizon_factor,
                run.spec.converged_radius,
                stress,
                &sweep,
                &BootstrapConfig::default(),
            )?),
            None => None,
        };
        Ok((table, stress))
    }

    /// Every selected method in the table's order, under every training seed: the in-context
    /// models as trained (LILAD certified), the baselines trained (MAML, CVaR) or fitted per
    /// task (stable-linear, the same under every seed, so evaluated once); each evaluated on
    /// the table's protocols and the stress sweep (those the run evaluates), and LILAD's G
    /// uncertified beside LILAD, a diagnostic column.
    fn evaluate_methods(
        &mut self,
        run: &SystemRun,
        trained: &[BTreeMap<MethodId, TrainedModel>],
        baselines: &[BTreeMap<MethodId, Box<dyn DynamicsMethod + Send>>],
    ) -> Result<(Evaluations, SweepEvaluations)> {
        let mut evaluations = Evaluations::default();
        let mut sweep = SweepEvaluations::new();
        let stable_linear = crate::baselines::stable_linear();
        for method in self.methods.clone() {
            let seeds = match method {
                MethodId::StableLinear => 1,
                _ => trained.len(),
            };
            for seed in 0..seeds {
                let in_context;
                let evaluated: &dyn DynamicsMethod = match method {
                    MethodId::Icl | MethodId::IclMatched | MethodId::Lilad => {
                        let model = &trained[seed][&method];
                        in_context = InContextMethod::new(model, method.name(), self.certify);
                        &in_context
                    }
                    MethodId::Maml | MethodId::Cvar => baselines[seed][&method].as_ref(),
                    MethodId::StableLinear => stable_linear.as_ref(),
                };
                // LILAD's G without the certificate, beside LILAD: what training did to G apart
                // from what gamma changes.
                let uncertified = (method == MethodId::Lilad).then(|| {
                    let name = Column::LiladUncertified.name();
                    InContextMethod::uncertified(&trained[seed][&method], name)
                });
                let diagnostic = uncertified.as_ref().map(|m| m as &dyn DynamicsMethod);
                let columns = [(Column::from(method), evaluated)]
                    .into_iter()
                    .chain(diagnostic.map(|d| (Column::LiladUncertified, d)));
                for (column, evaluated) in columns {
                    if self.options.table {
                        self.evaluate_method(run, column, evaluated, &mut evaluations)?;
                    }
                    if let Some(stress) = &run.stress {
                        self.stress_method(run, stress, column, evaluated, &mut sweep)?;
                    }
                }
            }
            self.matrix.inc(1);
        }
        // Stable-linear's one evaluation stands for every seed's.
        let seeds = trained.len().max(1);
        let column = Column::StableLinear;
        for protocol in [&mut evaluations.in_box, &mut evaluations.out_of_box] {
            if let Some(once) = protocol.get_mut(&column) {
                *once = vec![once[0].clone(); seeds];
            }
        }
        if let Some(once) = sweep.get_mut(&column) {
            *once = vec![once[0].clone(); seeds];
        }
        Ok((evaluations, sweep))
    }

    /// The stage `stress <column>`: rolls the method out on every protocol of the sweep and
    /// appends the evaluations to its column's (one list per seed, in order).
    fn stress_method(
        &mut self,
        run: &SystemRun,
        stress: &StressSweep,
        column: Column,
        method: &dyn DynamicsMethod,
        sweep: &mut SweepEvaluations,
    ) -> Result<()> {
        let spec = run.spec;
        let seed = sweep.get(&column).map_or(0, Vec::len);
        let stage = seed_stage("stress", column, seed);
        self.matrix.start(&spec.name, &stage);
        let t = Instant::now();
        let protocols: Vec<&TestProtocol> = stress.protocols.iter().collect();
        let evaluated = evaluate_protocols(method, &protocols, spec.converged_radius)
            .with_context(|| format!("the stress sweep of {column} on {}", spec.name))?;
        sweep.entry(column).or_default().push(evaluated);
        self.stage_done(&spec.name, &stage, t);
        Ok(())
    }

    /// The stage `evaluate <column>`: rolls the method out on the in-box and the out-of-box
    /// protocols and appends both evaluations to its column's (one per seed, in order).
    fn evaluate_method(
        &mut self,
        run: &SystemRun,
        column: Column,
        method: &dyn DynamicsMethod,
        evaluations: &mut Evaluations,
    ) -> Result<()> {
        let spec = run.spec;
        let seed = evaluations.in_box.get(&column).map_or(0, Vec::len);
        let stage = seed_stage("evaluate", column, seed);
        self.matrix.start(&spec.name, &stage);
        let t = Instant::now();
        // One adaptation per test task serves both protocols: they share tasks and contexts.
        let [in_box, out_of_box]: [Evaluation; 2] = evaluate_protocols(
            method,
            &[&run.protocol, &run.out_of_box],
            spec.converged_radius,
        )
        .with_context(|| format!("evaluating {column} on {}", spec.name))?
        .try_into()
        .expect("one evaluation per protocol");
        evaluations.in_box.entry(column).or_default().push(in_box);
        evaluations
            .out_of_box
            .entry(column)
            .or_default()
            .push(out_of_box);
        self.stage_done(&spec.name, &stage, t);
        Ok(())
    }

    /// The stage `figures`: the system's figures of ICL and LILAD under `<root>/figures/`
    /// (none unless both were trained, or without the `figures` feature).
    fn figures(
        &mut self,
        run: &SystemRun,
        trained: &BTreeMap<MethodId, TrainedModel>,
    ) -> Result<()> {
        let spec = run.spec;
        self.matrix.start(&spec.name, "figures");
        let t = Instant::now();
        #[cfg(feature = "figures")]
        crate::figures::run::draw(spec, &run.protocol, trained, &self.root, self.observer)?;
        #[cfg(not(feature = "figures"))]
        let _ = trained;
        self.stage_done(&spec.name, "figures", t);
        Ok(())
    }

    /// The system's results for the tables: both protocols' evaluations and their paired
    /// comparisons, how many ground-truth rollouts converge, and the methods the paper did
    /// not run on it.
    fn system_results(
        &self,
        run: &SystemRun,
        paper: &PaperTable,
        evaluations: Evaluations,
        trained: &[BTreeMap<MethodId, TrainedModel>],
    ) -> Result<SystemResults> {
        let spec = run.spec;
        let paper_row = paper.systems.get(&table::paper_system_name(&spec.name));
        let beyond_paper = self
            .methods
            .iter()
            .map(|&m| Column::from(m))
            .filter(|&m| {
                paper_row.is_some() && paper.value(&spec.name, table::Metric::Mae, m).is_none()
            })
            .collect();
        let columns = Column::of_methods(&self.methods);
        let bootstrap = BootstrapConfig::default();
        let compare = |evaluations: &SeedEvaluations| {
            table::comparisons(evaluations, &columns, &bootstrap)
                .with_context(|| format!("comparing the methods on {}", spec.name))
        };
        Ok(SystemResults {
            system: spec.name.clone(),
            dim: spec.dim(),
            converged_radius: spec.converged_radius,
            seeds: run.in_context.lilad.len(),
            comparisons: compare(&evaluations.in_box)?,
            evaluations: evaluations.in_box,
            beyond_paper,
            truth_converged: run.protocol.ground_truth_converged(spec.converged_radius),
            out_of_box: table::OutOfBox {
                scale: spec.test.ood_scale,
                scaled: spec.test.ood_scaled.clone(),
                truth_converged: run.out_of_box.ground_truth_converged(spec.converged_radius),
                comparisons: compare(&evaluations.out_of_box)?,
                evaluations: evaluations.out_of_box,
            },
            training: self.training_steps(run, trained),
        })
    }

    /// The steps each selected in-context model trained ([`table::TrainingSteps`]): `G`'s
    /// from its configuration (a warm start's counting the ICL it starts from), LILAD's `V` steps from each seed's trained model (its fit
    /// may end early).
    fn training_steps(
        &self,
        run: &SystemRun,
        trained: &[BTreeMap<MethodId, TrainedModel>],
    ) -> BTreeMap<Column, table::TrainingSteps> {
        let configs = &run.in_context;
        let mut steps = BTreeMap::new();
        for &method in &self.methods {
            let (config, lyapunov): (_, Vec<u64>) = match method {
                MethodId::Icl => (&configs.icl[0], vec![0; trained.len()]),
                MethodId::IclMatched => (&configs.matched[0], vec![0; trained.len()]),
                MethodId::Lilad => {
                    let config = &configs.lilad[0];
                    let v = trained
                        .iter()
                        .filter_map(|models| models.get(&method))
                        .map(|model| model.info.steps.saturating_sub(config.dynamics_steps()))
                        .collect();
                    (config, v)
                }
                _ => continue,
            };
            // A warm start's G has the short ICL's steps behind it.
            let before = match config.warm_start {
                Some(_) if method != MethodId::Icl => configs.icl[0].dynamics_steps(),
                _ => 0,
            };
            let dynamics = before + config.dynamics_steps();
            steps.insert(
                Column::from(method),
                table::TrainingSteps { dynamics, lyapunov },
            );
        }
        steps
    }
}
