//! Recorded trajectories of a system lilad does not ship: a damped Duffing oscillator,
//!
//! ```text
//! x' = v,    v' = -delta v - alpha x - b x^3,    alpha, b, delta > 0,
//! ```
//!
//! globally asymptotically stable at the origin (its energy `v^2/2 + alpha x^2/2 + b x^4/4`
//! decreases wherever `v != 0`). Each task is one unknown operating condition
//! `(alpha, b, delta)`; each trajectory starts from a random state and is sampled every `dt`.
//! The position is written with a sensor offset, so the data settle at `(offset, 0)`, not at
//! the origin, as recorded data often do: `cargo xtask pool --shift` takes it back out.
//!
//! ```text
//! cargo run --release -p lilad-dataset --example duffing_trajectories -- OUT_DIR [TASKS]
//! ```
//! writes `OUT_DIR/condition-<k>/run-<j>.csv` (even tasks, with a header) or `.npy` (odd
//! tasks), `TASKS` tasks (24 by default) of 6 trajectories of 60 rows.

use std::path::PathBuf;

use lilad_dataset::recorded::write_npy_matrix;
use lilad_systems::rng::{Purpose, stream};
use lilad_systems::{Discretisation, Scheme, Stepper, VectorField};
use rand::Rng;

/// `x' = v, v' = -delta v - alpha x - b x^3`.
struct Duffing {
    alpha: f64,
    b: f64,
    delta: f64,
}

impl VectorField for Duffing {
    fn dim(&self) -> usize {
        2
    }

    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        dxdt[0] = x[1];
        dxdt[1] = -self.delta * x[1] - self.alpha * x[0] - self.b * x[0].powi(3);
    }
}

const TRAJECTORIES: usize = 6;
const ROWS: usize = 60;
/// Sampling interval of the recorder.
const DT: f64 = 0.2;
/// The position sensor's offset: where the data settle.
const OFFSET: [f64; 2] = [0.5, 0.0];
const SEED: u64 = 2024;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().ok_or(
        "usage: duffing_trajectories OUT_DIR [TASKS] (writes OUT_DIR/condition-<k>/run-<j>.csv|npy)",
    )?);
    let tasks: usize = match args.next() {
        Some(text) => text
            .parse()
            .map_err(|_| format!("TASKS: `{text}` is not a whole number"))?,
        None => 24,
    };
    let discretisation = Discretisation {
        scheme: Scheme::Rk4,
        dt: DT,
        substeps: 4,
    };
    for k in 0..tasks {
        let mut rng = stream(SEED, Purpose::Parameters, k as u64);
        let system = Duffing {
            alpha: rng.random_range(0.5..1.5),
            b: rng.random_range(0.2..1.0),
            delta: rng.random_range(0.3..0.8),
        };
        let dir = out.join(format!("condition-{k:02}"));
        std::fs::create_dir_all(&dir)?;
        let mut stepper = Stepper::new(&discretisation, 2);
        for j in 0..TRAJECTORIES {
            let mut rng = stream(SEED, Purpose::InitialStates, (k * TRAJECTORIES + j) as u64);
            let mut x = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
            let mut rows = Vec::with_capacity(ROWS * 2);
            for _ in 0..ROWS {
                rows.extend([x[0] + OFFSET[0], x[1] + OFFSET[1]]);
                let mut next = [0.0; 2];
                stepper.step(&system, &x, &mut next);
                x = next;
            }
            if k % 2 == 0 {
                let mut text = String::from("position,velocity\n");
                for row in rows.chunks(2) {
                    text.push_str(&format!("{},{}\n", row[0], row[1]));
                }
                std::fs::write(dir.join(format!("run-{j}.csv")), text)?;
            } else {
                write_npy_matrix(&dir.join(format!("run-{j}.npy")), 2, &rows)?;
            }
        }
        println!(
            "condition-{k:02}: alpha {:.3}, b {:.3}, delta {:.3}",
            system.alpha, system.b, system.delta
        );
    }
    println!(
        "wrote {tasks} tasks x {TRAJECTORIES} trajectories x {ROWS} rows (dt {DT}) to {}",
        out.display()
    );
    Ok(())
}
