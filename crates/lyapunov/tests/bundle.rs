//! A trained-model bundle's checksums: written with it, all required on loading a bundle of a
//! format, a damaged file an error naming it, and a bundle without a format still loading
//! with a warning naming what went unchecked. The bytes checked are the bytes parsed:
//! a bundle loads from memory, nothing read from disk. Then damaged copies of every file of a
//! bundle (`trained.json` truncated at every byte, random flips of each file): an error naming
//! a file of the bundle, or a load whose checksums held; no panic, and no file read outside
//! the bundle, whatever the JSON names.

use std::collections::BTreeMap;

use std::fs;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use lilad_dataset::StateScale;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{BUNDLE_FORMAT, LyapunovConfig, Method, TrainedInfo, TrainedModel};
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

/// The `trained.json` of the bundle in `dir`, parsed.
fn description(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(dir.join("trained.json")).unwrap()).unwrap()
}

/// `json` as a bundle without a format: no `format`, and its own checksum (when it keeps one)
/// that of its other fields alone, compact, as such a bundle computes it.
fn before_the_format(mut json: serde_json::Value) -> serde_json::Value {
    json.as_object_mut().unwrap().remove("format");
    if json["checksums"].get("trained.json").is_some() {
        let mut info: TrainedInfo = serde_json::from_value(json.clone()).unwrap();
        info.checksums.as_mut().unwrap().remove("trained.json");
        let own = crc32fast::hash(&serde_json::to_vec(&info).unwrap());
        json["checksums"]["trained.json"] = serde_json::json!(format!("{own:08x}"));
    }
    json
}

#[test]
fn a_saved_bundle_loads_checked_and_every_file_has_a_checksum() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    assert_eq!(description(dir.path())["format"], BUNDLE_FORMAT);
    let loaded = TrainedModel::load(dir.path(), &device).unwrap();
    assert!(loaded.checked());
    assert_eq!(loaded.unchecked(), None);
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
fn an_edited_description_is_an_error_and_its_format_is_part_of_it() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let json = description(dir.path());

    // Another layout of the same fields loads: whitespace is not part of the checksum.
    fs::write(&json_path, json.to_string()).unwrap();
    TrainedModel::load(dir.path(), &device).unwrap();

    // A valid description of another model: the certificate would hold for another beta. The
    // format alone removed is an edit too.
    let edits = [
        ("beta", Some(serde_json::json!(0.9))),
        ("steps", Some(serde_json::json!(1))),
        ("system", Some(serde_json::json!("sp"))),
        ("format", None),
    ];
    for (field, value) in edits {
        let mut edited = json.clone();
        match value {
            Some(value) => edited[field] = value,
            None => {
                edited.as_object_mut().unwrap().remove(field);
            }
        }
        fs::write(&json_path, edited.to_string()).unwrap();
        let err = load_error(dir.path(), &device);
        assert!(
            err.contains("trained.json") && err.contains("damaged or was edited"),
            "{field}: {err}"
        );
    }

    // A format this version does not know, or no format at all.
    for (format, says) in [(2, "upgrade lilad"), (0, "not a bundle format")] {
        let mut edited = json.clone();
        edited["format"] = serde_json::json!(format);
        fs::write(&json_path, edited.to_string()).unwrap();
        let err = load_error(dir.path(), &device);
        assert!(err.contains("trained.json") && err.contains(says), "{err}");
    }
}

#[test]
fn without_its_own_checksum_a_bundle_of_a_format_is_refused_and_an_older_one_warned_of() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let mut edited = description(dir.path());
    edited["checksums"]
        .as_object_mut()
        .unwrap()
        .remove("trained.json");
    edited["beta"] = serde_json::json!(0.5);

    // A bundle of the current format: the missing checksum is an error naming the file.
    fs::write(&json_path, edited.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(
        err.contains(&json_path.display().to_string())
            && err.contains("no checksum of trained.json's own fields")
            && err.contains("damaged or was edited"),
        "{err}"
    );

    // Without a format: it loads, its model files checked, and the warning names the check it
    // could not make.
    let older = before_the_format(edited);
    fs::write(&json_path, older.to_string()).unwrap();
    let loaded = TrainedModel::load(dir.path(), &device).unwrap();
    assert_eq!(loaded.info.beta, 0.5);
    assert!(!loaded.checked());
    let warning = loaded.unchecked().unwrap();
    assert!(
        warning.contains("trained.json records no checksum of its own fields")
            && warning.contains("beta"),
        "{warning}"
    );

    // An entry for a file that is not the bundle's is refused.
    let mut extra = older;
    extra["checksums"]["dynamics/extra.bpk"] = serde_json::json!("00000000");
    fs::write(&json_path, extra.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(
        err.contains("`dynamics/extra.bpk`, which is no file"),
        "{err}"
    );
}

#[test]
fn a_bundle_from_before_the_format_with_its_own_checksum_loads_checked() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let older = before_the_format(description(dir.path()));
    fs::write(&json_path, serde_json::to_string_pretty(&older).unwrap()).unwrap();
    assert!(TrainedModel::load(dir.path(), &device).unwrap().checked());

    let mut edited = older;
    edited["beta"] = serde_json::json!(0.5);
    fs::write(&json_path, edited.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(err.contains("damaged or was edited"), "{err}");
}

/// Each file of the bundle in `dir`, by its path under it.
fn read_bundle(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    [
        "trained.json",
        "dynamics/config.json",
        "dynamics/model.bpk",
        "lyapunov/config.json",
        "lyapunov/model.bpk",
    ]
    .into_iter()
    .map(|file| (file.to_owned(), fs::read(dir.join(file)).unwrap()))
    .collect()
}

#[test]
fn the_bytes_checked_are_the_bytes_loaded() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    let bundle_dir = dir.path().join("bundle");
    bundle(&bundle_dir, &device);
    let saved = TrainedModel::load(&bundle_dir, &device).unwrap();
    let files = read_bundle(&bundle_dir);
    // Nothing is read again: the bundle loads with its directory gone.
    fs::remove_dir_all(&bundle_dir).unwrap();
    let loaded = TrainedModel::from_bytes(&bundle_dir, files.clone(), &device).unwrap();
    assert!(loaded.checked());
    assert_eq!(loaded.info, saved.info);
    let weights =
        |model: &TrainedModel| lilad_tensor::tensor_to_vec(model.dynamics.head.weight.val());
    assert_eq!(weights(&loaded), weights(&saved));

    // A change to the bytes held, however small, is caught in those bytes.
    let mut flipped = files.clone();
    let model = flipped.get_mut("dynamics/model.bpk").unwrap();
    let last = model.len() - 1;
    model[last] ^= 1;
    let err = TrainedModel::from_bytes(&bundle_dir, flipped, &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("dynamics/model.bpk") && err.contains("checksum"),
        "{err}"
    );

    // A file missing from those given is named.
    let mut missing = files;
    missing.remove("lyapunov/model.bpk");
    let err = TrainedModel::from_bytes(&bundle_dir, missing, &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("lyapunov/model.bpk") && err.contains("not among the bundle's files"),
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
fn a_bundle_without_checksums_loads_unchecked_only_from_before_the_format() {
    let device = BackendKind::Flex.device();
    let dir = tempfile::tempdir().unwrap();
    bundle(dir.path(), &device);
    let json_path = dir.path().join("trained.json");
    let json = description(dir.path());

    let mut bare = json.clone();
    bare.as_object_mut().unwrap().remove("checksums");
    fs::write(&json_path, bare.to_string()).unwrap();
    let err = load_error(dir.path(), &device);
    assert!(
        err.contains("trained.json") && err.contains("no `checksums`, which every bundle"),
        "{err}"
    );

    let legacy = before_the_format(bare);
    fs::write(&json_path, legacy.to_string()).unwrap();
    let loaded = TrainedModel::load(dir.path(), &device).unwrap();
    assert!(!loaded.checked());
    let warning = loaded.unchecked().unwrap();
    assert!(warning.contains("records no checksums"), "{warning}");

    // Paths the JSON names are never read: an entry for another file does not stand in for
    // the missing one.
    let mut edited = before_the_format(json);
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
    let mut json = before_the_format(description(&bundle));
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
