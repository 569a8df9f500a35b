use super::*;

fn row(p: &Recent, i: usize) -> (Vec<f32>, f32) {
    let mut out = Vec::new();
    let r = p.item(i, &mut out);
    (out, r)
}

#[test]
fn recent_keeps_the_newest_and_numbers_them_oldest_first() {
    let mut p = Recent::new(2, 1, 4, false);
    for k in 0..6 {
        let v = k as f32;
        p.push(&[v, v + 0.5], &[-v], v * 10.0);
    }
    // Capacity 4 after 6 pushes: items 2, 3, 4, 5 remain, 2 first.
    assert_eq!(p.len(), 4);
    assert_eq!(row(&p, 0), (vec![2.0, 2.5, -2.0], 20.0));
    assert_eq!(row(&p, 3), (vec![5.0, 5.5, -5.0], 50.0));
    // So the on-policy window (the last `degree` indices) is the newest transitions.
    let members = crate::build::draw(
        &ClusterConfig { size: 8, ratio: "100".parse().unwrap(), on_policy_degree: 1, ..ClusterConfig::default() },
        3,
        &p,
        None,
        &mut rand_pcg::Pcg64::seed_from_u64(1),
    )
    .unwrap();
    assert!(members.rewards.iter().all(|&r| r == 50.0), "{:?}", members.rewards);
}

/// Pictures are kept as bytes and come back as the same whole numbers; a batch with a value no
/// picture holds is refused before any of it goes in.
#[test]
fn pictures_are_kept_as_bytes_and_other_values_refused() {
    let mut p = Recent::new(3, 1, 2, true);
    for k in 0..3u8 {
        p.push(&[0.0, 255.0, k as f32], &[0.25], k as f32);
    }
    assert_eq!(row(&p, 0), (vec![0.0, 255.0, 1.0, 0.25], 1.0));
    assert_eq!(row(&p, 1), (vec![0.0, 255.0, 2.0, 0.25], 2.0));
    let t = |x: f32| proto::Transition {
        obs: vec![0.0, x, 1.0],
        action: vec![0.0],
        reward: 0.0,
        next_obs: vec![0.0; 3],
        terminated: false,
        truncated: false,
    };
    let batch = |x| wire::TransitionBatch {
        actor_id: 1,
        seq: 1,
        policy_version: 0,
        env_steps: 1,
        transitions: vec![t(3.0), t(x)],
        episodes: Vec::new(),
        selection: None,
    };
    assert!(p.accepts(&batch(17.0)).is_ok());
    for bad in [0.5, 256.0, -1.0] {
        assert!(p.accepts(&batch(bad)).is_err(), "{bad}");
    }
    assert!(Recent::new(3, 1, 2, false).accepts(&batch(0.5)).is_ok(), "vectors may hold anything finite");
}
