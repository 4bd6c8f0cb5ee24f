//! Prompt batches, the test protocol and state scaling.

use lilad_dataset::{PoolConfig, PrefixLength, PromptSampler, StateScale, TaskPool, TestProtocol};
use lilad_systems::{BUILTIN_SYSTEMS, SystemSpec};
use proptest::prelude::*;

fn pool(name: &str) -> (SystemSpec, TaskPool) {
    let spec = SystemSpec::builtin(name).unwrap();
    let pool = TaskPool::generate(
        &spec,
        &PoolConfig {
            tasks: 8,
            pairs_per_task: 64,
            rollout_steps: 16,
            seed: 9,
        },
        || {},
    );
    (spec, pool)
}

#[test]
fn batches_have_their_documented_shape_and_come_from_the_pool() {
    let (_, pool) = pool("dp");
    let sampler = PromptSampler::new(&pool, 5, PrefixLength::Fixed(17), 1);
    let batch = sampler.batch(0);
    assert_eq!((batch.tasks, batch.pairs, batch.dim), (5, 17, 4));
    assert_eq!(batch.x.len(), 5 * 17 * 4);
    assert_eq!(batch.y.len(), 5 * 17 * 4);
    let mut ids = batch.task_ids.clone();
    ids.sort();
    ids.dedup();
    assert_eq!(
        ids.len(),
        5,
        "tasks in a batch are distinct when the pool has enough"
    );
    for (b, &t) in batch.task_ids.iter().enumerate() {
        let (xs, ys) = (pool.task_states(t), pool.task_next_states(t));
        for j in 0..batch.pairs {
            let x = &batch.x[(b * 17 + j) * 4..(b * 17 + j + 1) * 4];
            let y = &batch.y[(b * 17 + j) * 4..(b * 17 + j + 1) * 4];
            let found = (0..pool.pairs_per_task())
                .any(|k| &xs[k * 4..(k + 1) * 4] == x && &ys[k * 4..(k + 1) * 4] == y);
            assert!(found, "prompt {b} pair {j} is not a pair of task {t}");
        }
    }
}

#[test]
fn batch_k_is_reproducible_and_batches_differ() {
    let (_, pool) = pool("sp");
    let a = PromptSampler::new(&pool, 4, PrefixLength::Uniform { min: 2, max: 40 }, 7);
    let b = PromptSampler::new(&pool, 4, PrefixLength::Uniform { min: 2, max: 40 }, 7);
    assert_eq!(a.batch(12), b.batch(12));
    assert_ne!(a.batch(12), a.batch(13));
    let lengths: Vec<usize> = (0..200).map(|k| a.batch(k).pairs).collect();
    assert!(lengths.iter().all(|p| (2..=40).contains(p)));
    assert!(
        lengths.contains(&2) && lengths.contains(&40),
        "both ends of the range are drawn"
    );
}

#[test]
fn samplers_restricted_to_a_split_stay_inside_it() {
    let (_, pool) = pool("mg");
    let (train, validation) = pool.train_validation_split(2);
    assert_eq!((train.len(), validation.len()), (6, 2));
    let sampler =
        PromptSampler::new(&pool, 12, PrefixLength::Fixed(8), 3).with_tasks(validation.clone());
    for k in 0..20 {
        assert!(
            sampler
                .batch(k)
                .task_ids
                .iter()
                .all(|t| validation.contains(t))
        );
    }
}

#[test]
#[should_panic(expected = "prompts of 65 pairs need at least that many pairs per task")]
fn prompts_longer_than_the_pool_are_refused() {
    let (_, pool) = pool("sp");
    let _ = PromptSampler::new(&pool, 2, PrefixLength::Fixed(65), 0);
}

#[test]
fn the_test_protocol_is_the_papers() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let protocol = TestProtocol::new(&spec);
        let d = spec.dim();
        assert_eq!(protocol.tasks.len(), 5);
        assert_eq!(protocol.initial_state_count(), 4);
        assert_eq!(
            protocol,
            TestProtocol::new(&spec),
            "{name}: the protocol is deterministic"
        );
        let pool_params: Vec<Vec<f64>> = spec
            .draw_tasks(spec.pool.seed, 200)
            .into_iter()
            .map(|t| t.params)
            .collect();
        for (i, test_task) in protocol.tasks.iter().enumerate() {
            assert!(
                !pool_params.contains(&test_task.params),
                "{name}: test task {i} is a pool task"
            );
            let task = spec.task(&test_task.params).unwrap();
            for s in 0..4 {
                let truth = protocol.ground_truth(i, s);
                assert_eq!(truth.len(), (spec.horizon + 1) * d);
                assert_eq!(&truth[..d], protocol.initial_state(s));
                assert_eq!(
                    truth,
                    &task.rollout(protocol.initial_state(s), spec.horizon)[..]
                );
            }
            assert_eq!(test_task.context_x.len(), spec.test.context_pairs * d);
            for (x, y) in test_task
                .context_x
                .chunks(d)
                .zip(test_task.context_y.chunks(d))
            {
                let fx = task.step(&x.iter().map(|&v| v as f64).collect::<Vec<_>>());
                assert!(
                    y.iter()
                        .zip(&fx)
                        .all(|(&a, b)| (a as f64 - b).abs() <= 1e-5 * (1.0 + b.abs()))
                );
            }
        }
        // A larger context keeps the tasks and initial states.
        let longer = TestProtocol::with_context_pairs(&spec, 2 * spec.test.context_pairs);
        assert_eq!(longer.initial_states, protocol.initial_states);
        assert_eq!(longer.tasks[0].ground_truth, protocol.tasks[0].ground_truth);
    }
}

#[test]
fn the_out_of_box_protocol_scales_the_initial_states_and_keeps_tasks_and_contexts() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let d = spec.dim();
        let in_box = TestProtocol::new(&spec);
        let out = TestProtocol::out_of_box(&spec, spec.test.context_pairs);
        assert_eq!(spec.test.ood_scale, 2.5, "{name}");
        for (i, (a, b)) in in_box.tasks.iter().zip(&out.tasks).enumerate() {
            assert_eq!(a.params, b.params, "{name}: task {i}");
            assert_eq!(a.context_x, b.context_x, "{name}: task {i}'s context");
            assert_eq!(a.context_y, b.context_y, "{name}: task {i}'s context");
            // The truth is rolled out from the new initial states.
            let task = spec.task(&b.params).unwrap();
            for s in 0..out.initial_state_count() {
                assert_eq!(
                    out.ground_truth(i, s),
                    &task.rollout(out.initial_state(s), spec.horizon)[..]
                );
            }
        }
        for s in 0..in_box.initial_state_count() {
            let (x, z) = (in_box.initial_state(s), out.initial_state(s));
            if name == "seir" {
                // E and I scaled, S kept, R~ back on the manifold S + E + I + R~ = 0.
                for p in 0..2 {
                    let (x, z) = (&x[4 * p..4 * p + 4], &z[4 * p..4 * p + 4]);
                    assert_eq!(z[0], x[0]);
                    assert_eq!(z[1], 2.5 * x[1]);
                    assert_eq!(z[2], 2.5 * x[2]);
                    assert!((z.iter().sum::<f64>()).abs() < 1e-12, "{z:?}");
                    assert!(z[0] + z[1] + z[2] <= 1.0, "a share above 1: {z:?}");
                }
            } else {
                for k in 0..d {
                    assert_eq!(z[k], 2.5 * x[k], "{name}: state {s}, coordinate {k}");
                }
            }
        }
    }
}

#[test]
fn scaling_keeps_the_origin_and_inverts() {
    let (_, pool) = pool("seir");
    let scale = StateScale::from_pool(&pool);
    assert!(scale.scale.iter().all(|s| *s > 0.0 && s.is_finite()));
    let mut zero = vec![0f32; 8];
    scale.apply(&mut zero);
    assert_eq!(zero, vec![0f32; 8]);
    let mut states = pool.states().to_vec();
    scale.apply(&mut states);
    // Each scaled coordinate has unit root mean square.
    for k in 0..8 {
        let rms = (states
            .iter()
            .skip(k)
            .step_by(8)
            .map(|v| (*v as f64).powi(2))
            .sum::<f64>()
            / (states.len() / 8) as f64)
            .sqrt();
        assert!((rms - 1.0).abs() < 1e-4, "coordinate {k}: rms {rms}");
    }
    scale.invert(&mut states);
    for (a, b) in states.iter().zip(pool.states()) {
        assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()));
    }
}

proptest! {
    #[test]
    fn every_prompt_pair_is_distinct_within_its_prompt(seed in any::<u64>(), k in 0u64..1000) {
        let (_, pool) = pool("sp");
        let batch = PromptSampler::new(&pool, 3, PrefixLength::Uniform { min: 1, max: 64 }, seed).batch(k);
        for prompt in batch.x.chunks(batch.pairs * 2) {
            let mut pairs: Vec<[u32; 2]> = prompt.chunks(2).map(|p| [p[0].to_bits(), p[1].to_bits()]).collect();
            pairs.sort();
            pairs.dedup();
            prop_assert_eq!(pairs.len(), batch.pairs);
        }
    }
}
