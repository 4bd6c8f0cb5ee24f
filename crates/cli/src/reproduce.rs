//! `lilad reproduce-table1` and `lilad stress`: the whole experiment matrix
//! ([`lilad_experiments::reproduce`]), the table or the stress sweep alone, on stdout at the
//! end.

use std::path::PathBuf;

use anyhow::{Result, bail};
use lilad_experiments::MethodId;
use lilad_experiments::manifest::Provenance;
use lilad_experiments::reproduce::{Options, reproduce};
use lilad_tensor::BackendKind;
use lilad_trainer::Profile;

use crate::report::{ReportArgs, Reporter};

/// Arguments of `lilad reproduce-table1` and `lilad stress`.
#[derive(clap::Args)]
pub struct Args {
    /// smoke (minutes, checks the pipeline), quick (the CPU reproduction), paper (Table 2 sizes,
    /// for a GPU through --backend wgpu).
    #[arg(long, default_value = "quick")]
    profile: Profile,
    /// Backend: ndarray, flex or wgpu (when built with it).
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
    /// Systems, comma separated: built-in names or system files.
    #[arg(long, value_delimiter = ',', default_value = "sp,dp,mg,seir,pde")]
    systems: Vec<String>,
    /// Methods, comma separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "icl,maml,cvar,stable-linear,lilad"
    )]
    methods: Vec<MethodId>,
    /// Seed of every training run (default: each profile's).
    #[arg(long)]
    seed: Option<u64>,
    /// Train every model under N seeds: the first is --seed (or the profile's), the others
    /// the N - 1 after it. The pool and the test draw stay the same; the tables show the mean
    /// over seeds and the spread between them, and the comparisons resample seeds too.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    seeds: u64,
    /// Test tasks to draw, instead of each system's `[test] tasks` (the paper's 5).
    #[arg(long, value_name = "M", value_parser = clap::value_parser!(u64).range(1..))]
    test_tasks: Option<u64>,
    /// Leave out the stress sweep (`stress.md`, Figure 3) that follows each system's table.
    #[arg(long)]
    skip_stress: bool,
    /// Results root; the run writes into <out>/<profile>/.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Retrain every model instead of reusing finished ones.
    #[arg(long)]
    force: bool,
    /// Train LILAD with this configuration (TOML, as `train --print-config` writes it) on
    /// every system instead of the profile's; cached under its own hash.
    #[arg(long, value_name = "FILE.toml")]
    lilad_config: Option<PathBuf>,
    /// Train ICL with this configuration instead of the profile's (as `--lilad-config`).
    #[arg(long, value_name = "FILE.toml")]
    icl_config: Option<PathBuf>,
    /// Train LILAD as the paper's Algorithm 1, `G` and `V` from their seeded initialisation,
    /// instead of from the trained ICL `G` of the same seed (docs/REPRODUCTION.md).
    #[arg(long, conflicts_with = "lilad_config")]
    lilad_from_scratch: bool,
    /// How many models train at once, the cores shared out among them (default: one per core
    /// on a CPU backend at the smoke and quick profiles, one otherwise). With 1 the systems run
    /// one after the other, each pool held only while its system trains; the numbers are the
    /// same with any N.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    jobs: Option<u64>,
    /// The precision LILAD's certificates rest on: f32, or f64 (`V` re-evaluated in double
    /// precision at every state of every certified rollout; the table says where the two
    /// verdicts differ).
    #[arg(long, default_value = "f32", value_parser = crate::util::parse_precision)]
    recheck: lilad_certify::Precision,
    #[command(flatten)]
    report: ReportArgs,
}

impl Args {
    /// The library's options: the table, the stress sweep or both.
    fn options(self, table: bool, stress: bool) -> Options {
        let command = std::env::args().collect();
        let provenance = std::env::current_dir()
            .map(|dir| Provenance::of_checkout(&dir))
            .unwrap_or_default();
        Options {
            profile: self.profile,
            backend: self.backend,
            systems: self.systems,
            methods: self.methods,
            seed: self.seed,
            seeds: self.seeds,
            test_tasks: self.test_tasks,
            out: self.out,
            force: self.force,
            lilad_config: self.lilad_config,
            icl_config: self.icl_config,
            lilad_from_scratch: self.lilad_from_scratch,
            jobs: self.jobs.map(|n| n as usize),
            recheck: self.recheck,
            table,
            stress,
            command,
            provenance,
        }
    }
}

/// `lilad reproduce-table1`: the table (and the stress sweep unless `--skip-stress`), then
/// `table1.md` on stdout.
pub fn run(args: Args) -> Result<()> {
    let stress = !args.skip_stress;
    run_with(args, true, stress)
}

/// `lilad stress`: the models of `reproduce-table1` (trained, or loaded from the cache), then
/// only the stress sweep: `stress.{md,csv,json}`, Figure 3 and `stress-manifest.json`.
pub fn run_stress(args: Args) -> Result<()> {
    if args.skip_stress {
        bail!("--skip-stress: `stress` runs nothing but the stress sweep; leave the flag out");
    }
    run_with(args, false, true)
}

fn run_with(args: Args, table: bool, stress: bool) -> Result<()> {
    let reporter = Reporter::new(&args.report);
    let options = args.options(table, stress);
    let outcome = reproduce(&options, &reporter).map_err(with_flags)?;
    match (outcome.table_markdown, outcome.stress_markdown) {
        (Some(table), _) => print!("{table}"),
        (None, Some(stress)) => print!("{stress}"),
        (None, None) => {}
    }
    eprintln!(
        "wrote {} in {:.1} min",
        outcome.root.display(),
        outcome.seconds / 60.0
    );
    Ok(())
}

/// The library names what was wrong in its own words (`LILAD's configuration file`, `system
/// `x``); this adds the flag that set it.
fn with_flags(err: anyhow::Error) -> anyhow::Error {
    let text = err.to_string();
    let flag = [
        ("LILAD's configuration", "--lilad-config"),
        ("ICL's configuration", "--icl-config"),
        ("system `", "--systems"),
    ]
    .into_iter()
    .find(|(prefix, _)| text.starts_with(prefix))
    .map(|(_, flag)| flag);
    match flag {
        Some(flag) => err.context(flag),
        None => err,
    }
}
