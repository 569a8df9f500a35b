use candle_core::{Device, Tensor, Var};
use rand::SeedableRng;

use super::oracle;
use super::*;

fn spec(mode: LogStdMode) -> NetSpec {
    NetSpec {
        obs_dim: 3,
        act_dim: 2,
        hidden: vec![8, 8],
        log_std: mode,
        action_low: vec![-2.0, 0.0],
        action_high: vec![2.0, 1.0],
        encoder: None,
        critic: Default::default(),
    }
}

fn rng(seed: u64) -> rand_pcg::Pcg64 {
    rand_pcg::Pcg64::seed_from_u64(seed)
}

fn weights(spec: &NetSpec, prefix: &str) -> Weights {
    init_weights(spec, prefix, &mut rng(prefix.len() as u64))
}

fn t(v: &[f32], rows: usize) -> Tensor {
    Tensor::from_slice(v, (rows, v.len() / rows), &Device::Cpu).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * scale, "{what}[{k}]: {x} vs candle {y}");
    }
}

#[test]
fn log_prob_matches_the_density_formula() {
    let spec = spec(LogStdMode::TanhRescale);
    let w = weights(&spec, "policy");
    let p = TanhGaussian::from_weights(&spec, &w, true).unwrap();
    let (obs, eps) = ([0.1f32, -0.2, 0.3], [0.5f32, -1.0]);
    let pass = p.forward(obs.to_vec(), 1, eps.to_vec());
    let (mean, log_std) = oracle::Policy::load(&spec, &oracle::from_engine(&w).unwrap()).unwrap().gaussian(&t(&obs, 1)).unwrap();
    let (m, ls) = (flat(&mean), flat(&log_std));
    let (scale, shift) = ([2.0f64, 0.5], [0.0f64, 0.5]);
    let mut want = 0.0;
    for j in 0..2 {
        let (mu, sd) = (m[j] as f64, (ls[j] as f64).exp());
        let x = mu + sd * eps[j] as f64;
        let y = x.tanh();
        assert!((pass.action[j] as f64 - (y * scale[j] + shift[j])).abs() < 1e-5);
        let normal = -0.5 * ((x - mu) / sd).powi(2) - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        want += normal - (scale[j] * (1.0 - y * y) + 1e-6).ln();
    }
    assert!((pass.log_prob[0] as f64 - want).abs() < 1e-4, "{} vs {want}", pass.log_prob[0]);
    // Deterministic actions lie inside the bounds.
    let a = p.mode(&obs, 1);
    assert!((-2.0..=2.0).contains(&a[0]) && (0.0..=1.0).contains(&a[1]));
}

#[test]
fn rejects_missing_misshapen_and_nan_weights() {
    let spec = spec(LogStdMode::TanhRescale);
    let mut w = weights(&spec, "policy");
    w.remove("policy.mean.bias");
    assert!(matches!(TanhGaussian::from_weights(&spec, &w, true), Err(NetError::Missing(n)) if n == "policy.mean.bias"));
    let mut w = weights(&spec, "policy");
    w.insert("policy.fc0.bias".into(), Array { shape: vec![7], data: vec![0.0; 7] });
    assert!(matches!(TanhGaussian::from_weights(&spec, &w, true), Err(NetError::Shape { .. })));
    let mut w = weights(&spec, "q1");
    w.extend(weights(&spec, "q2"));
    w.insert("q2.fc2.bias".into(), Array { shape: vec![1], data: vec![f32::NAN] });
    assert!(matches!(Critics::from_weights(&spec, &w, QRole::Online, true), Err(NetError::NotFinite(n)) if n == "q2.fc2.bias"));
    let q = Critics::from_weights(&spec, &w, QRole::Online, false).unwrap();
    assert_eq!(q.value(&[0.0; 12], &[0.0; 8], 4).len(), 4);
}

/// A spec from a file or the network with no hidden layer, a zero width or mismatched bounds is
/// an error, not an index panic in the forward pass.
#[test]
fn malformed_specs_are_refused() {
    let good = spec(LogStdMode::TanhRescale);
    let w = weights(&good, "policy");
    let mut q = weights(&good, "q1");
    q.extend(weights(&good, "q2"));
    for (what, bad) in [
        ("no hidden layer", NetSpec { hidden: vec![], ..good.clone() }),
        ("zero width", NetSpec { hidden: vec![8, 0], ..good.clone() }),
        ("bounds", NetSpec { action_low: vec![-1.0], ..good.clone() }),
        ("inverted bounds", NetSpec { action_low: vec![2.0, 0.0], ..good.clone() }),
        ("no actions", NetSpec { act_dim: 0, action_low: vec![], action_high: vec![], ..good.clone() }),
    ] {
        let err = TanhGaussian::from_weights(&bad, &w, true).err().unwrap_or_else(|| panic!("{what}: accepted"));
        assert!(matches!(err, NetError::Spec(_)), "{what}: {err}");
        assert!(Critics::from_weights(&bad, &q, QRole::Online, true).is_err(), "{what}");
    }
}

#[test]
fn forward_passes_match_candle() {
    for mode in [LogStdMode::TanhRescale, LogStdMode::Clamp] {
        let spec = spec(mode);
        let w = weights(&spec, "policy");
        let engine = TanhGaussian::from_weights(&spec, &w, true).unwrap();
        let reference = oracle::Policy::load(&spec, &oracle::from_engine(&w).unwrap()).unwrap();
        let mut r = rng(4);
        // Large inputs drive the log-std head into both clamps.
        let obs: Vec<f32> = standard_normal(&mut r, 5 * 3).iter().map(|v| 4.0 * v).collect();
        let eps = standard_normal(&mut r, 5 * 2);
        let pass = engine.forward(obs.clone(), 5, eps.clone());
        let want = reference.sample(&t(&obs, 5), &t(&eps, 5)).unwrap();
        close(&pass.action, &flat(&want.action), 1e-5, "action");
        close(&pass.log_prob, &flat(&want.log_prob), 1e-5, "log_prob");
        close(&engine.mode(&obs, 5), &flat(&reference.mode(&t(&obs, 5)).unwrap()), 1e-5, "mode");
    }
}

fn vars(w: &Weights) -> (Vec<Var>, oracle::Weights) {
    let vs: Vec<Var> = w
        .values()
        .map(|a| Var::from_tensor(&Tensor::from_slice(&a.data, a.shape.as_slice(), &Device::Cpu).unwrap()).unwrap())
        .collect();
    (vs.clone(), w.keys().cloned().zip(vs.iter().map(|v| v.as_tensor().clone())).collect())
}

#[test]
fn policy_gradients_match_candle_autograd() {
    for mode in [LogStdMode::TanhRescale, LogStdMode::Clamp] {
        let spec = spec(mode);
        let w = weights(&spec, "policy");
        let engine = TanhGaussian::from_weights(&spec, &w, true).unwrap();
        let mut r = rng(8);
        let b = 16;
        let obs: Vec<f32> = standard_normal(&mut r, b * 3).iter().map(|v| 3.0 * v).collect();
        let eps = standard_normal(&mut r, b * 2);
        let d_action = standard_normal(&mut r, b * 2);
        let d_log_prob = 0.37f32;
        let pass = engine.forward(obs.clone(), b, eps.clone());
        let mut grads = engine.zeros_like();
        engine.backward(&pass, &d_action, d_log_prob, &mut grads);
        // loss = Σ d_action·action + d_log_prob·Σ log_prob, through candle.
        let (vs, cw) = vars(&w);
        let s = oracle::Policy::load(&spec, &cw).unwrap().sample(&t(&obs, b), &t(&eps, b)).unwrap();
        let loss = ((s.action * t(&d_action, b)).unwrap().sum_all().unwrap()
            + (s.log_prob.sum_all().unwrap() * d_log_prob as f64).unwrap())
        .unwrap();
        let g = loss.backward().unwrap();
        // BTreeMap order on both sides: match by name.
        let ours = grads.weights(&spec);
        for ((name, _), v) in w.iter().zip(&vs) {
            close(&ours[name].data, &flat(g.get(v.as_tensor()).unwrap()), 1e-4, name);
        }
    }
}

/// The twin, and an ensemble of 3 with layer norm: outputs, value, weight and action gradients.
#[test]
fn critic_gradients_match_candle_autograd() {
    for critic in [CriticSpec::default(), CriticSpec { count: 3, norm: true, ..CriticSpec::default() }] {
        critics_match_candle(NetSpec { critic, ..spec(LogStdMode::TanhRescale) });
    }
}

fn critics_match_candle(spec: NetSpec) {
    let prefixes = QRole::Online.prefixes(spec.critic.count);
    let mut w = Weights::new();
    for p in &prefixes {
        w.extend(weights(&spec, p));
    }
    // Layer norm starts at scale 1 and shift 0; other values test its affine part.
    let mut r = rng(7);
    for (name, a) in w.iter_mut().filter(|(n, _)| n.contains(".ln")) {
        let shift = if name.ends_with("weight") { 1.0 } else { 0.0 };
        a.data = standard_normal(&mut r, a.data.len()).into_iter().map(|v| shift + 0.3 * v).collect();
    }
    let engine = Critics::from_weights(&spec, &w, QRole::Online, true).unwrap();
    let mut r = rng(12);
    let b = 16;
    let (obs, act) = (standard_normal(&mut r, b * 3), standard_normal(&mut r, b * 2));
    let d: Vec<Vec<f32>> = prefixes.iter().map(|_| standard_normal(&mut r, b)).collect();
    let passes = engine.forward(&obs, &act, b);
    let mut grads = engine.zeros_like();
    engine.backward_params(&passes, &d, &mut grads);
    let da = engine.action_grad(&passes, &d);
    let (vs, cw) = vars(&w);
    let a = Var::from_tensor(&t(&act, b)).unwrap();
    let qs: Vec<Tensor> = prefixes
        .iter()
        .map(|p| oracle::QNet::load(&spec, p, &cw).unwrap().forward(&t(&obs, b), a.as_tensor()).unwrap())
        .collect();
    for (k, q) in qs.iter().enumerate() {
        close(passes[k].output(), &flat(q), 1e-5, &prefixes[k]);
    }
    let want = match qs.as_slice() {
        [q1, q2] => q1.minimum(q2).unwrap(),
        _ => (Tensor::stack(&qs, 0).unwrap().sum(0).unwrap() / qs.len() as f64).unwrap(),
    };
    close(&engine.value(&obs, &act, b), &flat(&want), 1e-5, "value");
    let mut loss = Tensor::zeros((), candle_core::DType::F32, &Device::Cpu).unwrap();
    for (q, d) in qs.iter().zip(&d) {
        loss = (loss + (q * t(d, b)).unwrap().sum_all().unwrap()).unwrap();
    }
    let g = loss.backward().unwrap();
    let ours = grads.weights(&spec, QRole::Online);
    assert_eq!(ours.len(), w.len());
    for ((name, _), v) in w.iter().zip(&vs) {
        close(&ours[name].data, &flat(g.get(v.as_tensor()).unwrap()), 1e-4, name);
    }
    close(&da, &flat(g.get(a.as_tensor()).unwrap()), 1e-4, "action gradient");
}

/// CrossQ's critics: batch renormalisation in front of every layer, critics wider than the
/// policy, at random running statistics and affine parts. By the running statistics (the
/// policy step's critic), by the batch's (before the warm-up ends), and by the batch's
/// renormalised with r and d clipped hard enough that both clip: outputs, weight and action
/// gradients against candle; then the running statistics' step.
#[test]
fn renormalised_critic_gradients_match_candle_autograd() {
    let critic = CriticSpec { renorm: true, hidden: vec![6, 5], ..CriticSpec::default() };
    let spec = NetSpec { critic, ..spec(LogStdMode::TanhRescale) };
    let prefixes = QRole::Online.prefixes(2);
    let mut w = Weights::new();
    for p in &prefixes {
        w.extend(weights(&spec, p));
        w.extend(init_statistics(&spec, p));
    }
    assert!(w.contains_key("q2.bn2.running_var") && w["q1.bn0.weight"].shape == vec![5], "names and shapes");
    let mut r = rng(9);
    for (name, a) in w.iter_mut().filter(|(n, _)| n.contains(".bn")) {
        let z = standard_normal(&mut r, a.data.len());
        a.data = match name.rsplit('.').next() {
            Some("weight") => z.iter().map(|v| 1.0 + 0.3 * v).collect(),
            Some("running_var") => z.iter().map(|v| 0.5 + v * v).collect(),
            _ => z.iter().map(|v| 0.5 * v).collect(),
        };
    }
    let trained: Weights = w.iter().filter(|(n, _)| !n.contains("running")).map(|(n, a)| (n.clone(), a.clone())).collect();
    let engine = Critics::from_weights(&spec, &w, QRole::Online, true).unwrap();
    assert_eq!(engine.weights(&spec, QRole::Online), w, "every tensor round-trips, statistics included");
    let b = 12;
    let mut r = rng(13);
    let (obs, act) = (standard_normal(&mut r, b * 3), standard_normal(&mut r, b * 2));
    let d: Vec<Vec<f32>> = prefixes.iter().map(|_| standard_normal(&mut r, b)).collect();
    for mode in [None, Some(None), Some(Some((1.05f32, 0.1f32)))] {
        let passes = match mode {
            None => engine.forward(&obs, &act, b),
            Some(clip) => engine.forward_train(&obs, &act, b, clip),
        };
        let mut grads = engine.zeros_like();
        engine.backward_params(&passes, &d, &mut grads);
        let da = engine.action_grad(&passes, &d);
        let (vs, cw) = vars(&trained);
        let mut cw = cw;
        for (n, a) in w.iter().filter(|(n, _)| n.contains("running")) {
            cw.insert(n.clone(), t(&a.data, 1).reshape(a.data.len()).unwrap());
        }
        let a = Var::from_tensor(&t(&act, b)).unwrap();
        let mut loss = Tensor::zeros((), candle_core::DType::F32, &Device::Cpu).unwrap();
        for (k, p) in prefixes.iter().enumerate() {
            let q = oracle::QNet::load(&spec, p, &cw).unwrap().forward_with(&t(&obs, b), a.as_tensor(), mode).unwrap();
            close(passes[k].output(), &flat(&q), 1e-5, &format!("{p} {mode:?}"));
            loss = (loss + (q * t(&d[k], b)).unwrap().sum_all().unwrap()).unwrap();
        }
        let g = loss.backward().unwrap();
        let ours = grads.weights(&spec, QRole::Online);
        for ((name, _), v) in trained.iter().zip(&vs) {
            close(&ours[name].data, &flat(g.get(v.as_tensor()).unwrap()), 1e-4, &format!("{name} {mode:?}"));
        }
        close(&da, &flat(g.get(a.as_tensor()).unwrap()), 1e-4, &format!("action gradient {mode:?}"));
        if mode.is_some() {
            let mut moved = engine.clone();
            moved.track(&passes, 0.25);
            let after = moved.weights(&spec, QRole::Online);
            // The first layer's input is the batch itself: its statistics are the rows'.
            let input = super::critic::concat_rows(&obs, 3, &act, 2, b);
            for f in 0..5 {
                let col: Vec<f64> = (0..b).map(|i| input[i * 5 + f] as f64).collect();
                let mean = col.iter().sum::<f64>() / b as f64;
                let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / b as f64;
                let (m0, v0) = (w["q1.bn0.running_mean"].data[f] as f64, w["q1.bn0.running_var"].data[f] as f64);
                assert!((after["q1.bn0.running_mean"].data[f] as f64 - (0.75 * m0 + 0.25 * mean)).abs() < 1e-5);
                assert!((after["q1.bn0.running_var"].data[f] as f64 - (0.75 * v0 + 0.25 * var)).abs() < 1e-5);
            }
        }
    }
    // A negative variance from a file is refused by name.
    let mut bad = w.clone();
    bad.get_mut("q1.bn1.running_var").unwrap().data[0] = -1.0;
    let err = Critics::from_weights(&spec, &bad, QRole::Online, true).unwrap_err().to_string();
    assert!(err.contains("q1.bn1.running_var"), "{err}");
}

#[test]
fn weights_survive_safetensors_and_bad_files_are_named() {
    let spec = spec(LogStdMode::TanhRescale);
    let p = TanhGaussian::init(&spec, &mut rng(1)).unwrap();
    let bytes = io::to_bytes(&p.weights(&spec)).unwrap();
    let back = TanhGaussian::from_weights(&spec, &io::from_bytes(&bytes).unwrap(), true).unwrap();
    assert_eq!(back, p);
    assert!(matches!(io::from_bytes(&bytes[..bytes.len() - 3]), Err(NetError::Format(_))));
    // Another dtype is refused with the tensor's name, not read as garbage.
    let f64s = safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![1], &[0u8; 8]).unwrap();
    let other = safetensors::serialize([("policy.fc0.bias", &f64s)], None).unwrap();
    let err = io::from_bytes(&other).unwrap_err().to_string();
    assert!(err.contains("policy.fc0.bias") && err.contains("F64"), "{err}");
}

/// Two sizes: one too small for the vector kernels' tiles (the scalar path), and one whose
/// stride-1 layers run on them, with a grid that is not square and channels that do not fill a
/// tile. Ten images: two parallel chunks, the second partial.
#[test]
fn encoder_forward_and_gradients_match_candle_autograd() {
    // 4 and 6 filters run on im2col and the direct kernels; 8, every layer on the lane kernels,
    // the stride-1 ones' forward and input gradient on Winograd's (`winograd.rs`; 17×14 and
    // 15×12 outputs: an odd side's last tiles read past the edge).
    for (h, w, filters) in [(15, 13, 4), (40, 34, 6), (40, 34, 8)] {
        encoder_matches_candle(EncoderSpec { channels: 3, height: h, width: w, filters, layers: 3, strided: 1, features: 6 });
    }
}

/// The lighter encoder: strided layers past the first (their input gradient runs through
/// col2im), with stride-1 layers after them, and with none. Every strided layer's input is
/// odd here: candle 0.11's conv2d backward mis-sizes the input gradient of one that is not.
#[test]
fn a_strided_encoder_matches_candle_autograd() {
    // 5 filters run the strided layers on im2col and the rest on the direct kernels; 8, every
    // layer on the lane kernels (`lanes.rs`), the stride-1 ones partly on Winograd's.
    for (h, w, layers, strided, filters) in [(31, 27, 4, 2, 5), (23, 31, 3, 3, 5), (31, 27, 4, 2, 8), (23, 31, 3, 3, 8)] {
        encoder_matches_candle(EncoderSpec { channels: 3, height: h, width: w, filters, layers, strided, features: 6 });
    }
}

fn encoder_matches_candle(spec: EncoderSpec) {
    let (ih, iw) = (spec.height, spec.width);
    let enc = Encoder::init(&spec, &mut rng(3)).unwrap();
    let b = 10;
    let x: Vec<f32> = (0..b * 3 * ih * iw).map(|i| ((i * 37) % 101) as f32 / 101.0).collect();
    let pass = enc.forward(x.clone(), b);
    let d = standard_normal(&mut rng(5), b * 6);
    let mut grads = enc.zeros_like();
    enc.backward(&pass, &d, &mut grads);

    let w = enc.weights();
    let (vs, cw) = vars(&w);
    let p = |n: &str| cw[n].clone();
    let mut h = Tensor::from_slice(&x, (b, 3, ih, iw), &Device::Cpu).unwrap();
    for l in 0..spec.layers {
        let stride = spec.stride(l);
        let bias = p(&format!("encoder.conv{l}.bias")).reshape((1, spec.filters, 1, 1)).unwrap();
        h = h
            .conv2d(&p(&format!("encoder.conv{l}.weight")), 0, stride, 1, 1)
            .unwrap()
            .broadcast_add(&bias)
            .unwrap()
            .relu()
            .unwrap();
    }
    let h = h.flatten_from(1).unwrap();
    let z = h.matmul(&p("encoder.fc.weight").t().unwrap()).unwrap().broadcast_add(&p("encoder.fc.bias")).unwrap();
    let mean = z.mean_keepdim(1).unwrap();
    let centred = z.broadcast_sub(&mean).unwrap();
    let var = centred.sqr().unwrap().mean_keepdim(1).unwrap();
    let xhat = centred.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap();
    let y = xhat.broadcast_mul(&p("encoder.ln.weight")).unwrap().broadcast_add(&p("encoder.ln.bias")).unwrap().tanh().unwrap();
    close(&pass.features, &flat(&y), 1e-5, "features");
    let g = (y * t(&d, b)).unwrap().sum_all().unwrap().backward().unwrap();
    let ours = grads.weights();
    for ((name, _), v) in w.iter().zip(&vs) {
        close(&ours[name].data, &flat(g.get(v.as_tensor()).unwrap()), 1e-4, name);
    }
    // Weights survive safetensors, and an image too small for the stack is refused.
    let back = Encoder::from_weights(&spec, &io::from_bytes(&io::to_bytes(&w).unwrap()).unwrap(), true).unwrap();
    assert_eq!(back, enc);
    let small = EncoderSpec { height: 6, ..spec };
    assert!(matches!(Encoder::init(&small, &mut rng(1)), Err(NetError::Spec(_))));
}
