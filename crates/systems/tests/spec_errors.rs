//! Malformed or inconsistent system files are rejected with the file and the field named.

use lilad_systems::{SpecError, SystemSpec};

const SP: &str = include_str!("../data/sp.toml");

fn error_of(text: &str) -> String {
    let err = SystemSpec::from_toml_str(text, "variants/my-sp.toml")
        .expect_err("the file must be rejected");
    err.to_string()
}

fn assert_mentions(message: &str, parts: &[&str]) {
    for p in parts {
        assert!(
            message.contains(p),
            "message {message:?} should mention {p:?}"
        );
    }
}

#[test]
fn the_shipped_files_are_valid() {
    for name in lilad_systems::BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        assert_eq!(spec.name, name);
        assert_eq!(spec.dim(), spec.model.dim());
    }
    assert_eq!(SystemSpec::builtin("pde").unwrap().dim(), 100);
}

#[test]
fn unknown_field() {
    let text = SP.replace("beta = 0.995", "beta = 0.995\nbta = 0.9");
    assert_mentions(
        &error_of(&text),
        &["variants/my-sp.toml", "unknown field", "bta"],
    );
}

#[test]
fn unknown_field_in_a_nested_table() {
    let text = SP.replace("substeps = 10", "substeps = 10\nsub_steps = 3");
    assert_mentions(&error_of(&text), &["variants/my-sp.toml", "sub_steps"]);
}

#[test]
fn mean_vector_of_the_wrong_length() {
    let text = SP.replace("mean = [9.8, 3.0, 0.5]", "mean = [9.8, 3.0]");
    assert_mentions(
        &error_of(&text),
        &[
            "variants/my-sp.toml",
            "parameters.mean",
            "3 entries",
            "got 2",
        ],
    );
}

#[test]
fn negative_variance() {
    let text = SP.replace(
        "variance = [1.0, 1.0, 0.01]",
        "variance = [1.0, -1.0, 0.01]",
    );
    assert_mentions(
        &error_of(&text),
        &[
            "variants/my-sp.toml",
            "parameters.variance[1]",
            ">= 0",
            "-1",
        ],
    );
}

#[test]
fn non_positive_dt() {
    for dt in ["0.0", "-0.5"] {
        let text = SP.replace("dt = 0.5", &format!("dt = {dt}"));
        assert_mentions(
            &error_of(&text),
            &["variants/my-sp.toml", "discretisation.dt", "positive"],
        );
    }
}

#[test]
fn wrong_parameter_names_box_lengths_and_beta() {
    let text = SP.replace(r#"names = ["g", "l", "b"]"#, r#"names = ["g", "L", "b"]"#);
    assert_mentions(
        &error_of(&text),
        &["parameters.names", r#"["g", "l", "b"]"#],
    );
    let text = SP.replace("low = [-1.0, -1.0]", "low = [-1.0, -1.0, 0.0]");
    assert_mentions(&error_of(&text), &["initial_states.box.low", "2 entries"]);
    let text = SP.replace("beta = 0.995", "beta = 1.2");
    assert_mentions(&error_of(&text), &["field `beta`", "(0, 1)"]);
    let text = SP.replace("seed = 1001", "seed = 1");
    assert_mentions(&error_of(&text), &["test.seed", "differ"]);
    let text = SP.replace("[0.8, 0.0], ", "[0.8], ");
    assert_mentions(&error_of(&text), &["test.initial_states[0]", "2 entries"]);
    let text = SP.replace(
        "lower_bounds = [0.0, 0.5, 0.0]",
        "lower_bounds = [0.0, 0.5]",
    );
    assert_mentions(&error_of(&text), &["parameters.lower_bounds", "3 entries"]);
    let text = SP.replace(
        "lower_bounds = [0.0, 0.5, 0.0]",
        "lower_bounds = [0.0, 3.5, 0.0]",
    );
    assert_mentions(
        &error_of(&text),
        &["parameters.lower_bounds[1]", "below the mean of `l`"],
    );
    let text = SP.replace("scheme = \"rk4\"", "scheme = \"rk5\"");
    assert_mentions(&error_of(&text), &["variants/my-sp.toml", "rk5"]);
}

#[test]
fn microgrid_line_to_a_missing_bus() {
    let mg = include_str!("../data/mg.toml").replace("{ from = 4, to = 5", "{ from = 4, to = 6");
    let message = SystemSpec::from_toml_str(&mg, "mg.toml")
        .unwrap_err()
        .to_string();
    assert_mentions(
        &message,
        &["mg.toml", "model.microgrid.lines[4].to", "1..=5"],
    );
}

#[test]
fn missing_file_and_unknown_system() {
    let err = SystemSpec::from_file("no/such/system.toml").unwrap_err();
    assert!(matches!(err, SpecError::Io { .. }));
    assert_mentions(&err.to_string(), &["no/such/system.toml"]);
    assert_mentions(
        &SystemSpec::load("nope").unwrap_err().to_string(),
        &["unknown system `nope`", "sp, dp"],
    );
}

#[test]
fn user_input_errors_name_the_problem() {
    let spec = SystemSpec::builtin("sp").unwrap();
    assert_mentions(
        &spec
            .parameters_with(&[("gg".into(), 1.0)])
            .unwrap_err()
            .to_string(),
        &["no parameter `gg`", "\"g\""],
    );
    assert_mentions(
        &spec.task(&[9.8, -3.0, 0.5]).unwrap_err().to_string(),
        &["`l`", "positive"],
    );
    assert_mentions(
        &spec.check_state("x0", &[1.0]).unwrap_err().to_string(),
        &["x0", "2 values", "got 1"],
    );
    assert_mentions(
        &spec
            .check_state("x0", &[1.0, f64::INFINITY])
            .unwrap_err()
            .to_string(),
        &["x0[1]", "finite"],
    );
}

#[test]
fn the_stress_axes_default_when_the_table_is_missing_and_read_back_when_given() {
    let start = SP
        .find("\n# The stress sweep")
        .expect("sp.toml has a [stress] table");
    let without = &SP[..start];
    let spec = SystemSpec::from_toml_str(without, "variants/my-sp.toml").unwrap();
    assert_eq!(spec.stress, lilad_systems::StressAxes::default());
    let text = SP.replace("scales = [1.0, 2.0, 3.0, 5.0]", "scales = [1.0, 4.0]");
    let spec = SystemSpec::from_toml_str(&text, "variants/my-sp.toml").unwrap();
    assert_eq!(spec.stress.scales, vec![1.0, 4.0]);
}

#[test]
fn bad_stress_axes_name_the_field() {
    for (from, to, parts) in [
        (
            "noise = [0.0, 0.01, 0.05, 0.1]",
            "noise = [0.0, -0.05]",
            &["stress.noise[1]", "at least 0", "-0.05"][..],
        ),
        (
            "noise = [0.0, 0.01, 0.05, 0.1]",
            "noise = []",
            &["stress.noise", "at least one value"][..],
        ),
        (
            "scales = [1.0, 2.0, 3.0, 5.0]",
            "scales = []",
            &["stress.scales", "at least one value"][..],
        ),
        (
            "scales = [1.0, 2.0, 3.0, 5.0]",
            "scales = [1.0, 0.0]",
            &["stress.scales[1]", "positive"][..],
        ),
        (
            "context_pairs = [4, 8, 16]",
            "context_pairs = []",
            &["stress.context_pairs", "at least one value"][..],
        ),
        (
            "context_pairs = [4, 8, 16]",
            "context_pairs = [4, 0]",
            &["stress.context_pairs[1]", "at least 1"][..],
        ),
        (
            "horizon_factor = 4",
            "horizon_factor = 0",
            &["stress.horizon_factor", "at least 1"][..],
        ),
    ] {
        assert!(SP.contains(from), "sp.toml holds {from}");
        let message = error_of(&SP.replace(from, to));
        let mut expected = vec!["variants/my-sp.toml"];
        expected.extend_from_slice(parts);
        assert_mentions(&message, &expected);
    }
}
