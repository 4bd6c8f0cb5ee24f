//! Pools from recorded trajectories: reading CSV and `.npy`, the hold-out, the file round
//! trip, the errors a user's data can trigger, and the beta suggestion.

use std::path::Path;

use lilad_dataset::npy::NpyRows;
use lilad_dataset::recorded::{CsvRows, read_csv_matrix, read_npy_matrix, write_npy_matrix};
use lilad_dataset::{RecordedError, TaskPool, TrajectorySet, suggest_beta};
use ndarray::{Array1, Array2};

/// `x_{t+1} = A x_t` from `x0`, `rows` rows.
fn linear_rows(a: [[f64; 2]; 2], x0: [f64; 2], rows: usize) -> Vec<[f64; 2]> {
    let mut out = vec![x0];
    for _ in 1..rows {
        let x = *out.last().unwrap();
        out.push([
            a[0][0] * x[0] + a[0][1] * x[1],
            a[1][0] * x[0] + a[1][1] * x[1],
        ]);
    }
    out
}

fn write_csv(path: &Path, header: bool, rows: &[[f64; 2]]) {
    let mut text = String::new();
    if header {
        text.push_str("position,velocity\n");
    }
    for r in rows {
        text.push_str(&format!("{},{}\n", r[0], r[1]));
    }
    std::fs::write(path, text).unwrap();
}

fn write_npy_f32(path: &Path, rows: &[[f64; 2]]) {
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.map(|v| v as f32)).collect();
    let array = Array2::from_shape_vec((rows.len(), 2), flat).unwrap();
    ndarray_npy::write_npy(path, &array).unwrap();
}

/// Rotation by `theta` scaled by `r`: spectral radius `r`, and `|A x| = r |x|` for every x.
fn rotation(r: f64, theta: f64) -> [[f64; 2]; 2] {
    let (s, c) = theta.sin_cos();
    [[r * c, -r * s], [r * s, r * c]]
}

/// Six tasks of two trajectories each (CSV with a header, CSV without, `.npy` f32 and f64).
fn six_tasks(dir: &Path) {
    for task in 0..6 {
        let a = rotation(0.9 + 0.01 * task as f64, 0.3);
        let task_dir = dir.join(format!("unit-{task}"));
        std::fs::create_dir_all(&task_dir).unwrap();
        let first = linear_rows(a, [1.0, 0.5], 30 + task);
        let second = linear_rows(a, [-0.5, 1.0], 25);
        match task % 3 {
            0 => {
                write_csv(&task_dir.join("run-a.csv"), true, &first);
                write_csv(&task_dir.join("run-b.csv"), false, &second);
            }
            1 => {
                write_npy_f32(&task_dir.join("run-a.npy"), &first);
                let flat: Vec<f64> = second.iter().flatten().copied().collect();
                write_npy_matrix(&task_dir.join("run-b.npy"), 2, &flat).unwrap();
            }
            _ => {
                write_csv(&task_dir.join("run-a.csv"), false, &first);
                write_npy_f32(&task_dir.join("run-b.npy"), &second);
            }
        }
    }
    // Neither hidden files nor other extensions are trajectories.
    std::fs::write(
        dir.join("unit-0").join("notes.txt"),
        "recorded on a Tuesday",
    )
    .unwrap();
    std::fs::write(dir.join("unit-0").join(".hidden.csv"), "not,data\n").unwrap();
}

#[test]
fn a_directory_of_csv_and_npy_trajectories_makes_a_pool_that_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    six_tasks(dir.path());
    let set = TrajectorySet::read_dir(dir.path()).unwrap();
    assert_eq!(set.tasks.len(), 6);
    assert_eq!(set.dim, 2);
    assert_eq!(set.trajectories(), 12);
    assert_eq!(set.state_names, ["position", "velocity"]);
    // Task i has 30 + i and 25 rows.
    assert_eq!(set.tasks[3].pairs(), (33 - 1) + (25 - 1));
    assert_eq!(set.rows(), (0..6).map(|i| 55 + i).sum::<usize>());

    let pool = set.to_pool("units", 2, 11, None, Some(0.1)).unwrap();
    assert_eq!(pool.tasks(), 4);
    assert_eq!(pool.held_out().len(), 2);
    assert!(pool.is_recorded());
    let recorded = pool.recorded().unwrap();
    assert_eq!(recorded.sampling_interval, Some(0.1));
    assert_eq!(recorded.task_names.len(), 4);
    // The held-out tasks are not among the training tasks, and together they are all six.
    let mut names: Vec<String> = recorded.task_names.clone();
    names.extend(pool.held_out().iter().map(|t| t.name.clone()));
    names.sort();
    assert_eq!(
        names,
        (0..6).map(|i| format!("unit-{i}")).collect::<Vec<_>>()
    );
    // Every task gives as many pairs as the training task with the fewest.
    let fewest = set
        .tasks
        .iter()
        .filter(|t| recorded.task_names.contains(&t.name))
        .map(|t| t.pairs())
        .min()
        .unwrap();
    assert_eq!(pool.pairs_per_task(), fewest);

    // Every pair of task i is two consecutive rows of one of its recorded trajectories.
    for (i, name) in recorded.task_names.iter().enumerate() {
        let task = set.tasks.iter().find(|t| &t.name == name).unwrap();
        for j in 0..pool.pairs_per_task() {
            let x = &pool.task_states(i)[2 * j..2 * j + 2];
            let y = &pool.task_next_states(i)[2 * j..2 * j + 2];
            let found = task.trajectories.iter().any(|tr| {
                (0..tr.pairs()).any(|t| {
                    let same = |a: &[f32], b: &[f64]| a.iter().zip(b).all(|(a, b)| *a == *b as f32);
                    same(x, tr.state(t)) && same(y, tr.state(t + 1))
                })
            });
            assert!(
                found,
                "pair {j} of task {name} is not a recorded transition"
            );
        }
    }

    let file = dir.path().join("units.pool");
    pool.save(&file).unwrap();
    let loaded = TaskPool::load(&file).unwrap();
    assert_eq!(loaded, pool);
    // The held-out trajectories keep their rows (as f32) and their file names.
    let held = &loaded.held_out()[0];
    let original = set.tasks.iter().find(|t| t.name == held.name).unwrap();
    assert_eq!(held.trajectories.len(), original.trajectories.len());
    for (kept, recorded) in held.trajectories.iter().zip(&original.trajectories) {
        assert_eq!(kept.name, recorded.name);
        assert_eq!(kept.rows(), recorded.rows());
        for (a, b) in kept.states.iter().zip(&recorded.states) {
            assert_eq!(*a, f64::from(*b as f32));
        }
    }

    // The same seed holds out the same tasks; the pool is a pure function of the data and seed.
    assert_eq!(set.to_pool("units", 2, 11, None, Some(0.1)).unwrap(), pool);
    let cut = set.to_pool("units", 2, 11, Some(10), None).unwrap();
    assert_eq!(cut.pairs_per_task(), 10);
}

#[test]
fn a_generated_pool_has_no_recorded_section_and_no_held_out_tasks() {
    let spec = lilad_systems::SystemSpec::builtin("sp").unwrap();
    let config = lilad_dataset::PoolConfig {
        tasks: 2,
        pairs_per_task: 5,
        rollout_steps: 5,
        seed: 1,
    };
    let pool = TaskPool::generate(&spec, &config, || {});
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sp.pool");
    pool.save(&file).unwrap();
    let bytes = std::fs::read(&file).unwrap();
    let header = String::from_utf8_lossy(&bytes[16..bytes.len().min(4096)]);
    assert!(!header.contains("recorded"), "{header}");
    let loaded = TaskPool::load(&file).unwrap();
    assert!(!loaded.is_recorded() && loaded.held_out().is_empty());
}

#[test]
fn a_shift_puts_the_equilibrium_at_the_origin() {
    let dir = tempfile::tempdir().unwrap();
    let equilibrium = [3.0, -2.0];
    for task in 0..3 {
        let task_dir = dir.path().join(format!("t{task}"));
        std::fs::create_dir_all(&task_dir).unwrap();
        let rows: Vec<[f64; 2]> = linear_rows(rotation(0.8, 0.5), [1.0, 1.0], 40)
            .into_iter()
            .map(|x| [x[0] + equilibrium[0], x[1] + equilibrium[1]])
            .collect();
        write_csv(&task_dir.join("r.csv"), false, &rows);
    }
    let mut set = TrajectorySet::read_dir(dir.path()).unwrap();
    let before = set.equilibrium_check();
    assert!(!before.settles_near_origin(), "{before:?}");
    // The trajectories settle at the equilibrium: the last rows' mean says where.
    assert!((before.final_mean[0] - 3.0).abs() < 1e-3 && (before.final_mean[1] + 2.0).abs() < 1e-3);
    set.shift(&equilibrium);
    let after = set.equilibrium_check();
    assert!(after.settles_near_origin(), "{after:?}");
    assert_eq!(set.shift, equilibrium);
    assert_eq!(set.tasks[0].trajectories[0].state(0), [1.0, 1.0]);
    let pool = set.to_pool("shifted", 0, 0, None, None).unwrap();
    assert_eq!(pool.recorded().unwrap().shift, equilibrium);
}

/// The error of reading `dir`, as text.
fn read_error(dir: &Path) -> String {
    match TrajectorySet::read_dir(dir) {
        Ok(_) => panic!("{} read without error", dir.display()),
        Err(err) => err.to_string(),
    }
}

/// A directory with one task holding `file` with `contents`, and its error.
fn error_of_one_file(name: &str, contents: &[u8]) -> (String, String) {
    let dir = tempfile::tempdir().unwrap();
    let task = dir.path().join("task");
    std::fs::create_dir_all(&task).unwrap();
    std::fs::write(task.join(name), contents).unwrap();
    (read_error(dir.path()), name.to_string())
}

#[test]
fn bad_data_gets_an_error_naming_the_file_the_row_and_the_column() {
    let (err, name) = error_of_one_file("nan.csv", b"a,b\n1,2\n3,NaN\n5,6\n");
    assert!(
        err.contains(&name)
            && err.contains("line 3")
            && err.contains("column 2 (`b`)")
            && err.contains("NaN"),
        "{err}"
    );
    let (err, name) = error_of_one_file("inf.csv", b"1,2\ninf,3\n");
    assert!(
        err.contains(&name) && err.contains("line 2, column 1") && err.contains("finite"),
        "{err}"
    );
    let (err, name) = error_of_one_file("ragged.csv", b"1,2\n3,4\n5,6,7\n");
    assert!(
        err.contains(&name) && err.contains("line 3 has 3 values, expected 2"),
        "{err}"
    );
    let (err, name) = error_of_one_file("word.csv", b"1,2\n3,four\n");
    assert!(
        err.contains(&name) && err.contains("line 2, column 2: `four` is not a number"),
        "{err}"
    );
    let (err, name) = error_of_one_file("one.csv", b"x,y\n1,2\n");
    assert!(
        err.contains(&name) && err.contains("1 row(s)") && err.contains("at least 2"),
        "{err}"
    );

    // A .npy of integers, and one of a single series.
    let dir = tempfile::tempdir().unwrap();
    let task = dir.path().join("task");
    std::fs::create_dir_all(&task).unwrap();
    let ints = Array2::from_shape_vec((3, 2), vec![1i32, 2, 3, 4, 5, 6]).unwrap();
    ndarray_npy::write_npy(task.join("ints.npy"), &ints).unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("ints.npy") && err.contains("float32 or float64"),
        "{err}"
    );
    std::fs::remove_file(task.join("ints.npy")).unwrap();
    ndarray_npy::write_npy(
        task.join("series.npy"),
        &Array1::from(vec![1.0f64, 2.0, 3.0]),
    )
    .unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("series.npy") && err.contains("1-dimensional") && err.contains("[T, d]"),
        "{err}"
    );
    std::fs::remove_file(task.join("series.npy")).unwrap();
    let nan = Array2::from_shape_vec((2, 2), vec![1.0f64, 2.0, f64::NAN, 4.0]).unwrap();
    ndarray_npy::write_npy(task.join("nan.npy"), &nan).unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("nan.npy") && err.contains("row 1 (0-based), column 0 (0-based)"),
        "{err}"
    );
    std::fs::write(task.join("nan.npy"), b"\x93NUMPY garbage").unwrap();
    let err = read_error(dir.path());
    assert!(err.contains("nan.npy"), "{err}");
}

#[test]
fn a_directory_without_tasks_or_with_mixed_dimensions_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("no task directories") && err.contains("DIR/<task>/"),
        "{err}"
    );
    std::fs::write(dir.path().join("loose.csv"), "1,2\n3,4\n").unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("1 trajectory files lie directly in it"),
        "{err}"
    );

    std::fs::create_dir_all(dir.path().join("empty")).unwrap();
    let err = read_error(dir.path());
    assert!(
        err.contains("empty") && err.contains("no .csv or .npy"),
        "{err}"
    );

    std::fs::write(dir.path().join("empty").join("a.csv"), "1,2\n3,4\n").unwrap();
    std::fs::create_dir_all(dir.path().join("wide")).unwrap();
    std::fs::write(dir.path().join("wide").join("b.csv"), "1,2,3\n3,4,5\n").unwrap();
    let err = match TrajectorySet::read_dir(dir.path()) {
        Err(err @ RecordedError::Dimension { .. }) => err.to_string(),
        other => panic!("{other:?}"),
    };
    assert!(
        err.contains("b.csv") && err.contains("3-dimensional") && err.contains("a.csv has 2"),
        "{err}"
    );
}

#[test]
fn too_many_held_out_tasks_or_pairs_are_refused_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    six_tasks(dir.path());
    let set = TrajectorySet::read_dir(dir.path()).unwrap();
    let err = set
        .to_pool("units", 5, 0, None, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("hold out at most 4"), "{err}");
    let err = set
        .to_pool("units", 0, 0, Some(10_000), None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("10000 pairs per task") && err.contains("has only"),
        "{err}"
    );
}

#[test]
fn npy_matrices_round_trip_and_leave_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.npy");
    let values = [1.0, -2.5, 3.25, 1e-30, f64::MAX, 0.0];
    write_npy_matrix(&path, 3, &values).unwrap();
    let (columns, read) = read_npy_matrix(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((columns, read.as_slice()), (3, values.as_slice()));
    let entries: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(entries.len(), 1, "only the finished file is left");
    // A file in a directory that does not exist is an error, not a panic.
    assert!(write_npy_matrix(&dir.path().join("no/such/m.npy"), 3, &values).is_err());
}

/// A version-1 `.npy` file: magic, header padded to 64 bytes, then `data`.
fn npy_file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut text = header.to_owned();
    while !(10 + text.len() + 1).is_multiple_of(64) {
        text.push(' ');
    }
    text.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(text.len() as u16).to_le_bytes());
    bytes.extend_from_slice(text.as_bytes());
    bytes.extend_from_slice(data);
    bytes
}

#[test]
fn an_npy_header_declaring_more_than_the_file_holds_is_an_error_before_any_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.npy");
    let data: Vec<u8> = [1.0f64, 2.0, 3.0, 4.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    // 2^40 rows: 8 TiB as float64. Allocated up front, this would abort the process.
    for shape in ["(1099511627776, 2)", "(3, 2)"] {
        let header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
        std::fs::write(&path, npy_file(&header, &data)).unwrap();
        let err = read_npy_matrix(&path).unwrap_err().to_string();
        assert!(
            err.contains("t.npy") && err.contains("EOF"),
            "{shape}: {err}"
        );
    }
    // What fits is read, float32 and float64, in either byte order.
    for (descr, bytes) in [
        ("<f8", data.clone()),
        (
            ">f8",
            [1.0f64, 2.0, 3.0, 4.0]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect(),
        ),
        (
            "<f4",
            [1.0f32, 2.0, 3.0, 4.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        ),
    ] {
        let header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': (2, 2), }}");
        std::fs::write(&path, npy_file(&header, &bytes)).unwrap();
        let (columns, values) = read_npy_matrix(&path).unwrap_or_else(|e| panic!("{descr}: {e}"));
        assert_eq!((columns, values), (2, vec![1.0, 2.0, 3.0, 4.0]), "{descr}");
    }
    // A header length past the end of the file (a version-2 file's u32): refused before
    // ndarray-npy allocates it.
    let mut bytes = npy_file(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }",
        &data,
    );
    bytes[6] = 2;
    bytes.splice(8..10, [0xf0, 0xff, 0xff, 0xff]);
    std::fs::write(&path, &bytes).unwrap();
    let err = read_npy_matrix(&path).unwrap_err().to_string();
    assert!(err.contains("past the end of the file"), "{err}");
    // Too many bytes for the shape is an error too.
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 2), }";
    std::fs::write(&path, npy_file(header, &data)).unwrap();
    let err = read_npy_matrix(&path).unwrap_err().to_string();
    assert!(err.contains("extra bytes"), "{err}");
}

/// A pool of linear tasks `x' = A_i x` at random states.
fn linear_pool(maps: &[[[f64; 2]; 2]], pairs: usize) -> TaskPool {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for (i, a) in maps.iter().enumerate() {
        for j in 0..pairs {
            // Deterministic spread of states over a disc of radius ~1.
            let angle = 2.399_963 * (j + 7 * i) as f64;
            let radius = ((j + 1) as f64 / pairs as f64).sqrt();
            let s = [radius * angle.cos(), radius * angle.sin()];
            x.extend(s.map(|v| v as f32));
            y.extend(
                [
                    a[0][0] * s[0] + a[0][1] * s[1],
                    a[1][0] * s[0] + a[1][1] * s[1],
                ]
                .map(|v| v as f32),
            );
        }
    }
    TaskPool::from_pairs("linear", 2, pairs, x, y).unwrap()
}

#[test]
fn the_beta_suggestion_recovers_the_spectral_radius_of_linear_tasks() {
    // Spectral radii 0.9 and 0.95 (rotations), and a non-normal map with eigenvalues 0.5 and
    // 0.7 whose norm exceeds 1: |A x| > |x| for some x although it is stable.
    let non_normal = [[0.5, 2.0], [0.0, 0.7]];
    let maps = [rotation(0.9, 0.4), rotation(0.95, 1.1), non_normal];
    let pool = linear_pool(&maps, 400);
    let suggestion = suggest_beta(&pool);
    let expected = [0.81, 0.9025, 0.49];
    for (task, rho2) in suggestion.tasks.iter().zip(expected) {
        assert!(
            (task.rho_squared - rho2).abs() < 1e-5,
            "{}: {} against {rho2}",
            task.task,
            task.rho_squared
        );
        assert_eq!(task.pairs_fitted, 100);
    }
    // Rotations shrink every state; the non-normal map grows some. Counted independently:
    assert_eq!(suggestion.tasks[0].shrinking_share, 1.0);
    let grows = (0..400)
        .filter(|&j| {
            let x = &pool.task_states(2)[2 * j..2 * j + 2];
            let y = &pool.task_next_states(2)[2 * j..2 * j + 2];
            y[0] * y[0] + y[1] * y[1] >= x[0] * x[0] + x[1] * x[1]
        })
        .count();
    assert!(grows > 0);
    assert_eq!(
        suggestion.tasks[2].shrinking_share,
        (400 - grows) as f64 / 400.0
    );
    // Halfway between the slowest task (0.9025) and 1, rounded up to four decimals.
    assert_eq!(suggestion.beta, Some(0.9513));
    assert!(
        suggestion.reason.contains("task 1"),
        "{}",
        suggestion.reason
    );

    let unstable = linear_pool(&[rotation(0.9, 0.4), rotation(1.02, 0.2)], 200);
    let suggestion = suggest_beta(&unstable);
    assert_eq!(suggestion.beta, None);
    assert!(
        suggestion.reason.contains("does not contract"),
        "{}",
        suggestion.reason
    );
}

/// A version-2 `.npy` file (a `u32` header length): magic, the header padded to 64 bytes,
/// then `data`.
fn npy_file_v2(header: &str, data: &[u8]) -> Vec<u8> {
    let mut text = header.to_owned();
    while !(12 + text.len() + 1).is_multiple_of(64) {
        text.push(' ');
    }
    text.push('\n');
    let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
    bytes.extend_from_slice(&(text.len() as u32).to_le_bytes());
    bytes.extend_from_slice(text.as_bytes());
    bytes.extend_from_slice(data);
    bytes
}

#[test]
fn a_deeply_nested_npy_header_is_named_in_a_few_hundred_characters() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("deep.npy");
    let nested = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    for header in [
        format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {nested}, }}"),
        format!("{{'descr': {nested}, 'fortran_order': False, 'shape': (1, 1), }}"),
        format!("{{'descr': '{nested}', 'fortran_order': False, 'shape': (1, 1), }}"),
    ] {
        std::fs::write(&path, npy_file_v2(&header, &[0; 8])).unwrap();
        let whole = read_npy_matrix(&path).unwrap_err().to_string();
        let rows = NpyRows::open(&path, "one state a row")
            .err()
            .unwrap()
            .to_string();
        for err in [whole, rows] {
            assert!(
                err.contains("deep.npy") && err.len() < 600,
                "{} characters: {}",
                err.len(),
                &err[..err.len().min(600)]
            );
            assert!(err.contains("characters in all"), "{err}");
        }
    }
}

#[test]
fn npy_rows_read_any_block_as_the_whole_file_holds_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.npy");
    let array = ndarray::Array2::from_shape_fn((7, 3), |(i, j)| (10 * i + j) as f64 - 0.5);
    let whole: Vec<f64> = array.iter().copied().collect();
    let check = |label: &str| {
        let mut rows = NpyRows::open(&path, "rows").unwrap_or_else(|e| panic!("{label}: {e}"));
        assert_eq!((rows.rows(), rows.columns()), (7, 3), "{label}");
        for (first, count) in [(0, 7), (0, 1), (2, 3), (6, 1), (7, 0)] {
            let block = rows.read(first, count).unwrap();
            assert_eq!(
                block,
                whole[first * 3..(first + count) * 3],
                "{label} {first}+{count}"
            );
        }
    };
    ndarray_npy::write_npy(&path, &array).unwrap();
    check("C order, float64");
    ndarray_npy::write_npy(&path, &array.mapv(|v| v as f32)).unwrap();
    check("C order, float32");
    ndarray_npy::write_npy(&path, &array.t().as_standard_layout().reversed_axes()).unwrap();
    check("Fortran order, float64");
    let big: Vec<u8> = whole.iter().flat_map(|v| v.to_be_bytes()).collect();
    let header = "{'descr': '>f8', 'fortran_order': False, 'shape': (7, 3), }";
    std::fs::write(&path, npy_file(header, &big)).unwrap();
    check("big-endian float64");
    // A file shorter or longer than its shape: refused at open, naming the sizes.
    for cut in [big.len() - 8, big.len() + 8] {
        let mut data = big.clone();
        data.resize(cut, 0);
        std::fs::write(&path, npy_file(header, &data)).unwrap();
        let err = NpyRows::open(&path, "rows").err().unwrap().to_string();
        assert!(err.contains("m.npy") && err.contains("168 bytes"), "{err}");
    }
    let header = "{'descr': '<i8', 'fortran_order': False, 'shape': (7, 3), }";
    std::fs::write(&path, npy_file(header, &big)).unwrap();
    let err = NpyRows::open(&path, "rows").err().unwrap().to_string();
    assert!(err.contains("float32 or float64"), "{err}");
}

#[test]
fn csv_rows_stream_what_read_csv_matrix_reads_and_quote_a_long_field_briefly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.csv");
    std::fs::write(&path, "a,b\n1,2\n# note\n3,4\n").unwrap();
    let (dim, values, names) = read_csv_matrix(&path).unwrap();
    let mut rows = CsvRows::open(&path).unwrap();
    let mut streamed = Vec::new();
    let mut lines = Vec::new();
    while let Some(row) = rows.next_row().unwrap() {
        streamed.extend_from_slice(row.values);
        lines.push(row.line());
    }
    assert_eq!(
        (dim, streamed, names),
        (2, values, vec!["a".into(), "b".into()])
    );
    assert_eq!(lines, [2, 4]);
    // The lines of an error count comment lines and `\r\n` endings as an editor does.
    std::fs::write(&path, "a,b\r\n# one\r\n\r\n# two\r\n1,2\r\n3,x\r\n").unwrap();
    let err = read_csv_matrix(&path).unwrap_err().to_string();
    assert!(err.contains("line 6, column 2 (`b`)"), "{err}");
    std::fs::write(&path, format!("1,2\n3,{}\n", "9x".repeat(50_000))).unwrap();
    let err = read_csv_matrix(&path).unwrap_err().to_string();
    assert!(err.contains("line 2, column 2") && err.len() < 400, "{err}");
}
