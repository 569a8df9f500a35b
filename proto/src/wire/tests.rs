use super::*;
use crate::nets::NetSpec;
use rand::{Rng, SeedableRng};

const RUN: RunId = RunId(0x0123_4567_89ab_cdef_0011_2233_4455_6677);

fn samples() -> Vec<Body> {
    let t = Transition {
        obs: vec![0.5, -1.0, 2.0],
        action: vec![0.1],
        reward: -3.5,
        next_obs: vec![0.6, -0.9, 2.1],
        terminated: false,
        truncated: true,
    };
    vec![
        Body::Transitions(TransitionBatch {
            actor_id: 3,
            seq: 11,
            policy_version: 17,
            env_steps: 4096,
            transitions: vec![t.clone(), t],
            episodes: vec![EpisodeReport { episode_return: -12.25, length: 200 }],
            selection: Some(SelectionReport {
                counts: SelectionCounts {
                    selections: 64,
                    select_s: 0.01,
                    one_cluster: 3,
                    spread_count: 61,
                    ..Default::default()
                },
                model: Some(ModelSummary { version: 4, n_clusters: 12, build_s: 0.5, expert_fraction_top5: 0.25 }),
                return_corr: Some(0.125),
                margin_corr: None,
            }),
        }),
        Body::Weights(PolicyWeights {
            version: 9,
            updates: 1000,
            env: "pendulum-v1".into(),
            spec: NetSpec {
                obs_dim: 3,
                act_dim: 1,
                hidden: vec![256, 256],
                log_std: crate::nets::LogStdMode::TanhRescale,
                action_low: vec![-2.0],
                action_high: vec![2.0],
                encoder: None,
                critic: Default::default(),
            },
            sent_unix_ns: 1_700_000_000_000_000_000,
            safetensors: (0..=255).collect(),
        }),
        Body::Ack(Ack { actor_id: 3, seq: 11, learner_steps: 8192, policy_version: 17 }),
        Body::ClusterModel(ClusterModel {
            version: 2,
            env_steps: 5000,
            obs_dim: 1,
            act_dim: 1,
            scaler: None,
            centroids: vec![0.0, 1.0, 2.0, 3.0],
            values: vec![1.0, -1.0],
            expert_fraction_top5: 0.5,
            eta_std: 1.0,
            build_s: 0.25,
            neighbours: Some(crate::cluster::Neighbours {
                k: 1,
                points: vec![0.0, 1.0],
                eta: vec![0.5],
                score: crate::cluster::Score::MeanEta,
            }),
            proposals: Some(crate::cluster::Proposals { states: vec![0.5, -0.5], actions: vec![0.25, 1.0] }),
            encoder_version: Some(7),
        }),
        Body::Heartbeat(Heartbeat { role: Role::Actor, id: 1, uptime_s: 12.5 }),
        Body::Hello(Hello {
            env: "hopper-v3".into(),
            learning_starts: 5000,
            gamma: 0.99,
            spec: NetSpec {
                obs_dim: 11,
                act_dim: 3,
                hidden: vec![256, 256],
                log_std: crate::nets::LogStdMode::TanhRescale,
                action_low: vec![-1.0; 3],
                action_high: vec![1.0; 3],
                encoder: None,
                critic: Default::default(),
            },
        }),
    ]
}

#[test]
fn every_message_round_trips() {
    for body in samples() {
        let frame = encode(RUN, &body).unwrap();
        assert_eq!(decode(&frame, Some(RUN)).unwrap(), (RUN, body.clone()), "{}", body.kind());
    }
}

#[test]
fn truncated_foreign_old_and_padded_frames_are_errors() {
    for body in samples() {
        let frame = encode(RUN, &body).unwrap();
        for cut in 0..frame.len() {
            assert!(decode(&frame[..cut], Some(RUN)).is_err(), "{} cut at {cut}", body.kind());
        }
        let mut padded = frame.clone();
        padded.push(0);
        assert_eq!(decode(&padded, Some(RUN)), Err(WireError::Trailing(1)));
        let mut old = frame.clone();
        old[4] = 0;
        assert_eq!(decode(&old, Some(RUN)), Err(WireError::Schema { got: 0 }));
        let mut alien = frame.clone();
        alien[0] = b'X';
        assert!(matches!(decode(&alien, Some(RUN)), Err(WireError::Foreign(_))));
        let other = RunId(7);
        assert_eq!(decode(&frame, Some(other)), Err(WireError::ForeignRun { got: RUN, want: other }));
    }
}

#[test]
fn random_bytes_and_huge_length_claims_never_panic() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut header = MAGIC.to_vec();
    header.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    header.extend_from_slice(&RUN.0.to_le_bytes());
    for _ in 0..20_000 {
        let n = rng.random_range(0..200);
        let mut frame = header.clone();
        frame.extend((0..n).map(|_| rng.random::<u8>()));
        let _ = decode(&frame, Some(RUN));
    }
    // A transitions body claiming 2^60 entries must be refused, not allocated. The prefix is
    // the encoder's own, so a field added to the batch cannot make the claim land elsewhere.
    let empty = TransitionBatch {
        actor_id: 3,
        seq: 11,
        policy_version: 17,
        env_steps: 4096,
        transitions: vec![],
        episodes: vec![],
        selection: None,
    };
    let mut frame = encode(RUN, &Body::Transitions(empty.clone())).unwrap();
    // The body ends with the two empty lengths, transitions' then episodes', one byte each, and
    // the absent selection report's tag.
    assert_eq!(frame[frame.len() - 3..], [0, 0, 0]);
    frame.truncate(frame.len() - 3);
    let mut claim = frame.clone();
    claim.push(253); // varint marker: a u64 follows
    claim.extend_from_slice(&(1u64 << 60).to_le_bytes());
    claim.extend_from_slice(&[0, 0]);
    assert!(matches!(decode(&claim, Some(RUN)), Err(WireError::Malformed(_))));
    // The same prefix with honest lengths is the batch again: the claim sat where the count goes.
    frame.extend_from_slice(&[0, 0, 0]);
    assert_eq!(decode(&frame, Some(RUN)), Ok((RUN, Body::Transitions(empty))));
    let big = vec![0u8; MAX_FRAME + 1];
    assert_eq!(decode(&big, None), Err(WireError::Oversized { len: MAX_FRAME + 1 }));
}

#[test]
fn run_ids_print_and_parse_back() {
    assert_eq!(RUN.to_string().parse::<RunId>(), Ok(RUN));
    assert_eq!(format!(" {RUN}\n").parse::<RunId>(), Ok(RUN));
    assert!("not-hex".parse::<RunId>().is_err());
}

#[test]
fn batches_of_another_shape_or_with_a_nan_are_named() {
    let t = Transition {
        obs: vec![0.0; 3],
        action: vec![0.5],
        reward: 1.0,
        next_obs: vec![0.0; 3],
        terminated: false,
        truncated: false,
    };
    let batch = |ts: Vec<Transition>| TransitionBatch {
        actor_id: 1,
        seq: 1,
        policy_version: 0,
        env_steps: 1,
        transitions: ts,
        episodes: vec![],
        selection: None,
    };
    let (low, high) = ([-1.0], [1.0]);
    assert_eq!(batch(vec![t.clone(), t.clone()]).validate(3, &low, &high), Ok(()));
    let err = batch(vec![t.clone()]).validate(11, &[-1.0; 3], &[1.0; 3]).unwrap_err();
    assert_eq!(err.reason(), "shape");
    assert!(err.to_string().contains("11/11/3"), "{err}");
    let mut nan = t.clone();
    nan.next_obs[1] = f32::NAN;
    assert_eq!(batch(vec![t.clone(), nan]).validate(3, &low, &high), Err(BatchError::NotFinite { index: 1 }));
    // An action the env could not take: named by transition, dimension and bounds.
    let mut wild = t.clone();
    wild.action[0] = 1.5;
    let err = batch(vec![t.clone(), wild]).validate(3, &low, &high).unwrap_err();
    assert_eq!(err, BatchError::OutOfBounds { index: 1, dim: 0, value: 1.5, low: -1.0, high: 1.0 });
    assert_eq!(err.reason(), "out_of_bounds");
    assert!(err.to_string().contains("action[0] = 1.5") && err.to_string().contains("[-1, 1]"), "{err}");
    // The bound itself, and a rounding step past it, are inside.
    let mut edge = t;
    edge.action[0] = 1.0 + f32::EPSILON;
    assert_eq!(batch(vec![edge.clone()]).validate(3, &low, &high), Ok(()));
    // A selection report no actor could send: a NaN, a negative time, a correlation past 1.
    let report = SelectionReport { return_corr: Some(1.0), margin_corr: Some(-1.0), ..Default::default() };
    let reported = |r: SelectionReport| TransitionBatch { selection: Some(r), ..batch(vec![edge.clone()]) };
    assert_eq!(reported(report).validate(3, &low, &high), Ok(()));
    let nan_time = SelectionReport { counts: SelectionCounts { select_s: f64::NAN, ..Default::default() }, ..report };
    let err = reported(nan_time).validate(3, &low, &high).unwrap_err();
    assert_eq!((err.reason(), err.to_string().contains("select_s is NaN")), ("selection", true), "{err}");
    let model = ModelSummary { build_s: -1.0, ..Default::default() };
    let err = reported(SelectionReport { model: Some(model), ..report }).validate(3, &low, &high).unwrap_err();
    assert_eq!(err, BatchError::Selection { field: "build_s", value: -1.0 });
    let err = reported(SelectionReport { margin_corr: Some(1.5), ..report }).validate(3, &low, &high).unwrap_err();
    assert_eq!(err, BatchError::Selection { field: "margin_corr", value: 1.5 });
    // A finite value that is no picture byte passes `validate` but not `validate_pictures`,
    // in either observation.
    let mut pictures = edge;
    pictures.obs = vec![0.0, 17.0, 255.0];
    pictures.next_obs = pictures.obs.clone();
    assert_eq!(batch(vec![pictures.clone()]).validate_pictures(), Ok(()));
    for (field, bad) in [("obs", 0.5f32), ("next_obs", 256.0), ("next_obs", -1.0)] {
        let mut t = pictures.clone();
        match field {
            "obs" => t.obs[2] = bad,
            _ => t.next_obs[0] = bad,
        }
        let b = batch(vec![pictures.clone(), t]);
        assert_eq!(b.validate(3, &low, &high), Ok(()), "{bad}");
        let err = b.validate_pictures().unwrap_err();
        assert_eq!(err, BatchError::NotPicture { index: 1, field, value: bad });
        assert_eq!(err.reason(), "not_picture");
        assert!(err.to_string().contains(&format!("transition 1: {field} holds")), "{err}");
    }
}

/// A picture batch crosses the wire as bytes: a quarter of the f32 frame, values and bits
/// unchanged; a vector observation (or one with −0) keeps its f32s.
#[test]
fn pictures_cross_the_wire_as_bytes_and_vectors_as_f32() {
    let picture: Vec<f32> = (0..64 * 64 * 3).map(|i| (i % 256) as f32).collect();
    let t = |obs: Vec<f32>| Transition {
        obs: obs.clone(),
        action: vec![0.25, -1.0],
        reward: 1.5,
        next_obs: obs,
        terminated: false,
        truncated: false,
    };
    let batch = |obs: Vec<f32>| {
        Body::Transitions(TransitionBatch {
            actor_id: 1,
            seq: 1,
            policy_version: 0,
            env_steps: 32,
            transitions: vec![t(obs); 32],
            episodes: vec![],
            selection: None,
        })
    };
    let pictures = batch(picture.clone());
    let frame = encode(RUN, &pictures).unwrap();
    // 32 transitions × 2 pictures × 12,288 bytes, and little else.
    let raw = 32 * 2 * 64 * 64 * 3;
    assert!(frame.len() > raw && frame.len() < raw + 32 * 64, "{} bytes", frame.len());
    assert_eq!(decode(&frame, Some(RUN)).unwrap().1, pictures);
    for vector in [vec![0.5, 3.0, -2.0], vec![-0.0, 1.0, 2.0]] {
        let body = batch(vector);
        let (_, back) = decode(&encode(RUN, &body).unwrap(), Some(RUN)).unwrap();
        let (Body::Transitions(a), Body::Transitions(b)) = (&back, &body) else { panic!("not transitions") };
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.transitions[0].obs), bits(&b.transitions[0].obs));
    }
}
