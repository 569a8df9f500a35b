use super::*;

fn model() -> ClusterModel {
    ClusterModel {
        version: 1,
        env_steps: 0,
        obs_dim: 1,
        act_dim: 1,
        scaler: Some(Scaler { mean: vec![10.0, 0.0], std: vec![2.0, 1.0] }),
        centroids: vec![0.0, 0.0, 5.0, 5.0],
        values: vec![-1.0, 3.0],
        expert_fraction_top5: 0.0,
        eta_std: 1.0,
        build_s: 0.25,
        neighbours: None,
        proposals: None,
        encoder_version: None,
    }
}

#[test]
fn classifies_in_scaled_space() {
    let m = model();
    m.validate().unwrap();
    // (10, 0) scales to (0, 0): cluster 0; (20, 5) scales to (5, 5): cluster 1.
    assert_eq!(m.classify(&[10.0, 0.0]), 0);
    assert_eq!(m.value(&[20.0, 5.0]), 3.0);
}

#[test]
fn validate_rejects_broken_models() {
    let mut m = model();
    m.centroids.pop();
    assert!(matches!(m.validate(), Err(ModelError::Shape { .. })));
    let mut m = model();
    m.values[0] = f32::NAN;
    assert_eq!(m.validate(), Err(ModelError::NotFinite));
    let mut m = model();
    m.scaler.as_mut().unwrap().std[0] = 0.0;
    assert_eq!(m.validate(), Err(ModelError::NotFinite));
    let mut m = model();
    m.values.clear();
    m.centroids.clear();
    assert_eq!(m.validate(), Err(ModelError::Empty));
}

#[test]
fn scaler_z_scores_and_keeps_constant_dimensions() {
    let s = Scaler::fit(&[1.0, 5.0, 3.0, 5.0], 2);
    assert_eq!(s.mean, vec![2.0, 5.0]);
    assert_eq!(s.std, vec![1.0, 1.0]);
    let mut x = [3.0, 5.0];
    s.apply(&mut x);
    assert_eq!(x, [1.0, 0.0]);
}

/// One centroid, so every candidate falls into one cluster; the members say that at obs 0 the
/// action +1 earned 1 and the action -1 earned 0. Neighbour values must tell them apart.
#[test]
fn neighbour_values_separate_actions_at_one_state() {
    let mut m = model();
    m.centroids = vec![0.0, 0.0];
    m.values = vec![0.5];
    m.scaler = None;
    let points = vec![0.0, 1.0, 0.1, 1.1, 0.0, -1.0, -0.1, -0.9, 9.0, 1.0];
    m.neighbours = Some(Neighbours { k: 2, points, eta: vec![1.0, 1.0, 0.0, 0.0, -50.0], score: Score::MeanEta });
    m.validate().unwrap();
    let (clusters, values) = m.candidate_values(&[0.0], &[1.0, -1.0, 0.9]);
    assert_eq!(clusters, vec![0, 0, 0]);
    assert_eq!(values, vec![1.0, 0.0, 1.0]);
    // The far member (obs 9) is never a neighbour: the state part of the distance counts.
    assert_eq!(m.value(&[0.0, 1.0]), 1.0);
    // Without the table the same model gives its single cluster's value.
    let mut plain = m.clone();
    plain.neighbours = None;
    assert_eq!(plain.candidate_values(&[0.0], &[1.0, -1.0]).1, vec![0.5, 0.5]);
    // k larger than the table, or a table of the wrong shape, is refused.
    let mut bad = m.clone();
    bad.neighbours.as_mut().unwrap().k = 6;
    assert!(matches!(bad.validate(), Err(ModelError::Neighbours { .. })));
    let mut bad = m;
    bad.neighbours.as_mut().unwrap().points.pop();
    assert!(matches!(bad.validate(), Err(ModelError::Neighbours { .. })));
}

/// The pruned search keeps exactly the k nearest (by distance, then index) of a full sort.
#[test]
fn neighbour_values_match_a_full_sort() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
    let (obs_dim, act_dim, n, k) = (5, 3, 600, 7);
    let dim = obs_dim + act_dim;
    // Coarse values make exact ties common.
    let points: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-3i32..=3) as f32 * 0.5).collect();
    let eta: Vec<f32> = (0..n).map(|i| i as f32).collect();
    let mut m = model();
    (m.obs_dim, m.act_dim, m.scaler) = (obs_dim, act_dim, None);
    m.centroids = vec![0.0; dim];
    m.values = vec![0.0];
    m.neighbours = Some(Neighbours { k, points: points.clone(), eta: eta.clone(), score: Score::MeanEta });
    m.validate().unwrap();
    let obs: Vec<f32> = (0..obs_dim).map(|_| rng.random_range(-3i32..=3) as f32 * 0.5).collect();
    let cands: Vec<f32> = (0..20 * act_dim).map(|_| rng.random_range(-3i32..=3) as f32 * 0.5).collect();
    let (_, got) = m.candidate_values(&obs, &cands);
    for (c, a) in cands.chunks_exact(act_dim).enumerate() {
        let x: Vec<f32> = obs.iter().chain(a).copied().collect();
        let mut order: Vec<(f32, usize)> =
            points.chunks_exact(dim).enumerate().map(|(i, p)| (kmeans::squared_distance(p, &x), i)).collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let want = (order[..k].iter().map(|&(_, i)| eta[i] as f64).sum::<f64>() / k as f64) as f32;
        assert_eq!(got[c], want, "candidate {c}");
    }
}

#[test]
fn proposals_are_the_nearest_expert_actions_in_scaled_state_space() {
    let mut m = model();
    // Scaled states 0, 1 and 3 (raw 10, 12 and 16), actions 0.1, 0.2, 0.3.
    m.proposals = Some(Proposals { states: vec![0.0, 1.0, 3.0], actions: vec![0.1, 0.2, 0.3] });
    m.validate().unwrap();
    assert_eq!(m.propose(&[12.4], 1), vec![0.2]);
    assert_eq!(m.propose(&[15.0], 2), vec![0.3, 0.2], "nearest first");
    assert_eq!(m.propose(&[11.0], 5), vec![0.1, 0.2, 0.3], "no more than there are");
    assert!(m.propose(&[1.0, 2.0], 1).is_empty(), "a state of other dimensions gets none");
    assert!(m.propose(&[12.0], 0).is_empty());
    let mut bad = m.clone();
    bad.proposals.as_mut().unwrap().states.pop();
    assert!(matches!(bad.validate(), Err(ModelError::Proposals { .. })));
    let mut bad = m.clone();
    bad.proposals.as_mut().unwrap().actions[1] = f32::NAN;
    assert_eq!(bad.validate(), Err(ModelError::NotFinite));
    m.proposals = None;
    assert!(m.propose(&[12.0], 3).is_empty());
}

#[test]
fn nearest_proposals_for_a_batch_agree_with_one_at_a_time() {
    let mut m = model();
    // 1-d states as in the test above, a few hundred members so the matmul path is exercised.
    let states: Vec<f32> = (0..300).map(|i| (i as f32 * 0.37).sin() * 4.0).collect();
    let actions: Vec<f32> = (0..300).map(|i| i as f32 / 300.0).collect();
    m.proposals = Some(Proposals { states, actions });
    m.validate().unwrap();
    let obs: Vec<f32> = (0..64).map(|i| 10.0 + (i as f32 * 0.71).cos() * 8.0).collect();
    let batch = m.propose_nearest(&obs, 64).unwrap();
    assert_eq!(batch.len(), 64);
    let p = m.proposals.as_ref().unwrap();
    for (i, &o) in obs.iter().enumerate() {
        let one = m.propose(&[o], 1)[0];
        if one != batch[i] {
            // Only a near tie may go the other way.
            let z = (o - 10.0) / 2.0;
            let d = |a: f32| (p.states[p.actions.iter().position(|&x| x == a).unwrap()] - z).powi(2);
            assert!((d(one) - d(batch[i])).abs() < 1e-4, "state {o}: {one} vs {}", batch[i]);
        }
    }
    assert!(m.propose_nearest(&obs, 63).is_none(), "a batch of other dimensions gets none");
    m.proposals = None;
    assert!(m.propose_nearest(&obs, 64).is_none());
}
