//! A trained-model bundle's checksums: written with it, checked on loading, a damaged file an
//! error naming it, and a bundle saved without them still loading, unchecked. Then damaged
//! copies of every file of a bundle (`trained.json` truncated at every byte, random flips of
//! each file): an error naming a file of the bundle, or a load whose checksums held; no panic,
//! and no file read outside the bundle, whatever the JSON names.

use std::fs;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

/// The error of loading the bundle in `dir`, which must fail.
fn load_error(dir: &Path, device: &Device) -> String {
    TrainedModel::load(dir, device).unwrap_err().to_string()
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
            "lyapunov/model.bpk",
            "trained.json"
        ]
    );
}

#[test]
fn an_edited_description_is_an_error_and_one_from_before_its_own_checksum_loads() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let text = fs::read_to_string(&json_path).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();

    // Another layout of the same fields loads: whitespace is not part of the checksum.
    fs::write(&json_path, json.to_string()).unwrap();
    TrainedModel::load(dir.path(), &device).unwrap();

    // A valid description of another model: the certificate would hold for another beta.
    for (field, value) in [
        ("beta", serde_json::json!(0.9)),
        ("steps", serde_json::json!(1)),
        ("system", serde_json::json!("sp")),
    ] {
        let mut edited = json.clone();
        edited[field] = value;
        fs::write(&json_path, edited.to_string()).unwrap();
        let err = load_error(dir.path(), &device);
        assert!(
            err.contains("trained.json") && err.contains("damaged or was edited"),
            "{field}: {err}"
        );
    }

    // A bundle saved before the description carried its own checksum: its model files are
    // still checked.
    let mut older = json;
    older["checksums"]
        .as_object_mut()
        .unwrap()
        .remove("trained.json");
    fs::write(&json_path, older.to_string()).unwrap();
    assert!(TrainedModel::load(dir.path(), &device).unwrap().checked());
    // An entry for a file that is not the bundle's is refused.
    older["checksums"]["dynamics/extra.bpk"] = serde_json::json!("00000000");
    fs::write(&json_path, older.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(
        err.contains("`dynamics/extra.bpk`, which is no file"),
        "{err}"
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
        let err = load_error(dir.path(), &device);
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
    // (Without the description's own entry, which would refuse the edit first.)
    checksums.remove("trained.json");
    let value = checksums.remove("dynamics/model.bpk").unwrap();
    checksums.insert("../../dynamics/model.bpk".into(), value);
    fs::write(&json_path, edited.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(err.contains("no checksum of `dynamics/model.bpk`"), "{err}");
}

#[test]
fn damaged_bundles_are_errors_naming_their_file_or_loads_whose_checksums_held() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    let bundle_dir = dir.path().join("bundle");
    bundle(&bundle_dir, &device);
    let bundle = bundle_dir;
    let saved = TrainedModel::load(&bundle, &device).unwrap().info;
    let files = [
        "trained.json",
        "dynamics/config.json",
        "dynamics/model.bpk",
        "lyapunov/config.json",
        "lyapunov/model.bpk",
    ];
    let mut stream = ChaCha8Rng::seed_from_u64(7);
    let (mut tried, mut loaded) = (0, 0);
    for file in files {
        let path = bundle.join(file);
        let original = std::fs::read(&path).unwrap();
        // Every truncation of trained.json, a sample of the others', and flips of each.
        let cuts: Vec<usize> = if file == "trained.json" {
            (0..original.len()).collect()
        } else {
            (0..60)
                .map(|_| stream.random_range(0..original.len()))
                .collect()
        };
        let mut mutants: Vec<Vec<u8>> = cuts.iter().map(|&n| original[..n].to_vec()).collect();
        for _ in 0..300 {
            let mut copy = original.clone();
            for _ in 0..1 + stream.random_range(0..3) {
                let at = stream.random_range(0..copy.len());
                copy[at] ^= 1 << stream.random_range(0..8);
            }
            mutants.push(copy);
        }
        for (i, bytes) in mutants.iter().enumerate() {
            std::fs::write(&path, bytes).unwrap();
            let result = catch_unwind(AssertUnwindSafe(|| TrainedModel::load(&bundle, &device)))
                .unwrap_or_else(|_| panic!("{file} mutant {i} panicked"));
            tried += 1;
            match result {
                Ok(model) => {
                    // Only trained.json can change and still load, and then only in its
                    // layout: its fields are those saved (their own checksum held).
                    assert_eq!(file, "trained.json", "{file} mutant {i} loaded");
                    assert_eq!(
                        model.info, saved,
                        "trained.json mutant {i} loaded other fields"
                    );
                    loaded += 1;
                }
                Err(err) => {
                    let message = err.to_string();
                    assert!(
                        files
                            .iter()
                            .any(|f| message.contains(f.rsplit('/').next().unwrap())),
                        "{file} mutant {i}: `{message}` names no file of the bundle"
                    );
                }
            }
        }
        std::fs::write(&path, &original).unwrap();
    }
    // Paths in the JSON are never followed: a checksum map naming files outside the bundle
    // (which exist, with matching checksums) does not stand in for the bundle's own files.
    let outside = dir.path().join("outside.bpk");
    std::fs::write(&outside, b"not a model").unwrap();
    let json_path = bundle.join("trained.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    json["checksums"] = serde_json::json!({ "../outside.bpk": "00000000" });
    std::fs::write(&json_path, json.to_string()).unwrap();
    let err = load_error(&bundle, &device);
    assert!(
        err.contains("no checksum of `dynamics/config.json`"),
        "{err}"
    );
    eprintln!("bundle: {tried} mutants tried, {loaded} loaded after the checks");
    assert!(tried >= 2000, "only {tried} mutants");
}
