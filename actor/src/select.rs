//! Selective sampling (paper §3.3, Eq. 10): among `m` candidate actions from the policy, pick
//! one guided by the cluster model. Used by the synchronous trainer and the distributed actor
//! alike; the caller draws the candidates (its own way of running the policy) and passes them in.

use proto::cluster::ClusterModel;
use proto::cluster::kmeans::kmeans;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// How an action is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Exploration {
    /// One sample from the policy: plain SAC.
    #[default]
    Sac,
    /// Group the candidates, draw a group with probability softmax(z(V) / τ) over standardised
    /// group values, then a candidate uniformly within it (the paper).
    Softmax,
    /// The best-valued group, then a uniform candidate in it (the authors' code).
    ArgmaxGroup,
    /// The candidate with the highest critic value min(Q1, Q2) (critic-scored ablation, as IBRL).
    ArgmaxQ,
}

impl Exploration {
    /// Whether this mode needs a cluster model.
    pub fn uses_clusters(self) -> bool {
        matches!(self, Exploration::Softmax | Exploration::ArgmaxGroup)
    }
}

/// What a guided mode does when every candidate falls into one cluster, so that the model
/// values them all the same (on hopper that is most steps: `one_cluster_frac` in selection.csv).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Uninformed {
    /// Eq. 10 as written: equal group values, so a uniform group, then a uniform candidate in it.
    #[default]
    Uniform,
    /// The plain policy sample: where the model cannot tell candidates apart, the action keeps
    /// SAC's own distribution (a uniform group over-samples small groups, the tails of π).
    Policy,
}

/// How an action is chosen among candidates. One home for each setting: the field is the
/// `actor` flag and the learner's flag and TOML key of the same name (`mode` is `exploration`),
/// and its `default_value_t` is the default everywhere ([`SelectConfig::default`] reads them).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default)]
pub struct SelectConfig {
    /// Action choice after learning starts: sac, softmax (the paper), argmax-group (the authors'
    /// code) or argmax-q (critic-scored ablation; the learner only, it holds the critic).
    #[arg(long = "exploration", id = "exploration", value_enum, default_value_t = Exploration::Sac)]
    #[serde(rename = "exploration")]
    pub mode: Exploration,
    /// Candidate actions drawn from the policy per step (m; the authors' code: 30).
    #[arg(long, default_value_t = 30)]
    pub candidates: usize,
    /// K-means groups over the candidates (k_a; the authors' code: 3).
    #[arg(long, default_value_t = 3)]
    pub groups: usize,
    /// Softmax temperature τ over standardised group values.
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f32,
    /// When all candidates fall into one cluster: uniform (a uniform group, as Eq. 10) or policy
    /// (the plain policy sample).
    #[arg(long, value_enum, default_value_t = Uninformed::Uniform)]
    pub uninformed: Uninformed,
    /// Expert actions added to the candidates each step: those of the cluster model's expert
    /// members nearest the state ([`ClusterModel::propose`]; 0: the paper's candidates only;
    /// needs an expert part in the ratio).
    #[arg(long, default_value_t = 0)]
    pub proposals: usize,
}

impl Default for SelectConfig {
    fn default() -> Self {
        proto::settings::defaults()
    }
}

impl SelectConfig {
    /// Whether acting needs a cluster model: for its values, or for the expert proposals.
    pub fn needs_model(&self) -> bool {
        self.mode.uses_clusters() || (self.mode == Exploration::ArgmaxQ && self.proposals > 0)
    }

    /// Every check of these settings, for the actor and the learner alike; the message names
    /// the setting (flag and TOML key alike).
    pub fn check(&self) -> Result<(), String> {
        if self.mode == Exploration::Sac {
            if self.proposals > 0 {
                return Err("proposals are candidates for a guided exploration to choose among; plain SAC \
                            (exploration = sac) has none"
                    .into());
            }
            return Ok(());
        }
        for (name, v) in [("candidates", self.candidates), ("groups", self.groups)] {
            if v == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return Err(format!("temperature must be positive, got {}", self.temperature));
        }
        Ok(())
    }
}

/// What a selection chose and how sure it was.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice {
    /// Index into the candidates.
    pub index: usize,
    /// The probability of each group (empty for arg-max-Q).
    pub group_probs: Vec<f32>,
    /// The model could not tell the candidates apart: every one fell into one cluster (centroid
    /// values) or got the same value (neighbour values).
    pub one_cluster: bool,
    /// The value of what was chosen: the drawn group's mean (group modes) or the candidate's
    /// min(Q1, Q2) (arg-max-Q).
    pub value: Option<f32>,
    /// The standard deviation of the candidates' values at this state, in units of the std of
    /// η over the clustering buffer: 0 when the model sees no difference between them.
    pub value_spread: Option<f32>,
    /// The chosen candidate's value less the mean of the candidates' values, in the same units:
    /// how far above its alternatives at this state the choice was (state value taken out).
    pub margin: Option<f32>,
    /// What was chosen is an expert proposal, not a policy sample.
    pub proposed: bool,
}

impl Choice {
    /// The first candidate, an ordinary policy sample: what a mode does with nothing to guide it.
    fn policy_sample() -> Self {
        Choice {
            index: 0,
            group_probs: Vec::new(),
            one_cluster: false,
            value: None,
            value_spread: None,
            margin: None,
            proposed: false,
        }
    }

    /// Entropy (nats) of the group distribution: log k_a when the model cannot tell groups apart,
    /// 0 when it is sure.
    pub fn entropy(&self) -> f32 {
        -self.group_probs.iter().filter(|&&p| p > 0.0).map(|p| p * p.ln()).sum::<f32>()
    }
}

/// Values closer than this (relative to their size) count as equal. Group values are means of
/// cluster values, so groups that all drew from one cluster differ only by rounding; z-scoring
/// that rounding would turn it into a full-strength preference.
const TIE: f64 = 1e-6;

/// Which values tie with the largest, up to rounding.
fn tied_with_best(values: &[f64]) -> Vec<bool> {
    let best = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let size = values.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    values.iter().map(|&v| !(best - v > TIE * size)).collect()
}

/// softmax(z / τ) of the z-scored `values`; uniform when they are all equal (up to rounding).
pub fn group_probabilities(values: &[f64], temperature: f32) -> Vec<f32> {
    let n = values.len() as f64;
    if tied_with_best(values).into_iter().all(|t| t) {
        return vec![1.0 / n as f32; values.len()];
    }
    let (mean, std) = proto::stats::mean_std(values);
    let logits: Vec<f64> = values.iter().map(|v| (v - mean) / std / temperature as f64).collect();
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| (x / s) as f32).collect()
}

/// Probability 1 on the best value, shared evenly among values tied with it.
fn argmax_probabilities(values: &[f64]) -> Vec<f32> {
    let tied = tied_with_best(values);
    let n = tied.iter().filter(|&&t| t).count() as f32;
    tied.into_iter().map(|t| if t { 1.0 / n } else { 0.0 }).collect()
}

fn std_dev(v: &[f32]) -> f32 {
    proto::stats::std(&v.iter().map(|&x| x as f64).collect::<Vec<_>>()) as f32
}

fn draw(probs: &[f32], rng: &mut impl Rng) -> usize {
    let mut u = rng.random::<f32>();
    for (i, p) in probs.iter().enumerate() {
        u -= p;
        if u < 0.0 {
            return i;
        }
    }
    probs.len() - 1
}

/// Chooses among `candidates` (`m × act_dim`) at `obs`, scoring with `model` (group modes) or
/// with per-candidate `q_values` (arg-max-Q).
pub fn choose(
    cfg: &SelectConfig,
    obs: &[f32],
    candidates: &[f32],
    act_dim: usize,
    model: Option<&ClusterModel>,
    q_values: Option<&[f32]>,
    rng: &mut impl Rng,
) -> Choice {
    let m = candidates.len() / act_dim.max(1);
    if m == 0 {
        return Choice::policy_sample();
    }
    match (cfg.mode, model, q_values) {
        (Exploration::ArgmaxQ, _, Some(q)) => {
            let index = q.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i);
            // In the critic's own units: there is no buffer of values to measure them against.
            let mean = (q.iter().map(|&v| v as f64).sum::<f64>() / q.len().max(1) as f64) as f32;
            Choice {
                index,
                value: q.get(index).copied(),
                value_spread: Some(std_dev(q)),
                margin: q.get(index).map(|v| v - mean),
                ..Choice::policy_sample()
            }
        }
        (Exploration::Softmax | Exploration::ArgmaxGroup, Some(model), _) => {
            let (clusters, values) = model.candidate_values(obs, candidates);
            if values.len() != m {
                // A model of other dimensions than the candidates: nothing to choose by.
                return Choice::policy_sample();
            }
            let one_cluster = clusters.iter().all(|&c| c == clusters[0]);
            // A model whose η does not vary has no scale to measure a spread against.
            let scale = (model.eta_std > 1e-12).then_some(model.eta_std);
            let spread = scale.map(|s| std_dev(&values) / s);
            let mean = (values.iter().map(|&v| v as f64).sum::<f64>() / m as f64) as f32;
            let margin = |v: f32| scale.map(|s| (v - mean) / s);
            // Centroid values tie exactly when every candidate shares a cluster; neighbour values
            // differ by action, so for them "uninformed" means every candidate valued the same.
            let uninformed = if model.neighbours.is_some() {
                tied_with_best(&values.iter().map(|&v| v as f64).collect::<Vec<_>>()).into_iter().all(|t| t)
            } else {
                one_cluster
            };
            if uninformed && cfg.uninformed == Uninformed::Policy {
                return Choice {
                    index: 0,
                    group_probs: Vec::new(),
                    one_cluster: uninformed,
                    value: Some(values[0]),
                    value_spread: spread,
                    margin: margin(values[0]),
                    proposed: false,
                };
            }
            let km = kmeans(candidates, act_dim, cfg.groups, 20, rng);
            let k = km.centroids.len() / act_dim;
            let (mut sum, mut count) = (vec![0.0f64; k], vec![0usize; k]);
            for (i, &g) in km.labels.iter().enumerate() {
                sum[g] += values[i] as f64;
                count[g] += 1;
            }
            // Groups left empty by K-means cannot be drawn.
            let live: Vec<usize> = (0..k).filter(|&g| count[g] > 0).collect();
            let group_values: Vec<f64> = live.iter().map(|&g| sum[g] / count[g] as f64).collect();
            let probs = match cfg.mode {
                Exploration::Softmax => group_probabilities(&group_values, cfg.temperature),
                _ => argmax_probabilities(&group_values),
            };
            let drawn = draw(&probs, rng);
            let group = live[drawn];
            let members: Vec<usize> = (0..m).filter(|&i| km.labels[i] == group).collect();
            let index = members[rng.random_range(0..members.len())];
            Choice {
                index,
                group_probs: probs,
                one_cluster: uninformed,
                value: Some(group_values[drawn] as f32),
                value_spread: spread,
                margin: margin(values[index]),
                proposed: false,
            }
        }
        // Plain SAC, or a guided mode without what guides it: the first candidate is an
        // ordinary policy sample.
        _ => Choice::policy_sample(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::cluster::ClusterModel;
    use rand::SeedableRng;

    #[test]
    fn probabilities_follow_the_formula() {
        let v = [1.0f64, 2.0, 4.0];
        let mean: f64 = 7.0 / 3.0;
        let std = ((1.0 - mean).powi(2) + (2.0 - mean).powi(2) + (4.0 - mean).powi(2)) / 3.0;
        let std = f64::sqrt(std);
        for tau in [0.5f32, 1.0, 3.0] {
            let e: Vec<f64> = v.iter().map(|x| ((x - mean) / std / tau as f64).exp()).collect();
            let s: f64 = e.iter().sum();
            let p = group_probabilities(&v, tau);
            for (a, b) in p.iter().zip(&e) {
                assert!((*a as f64 - b / s).abs() < 1e-6, "tau {tau}: {p:?}");
            }
        }
        // Scale-free: multiplying the values changes nothing.
        let p1 = group_probabilities(&v, 1.0);
        let p2 = group_probabilities(&v.map(|x| x * 1000.0), 1.0);
        assert!(p1.iter().zip(&p2).all(|(a, b)| (a - b).abs() < 1e-6));
        assert_eq!(group_probabilities(&[5.0, 5.0], 1.0), vec![0.5, 0.5]);
    }

    /// All candidates in one cluster: whatever the group sizes, the groups are equally good, and
    /// rounding in their means must not pick one (it did while the means were summed in f32).
    #[test]
    fn one_cluster_gives_every_group_the_same_chance() {
        let model = model_1d(vec![0.0, 0.0, 50.0, 50.0], vec![0.1, 7.0]);
        // Groups of 7, 10 and 13 candidates near -1, 0 and 1, all nearest the first centroid.
        let cands: Vec<f32> = (0..30).map(|i| if i < 7 { -1.0 } else if i < 17 { 0.0 } else { 1.0 } + 0.001 * i as f32).collect();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        for mode in [Exploration::Softmax, Exploration::ArgmaxGroup] {
            let cfg = SelectConfig { mode, ..SelectConfig::default() };
            let c = choose(&cfg, &[0.0], &cands, 1, Some(&model), None, &mut rng);
            assert!(c.one_cluster);
            assert_eq!(c.group_probs, vec![1.0 / 3.0; 3], "{mode:?}");
            // Asked to, it leaves such a step to the policy: the first candidate is its own sample.
            let cfg = SelectConfig { uninformed: Uninformed::Policy, ..cfg };
            let c = choose(&cfg, &[0.0], &cands, 1, Some(&model), None, &mut rng);
            assert!(c.one_cluster && c.index == 0 && c.group_probs.is_empty(), "{mode:?}: {c:?}");
        }
        // Rounding-sized differences are ties; real ones are not.
        assert_eq!(group_probabilities(&[0.1, 0.1 + 1e-9, 0.1 - 1e-9], 1.0), vec![1.0 / 3.0; 3]);
        assert!(group_probabilities(&[0.1, 0.1001, 0.1], 1.0)[1] > 0.5);
        assert_eq!(argmax_probabilities(&[3.0, 3.0 + 1e-8, 1.0]), vec![0.5, 0.5, 0.0]);
    }

    /// A model over (1-d obs, 1-d action) points: `centroids` as (obs, action) pairs.
    fn model_1d(centroids: Vec<f32>, values: Vec<f32>) -> ClusterModel {
        ClusterModel {
            version: 1,
            env_steps: 0,
            obs_dim: 1,
            act_dim: 1,
            scaler: None,
            centroids,
            values,
            expert_fraction_top5: 0.0,
            eta_std: 1.0,
            build_s: 0.25,
            neighbours: None,
            proposals: None,
            encoder_version: None,
        }
    }

    /// Three candidate groups near actions -1, 0, 1; the model values them 0, 1, 2.
    fn setup() -> (ClusterModel, Vec<f32>) {
        let model = model_1d(vec![0.0, -1.0, 0.0, 0.0, 0.0, 1.0], vec![0.0, 1.0, 2.0]);
        let candidates: Vec<f32> = (0..30).map(|i| [-1.0, 0.0, 1.0][i % 3] + 0.01 * (i / 3) as f32).collect();
        (model, candidates)
    }

    #[test]
    fn softmax_mode_draws_groups_at_the_stated_rates() {
        let (model, cands) = setup();
        let cfg = SelectConfig { mode: Exploration::Softmax, ..SelectConfig::default() };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
        let want = group_probabilities(&[0.0, 1.0, 2.0], 1.0);
        assert!(!choose(&cfg, &[0.0], &cands, 1, Some(&model), None, &mut rng).one_cluster);
        let policy = SelectConfig { uninformed: Uninformed::Policy, ..cfg };
        assert_eq!(
            choose(&policy, &[0.0], &cands, 1, Some(&model), None, &mut rng).group_probs,
            want,
            "informed steps are unchanged"
        );
        let mut hits = [0usize; 3];
        let n = 20_000;
        for _ in 0..n {
            let c = choose(&cfg, &[0.0], &cands, 1, Some(&model), None, &mut rng);
            hits[c.index % 3] += 1;
            assert!((c.entropy() - 0.0).abs() > 0.1, "a soft choice has entropy");
        }
        for g in 0..3 {
            let freq = hits[g] as f32 / n as f32;
            assert!((freq - want[g]).abs() < 0.015, "group {g}: {freq} vs {}", want[g]);
        }
    }

    #[test]
    fn argmax_modes_pick_the_best() {
        let (model, cands) = setup();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let cfg = SelectConfig { mode: Exploration::ArgmaxGroup, ..SelectConfig::default() };
        for _ in 0..100 {
            let c = choose(&cfg, &[0.0], &cands, 1, Some(&model), None, &mut rng);
            assert_eq!(c.index % 3, 2, "always the group valued 2");
            assert_eq!(c.entropy(), 0.0);
        }
        let q: Vec<f32> = (0..30).map(|i| -((i as f32) - 17.0).abs()).collect();
        let cfg = SelectConfig { mode: Exploration::ArgmaxQ, ..SelectConfig::default() };
        assert_eq!(choose(&cfg, &[0.0], &cands, 1, None, Some(&q), &mut rng).index, 17);
        // Without a model, a guided mode falls back to the plain policy sample.
        let cfg = SelectConfig { mode: Exploration::Softmax, ..SelectConfig::default() };
        assert_eq!(choose(&cfg, &[0.0], &cands, 1, None, None, &mut rng).index, 0);
    }
}
