//! What each fuzz target feeds its bytes to: everything a process reads from the network or a
//! file, followed as far as a process would take it (a decoded model is validated and then
//! used, loaded weights are run). A target passes when it returns, whatever the input: errors are
//! the expected answer; a panic, a hang or an allocation past the frame limit is a finding.
//!
//! `cargo fuzz run TARGET` (nightly, `scripts/fuzz.sh`) explores; `tests/corpus.rs` replays the
//! committed corpora and mutations of them on stable, as part of the suite.

use std::path::PathBuf;

use proto::cluster::ClusterModel;
use proto::nets::{Critics, NetSpec, QRole, TanhGaussian, io};
use proto::wire::{self, Body};

/// Every target by name, as `cargo fuzz` and the corpus replay know them.
/// A target: whether its input was accepted whole (a seed must be; a mutation rarely is).
pub type Target = fn(&[u8]) -> bool;

pub const TARGETS: [(&str, Target); 5] =
    [("frame", frame), ("cluster_model", cluster_model), ("weights", weights), ("dataset", dataset), ("checkpoint", checkpoint)];

/// Dimensions a process would still act on; larger ones are refused by the dims check against
/// its env before any use, so exercising them here would only measure the allocator.
const USABLE_DIM: usize = 4096;

/// A frame from the network, as every subscriber decodes it.
pub fn frame(data: &[u8]) -> bool {
    match wire::decode(data, None) {
        Ok((_, body)) => use_body(&body),
        Err(_) => false,
    }
}

/// A cluster model body behind a valid header, so the fuzzer spends its time in the model.
pub fn cluster_model(data: &[u8]) -> bool {
    let mut f = Vec::with_capacity(data.len() + 23);
    f.extend_from_slice(&wire::MAGIC);
    f.extend_from_slice(&wire::SCHEMA_VERSION.to_le_bytes());
    f.extend_from_slice(&[0; 16]);
    // The `ClusterModel` variant of `Body`.
    f.push(2);
    f.extend_from_slice(data);
    frame(&f)
}

fn use_body(body: &Body) -> bool {
    match body {
        Body::Transitions(b) => {
            let (o, a) = b.transitions.first().map_or((1, 1), |t| (t.obs.len(), t.action.len()));
            let _ = b.validate(11, &[-1.0; 3], &[1.0; 3]);
            b.validate(o, &vec![f64::MIN; a], &vec![f64::MAX; a]).is_ok()
        }
        Body::Weights(w) => io::from_bytes(&w.safetensors).is_ok_and(|t| use_weights(&w.spec, &t)),
        Body::ClusterModel(m) => use_model(m),
        Body::Hello(h) => h.spec.validate().is_ok(),
        Body::Heartbeat(_) | Body::Ack(_) => true,
    }
}

fn use_model(m: &ClusterModel) -> bool {
    if m.validate().is_err() || m.dim() > USABLE_DIM {
        return false;
    }
    let obs = vec![0.25; m.obs_dim];
    let candidates: Vec<f32> = (0..3 * m.act_dim).map(|i| i as f32 * 0.1 - 0.5).collect();
    let (clusters, values) = m.candidate_values(&obs, &candidates);
    assert_eq!(clusters.len(), values.len());
    assert!(clusters.iter().all(|&c| c < m.k()), "a cluster index past the model");
    let proposed = m.propose(&obs, 3);
    assert!(proposed.len() <= 3 * m.act_dim && proposed.len() % m.act_dim == 0, "{} proposed values", proposed.len());
    assert!(proposed.iter().all(|v| v.is_finite()), "a validated model proposes finite actions");
    true
}

fn use_weights(spec: &NetSpec, t: &io::Weights) -> bool {
    if spec.obs_dim > USABLE_DIM || spec.act_dim > USABLE_DIM {
        return false;
    }
    let policy = TanhGaussian::from_weights(spec, t, true);
    if let Ok(p) = &policy {
        let obs = vec![0.5; spec.obs_dim];
        let a = p.mode(&obs, 1);
        assert_eq!(a.len(), spec.act_dim);
        let _ = p.sample(obs, 1, &mut proto_rng());
    }
    let critics = Critics::from_weights(spec, t, QRole::Online, true);
    if let Ok(q) = &critics {
        assert_eq!(q.value(&vec![0.0; spec.obs_dim], &vec![0.0; spec.act_dim], 1).len(), 1);
    }
    policy.is_ok()
}

fn proto_rng() -> actor::explore::Rng64 {
    actor::explore::stream(1, 2)
}

/// A safetensors file of policy and critic weights for a small hopper-sized network.
pub fn weights(data: &[u8]) -> bool {
    io::from_bytes(data)
        .is_ok_and(|t| use_weights(&small_spec(), &t) && Critics::from_weights(&small_spec(), &t, QRole::Online, true).is_ok())
}

/// The spec the weight and checkpoint targets load against (their seeds are of this shape).
pub fn small_spec() -> NetSpec {
    NetSpec {
        obs_dim: 11,
        act_dim: 3,
        hidden: vec![4, 4],
        log_std: Default::default(),
        action_low: vec![-1.0; 3],
        action_high: vec![1.0; 3],
        encoder: None,
        critic: Default::default(),
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ss-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    dir.join(name)
}

/// An expert dataset file (Minari's `main_data.hdf5` or a D4RL file), as `--expert-dataset` reads it.
///
/// Under the reader process's kind of memory cap (`dataset::cap_memory`), set once for the whole
/// process: libhdf5's own allocations are C `malloc`s that no Rust allocator sees, and a hostile
/// header can make them huge. Capped, they fail and the open is an error; an allocation of ours
/// past the cap still aborts, which is a finding. 448 MB keeps the process under fuzz.sh's 512 MB.
pub fn dataset(data: &[u8]) -> bool {
    static CAP: std::sync::Once = std::sync::Once::new();
    CAP.call_once(|| {
        if let Err(e) = actor::dataset::cap_memory(448 << 20) {
            panic!("cannot cap the fuzzer's memory: {e}");
        }
    });
    let path = scratch("main_data.hdf5");
    if std::fs::write(&path, data).is_err() {
        return false;
    }
    match actor::dataset::Dataset::load_in_process(&path) {
        Ok(d) => {
            let _ = d.transitions();
            d.check_dims(&path, 11, 3).is_ok()
        }
        Err(_) => false,
    }
}

/// The four files of a checkpoint, packed as three little-endian `u32` lengths (state.json,
/// weights, optimizer) and then the four files, the replay last.
pub fn pack_checkpoint(state: &[u8], weights: &[u8], optimizer: &[u8], replay: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for part in [state, weights, optimizer] {
        out.extend_from_slice(&(part.len() as u32).to_le_bytes());
    }
    for part in [state, weights, optimizer, replay] {
        out.extend_from_slice(part);
    }
    out
}

fn unpack(data: &[u8]) -> Option<[&[u8]; 4]> {
    let len = |i: usize| data.get(4 * i..4 * i + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
    let (l0, l1, l2) = (len(0)?, len(1)?, len(2)?);
    let rest = data.get(12..)?;
    let (state, rest) = rest.split_at_checked(l0)?;
    let (w, rest) = rest.split_at_checked(l1)?;
    let (o, replay) = rest.split_at_checked(l2)?;
    Some([state, w, o, replay])
}

/// A run folder's checkpoint, as `learner train --resume` loads it: the networks, optimiser,
/// replay and loop state, and the training env's episode in progress.
pub fn checkpoint(data: &[u8]) -> bool {
    let Some(parts) = unpack(data) else { return false };
    let run = scratch("run");
    let dir = run.join("checkpoint");
    let _ = std::fs::create_dir_all(&dir);
    for (name, bytes) in ["state.json", "weights.safetensors", "optimizer.safetensors", "replay.safetensors"].iter().zip(parts) {
        if std::fs::write(dir.join(name), bytes).is_err() {
            return false;
        }
    }
    let spec = small_spec();
    let hyper = learner::config::TrainConfig::preset(learner::config::Preset::Cleanrl, "hopper-v3").sac_hyper();
    let Ok(mut sac) = learner::sac::Sac::new(spec.clone(), hyper, &mut proto_rng()) else { return false };
    let mut replay = learner::replay::ReplayBuffer::new(spec.obs_dim, spec.act_dim, 1000);
    let Ok(state) = learner::checkpoint::load(&run, &mut sac, &mut replay) else { return false };
    thread_local! {
        static ENV: std::cell::RefCell<Option<actor::collect::Collector>> = const { std::cell::RefCell::new(None) };
    }
    ENV.with(|c| -> bool {
        let mut c = c.borrow_mut();
        if c.is_none() {
            *c = actor::env::make("hopper-v3").ok().and_then(|e| actor::collect::Collector::new(e, 0).ok());
        }
        let (Some(collector), Some(saved)) = (c.as_mut(), state.collector.as_ref()) else { return false };
        if collector.restore(saved).is_err() {
            return false;
        }
        // The restored episode goes on as a resumed run's would.
        collector.step_or_restart(&[0.0; 3]).is_ok()
    })
}
