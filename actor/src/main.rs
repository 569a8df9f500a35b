use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// Steps environments for Selective Sampling: `actor --env NAME --connect ENDPOINT` joins a
/// learner; the subcommands are tools.
#[derive(Parser)]
#[command(version, about, args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Environment (hopper-v3, halfcheetah-v3, walker2d-v3, ant-v3, reacher-v2, pendulum-v1,
    /// lane-change-v0, lgsvl-shalun-v0).
    #[arg(long, required = true)]
    env: Option<String>,
    #[command(flatten)]
    env_config: EnvConfigArg,
    /// Zenoh endpoint of the learner (or of a zenohd router), e.g. tcp/127.0.0.1:7447; repeatable.
    #[arg(long, required = true)]
    connect: Vec<String>,
    /// A zenoh JSON5 config (TLS, credentials); --connect is applied on top of it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Environments stepped in lockstep by this process.
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Actor id (default: drawn at random), also used in the env seeds.
    #[arg(long)]
    id: Option<u32>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Join this run (32 hex digits); default: the first learner that answers.
    #[arg(long)]
    run_id: Option<proto::wire::RunId>,
    /// Transitions per batch sent to the learner.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Batches sent but not yet trained on before the actor waits. 1 keeps the policy lag at
    /// about one version with 4 actors; env steps are so much faster than updates that the
    /// actor's wait costs the learner nothing (it trains on the other actors' batches).
    #[arg(long, default_value_t = 1)]
    window: u64,
    /// Seconds without an acknowledgement before unacknowledged batches count as lost. Longer
    /// than a learner's evaluation pause, about Zenoh's 10 s lease.
    #[arg(long, default_value_t = 10.0)]
    ack_timeout: f64,
    /// Seconds without a word from the clusterer before its model counts as stale.
    #[arg(long, default_value_t = 10.0)]
    model_timeout: f64,
    #[command(flatten)]
    select: actor::select::SelectConfig,
    /// Serve Prometheus metrics on this address, e.g. 0.0.0.0:9101.
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
    /// Stop after this many env steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Write a JSON summary (weight latencies, drops) here at the end.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

#[derive(clap::Args, Clone)]
struct EnvConfigArg {
    /// An option of the env, KEY=VALUE, repeatable. lane-change-v0 takes observation
    /// (vector|image), image_size and traffic; with a picture, frame_stack (1 to 16) on any env.
    /// lgsvl-shalun-v0 takes url (ws://HOST:8181/), scene, scene_seed, vehicle, spawn, goal
    /// (FORWARD,LEFT metres from the spawn point), observation (vector|camera), camera,
    /// camera_folder, sim_camera_folder, image_size, time_step, max_steps, timeout and
    /// reconnect. The MuJoCo envs take none.
    #[arg(long = "env-config", value_name = "KEY=VALUE")]
    env_config: Vec<actor::env::EnvOption>,
}

impl EnvConfigArg {
    fn config(&self) -> anyhow::Result<actor::env::EnvConfig> {
        actor::env::EnvConfig::from_options(&self.env_config).map_err(anyhow::Error::msg)
    }
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let env = a.env.ok_or_else(|| anyhow::anyhow!("--env is required"))?;
    anyhow::ensure!(!a.connect.is_empty(), "--connect ENDPOINT is required (e.g. tcp/127.0.0.1:7447)");
    // Fail on a bad env name before touching the network.
    let env_config = a.env_config.config()?;
    actor::env::check(&env, &env_config)?;
    let finite = |v: f64, flag: &str| -> anyhow::Result<std::time::Duration> {
        anyhow::ensure!(v.is_finite() && v > 0.0, "{flag} must be a positive number of seconds, got {v}");
        std::time::Duration::try_from_secs_f64(v).map_err(|e| anyhow::anyhow!("{flag} {v}: {e}"))
    };
    let opts = actor::remote::ActorOptions {
        env,
        env_config,
        link: proto::bus::Link::Connect(a.connect),
        zenoh_config: a.zenoh_config,
        envs: a.envs,
        id: a.id.unwrap_or_else(|| rand::random::<u32>() % 1_000_000),
        seed: a.seed,
        run: a.run_id,
        // Here, not when the first batch goes out: that waits for a learner (up to a day).
        batch: if a.batch > 0 { a.batch } else { anyhow::bail!("--batch must be at least 1") },
        window: if a.window > 0 { a.window } else { anyhow::bail!("--window must be at least 1") },
        ack_timeout: finite(a.ack_timeout, "--ack-timeout")?,
        model_timeout: finite(a.model_timeout, "--model-timeout")?,
        select: a.select,
        metrics: a.metrics,
        max_steps: a.max_steps,
        stats_out: a.stats_out,
    };
    opts.select.check().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        opts.select.proposals == 0 || opts.select.mode.uses_clusters(),
        "--proposals adds expert actions for the cluster values to choose among: it needs --exploration softmax or argmax-group"
    );
    actor::remote::run(&opts)
}

#[derive(Subcommand)]
enum Command {
    /// Replay an episode: start from STATE.json, apply each action, print one JSON object a step.
    Replay {
        /// Environment name (as for the actor).
        #[arg(long)]
        env: String,
        #[command(flatten)]
        env_config: EnvConfigArg,
        /// `{"qpos": [...], "qvel": [...]}`
        #[arg(long)]
        init: PathBuf,
        /// One JSON array of numbers per line.
        #[arg(long)]
        actions: PathBuf,
    },
    /// Measure env steps/s with random actions; prints one JSON object.
    BenchEnv {
        #[arg(long)]
        env: String,
        #[command(flatten)]
        env_config: EnvConfigArg,
        #[arg(long, default_value_t = 100_000)]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Alternating timed passes of each kind; the best is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
}

fn main() -> anyhow::Result<()> {
    proto::telemetry::init_logs();
    let cli = Cli::parse();
    let Some(command) = cli.command else { return serve(cli.serve) };
    match command {
        Command::Replay { env, env_config, init, actions } => {
            let state = actor::replay::read_state(&init)?;
            let stdout = std::io::stdout().lock();
            let env = actor::env::make_with(&env, &env_config.config()?)?;
            actor::replay::replay(env, &state, &actions, &mut std::io::BufWriter::new(stdout))?;
        }
        Command::BenchEnv { env, env_config, steps, seed, repeats } => {
            let result = actor::bench::bench_env(&env, &env_config.config()?, steps, seed, repeats)?;
            println!("{}", serde_json::to_string(&result)?);
        }
    }
    Ok(())
}
