//! The cluster model: what the clusterer publishes and actors score candidate actions with.
//! A plain value (centroids, scaler, values, version) so it can travel as bytes.

use serde::{Deserialize, Serialize};

pub mod kmeans;

/// Where a clustering-buffer member came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    OnPolicy,
    OffPolicy,
    Expert,
}

/// Per-dimension z-scoring fitted on the clustering buffer. The clusterer may divide `std` by a
/// per-block weight as well (`--action-weight`), so one pass z-scores and weights a point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    pub mean: Vec<f32>,
    /// Never zero: constant dimensions get 1 so they pass through centred.
    pub std: Vec<f32>,
}

impl Scaler {
    pub fn fit(rows: &[f32], dim: usize) -> Self {
        let n = (rows.len() / dim.max(1)).max(1) as f64;
        let mut mean = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
        }
        let std = var.iter().map(|s| (s / n).sqrt()).map(|s| if s > 1e-12 { s as f32 } else { 1.0 }).collect();
        Self { mean: mean.into_iter().map(|m| m as f32).collect(), std }
    }

    pub fn apply(&self, x: &mut [f32]) {
        for ((v, m), s) in x.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = (*v - m) / s;
        }
    }
}

/// Centroids in (optionally scaled) `concat(obs, action)` space with a value per cluster.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClusterModel {
    /// Increases with every rebuild; actors keep the newest.
    pub version: u64,
    /// Global env steps when the model was built.
    pub env_steps: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub scaler: Option<Scaler>,
    /// `k × (obs_dim + act_dim)`, row-major.
    pub centroids: Vec<f32>,
    /// Mean assessment value η of each cluster's members (paper Eq. 9).
    pub values: Vec<f32>,
    /// Fraction of expert members in the five highest-valued clusters (paper Fig. 4).
    pub expert_fraction_top5: f32,
    /// The scale candidate values are measured against, so the diagnostics mean the same for
    /// every η: the std of η over the buffer, or (expert-knn) of the agent's own members' scores.
    #[serde(default)]
    pub eta_std: f32,
    /// Seconds the build took (linkage and k-means), for the actors' diagnostics (0 in the
    /// checkpoints of runs from before it).
    #[serde(default)]
    pub build_s: f32,
    /// With these, a candidate is valued by its nearest buffer members instead of its cluster.
    #[serde(default)]
    pub neighbours: Option<Neighbours>,
    /// The buffer's expert members, for actors that add what the expert did in the nearest
    /// states to their candidates (`--proposals`).
    #[serde(default)]
    pub proposals: Option<Proposals>,
    /// Picture runs: the members' states are the image encoder's features, from the encoder of
    /// this policy version. A candidate is classified by that same encoder's features of its
    /// observation; an actor that no longer holds it must not use the model.
    #[serde(default)]
    pub encoder_version: Option<u64>,
}

/// The expert members of the clustering buffer, as a k-nearest-neighbour behaviour-cloning
/// policy: at a state, the actions of the expert members nearest to it. Offering them beside the
/// policy's own samples, for the critic or the cluster values to choose among, is the
/// exploration half of IBRL (Hu et al. 2023), with a non-parametric BC policy in place of a
/// trained one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Proposals {
    /// `n × obs_dim` states, scaled like the model's points (the nearest are found there).
    pub states: Vec<f32>,
    /// `n × act_dim` actions, raw: what the expert did, to be stepped as it is.
    pub actions: Vec<f32>,
}

/// Buffer members to value a candidate by its `k` nearest of them: unlike a centroid's value,
/// such a value changes with the action even where every candidate at a state falls into one
/// cluster.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Neighbours {
    pub k: usize,
    /// `n × dim` members, already scaled like the centroids.
    pub points: Vec<f32>,
    /// One per member (unused by [`Score::ExpertDistance`], whose members are all expert).
    pub eta: Vec<f32>,
    pub score: Score,
}

/// What the `k` nearest members make of a candidate's value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Score {
    /// The mean of their η: a k-nearest-neighbour regression of η.
    MeanEta,
    /// Minus their mean Euclidean distance, the members being the expert's: how close the
    /// candidate is to what the expert did in the nearest states it visited (the
    /// distance-to-demonstration signal of PWIL, Dadashi et al. 2021, used here to choose).
    ExpertDistance,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ModelError {
    #[error("cluster model has {centroids} centroid values for {k} clusters of dimension {dim}")]
    Shape { centroids: usize, k: usize, dim: usize },
    #[error("cluster model has no clusters or no action dimensions")]
    Empty,
    #[error("cluster model holds non-finite numbers")]
    NotFinite,
    #[error("scaler has {got} dimensions, the model {dim}")]
    Scaler { got: usize, dim: usize },
    #[error("neighbour table has {points} values for {n} members of dimension {dim}, and k = {k}")]
    Neighbours { points: usize, n: usize, dim: usize, k: usize },
    #[error(
        "proposal table has {states} state values and {actions} action values for states of {obs_dim} and actions of {act_dim}"
    )]
    Proposals { states: usize, actions: usize, obs_dim: usize, act_dim: usize },
}

impl ClusterModel {
    pub fn dim(&self) -> usize {
        self.obs_dim.saturating_add(self.act_dim)
    }

    pub fn k(&self) -> usize {
        self.values.len()
    }

    /// Checks the invariants a model from the network must hold before it is used.
    pub fn validate(&self) -> Result<(), ModelError> {
        let (k, dim) = (self.k(), self.dim());
        if k == 0 || self.act_dim == 0 {
            return Err(ModelError::Empty);
        }
        // Checked: a foreign model's dims could wrap the product around to its length.
        if k.checked_mul(dim) != Some(self.centroids.len()) || dim == usize::MAX {
            return Err(ModelError::Shape { centroids: self.centroids.len(), k, dim });
        }
        if let Some(s) = &self.scaler {
            if s.mean.len() != dim || s.std.len() != dim {
                return Err(ModelError::Scaler { got: s.mean.len().min(s.std.len()), dim });
            }
            if s.std.iter().any(|v| !(v.is_finite() && *v > 0.0)) || s.mean.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NotFinite);
            }
        }
        if self.centroids.iter().chain(&self.values).any(|v| !v.is_finite()) || !self.eta_std.is_finite() {
            return Err(ModelError::NotFinite);
        }
        if let Some(nb) = &self.neighbours {
            let n = match nb.score {
                Score::MeanEta => nb.eta.len(),
                Score::ExpertDistance => nb.points.len() / dim.max(1),
            };
            if n == 0 || nb.k == 0 || nb.k > n || n.checked_mul(dim) != Some(nb.points.len()) {
                return Err(ModelError::Neighbours { points: nb.points.len(), n, dim, k: nb.k });
            }
            if nb.points.iter().chain(&nb.eta).any(|v| !v.is_finite()) {
                return Err(ModelError::NotFinite);
            }
        }
        if let Some(p) = &self.proposals {
            let (o, a) = (self.obs_dim, self.act_dim);
            let n = p.actions.len() / a;
            if n == 0 || n.checked_mul(a) != Some(p.actions.len()) || n.checked_mul(o) != Some(p.states.len()) {
                return Err(ModelError::Proposals { states: p.states.len(), actions: p.actions.len(), obs_dim: o, act_dim: a });
            }
            if p.states.iter().chain(&p.actions).any(|v| !v.is_finite()) {
                return Err(ModelError::NotFinite);
            }
        }
        Ok(())
    }

    /// Raw states (rows of `obs_dim`) scaled as the model's points are: the state block of the
    /// scaler, which leads every row.
    fn scale_states(&self, obs: &[f32]) -> Vec<f32> {
        let mut z = obs.to_vec();
        if let Some(s) = &self.scaler {
            for row in z.chunks_exact_mut(self.obs_dim.max(1)) {
                for ((v, m), sd) in row.iter_mut().zip(&s.mean).zip(&s.std) {
                    *v = (*v - m) / sd;
                }
            }
        }
        z
    }

    /// The nearest expert member's action for each of the `n` raw states `obs` (`n × obs_dim`),
    /// `n × act_dim`; `None` without proposals or for states of other dimensions. For a
    /// minibatch at every update (IBRL's bootstrap), so the distances go through the matmul
    /// kernel: `|s|² − 2 s·e` ranks the members as the distance does (`|z|²` is the same for all),
    /// up to rounding between members at near-equal distances.
    pub fn propose_nearest(&self, obs: &[f32], n: usize) -> Option<Vec<f32>> {
        let p = self.proposals.as_ref()?;
        let (o, a) = (self.obs_dim, self.act_dim);
        if o == 0 || obs.len() != n * o {
            return None;
        }
        let z = self.scale_states(obs);
        let members = p.states.len() / o;
        let norms: Vec<f32> = p.states.chunks_exact(o).map(|e| e.iter().map(|v| v * v).sum()).collect();
        let mut dots = vec![0.0f32; n * members];
        crate::nets::kernel::matmul(
            &mut dots,
            crate::nets::kernel::View::rows(&z, n, o),
            crate::nets::kernel::View::transposed(&p.states, members, o),
            false,
        );
        let mut out = Vec::with_capacity(n * a);
        for row in dots.chunks_exact(members) {
            let best = row
                .iter()
                .zip(&norms)
                .map(|(d, e)| e - 2.0 * d)
                .enumerate()
                .fold((0, f32::INFINITY), |b, (i, d)| if d < b.1 { (i, d) } else { b })
                .0;
            out.extend_from_slice(&p.actions[best * a..(best + 1) * a]);
        }
        Some(out)
    }

    /// The actions (`≤ k × act_dim`) of the `k` expert members nearest to state `obs` (raw), the
    /// nearest first and ties to the earlier member; empty without proposals.
    pub fn propose(&self, obs: &[f32], k: usize) -> Vec<f32> {
        let Some(p) = &self.proposals else { return Vec::new() };
        let (o, a) = (self.obs_dim, self.act_dim);
        if k == 0 || obs.len() != o || o == 0 {
            return Vec::new();
        }
        let z = self.scale_states(obs);
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
        for (i, row) in p.states.chunks_exact(o).enumerate() {
            let d = kmeans::squared_distance(row, &z);
            if best.len() == k && d >= best[k - 1].0 {
                continue;
            }
            let at = best.partition_point(|&(b, _)| b <= d);
            best.insert(at, (d, i));
            best.truncate(k);
        }
        best.iter().flat_map(|&(_, i)| p.actions[i * a..(i + 1) * a].iter().copied()).collect()
    }

    /// Scales a raw `concat(obs, action)` the way the model's points are.
    fn scale(&self, z: &mut [f32]) {
        if let Some(s) = &self.scaler {
            s.apply(z);
        }
    }

    /// The cluster and the value of each candidate action (`m × act_dim`) at `obs`.
    pub fn candidate_values(&self, obs: &[f32], candidates: &[f32]) -> (Vec<usize>, Vec<f32>) {
        if self.act_dim == 0 || self.centroids.is_empty() {
            return (Vec::new(), Vec::new());
        }
        let mut x = Vec::with_capacity(self.dim());
        let mut scaled = Vec::with_capacity(candidates.len() / self.act_dim.max(1) * self.dim());
        for a in candidates.chunks_exact(self.act_dim) {
            x.clear();
            x.extend_from_slice(obs);
            x.extend_from_slice(a);
            self.scale(&mut x);
            scaled.extend_from_slice(&x);
        }
        let clusters: Vec<usize> =
            scaled.chunks_exact(self.dim()).map(|z| kmeans::nearest(&self.centroids, self.dim(), z).0).collect();
        let values = match &self.neighbours {
            None => clusters.iter().map(|&c| self.values[c]).collect(),
            Some(nb) => nb.values(&scaled, self.obs_dim, self.dim()),
        };
        (clusters, values)
    }

    /// The nearest centroid to `x` (raw, unscaled `concat(obs, action)`).
    pub fn classify(&self, x: &[f32]) -> usize {
        let mut z = x.to_vec();
        self.scale(&mut z);
        kmeans::nearest(&self.centroids, self.dim(), &z).0
    }

    /// The value of `x` (raw `concat(obs, action)`): its cluster's, or its neighbours'.
    pub fn value(&self, x: &[f32]) -> f32 {
        let (obs, action) = x.split_at(self.obs_dim.min(x.len()));
        self.candidate_values(obs, action).1.first().copied().unwrap_or(f32::NAN)
    }
}

impl Neighbours {
    /// Mean η of the `k` nearest members of each scaled candidate row (nearest by distance, then
    /// by index, summed nearest first). The candidates share their state, so its part of every
    /// distance is computed once; the `k` best are kept in a sorted array, which after the first
    /// few hundred members is rarely touched (a full sort or select costs 5× more here).
    pub fn values(&self, scaled: &[f32], obs_dim: usize, dim: usize) -> Vec<f32> {
        let Some(first) = scaled.get(..dim) else { return Vec::new() };
        let state: Vec<f32> =
            self.points.chunks_exact(dim).map(|p| kmeans::squared_distance(&p[..obs_dim], &first[..obs_dim])).collect();
        let k = self.k.clamp(1, (self.points.len() / dim).max(1));
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
        scaled
            .chunks_exact(dim)
            .map(|z| {
                best.clear();
                let za = &z[obs_dim..];
                for (i, (p, s)) in self.points.chunks_exact(dim).zip(&state).enumerate() {
                    if best.len() == k && *s >= best[k - 1].0 {
                        continue;
                    }
                    let d = s + kmeans::squared_distance(&p[obs_dim..], za);
                    if best.len() == k && d >= best[k - 1].0 {
                        continue;
                    }
                    // Later members lose ties, so an equal distance goes after those already kept.
                    let at = best.partition_point(|&(b, _)| b <= d);
                    best.insert(at, (d, i));
                    best.truncate(k);
                }
                let n = best.len().max(1) as f64;
                match self.score {
                    Score::MeanEta => (best.iter().map(|&(_, i)| self.eta[i] as f64).sum::<f64>() / n) as f32,
                    Score::ExpertDistance => (-best.iter().map(|&(d, _)| (d as f64).sqrt()).sum::<f64>() / n) as f32,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests;
