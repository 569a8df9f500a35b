use super::*;

fn spec() -> NetSpec {
    NetSpec {
        obs_dim: 3,
        act_dim: 2,
        hidden: vec![8, 8],
        log_std: LogStdMode::TanhRescale,
        action_low: vec![-2.0, 0.0],
        action_high: vec![2.0, 1.0],
    }
}

fn weights(spec: &NetSpec, prefix: &str) -> Weights {
    let mut w = Weights::new();
    for (k, (name, shape, _)) in spec.parameters(prefix).into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| (((i * 7 + k * 13) % 17) as f32 - 8.0) / 20.0).collect();
        w.insert(name, Tensor::from_vec(v, shape, &Device::Cpu).unwrap());
    }
    w
}

#[test]
fn log_prob_matches_the_density_formula() {
    let spec = spec();
    let p = Policy::load(&spec, &weights(&spec, "policy"), true).unwrap();
    let obs = Tensor::new(&[[0.1f32, -0.2, 0.3]], &Device::Cpu).unwrap();
    let noise = Tensor::new(&[[0.5f32, -1.0]], &Device::Cpu).unwrap();
    let s = p.sample(&obs, &noise).unwrap();
    let (mean, log_std) = p.gaussian(&obs).unwrap();
    let (m, ls) = (mean.to_vec2::<f32>().unwrap()[0].clone(), log_std.to_vec2::<f32>().unwrap()[0].clone());
    let scale = [2.0f64, 0.5];
    let bias = [0.0f64, 0.5];
    let mut want = 0.0;
    let act = s.action.to_vec2::<f32>().unwrap()[0].clone();
    for j in 0..2 {
        let (mu, sd, eps) = (m[j] as f64, (ls[j] as f64).exp(), [0.5, -1.0][j]);
        let x = mu + sd * eps;
        let y = x.tanh();
        assert!((act[j] as f64 - (y * scale[j] + bias[j])).abs() < 1e-5);
        let normal = -0.5 * ((x - mu) / sd).powi(2) - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        want += normal - (scale[j] * (1.0 - y * y) + 1e-6).ln();
    }
    let got = s.log_prob.to_vec2::<f32>().unwrap()[0][0] as f64;
    assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    // Deterministic actions lie inside the bounds.
    let a = p.mode(&obs).unwrap().to_vec2::<f32>().unwrap()[0].clone();
    assert!((-2.0..=2.0).contains(&a[0]) && (0.0..=1.0).contains(&a[1]));
}

#[test]
fn rejects_missing_misshapen_and_nan_weights() {
    let spec = spec();
    let mut w = weights(&spec, "policy");
    w.remove("policy.mean.bias");
    assert!(matches!(Policy::load(&spec, &w, true), Err(NetError::Missing(n)) if n == "policy.mean.bias"));
    let mut w = weights(&spec, "policy");
    w.insert("policy.fc0.bias".into(), Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap());
    assert!(matches!(Policy::load(&spec, &w, true), Err(NetError::Shape { .. })));
    let mut w = weights(&spec, "q1");
    w.insert("q1.fc2.bias".into(), Tensor::new(&[f32::NAN], &Device::Cpu).unwrap());
    assert!(matches!(QNet::load(&spec, "q1", &w, true), Err(NetError::NotFinite(_))));
    let q = QNet::load(&spec, "q1", &weights(&spec, "q1"), true).unwrap();
    let out = q
        .forward(
            &Tensor::zeros((4, 3), DType::F32, &Device::Cpu).unwrap(),
            &Tensor::zeros((4, 2), DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
    assert_eq!(out.dims(), &[4, 1]);
}

/// A spec from a file or the network with no hidden layer, a zero width or mismatched bounds is
/// an error, not an index panic in the forward pass.
#[test]
fn malformed_specs_are_refused() {
    let good = spec();
    let w = weights(&good, "policy");
    for (what, bad) in [
        ("no hidden layer", NetSpec { hidden: vec![], ..good.clone() }),
        ("zero width", NetSpec { hidden: vec![8, 0], ..good.clone() }),
        ("bounds", NetSpec { action_low: vec![-1.0], ..good.clone() }),
        ("inverted bounds", NetSpec { action_low: vec![2.0, 0.0], ..good.clone() }),
        ("no actions", NetSpec { act_dim: 0, action_low: vec![], action_high: vec![], ..good.clone() }),
    ] {
        let err = Policy::load(&bad, &w, true).err().unwrap_or_else(|| panic!("{what}: accepted"));
        assert!(matches!(err, NetError::Spec(_)), "{what}: {err}");
        assert!(QNet::load(&bad, "q1", &weights(&good, "q1"), true).is_err(), "{what}");
    }
}
