//! Adam (Kingma & Ba; PyTorch's defaults and update order) over plain `f32` slices.
//!
//! Hand-written rather than `candle_nn::AdamW` because its moment estimates are private and a
//! checkpoint must hold them; and one pass over a slice is also cheaper than the ~8 tensor ops a
//! step takes per parameter there.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl AdamConfig {
    pub fn with_lr(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// The state of one optimizer over a fixed list of parameter tensors.
#[derive(Clone, Debug)]
pub struct Adam {
    pub config: AdamConfig,
    pub step: u64,
    /// First and second moments, one vector per parameter tensor.
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
}

impl Adam {
    pub fn new(config: AdamConfig, sizes: &[usize]) -> Self {
        Self {
            config,
            step: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// Starts a step; call [`Adam::update`] once per parameter tensor afterwards.
    pub fn begin_step(&mut self) {
        self.step += 1;
    }

    /// Updates `param` in place from `grad`. `index` is the tensor's position in `sizes`.
    pub fn update(&mut self, index: usize, param: &mut [f32], grad: &[f32]) {
        let k = self.kernel();
        k.run(param, grad, &mut self.m[index], &mut self.v[index]);
    }

    /// [`Adam::update`] for every tensor, the tensors spread over the thread pool (each one's
    /// arithmetic is unchanged, so the result is the same on any number of threads). Returns,
    /// per tensor, whether all its new values are finite.
    pub fn update_all(&mut self, params: Vec<&mut Vec<f32>>, grads: Vec<&Vec<f32>>) -> Vec<bool> {
        use rayon::prelude::*;
        let k = self.kernel();
        params
            .into_par_iter()
            .zip(grads.into_par_iter())
            .zip(self.m.par_iter_mut())
            .zip(self.v.par_iter_mut())
            .map(|(((p, g), m), v)| k.run(p, g, m, v))
            .collect()
    }

    fn kernel(&self) -> Kernel {
        let c = &self.config;
        // Past i32 (a restored count no run reaches) β^t is 0 in f64 either way: saturate.
        let t = i32::try_from(self.step).unwrap_or(i32::MAX);
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2 = 1.0 - c.beta2.powi(t);
        Kernel {
            step_size: (c.lr / bias1) as f32,
            bias2_sqrt: bias2.sqrt() as f32,
            b1: c.beta1 as f32,
            b2: c.beta2 as f32,
            eps: c.eps as f32,
        }
    }
}

/// One step's constants.
#[derive(Clone, Copy)]
struct Kernel {
    step_size: f32,
    bias2_sqrt: f32,
    b1: f32,
    b2: f32,
    eps: f32,
}

impl Kernel {
    /// Whether every new value is finite (checked in the same pass).
    fn run(self, param: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) -> bool {
        let Kernel { step_size, bias2_sqrt, b1, b2, eps } = self;
        let mut finite = true;
        // PyTorch: p -= lr / bias1 * m / (sqrt(v) / sqrt(bias2) + eps)
        for (((p, &g), m), v) in param.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step_size * *m / (v.sqrt() / bias2_sqrt + eps);
            finite &= p.is_finite();
        }
        finite
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_weight_by_lr_against_its_gradient_sign() {
        // With bias correction, Adam's first step is lr * g / (|g| + eps) ≈ lr * sign(g).
        let mut adam = Adam::new(AdamConfig::with_lr(0.1), &[3]);
        let mut p = vec![1.0f32, 1.0, 1.0];
        adam.begin_step();
        adam.update(0, &mut p, &[2.0, -0.5, 0.0]);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6 && p[2] == 1.0, "{p:?}");
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut adam = Adam::new(AdamConfig::with_lr(0.05), &[2]);
        let mut p = vec![3.0f32, -2.0];
        for _ in 0..2000 {
            let g: Vec<f32> = p.iter().map(|x| 2.0 * (x - 1.0)).collect();
            adam.begin_step();
            adam.update(0, &mut p, &g);
        }
        assert!(p.iter().all(|x| (x - 1.0).abs() < 1e-3), "{p:?}");
    }
}
