//! Checkpoints: everything needed to continue a run as if it had never stopped.
//!
//! `DIR/checkpoint/` holds `weights.safetensors` (tensor names in [`proto::nets`]),
//! `optimizer.safetensors` (`{policy,q,alpha}_opt.{m,v}.<param>`), `replay.safetensors`
//! (`action`, `reward`, `done` and the observations, rows in ring order: `obs` and `next_obs`
//! for vectors; for pictures each frame once as bytes, `frames`, with `obs_ids` and `next_ids`
//! naming each row's frames) and `state.json` (counters, α, RNG states, the collector's episode
//! in progress). Picture checkpoints older than the frame store (issue 30 item 2) stay at
//! format 1 and are refused by the missing `frames` tensor, which the error names: bumping the
//! format would also refuse every vector checkpoint, which did not change. A new checkpoint is written beside the
//! old one, synced, and swapped in by rename, so a crash or a power cut mid-write leaves the
//! previous one intact.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use proto::nets::{Weights, io};
use serde::{Deserialize, Serialize};

use crate::durable::sync;
use crate::replay::ReplayBuffer;
use crate::rng::Rng64;
use crate::sac::{Sac, SacScalars};

pub const FORMAT_VERSION: u32 = 1;

/// Counters and RNG streams of the training loop.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoopState {
    pub format_version: u32,
    pub step: u64,
    pub critic_updates: u64,
    pub policy_updates: u64,
    pub rejected_updates: u64,
    pub wall_s: f64,
    pub log_alpha: f64,
    pub adam_steps: [u64; 3],
    /// The image encoder's optimiser (picture observations).
    #[serde(default)]
    pub encoder_adam_steps: u64,
    /// CrossQ's critic training passes (the renormalisation warm-up's clock).
    #[serde(default)]
    pub renorm_steps: u64,
    /// The local training env's exploration stream and state; absent in a distributed
    /// learner's checkpoint (its actors hold theirs).
    #[serde(default)]
    pub explore_rng: Option<Rng64>,
    pub sample_rng: Rng64,
    pub update_rng: Rng64,
    #[serde(default)]
    pub collector: Option<actor::collect::CollectorState>,
    /// With `envs > 1`: the other training envs, in order.
    #[serde(default)]
    pub extra_collectors: Vec<actor::collect::CollectorState>,
    pub replay_head: usize,
    pub replay_inserted: u64,
    pub last_return: Option<f64>,
    /// Selective sampling: the current cluster model and its streams (absent in plain SAC).
    #[serde(default)]
    pub cluster_model: Option<proto::cluster::ClusterModel>,
    #[serde(default)]
    pub cluster_version: u64,
    #[serde(default)]
    pub cluster_rng: Option<Rng64>,
    #[serde(default)]
    pub select_rng: Option<Rng64>,
    /// What the last rebuild measured, so that the diagnostics after a resume describe the
    /// restored model rather than none.
    #[serde(default)]
    pub cluster_stats: Option<clusterer::build::BuildStats>,
    /// The rolling window behind `return_corr`, so a resumed run's diagnostics continue it.
    #[serde(default)]
    pub select_returns: Option<actor::informed::ReturnCorrelation>,
    #[serde(default)]
    pub select_margins: Option<actor::informed::ReturnCorrelation>,
    /// With pictures, the encoder the cluster model was built with (`cluster_encoder.*`, in
    /// `cluster_encoder.safetensors` beside the state).
    #[serde(skip)]
    pub cluster_encoder: Option<Weights>,
}

pub fn dir(run: &Path) -> PathBuf {
    run.join("checkpoint")
}

/// The previous checkpoint while a new one is swapped in; `load` falls back to it.
fn old_dir(run: &Path) -> PathBuf {
    run.join("checkpoint.old")
}

/// Whether `run` holds a checkpoint to resume from, counting one a crash left mid-swap (only
/// `checkpoint.old`), so that nothing mistakes such a run for a new one and writes over it.
pub fn exists(run: &Path) -> bool {
    dir(run).exists() || old_dir(run).exists()
}

fn check_finite(map: &Weights, file: &str) -> anyhow::Result<()> {
    if let Some((name, _)) = map.iter().find(|(_, t)| !t.all_finite()) {
        bail!("refusing to write {file}: tensor '{name}' is not finite (the previous checkpoint is kept)");
    }
    Ok(())
}

/// Writes a checkpoint of `sac`, `replay` and `state` under `run/checkpoint`.
pub fn save(run: &Path, sac: &Sac, replay: &ReplayBuffer, state: &LoopState) -> anyhow::Result<()> {
    let weights = sac.weights();
    check_finite(&weights, "weights.safetensors")?;
    let (opt, _) = sac.optimizer_state();
    check_finite(&opt, "optimizer.safetensors")?;
    let (rep, rep_bytes) = replay.tensors();

    let final_dir = dir(run);
    let tmp = run.join("checkpoint.tmp");
    let old = old_dir(run);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    io::save(&weights, &tmp.join("weights.safetensors"))?;
    io::save(&opt, &tmp.join("optimizer.safetensors"))?;
    io::save_mixed(&rep, &rep_bytes, &tmp.join("replay.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    if let Some(e) = &state.cluster_encoder {
        io::save(e, &tmp.join("cluster_encoder.safetensors"))?;
    }
    // On disk before the renames, or a power cut could leave renamed but empty files and no
    // previous checkpoint.
    for entry in std::fs::read_dir(&tmp).with_context(|| format!("cannot list {}", tmp.display()))? {
        sync(&entry.with_context(|| format!("cannot list {}", tmp.display()))?.path())?;
    }
    sync(&tmp)?;
    if final_dir.exists() {
        // `old` only ever goes while a complete `final_dir` exists: after a crash mid-swap it
        // is the one checkpoint left (and what `load` resumed from).
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(&final_dir, &old)?;
    }
    std::fs::rename(&tmp, &final_dir)?;
    sync(run)?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Restores `sac` and `replay` in place from `run/checkpoint` and returns the loop state.
pub fn load(run: &Path, sac: &mut Sac, replay: &mut ReplayBuffer) -> anyhow::Result<LoopState> {
    let mut d = dir(run);
    if !d.exists() && old_dir(run).exists() {
        d = old_dir(run);
    }
    if !d.exists() {
        bail!("{} has no checkpoint to resume from", run.display());
    }
    let state_path = d.join("state.json");
    let text = std::fs::read_to_string(&state_path).with_context(|| format!("cannot read {}", state_path.display()))?;
    let mut state: LoopState = serde_json::from_str(&text).with_context(|| format!("{} is malformed", state_path.display()))?;
    let encoder_path = d.join("cluster_encoder.safetensors");
    if encoder_path.exists() {
        state.cluster_encoder = Some(io::load(&encoder_path)?);
    }
    if state.format_version != FORMAT_VERSION {
        bail!("{}: checkpoint format {} but this build reads {FORMAT_VERSION}", state_path.display(), state.format_version);
    }
    if let Some(m) = &state.cluster_model {
        let spec = sac.spec();
        m.validate().with_context(|| format!("{}: cluster_model", state_path.display()))?;
        if (m.obs_dim, m.act_dim) != (spec.features(), spec.act_dim) {
            bail!(
                "{}: cluster_model is for {}+{} dims, the run's env has {}+{}",
                state_path.display(),
                m.obs_dim,
                m.act_dim,
                spec.features(),
                spec.act_dim
            );
        }
    }
    let wpath = d.join("weights.safetensors");
    let w = io::load(&wpath)?;
    let opath = d.join("optimizer.safetensors");
    let o = io::load(&opath)?;
    let scalars = SacScalars {
        log_alpha: state.log_alpha,
        adam_steps: state.adam_steps,
        encoder_adam_steps: state.encoder_adam_steps,
        renorm_steps: state.renorm_steps,
    };
    sac.restore(&w, &o, scalars).with_context(|| format!("{} / {}", wpath.display(), opath.display()))?;
    let rpath = d.join("replay.safetensors");
    let (r, r_bytes) = io::load_mixed(&rpath)?;
    replay
        .restore(&r, &r_bytes, state.replay_head, state.replay_inserted)
        .with_context(|| format!("{} with {}", rpath.display(), state_path.display()))?;
    Ok(state)
}
