//! Training configuration: a preset, then a TOML file, then command-line flags, each overriding
//! the one before. The effective result is written next to the run's results.

use std::path::Path;

use actor::select::Exploration;
use anyhow::{Context, bail};
use clusterer::linkage::{ClusterCount, Linkage};
use clusterer::ratio::Ratio;
use clusterer::valuation::{ActionWeight, Valuation};
use proto::nets::LogStdMode;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// CleanRL's `sac_continuous_action.py`: the strong default.
    Cleanrl,
    /// The Selective Sampling authors' code: 512-512, fixed α 0.2, 2 updates every 4 steps.
    Paper,
}

/// Every hyperparameter of a synchronous SAC run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub env: String,
    pub preset: Preset,
    /// Total environment steps.
    pub steps: u64,
    pub seed: u64,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub buffer_size: usize,
    /// Uniform random actions, and no updates, before this many env steps.
    pub learning_starts: u64,
    pub policy_lr: f64,
    pub q_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    /// Env steps between update rounds.
    pub update_every: u64,
    /// Critic updates per round.
    pub critic_updates: u32,
    /// A policy round follows every this many critic updates ("policy delay").
    pub policy_every: u32,
    /// Policy updates in one policy round.
    pub policy_updates: u32,
    /// Target networks move every this many critic updates.
    pub target_every: u32,
    /// Auto-tune α towards entropy −|A| (then `alpha` is its starting value).
    pub autotune: bool,
    pub alpha: f64,
    pub log_std: LogStdMode,
    /// Env steps between evaluations (0: only at the end).
    pub eval_every: u64,
    pub eval_episodes: u32,
    /// Env steps between checkpoints (0: only at the end and on a signal).
    pub checkpoint_every: u64,
    /// Env steps between training-statistics rows (losses, α, entropy).
    pub log_every: u64,
    /// CPU threads for tensor maths (0: candle's default, all cores).
    pub threads: usize,
    /// Training envs stepped in lockstep by the synchronous loop, each one policy sample a
    /// step (env `i` first reset with seed `seed + i`); every transition counts as an env step.
    #[serde(default = "defaults::one")]
    pub envs: usize,

    // Selective sampling (SPEC §2). Defaults keep configs written before these existed valid.
    /// How actions are chosen after learning starts.
    #[serde(default)]
    pub exploration: Exploration,
    /// Candidate actions drawn per step (m).
    #[serde(default = "defaults::candidates")]
    pub candidates: usize,
    /// K-means groups over the candidates (k_a).
    #[serde(default = "defaults::groups")]
    pub groups: usize,
    /// Softmax temperature τ over standardised group values.
    #[serde(default = "defaults::temperature")]
    pub temperature: f32,
    /// When every candidate falls into one cluster: a uniform group (the formula) or the policy's own sample.
    #[serde(default)]
    pub uninformed: actor::select::Uninformed,
    /// Expert actions added to the candidates each step: those of the clustering buffer's
    /// expert members nearest the state (IBRL's proposals, with a k-NN behaviour clone).
    #[serde(default)]
    pub proposals: usize,
    /// Env steps between cluster rebuilds.
    #[serde(default = "defaults::cluster_every")]
    pub cluster_every: u64,
    /// Members of the clustering buffer.
    #[serde(default = "defaults::cluster_size")]
    pub cluster_size: usize,
    /// on:off:expert mix, e.g. "112", "211", "110".
    #[serde(default = "defaults::ratio")]
    pub ratio: Ratio,
    /// The on-policy part comes from this many latest transitions.
    #[serde(default = "defaults::on_policy_degree")]
    pub on_policy_degree: usize,
    #[serde(default = "defaults::linkage")]
    pub linkage: Linkage,
    /// `largest-gap:MIN:MAX`, `threshold:HEIGHT` or `fixed:N`.
    #[serde(default)]
    pub cluster_count: ClusterCount,
    /// Z-score the buffer before clustering.
    #[serde(default = "defaults::yes")]
    pub standardize: bool,
    /// The assessment value η a cluster is valued by.
    #[serde(default)]
    pub eta: Eta,
    /// The action block's share of the clustering distance, in (0, 1); unset: its natural share
    /// after z-scoring (act_dim / dim), where candidates at one state mostly share a cluster.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_weight: Option<ActionWeight>,
    /// A candidate's value: its cluster's mean η (`cluster`, the paper), the mean η of its K
    /// nearest buffer members (`knn:K`), or minus its mean distance to the K nearest expert
    /// members (`expert-knn:K`).
    #[serde(default)]
    pub valuation: Valuation,
    /// Expert demonstrations (a Minari folder or a D4RL/Minari HDF5 file): the expert part of
    /// the clustering buffer, and with `sacfd` also part of the replay.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert_dataset: Option<std::path::PathBuf>,
    /// SACfD: put every expert transition into the replay buffer before training.
    #[serde(default)]
    pub sacfd: bool,
    /// RLPD-style symmetric sampling: this fraction of every minibatch comes from the expert
    /// data, the rest from the replay (RLPD uses 0.5); 0 disables it.
    #[serde(default)]
    pub expert_mix: f64,
    /// IBRL's bootstrap proposal: the critic's target also values the nearest expert member's
    /// action at the next state and takes the better (needs `proposals`, vector observations).
    #[serde(default)]
    pub bootstrap_proposals: bool,
    /// The env's options (`--env-config KEY=VALUE`; a `[env_config]` table here), e.g. the SVL
    /// Simulator's `url`.
    #[serde(default, skip_serializing_if = "actor::env::EnvConfig::is_empty")]
    pub env_config: actor::env::EnvConfig,

    // Picture observations (an env whose observation is a camera image): the image encoder in
    // front of the networks, SAC-AE / DrQ's architecture by default.
    /// Filters of every convolution.
    #[serde(default = "defaults::encoder_filters")]
    pub encoder_filters: usize,
    /// 3×3 convolutions, the first with stride 2.
    #[serde(default = "defaults::encoder_layers")]
    pub encoder_layers: usize,
    /// Features the encoder hands to the policy and critic layers.
    #[serde(default = "defaults::encoder_features")]
    pub encoder_features: usize,
    /// Polyak factor of the critics' target encoder.
    #[serde(default = "defaults::encoder_tau")]
    pub encoder_tau: f64,
    /// DrQ's random shift of every training image, in pixels (0: no augmentation).
    #[serde(default = "defaults::shift")]
    pub shift: usize,
}

/// η(x) for a clustering-buffer member.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Eta {
    /// The immediate reward (the authors' code).
    #[default]
    Reward,
    /// min(Q1, Q2)(s, a) from the current critics.
    Q,
    /// min of the target critics.
    TargetQ,
    /// min(Q1, Q2)(s, a) less its mean over policy samples at s: how much better than the
    /// policy's own choice the action was, with the value of the state taken out.
    Advantage,
    /// 1 for expert members, 0 for the rest: a value is then the expert share of a cluster or
    /// neighbourhood, a non-parametric discriminator (the indicator reward of SQIL, Reddy et al. 2019).
    Expert,
}

/// Each default is the one the actor's and the clusterer's own types define.
mod defaults {
    use super::*;
    use actor::select::SelectConfig;
    use clusterer::build::ClusterConfig;
    pub fn one() -> usize {
        1
    }
    pub fn candidates() -> usize {
        SelectConfig::default().candidates
    }
    pub fn groups() -> usize {
        SelectConfig::default().groups
    }
    pub fn temperature() -> f32 {
        SelectConfig::default().temperature
    }
    pub fn cluster_every() -> u64 {
        clusterer::build::DEFAULT_CLUSTER_EVERY
    }
    pub fn cluster_size() -> usize {
        ClusterConfig::default().size
    }
    pub fn ratio() -> Ratio {
        ClusterConfig::default().ratio
    }
    pub fn on_policy_degree() -> usize {
        ClusterConfig::default().on_policy_degree
    }
    pub fn encoder_filters() -> usize {
        32
    }
    pub fn encoder_layers() -> usize {
        4
    }
    pub fn encoder_features() -> usize {
        50
    }
    pub fn encoder_tau() -> f64 {
        0.05
    }
    pub fn shift() -> usize {
        4
    }
    pub fn linkage() -> Linkage {
        ClusterConfig::default().linkage
    }
    pub fn yes() -> bool {
        true
    }
}

impl TrainConfig {
    pub fn cluster_config(&self) -> anyhow::Result<clusterer::build::ClusterConfig> {
        Ok(clusterer::build::ClusterConfig {
            size: self.cluster_size,
            ratio: self.ratio,
            on_policy_degree: self.on_policy_degree,
            linkage: self.linkage,
            count: self.cluster_count,
            standardize: self.standardize,
            kmeans_iters: 100,
            action_weight: self.action_weight,
            valuation: self.valuation,
        })
    }

    /// The image encoder for an env whose observation is `picture`.
    pub fn encoder_spec(&self, picture: actor::env::Picture) -> proto::nets::EncoderSpec {
        proto::nets::EncoderSpec {
            channels: picture.channels,
            height: picture.height,
            width: picture.width,
            filters: self.encoder_filters,
            layers: self.encoder_layers,
            features: self.encoder_features,
        }
    }

    pub fn sac_hyper(&self) -> crate::sac::SacHyper {
        crate::sac::SacHyper {
            gamma: self.gamma,
            tau: self.tau,
            policy_lr: self.policy_lr,
            q_lr: self.q_lr,
            alpha: (!self.autotune).then_some(self.alpha),
            alpha_init: self.alpha,
            encoder_tau: self.encoder_tau,
            shift: self.shift,
        }
    }

    /// Whether the run rebuilds a cluster model: for the selection, or for the expert members
    /// the critic's target bootstraps from.
    pub fn needs_model(&self) -> bool {
        self.exploration != Exploration::Sac && (self.select_config().needs_model() || self.bootstrap_proposals)
    }

    pub fn select_config(&self) -> actor::select::SelectConfig {
        actor::select::SelectConfig {
            mode: self.exploration,
            candidates: self.candidates,
            groups: self.groups,
            temperature: self.temperature,
            uninformed: self.uninformed,
            proposals: self.proposals,
        }
    }
}

impl TrainConfig {
    pub fn preset(preset: Preset, env: &str) -> Self {
        let cleanrl = TrainConfig {
            env: env.to_string(),
            preset,
            steps: 1_000_000,
            seed: 1,
            hidden: vec![256, 256],
            batch_size: 256,
            buffer_size: 1_000_000,
            learning_starts: 5_000,
            policy_lr: 3e-4,
            q_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            update_every: 1,
            critic_updates: 1,
            policy_every: 2,
            policy_updates: 2,
            target_every: 1,
            autotune: true,
            alpha: 1.0,
            log_std: LogStdMode::TanhRescale,
            eval_every: 5_000,
            eval_episodes: 5,
            checkpoint_every: 50_000,
            log_every: 1_000,
            threads: 0,
            envs: 1,
            exploration: Exploration::Sac,
            candidates: defaults::candidates(),
            groups: defaults::groups(),
            temperature: defaults::temperature(),
            uninformed: actor::select::Uninformed::Uniform,
            proposals: 0,
            cluster_every: defaults::cluster_every(),
            cluster_size: defaults::cluster_size(),
            ratio: defaults::ratio(),
            on_policy_degree: defaults::on_policy_degree(),
            linkage: defaults::linkage(),
            cluster_count: ClusterCount::default(),
            standardize: true,
            eta: Eta::Reward,
            action_weight: None,
            valuation: Valuation::Cluster,
            expert_dataset: None,
            sacfd: false,
            expert_mix: 0.0,
            bootstrap_proposals: false,
            env_config: Default::default(),
            encoder_filters: defaults::encoder_filters(),
            encoder_layers: defaults::encoder_layers(),
            encoder_features: defaults::encoder_features(),
            encoder_tau: defaults::encoder_tau(),
            shift: defaults::shift(),
        };
        match preset {
            Preset::Cleanrl => cleanrl,
            // The paper says 50 000 random steps; the authors' code uses 5 000, which this keeps.
            Preset::Paper => TrainConfig {
                hidden: vec![512, 512],
                batch_size: 512,
                policy_lr: 3e-4,
                q_lr: 3e-4,
                update_every: 4,
                critic_updates: 2,
                policy_every: 2,
                policy_updates: 1,
                autotune: false,
                alpha: 0.2,
                ..cleanrl
            },
        }
    }

    /// Preset, overridden by the file (if any), overridden by `flags` (a table of set flags).
    pub fn resolve(preset: Preset, env: &str, file: Option<&Path>, flags: toml::Table) -> anyhow::Result<Self> {
        let base = toml::Table::try_from(Self::preset(preset, env)).context("serialising the preset")?;
        let mut merged = base;
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
            let table: toml::Table =
                toml::from_str(&text).with_context(|| format!("config {} is not valid TOML", path.display()))?;
            if let Some(p) = table.get("preset").and_then(|v| v.as_str()) {
                let p = Preset::deserialize(toml::Value::String(p.to_string()))
                    .with_context(|| format!("config {}: unknown preset '{p}'", path.display()))?;
                if flags.get("preset").is_none() {
                    merged = toml::Table::try_from(Self::preset(p, env))?;
                }
            }
            merged.extend(table);
        }
        let mut flags = flags;
        // `--env-config` keys override the file's one by one, not the whole table.
        if let (Some(toml::Value::Table(from_flags)), Some(toml::Value::Table(from_file))) =
            (flags.get_mut("env_config"), merged.get("env_config"))
        {
            let mut both = from_file.clone();
            both.extend(std::mem::take(from_flags));
            *from_flags = both;
        }
        merged.extend(flags);
        let config: TrainConfig = merged.try_into().map_err(|e: toml::de::Error| {
            let source = file.map_or("flags".to_string(), |p| p.display().to_string());
            anyhow::anyhow!("invalid configuration ({source}): {}", e.message())
        })?;
        config.validate()?;
        Ok(config)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = [
            ("batch_size", self.batch_size as u64),
            ("buffer_size", self.buffer_size as u64),
            ("update_every", self.update_every),
            ("critic_updates", self.critic_updates as u64),
            ("policy_every", self.policy_every as u64),
            ("target_every", self.target_every as u64),
            ("eval_episodes", self.eval_episodes as u64),
            ("log_every", self.log_every),
            ("encoder_filters", self.encoder_filters as u64),
            ("encoder_layers", self.encoder_layers as u64),
            ("encoder_features", self.encoder_features as u64),
        ];
        for (name, v) in positive {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            bail!("hidden must list at least one non-zero layer width, got {:?}", self.hidden);
        }
        for (name, v, lo, hi) in [
            ("gamma", self.gamma, 0.0, 1.0),
            ("tau", self.tau, 0.0, 1.0),
            ("encoder_tau", self.encoder_tau, 0.0, 1.0),
            ("policy_lr", self.policy_lr, 0.0, 1.0),
            ("q_lr", self.q_lr, 0.0, 1.0),
        ] {
            if !(v > lo && v <= hi) {
                bail!("{name} must be in ({lo}, {hi}], got {v}");
            }
        }
        if !(self.alpha > 0.0 && self.alpha.is_finite()) {
            bail!("alpha must be positive and finite, got {}", self.alpha);
        }
        actor::env::check(&self.env, &self.env_config)?;
        if self.envs == 0 {
            bail!("envs must be at least 1");
        }
        // A lockstep step is `envs` transitions: a run that ended inside one would have stepped
        // envs whose transitions it never stored, and a longer resume would miss them.
        if self.steps % self.envs as u64 != 0 {
            bail!("steps = {} is not a multiple of envs = {}", self.steps, self.envs);
        }
        self.cluster_config()?;
        if self.exploration != Exploration::Sac {
            for (name, v) in [("candidates", self.candidates), ("groups", self.groups), ("cluster_size", self.cluster_size)] {
                if v == 0 {
                    bail!("{name} must be at least 1");
                }
            }
            if self.cluster_every == 0 {
                bail!("cluster_every must be at least 1");
            }
            if !(self.temperature > 0.0 && self.temperature.is_finite()) {
                bail!("temperature must be positive, got {}", self.temperature);
            }
            if self.exploration.uses_clusters() && self.eta == Eta::Expert && self.ratio.expert == 0 {
                bail!("eta = expert values members by being expert data, but ratio {} has no expert part", self.ratio);
            }
            if self.needs_model() {
                self.cluster_config()?.check(self.expert_dataset.is_some())?;
            }
            if (self.proposals > 0 || self.bootstrap_proposals) && self.ratio.expert == 0 {
                bail!("proposals come from the clustering buffer's expert members, but ratio {} has none", self.ratio);
            }
        } else if self.proposals > 0 {
            bail!("proposals are candidates for a guided exploration to choose among; plain SAC (exploration = sac) has none");
        }
        if self.sacfd && self.expert_dataset.is_none() {
            bail!("sacfd needs --expert-dataset");
        }
        if !(0.0..1.0).contains(&self.expert_mix) {
            bail!("expert_mix must be in [0, 1), got {}", self.expert_mix);
        }
        if self.bootstrap_proposals && self.exploration == Exploration::Sac {
            bail!(
                "bootstrap_proposals needs the cluster model's expert members: use a guided exploration \
                 (exploration = \"argmax-q\" with candidates = 1 and proposals = 0 acts as SAC does)"
            );
        }
        if self.expert_mix > 0.0 && self.expert_dataset.is_none() {
            bail!("expert_mix needs --expert-dataset");
        }
        Ok(())
    }

    pub fn to_toml(&self) -> anyhow::Result<String> {
        Ok(toml::to_string(self)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_then_flags_override_the_preset() {
        let dir = std::env::temp_dir().join(format!("cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        std::fs::write(&path, "preset = \"paper\"\nbatch_size = 64\ngamma = 0.98\n").unwrap();
        let mut flags = toml::Table::new();
        flags.insert("gamma".into(), toml::Value::Float(0.95));
        let c = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", Some(&path), flags).unwrap();
        assert_eq!(c.hidden, vec![512, 512], "the file's preset applies");
        assert_eq!(c.batch_size, 64);
        assert_eq!(c.gamma, 0.95, "flags win over the file");
        // The written config reads back to the same thing.
        let back: TrainConfig = toml::from_str(&c.to_toml().unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_values_name_the_field() {
        let dir = std::env::temp_dir().join(format!("cfg2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        std::fs::write(&path, "batch_sise = 64\n").unwrap();
        let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", Some(&path), toml::Table::new()).unwrap_err();
        assert!(format!("{err:#}").contains("batch_sise"), "{err:#}");
        let mut flags = toml::Table::new();
        flags.insert("gamma".into(), toml::Value::Float(1.5));
        let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", None, flags).unwrap_err();
        assert!(err.to_string().contains("gamma"), "{err}");
        let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v0", None, toml::Table::new()).unwrap_err();
        assert!(err.to_string().contains("pendulum-v1"), "lists valid names: {err}");
        // Typed where it is read, not at the first rebuild.
        std::fs::write(&path, "cluster_count = \"largest-gap:9:3\"\n").unwrap();
        let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", Some(&path), toml::Table::new()).unwrap_err();
        assert!(format!("{err:#}").contains("largest-gap:9:3"), "{err:#}");
        // Expert proposals need something to choose among them and an expert part to come from.
        for (text, says) in [
            ("proposals = 2\n", "plain SAC"),
            ("proposals = 2\nexploration = \"softmax\"\nratio = \"110\"\n", "ratio 110 has none"),
        ] {
            std::fs::write(&path, text).unwrap();
            let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", Some(&path), toml::Table::new()).unwrap_err();
            assert!(format!("{err:#}").contains(says), "{text}: {err:#}");
        }
        std::fs::write(&path, "cluster_count = \"fixed:12\"\n").unwrap();
        let cfg = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", Some(&path), toml::Table::new()).unwrap();
        assert_eq!(cfg.cluster_count, ClusterCount::Fixed { n: 12 });
        assert!(cfg.to_toml().unwrap().contains("cluster_count = \"fixed:12\""), "saved in its flag form");
    }
}
