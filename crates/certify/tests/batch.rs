//! Batch rollouts: many initial states under one encoded context are the same, bit for bit,
//! as each state rolled out alone, whatever the chunk size and the number of threads, and
//! every certificate of a batch holds for any weights.

use lilad_certify::{
    CertifiedModel, CertifiedRollout, CertifyConfig, CertifyError, GAMMA_CHUNK, InContextMethod,
};
use lilad_dataset::{ContextPairs, StateScale};
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel, Method, TrainedInfo, TrainedModel};
use lilad_tensor::BackendKind;
use proptest::prelude::*;

mod common;
use common::{bits, values};

const D: usize = 2;
const BETA: f64 = 0.9;

fn sizes(output_dim: usize) -> InContextTransformerConfig {
    common::tiny(D, output_dim)
}

fn models(seed: u64) -> (InContextTransformer, LyapunovModel) {
    let device = BackendKind::Flex.device();
    (
        sizes(D).init_seeded(seed, &device),
        LyapunovConfig::with_quadratic(sizes(1), 2)
            .with_eps(1e-2)
            .init_seeded(seed, &device),
    )
}

fn context(seed: u64, pairs: usize) -> (Vec<f32>, Vec<f32>) {
    common::context(seed, pairs, D)
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

/// Every rollout of [`CertifiedModel::rollout_chunks`], in order, and the first index of each
/// chunk handed over.
fn in_chunks(
    model: &CertifiedModel<'_>,
    context: &lilad_certify::EncodedContext,
    x0: &[f32],
    steps: usize,
    chunk: usize,
) -> (Vec<CertifiedRollout>, Vec<usize>) {
    let mut rollouts = Vec::new();
    let mut firsts = Vec::new();
    model
        .rollout_chunks(context, x0, steps, chunk, |first, part| {
            firsts.push(first);
            rollouts.extend(part);
            Ok::<(), CertifyError>(())
        })
        .unwrap();
    (rollouts, firsts)
}

#[test]
fn a_batch_rollout_is_each_state_rolled_out_alone_for_any_chunk_and_threads() {
    let (g, v) = models(5);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(9, 10);
    let ctx = model.encode(&cx, &cy).unwrap();
    // Small and large states: some steps are attenuated, some not, and the origin is one.
    let mut x0 = values(21, 23 * D, 3.0);
    x0[..D].fill(0.0);
    let steps = 12;
    let alone: Vec<CertifiedRollout> = x0
        .chunks(D)
        .map(|x| model.rollout(&ctx, x, steps).unwrap().remove(0))
        .collect();
    let attenuated: usize = alone
        .iter()
        .map(|r| r.attenuated.iter().filter(|&&a| a).count())
        .sum();
    assert!(
        attenuated > 0 && attenuated < 23 * steps,
        "{attenuated} attenuated steps"
    );
    for threads in [1, 2, 3] {
        for chunk in [1, 4, 7, 23, 100] {
            let (batch, firsts) =
                pool(threads).install(|| in_chunks(&model, &ctx, &x0, steps, chunk));
            assert_eq!(
                firsts,
                (0..23).step_by(chunk).collect::<Vec<_>>(),
                "chunk {chunk}"
            );
            // PartialEq on f32 and f64 fields: equal bit for bit (none is NaN here).
            assert!(
                batch == alone,
                "chunk {chunk}, {threads} threads: the batch differs from the states alone"
            );
        }
    }
}

#[test]
fn batches_past_one_query_chunk_agree_with_smaller_chunks_and_with_single_states() {
    let (g, v) = models(6);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(3, 8);
    let ctx = model.encode(&cx, &cy).unwrap();
    let n = GAMMA_CHUNK + 41;
    let x0 = values(17, n * D, 0.5);
    let steps = 2;
    let (whole, _) = pool(2).install(|| in_chunks(&model, &ctx, &x0, steps, n));
    let (parts, firsts) = pool(1).install(|| in_chunks(&model, &ctx, &x0, steps, 300));
    assert_eq!(firsts, [0, 300, 600, 900]);
    assert!(whole == parts, "chunks of 300 differ from one batch");
    // The states on either side of the query chunk's boundary, and the last, alone.
    for i in [0, GAMMA_CHUNK - 1, GAMMA_CHUNK, n - 1] {
        let alone = model.rollout(&ctx, &x0[i * D..(i + 1) * D], steps).unwrap();
        assert!(alone[0] == whole[i], "state {i} differs alone");
    }
}

#[test]
fn a_chunk_of_no_states_and_a_failing_sink_are_errors() {
    let (g, v) = models(7);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(3, 4);
    let ctx = model.encode(&cx, &cy).unwrap();
    let x0 = values(1, 6 * D, 1.0);
    let err = model
        .rollout_chunks(&ctx, &x0, 3, 0, |_, _| Ok::<(), CertifyError>(()))
        .unwrap_err();
    assert!(err.to_string().contains("at least one state"), "{err}");
    // The sink's error stops the rollouts after the chunk that failed.
    let mut calls = 0;
    let err = model
        .rollout_chunks(&ctx, &x0, 3, 2, |first, _| {
            calls += 1;
            if first == 2 {
                Err(CertifyError::Config("the disk is full".into()))
            } else {
                Ok(())
            }
        })
        .unwrap_err();
    assert_eq!(calls, 2);
    assert!(err.to_string().contains("the disk is full"), "{err}");
}

/// A bundle of untrained models, with a state scale that is not the identity.
fn bundle(seed: u64, lilad: bool) -> TrainedModel {
    let (g, v) = models(seed);
    TrainedModel {
        info: TrainedInfo {
            method: if lilad { Method::Lilad } else { Method::Icl },
            system: "test".into(),
            beta: BETA,
            beta_source: None,
            steps: 0,
            scale: StateScale {
                scale: vec![2.0, 0.5],
            },
            shift: None,
            checksums: None,
        },
        dynamics: g,
        lyapunov: lilad.then_some(v),
    }
}

#[test]
fn in_context_batches_equal_single_states_for_icl_and_lilad() {
    let (cx, cy) = context(4, 9);
    let x0: Vec<f64> = values(8, 11 * D, 2.0).iter().map(|&v| v.into()).collect();
    for lilad in [false, true] {
        let model = bundle(3, lilad);
        let method = InContextMethod::new(&model, "m", CertifyConfig::default());
        let adapted = method
            .adapt_in_context(ContextPairs {
                x: &cx,
                y: &cy,
                dim: D,
            })
            .unwrap();
        let alone: Vec<_> = x0
            .chunks(D)
            .map(|x| adapted.rollouts(x, 6).unwrap().remove(0))
            .collect();
        for chunk in [1, 3, 11] {
            let mut batch = Vec::new();
            adapted
                .rollout_chunks(&x0, 6, chunk, |_, part| {
                    batch.extend(part);
                    Ok::<(), lilad_dataset::EvaluationError>(())
                })
                .unwrap();
            assert_eq!(batch.len(), alone.len());
            for (i, (b, a)) in batch.iter().zip(&alone).enumerate() {
                assert_eq!(
                    b.states, a.states,
                    "lilad {lilad}, chunk {chunk}, state {i}"
                );
                assert_eq!(b.certified, a.certified, "lilad {lilad}, chunk {chunk}");
                assert_eq!(b.certified.is_some(), lilad);
            }
        }
    }
}

#[test]
fn in_recorded_coordinates_a_shifted_model_rolls_out_as_in_its_own_plus_the_shift() {
    // Dyadic values, so that adding the shift and taking it away again is exact in f32 and
    // f64: the two paths must then agree bit for bit.
    let dyadic = |v: &f32| (v * 256.0).round() / 256.0;
    let (cx, cy) = context(4, 9);
    let (cx, cy): (Vec<f32>, Vec<f32>) = (
        cx.iter().map(dyadic).collect(),
        cy.iter().map(dyadic).collect(),
    );
    let x0: Vec<f64> = values(8, 5 * D, 2.0)
        .iter()
        .map(|v| dyadic(v).into())
        .collect();
    let shift = [2.0, -0.5];
    let moved = |values: &[f64]| -> Vec<f64> {
        values
            .iter()
            .zip(shift.iter().cycle())
            .map(|(v, s)| v + s)
            .collect()
    };
    let moved_f32 = |values: &[f32]| -> Vec<f32> {
        values
            .iter()
            .zip(shift.iter().cycle())
            .map(|(&v, s)| (f64::from(v) + s) as f32)
            .collect()
    };
    for lilad in [false, true] {
        let mut model = bundle(3, lilad);
        let rollouts =
            |model: &TrainedModel, recorded: bool, cx: &[f32], cy: &[f32], x0: &[f64]| {
                let method = InContextMethod::new(model, "m", CertifyConfig::default());
                let method = if recorded {
                    method.in_recorded_coordinates()
                } else {
                    method
                };
                let adapted = method
                    .adapt_in_context(ContextPairs {
                        x: cx,
                        y: cy,
                        dim: D,
                    })
                    .unwrap();
                adapted.rollouts(x0, 6).unwrap()
            };
        // Without a shift the recorded coordinates are the model's.
        let own = rollouts(&model, false, &cx, &cy, &x0);
        let same = rollouts(&model, true, &cx, &cy, &x0);
        assert_eq!(
            own.iter().map(|r| &r.states).collect::<Vec<_>>(),
            same.iter().map(|r| &r.states).collect::<Vec<_>>()
        );
        model.info.shift = Some(shift.to_vec());
        let own = rollouts(&model, false, &cx, &cy, &x0);
        let recorded = rollouts(&model, true, &moved_f32(&cx), &moved_f32(&cy), &moved(&x0));
        for (i, (o, r)) in own.iter().zip(&recorded).enumerate() {
            assert_eq!(r.states, moved(&o.states), "lilad {lilad}, state {i}");
            // gamma, V and the certificate are about x - x*: the same on both paths.
            assert_eq!(r.certified, o.certified, "lilad {lilad}, state {i}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// Whatever the weights, the states and the chunk, every rollout of a batch carries a
    /// certificate that holds, that an independent re-check of its trajectory confirms, and
    /// that re-evaluating `V` at every state (`reevaluate`) gives bit for bit.
    #[test]
    fn every_certificate_of_a_batch_holds_for_any_weights(
        seed in any::<u64>(),
        scale in 0.01f32..100.0,
        states in 1usize..40,
        chunk in 1usize..16,
    ) {
        let (g, v) = models(seed);
        let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
        let (cx, cy) = context(seed ^ 5, 6);
        let ctx = model.encode(&cx, &cy).unwrap();
        let x0 = values(seed ^ 9, states * D, scale);
        let (rollouts, _) = in_chunks(&model, &ctx, &x0, 15, chunk);
        prop_assert_eq!(rollouts.len(), states);
        let reevaluating = CertifyConfig { reevaluate: true, ..CertifyConfig::default() };
        let fresh = CertifiedModel::new(&g, &v, BETA, reevaluating)
            .unwrap()
            .rollout(&ctx, &x0, 15)
            .unwrap();
        for (i, rollout) in rollouts.iter().enumerate() {
            // The certificate on the values the steps computed is the one on `V` afresh.
            prop_assert!(common::same_bits(rollout, &fresh[i]), "state {}", i);
            prop_assert!(rollout.certificate.holds(), "state {}: {:?}", i, rollout.certificate);
            prop_assert_eq!(&rollout.states[..D], &x0[i * D..(i + 1) * D]);
            prop_assert!(model.certify_trajectory(&ctx, &rollout.states).unwrap().holds());
        }
    }
}

/// The transformer's config at `(d_model, n_layer, n_head)` with a context of `context` pairs,
/// for an output of the width given.
fn sized(
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
) -> impl Fn(usize) -> InContextTransformerConfig {
    move |output_dim| {
        InContextTransformerConfig::new(D, output_dim)
            .with_d_model(d_model)
            .with_n_layer(n_layer)
            .with_n_head(n_head)
            .with_max_context(context)
    }
}

#[test]
fn at_the_papers_size_a_state_has_the_same_g_and_v_in_any_batch() {
    // The paper's (d_model, n_layer, n_head) = (128, 6, 4), context 128, V with a quadratic
    // part of rank 4: products past every block-size choice of gemm's (more than 64 rows,
    // depth up to 512).
    let device = BackendKind::Flex.device();
    let paper = sized(128, 6, 4, 128);
    let g = paper(D).init_seeded(2, &device);
    let v = LyapunovConfig::with_quadratic(paper(1), 4).init_seeded(2, &device);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(9, 128);
    let ctx = model.encode(&cx, &cy).unwrap();
    let n = 1100;
    let x = values(21, n * D, 2.0);
    let (g_all, v_all) = (
        model.predict(&ctx, &x).unwrap(),
        model.lyapunov_values(&ctx, &x).unwrap(),
    );
    for i in (0..n).step_by(37).chain([n - 1]) {
        let state = &x[i * D..(i + 1) * D];
        assert_eq!(
            model.predict(&ctx, state).unwrap(),
            g_all[i * D..(i + 1) * D],
            "G at state {i}"
        );
        assert_eq!(
            model.lyapunov_values(&ctx, state).unwrap()[0],
            v_all[i],
            "V at state {i}"
        );
    }
}

#[test]
fn at_the_quick_size_every_batch_size_gives_each_state_the_same_g_and_v() {
    // The quick profile's (d_model, n_layer, n_head) = (32, 2, 4), a context of 32 pairs:
    // batches of every size up to 300, so some end in an attention block of one query
    // (64 k + 1 states a chunk) and some are cut into chunks of odd sizes.
    let device = BackendKind::Flex.device();
    let quick = sized(32, 2, 4, 32);
    let g = quick(D).init_seeded(4, &device);
    let v = LyapunovConfig::new(quick(1)).init_seeded(4, &device);
    let model = CertifiedModel::new(&g, &v, BETA, CertifyConfig::default()).unwrap();
    let (cx, cy) = context(3, 32);
    let ctx = model.encode(&cx, &cy).unwrap();
    let n = 300;
    let x = values(17, n * D, 0.1);
    let (g_all, v_all) = (
        bits(&model.predict(&ctx, &x).unwrap()),
        bits(&model.lyapunov_values(&ctx, &x).unwrap()),
    );
    for size in 1..n {
        let part = &x[..size * D];
        let g_part = bits(&model.predict(&ctx, part).unwrap());
        let v_part = bits(&model.lyapunov_values(&ctx, part).unwrap());
        assert_eq!(g_part, g_all[..size * D], "G, a batch of {size}");
        assert_eq!(v_part, v_all[..size], "V, a batch of {size}");
    }
}
