//! The sizes of a saved model's `config.json` checked against its weights file before anything
//! is built: a damaged `d_model`, `n_layer` or `max_context` (in `G`'s file or in `V`'s, with
//! the bundle's checksums made to match, as a bundle damaged before it was checksummed would
//! have them) is an error naming the file and the field, and allocates no more than a small
//! multiple of the bundle's size.
//!
//! One test, one case after the other: the allocation peak is the whole process's.

// A counting global allocator is an `unsafe impl` forwarding to `System`: the only unsafe
// code of the tests.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::fs;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use lilad_dataset::StateScale;
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel, Method, TrainedInfo, TrainedModel};
use lilad_tensor::{BackendKind, Device};

/// The system allocator, counting the bytes live and the most live since the last reset.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to `System` with its own arguments; the counters only
// observe the sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        PEAK.fetch_max(live, Ordering::Relaxed);
        // SAFETY: `layout` is the caller's, as `GlobalAlloc::alloc` requires.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` was allocated by `alloc` above with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The most bytes a refused load may have live beyond those live before it: a few times the
/// bundle's files (some kilobytes) and the parser's buffers, far below what any of the damaged
/// sizes would build (gigabytes).
const ALLOWED: usize = 16 << 20;

fn small(state_dim: usize, output_dim: usize) -> InContextTransformerConfig {
    InContextTransformerConfig::new(state_dim, output_dim)
        .with_d_model(8)
        .with_n_layer(1)
        .with_n_head(2)
        .with_max_context(8)
}

/// A LILAD bundle of small models in `dir`.
fn bundle(dir: &Path, device: &Device) {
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
        dynamics: small(2, 2).init_seeded(1, device),
        lyapunov: Some(LyapunovConfig::new(small(2, 1)).init_seeded(2, device)),
    };
    model.save(dir).unwrap();
}

/// Sets `field` (a path of keys) of the JSON file `file` under the bundle `dir` to `value`,
/// then makes the bundle's checksums match: that of the file, and `trained.json`'s own (the
/// compact form of its fields, the format first).
fn edit_with_checksums(dir: &Path, file: &str, field: &[&str], value: serde_json::Value) {
    let path = dir.join(file);
    let mut json: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    let mut at = &mut json;
    for key in field {
        at = &mut at[*key];
    }
    *at = value;
    let bytes = serde_json::to_vec_pretty(&json).unwrap();
    fs::write(&path, &bytes).unwrap();

    let trained = dir.join("trained.json");
    let mut description: serde_json::Value =
        serde_json::from_slice(&fs::read(&trained).unwrap()).unwrap();
    let crc = |bytes: &[u8]| serde_json::json!(format!("{:08x}", crc32fast::hash(bytes)));
    description["checksums"][file] = crc(&bytes);
    let format = description
        .as_object_mut()
        .unwrap()
        .remove("format")
        .unwrap();
    let mut info: TrainedInfo = serde_json::from_value(description.clone()).unwrap();
    info.checksums.as_mut().unwrap().remove("trained.json");
    let fields = serde_json::to_vec(&info).unwrap();
    let own = [format!("{{\"format\":{format},").as_bytes(), &fields[1..]].concat();
    description["format"] = format;
    description["checksums"]["trained.json"] = crc(&own);
    fs::write(&trained, description.to_string()).unwrap();
}

/// The error of `load`, which must fail, with the bytes it had live at most beyond those live
/// before it.
fn refused<T>(load: impl FnOnce() -> Result<T, lilad_lyapunov::ModelError>) -> (String, usize) {
    let before = LIVE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let err = match load() {
        Ok(_) => panic!("the damaged configuration loaded"),
        Err(err) => err.to_string(),
    };
    (err, PEAK.load(Ordering::Relaxed).saturating_sub(before))
}

#[test]
fn damaged_sizes_are_refused_before_they_allocate() {
    let device = BackendKind::Flex.device();
    let root = tempfile::tempdir().unwrap();
    let cases: [(&str, &[&str], serde_json::Value, &str); 4] = [
        (
            "dynamics/config.json",
            &["d_model"],
            1_000_000_000.into(),
            "d_model = 1000000000",
        ),
        (
            "dynamics/config.json",
            &["n_layer"],
            1_000_000.into(),
            "n_layer = 1000000",
        ),
        (
            "dynamics/config.json",
            &["max_context"],
            1_000_000_000_000u64.into(),
            "max_context",
        ),
        (
            "lyapunov/config.json",
            &["transformer", "n_layer"],
            1_000_000.into(),
            "transformer.n_layer = 1000000",
        ),
    ];
    for (i, (file, field, value, says)) in cases.into_iter().enumerate() {
        let dir = root.path().join(format!("bundle-{i}"));
        bundle(&dir, &device);
        edit_with_checksums(&dir, file, field, value);
        let (err, peak) = refused(|| TrainedModel::load(&dir, &device));
        assert!(
            err.contains(&dir.join(file).display().to_string())
                && err.contains(says)
                && err.contains("model.bpk"),
            "{file} {field:?}: {err}"
        );
        assert!(
            peak < ALLOWED,
            "{file} {field:?}: {peak} bytes live at most"
        );
    }

    // The models' own loaders check the same, outside a bundle.
    let dir = root.path().join("bundle-0");
    let (err, peak) = refused(|| InContextTransformer::load(dir.join("dynamics"), &device));
    assert!(err.contains("d_model = 1000000000"), "{err}");
    assert!(peak < ALLOWED, "{peak} bytes live at most");
    let dir = root.path().join("bundle-3");
    let (err, peak) = refused(|| LyapunovModel::load(dir.join("lyapunov"), &device));
    assert!(err.contains("transformer.n_layer = 1000000"), "{err}");
    assert!(peak < ALLOWED, "{peak} bytes live at most");

    // A quadratic rank whose output width overflows is an error, not an overflow.
    let dir = root.path().join("bundle-rank");
    bundle(&dir, &device);
    edit_with_checksums(
        &dir,
        "lyapunov/config.json",
        &["quadratic_rank"],
        u64::MAX.into(),
    );
    let (err, _) = refused(|| TrainedModel::load(&dir, &device));
    assert!(
        err.contains("lyapunov/config.json") && err.contains("transformer.output_dim must be"),
        "{err}"
    );
}
