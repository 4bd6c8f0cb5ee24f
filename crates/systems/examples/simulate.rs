//! Loads a system and simulates one ground-truth trajectory from its nominal parameters.
//!
//! ```text
//! cargo run -p lilad-systems --example simulate [-- SYSTEM [STEPS]]
//! ```
//!
//! `SYSTEM` is a built-in name (`sp`, `dp`, `mg`, `seir`, `pde`; `sp` by default) or a path to
//! a system file such as `data/systems/dp.toml`. The trajectory starts from the system's first
//! test initial state (or one drawn from its initial-state sampler) and runs `STEPS` steps (20
//! by default). A random draw of the parameters follows, as a pool would make it.

use lilad_systems::SystemSpec;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let system = args.next().unwrap_or_else(|| "sp".to_string());
    let steps: usize = match args.next() {
        Some(steps) => steps.parse()?,
        None => 20,
    };

    let spec = SystemSpec::load(&system)?;
    let d = spec.dim();
    println!(
        "{} ({}): {d} states [{}], dt = {}, beta = {}",
        spec.name,
        spec.title,
        spec.state_names.join(", "),
        spec.discretisation.dt,
        spec.beta
    );

    let nominal = spec.nominal_parameters();
    let names = &spec.parameters.names;
    let shown: Vec<String> = names
        .iter()
        .zip(&nominal)
        .map(|(name, value)| format!("{name} = {value}"))
        .collect();
    println!("nominal parameters: {}", shown.join(", "));

    let task = spec.task(&nominal)?;
    let x0 = match spec.test.initial_states.first() {
        Some(x0) => x0.clone(),
        None => spec.sample_initial_states(spec.test.seed, 0, 1),
    };
    let trajectory = task.rollout(&x0, steps); // [steps + 1, d]
    println!("step  time     state (first {} coordinates)", d.min(4));
    for (k, x) in trajectory.chunks(d).enumerate() {
        let shown: Vec<String> = x.iter().take(4).map(|v| format!("{v:+.5}")).collect();
        println!(
            "{k:4}  {:7.2}  {}",
            k as f64 * spec.discretisation.dt,
            shown.join("  ")
        );
    }

    // A random task, as a pool draws it: parameters from the system's distribution.
    let drawn = &spec.draw_tasks(1, 1)[0];
    let last = final_norm(&drawn.rollout(&x0, steps), d);
    println!(
        "a random draw (seed 1): parameters {:?}, |x_{steps}| = {:.5}",
        drawn.params, last
    );
    Ok(())
}

/// Euclidean norm of the last state of a trajectory `[T + 1, d]`.
fn final_norm(trajectory: &[f64], d: usize) -> f64 {
    let last = &trajectory[trajectory.len() - d..];
    last.iter().map(|v| v * v).sum::<f64>().sqrt()
}
