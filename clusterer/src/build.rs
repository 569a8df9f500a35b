//! A cluster rebuild (paper §3.2, Algorithm 1): draw the clustering buffer, pick `N_c` from the
//! dendrogram, run K-means with `k = N_c`, and value each cluster by its members' mean η.

use std::num::NonZeroU64;
use std::time::Instant;

use proto::cluster::kmeans::kmeans;
use proto::cluster::{ClusterModel, Neighbours, Proposals, Scaler, Score, Source};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::linkage::{ClusterCount, Linkage, cluster_count, merge_heights};
use crate::ratio::Ratio;
use crate::valuation::{ActionWeight, Valuation};

/// Experience the buffer draws from: the replay (newest last) or an expert dataset.
pub trait Pool {
    fn len(&self) -> usize;
    /// `concat(obs, action)` and reward of item `i` (0 = oldest still held).
    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32;
}

/// A fixed set of `concat(obs, action)` rows with their rewards: the expert demonstrations as
/// the buffer's expert source, for the trainer and the clusterer service alike.
pub struct Rows {
    dim: usize,
    rows: Vec<f32>,
    rewards: Vec<f32>,
}

impl Rows {
    pub fn from_transitions(transitions: &[proto::Transition]) -> Self {
        let dim = transitions.first().map_or(0, |t| t.obs.len() + t.action.len());
        let mut rows = Vec::with_capacity(transitions.len() * dim);
        for t in transitions {
            rows.extend_from_slice(&t.obs);
            rows.extend_from_slice(&t.action);
        }
        Self { dim, rows, rewards: transitions.iter().map(|t| t.reward).collect() }
    }
}

impl Pool for Rows {
    fn len(&self) -> usize {
        self.rewards.len()
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        out.extend_from_slice(&self.rows[i * self.dim..(i + 1) * self.dim]);
        self.rewards[i]
    }
}

/// The clustering buffer and its rebuilds. One home for each setting: the field is the
/// `clusterer` flag and the learner's flag and TOML key of the same name (`size` is
/// `cluster_size`, `count` is `cluster_count`, `every` is `cluster_every`), and its
/// `default_value_t` is the default everywhere, the paper's MuJoCo buffer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default)]
pub struct ClusterConfig {
    /// Env steps between cluster rebuilds (global steps, over all actors, for the clusterer).
    #[arg(long = "cluster-every", id = "cluster_every", default_value_t = NonZeroU64::new(1000).expect("positive"))]
    #[serde(rename = "cluster_every")]
    pub every: NonZeroU64,
    /// Members of the clustering buffer (paper: 4096 MuJoCo, 2048 LGSVL).
    #[arg(long = "cluster-size", id = "cluster_size", default_value_t = 4096)]
    #[serde(rename = "cluster_size")]
    pub size: usize,
    /// on:off:expert mix of the clustering buffer, e.g. 112, 211, 110.
    #[arg(long, default_value_t = Ratio { on: 1, off: 1, expert: 2 })]
    pub ratio: Ratio,
    /// The on-policy part is drawn from this many latest transitions (paper: 2048 MuJoCo).
    #[arg(long, default_value_t = 2048)]
    pub on_policy_degree: usize,
    #[arg(long, value_enum, default_value_t = Linkage::Ward)]
    pub linkage: Linkage,
    /// largest-gap:MIN:MAX, threshold:HEIGHT or fixed:N.
    #[arg(long = "cluster-count", id = "cluster_count", default_value_t = ClusterCount::default())]
    #[serde(rename = "cluster_count")]
    pub count: ClusterCount,
    /// Z-score every dimension over the buffer before clustering (true/false).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub standardize: bool,
    /// K-means iterations of a rebuild (not a flag: the paper's 100).
    #[arg(skip = 100usize)]
    #[serde(skip)]
    pub kmeans_iters: usize,
    /// The action block's share of the clustering distance, in (0, 1) (e.g. 0.5), for clustering
    /// and classifying alike; unset: its natural share, `act_dim / dim` after z-scoring.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_weight: Option<ActionWeight>,
    /// A candidate's value: cluster (its cluster's mean η, the paper), knn:K (the mean η of
    /// its K nearest clustering-buffer members) or expert-knn:K (minus its mean distance to the
    /// K nearest expert members).
    #[arg(long, default_value_t = Valuation::Cluster)]
    pub valuation: Valuation,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        proto::settings::defaults()
    }
}

/// A buffer configuration that cannot be built, whoever runs it (learner or clusterer service).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    #[error("ratio {0} has an expert part: pass --expert-dataset, or use a ratio without one (e.g. 110)")]
    NoExpertData(Ratio),
    #[error("valuation {valuation} scores closeness to expert members, but ratio {ratio} has none")]
    NoExpertPart { valuation: Valuation, ratio: Ratio },
    #[error("{0} must be at least 1")]
    Zero(&'static str),
}

impl ClusterConfig {
    /// Checks what must hold before the first rebuild, so a run fails at its start, not there.
    pub fn check(&self, has_expert_data: bool) -> Result<(), ConfigError> {
        for (name, v) in
            [("cluster_size", self.size), ("on_policy_degree", self.on_policy_degree), ("kmeans_iters", self.kmeans_iters)]
        {
            if v == 0 {
                return Err(ConfigError::Zero(name));
            }
        }
        if matches!(self.valuation, Valuation::ExpertKnn(_)) && self.ratio.expert == 0 {
            return Err(ConfigError::NoExpertPart { valuation: self.valuation, ratio: self.ratio });
        }
        if self.ratio.expert > 0 && !has_expert_data {
            return Err(ConfigError::NoExpertData(self.ratio));
        }
        Ok(())
    }
}

/// The clustering buffer: member rows, their rewards and sources.
pub struct Members {
    pub dim: usize,
    pub rows: Vec<f32>,
    pub rewards: Vec<f32>,
    pub sources: Vec<Source>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BuildError {
    #[error("the ratio {ratio} asks for {wanted} {pool:?} members but that pool is empty")]
    EmptyPool { ratio: Ratio, wanted: usize, pool: Source },
    #[error("{got} assessment values for {members} members")]
    EtaLength { got: usize, members: usize },
    #[error("assessment value {index} is not finite")]
    EtaNotFinite { index: usize },
}

/// Draws the buffer: on-policy uniformly from the latest `on_policy_degree` of `replay`,
/// off-policy uniformly from all of it, expert uniformly from `expert`.
pub fn draw(
    cfg: &ClusterConfig,
    dim: usize,
    replay: &dyn Pool,
    expert: Option<&dyn Pool>,
    rng: &mut impl Rng,
) -> Result<Members, BuildError> {
    let (n_on, n_off, n_exp) = cfg.ratio.split(cfg.size);
    let mut m = Members { dim, rows: Vec::with_capacity(cfg.size * dim), rewards: Vec::new(), sources: Vec::new() };
    let mut row = Vec::with_capacity(dim);
    let mut take = |pool: &dyn Pool, lo: usize, n: usize, source: Source, m: &mut Members| {
        for _ in 0..n {
            row.clear();
            let i = rng.random_range(lo..pool.len());
            let r = pool.item(i, &mut row);
            m.rows.extend_from_slice(&row);
            m.rewards.push(r);
            m.sources.push(source);
        }
    };
    for (n, source) in [(n_on, Source::OnPolicy), (n_off, Source::OffPolicy)] {
        if n > 0 && replay.len() == 0 {
            return Err(BuildError::EmptyPool { ratio: cfg.ratio, wanted: n, pool: source });
        }
        let lo = if source == Source::OnPolicy { replay.len().saturating_sub(cfg.on_policy_degree) } else { 0 };
        take(replay, lo, n, source, &mut m);
    }
    if n_exp > 0 {
        match expert {
            Some(pool) if pool.len() > 0 => take(pool, 0, n_exp, Source::Expert, &mut m),
            _ => return Err(BuildError::EmptyPool { ratio: cfg.ratio, wanted: n_exp, pool: Source::Expert }),
        }
    }
    Ok(m)
}

/// What a rebuild did, for the diagnostics the paper plots.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct BuildStats {
    pub n_clusters: usize,
    pub linkage_s: f64,
    pub kmeans_s: f64,
    pub expert_fraction_top5: f32,
}

impl BuildStats {
    /// Seconds the whole build took (linkage and k-means).
    pub fn build_s(&self) -> f64 {
        self.linkage_s + self.kmeans_s
    }

    /// What `selection.csv` says of the model this build made, as version `version`.
    pub fn summary(&self, version: u64) -> proto::wire::ModelSummary {
        proto::wire::ModelSummary {
            version,
            n_clusters: self.n_clusters as u64,
            build_s: self.build_s(),
            expert_fraction_top5: self.expert_fraction_top5,
        }
    }
}

/// The std of the expert-distance score over (up to 256 of) the agent's own members.
fn own_score_std(nb: &Neighbours, points: &[f32], sources: &[Source], obs_dim: usize, dim: usize) -> f32 {
    let own: Vec<&[f32]> =
        points.chunks_exact(dim).zip(sources).filter(|(_, s)| **s != Source::Expert).map(|(p, _)| p).take(256).collect();
    let v: Vec<f64> = own.iter().flat_map(|p| nb.values(p, obs_dim, dim)).map(f64::from).collect();
    proto::stats::std(&v) as f32
}

/// Replaces each member's picture by `enc`'s features of it (rows `[features | action]`): a
/// picture run clusters the embedding of the state, joined with the action.
pub fn embed_members(enc: &proto::nets::Encoder, members: &mut Members, act_dim: usize) {
    let (dim, n) = (members.dim, members.rewards.len());
    let o = dim - act_dim;
    let f = enc.spec().features;
    let mut rows = Vec::with_capacity(n * (f + act_dim));
    // A few hundred at a time: the encoder's activations for 4096 pictures would be gigabytes.
    for chunk in members.rows.chunks(256 * dim) {
        let k = chunk.len() / dim;
        let obs: Vec<f32> = chunk.chunks_exact(dim).flat_map(|r| r[..o].iter().copied()).collect();
        let features = enc.encode(&obs, k);
        for (r, feat) in chunk.chunks_exact(dim).zip(features.chunks_exact(f)) {
            rows.extend_from_slice(feat);
            rows.extend_from_slice(&r[o..]);
        }
    }
    members.rows = rows;
    members.dim = f + act_dim;
}

/// The expert members' scaled states and raw actions, for actors that propose what the expert
/// did (`--proposals`); none where the buffer has no expert part.
fn expert_proposals(members: &Members, points: &[f32], obs_dim: usize) -> Option<Proposals> {
    let dim = members.dim;
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    for ((scaled, raw), source) in points.chunks_exact(dim).zip(members.rows.chunks_exact(dim)).zip(&members.sources) {
        if *source == Source::Expert {
            states.extend_from_slice(&scaled[..obs_dim]);
            actions.extend_from_slice(&raw[obs_dim..]);
        }
    }
    (!actions.is_empty()).then_some(Proposals { states, actions })
}

/// Builds the model from `members` with assessment values `eta` (one per member).
pub fn build(
    cfg: &ClusterConfig,
    members: &Members,
    eta: &[f32],
    obs_dim: usize,
    version: u64,
    env_steps: u64,
    rng: &mut impl Rng,
) -> Result<(ClusterModel, BuildStats), BuildError> {
    let n = members.rewards.len();
    if eta.len() != n {
        return Err(BuildError::EtaLength { got: eta.len(), members: n });
    }
    if let Some(index) = eta.iter().position(|v| !v.is_finite()) {
        return Err(BuildError::EtaNotFinite { index });
    }
    let dim = members.dim;
    let mut points = members.rows.clone();
    let mut scaler = cfg.standardize.then(|| Scaler::fit(&points, dim));
    if let Some(w) = cfg.action_weight {
        // Weighting is folded into the scaler (std / factor), so actors classify with it too.
        let s = scaler.get_or_insert_with(|| Scaler { mean: vec![0.0; dim], std: vec![1.0; dim] });
        let (fs, fa) = w.factors(obs_dim, dim - obs_dim);
        s.std.iter_mut().enumerate().for_each(|(i, v)| *v /= if i < obs_dim { fs } else { fa });
    }
    if let Some(s) = &scaler {
        points.chunks_exact_mut(dim).for_each(|r| s.apply(r));
    }
    let t = Instant::now();
    let heights = merge_heights(&points, dim, cfg.linkage);
    let k = cluster_count(&heights, cfg.count);
    let linkage_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let km = kmeans(&points, dim, k, cfg.kmeans_iters, rng);
    let kmeans_s = t.elapsed().as_secs_f64();
    let kc = km.centroids.len() / dim;
    let (mut sum, mut count) = (vec![0.0f64; kc], vec![0usize; kc]);
    for (i, &c) in km.labels.iter().enumerate() {
        sum[c] += eta[i] as f64;
        count[c] += 1;
    }
    // An empty cluster has no evidence either way: it gets the buffer's mean value.
    let (overall, overall_std) = proto::stats::mean_std(&eta.iter().map(|&v| v as f64).collect::<Vec<_>>());
    let values: Vec<f32> =
        sum.iter().zip(&count).map(|(s, &c)| if c > 0 { (s / c as f64) as f32 } else { overall as f32 }).collect();
    let mut order: Vec<usize> = (0..kc).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let top: Vec<usize> = order.into_iter().take(5).collect();
    let (mut expert, mut in_top) = (0usize, 0usize);
    for (i, &c) in km.labels.iter().enumerate() {
        if top.contains(&c) {
            in_top += 1;
            expert += usize::from(members.sources[i] == Source::Expert);
        }
    }
    let expert_fraction_top5 = if in_top > 0 { expert as f32 / in_top as f32 } else { 0.0 };
    let proposals = expert_proposals(members, &points, obs_dim);
    let mut eta_std = overall_std as f32;
    let neighbours = match cfg.valuation {
        Valuation::Cluster => None,
        Valuation::Knn(k) => Some(Neighbours { k: k.min(n), points, eta: eta.to_vec(), score: Score::MeanEta }),
        Valuation::ExpertKnn(k) => {
            let expert: Vec<f32> = points
                .chunks_exact(dim)
                .zip(&members.sources)
                .filter(|(_, s)| **s == Source::Expert)
                .flat_map(|(p, _)| p.iter().copied())
                .collect();
            let n_expert = expert.len() / dim;
            if n_expert == 0 {
                return Err(BuildError::EmptyPool { ratio: cfg.ratio, wanted: k, pool: Source::Expert });
            }
            let nb = Neighbours { k: k.min(n_expert), points: expert, eta: Vec::new(), score: Score::ExpertDistance };
            // The spread of values is measured against how the agent's own members score.
            eta_std = own_score_std(&nb, &points, &members.sources, obs_dim, dim);
            Some(nb)
        }
    };
    let stats = BuildStats { n_clusters: kc, linkage_s, kmeans_s, expert_fraction_top5 };
    let model = ClusterModel {
        version,
        env_steps,
        obs_dim,
        act_dim: dim - obs_dim,
        scaler,
        centroids: km.centroids,
        values,
        expert_fraction_top5,
        eta_std,
        build_s: stats.build_s() as f32,
        neighbours,
        proposals,
        encoder_version: None,
    };
    Ok((model, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use rand::SeedableRng;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        cluster: ClusterConfig,
    }

    #[test]
    fn defaults_are_the_papers_buffer_and_flags_parse_into_typed_values() {
        let d = ClusterConfig::default();
        assert_eq!((d.size, d.on_policy_degree, d.every.get(), d.kmeans_iters), (4096, 2048, 1000, 100));
        assert_eq!(
            (d.ratio, d.linkage, d.count, d.standardize),
            ("112".parse().unwrap(), Linkage::Ward, ClusterCount::default(), true)
        );
        let cli = Cli::try_parse_from(["x", "--ratio", "211", "--cluster-count", "fixed:7", "--valuation", "knn:5"]).unwrap();
        assert_eq!(cli.cluster.ratio, "211".parse().unwrap());
        assert_eq!(cli.cluster.count, ClusterCount::Fixed { n: 7 });
        assert_eq!(cli.cluster.valuation, Valuation::Knn(5));
        assert_eq!(cli.cluster.size, d.size);
    }

    #[test]
    fn bad_flag_values_are_refused_with_the_flag_named() {
        for (flag, value) in [
            ("--cluster-every", "0"),
            ("--ratio", "000"),
            ("--ratio", "1x2"),
            ("--cluster-count", "fixed:"),
            ("--cluster-count", "fixed:0"),
            ("--cluster-count", "threshold:nan"),
            ("--cluster-count", "threshold:-1"),
            ("--action-weight", "1.5"),
            ("--valuation", "knn:x"),
        ] {
            let err = Cli::try_parse_from(["x", flag, value]).err().unwrap_or_else(|| panic!("{flag} {value} was accepted"));
            assert!(err.to_string().contains(flag), "{flag} {value}: {err}");
        }
    }

    /// The TOML keys are the flags' names, so a learner's config file and a clusterer's
    /// command line say the same thing the same way.
    #[test]
    fn the_settings_serialise_under_their_flag_names_and_read_back() {
        let cli = Cli::try_parse_from(["x", "--ratio", "1:1:2", "--cluster-every", "500", "--standardize", "false"]).unwrap();
        let table = toml::Table::try_from(&cli.cluster).unwrap();
        assert_eq!(table.get("ratio").and_then(|v| v.as_str()), Some("112"));
        assert_eq!(table.get("cluster_every").and_then(|v| v.as_integer()), Some(500));
        assert_eq!(table.get("standardize").and_then(|v| v.as_bool()), Some(false));
        assert!(table.contains_key("cluster_size") && table.contains_key("cluster_count") && !table.contains_key("kmeans_iters"));
        let back: ClusterConfig = table.try_into().unwrap();
        assert_eq!(back, cli.cluster);
    }

    struct VecPool(Vec<(Vec<f32>, f32)>);
    impl Pool for VecPool {
        fn len(&self) -> usize {
            self.0.len()
        }
        fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
            out.extend_from_slice(&self.0[i].0);
            self.0[i].1
        }
    }

    #[test]
    fn draws_each_source_in_proportion_and_values_clusters_by_mean_eta() {
        // Replay near (0, 0) with reward 0 (oldest) rising to reward 1 (newest); experts near
        // (5, 5) with reward 10. The expert cluster must be the top one.
        let replay = VecPool((0..1000).map(|i| (vec![(i % 7) as f32 * 0.01, 0.0], i as f32 / 1000.0)).collect());
        let expert = VecPool((0..100).map(|i| (vec![5.0 + (i % 3) as f32 * 0.01, 5.0], 10.0)).collect());
        let cfg = ClusterConfig {
            size: 400,
            on_policy_degree: 100,
            count: ClusterCount::LargestGap { min: 2, max: 8 },
            ..ClusterConfig::default()
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
        let m = draw(&cfg, 2, &replay, Some(&expert), &mut rng).unwrap();
        let count = |s| m.sources.iter().filter(|&&x| x == s).count();
        assert_eq!((count(Source::OnPolicy), count(Source::OffPolicy), count(Source::Expert)), (100, 100, 200));
        // On-policy members come from the newest 100 transitions (rewards ≥ 0.9).
        assert!(m.rewards[..100].iter().all(|&r| r >= 0.9));
        let (model, stats) = build(&cfg, &m, &m.rewards, 1, 1, 0, &mut rng).unwrap();
        model.validate().unwrap();
        assert!(stats.n_clusters >= 2);
        assert_eq!(model.value(&[5.0, 5.0]), 10.0);
        assert!(model.value(&[0.0, 0.0]) < 1.0);
        assert!(stats.expert_fraction_top5 > 0.0);
        let no_expert = draw(&cfg, 2, &replay, None, &mut rng).err();
        assert!(matches!(no_expert, Some(BuildError::EmptyPool { pool: Source::Expert, .. })));
        assert!(matches!(build(&cfg, &m, &m.rewards[1..], 1, 1, 0, &mut rng), Err(BuildError::EtaLength { .. })));
    }

    /// Rewards that depend on the action only, over states that vary a lot: the case where the
    /// paper's centroid values cannot tell candidates at one state apart.
    #[test]
    fn weighting_and_neighbour_values_separate_candidates_at_one_state() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let replay = VecPool(
            (0..2000)
                .map(|_| {
                    let mut row: Vec<f32> = (0..6).map(|_| rng.random_range(-3.0f32..3.0)).collect();
                    let a = rng.random_range(-1.0f32..1.0);
                    row.push(a);
                    (row, a)
                })
                .collect(),
        );
        let base = ClusterConfig {
            size: 1000,
            ratio: "110".parse().unwrap(),
            on_policy_degree: 2000,
            count: ClusterCount::Fixed { n: 8 },
            ..ClusterConfig::default()
        };
        let m = draw(&base, 7, &replay, None, &mut rng).unwrap();
        let obs = [0.5f32, -0.5, 1.0, 0.0, -1.0, 2.0];
        let cands: Vec<f32> = (0..30).map(|i| -0.95 + i as f32 * 1.9 / 29.0).collect();
        let spread = |cfg: &ClusterConfig, rng: &mut rand_pcg::Pcg64| {
            let (model, _) = build(cfg, &m, &m.rewards, 6, 1, 0, rng).unwrap();
            model.validate().unwrap();
            let (clusters, values) = model.candidate_values(&obs, &cands);
            let distinct = clusters.iter().collect::<std::collections::HashSet<_>>().len();
            (distinct, values[29] - values[0])
        };
        let weighted = ClusterConfig { action_weight: Some("0.9".parse().unwrap()), ..base.clone() };
        let (distinct, gain) = spread(&weighted, &mut rng);
        assert!(distinct >= 2 && gain > 0.5, "weighted clusters split the candidates: {distinct} clusters, gain {gain}");
        let knn = ClusterConfig { valuation: Valuation::Knn(16), ..weighted };
        let (_, gain) = spread(&knn, &mut rng);
        assert!(gain > 1.2, "neighbour values follow the action's reward: {gain}");
    }

    /// The expert always acts +0.8; the agent acts anywhere. Closeness to the expert must rank
    /// a candidate near +0.8 above one near −0.8 at the same state.
    #[test]
    fn expert_distance_prefers_what_the_expert_did() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let state = |rng: &mut rand_pcg::Pcg64| -> Vec<f32> { (0..4).map(|_| rng.random_range(-2.0f32..2.0)).collect() };
        let replay = VecPool(
            (0..500)
                .map(|_| {
                    let mut r = state(&mut rng);
                    r.push(rng.random_range(-1.0f32..1.0));
                    (r, 0.0)
                })
                .collect(),
        );
        let expert = VecPool(
            (0..500)
                .map(|_| {
                    let mut r = state(&mut rng);
                    r.push(0.8);
                    (r, 1.0)
                })
                .collect(),
        );
        let cfg = ClusterConfig {
            size: 400,
            on_policy_degree: 500,
            count: ClusterCount::Fixed { n: 4 },
            action_weight: Some("0.5".parse().unwrap()),
            valuation: Valuation::ExpertKnn(8),
            ..ClusterConfig::default()
        };
        let m = draw(&cfg, 5, &replay, Some(&expert), &mut rng).unwrap();
        let (model, _) = build(&cfg, &m, &m.rewards, 4, 1, 0, &mut rng).unwrap();
        model.validate().unwrap();
        assert!(model.eta_std > 0.0);
        let (_, v) = model.candidate_values(&[0.3, -0.2, 1.0, 0.5], &[0.8, 0.0, -0.8]);
        assert!(v[0] > v[1] && v[1] > v[2], "{v:?}");
        // The expert members travel as proposals: raw actions (0.8 however the scaler moved them).
        let p = model.proposals.as_ref().expect("an expert part gives proposals");
        let n_expert = m.sources.iter().filter(|s| **s == Source::Expert).count();
        assert_eq!((p.actions.len(), p.states.len()), (n_expert, 4 * n_expert));
        assert_eq!(model.propose(&[0.3, -0.2, 1.0, 0.5], 3), vec![0.8; 3]);
        let no_expert = ClusterConfig { ratio: "110".parse().unwrap(), ..cfg };
        let m = draw(&no_expert, 5, &replay, None, &mut rng).unwrap();
        assert!(matches!(build(&no_expert, &m, &m.rewards, 4, 1, 0, &mut rng), Err(BuildError::EmptyPool { .. })));
        let cluster_values = ClusterConfig { valuation: Valuation::Cluster, ..no_expert };
        let (model, _) = build(&cluster_values, &m, &m.rewards, 4, 1, 0, &mut rng).unwrap();
        assert!(model.proposals.is_none(), "no expert part, nothing to propose");
    }
}
