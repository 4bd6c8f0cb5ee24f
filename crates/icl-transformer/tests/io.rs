//! Save / load round trips and clear errors for inputs or files that do not
//! fit the model.

mod common;

use common::{max_abs_diff, normal_tensor, tiny_config};
use lilad_icl_transformer::{
    CONFIG_FILE, InContextTransformer, InContextTransformerConfig, MatrixLayout, ModelError,
};
use lilad_tensor::{BackendKind, tensor_to_vec};

#[test]
fn save_load_round_trip_gives_identical_outputs() {
    let device = BackendKind::Flex.device();
    let model = tiny_config().init_seeded(11, &device);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let loaded = InContextTransformer::load(dir.path(), &device).unwrap();
    assert_eq!(loaded.config(), model.config());
    let x = normal_tensor(1, [2, 5, 2], &device);
    let y = normal_tensor(2, [2, 5, 2], &device);
    let before = tensor_to_vec(model.forward(x.clone(), y.clone()).unwrap());
    let after = tensor_to_vec(loaded.forward(x, y).unwrap());
    assert_eq!(before, after);
    // A freshly initialised model differs, so the comparison can fail.
    let fresh = tiny_config().init_seeded(12, &device);
    let other = tensor_to_vec(
        fresh
            .forward(
                normal_tensor(1, [2, 5, 2], &device),
                normal_tensor(2, [2, 5, 2], &device),
            )
            .unwrap(),
    );
    assert_ne!(before, other);
}

/// A model whose `config.json` has no `matrix_layout` field loads in the rows layout, the
/// layout such a configuration describes, and computes what it computed. A model in the
/// columns layout keeps it through a round trip, and the layouts are different functions of
/// the same weights (so the comparisons above can fail).
#[test]
fn a_config_without_the_matrix_layout_loads_in_rows() {
    let device = BackendKind::Flex.device();
    let x = || normal_tensor(1, [2, 5, 2], &device);
    let y = || normal_tensor(2, [2, 5, 2], &device);
    // A fixed-origin model in `layout`, saved into a directory of its own.
    let saved_in = |layout| {
        let model = tiny_config()
            .with_fixed_origin(true)
            .with_matrix_layout(Some(layout))
            .init_seeded(5, &device);
        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        (model, dir)
    };

    let (rows, dir) = saved_in(MatrixLayout::Rows);
    let path = dir.path().join(CONFIG_FILE);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(json["matrix_layout"], "rows");
    json.as_object_mut().unwrap().remove("matrix_layout");
    std::fs::write(&path, json.to_string()).unwrap();
    let loaded = InContextTransformer::load(dir.path(), &device).unwrap();
    assert_eq!(loaded.config().matrix_layout, None);
    assert_eq!(loaded.config().layout(), MatrixLayout::Rows);
    let by_rows = tensor_to_vec(rows.forward(x(), y()).unwrap());
    assert_eq!(tensor_to_vec(loaded.forward(x(), y()).unwrap()), by_rows);

    let (columns, dir) = saved_in(MatrixLayout::Columns);
    let loaded = InContextTransformer::load(dir.path(), &device).unwrap();
    assert_eq!(loaded.config().layout(), MatrixLayout::Columns);
    let by_columns = tensor_to_vec(columns.forward(x(), y()).unwrap());
    assert_eq!(tensor_to_vec(loaded.forward(x(), y()).unwrap()), by_columns);
    let apart = by_rows
        .iter()
        .zip(&by_columns)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(apart > 1e-4, "the two layouts agree to {apart}");
}

/// Saves a tiny model, rewrites its config with `edit`, and loads it.
fn load_with_edited_config(
    edit: impl FnOnce(InContextTransformerConfig) -> InContextTransformerConfig,
) -> ModelError {
    let device = BackendKind::Flex.device();
    let model = tiny_config().init(&device);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    edit(tiny_config())
        .save_json(&dir.path().join(CONFIG_FILE))
        .unwrap();
    InContextTransformer::load(dir.path(), &device).unwrap_err()
}

#[test]
fn weights_of_another_width_are_a_clear_error() {
    // Narrower: wider would take more bytes than the weights file holds, refused first (below).
    let err = load_with_edited_config(|config| config.with_d_model(8));
    let message = err.to_string();
    assert!(matches!(err, ModelError::Weights { .. }), "{message}");
    assert!(message.contains("shape mismatch"), "{message}");
    assert!(message.contains("d_model 8"), "{message}");
    assert!(message.contains("ln_f.gamma"), "{message}");
}

#[test]
fn sizes_the_weights_file_cannot_hold_are_refused_naming_the_field() {
    for (edit, says) in [
        (tiny_config().with_d_model(32), "d_model = 32"),
        (tiny_config().with_n_layer(1_000_000), "n_layer = 1000000"),
        (
            tiny_config().with_max_context(usize::MAX - 1),
            "2^64 or more",
        ),
    ] {
        let err = load_with_edited_config(|_| edit);
        let message = err.to_string();
        assert!(matches!(err, ModelError::ConfigFile { .. }), "{message}");
        assert!(
            message.contains(says) && message.contains("config.json"),
            "{message}"
        );
        assert!(message.contains("model.bpk holds"), "{message}");
    }
}

/// The parameter count computed from the sizes is the model's own, in every variant of the
/// head (the check of the weights' size relies on it).
#[test]
fn the_parameter_count_is_the_models() {
    use burn::module::Module;
    let device = BackendKind::Flex.device();
    for config in [
        tiny_config(),
        tiny_config().with_n_layer(3).with_max_context(5),
        InContextTransformerConfig::new(3, 1)
            .with_d_model(12)
            .with_n_head(3),
        tiny_config().with_fixed_origin(true),
    ] {
        let model = config.init(&device);
        assert_eq!(
            config.parameter_count(),
            Some(model.num_params() as u64),
            "{}",
            config.summary()
        );
    }
}

#[test]
fn weights_of_another_depth_are_a_clear_error() {
    let err = load_with_edited_config(|config| config.with_n_layer(3));
    let message = err.to_string();
    assert!(matches!(err, ModelError::Weights { .. }), "{message}");
    assert!(message.contains("h.2."), "{message}");
}

#[test]
fn weights_of_another_state_dim_are_a_clear_error() {
    let err = load_with_edited_config(|config| InContextTransformerConfig {
        state_dim: 3,
        ..config
    });
    let message = err.to_string();
    assert!(message.contains("embedding.wte.weight"), "{message}");
}

#[test]
fn invalid_saved_config_is_rejected() {
    let err = load_with_edited_config(|config| config.with_n_head(3));
    assert!(matches!(err, ModelError::ConfigFile { .. }), "{err}");
    assert!(err.to_string().contains("config.json"), "{err}");
    assert!(err.to_string().contains("divide d_model"), "{err}");
}

#[test]
fn missing_directory_is_an_io_error() {
    let err = InContextTransformer::load("no/such/model", &BackendKind::Flex.device()).unwrap_err();
    assert!(matches!(err, ModelError::Io { .. }), "{err}");
    assert!(err.to_string().contains("config.json"), "{err}");
}

#[test]
fn inputs_that_do_not_fit_are_clear_errors() {
    let device = BackendKind::Flex.device();
    let model = tiny_config().init(&device);
    let x = normal_tensor(1, [2, 4, 3], &device);
    let err = model.forward(x.clone(), x).unwrap_err();
    assert!(err.to_string().contains("state_dim = 2"), "{err}");

    let x = normal_tensor(1, [2, 4, 2], &device);
    let err = model
        .forward(x.clone(), normal_tensor(1, [2, 3, 2], &device))
        .unwrap_err();
    assert!(err.to_string().contains("context y"), "{err}");

    let long = normal_tensor(1, [1, 10, 2], &device);
    let err = model.forward(long.clone(), long).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::TooManyPairs {
                pairs: 10,
                max: 9,
                ..
            }
        ),
        "{err}"
    );

    let cache = model.encode_context(x.clone(), x.clone()).unwrap();
    let err = model
        .query(&cache, normal_tensor(1, [2, 5, 2], &device), 5)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::PrefixOutOfRange {
                prefix: 5,
                cached: 4,
                ..
            }
        ),
        "{err}"
    );
    let err = model
        .query(&cache, normal_tensor(1, [1, 5, 2], &device), 1)
        .unwrap_err();
    assert!(err.to_string().contains("the cache's batch"), "{err}");
    let err = model
        .query(&cache, normal_tensor(1, [2, 5, 1], &device), 1)
        .unwrap_err();
    assert!(err.to_string().contains("state_dim"), "{err}");
    let err = model
        .query_prefixes(&cache, normal_tensor(1, [2, 5, 2], &device), &[0, 1])
        .unwrap_err();
    assert!(err.to_string().contains("one per prefix"), "{err}");
}

#[test]
fn invalid_config_is_an_error_not_a_panic() {
    let device = BackendKind::Flex.device();
    let err = tiny_config().with_n_head(5).try_init(&device).unwrap_err();
    assert!(err.to_string().contains("n_head (5)"), "{err}");
    assert!(
        InContextTransformerConfig {
            output_dim: 0,
            ..tiny_config()
        }
        .try_init(&device)
        .is_err()
    );
}

#[test]
fn weights_copied_by_record_give_the_same_outputs() {
    use burn::module::Module;
    let device = BackendKind::Flex.seeded_device(3, false);
    let model = tiny_config().init(&device);
    let copy = tiny_config()
        .init(&BackendKind::Flex.seeded_device(4, false))
        .try_load_record(model.clone().into_record())
        .unwrap();
    let x = normal_tensor(1, [1, 6, 2], &device);
    assert_eq!(
        max_abs_diff(
            model.forward(x.clone(), x.clone()).unwrap(),
            copy.forward(x.clone(), x).unwrap()
        ),
        0.0
    );
}
