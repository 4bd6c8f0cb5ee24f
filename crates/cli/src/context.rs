//! `lilad context`: a test-time context file cut from a recorded trajectory.
//!
//! Rows `start` to `start + pairs` of the trajectory give `pairs` pairs `[x_t, x_{t+1}]`, one
//! a row, in the trajectory's own coordinates: what `lilad predict --context` reads (a model
//! trained on a shifted pool takes them as they were recorded). The state after the last pair
//! is printed as the `--x0` that continues the trajectory.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_dataset::recorded::{read_trajectory, write_npy_matrix};

use crate::util::join_values;

/// Arguments of `lilad context`.
#[derive(clap::Args)]
pub struct Args {
    /// A recorded trajectory: one state a row, as CSV (a header line allowed) or a `.npy`
    /// array `[rows, d]`.
    #[arg(long)]
    from: PathBuf,
    /// Pairs to cut.
    #[arg(long)]
    pairs: usize,
    /// The row of the first pair's first state.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Output: a `.npy` array `[pairs, 2 d]`, or CSV with a header for any other name;
    /// written atomically.
    #[arg(long)]
    out: PathBuf,
}

/// `lilad context`: reads the trajectory, cuts the pairs, writes them.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.pairs > 0, "--pairs must be at least 1");
    // `start + pairs` is the row of the state after the last pair: it must exist, so it
    // must also be a number.
    let end = args.start.checked_add(args.pairs).with_context(|| {
        format!(
            "--start {} with --pairs {}: the last pair would end past row {} (start + pairs \
             overflows), beyond any file; give a --start below the trajectory's rows",
            args.start,
            args.pairs,
            usize::MAX
        )
    })?;
    let (trajectory, names) = read_trajectory(&args.from)?;
    let rows = trajectory.rows();
    let values = trajectory
        .context(args.start, args.pairs)
        .with_context(|| {
            // Rows after `start` make that many pairs: `rows - start - 1`, or none.
            let available = rows.saturating_sub(args.start).saturating_sub(1);
            format!(
                "{}: {rows} rows hold {available} pairs from row {}; lower --pairs or --start",
                args.from.display(),
                args.start
            )
        })?;
    let d = trajectory.dim;
    let is_npy = args
        .out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if is_npy {
        write_npy_matrix(&args.out, 2 * d, &values)?;
    } else {
        let text = csv_text(&values, d, &names)?;
        lilad_dataset::atomic::write_atomic(&args.out, text.as_bytes())
            .with_context(|| format!("writing {}", args.out.display()))?;
    }
    let next = trajectory.state(end);
    eprintln!(
        "wrote {} pairs of {} (rows {} to {}) to {}; --x0 {} continues the trajectory",
        args.pairs,
        args.from.display(),
        args.start,
        end,
        args.out.display(),
        join_values(next).replace(' ', "")
    );
    Ok(())
}

/// The pairs as CSV: a header (the trajectory's state names, then `next_` and each), then one
/// pair a row.
fn csv_text(values: &[f64], d: usize, names: &[String]) -> Result<String> {
    let names: Vec<String> = if names.len() == d {
        names.to_vec()
    } else {
        (1..=d).map(|i| format!("x{i}")).collect()
    };
    let mut writer = csv::Writer::from_writer(Vec::new());
    let header: Vec<String> = names
        .iter()
        .cloned()
        .chain(names.iter().map(|n| format!("next_{n}")))
        .collect();
    writer.write_record(&header)?;
    for row in values.chunks(2 * d) {
        writer.write_record(row.iter().map(f64::to_string))?;
    }
    Ok(String::from_utf8(writer.into_inner()?)?)
}
