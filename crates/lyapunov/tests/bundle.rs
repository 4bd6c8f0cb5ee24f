//! A trained-model bundle's checksums: written with it, checked on loading, a damaged file an
//! error naming it, and a bundle saved without them still loading, unchecked.

use std::fs;
use std::path::Path;

use lilad_dataset::StateScale;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{LyapunovConfig, Method, TrainedInfo, TrainedModel};
use lilad_tensor::{BackendKind, Device};

fn bundle(dir: &Path, device: &Device) {
    let transformer = InContextTransformerConfig::new(2, 1)
        .with_d_model(8)
        .with_n_layer(1)
        .with_n_head(2)
        .with_max_context(8);
    let model = TrainedModel {
        info: TrainedInfo {
            method: Method::Lilad,
            system: "test".into(),
            beta: 0.95,
            beta_source: None,
            steps: 0,
            scale: StateScale::identity(2),
            checksums: None,
            shift: None,
        },
        dynamics: InContextTransformerConfig::new(2, 2)
            .with_d_model(8)
            .with_n_layer(1)
            .with_n_head(2)
            .with_max_context(8)
            .init_seeded(1, device),
        lyapunov: Some(LyapunovConfig::with_quadratic(transformer, 2).init_seeded(2, device)),
    };
    model.save(dir).unwrap();
}

#[test]
fn a_saved_bundle_loads_checked_and_every_file_has_a_checksum() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let loaded = TrainedModel::load(dir.path(), &device).unwrap();
    assert!(loaded.checked());
    let files: Vec<&str> = loaded
        .info
        .checksums
        .as_ref()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(
        files,
        [
            "dynamics/config.json",
            "dynamics/model.bpk",
            "lyapunov/config.json",
            "lyapunov/model.bpk"
        ]
    );
}

#[test]
fn a_flipped_bit_in_any_model_file_is_an_error_naming_it() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    for file in [
        "dynamics/model.bpk",
        "lyapunov/model.bpk",
        "lyapunov/config.json",
    ] {
        let path = dir.path().join(file);
        let original = fs::read(&path).unwrap();
        let mut bytes = original.clone();
        let at = bytes.len() / 2;
        bytes[at] ^= 0x10;
        fs::write(&path, &bytes).unwrap();
        let err = TrainedModel::load(dir.path(), &device)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(file) && err.contains("checksum"),
            "{file}: {err}"
        );
        fs::write(&path, original).unwrap();
    }
    assert!(TrainedModel::load(dir.path(), &device).is_ok());
}

#[test]
fn a_bundle_without_checksums_loads_unchecked_and_one_without_an_entry_is_refused() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let json: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&json_path).unwrap()).unwrap();

    let mut legacy = json.clone();
    legacy.as_object_mut().unwrap().remove("checksums");
    fs::write(&json_path, legacy.to_string()).unwrap();
    let loaded = TrainedModel::load(dir.path(), &device).unwrap();
    assert!(!loaded.checked());

    // Paths the JSON names are never read: an entry for another file does not stand in for
    // the missing one.
    let mut edited = json;
    let checksums = edited["checksums"].as_object_mut().unwrap();
    let value = checksums.remove("dynamics/model.bpk").unwrap();
    checksums.insert("../../dynamics/model.bpk".into(), value);
    fs::write(&json_path, edited.to_string()).unwrap();
    let err = TrainedModel::load(dir.path(), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no checksum of `dynamics/model.bpk`"), "{err}");
}
