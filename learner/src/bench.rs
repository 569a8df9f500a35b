//! Update throughput: milliseconds per critic step, policy step and action sample at the
//! preset's sizes, on random data. What `learner bench-update` prints.

use std::time::Instant;

use proto::Transition;
use proto::nets::NetSpec;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::replay::ReplayBuffer;
use crate::rng::{standard_normal, stream};
use crate::sac::Sac;

#[derive(Debug, Serialize)]
pub struct UpdateBench {
    /// The machine ([`crate::host::describe`]): a figure is only comparable on the same one.
    pub cpu: String,
    pub env: String,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub threads: String,
    /// Q networks, whether layer norm is in them, whether they are CrossQ's, and their widths.
    pub critics: usize,
    pub critic_norm: bool,
    pub crossq: bool,
    pub critic_hidden: Vec<usize>,
    pub critic_ms: f64,
    pub actor_ms: f64,
    pub target_ms: f64,
    pub sample_action_ms: f64,
    /// One critic + one actor update, the cost of an env step at UTD 1 with CleanRL's schedule.
    pub update_pair_ms: f64,
    /// Update pairs per second (what the learner sustains at UTD 1).
    pub updates_per_s: f64,
    /// Picture observations: their side in pixels (the image encoder is in every update).
    pub image_size: Option<usize>,
    /// Selective sampling's choice (m candidates, classify, K-means into k_a groups, softmax),
    /// against a 32-cluster model. Not timed with pictures (clustering reads the embedding there).
    pub selective_choice_ms: Option<f64>,
    /// `selective_choice_ms` over the plain per-step cost (sample + update pair).
    pub selective_overhead: Option<f64>,
    /// GFLOP/s of one 1024³ f32 matmul on the same pool: the practical ceiling of this machine.
    pub matmul_peak_gflops: f64,
    /// GFLOP/s of gemm alone over the update pair's matmuls at their sizes (the list
    /// `scripts/bench-matmul-torch.py` times in torch): the ceiling at these shapes. Vector
    /// observations only.
    pub update_matmul_gflops: Option<f64>,
    /// The update pair's useful FLOPs (forward + backward as in `proto::nets`) per second.
    /// The convolutions count as a direct convolution does them: where the Winograd kernels
    /// run, fewer multiplies are done, so this can pass the ceiling.
    pub update_gflops: Option<f64>,
    /// Pictures: the image encoder's GFLOP per update pair (see [`encoder_flops`]), and the
    /// update pair's GFLOP/s counting the encoder and the MLPs.
    pub encoder_gflop: Option<f64>,
    /// `update_gflops` over `matmul_peak_gflops`.
    pub vs_ceiling: Option<f64>,
}

/// Multiply-adds of one forward pass of `enc` on one picture, split into the convolutions',
/// the first convolution's, and the linear layer's.
fn encoder_macs(enc: &proto::nets::EncoderSpec) -> (f64, f64, f64) {
    let (mut h, mut w, mut cin) = (enc.height, enc.width, enc.channels);
    let (mut convs, mut first) = (0.0, 0.0);
    for l in 0..enc.layers {
        let s = enc.stride(l);
        (h, w) = ((h - 3) / s + 1, (w - 3) / s + 1);
        let macs = (h * w * enc.filters * cin * 9) as f64;
        if l == 0 {
            first = macs;
        }
        convs += macs;
        cin = enc.filters;
    }
    (convs, first, (enc.flat() * enc.features) as f64)
}

/// FLOPs of the image encoder in one update pair at `batch`, as the learner runs it (DrQ-v2's
/// schedule): three forward passes (the batch's pictures, and the next pictures through the
/// encoder and through its target), the weight gradient (one pass's work) and the input
/// gradient of every layer but the first convolution. `scripts/bench-pixels-torch.py` counts
/// the same.
pub fn encoder_flops(enc: &proto::nets::EncoderSpec, batch: usize) -> f64 {
    let (convs, first, fc) = encoder_macs(enc);
    let pass = convs + fc;
    2.0 * batch as f64 * (3.0 * pass + pass + (convs - first) + fc)
}

/// FLOPs of one critic step and one policy step for `spec` at `batch`: the matmuls of
/// [`update_matmuls`] (the element-wise work is not counted).
fn update_flops(spec: &NetSpec, batch: usize) -> f64 {
    update_matmuls(spec, batch).iter().map(|&(m, k, n)| 2.0 * (m * k * n) as f64).sum()
}

/// `(m, k, n)` of every matmul of one update pair as `proto::nets` runs it: critic step (policy and
/// 2 target Qs forward, N Qs forward + backward: dW and dX; CrossQ: no targets, the N Qs on
/// twice the rows), policy step (policy forward + backward, N Qs forward + input-gradient
/// backward; the critics' weight gradients are skipped). The normalisations' element-wise
/// work is not counted.
fn update_matmuls(spec: &NetSpec, batch: usize) -> Vec<(usize, usize, usize)> {
    let layers = |dims: &[usize], rows: usize| dims.windows(2).map(|w| (rows, w[0], w[1])).collect::<Vec<_>>();
    let mut q = vec![spec.obs_dim + spec.act_dim];
    q.extend(spec.critic_hidden());
    q.push(1);
    let mut p = vec![spec.obs_dim];
    p.extend(&spec.hidden);
    let h = *spec.hidden.last().unwrap_or(&spec.obs_dim);
    let (fq, mut fp) = (layers(&q, batch), layers(&p, batch));
    fp.extend([(batch, h, spec.act_dim); 2]);
    let dw = |l: &[(usize, usize, usize)]| l.iter().map(|&(m, i, o)| (o, m, i)).collect::<Vec<_>>();
    let dx = |l: &[(usize, usize, usize)]| l.iter().map(|&(m, i, o)| (m, o, i)).collect::<Vec<_>>();
    let mut out = fp.clone();
    let crossq = spec.critic.renorm;
    if !crossq {
        for _ in 0..2 {
            out.extend(&fq); // the target pair's Q
        }
    }
    let fit = if crossq { layers(&q, 2 * batch) } else { fq.clone() };
    for _ in 0..spec.critic.count {
        out.extend(&fit);
        out.extend(dw(&fit));
        out.extend(dx(&fit));
    }
    out.extend(&fp);
    out.extend(dw(&fp));
    out.extend(dx(&fp));
    for _ in 0..spec.critic.count {
        out.extend(&fq);
        out.extend(dx(&fq));
    }
    out
}

/// Milliseconds per call of a closure, as `bench_update` times them.
type Timer<'a> = dyn Fn(&mut dyn FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> + 'a;

/// GFLOP/s of one 1024³ f32 matmul on the pool.
fn matmul_peak(rng: &mut crate::rng::Rng64, time: &Timer<'_>) -> anyhow::Result<f64> {
    let n = 1024;
    let a: Vec<f32> = standard_normal(rng, n * n);
    let mut c = vec![0.0f32; n * n];
    let peak_s = time(&mut || {
        proto::nets::kernel::matmul(
            &mut c,
            proto::nets::kernel::View::rows(&a, n, n),
            proto::nets::kernel::View::rows(&a, n, n),
            false,
        );
        Ok(())
    })? / 1e3;
    Ok(2.0 * (n * n * n) as f64 / peak_s / 1e9)
}

pub fn bench_update(cfg: &TrainConfig, iters: u32) -> anyhow::Result<UpdateBench> {
    proto::nets::kernel::init_threads(cfg.threads);
    let env = actor::env::make_with(&cfg.env, &cfg.env_config)?;
    let spec = cfg.net_spec(env.spec(), env.picture());
    let pictures = spec.encoder.is_some();
    let hyper = cfg.sac_hyper();
    let mut rng = stream(0, 0);
    let mut sac = Sac::new(spec.clone(), hyper, &mut rng)?;
    let stored = if pictures { 2 * cfg.batch_size } else { 10_000 };
    let mut replay = ReplayBuffer::new(spec.obs_dim, spec.act_dim, stored);
    let observation = |rng: &mut crate::rng::Rng64| -> Vec<f32> {
        use rand::Rng;
        match pictures {
            true => (0..spec.obs_dim).map(|_| rng.random_range(0..=255u32) as f32).collect(),
            false => standard_normal(rng, spec.obs_dim),
        }
    };
    for _ in 0..stored {
        let obs = observation(&mut rng);
        let next_obs = observation(&mut rng);
        let action: Vec<f32> = standard_normal(&mut rng, spec.act_dim).iter().map(|v| v.tanh()).collect();
        replay.push(&Transition { obs, action, reward: 1.0, next_obs, terminated: false, truncated: false })?;
    }
    let time = |f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        for _ in 0..5 {
            f()?;
        }
        let t = Instant::now();
        for _ in 0..iters {
            f()?;
        }
        Ok(t.elapsed().as_secs_f64() * 1e3 / iters as f64)
    };
    let batch = replay.sample(cfg.batch_size, &mut rng);
    let mut r2 = stream(1, 1);
    let critic_ms = time(&mut || Ok(sac.update_critic(&batch, &mut r2).map(|_| ())?))?;
    let actor_ms = time(&mut || Ok(sac.update_actor(&batch, &mut r2).map(|_| ())?))?;
    let target_ms = time(&mut || {
        sac.update_targets();
        Ok(())
    })?;
    let obs = batch.obs[..spec.obs_dim].to_vec();
    let sample_action_ms = time(&mut || {
        sac.sample_action(&obs, &mut r2);
        Ok(())
    })?;
    let update_pair_ms = critic_ms + actor_ms + target_ms;
    let matmul_peak_gflops = matmul_peak(&mut rng, &time)?;
    let mut result = UpdateBench {
        cpu: crate::host::describe(),
        env: cfg.env.clone(),
        hidden: cfg.hidden.clone(),
        batch_size: cfg.batch_size,
        threads: rayon::current_num_threads().to_string(),
        critics: cfg.critics,
        critic_norm: cfg.critic_norm,
        crossq: cfg.crossq,
        critic_hidden: spec.critic_hidden().to_vec(),
        critic_ms,
        actor_ms,
        target_ms,
        sample_action_ms,
        update_pair_ms,
        updates_per_s: 1e3 / update_pair_ms,
        image_size: spec.encoder.as_ref().map(|e| e.height),
        selective_choice_ms: None,
        selective_overhead: None,
        matmul_peak_gflops,
        update_matmul_gflops: None,
        update_gflops: None,
        encoder_gflop: None,
        vs_ceiling: None,
    };
    if let Some(enc) = &spec.encoder {
        // The MLPs read the encoder's features.
        let mlp = NetSpec { obs_dim: enc.features, encoder: None, ..spec.clone() };
        let flops = encoder_flops(enc, cfg.batch_size) + update_flops(&mlp, cfg.batch_size);
        let gflops = flops / (update_pair_ms / 1e3) / 1e9;
        result.encoder_gflop = Some(encoder_flops(enc, cfg.batch_size) / 1e9);
        result.update_gflops = Some(gflops);
        result.vs_ceiling = Some(gflops / matmul_peak_gflops);
        return Ok(result);
    }
    // A 32-cluster model over random buffer rows, as a rebuild would make.
    let dim = spec.obs_dim + spec.act_dim;
    let rows = standard_normal(&mut rng, 4096 * dim);
    let km = proto::cluster::kmeans::kmeans(&rows, dim, 32, 20, &mut rng);
    let model = proto::cluster::ClusterModel {
        version: 1,
        env_steps: 0,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        scaler: None,
        values: (0..km.centroids.len() / dim).map(|i| i as f32).collect(),
        centroids: km.centroids,
        expert_fraction_top5: 0.0,
        eta_std: 1.0,
        build_s: 0.25,
        neighbours: None,
        proposals: None,
        encoder_version: None,
    };
    let sel = actor::select::SelectConfig { mode: actor::select::Exploration::Softmax, ..Default::default() };
    let selective_choice_ms = time(&mut || {
        let cands = sac.sample_candidates(&obs, sel.candidates, &mut r2);
        std::hint::black_box(actor::select::choose(&sel, &obs, &cands, spec.act_dim, Some(&model), None, &mut r2));
        Ok(())
    })?;
    let shapes = update_matmuls(&spec, cfg.batch_size);
    let mut mats: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = shapes
        .iter()
        .map(|&(m, k, n)| (standard_normal(&mut rng, m * k), standard_normal(&mut rng, k * n), vec![0.0; m * n]))
        .collect();
    let list_s = time(&mut || {
        for (&(m, k, n), (a, b, c)) in shapes.iter().zip(mats.iter_mut()) {
            proto::nets::kernel::matmul(
                c,
                proto::nets::kernel::View::rows(a, m, k),
                proto::nets::kernel::View::rows(b, k, n),
                false,
            );
        }
        Ok(())
    })? / 1e3;
    let list_flops = update_flops(&spec, cfg.batch_size);
    result.selective_choice_ms = Some(selective_choice_ms);
    result.selective_overhead = Some(selective_choice_ms / (update_pair_ms + sample_action_ms));
    result.update_matmul_gflops = Some(list_flops / list_s / 1e9);
    result.update_gflops = Some(update_flops(&spec, cfg.batch_size) / (update_pair_ms / 1e3) / 1e9);
    result.vs_ceiling = result.update_gflops.map(|g| g / matmul_peak_gflops);
    Ok(result)
}
