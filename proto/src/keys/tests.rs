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
