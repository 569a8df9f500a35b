//! The suite's share of the fuzzing: every target accepts its committed seeds, and every input
//! cargo fuzz kept (`corpus/`) and deterministic mutations of the seeds (truncations, flipped
//! bytes, spliced runs) pass through it without a panic. The long runs are `scripts/fuzz.sh`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};

use fuzz::TARGETS;

/// scripts/fuzz.sh's limit on one allocation (`-malloc_limit_mb`). Past it the replay aborts
/// ("memory allocation of N bytes failed") where it would otherwise pass by having the memory.
const MAX_ALLOC: usize = 512 << 20;

struct Limited;

// SAFETY: each call goes to System unchanged, or returns null, which GlobalAlloc allows.
unsafe impl GlobalAlloc for Limited {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOC { std::ptr::null_mut() } else { unsafe { System.alloc(layout) } }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOC { std::ptr::null_mut() } else { unsafe { System.alloc_zeroed(layout) } }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOC { std::ptr::null_mut() } else { unsafe { System.realloc(ptr, layout, new_size) } }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Limited = Limited;

/// `seeds/TARGET` (valid inputs, written by `write_seed_corpus`) or `corpus/TARGET` (what the
/// fuzzer kept).
fn dir(kind: &str, target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(kind).join(target)
}

/// A small deterministic generator, so a failure names a mutation that replays.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        self.0 >> 33
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() as usize) % n.max(1)
    }
}

fn mutate(seed: &[u8], rng: &mut Lcg) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(4) {
            0 => v.truncate(rng.below(v.len() + 1)),
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            2 if !v.is_empty() => {
                // A length field or count read as something huge.
                let i = rng.below(v.len());
                v[i] = [0x00, 0xff, 0x7f, 0x80, 0xfb, 0xfc, 0xfd][rng.below(7)];
            }
            _ => {
                let (i, n) = (rng.below(v.len() + 1), 1 + rng.below(16));
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
        }
    }
    v
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(entries) => entries.map(|e| e.unwrap().path()).collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    files
}

#[test]
fn every_target_accepts_its_seeds_and_survives_its_corpus_and_mutations_of_the_seeds() {
    for (name, target) in TARGETS {
        let seeds = files(&dir("seeds", name));
        assert!(!seeds.is_empty(), "{name}: no seeds in {} (committed; see write_seed_corpus)", dir("seeds", name).display());
        // File-backed targets cost a write and an open per input.
        let per_seed = match name {
            "dataset" | "checkpoint" => 40,
            _ => 500,
        };
        for file in &seeds {
            let seed = std::fs::read(file).unwrap();
            // A seed the target refuses would make every mutation below a test of the first check.
            assert!(target(&seed), "{name}: seed {} is not accepted whole", file.display());
            let mut rng = Lcg(seed.len() as u64 ^ 0x5eed);
            for i in 0..per_seed {
                let input = mutate(&seed, &mut rng);
                let outcome = std::panic::catch_unwind(|| target(&input)).map(|_| ());
                assert!(outcome.is_ok(), "{name}: mutation {i} of {} panicked", file.display());
            }
        }
        // What cargo fuzz kept (scripts/fuzz.sh), and the inputs of the bugs its long runs found
        // (`regressions/`, which `cargo fuzz cmin` cannot drop): each once, accepted or not.
        // Only some targets have regressions; every one has a corpus, and a renamed folder must
        // not pass as an empty one.
        let corpus = files(&dir("corpus", name));
        assert!(!corpus.is_empty(), "{name}: no corpus in {}", dir("corpus", name).display());
        for kind in ["corpus", "regressions"] {
            for file in files(&dir(kind, name)) {
                let input = std::fs::read(&file).unwrap();
                let outcome = std::panic::catch_unwind(|| target(&input)).map(|_| ());
                assert!(outcome.is_ok(), "{name}: {kind} input {} panicked", file.display());
            }
        }
    }
}

/// Writes the seed corpora (valid inputs of every kind) from this build's own encoders:
/// `cargo test --release -p fuzz --test corpus -- --ignored write_seed_corpus`.
#[test]
#[ignore]
fn write_seed_corpus() {
    seeds::write_all();
}

mod seeds {
    use std::sync::atomic::AtomicBool;

    use proto::Transition;
    use proto::cluster::{ClusterModel, Neighbours, Scaler, Score};
    use proto::nets::{Critics, QRole, TanhGaussian, io};
    use proto::wire::{self, Ack, Body, EpisodeReport, Heartbeat, Hello, PolicyWeights, Role, RunId, TransitionBatch};

    fn put(target: &str, name: &str, bytes: &[u8]) {
        let dir = super::dir("seeds", target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), bytes).unwrap();
    }

    fn model(neighbours: bool) -> ClusterModel {
        ClusterModel {
            version: 3,
            env_steps: 5000,
            obs_dim: 2,
            act_dim: 1,
            scaler: Some(Scaler { mean: vec![0.0, 1.0, -1.0], std: vec![1.0, 2.0, 0.5] }),
            centroids: vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            values: vec![0.5, -0.5],
            expert_fraction_top5: 0.25,
            eta_std: 0.7,
            build_s: 0.25,
            neighbours: neighbours.then(|| Neighbours {
                k: 2,
                points: vec![0.0, 0.0, 0.1, 1.0, 1.0, 0.9, 0.5, 0.5, 0.5],
                eta: vec![1.0, 2.0, 3.0],
                score: Score::MeanEta,
            }),
            proposals: neighbours
                .then(|| proto::cluster::Proposals { states: vec![0.0, 0.0, 1.0, 1.0], actions: vec![0.5, -0.5] }),
            encoder_version: neighbours.then_some(4),
        }
    }

    /// 9×9 pictures through a 2-layer encoder: small enough for a seed.
    fn picture_spec() -> proto::nets::NetSpec {
        let encoder =
            proto::nets::EncoderSpec { channels: 3, height: 9, width: 9, filters: 2, layers: 2, strided: 1, features: 3 };
        proto::nets::NetSpec {
            obs_dim: encoder.input_len(),
            act_dim: 2,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            encoder: Some(encoder),
            ..fuzz::small_spec()
        }
    }

    fn weights() -> io::Weights {
        let spec = fuzz::small_spec();
        let mut rng = actor::explore::stream(3, 1);
        let mut w = TanhGaussian::init(&spec, &mut rng).unwrap().weights(&spec);
        w.extend(Critics::init(&spec, &mut rng).unwrap().weights(&spec, QRole::Online));
        w
    }

    pub fn write_all() {
        let run = RunId(0x0123_4567_89ab_cdef_0011_2233_4455_6677);
        let spec = fuzz::small_spec();
        let t = Transition {
            obs: vec![0.5; 11],
            action: vec![0.1, -0.2, 0.3],
            reward: -3.5,
            next_obs: vec![0.6; 11],
            terminated: false,
            truncated: true,
        };
        let bodies = [
            (
                "transitions",
                Body::Transitions(TransitionBatch {
                    actor_id: 3,
                    seq: 11,
                    policy_version: 17,
                    env_steps: 4096,
                    transitions: vec![t.clone(), t],
                    episodes: vec![EpisodeReport { episode_return: -12.25, length: 200 }],
                    // A selecting actor's account, so the fuzzer starts from one.
                    selection: Some(proto::wire::SelectionReport {
                        counts: proto::wire::SelectionCounts { selections: 32, select_s: 0.004, ..Default::default() },
                        model: Some(proto::wire::ModelSummary {
                            version: 2,
                            n_clusters: 9,
                            build_s: 0.1,
                            expert_fraction_top5: 0.5,
                        }),
                        return_corr: Some(0.25),
                        margin_corr: Some(-0.5),
                    }),
                }),
            ),
            (
                "weights",
                Body::Weights(PolicyWeights {
                    version: 9,
                    updates: 1000,
                    env: "hopper-v3".into(),
                    spec: spec.clone(),
                    sent_unix_ns: 1_700_000_000_000_000_000,
                    safetensors: io::to_bytes(&weights()).unwrap(),
                }),
            ),
            ("model", Body::ClusterModel(model(false))),
            ("model-knn", Body::ClusterModel(model(true))),
            ("ack", Body::Ack(Ack { actor_id: 3, seq: 11, learner_steps: 8192, policy_version: 17 })),
            ("heartbeat", Body::Heartbeat(Heartbeat { role: Role::Clusterer, id: 0, uptime_s: 12.5 })),
            ("hello", Body::Hello(Hello { env: "hopper-v3".into(), spec: spec.clone(), learning_starts: 5000, gamma: 0.99 })),
            (
                // A policy with an image encoder in front, as a picture run publishes it.
                "weights-pictures",
                Body::Weights(PolicyWeights {
                    version: 2,
                    updates: 10,
                    env: "lane-change-v0".into(),
                    spec: picture_spec(),
                    sent_unix_ns: 1_700_000_000_000_000_000,
                    safetensors: io::to_bytes(
                        &TanhGaussian::init(&picture_spec(), &mut actor::explore::stream(4, 4)).unwrap().weights(&picture_spec()),
                    )
                    .unwrap(),
                }),
            ),
        ];
        for (name, body) in &bodies {
            let frame = wire::encode(run, body).unwrap();
            put("frame", name, &frame);
            if let Body::ClusterModel(_) = body {
                // What follows the header and the variant tag.
                put("cluster_model", name, &frame[23..]);
            }
        }
        put("weights", "policy-and-critics", &io::to_bytes(&weights()).unwrap());

        let env = actor::env::make("hopper-v3").unwrap();
        let (obs_space, act_space) = (env.spec().observation.clone(), env.spec().action.clone());
        let tmp = std::env::temp_dir().join(format!("ss-fuzz-seeds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let mut env = env;
        let data = actor::eval::record(env.as_mut(), actor::eval::Driver::Policy(&tiny_policy()), 2, 0).unwrap();
        // Two short episodes keep the seed small: cut them.
        let mut data = data;
        for e in &mut data.episodes {
            let n = e.actions.len().min(5);
            e.actions.truncate(n * 3);
            e.rewards.truncate(n);
            e.terminations.truncate(n);
            e.truncations.truncate(n);
            e.observations.truncate((n + 1) * 11);
            if let Some(last) = e.truncations.last_mut() {
                *last = true;
            }
        }
        data.write_minari(&tmp.join("minari"), "fuzz/hopper-v0", &obs_space, &act_space, "seed").unwrap();
        put("dataset", "minari", &std::fs::read(tmp.join("minari/data/main_data.hdf5")).unwrap());

        let mut cfg = learner::config::TrainConfig::preset(learner::config::Preset::Cleanrl, "hopper-v3");
        (cfg.steps, cfg.learning_starts, cfg.buffer_size, cfg.hidden) = (120, 100, 1000, spec.hidden.clone());
        (cfg.eval_every, cfg.eval_episodes, cfg.batch_size) = (0, 1, 16);
        let run_dir = tmp.join("run");
        learner::train::Trainer::new(cfg, &run_dir, false).unwrap().run(&AtomicBool::new(false)).unwrap();
        let ck = run_dir.join("checkpoint");
        let read = |n: &str| std::fs::read(ck.join(n)).unwrap();
        let packed = fuzz::pack_checkpoint(
            &read("state.json"),
            &read("weights.safetensors"),
            &read("optimizer.safetensors"),
            &read("replay.safetensors"),
        );
        put("checkpoint", "hopper-120-steps", &packed);
        let _ = std::fs::remove_dir_all(&tmp);
    }

    fn tiny_policy() -> TanhGaussian {
        TanhGaussian::init(&fuzz::small_spec(), &mut actor::explore::stream(9, 9)).unwrap()
    }
}

/// The inputs that crash libhdf5 itself: `--expert-dataset` reads in a child, so each is an
/// error that names the file, and this process lives on. Under the child's memory cap some no
/// longer crash it (a huge allocation fails and libhdf5 reports it): either is an error.
#[test]
fn files_that_crash_libhdf5_are_errors_that_name_the_file() {
    let crashes = Path::new(env!("CARGO_MANIFEST_DIR")).join("libhdf5-crashes");
    let mut seen = 0;
    let scratch = std::env::temp_dir().join(format!("ss-libhdf5-crash-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    for entry in std::fs::read_dir(&crashes).unwrap() {
        let input = entry.unwrap().path();
        if !input.file_name().is_some_and(|n| n.to_string_lossy().starts_with("crash-")) {
            continue;
        }
        let file = scratch.join("main_data.hdf5");
        std::fs::copy(&input, &file).unwrap();
        let err = actor::dataset::Dataset::load(&file).expect_err("a crashing file was accepted").to_string();
        let why = err.contains("the reader died") || err.contains("H5");
        assert!(err.contains(&file.display().to_string()) && why, "{}: {err}", input.display());
        seen += 1;
    }
    assert!(seen > 0, "no crash- inputs in {}", crashes.display());
    // And a good file still loads through the child.
    let good = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/hopper-v3-expert");
    let data = actor::dataset::Dataset::load(&good).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((data.obs_dim, data.act_dim), (11, 3));
    assert!(data.total_steps() > 0);
    let _ = std::fs::remove_dir_all(&scratch);
}

/// The inputs that once took the fuzzer past its memory limit (regressions/README): each is now
/// refused before libhdf5 reads an array, naming the field and what is wrong with its shape or
/// chunks, or (the superblock) fails to open under the cap.
/// The inputs whose superblock makes H5Fopen itself allocate gigabytes (regressions/README):
/// under the cap the open fails, before any of our code reads an array.
const SUPERBLOCKS: [&str; 5] = [
    "oom-08af185a116dcd8e00e05abe4b5650970681dcbf",
    "oom-344db673d4b1ef481d0138a86cbb0233a0de5a62",
    "oom-48d2acdece85947382cc72b405898797f35728cf",
    "oom-71695ff415cf5abdec21fdc2df32015b600301d4",
    "oom-bc527a4c9f6795eaab08c7568e55d893bdd859ca",
];

#[test]
fn files_that_asked_for_gigabytes_are_refused_by_what_is_wrong() {
    actor::dataset::cap_memory(1 << 30).unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions/dataset");
    let scratch = std::env::temp_dir().join(format!("ss-rss-regression-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let mut seen = 0;
    // Any libhdf5 error says "H5", so only the superblocks may be refused by libhdf5, and only in
    // its open: were check_array to let another input through, its read would fail under the cap
    // with "H5" too.
    let mut refused_by_libhdf5 = Vec::new();
    for input in files(&dir) {
        let name = input.file_name().unwrap().to_string_lossy().to_string();
        if !(name.starts_with("oom-") || name.starts_with("timeout-")) {
            continue;
        }
        let file = scratch.join("main_data.hdf5");
        std::fs::copy(&input, &file).unwrap();
        let err = actor::dataset::Dataset::load_in_process(&file).expect_err(&name).to_string();
        let named = ["expected 1-D or 2-D", "-D chunks", "chunks of", "stores only"].iter().any(|w| err.contains(w));
        if !named {
            assert!(err.contains("H5Fopen()"), "{name}: {err}");
            refused_by_libhdf5.push(name);
        }
        seen += 1;
    }
    assert!(seen >= 24, "{seen} oom-/timeout- inputs in {}", dir.display());
    assert_eq!(refused_by_libhdf5, SUPERBLOCKS, "the inputs that only libhdf5's open refuses");
    let _ = std::fs::remove_dir_all(&scratch);
}
