use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, CommandFactory, FromArgMatches, Parser, Subcommand};
use learner::config::{Preset, TrainConfig};
use learner::train::{Outcome, Trainer, stop_on_signals};

/// Trains SAC (with selective sampling) and serves policy weights to actors:
/// `learner --listen ENDPOINT --env NAME --out DIR` trains from actors, `learner train` in one
/// process.
#[derive(Parser)]
#[command(version, about, args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: TrainArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Train in one process: env stepping, updates, evaluation, checkpoints.
    Train(TrainArgs),
    /// Run a grid of envs × configs × seeds from a TOML file, two at a time, resumable, then
    /// aggregate it (summary.md, summary.csv, one PNG per env in the grid's out folder).
    Grid {
        file: PathBuf,
        /// Run only these configs of the file (comma-separated labels); the summary still
        /// covers every config that has runs.
        #[arg(long, value_delimiter = ',')]
        configs: Vec<String>,
        /// Runs at a time, instead of the file's `parallel`.
        #[arg(long)]
        parallel: Option<usize>,
    },
    /// Roll a trained policy (or a task's scripted expert) out deterministically into a Minari
    /// dataset (expert data).
    Record {
        /// A run folder (holds checkpoint/, net_spec.json, config.toml), or a dataset's policy/
        /// folder (weights.safetensors beside them).
        #[arg(long, required_unless_present = "scripted", conflicts_with = "scripted")]
        run: Option<PathBuf>,
        /// Record this env's scripted expert instead of a policy (lane-change-v0 has one).
        #[arg(long)]
        scripted: Option<String>,
        #[arg(long, default_value_t = 20)]
        episodes: u32,
        /// Episode i starts from reset(seed + i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Dataset folder to create (Minari layout: OUT/data/main_data.hdf5, metadata.json).
        #[arg(long)]
        out: PathBuf,
        /// Minari dataset id, e.g. mujoco/hopper/expert-v0.
        #[arg(long)]
        dataset_id: String,
        /// The scripted env's options, as for `train` (e.g. `--env-config observation=image`).
        /// With `--run` the run's own config.toml fixes them.
        #[arg(long, value_name = "KEY=VALUE", conflicts_with = "run")]
        env_config: Vec<actor::env::EnvOption>,
    },
    /// Aggregate runs over seeds: return at budgets, steps/wall to a threshold, curves (PNG).
    Aggregate {
        /// Output folder for summary.md, summary.csv and one PNG per env.
        #[arg(long)]
        out: PathBuf,
        /// Step budgets for the return table.
        #[arg(long, value_delimiter = ',', default_value = "100000,300000,1000000")]
        budgets: Vec<f64>,
        /// Return thresholds, ENV=VALUE (repeatable).
        #[arg(long = "threshold")]
        thresholds: Vec<String>,
        /// Only these envs (comma-separated; default: every env found).
        #[arg(long, value_delimiter = ',')]
        envs: Vec<String>,
        /// Configurations as LABEL=DIR, each DIR holding ENV/seed-*/eval.csv.
        #[arg(required = true)]
        configs: Vec<String>,
    },
    /// Time one critic update, one policy update and one action sample; prints JSON.
    BenchUpdate {
        #[arg(long, default_value = "hopper-v3")]
        env: String,
        #[arg(long, value_enum, default_value = "cleanrl")]
        preset: Preset,
        #[arg(long, default_value_t = 200)]
        iters: u32,
        /// Threads (0: one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// The env's options, as for `train` (e.g. `--env lane-change-v0 --env-config
        /// observation=image`: the update with the image encoder).
        #[arg(long, value_name = "KEY=VALUE")]
        env_config: Vec<actor::env::EnvOption>,
        /// Minibatch size (default: the preset's).
        #[arg(long)]
        batch_size: Option<usize>,
        /// Pictures: the encoder's strided convolutions (default: the preset's, DrQ's 1).
        #[arg(long)]
        encoder_strided: Option<usize>,
        /// Q networks (default: the preset's twin).
        #[arg(long)]
        critics: Option<usize>,
        /// Layer norm in the critics (true/false; default: the preset's, none).
        #[arg(long, action = clap::ArgAction::Set)]
        critic_norm: Option<bool>,
        /// The critics' hidden widths (default: the preset's).
        #[arg(long, value_delimiter = ',')]
        critic_hidden: Option<Vec<usize>>,
    },
}

#[derive(Args)]
struct TrainArgs {
    /// Environment: hopper-v3, halfcheetah-v3, walker2d-v3, ant-v3, reacher-v2, pendulum-v1,
    /// lane-change-v0, lgsvl-shalun-v0.
    #[arg(long)]
    env: Option<String>,
    /// Results folder (eval.csv, episodes.csv, train.csv, tb/, curve.png, checkpoint/).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Hyperparameter preset the file and flags start from.
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// TOML file of hyperparameters (the names below, with underscores).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run saved in DIR (or in --out); its config.toml applies, flags here override it.
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    resume: Option<Option<PathBuf>>,
    /// An option of the env, KEY=VALUE, repeatable (lgsvl-shalun-v0: url, scene, goal,
    /// observation, camera_folder, time_step, … as `actor --help` lists them); over the file's.
    #[arg(long = "env-config", value_name = "KEY=VALUE")]
    env_config: Vec<actor::env::EnvOption>,
    /// Every hyperparameter; only those given here override the file and preset.
    #[command(flatten)]
    hyper: TrainConfig,
    #[command(flatten)]
    net: NetArgs,
}

/// Training from actors over Zenoh instead of a local env.
#[derive(Args)]
struct NetArgs {
    /// Accept actors and the clusterer on this Zenoh endpoint (e.g. tcp/0.0.0.0:7447); the
    /// learner is then their router, no zenohd needed. Repeatable.
    #[arg(long)]
    listen: Vec<String>,
    /// Join a zenohd router instead (several hosts). Repeatable.
    #[arg(long, conflicts_with = "listen")]
    connect: Vec<String>,
    /// A zenoh JSON5 config (TLS, credentials); --listen/--connect are applied on top.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Publish the policy every this many critic updates [default: 128, or the resumed run's,
    /// kept in its serve.toml]. 128 is what four actors have in flight (4 × window 1 × batch
    /// 32), so their batches arrive about one version behind.
    #[arg(long)]
    publish_every: Option<u64>,
    /// Serve Prometheus metrics on this address, e.g. 0.0.0.0:9100.
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
}

/// `args`' hyperparameters that `given` (the ids set on the command line) names, as TOML.
fn given_settings(hyper: &TrainConfig, given: &[String]) -> anyhow::Result<toml::Table> {
    // TOML's integers are i64: name the flag past that, not "u64 value was too large".
    let json = serde_json::to_value(hyper).context("reading flags")?;
    for key in given {
        if let Some(v) = json.get(key).and_then(serde_json::Value::as_u64).filter(|&v| v > i64::MAX as u64) {
            anyhow::bail!("--{} {v} is beyond 2^63 - 1, the largest value a config file holds", key.replace('_', "-"));
        }
    }
    let mut table = toml::Table::try_from(hyper).context("reading flags")?;
    table.retain(|key, _| given.iter().any(|g| g == key));
    Ok(table)
}

fn train(args: TrainArgs, given: &[String]) -> anyhow::Result<()> {
    let resume = args.resume.is_some();
    let out = match (&args.resume, &args.out) {
        (Some(Some(dir)), _) | (_, Some(dir)) => dir.clone(),
        _ => anyhow::bail!("--out DIR is required (or --resume DIR)"),
    };
    let mut flags = given_settings(&args.hyper, given)?;
    if let Some(p) = args.preset {
        flags.insert("preset".into(), toml::Value::try_from(p)?);
    }
    if !args.env_config.is_empty() {
        let options = actor::env::EnvConfig::from_options(&args.env_config).map_err(anyhow::Error::msg)?;
        flags.insert("env_config".into(), toml::Value::try_from(options).context("--env-config")?);
    }
    let config_file = if resume {
        let saved = out.join("config.toml");
        anyhow::ensure!(saved.is_file(), "--resume: {} has no config.toml", out.display());
        Some(saved)
    } else {
        args.config.clone()
    };
    // The env comes from --env, or from the config file (a resumed run's config.toml included).
    let env = match (&args.env, &config_file) {
        (Some(e), _) => e.clone(),
        (None, Some(_)) => String::new(),
        (None, None) => anyhow::bail!("--env is required (e.g. --env hopper-v3)"),
    };
    if let Some(e) = &args.env {
        flags.insert("env".into(), toml::Value::String(e.clone()));
    }
    let preset = args.preset.unwrap_or(Preset::Cleanrl);
    if !args.net.listen.is_empty() || !args.net.connect.is_empty() {
        TrainConfig::refuse_foreign(&flags, config_file.as_deref())?;
    }
    let cfg = TrainConfig::resolve(preset, &env, config_file.as_deref(), flags)?;
    if !resume && learner::checkpoint::exists(&out) {
        anyhow::bail!("{} already holds a run; pass --resume to continue it or choose another --out", out.display());
    }
    tracing::info!(env = %cfg.env, steps = cfg.steps, seed = cfg.seed, preset = ?cfg.preset, out = %out.display(), cpu = %learner::host::describe(), "training");
    let stop = stop_on_signals()?;
    let link = match (args.net.listen.is_empty(), args.net.connect.is_empty()) {
        (false, _) => Some(proto::bus::Link::Listen(args.net.listen.clone())),
        (true, false) => Some(proto::bus::Link::Connect(args.net.connect.clone())),
        (true, true) => None,
    };
    let summary = match link {
        None => Trainer::new(cfg, &out, resume)?.run(&stop)?,
        Some(link) => {
            let opts = learner::serve::ServeOptions {
                link,
                zenoh_config: args.net.zenoh_config.clone(),
                publish_every: args.net.publish_every,
                metrics: args.net.metrics,
            };
            learner::serve::serve(cfg, &out, resume, &opts, &stop)?
        }
    };
    match summary.outcome {
        Outcome::Finished => {
            if let Some((mean, std)) = summary.final_eval {
                println!("final eval return {mean:.2} ± {std:.2} at step {}", summary.step);
            }
        }
        Outcome::Interrupted { step } => {
            println!("stopped at step {step}; resume with --resume {}", out.display());
        }
        Outcome::OutOfTime { step } => {
            let eval = summary.final_eval.map_or(String::new(), |(m, s)| format!(", final eval return {m:.2} ± {s:.2}"));
            println!("out of time (wall_limit) at step {step}{eval}");
        }
    }
    Ok(())
}

fn record(
    run: Option<&std::path::Path>,
    scripted: Option<&str>,
    options: &actor::env::EnvConfig,
    episodes: u32,
    seed: u64,
    out: &std::path::Path,
    id: &str,
) -> anyhow::Result<()> {
    // Before the episodes are recorded, which can take hours, not after.
    anyhow::ensure!(!out.exists(), "{} already exists; not overwriting (choose another --out)", out.display());
    let (env_name, env_config, policy, source) = match (run, scripted) {
        (_, Some(env)) => (env.to_string(), options.clone(), None, "scripted".to_string()),
        (Some(run), None) => {
            let (cfg, policy) = load_run_policy(run)?;
            (cfg.env, cfg.env_config, Some(policy), run.display().to_string())
        }
        (None, None) => anyhow::bail!("pass --run RUN or --scripted ENV"),
    };
    // The run's env options (traffic, pictures, frame stacks) make its observations: an env
    // built without them would feed the policy rows of another size.
    let mut env = actor::env::make_with(&env_name, &env_config)?;
    if let (Some(p), Some(run)) = (&policy, run) {
        let (want, got) = (p.obs_dim(), env.spec().observation.dim());
        anyhow::ensure!(
            want == got,
            "{}: the policy reads {want} observation values, but {env_name} with env_config {env_config:?} gives {got}",
            run.display()
        );
    }
    let (driver, author) = match &policy {
        Some(p) => (actor::eval::Driver::Policy(p), "SAC (selective-sampling learner record)"),
        None => (actor::eval::Driver::Scripted, "scripted expert (selective-sampling learner record)"),
    };
    let data = actor::eval::record(env.as_mut(), driver, episodes, seed)?;
    let (obs_space, act_space) = (env.spec().observation.clone(), env.spec().action.clone());
    data.write_minari(out, id, &obs_space, &act_space, author)?;
    let returns = data.returns();
    let (mean, std) = proto::stats::mean_std(&returns);
    // The env options go beside the returns so that the dataset can be checked (and recorded
    // again) in the env that made it.
    let mut summary = serde_json::json!({"dataset_id": id, "env": env_name, "episodes": returns.len(), "steps": data.total_steps(), "return_mean": mean, "return_std": std, "returns": returns, "source_run": source});
    if !env_config.is_empty() {
        summary["env_config"] = serde_json::to_value(&env_config)?;
    }
    std::fs::write(out.join("returns.json"), serde_json::to_vec_pretty(&summary)?)?;
    println!(
        "recorded {} episodes ({} steps) into {}: return {mean:.1} ± {std:.1}",
        returns.len(),
        data.total_steps(),
        out.display()
    );
    Ok(())
}

/// The config and deterministic policy of a run folder, or of a dataset's policy/ folder.
fn load_run_policy(run: &std::path::Path) -> anyhow::Result<(TrainConfig, proto::nets::TanhGaussian)> {
    let cfg_path = run.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).with_context(|| format!("cannot read {}", cfg_path.display()))?;
    let cfg: TrainConfig = toml::from_str(&text).with_context(|| format!("{} is not a run configuration", cfg_path.display()))?;
    let spec_path = run.join("net_spec.json");
    let spec: proto::nets::NetSpec = serde_json::from_str(
        &std::fs::read_to_string(&spec_path).with_context(|| format!("cannot read {}", spec_path.display()))?,
    )
    .with_context(|| format!("{} is malformed", spec_path.display()))?;
    // A dataset's policy/ keeps only the weights, beside the spec, so that it can be recorded again.
    let wpath = [run.join("checkpoint/weights.safetensors"), run.join("weights.safetensors")]
        .into_iter()
        .find(|p| p.is_file())
        .with_context(|| format!("{}: no checkpoint/weights.safetensors or weights.safetensors", run.display()))?;
    let weights = proto::nets::io::load(&wpath)?;
    let policy =
        proto::nets::TanhGaussian::from_weights(&spec, &weights, true).with_context(|| format!("{}", wpath.display()))?;
    Ok((cfg, policy))
}

fn main() -> anyhow::Result<()> {
    proto::telemetry::init_logs();
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    let Some(command) = cli.command else {
        anyhow::ensure!(
            !cli.serve.net.listen.is_empty() || !cli.serve.net.connect.is_empty(),
            "pass --listen ENDPOINT (or --connect) to train from actors, or use `learner train` for one process"
        );
        return train(cli.serve, &proto::settings::given::<TrainConfig>(&matches));
    };
    match command {
        Command::Train(args) => {
            let given = matches.subcommand_matches("train").map(proto::settings::given::<TrainConfig>).unwrap_or_default();
            train(args, &given)
        }
        Command::Grid { file, configs, parallel } => {
            print!("{}", learner::grid::run(&file, &configs, parallel)?);
            Ok(())
        }
        Command::Record { run, scripted, episodes, seed, out, dataset_id, env_config } => {
            let options = actor::env::EnvConfig::from_options(&env_config).map_err(anyhow::Error::msg)?;
            record(run.as_deref(), scripted.as_deref(), &options, episodes, seed, &out, &dataset_id)
        }
        Command::Aggregate { out, budgets, thresholds, envs, configs } => {
            let split = |s: &String, what: &str| -> anyhow::Result<(String, String)> {
                s.split_once('=')
                    .map(|(a, b)| (a.to_string(), b.to_string()))
                    .with_context(|| format!("{what} '{s}' is not NAME=VALUE"))
            };
            let configs = configs
                .iter()
                .map(|c| split(c, "config").map(|(l, d)| (l, PathBuf::from(d))))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let thresholds = thresholds
                .iter()
                .map(|t| {
                    let (env, v) = split(t, "threshold")?;
                    Ok((env, v.parse::<f64>().with_context(|| format!("threshold '{t}': not a number"))?))
                })
                .collect::<anyhow::Result<_>>()?;
            print!("{}", learner::aggregate::aggregate(&out, &configs, &budgets, &thresholds, &envs)?);
            Ok(())
        }
        Command::BenchUpdate {
            env,
            preset,
            iters,
            threads,
            env_config,
            batch_size,
            encoder_strided,
            critics,
            critic_norm,
            critic_hidden,
        } => {
            let mut cfg = TrainConfig::preset(preset, &env);
            cfg.threads = threads;
            cfg.env_config = actor::env::EnvConfig::from_options(&env_config).map_err(anyhow::Error::msg)?;
            cfg.batch_size = batch_size.unwrap_or(cfg.batch_size);
            cfg.encoder_strided = encoder_strided.unwrap_or(cfg.encoder_strided);
            cfg.critics = critics.unwrap_or(cfg.critics);
            cfg.critic_norm = critic_norm.unwrap_or(cfg.critic_norm);
            cfg.critic_hidden = critic_hidden.unwrap_or(cfg.critic_hidden);
            cfg.validate()?;
            let result = learner::bench::bench_update(&cfg, iters)?;
            println!("{}", serde_json::to_string(&result)?);
            Ok(())
        }
    }
}
