//! Training configuration: a preset, then a TOML file, then command-line flags, each overriding
//! the one before. The effective result is written next to the run's results.

use std::path::Path;

use actor::select::{Exploration, SelectConfig};
use anyhow::{Context, bail};
use clusterer::build::ClusterConfig;
use proto::nets::LogStdMode;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// CleanRL's `sac_continuous_action.py`: the strong default.
    #[default]
    Cleanrl,
    /// The Selective Sampling authors' code: 512-512, fixed α 0.2, 2 updates every 4 steps.
    Paper,
    /// CrossQ (Bhatt et al. 2024, as in sbx and sb3-contrib): batch-renormalised 2048-2048
    /// critics without targets, learning rates 1e-3, Adam β1 0.5, a policy step every 3.
    Crossq,
}

/// Every hyperparameter of a SAC run, in one home each: a field is a `learner` flag (its name
/// with dashes), a TOML key (its name) and, in `default_value_t`, its default (the cleanrl
/// preset). The paper preset is a value of it ([`TrainConfig::preset`]); the checks are in
/// [`TrainConfig::validate`]. The actor's and clusterer's settings are flattened in from the
/// types that own them, [`SelectConfig`] and [`ClusterConfig`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default)]
pub struct TrainConfig {
    /// Set by `--env` (a flag of the command, since it has no default).
    #[arg(skip)]
    pub env: String,
    #[arg(skip)]
    pub preset: Preset,
    /// Total environment steps.
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// A budget in time: the run ends, evaluated and checkpointed as at its last step, once its
    /// wall clock (summed over resumes) passes this many seconds (0: none). Protocols that cap
    /// what a run may cost (issue 30: 2 hours on one core) set it.
    #[arg(long, default_value_t = 0)]
    pub wall_limit: u64,
    /// Seed of every random stream of the run, at most 2⁶³ − 1: a run's config.toml holds it,
    /// and TOML integers are signed 64-bit.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(..=i64::MAX as u64))]
    pub seed: u64,
    /// Hidden layer widths, e.g. 256,256.
    #[arg(long, value_delimiter = ',', default_values_t = [256, 256])]
    pub hidden: Vec<usize>,
    /// Minibatch size.
    #[arg(long, default_value_t = 256)]
    pub batch_size: usize,
    /// Replay buffer capacity (transitions).
    #[arg(long, default_value_t = 1_000_000)]
    pub buffer_size: usize,
    /// Uniform random actions, and no updates, before this many env steps.
    #[arg(long, default_value_t = 5_000)]
    pub learning_starts: u64,
    /// Policy Adam learning rate.
    #[arg(long, default_value_t = 3e-4)]
    pub policy_lr: f64,
    /// Critic (and α) Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub q_lr: f64,
    /// Discount.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// Polyak factor of the target critics.
    #[arg(long, default_value_t = 0.005)]
    pub tau: f64,
    /// Env steps between update rounds.
    #[arg(long, default_value_t = 1)]
    pub update_every: u64,
    /// Critic updates per round.
    #[arg(long, default_value_t = 1)]
    pub critic_updates: u32,
    /// A policy round follows every this many critic updates ("policy delay").
    #[arg(long, default_value_t = 2)]
    pub policy_every: u32,
    /// Policy updates in one policy round.
    #[arg(long, default_value_t = 2)]
    pub policy_updates: u32,
    /// Target networks move every this many critic updates.
    #[arg(long, default_value_t = 1)]
    pub target_every: u32,
    /// Update-to-data multiplier: each update round runs this many times, each on its own
    /// minibatch, the policy and target schedules counting its critic updates (so UTD is
    /// `utd × critic_updates / update_every`).
    #[arg(long, default_value_t = 1)]
    pub utd: u32,
    /// Q networks: 2 is SAC's twin; more is an ensemble (REDQ, RLPD) whose Bellman target takes
    /// the minimum of 2 drawn at random for each update, and whose mean the policy maximises.
    #[arg(long, default_value_t = 2)]
    pub critics: usize,
    /// Layer norm between every hidden layer of the critics and its ReLU (RLPD, SimbaV2;
    /// true/false).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub critic_norm: bool,
    /// CrossQ's critic (true/false): batch renormalisation in front of every critic layer, no
    /// target networks, and one pass of (s, a) and (s′, π(s′)) together whose batch
    /// statistics both halves share; the policy step reads the critics by their running
    /// statistics.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub crossq: bool,
    /// The critics' hidden widths when they differ from the policy's (`hidden`); empty: the same.
    #[arg(long, value_delimiter = ',', num_args = 0..)]
    pub critic_hidden: Vec<usize>,
    /// CrossQ: critic updates of plain batch normalisation before renormalisation's r and d
    /// correct the batch statistics towards the running ones (CrossQ's 100 000).
    #[arg(long, default_value_t = 100_000)]
    pub renorm_warmup: u64,
    /// Adam's β1 of every optimiser (PyTorch's 0.9; CrossQ's 0.5).
    #[arg(long, default_value_t = 0.9)]
    pub adam_beta1: f64,
    /// Auto-tune α towards entropy −|A| (then `alpha` is its starting value; true/false).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub autotune: bool,
    /// Fixed α, or its start when auto-tuned.
    #[arg(long, default_value_t = 1.0)]
    pub alpha: f64,
    /// How the policy log-std is bounded.
    #[arg(long, value_enum, default_value_t = LogStdMode::TanhRescale)]
    pub log_std: LogStdMode,
    /// Env steps between evaluations (0: only at the end).
    #[arg(long, default_value_t = 5_000)]
    pub eval_every: u64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: u32,
    /// Env steps between checkpoints (0: only at the end and on a signal).
    #[arg(long, default_value_t = 50_000)]
    pub checkpoint_every: u64,
    /// Env steps between training-statistics rows (losses, α, entropy) of train.csv.
    #[arg(long, default_value_t = 1_000)]
    pub log_every: u64,
    /// CPU threads of the kernels' rayon pool (0: rayon's default, one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Training envs stepped in lockstep by the synchronous loop, each one policy sample a
    /// step (env `i` first reset with seed `seed + i`); every transition counts as an env step.
    #[arg(long, default_value_t = 1)]
    pub envs: usize,

    // Selective sampling (SPEC §2).
    /// How actions are chosen after learning starts (the actors' settings in a distributed run).
    #[command(flatten)]
    #[serde(flatten)]
    pub select: SelectConfig,
    /// The clustering buffer and its rebuilds (the clusterer's settings in a distributed run).
    #[command(flatten)]
    #[serde(flatten)]
    pub cluster: ClusterConfig,
    /// Assessment value of buffer members: reward, q, target-q, advantage (Q less its mean over
    /// policy samples at the state) or expert (1 for expert members, 0 otherwise).
    #[arg(long, value_enum, default_value_t = Eta::Reward)]
    pub eta: Eta,
    /// Expert demonstrations (a Minari folder or a D4RL/Minari HDF5 file): the expert part of
    /// the clustering buffer, and with `sacfd` also part of the replay.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expert_dataset: Option<std::path::PathBuf>,
    /// SACfD: put every expert transition into the replay buffer before training (true/false).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub sacfd: bool,
    /// RLPD-style symmetric sampling: this fraction of every minibatch comes from the expert
    /// data, the rest from the replay (RLPD uses 0.5); 0 disables it.
    #[arg(long, default_value_t = 0.0)]
    pub expert_mix: f64,
    /// IBRL's bootstrap proposal: the critic's target also values the nearest expert member's
    /// action at the next state and takes the better (needs `proposals`, vector observations;
    /// true/false).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub bootstrap_proposals: bool,
    /// The env's options (`--env-config KEY=VALUE`, a flag of the command; a `[env_config]`
    /// table here), e.g. the SVL Simulator's `url`.
    #[arg(skip)]
    #[serde(skip_serializing_if = "actor::env::EnvConfig::is_empty")]
    pub env_config: actor::env::EnvConfig,

    // Picture observations (an env whose observation is a camera image): the image encoder in
    // front of the networks, SAC-AE / DrQ's architecture by default.
    /// Picture observations: filters of every convolution of the image encoder.
    #[arg(long, default_value_t = 32)]
    pub encoder_filters: usize,
    /// Picture observations: the encoder's 3×3 convolutions.
    #[arg(long, default_value_t = 4)]
    pub encoder_layers: usize,
    /// Picture observations: the first this many convolutions have stride 2 (DrQ: 1; 2 is a
    /// lighter encoder: at 64×64 a quarter of the convolutions' work, a third with 3 stacked
    /// frames).
    #[arg(long, default_value_t = 1)]
    pub encoder_strided: usize,
    /// Picture observations: the features the encoder hands to the policy and critics.
    #[arg(long, default_value_t = 50)]
    pub encoder_features: usize,
    /// Picture observations: Polyak factor of the critics' target encoder.
    #[arg(long, default_value_t = 0.05)]
    pub encoder_tau: f64,
    /// Picture observations: DrQ's random shift of every training image, in pixels (0: none).
    #[arg(long, default_value_t = 4)]
    pub shift: usize,
}

impl Default for TrainConfig {
    /// The cleanrl preset, env unset.
    fn default() -> Self {
        proto::settings::defaults()
    }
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

/// Where a setting that the learner of a distributed run does not use belongs instead, or
/// `None` for one it uses: the actors take [`SelectConfig`]'s, the clusterer
/// [`ClusterConfig`]'s (each type's flags are the list). `eta` has no home there: the
/// clusterer values members by reward, and valuing them by the critic needs one process.
pub fn elsewhere_when_distributed(key: &str) -> Option<&'static str> {
    fn has<T: clap::Args>(key: &str) -> bool {
        T::augment_args(clap::Command::new("keys")).get_arguments().any(|a| a.get_id() == key)
    }
    if has::<SelectConfig>(key) {
        Some("the actors (actor --KEY)")
    } else if has::<ClusterConfig>(key) {
        Some("the clusterer (clusterer --KEY)")
    } else if key == "eta" {
        Some(
            "no process of a distributed run: its clusterer values members by reward (eta = reward); other values need `learner train`",
        )
    } else {
        None
    }
}

impl TrainConfig {
    /// Every network's shape for `env` (an env whose observation is `picture` gets the image
    /// encoder).
    pub fn net_spec(&self, env: &proto::EnvSpec, picture: Option<actor::env::Picture>) -> proto::nets::NetSpec {
        let mut spec = proto::nets::NetSpec::for_env(env, self.hidden.clone(), self.log_std);
        spec.encoder = picture.map(|p| self.encoder_spec(p));
        spec.critic = proto::nets::CriticSpec {
            count: self.critics,
            norm: self.critic_norm,
            renorm: self.crossq,
            hidden: self.critic_hidden.clone(),
        };
        spec
    }

    /// The image encoder for an env whose observation is `picture`.
    pub fn encoder_spec(&self, picture: actor::env::Picture) -> proto::nets::EncoderSpec {
        proto::nets::EncoderSpec {
            channels: picture.channels,
            height: picture.height,
            width: picture.width,
            filters: self.encoder_filters,
            layers: self.encoder_layers,
            strided: self.encoder_strided,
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
            renorm_warmup: self.renorm_warmup,
            adam_beta1: self.adam_beta1,
        }
    }

    /// Whether the run rebuilds a cluster model: for the selection, or for the expert members
    /// the critic's target bootstraps from.
    pub fn needs_model(&self) -> bool {
        self.select.mode != Exploration::Sac && (self.select.needs_model() || self.bootstrap_proposals)
    }
}

impl TrainConfig {
    pub fn preset(preset: Preset, env: &str) -> Self {
        let cleanrl = TrainConfig { env: env.to_string(), preset, ..TrainConfig::default() };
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
            // sbx's CrossQ defaults; `policy_every` counts critic updates, one policy step each.
            Preset::Crossq => TrainConfig {
                crossq: true,
                critic_hidden: vec![2048, 2048],
                policy_lr: 1e-3,
                q_lr: 1e-3,
                adam_beta1: 0.5,
                policy_every: 3,
                policy_updates: 1,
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
            if let Some(key) = table.keys().find(|k| !Self::is_key(k)) {
                bail!(
                    "config {}: unknown setting '{key}' (the settings are `learner train --help`'s flags, with underscores)",
                    path.display()
                );
            }
            merged.extend(table);
        }
        // The grid hands its configs over as a table of its own, typed by a user too.
        if let Some(key) = flags.keys().find(|k| !Self::is_key(k)) {
            bail!("unknown setting '{key}' (the settings are `learner train --help`'s flags, with underscores)");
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
            // Display, not message(): it names the key at fault.
            let what = e.to_string().trim().replace('\n', " ");
            anyhow::anyhow!("invalid configuration ({source}): {what}")
        })?;
        config.validate()?;
        // Legitimate for measuring ingest alone (scripts/bench-distributed.sh), so not an error.
        if config.learning_starts >= config.steps {
            tracing::warn!(
                learning_starts = config.learning_starts,
                steps = config.steps,
                "learning_starts is not below steps: the run takes random actions and never updates"
            );
        }
        Ok(config)
    }

    /// Whether `key` names a setting: a flag of this struct (clap's ids are the TOML keys) or
    /// one of the fields the command's own flags set.
    fn is_key(key: &str) -> bool {
        use clap::CommandFactory;
        #[derive(clap::Parser)]
        struct Keys {
            #[command(flatten)]
            config: TrainConfig,
        }
        ["env", "preset", "env_config"].contains(&key) || Keys::command().get_arguments().any(|a| a.get_id() == key)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = [
            ("batch_size", self.batch_size as u64),
            ("buffer_size", self.buffer_size as u64),
            ("update_every", self.update_every),
            ("critic_updates", self.critic_updates as u64),
            ("policy_every", self.policy_every as u64),
            ("policy_updates", self.policy_updates as u64),
            ("target_every", self.target_every as u64),
            ("utd", self.utd as u64),
            ("eval_episodes", self.eval_episodes as u64),
            ("log_every", self.log_every),
            ("encoder_filters", self.encoder_filters as u64),
            ("encoder_layers", self.encoder_layers as u64),
            ("encoder_strided", self.encoder_strided as u64),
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
        if !(2..=64).contains(&self.critics) {
            bail!("critics must be 2 (the twin) to 64, got {}", self.critics);
        }
        if self.critic_hidden.contains(&0) {
            bail!("critic_hidden widths must be non-zero, got {:?}", self.critic_hidden);
        }
        if self.crossq && self.critic_norm {
            bail!("crossq's critics are batch-renormalised: critic_norm (layer norm) cannot be set with it");
        }
        // The networks refuse this too (`Sac::new`); here a grid's pre-flight sees it.
        if self.crossq && self.env_config.iter().any(|(k, v)| k == "observation" && v == "image") {
            bail!("crossq is built for vector observations only, not pictures (env_config observation=image)");
        }
        // Their product is the critic updates of each `update_every` steps.
        if self.critic_updates.checked_mul(self.utd).is_none() {
            bail!("critic_updates × utd ({} × {}) is beyond 2³² − 1 updates", self.critic_updates, self.utd);
        }
        if !(0.0..1.0).contains(&self.adam_beta1) {
            bail!("adam_beta1 must be in [0, 1), got {}", self.adam_beta1);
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
        // Far past any picture's side (a shift past it only repeats the edge), and far inside
        // the isize arithmetic of the shift's draws.
        if self.shift > 4096 {
            bail!("shift must be at most 4096 pixels, got {}", self.shift);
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
        self.select.check().map_err(anyhow::Error::msg)?;
        let ratio = self.cluster.ratio;
        if self.select.mode != Exploration::Sac {
            if self.select.mode.uses_clusters() && self.eta == Eta::Expert && ratio.expert == 0 {
                bail!("eta = expert values members by being expert data, but ratio {ratio} has no expert part");
            }
            if self.needs_model() {
                self.cluster.check(self.expert_dataset.is_some())?;
            }
            if (self.select.proposals > 0 || self.bootstrap_proposals) && ratio.expert == 0 {
                bail!("proposals come from the clustering buffer's expert members, but ratio {ratio} has none");
            }
        }
        if self.sacfd && self.expert_dataset.is_none() {
            bail!("sacfd needs --expert-dataset");
        }
        if !(0.0..1.0).contains(&self.expert_mix) {
            bail!("expert_mix must be in [0, 1), got {}", self.expert_mix);
        }
        if self.bootstrap_proposals && self.select.mode == Exploration::Sac {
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

    /// Refuses the settings that a distributed run's other processes take, when given as
    /// `flags` (set at all) or in `file` (set to other than the default: a saved distributed
    /// run's config.toml omits them), naming the process that takes each. Before any other
    /// check, whose advice (e.g. "pass --expert-dataset") would be for the wrong process.
    pub fn refuse_foreign(flags: &toml::Table, file: Option<&Path>) -> anyhow::Result<()> {
        for key in flags.keys() {
            if let Some(home) = elsewhere_when_distributed(key) {
                bail!(
                    "--{} is not a learner flag when training from actors: it belongs to {}",
                    key.replace('_', "-"),
                    home.replace("KEY", &key.replace('_', "-"))
                );
            }
        }
        let Some(path) = file else { return Ok(()) };
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
        let table: toml::Table = toml::from_str(&text).with_context(|| format!("config {} is not valid TOML", path.display()))?;
        // No preset moves these: the defaults are theirs.
        let base = toml::Table::try_from(Self::default())?;
        for (key, value) in &table {
            if let Some(home) = elsewhere_when_distributed(key)
                && base.get(key) != Some(value)
            {
                bail!(
                    "config {}: {key} = {value} is not a learner setting when training from actors: it belongs to {}",
                    path.display(),
                    home.replace("KEY", &key.replace('_', "-"))
                );
            }
        }
        Ok(())
    }

    /// The config.toml of a distributed run's learner: without the settings it does not use.
    pub fn to_toml_learner_only(&self) -> anyhow::Result<String> {
        let mut table = toml::Table::try_from(self)?;
        table.retain(|key, _| elsewhere_when_distributed(key).is_none());
        Ok(toml::to_string(&table)?)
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

    /// The defaults moved into the flags' attributes: these are CleanRL's and the paper's
    /// values as they were, so a run of the same seed keeps its returns.
    #[test]
    fn the_presets_hold_cleanrls_and_the_papers_values() {
        let c = TrainConfig::preset(Preset::Cleanrl, "hopper-v3");
        assert_eq!((c.env.as_str(), c.steps, c.seed, &c.hidden[..]), ("hopper-v3", 1_000_000, 1, &[256, 256][..]));
        assert_eq!((c.batch_size, c.buffer_size, c.learning_starts), (256, 1_000_000, 5_000));
        assert_eq!((c.policy_lr, c.q_lr, c.gamma, c.tau, c.alpha, c.autotune), (3e-4, 1e-3, 0.99, 0.005, 1.0, true));
        assert_eq!((c.update_every, c.critic_updates, c.policy_every, c.policy_updates, c.target_every), (1, 1, 2, 2, 1));
        assert_eq!(
            (c.eval_every, c.eval_episodes, c.checkpoint_every, c.log_every, c.threads, c.envs),
            (5_000, 5, 50_000, 1_000, 0, 1)
        );
        assert_eq!(c.log_std, LogStdMode::TanhRescale);
        assert_eq!((c.select, c.cluster.clone()), (SelectConfig::default(), ClusterConfig::default()));
        assert_eq!((c.select.candidates, c.select.groups, c.select.temperature, c.select.proposals), (30, 3, 1.0, 0));
        assert_eq!(
            (c.eta, c.sacfd, c.expert_mix, c.bootstrap_proposals, c.expert_dataset.as_ref()),
            (Eta::Reward, false, 0.0, false, None)
        );
        assert_eq!((c.encoder_filters, c.encoder_layers, c.encoder_features, c.encoder_tau, c.shift), (32, 4, 50, 0.05, 4));
        let p = TrainConfig::preset(Preset::Paper, "hopper-v3");
        assert_eq!(
            (&p.hidden[..], p.batch_size, p.q_lr, p.update_every, p.critic_updates, p.policy_updates),
            (&[512, 512][..], 512, 3e-4, 4, 2, 1)
        );
        assert_eq!((p.autotune, p.alpha, p.preset), (false, 0.2, Preset::Paper));
        // A config.toml written before the selection and buffer settings existed reads as the preset.
        let old: TrainConfig = toml::from_str("env = \"hopper-v3\"\nsteps = 1000000\n").unwrap();
        assert_eq!(old, c);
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
        let mut flags = toml::Table::new();
        flags.insert("shift".into(), toml::Value::Integer(1 << 62));
        let err = TrainConfig::resolve(Preset::Cleanrl, "pendulum-v1", None, flags).unwrap_err();
        assert!(err.to_string().contains("shift must be at most"), "{err}");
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
        assert_eq!(cfg.cluster.count, clusterer::linkage::ClusterCount::Fixed { n: 12 });
        assert!(cfg.to_toml().unwrap().contains("cluster_count = \"fixed:12\""), "saved in its flag form");
    }
}
