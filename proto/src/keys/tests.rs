use super::*;

#[test]
fn keys_are_scoped_by_run() {
    let run = RunId(0xabc);
    assert_eq!(transitions(run, 3), "ss/00000000000000000000000000000abc/transitions/3");
    assert!(all_transitions(run).ends_with("/transitions/*"));
    assert_ne!(weights(run), weights(RunId(1)));
    assert_eq!(heartbeat(run, Role::Clusterer, 0), "ss/00000000000000000000000000000abc/heartbeat/clusterer/0");
    assert_eq!(heartbeats(run, Role::Actor), "ss/00000000000000000000000000000abc/heartbeat/actor/*");
}

#[test]
fn every_key_names_what_it_carries() {
    let run = RunId(7);
    for (key, kind) in [
        (transitions(run, 2), "transitions"),
        (weights(run), "weights"),
        (cluster_model(run), "cluster_model"),
        (heartbeat(run, Role::Learner, 0), "heartbeat"),
        (ack(run, 1), "ack"),
        (hello(run), "hello"),
        ("elsewhere/x".to_string(), "other"),
    ] {
        assert_eq!(kind_of(&key), kind, "{key}");
    }
}
