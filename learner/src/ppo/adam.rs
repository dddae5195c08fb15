//! Adam on the flat parameter vector, and the global gradient-norm clip.
//!
//! PyTorch's `torch.optim.Adam` (no weight decay) step for step, with its
//! state in the open so that a checkpoint can carry it.

/// Adam's moments and step count.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator floor.
    pub eps: f32,
    /// Steps taken.
    pub step: u64,
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
}

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(n: usize, lr: f32, eps: f32) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One step: updates `params` in place from `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(params.len(), self.m.len(), "parameter count changed");
        assert_eq!(
            grads.len(),
            self.m.len(),
            "gradient count differs from parameter count"
        );
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - (self.beta1 as f64).powi(t);
        let bias2 = 1.0 - (self.beta2 as f64).powi(t);
        let step_size = (self.lr as f64 / bias1) as f32;
        let inv_sqrt_bias2 = (1.0 / bias2.sqrt()) as f32;
        for ((p, &g), (m, v)) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            *m = self.beta1 * *m + (1.0 - self.beta1) * g;
            *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
            let denom = v.sqrt() * inv_sqrt_bias2 + self.eps;
            *p -= step_size * *m / denom;
        }
    }
}

/// Scales `grads` so that their global L2 norm is at most `max_norm`, as
/// `torch.nn.utils.clip_grad_norm_`; returns the norm before clipping. A
/// non-finite norm leaves `grads` as they are: the caller must not step.
pub fn clip_global_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    let norm = grads.iter().map(|&g| g as f64 * g as f64).sum::<f64>().sqrt() as f32;
    let coef = max_norm / (norm + 1e-6);
    if norm.is_finite() && coef < 1.0 {
        for g in grads.iter_mut() {
            *g *= coef;
        }
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_matches_the_hand_computed_steps() {
        // One parameter, gradient 2 then -1, lr 0.1, eps 1e-5.
        let mut adam = Adam::new(1, 0.1, 1e-5);
        let mut p = [1.0f32];
        adam.step(&mut p, &[2.0]);
        // m = 0.2, v = 0.004; m_hat = 2, v_hat = 4: p = 1 - 0.1 * 2 / (2 + 1e-5)
        let expected1 = 1.0 - 0.1 * 2.0 / (2.0 + 1e-5);
        assert!((p[0] as f64 - expected1).abs() < 1e-6);
        adam.step(&mut p, &[-1.0]);
        // m = 0.9 * 0.2 - 0.1 = 0.08, v = 0.999 * 0.004 + 0.001 = 0.004996
        let (m_hat, v_hat) = (0.08 / (1.0 - 0.81), 0.004996 / (1.0 - 0.998001));
        let expected2 = expected1 - 0.1 * m_hat / (f64::sqrt(v_hat) + 1e-5);
        assert!((p[0] as f64 - expected2).abs() < 1e-6, "{} vs {expected2}", p[0]);
        assert_eq!(adam.step, 2);
    }

    #[test]
    fn the_global_norm_clip_matches_the_hand_result() {
        // Norm of (3, 4) is 5; clipped to 0.5 it becomes (0.3, 0.4).
        let mut g = [3.0f32, 4.0];
        let norm = clip_global_norm(&mut g, 0.5);
        assert_eq!(norm, 5.0);
        assert!((g[0] - 0.3).abs() < 1e-6 && (g[1] - 0.4).abs() < 1e-6);
        // Below the limit nothing changes.
        let mut small = [0.1f32, 0.2];
        clip_global_norm(&mut small, 0.5);
        assert_eq!(small, [0.1, 0.2]);
    }
}
