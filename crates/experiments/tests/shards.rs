//! The shards of the experiment matrix, the cache locks' holders and the Slurm scripts: the
//! library's parts of `--shard`, `--status` and `lilad slurm submit`.

use std::path::Path;

use lilad_experiments::MethodId;
use lilad_experiments::lock::{holder, lock_entry, this_host};
use lilad_experiments::reproduce::{Shard, ShardArg, assign, cells, shard_of_models};
use lilad_experiments::slurm::{SlurmOptions, scripts, submit, write};
use proptest::prelude::*;

#[test]
fn shard_flags_outside_one_to_n_are_errors_naming_the_flag() {
    for (given, wanted) in [
        ("0/2", "counts from 1 to N"),
        ("3/2", "1 to 2 here"),
        ("1/0", "at least 1"),
        ("two", "give I/N"),
        ("1/", "give I/N"),
    ] {
        let err = given.parse::<ShardArg>().unwrap_err().to_string();
        assert!(err.starts_with("--shard"), "{given}: {err}");
        assert!(err.contains(wanted), "{given}: {err}");
    }
    assert_eq!(
        "2/3".parse::<ShardArg>().unwrap(),
        ShardArg::Fixed(Shard { index: 2, count: 3 })
    );
    assert_eq!("slurm".parse::<ShardArg>().unwrap(), ShardArg::Slurm);
}

#[test]
fn slurm_shards_come_from_the_array_variables() {
    let err = ShardArg::Slurm.resolve(|_| None).unwrap_err().to_string();
    assert!(
        err.starts_with("--shard slurm") && err.contains("SLURM_ARRAY_TASK_ID"),
        "{err}"
    );
    let vars = |id: &'static str| {
        move |name: &str| match name {
            "SLURM_ARRAY_TASK_ID" => Some(id.to_string()),
            "SLURM_ARRAY_TASK_COUNT" => Some("3".to_string()),
            _ => None,
        }
    };
    assert_eq!(
        ShardArg::Slurm.resolve(vars("0")).unwrap(),
        Shard { index: 1, count: 3 }
    );
    assert_eq!(
        ShardArg::Slurm.resolve(vars("2")).unwrap(),
        Shard { index: 3, count: 3 }
    );
    let err = ShardArg::Slurm.resolve(vars("3")).unwrap_err().to_string();
    assert!(err.starts_with("--shard 4/3"), "{err}");
    let err = ShardArg::Slurm.resolve(vars("x")).unwrap_err().to_string();
    assert!(err.contains("not a whole number"), "{err}");
}

#[test]
fn a_warm_started_lilad_shares_its_icl_cell() {
    // ICL, LILAD from that ICL, MAML.
    assert_eq!(cells(&[None, Some(0), None]), vec![vec![0, 1], vec![2]]);
    // The cell costs 5 against MAML's 2: alone in the first shard.
    assert_eq!(
        shard_of_models(&[1.0, 4.0, 2.0], &[None, Some(0), None], 2),
        vec![1, 1, 2]
    );
}

#[test]
fn equal_cells_split_evenly() {
    let shards = assign(&[1.0; 6], 3);
    for s in 0..3 {
        assert_eq!(shards.iter().filter(|&&x| x == s).count(), 2);
    }
    // The costliest alone against the rest.
    assert_eq!(assign(&[1.0, 5.0, 2.0, 2.0], 2), vec![1, 0, 1, 1]);
}

proptest! {
    #[test]
    fn every_cell_lands_in_exactly_one_shard(
        systems in 1usize..6,
        seeds in 1usize..5,
        methods in 1usize..=6,
        warm in any::<bool>(),
        count in 1usize..=100,
        costs in proptest::collection::vec(0.0f64..1e6, 100),
    ) {
        // The plan's shape: system by system, seed by seed, the methods in order, a
        // warm-started LILAD and matched ICL after their ICL.
        let methods = &MethodId::ALL[..methods];
        let mut after = Vec::new();
        for _ in 0..systems * seeds {
            let mut icl = None;
            for &method in methods {
                after.push(match method {
                    MethodId::Lilad | MethodId::IclMatched if warm => icl,
                    _ => None,
                });
                if method == MethodId::Icl {
                    icl = Some(after.len() - 1);
                }
            }
        }
        let costs: Vec<f64> = (0..after.len()).map(|i| costs[i % costs.len()]).collect();
        let cells = cells(&after);
        // Every model in exactly one cell.
        let mut members: Vec<usize> = cells.iter().flatten().copied().collect();
        members.sort_unstable();
        prop_assert_eq!(members, (0..after.len()).collect::<Vec<_>>());
        // Every cell in exactly one shard of 1..=N, with the model it starts from.
        let shard = shard_of_models(&costs, &after, count);
        prop_assert_eq!(shard.len(), after.len());
        prop_assert!(shard.iter().all(|&s| (1..=count).contains(&s)));
        for (i, from) in after.iter().enumerate() {
            if let Some(from) = from {
                prop_assert_eq!(shard[i], shard[*from]);
            }
        }
        // Dealt the costliest first to the lightest, no shard ends more than one cell's
        // cost above another.
        let cell_costs: Vec<f64> =
            cells.iter().map(|c| c.iter().map(|&i| costs[i]).sum()).collect();
        let mut load = vec![0.0f64; count];
        for (i, &s) in shard.iter().enumerate() {
            load[s - 1] += costs[i];
        }
        let largest = cell_costs.iter().copied().fold(0.0, f64::max);
        let (lo, hi) = load
            .iter()
            .fold((f64::MAX, 0.0f64), |(lo, hi), &l| (lo.min(l), hi.max(l)));
        prop_assert!(hi - lo <= largest * (1.0 + 1e-9) + 1e-9);
        // The same plan gives the same split.
        prop_assert_eq!(shard_of_models(&costs, &after, count), shard);
    }
}

#[test]
fn a_held_lock_names_its_host_and_pid() {
    let dir = tempfile::tempdir().unwrap();
    let entry = dir.path().join("models").join("sp-icl-0123");
    assert_eq!(holder(&entry).unwrap(), None, "no lock file yet");
    let held = lock_entry(&entry, || panic!("nobody holds it yet")).unwrap();
    let record = format!("{} {}", this_host(), std::process::id());
    assert_eq!(holder(&entry).unwrap(), Some(Some(record)));
    drop(held);
    assert_eq!(holder(&entry).unwrap(), None);
}

fn options() -> SlurmOptions {
    SlurmOptions {
        tasks: 3,
        parallel: Some(2),
        partition: Some("gpu".into()),
        gpus_per_task: Some(1),
        cpus_per_task: Some(8),
        time: Some("2-00:00:00".into()),
        sbatch_args: vec!["--mem=32G".into(), "--account=lab".into()],
    }
}

#[test]
fn the_scripts_carry_the_array_the_options_and_the_command() {
    let args: Vec<String> = ["--profile", "smoke", "--out", "my results", "--force"]
        .map(String::from)
        .to_vec();
    let scripts = scripts(
        Path::new("/opt/lilad"),
        Path::new("/home/u/run"),
        &args,
        Path::new("/home/u/run/my results/smoke"),
        &options(),
    )
    .unwrap();
    let array = &scripts.array;
    for line in [
        "#SBATCH --array=0-2%2",
        "#SBATCH --partition=gpu",
        "#SBATCH --gpus-per-task=1",
        "#SBATCH --cpus-per-task=8",
        "#SBATCH --time=2-00:00:00",
        "#SBATCH --mem=32G",
        "#SBATCH --account=lab",
        "cd /home/u/run",
        "exec /opt/lilad reproduce-table1 --profile smoke --out 'my results' --force \
         --shard slurm",
    ] {
        assert!(array.lines().any(|l| l == line), "{line}\n{array}");
    }
    let assemble = &scripts.assemble;
    assert!(!assemble.contains("--array"), "{assemble}");
    assert!(
        assemble
            .lines()
            .any(|l| l == "exec /opt/lilad reproduce-table1 --profile smoke --out 'my results'"),
        "the assembling job evaluates, without --force or --shard:\n{assemble}"
    );
    assert!(assemble.contains("#SBATCH --partition=gpu"));
    let [first, second] = scripts.commands();
    assert_eq!(
        first,
        "ARRAY_JOB=$(sbatch --parsable '/home/u/run/my results/smoke/slurm/shards.sh')"
    );
    assert!(
        second.contains("--dependency=afterok:$ARRAY_JOB"),
        "{second}"
    );
}

#[test]
fn an_empty_array_and_no_parallel_tasks_are_errors_naming_the_flag() {
    let root = Path::new("r/smoke");
    let err = scripts(
        Path::new("lilad"),
        Path::new("."),
        &[],
        root,
        &SlurmOptions {
            tasks: 0,
            ..options()
        },
    )
    .unwrap_err();
    assert!(err.to_string().starts_with("--tasks"), "{err}");
    let err = scripts(
        Path::new("lilad"),
        Path::new("."),
        &[],
        root,
        &SlurmOptions {
            parallel: Some(0),
            ..options()
        },
    )
    .unwrap_err();
    assert!(err.to_string().starts_with("--parallel"), "{err}");
}

#[test]
fn a_missing_sbatch_says_how_to_install_slurm_or_shard_by_hand() {
    let dir = tempfile::tempdir().unwrap();
    let scripts = scripts(
        Path::new("lilad"),
        dir.path(),
        &[],
        &dir.path().join("smoke"),
        &options(),
    )
    .unwrap();
    write(&scripts).unwrap();
    let missing = dir.path().join("no-such-sbatch");
    let err = submit(&scripts, &missing).unwrap_err().to_string();
    assert!(
        err.contains("not found") && err.contains("apt-get install slurm-client"),
        "{err}"
    );
    assert!(err.contains("--shard I/N"), "{err}");
}
