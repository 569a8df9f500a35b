use super::*;

fn row(p: &Recent, i: usize) -> (Vec<f32>, f32) {
    let mut out = Vec::new();
    let r = p.item(i, &mut out);
    (out, r)
}

#[test]
fn recent_keeps_the_newest_and_numbers_them_oldest_first() {
    let mut p = Recent::new(3, 4);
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
