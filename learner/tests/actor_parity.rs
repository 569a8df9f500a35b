//! The distributed actor and the synchronous trainer run one policy engine and one exploration
//! path: from the same weights, seeds and env, an actor draws the learner's actions and collects
//! the learner's transitions, bit for bit.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use actor::rollout::Rollout;
use learner::checkpoint::LoopState;
use learner::config::{Preset, TrainConfig};
use learner::rng::stream;
use learner::sac::Sac;
use learner::train::Trainer;
use proto::nets::{NetSpec, TanhGaussian, io};
use proto::wire::{self, Body, RunId};

fn datasets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../datasets")
}

/// `policy` as an actor receives it: published by the learner's code, encoded, decoded, loaded.
fn through_the_wire(sac: &Sac, env: &str) -> TanhGaussian {
    let run = RunId(7);
    let msg = learner::serve::policy_weights(sac, env, 3, 10).unwrap();
    let (_, body) = wire::decode(&wire::encode(run, &Body::Weights(msg)).unwrap(), Some(run)).unwrap();
    let Body::Weights(w) = body else { panic!("not weights") };
    let want = NetSpec::for_env(actor::env::make(env).unwrap().spec(), Vec::new(), Default::default());
    actor::remote::load_policy(&w, env, &want).unwrap()
}

/// The weights an actor loads are the learner's, bit for bit, shapes and spec included. (That
/// the actor then acts as the learner would is `compare`'s job below: there the actor's rollout
/// and the trainer are built separately and their transitions compared, since sampling from two
/// equal policies through one function could not fail.)
#[test]
fn an_actor_loads_the_learners_weights_bit_for_bit() {
    let env = "hopper-v3";
    let spec = NetSpec::for_env(actor::env::make(env).unwrap().spec(), vec![64, 64], Default::default());
    let hyper = TrainConfig::preset(Preset::Cleanrl, env).sac_hyper();
    let sac = Sac::new(spec.clone(), hyper, &mut stream(11, 1)).unwrap();
    let policy = through_the_wire(&sac, env);
    assert_eq!(&policy, sac.policy());
    let (ours, theirs) = (sac.policy().weights(&spec), policy.weights(&spec));
    assert_eq!(ours.len(), theirs.len());
    for (name, t) in &ours {
        let bits = |a: &proto::nets::Array| a.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(t), bits(&theirs[name]), "{name}");
    }
}

/// Runs the synchronous trainer with no updates after `learning_starts` (so its policy stays at
/// its initial weights), then one actor's rollout with those weights, and compares every
/// transition and episode end. Returns (terminations, truncations) seen.
fn compare(cfg: TrainConfig, dir: &Path) -> (usize, usize) {
    let _ = std::fs::remove_dir_all(dir);
    let mut trainer = Trainer::new(cfg.clone(), dir, false).unwrap();
    trainer.run(&AtomicBool::new(false)).unwrap();
    let ck = dir.join("checkpoint");
    let state: LoopState = serde_json::from_str(&std::fs::read_to_string(ck.join("state.json")).unwrap()).unwrap();
    let replay = io::load(&ck.join("replay.safetensors")).unwrap();
    assert_eq!(replay["reward"].data.len() as u64, cfg.steps);
    let sac = trainer.core().sac();
    let policy = through_the_wire(sac, &cfg.env);
    let model = state.cluster_model.clone();
    assert_eq!(model.is_some(), cfg.select.mode.uses_clusters(), "the run's model");

    let mut rollout = Rollout::new(|| Ok(actor::env::make(&cfg.env)?), 1, cfg.seed, 0, cfg.select).unwrap();
    let (o, a) = (sac.spec().obs_dim, sac.spec().act_dim);
    let mut ends = Vec::new();
    let (mut terminations, mut truncations) = (0, 0);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for i in 0..cfg.steps as usize {
        // An actor acts uniformly until the learner's first weights arrive: here, at learning_starts.
        let acting = (i as u64 >= cfg.learning_starts).then_some(&policy);
        let stepped = rollout.step(acting, model.as_ref(), None, None).unwrap();
        let [t] = stepped.transitions.as_slice() else { panic!("step {i}: {} transitions", stepped.transitions.len()) };
        let row = |name: &str, w: usize| bits(&replay[name].data[i * w..(i + 1) * w]);
        assert_eq!(bits(&t.obs), row("obs", o), "obs at step {i}");
        assert_eq!(bits(&t.action), row("action", a), "action at step {i}");
        assert_eq!(t.reward.to_bits(), replay["reward"].data[i].to_bits(), "reward at step {i}");
        assert_eq!(bits(&t.next_obs), row("next_obs", o), "next_obs at step {i}");
        assert_eq!(t.terminated, replay["done"].data[i] == 1.0, "termination at step {i}");
        terminations += usize::from(t.terminated);
        truncations += usize::from(t.truncated);
        ends.extend(stepped.episodes.iter().map(|e| (i as f64 + 1.0, e.episode_return, e.length as f64)));
    }
    let (_, rows) = learner::metrics::csv::read(&dir.join("episodes.csv")).unwrap();
    let logged: Vec<(f64, f64, f64)> = rows.iter().map(|r| (r[0], r[2], r[3])).collect();
    assert_eq!(logged, ends, "episode ends (step, return, length)");
    // The actor's streams end where the trainer's did.
    assert_eq!(Some(rollout.explorer().streams().0), state.explore_rng.as_ref());
    (terminations, truncations)
}

fn no_updates(env: &str, steps: u64, learning_starts: u64) -> TrainConfig {
    let mut cfg = TrainConfig::preset(Preset::Cleanrl, env);
    cfg.steps = steps;
    cfg.learning_starts = learning_starts;
    cfg.update_every = 1 << 40;
    cfg.hidden = vec![64, 64];
    cfg.eval_every = 0;
    cfg.eval_episodes = 1;
    cfg.checkpoint_every = 0;
    cfg.seed = 21;
    cfg
}

#[test]
fn one_actor_collects_the_synchronous_trainers_transitions_bit_for_bit() {
    let tmp = std::env::temp_dir().join(format!("actor-parity-{}", std::process::id()));
    // Selective sampling with the expert data; hopper's episodes end by termination.
    let mut cfg = no_updates("hopper-v3", 1500, 400);
    cfg.select.mode = actor::select::Exploration::Softmax;
    cfg.expert_dataset = Some(datasets().join("hopper-v3-expert"));
    cfg.cluster.size = 256;
    // One model, built as learning starts: the one the checkpoint keeps.
    cfg.cluster.every = std::num::NonZeroU64::new(1 << 40).unwrap();
    let (terminated, _) = compare(cfg, &tmp.join("hopper"));
    assert!(terminated > 0, "no hopper episode terminated: the comparison never crossed a reset");
    // Plain SAC; pendulum's episodes end by the time limit only.
    let (_, truncated) = compare(no_updates("pendulum-v1", 700, 150), &tmp.join("pendulum"));
    assert!(truncated >= 3, "pendulum truncated {truncated} episodes");
    let _ = std::fs::remove_dir_all(&tmp);
}
