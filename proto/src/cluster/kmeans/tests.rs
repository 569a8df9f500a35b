use super::*;
use rand::SeedableRng;

#[test]
fn finds_well_separated_blobs() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
    let centres = [(0.0f32, 0.0f32), (10.0, 0.0), (0.0, 10.0)];
    let mut pts = Vec::new();
    for i in 0..300 {
        let (cx, cy) = centres[i % 3];
        pts.push(cx + rng.random_range(-1.0..1.0));
        pts.push(cy + rng.random_range(-1.0..1.0));
    }
    let km = kmeans(&pts, 2, 3, 100, &mut rng);
    // Points of the same blob share a label, different blobs differ.
    for i in 0..300 {
        assert_eq!(km.labels[i], km.labels[i % 3], "point {i}");
    }
    assert_ne!(km.labels[0], km.labels[1]);
    assert_ne!(km.labels[1], km.labels[2]);
    assert_ne!(km.labels[0], km.labels[2]);
    assert!(km.inertia / 300.0 < 1.0, "mean squared distance {}", km.inertia / 300.0);
}

#[test]
fn same_seed_same_clusters_and_k_capped_by_distinct_points() {
    let pts = [1.0f32, 1.0, 1.0, 2.0, 2.0, 2.0];
    let a = kmeans(&pts, 1, 2, 10, &mut rand_pcg::Pcg64::seed_from_u64(1));
    let b = kmeans(&pts, 1, 2, 10, &mut rand_pcg::Pcg64::seed_from_u64(1));
    assert_eq!(a, b);
    let c = kmeans(&[3.0f32, 3.0, 3.0], 1, 3, 10, &mut rand_pcg::Pcg64::seed_from_u64(1));
    assert_eq!(c.centroids, vec![3.0], "one distinct point gives one cluster");
}

#[test]
fn labels_belong_to_the_returned_centres_even_when_iterations_run_out() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
    let pts: Vec<f32> = (0..400).map(|_| rng.random_range(-1.0..1.0)).collect();
    for max_iter in [1, 2, 3] {
        let km = kmeans(&pts, 2, 6, max_iter, &mut rand_pcg::Pcg64::seed_from_u64(2));
        let mut inertia = 0.0;
        for (i, &label) in km.labels.iter().enumerate() {
            let (c, d) = nearest(&km.centroids, 2, &pts[2 * i..2 * i + 2]);
            assert_eq!(label, c, "point {i} after {max_iter} iterations");
            inertia += d as f64;
        }
        assert!((km.inertia - inertia).abs() < 1e-6 * inertia.max(1.0));
    }
}

/// Nothing to cluster is an empty answer, not a panic.
#[test]
fn no_points_give_no_clusters() {
    for (pts, dim) in [(&[][..], 2), (&[1.0f32, 2.0][..], 0)] {
        let km = kmeans(pts, dim, 3, 10, &mut rand_pcg::Pcg64::seed_from_u64(1));
        assert!(km.centroids.is_empty() && km.labels.is_empty(), "dim {dim}");
    }
}
