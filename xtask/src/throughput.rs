//! `cargo xtask throughput`: how fast one backend trains and certifies at a profile's size.
//!
//! Three measurements, each after untimed work that compiles a GPU's kernels and makes the
//! first allocations:
//!
//! - LILAD's training step with the profile's settings (batch, shards, model, the alternation
//!   of `G`'s and `V`'s phases) on a system's pool: steps per second in each phase.
//!   [`Trainer::train_step`] reads each step's loss back to the host, so a step has run when
//!   its time is taken (a lazy backend's parameter update lands in the next step's time).
//! - gamma bisection at the profile's model size: a batch of states certified under one
//!   encoded context of `context` pairs, in states per second, and the arithmetic rate that
//!   makes from the queries it ran. The models, context and states are the `gamma`
//!   benchmark's ([`GammaBench`]: untrained, the paper's linear head, weights from a seed on
//!   the host, states near the origin where `G`'s offset makes nearly every one need
//!   bisection), so the figure is bisection's whatever a trained model would attenuate.
//! - an `f32` matrix multiply on the same device, the yardstick of that rate.
//!
//! The figures print as a table; `--json FILE` also writes them (atomically). The run a GPU
//! machine makes with it: docs/backends.md, "Timing on a GPU".

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use lilad_benches::{GammaBench, StepSize, buffer, timing_pool_size};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use lilad_trainer::{Method, Phase, Profile, TrainConfig, Trainer};
use serde::Serialize;

use lilad_cli::report::{ReportArgs, Reporter};
use lilad_cli::{load_system, write_json_atomically};
use lilad_experiments::manifest::Machine;
use lilad_experiments::training::pool_of_size;

/// Arguments of `cargo xtask throughput`.
#[derive(clap::Args)]
pub struct Args {
    /// Backend: ndarray, flex, or wgpu when built with it.
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
    /// System whose pool LILAD trains on: sp, dp, mg, seir, pde, or a system .toml file.
    #[arg(long, default_value = "sp")]
    system: String,
    /// Settings whose model, batch and alternation are timed: smoke, quick or paper.
    #[arg(long, default_value = "paper")]
    profile: Profile,
    /// Timed training steps (0: no training).
    #[arg(long, default_value_t = 150)]
    steps: u64,
    /// Untimed training steps before them (the default covers one cycle of both phases).
    #[arg(long, default_value_t = 15)]
    warmup: u64,
    /// Shards of each batch's gradient (default: the profile's).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    batch_shards: Option<u64>,
    /// States certified in one call (0: no certification).
    #[arg(long, default_value_t = 4096)]
    batch: usize,
    /// Timed certification calls, after one untimed.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    repeats: u64,
    /// Side of the square matrix multiply (0: none).
    #[arg(long, default_value_t = 1024)]
    matmul: usize,
    /// Timed matrix multiplies, after one untimed.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    matmul_repeats: u64,
    /// Also write the figures as JSON to FILE (atomically).
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Where generated pools are cached (default: results/pools).
    #[arg(long)]
    pools: Option<PathBuf>,
    #[command(flatten)]
    report: ReportArgs,
}

/// What the command measured.
#[derive(Debug, Serialize)]
pub struct Throughput {
    machine: Machine,
    backend: String,
    /// burn's name of the device.
    device: String,
    system: String,
    profile: String,
    model: ModelSize,
    #[serde(skip_serializing_if = "Option::is_none")]
    training: Option<Training>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gamma: Option<Gamma>,
    #[serde(skip_serializing_if = "Option::is_none")]
    matmul: Option<Matmul>,
}

/// `G`'s and `V`'s transformer size.
#[derive(Debug, Serialize)]
struct ModelSize {
    state_dim: usize,
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
}

/// The training steps timed.
#[derive(Debug, Serialize)]
struct Training {
    batch_tasks: usize,
    batch_shards: usize,
    warmup_steps: u64,
    /// `G`'s phase, then `V`'s.
    phases: Vec<PhaseRate>,
}

/// One phase's timed steps.
#[derive(Debug, Serialize)]
struct PhaseRate {
    phase: Phase,
    steps: u64,
    seconds: f64,
    steps_per_s: f64,
    ms_per_step: f64,
}

/// The certification timed.
#[derive(Debug, Serialize)]
struct Gamma {
    batch: usize,
    context: usize,
    /// States of the batch that needed bisection.
    attenuated: usize,
    /// Queries of `G` or `V` one call makes: `G(x)`, `V(x)`, `V(G(x))` and one per
    /// evaluation of the search of each attenuated state.
    queries_per_call: u64,
    repeats: u64,
    seconds: f64,
    states_per_s: f64,
    /// `queries_per_call` times the flops of a query, over the time.
    gflops: f64,
    /// `gflops` over the matrix multiply's, when it ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    share_of_matmul: Option<f64>,
}

/// The matrix multiply timed.
#[derive(Debug, Serialize)]
struct Matmul {
    n: usize,
    repeats: u64,
    seconds: f64,
    gflops: f64,
}

pub fn run(args: Args) -> Result<()> {
    let spec = load_system(&args.system)?;
    let dim = spec.dim();
    // The alternation's steps, which cost the same from the profile's warm start.
    let mut config = TrainConfig::from_scratch(args.profile, Method::Lilad, dim, &spec.train);
    if let Some(shards) = args.batch_shards {
        config.batch_shards = shards as usize;
    }
    ensure!(
        config.batch_shards <= config.batch_tasks,
        "--batch-shards {} exceeds the profile's {} prompts a batch",
        config.batch_shards,
        config.batch_tasks
    );
    let progress = Reporter::new(&args.report);
    let inference = args.backend.device();
    let m = &config.model;
    let model = ModelSize {
        state_dim: dim,
        d_model: m.d_model,
        n_layer: m.n_layer,
        n_head: m.n_head,
        context: m.context,
    };

    let training = match args.steps {
        0 => None,
        steps => Some(time_training(
            &args,
            &spec,
            config.clone(),
            steps,
            &progress,
        )?),
    };
    let matmul = match args.matmul {
        0 => None,
        n => Some(time_matmul(n, args.matmul_repeats, &inference)),
    };
    let gamma = match args.batch {
        0 => None,
        batch => Some(time_gamma(&config, dim, batch, args.repeats, args.backend)?),
    }
    .map(|gamma| Gamma {
        share_of_matmul: matmul.as_ref().map(|m| gamma.gflops / m.gflops),
        ..gamma
    });

    let report = Throughput {
        machine: Machine {
            threads: rayon::current_num_threads(),
            ..Machine::this()
        },
        backend: args.backend.name().to_owned(),
        device: format!("{inference:?}"),
        system: spec.name.clone(),
        profile: args.profile.name().to_owned(),
        model,
        training,
        gamma,
        matmul,
    };
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_json_atomically("--json", path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// `warmup` untimed LILAD steps, then `steps` timed, on a pool just large enough for the
/// profile's batches.
fn time_training(
    args: &Args,
    spec: &lilad_systems::SystemSpec,
    mut config: TrainConfig,
    steps: u64,
    progress: &Reporter,
) -> Result<Training> {
    let total = args.warmup + steps;
    config.steps = total;
    // The alternation alone: no fit after it, no validation or checkpoint inside it.
    config.lyapunov_fit = None;
    config.validate_every = total;
    config.checkpoint_every = total;
    (config.pool_tasks, config.pairs_per_task) = timing_pool_size(&config);
    let cache =
        (args.pools.clone()).unwrap_or_else(|| std::path::Path::new("results").join("pools"));
    let pool = pool_of_size(
        spec,
        config.pool_tasks,
        config.pairs_per_task,
        &cache,
        progress,
    )?;
    let device = args.backend.seeded_device(config.seed, true);
    let (batch_tasks, batch_shards) = (config.batch_tasks, config.batch_shards);
    let mut trainer = Trainer::new(config, &pool, spec.beta, device)
        .context("cannot set up the training to time")?;
    let label = format!("{}-lilad {}", spec.name, args.backend);
    let mut bar = progress.training(&label, total);
    bar.start(0);
    let mut phases = [Phase::Dynamics, Phase::Lyapunov].map(|phase| PhaseRate {
        phase,
        steps: 0,
        seconds: 0.0,
        steps_per_s: 0.0,
        ms_per_step: 0.0,
    });
    // On a worker of the rayon pool, as `lilad_trainer::run` steps: a step's first shard runs
    // on the stepping thread and the other worker takes the second.
    rayon::scope(|_| -> Result<()> {
        for step in 0..total {
            let start = Instant::now();
            let metrics = trainer.train_step()?;
            let seconds = start.elapsed().as_secs_f64();
            if step >= args.warmup {
                let rate = &mut phases[(metrics.phase == Phase::Lyapunov) as usize];
                rate.steps += 1;
                rate.seconds += seconds;
            }
            let message = format!("{:?} loss {:.4e}", metrics.phase, metrics.loss);
            bar.update(step + 1, message, false);
        }
        Ok(())
    })?;
    bar.finish();
    for rate in &mut phases {
        if rate.steps > 0 {
            rate.steps_per_s = rate.steps as f64 / rate.seconds;
            rate.ms_per_step = 1e3 * rate.seconds / rate.steps as f64;
        }
    }
    Ok(Training {
        batch_tasks,
        batch_shards,
        warmup_steps: args.warmup,
        phases: phases.into_iter().filter(|rate| rate.steps > 0).collect(),
    })
}

/// One untimed call, then `repeats` timed, of gamma for `batch` states at the profile's size.
fn time_gamma(
    config: &TrainConfig,
    dim: usize,
    batch: usize,
    repeats: u64,
    backend: BackendKind,
) -> Result<Gamma> {
    let m = &config.model;
    let size = StepSize {
        key: "profile",
        name: "profile",
        d_model: m.d_model,
        n_layer: m.n_layer,
        n_head: m.n_head,
        context: m.context,
    };
    let bench = GammaBench::with_state_dim(size, dim, backend);
    let model = bench.certified()?;
    let context = bench.encode(&model)?;
    let states = bench.states(batch);
    let first = model.gamma(&context, &states)?;
    let attenuated = first.attenuated.iter().filter(|&&a| a).count();
    let queries_per_call =
        3 * batch as u64 + first.iterations.iter().map(|&i| u64::from(i)).sum::<u64>();
    let start = Instant::now();
    for _ in 0..repeats {
        model.gamma(&context, &states)?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let flops = (repeats * queries_per_call) as f64 * bench.flops_per_query();
    Ok(Gamma {
        batch,
        context: bench.pairs(),
        attenuated,
        queries_per_call,
        repeats,
        seconds,
        states_per_s: (repeats as usize * batch) as f64 / seconds,
        gflops: flops / seconds / 1e9,
        share_of_matmul: None,
    })
}

/// One untimed product, then `repeats` timed, of two `n x n` matrices. Only one value of the
/// last product is read back: a GPU runs its work in order, so that read waits for every
/// product, and the time is the products', not the copies of their results to the host.
fn time_matmul(n: usize, repeats: u64, device: &Device) -> Matmul {
    let a: Tensor<2> = tensor_from_f32(&buffer(5, n * n), [n, n], device);
    let b: Tensor<2> = tensor_from_f32(&buffer(6, n * n), [n, n], device);
    let one_value = |product: Tensor<2>| tensor_to_vec(product.slice([0..1, 0..1]));
    one_value(a.clone().matmul(b.clone()));
    let start = Instant::now();
    let mut last = None;
    for _ in 0..repeats {
        last = Some(a.clone().matmul(b.clone()));
    }
    one_value(last.expect("at least one product"));
    let seconds = start.elapsed().as_secs_f64();
    Matmul {
        n,
        repeats,
        seconds,
        gflops: (repeats as f64 * 2.0 * (n as f64).powi(3)) / seconds / 1e9,
    }
}

/// The figures as Markdown.
fn render(report: &Throughput) -> String {
    let m = &report.model;
    let mut out = format!(
        "# Throughput: {}, {} profile, {} backend ({})\n\nmachine: {}, {} threads; model \
         ({}, {}, {}), context {}, state dimension {}\n\n",
        report.system,
        report.profile,
        report.backend,
        report.device,
        report.machine.summary(),
        report.machine.threads,
        m.d_model,
        m.n_layer,
        m.n_head,
        m.context,
        m.state_dim,
    );
    out.push_str("| measurement | rate | detail |\n| --- | --- | --- |\n");
    if let Some(training) = &report.training {
        for rate in &training.phases {
            let phase = match rate.phase {
                Phase::Dynamics => "G",
                Phase::Lyapunov => "V",
            };
            out.push_str(&format!(
                "| LILAD step, {phase} phase | {:.3} steps/s | {:.1} ms a step, {} steps after \
                 {} untimed; batch {}, {} shard(s) |\n",
                rate.steps_per_s,
                rate.ms_per_step,
                rate.steps,
                training.warmup_steps,
                training.batch_tasks,
                training.batch_shards,
            ));
        }
    }
    if let Some(gamma) = &report.gamma {
        let share = gamma
            .share_of_matmul
            .map(|share| format!(", {:.0}% of the matrix multiply's", 100.0 * share))
            .unwrap_or_default();
        out.push_str(&format!(
            "| gamma bisection | {:.1} states/s | batch {}, {} attenuated, {} calls; {:.1} \
             Gflop/s{share} |\n",
            gamma.states_per_s, gamma.batch, gamma.attenuated, gamma.repeats, gamma.gflops,
        ));
    }
    if let Some(matmul) = &report.matmul {
        out.push_str(&format!(
            "| f32 matrix multiply | {:.1} Gflop/s | {n} x {n}, {} products |\n",
            matmul.gflops,
            matmul.repeats,
            n = matmul.n,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn args(extra: &[&str]) -> Args {
        let mut argv = vec!["throughput", "--quiet"];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).unwrap().args
    }

    #[test]
    fn smoke_profile_times_both_phases_certification_and_the_product() {
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("throughput.json");
        let pools = dir.path().join("pools");
        let (json_arg, pools_arg) = (json.to_str().unwrap(), pools.to_str().unwrap());
        run(args(&[
            "--profile",
            "smoke",
            "--steps",
            "15",
            "--warmup",
            "2",
            "--batch",
            "40",
            "--repeats",
            "2",
            "--matmul",
            "32",
            "--matmul-repeats",
            "3",
            "--json",
            json_arg,
            "--pools",
            pools_arg,
        ]))
        .unwrap();
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(written["backend"], "flex");
        assert_eq!(written["model"]["d_model"], 16);
        // The smoke alternation (5 steps of each phase): 15 steps after 2 give G 8, V 7.
        let phases = written["training"]["phases"].as_array().unwrap();
        let steps: Vec<_> = phases
            .iter()
            .map(|p| (p["phase"].as_str().unwrap(), p["steps"].as_u64().unwrap()))
            .collect();
        assert_eq!(steps, [("dynamics", 8), ("lyapunov", 7)]);
        for phase in phases {
            assert!(phase["steps_per_s"].as_f64().unwrap() > 0.0);
        }
        let gamma = &written["gamma"];
        assert_eq!(gamma["batch"], 40);
        assert_eq!(gamma["context"], 16);
        let attenuated = gamma["attenuated"].as_u64().unwrap();
        let queries = gamma["queries_per_call"].as_u64().unwrap();
        // Near the origin the untrained G's offset makes V grow: every state is attenuated.
        assert_eq!(attenuated, 40);
        // Each state 3 queries, each attenuated one at least 1 more and at most 18, one past
        // bisection's 17 from [0, 1] down to the default tolerance 1e-5 (2^-17 < 1e-5 <
        // 2^-16); on these smooth untrained models fewer than bisection's in all.
        assert!(
            queries > 40 * (3 + 1) && queries < 40 * (3 + 17),
            "{queries} queries"
        );
        assert!(gamma["states_per_s"].as_f64().unwrap() > 0.0);
        assert!(gamma["share_of_matmul"].as_f64().unwrap() > 0.0);
        assert_eq!(written["matmul"]["n"], 32);
        assert_eq!(written["matmul"]["repeats"], 3);
    }

    #[test]
    fn parts_left_out_are_absent_and_bad_shards_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("t.json");
        run(args(&[
            "--profile",
            "smoke",
            "--steps",
            "0",
            "--batch",
            "0",
            "--matmul",
            "8",
            "--json",
            json.to_str().unwrap(),
        ]))
        .unwrap();
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert!(written.get("training").is_none() && written.get("gamma").is_none());
        assert_eq!(
            written["matmul"]["gflops"].as_f64().map(|g| g > 0.0),
            Some(true)
        );
        let err = run(args(&["--profile", "smoke", "--batch-shards", "9"])).unwrap_err();
        let err = err.to_string();
        assert!(
            err.contains("--batch-shards 9 exceeds the profile's 4 prompts"),
            "{err}"
        );
    }
}
