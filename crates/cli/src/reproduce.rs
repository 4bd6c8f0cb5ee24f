//! `lilad reproduce-table1` and `lilad stress`: the whole experiment matrix
//! ([`lilad_experiments::reproduce`]), the table or the stress sweep alone, on stdout at the
//! end; with `--shard` one shard's trainings alone, with `--status` where every model stands.

use std::path::PathBuf;

use anyhow::{Result, bail};
use lilad_experiments::MethodId;
use lilad_experiments::manifest::Provenance;
use lilad_experiments::reproduce::{ModelState, Options, PlanStatus, ShardArg, reproduce};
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
        default_value = "icl,icl-matched,maml,cvar,stable-linear,lilad"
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
    /// Train only shard I of N of the plan's models (every seed; a warm-started LILAD with its
    /// ICL) into the shared results directory, and write no table: once every shard has
    /// run, the same command without --shard loads the models and writes the tables.
    /// `slurm`: the shard of this Slurm array task (SLURM_ARRAY_TASK_ID of
    /// SLURM_ARRAY_TASK_COUNT).
    #[arg(long, value_name = "I/N|slurm")]
    shard: Option<ShardArg>,
    /// List every model of the plan: cached, being trained (by which host and pid), or
    /// missing, with its shard of --shard's N; trains nothing.
    #[arg(long)]
    status: bool,
    #[command(flatten)]
    report: ReportArgs,
}

impl Args {
    /// The options as command-line arguments, every one spelled out, without `--shard` and
    /// `--status`: what the batch scripts of `lilad slurm submit` run.
    pub(crate) fn to_args(&self) -> Vec<String> {
        let join = |items: Vec<String>| items.join(",");
        let mut args: Vec<String> = vec![
            "--profile".into(),
            self.profile.name().into(),
            "--backend".into(),
            self.backend.name().into(),
            "--systems".into(),
            join(self.systems.clone()),
            "--methods".into(),
            join(self.methods.iter().map(|m| m.to_string()).collect()),
            "--seeds".into(),
            self.seeds.to_string(),
            "--out".into(),
            self.out.display().to_string(),
            "--recheck".into(),
            self.recheck.name().into(),
            "--log-every".into(),
            self.report.log_every.to_string(),
            "--log-secs".into(),
            self.report.log_secs.to_string(),
        ];
        let mut value = |flag: &str, value: Option<String>| {
            if let Some(value) = value {
                args.extend([flag.to_string(), value]);
            }
        };
        value("--seed", self.seed.map(|s| s.to_string()));
        value("--test-tasks", self.test_tasks.map(|t| t.to_string()));
        value("--jobs", self.jobs.map(|j| j.to_string()));
        let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
        value("--lilad-config", path(&self.lilad_config));
        value("--icl-config", path(&self.icl_config));
        for (flag, on) in [
            ("--skip-stress", self.skip_stress),
            ("--force", self.force),
            ("--lilad-from-scratch", self.lilad_from_scratch),
            ("--quiet", self.report.quiet),
        ] {
            if on {
                args.push(flag.into());
            }
        }
        args
    }

    /// `--shard` or `--status` when given: flags of one process, not of a job array.
    pub(crate) fn per_process_flag(&self) -> Option<&'static str> {
        if self.shard.is_some() {
            Some("--shard")
        } else if self.status {
            Some("--status")
        } else {
            None
        }
    }

    /// The results root, `--out`.
    pub(crate) fn out(&self) -> &std::path::Path {
        &self.out
    }

    /// The library's options: the table, the stress sweep or both, and the shard of
    /// `--shard` (a Slurm array task's read from its variables).
    pub(crate) fn options(self, table: bool, stress: bool) -> Result<Options> {
        let command = std::env::args().collect();
        let provenance = std::env::current_dir()
            .map(|dir| Provenance::of_checkout(&dir))
            .unwrap_or_default();
        let shard = self
            .shard
            .map(|shard| shard.resolve(|name| std::env::var(name).ok()))
            .transpose()?;
        Ok(Options {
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
            shard,
            command,
            provenance,
        })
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
    let status = args.status;
    let options = args.options(table, stress)?;
    if status {
        let shards = options.shard.map_or(1, |s| s.count);
        let plan = lilad_experiments::reproduce::status(&options, shards).map_err(with_flags)?;
        print_status(&plan, shards);
        return Ok(());
    }
    let outcome = reproduce(&options, &reporter).map_err(with_flags)?;
    match (outcome.table_markdown, outcome.stress_markdown) {
        (Some(table), _) => print!("{table}"),
        (None, Some(stress)) => print!("{stress}"),
        (None, None) => {
            if let Some(shard) = options.shard {
                eprintln!(
                    "shard {shard} trained; once every shard has, run the command again without \
                     --shard to write the tables"
                );
            }
        }
    }
    eprintln!(
        "wrote {} in {:.1} min",
        outcome.root.display(),
        outcome.seconds / 60.0
    );
    Ok(())
}

/// `--status`: a line per model (its shard of `shards` when more than one, its share of the
/// plan's expected cost), then the counts.
fn print_status(plan: &PlanStatus, shards: usize) {
    let total: f64 = plan.models.iter().map(|s| s.model.cost).sum();
    let (mut cached, mut locked, mut missing) = (0, 0, 0);
    for status in &plan.models {
        let model = &status.model;
        match status.state {
            ModelState::Cached => cached += 1,
            ModelState::Locked { .. } => locked += 1,
            ModelState::Missing { .. } => missing += 1,
        }
        let shard = if shards > 1 {
            format!("shard {}/{shards}  ", status.shard)
        } else {
            String::new()
        };
        println!(
            "{shard}{:<6} {:<11} seed {:<3} {:>5.1}% of the cost  {:<32} {}",
            model.system,
            model.method.to_string(),
            model.seed,
            100.0 * model.cost / total.max(f64::MIN_POSITIVE),
            status.state.to_string(),
            model.dir.display()
        );
    }
    println!(
        "{} models in {} cells: {cached} cached, {locked} being trained, {missing} missing",
        plan.models.len(),
        plan.cells
    );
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
