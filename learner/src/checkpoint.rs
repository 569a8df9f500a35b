//! Checkpoints: everything needed to continue a run as if it had never stopped.
//!
//! `DIR/checkpoint/` holds `weights.safetensors` (tensor names in [`proto::nets`]),
//! `optimizer.safetensors` (`{policy,q,alpha}_opt.{m,v}.<param>`), `replay.safetensors`
//! (`obs`, `action`, `reward`, `next_obs`, `done`, rows in ring order) and `state.json` (counters,
//! α, RNG states, the collector's episode in progress). A new checkpoint is written beside the
//! old one and swapped in by rename, so a crash mid-write leaves the previous one intact.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::replay::ReplayBuffer;
use crate::rng::Rng64;
use crate::sac::{Params, Sac};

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
    pub explore_rng: Rng64,
    pub sample_rng: Rng64,
    pub update_rng: Rng64,
    pub collector: actor::collect::CollectorState,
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
}

pub fn dir(run: &Path) -> PathBuf {
    run.join("checkpoint")
}

fn opt_tensors(prefix: &str, opt: &Adam, params: &Params, out: &mut HashMap<String, Tensor>) -> anyhow::Result<()> {
    for (i, name) in params.names.iter().enumerate() {
        let shape = params.shapes[i].as_slice();
        out.insert(format!("{prefix}.m.{name}"), Tensor::from_slice(&opt.m[i], shape, &Device::Cpu)?);
        out.insert(format!("{prefix}.v.{name}"), Tensor::from_slice(&opt.v[i], shape, &Device::Cpu)?);
    }
    Ok(())
}

fn check_finite(map: &HashMap<String, Tensor>, file: &str) -> anyhow::Result<()> {
    for (name, t) in map {
        if !proto::nets::all_finite(t)? {
            bail!("refusing to write {file}: tensor '{name}' is not finite (the previous checkpoint is kept)");
        }
    }
    Ok(())
}

/// Writes a checkpoint of `sac`, `replay` and `state` under `run/checkpoint`.
pub fn save(run: &Path, sac: &Sac, replay: &ReplayBuffer, state: &LoopState) -> anyhow::Result<()> {
    let weights: HashMap<String, Tensor> = sac.all_weights()?.into_iter().collect();
    check_finite(&weights, "weights.safetensors")?;
    let mut opt = HashMap::new();
    opt_tensors("policy_opt", &sac.policy_opt, &sac.policy_params, &mut opt)?;
    opt_tensors("q_opt", &sac.q_opt, &sac.q_params, &mut opt)?;
    opt.insert("alpha_opt.m.log_alpha".into(), Tensor::from_slice(&sac.alpha_opt.m[0], 1, &Device::Cpu)?);
    opt.insert("alpha_opt.v.log_alpha".into(), Tensor::from_slice(&sac.alpha_opt.v[0], 1, &Device::Cpu)?);
    check_finite(&opt, "optimizer.safetensors")?;
    let (o, a, n) = (replay.obs_dim, replay.act_dim, replay.len);
    let mut rep = HashMap::new();
    rep.insert("obs".to_string(), Tensor::from_slice(&replay.obs, (n, o), &Device::Cpu)?);
    rep.insert("action".to_string(), Tensor::from_slice(&replay.action, (n, a), &Device::Cpu)?);
    rep.insert("reward".to_string(), Tensor::from_slice(&replay.reward, n, &Device::Cpu)?);
    rep.insert("next_obs".to_string(), Tensor::from_slice(&replay.next_obs, (n, o), &Device::Cpu)?);
    rep.insert("done".to_string(), Tensor::from_slice(&replay.done, n, &Device::Cpu)?);

    let final_dir = dir(run);
    let tmp = run.join("checkpoint.tmp");
    let old = run.join("checkpoint.old");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    candle_core::safetensors::save(&weights, tmp.join("weights.safetensors"))?;
    candle_core::safetensors::save(&opt, tmp.join("optimizer.safetensors"))?;
    candle_core::safetensors::save(&rep, tmp.join("replay.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    let _ = std::fs::remove_dir_all(&old);
    if final_dir.exists() {
        std::fs::rename(&final_dir, &old)?;
    }
    std::fs::rename(&tmp, &final_dir)?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

fn load_map(path: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).with_context(|| format!("cannot load {}", path.display()))
}

fn take(map: &HashMap<String, Tensor>, name: &str, file: &Path, shape: &[usize]) -> anyhow::Result<Vec<f32>> {
    let t = map.get(name).with_context(|| format!("{}: missing tensor '{name}'", file.display()))?;
    if t.dims() != shape {
        bail!("{}: tensor '{name}' has shape {:?}, expected {shape:?}", file.display(), t.dims());
    }
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    if v.iter().any(|x| !x.is_finite()) {
        bail!("{}: tensor '{name}' is not finite", file.display());
    }
    Ok(v)
}

fn load_opt(map: &HashMap<String, Tensor>, file: &Path, prefix: &str, params: &Params, opt: &mut Adam) -> anyhow::Result<()> {
    for (i, name) in params.names.iter().enumerate() {
        opt.m[i] = take(map, &format!("{prefix}.m.{name}"), file, &params.shapes[i])?;
        opt.v[i] = take(map, &format!("{prefix}.v.{name}"), file, &params.shapes[i])?;
    }
    Ok(())
}

/// Restores `sac` and `replay` in place from `run/checkpoint` and returns the loop state.
pub fn load(run: &Path, sac: &mut Sac, replay: &mut ReplayBuffer) -> anyhow::Result<LoopState> {
    let mut d = dir(run);
    if !d.exists() && run.join("checkpoint.old").exists() {
        d = run.join("checkpoint.old");
    }
    if !d.exists() {
        bail!("{} has no checkpoint to resume from", run.display());
    }
    let state_path = d.join("state.json");
    let text = std::fs::read_to_string(&state_path).with_context(|| format!("cannot read {}", state_path.display()))?;
    let state: LoopState = serde_json::from_str(&text).with_context(|| format!("{} is malformed", state_path.display()))?;
    if state.format_version != FORMAT_VERSION {
        bail!("{}: checkpoint format {} but this build reads {FORMAT_VERSION}", state_path.display(), state.format_version);
    }
    let wpath = d.join("weights.safetensors");
    let w = load_map(&wpath)?;
    for params in [&mut sac.policy_params, &mut sac.q_params, &mut sac.target_params] {
        params.values =
            params.names.iter().zip(&params.shapes).map(|(n, s)| take(&w, n, &wpath, s)).collect::<anyhow::Result<Vec<_>>>()?;
    }
    let opath = d.join("optimizer.safetensors");
    let o = load_map(&opath)?;
    load_opt(&o, &opath, "policy_opt", &sac.policy_params, &mut sac.policy_opt)?;
    load_opt(&o, &opath, "q_opt", &sac.q_params, &mut sac.q_opt)?;
    sac.alpha_opt.m[0] = take(&o, "alpha_opt.m.log_alpha", &opath, &[1])?;
    sac.alpha_opt.v[0] = take(&o, "alpha_opt.v.log_alpha", &opath, &[1])?;
    sac.policy_opt.step = state.adam_steps[0];
    sac.q_opt.step = state.adam_steps[1];
    sac.alpha_opt.step = state.adam_steps[2];
    sac.log_alpha = state.log_alpha;

    let rpath = d.join("replay.safetensors");
    let r = load_map(&rpath)?;
    let n = r.get("reward").map(|t| t.elem_count()).with_context(|| format!("{}: missing 'reward'", rpath.display()))?;
    if n > replay.capacity {
        bail!("{}: holds {n} transitions, more than buffer_size {}", rpath.display(), replay.capacity);
    }
    let (od, ad) = (replay.obs_dim, replay.act_dim);
    replay.obs = take(&r, "obs", &rpath, &[n, od])?;
    replay.action = take(&r, "action", &rpath, &[n, ad])?;
    replay.reward = take(&r, "reward", &rpath, &[n])?;
    replay.next_obs = take(&r, "next_obs", &rpath, &[n, od])?;
    replay.done = take(&r, "done", &rpath, &[n])?;
    // The replay fills in order and then wraps, so a head anywhere else is an edited or foreign
    // state.json; caught here, it would index past the buffer at the next insert.
    let head_ok = if n < replay.capacity { state.replay_head == n } else { state.replay_head < n };
    if !head_ok || state.replay_inserted < n as u64 {
        bail!(
            "{}: replay_head {} / replay_inserted {} do not fit a replay of {n} transitions (buffer_size {})",
            state_path.display(),
            state.replay_head,
            state.replay_inserted,
            replay.capacity
        );
    }
    replay.len = n;
    replay.head = state.replay_head;
    replay.inserted = state.replay_inserted;
    Ok(state)
}
