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
        neighbours: None,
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
    m.neighbours = Some(Neighbours { k: 2, points, eta: vec![1.0, 1.0, 0.0, 0.0, -50.0] });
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
