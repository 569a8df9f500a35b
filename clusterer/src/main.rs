use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use clusterer::build::ClusterConfig;
use clusterer::linkage::{ClusterCount, Linkage, cluster_count, merge_heights};
use proto::cluster::kmeans::kmeans;
use rand::SeedableRng;

/// Builds and publishes the cluster model for selective sampling: `clusterer --connect
/// ENDPOINT` serves a learner's run; the subcommands are tools.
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
    /// Zenoh endpoint of the learner (or of a zenohd router); repeatable.
    #[arg(long, required = true)]
    connect: Vec<String>,
    /// A zenoh JSON5 config (TLS, credentials); --connect is applied on top of it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Join this run (32 hex digits); default: the first learner that answers.
    #[arg(long)]
    run_id: Option<proto::wire::RunId>,
    #[command(flatten)]
    cluster: ClusterConfig,
    /// Newest transitions kept for drawing the buffer.
    #[arg(long, default_value_t = 200_000)]
    capacity: usize,
    /// Expert demonstrations: a Minari dataset folder, or a Minari / D4RL HDF5 file.
    #[arg(long)]
    expert_dataset: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Serve Prometheus metrics on this address, e.g. 0.0.0.0:9102.
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(!a.connect.is_empty(), "--connect ENDPOINT is required (e.g. tcp/127.0.0.1:7447)");
    anyhow::ensure!(a.capacity > 0, "--capacity must be at least 1");
    let opts = clusterer::service::ClustererOptions {
        link: proto::bus::Link::Connect(a.connect),
        zenoh_config: a.zenoh_config,
        run: a.run_id,
        cluster: a.cluster,
        capacity: a.capacity,
        expert_dataset: a.expert_dataset,
        seed: a.seed,
        metrics: a.metrics,
    };
    opts.cluster.check(opts.expert_dataset.is_some())?;
    clusterer::service::run(&opts)
}

#[derive(Subcommand)]
enum Command {
    /// Time one rebuild (dendrogram, N_c by largest gap, K-means) on points from a JSON file
    /// `{"dim": d, "points": [...]}`; prints JSON.
    BenchRebuild {
        #[arg(long)]
        points: PathBuf,
        #[arg(long, value_enum, default_value = "ward")]
        linkage: Linkage,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
}

#[derive(serde::Deserialize)]
struct Points {
    dim: usize,
    points: Vec<f32>,
}

fn main() -> anyhow::Result<()> {
    proto::telemetry::init_logs();
    let cli = Cli::parse();
    let Some(command) = cli.command else { return serve(cli.serve) };
    match command {
        Command::BenchRebuild { points, linkage, repeats } => {
            let text = std::fs::read_to_string(&points).with_context(|| format!("cannot read {}", points.display()))?;
            let p: Points =
                serde_json::from_str(&text).with_context(|| format!("{} is not {{dim, points}}", points.display()))?;
            anyhow::ensure!(
                p.dim > 0 && !p.points.is_empty() && p.points.len() % p.dim == 0,
                "{}: points are empty or do not divide into rows of {}",
                points.display(),
                p.dim
            );
            let (mut best_tree, mut best_km, mut best_pdist, mut k) = (f64::INFINITY, f64::INFINITY, f64::INFINITY, 0);
            for r in 0..repeats.max(1) {
                let t = Instant::now();
                std::hint::black_box(clusterer::linkage::pdist(&p.points, p.dim));
                best_pdist = best_pdist.min(t.elapsed().as_secs_f64());
                let t = Instant::now();
                let h = merge_heights(&p.points, p.dim, linkage);
                k = cluster_count(&h, ClusterCount::default());
                best_tree = best_tree.min(t.elapsed().as_secs_f64());
                let t = Instant::now();
                let km = kmeans(&p.points, p.dim, k, 100, &mut rand_pcg::Pcg64::seed_from_u64(r as u64));
                best_km = best_km.min(t.elapsed().as_secs_f64());
                std::hint::black_box(km);
            }
            let n = p.points.len() / p.dim;
            println!(
                "{}",
                serde_json::json!({"n": n, "dim": p.dim, "n_clusters": k, "tree_s": best_tree, "pdist_s": best_pdist, "kmeans_s": best_km, "total_s": best_tree + best_km})
            );
        }
    }
    Ok(())
}
