//! The PPO objective of one minibatch (SPEC section 8), as CleanRL writes it.

use candle_core::{Result, Tensor};
use model::config::PpoConfig;

/// A minibatch's loss and the figures reported about it.
pub struct MinibatchLoss {
    /// `policy_loss + vf_coef * value_loss - ent_coef * entropy (+ bound_coef * bound_loss)`,
    /// to differentiate.
    pub loss: Tensor,
    /// The clipped surrogate, negated.
    pub policy_loss: f32,
    /// `mean((returns - V)^2)`.
    pub value_loss: f32,
    /// `mean((ratio - 1) - log ratio)`.
    pub approx_kl: f32,
    /// Share of samples whose ratio left `[1 - clip, 1 + clip]`.
    pub clip_fraction: f32,
}

/// The approximate KL divergence `mean((r - 1) - ln r)` from the log-ratios.
pub fn approx_kl(log_ratio: &[f32]) -> f32 {
    let sum: f64 = log_ratio
        .iter()
        .map(|&lr| (lr as f64).exp() - 1.0 - lr as f64)
        .sum();
    (sum / log_ratio.len() as f64) as f32
}

/// The action-bound loss of a minibatch's Gaussian means `[M, A]`:
/// `mean over M of sum over A of relu(|mean| - 1)^2` (zero inside the bounds).
pub fn bound_loss(mean: &Tensor) -> Result<Tensor> {
    let excess = (mean.abs()? - 1.0)?.relu()?;
    excess.sqr()?.sum(1)?.mean_all()
}

/// What the loss is made of: the current policy's outputs on a minibatch
/// (with gradients) beside the minibatch's constants, all `[M]` but `mean`.
pub struct LossInputs<'a> {
    /// Log-probabilities of the minibatch's actions under the current policy.
    pub log_prob: &'a Tensor,
    /// Their log-probabilities when sampled.
    pub old_log_prob: &'a Tensor,
    /// Normalised advantages.
    pub advantages: &'a Tensor,
    /// Current value estimates.
    pub value: &'a Tensor,
    /// Returns.
    pub returns: &'a Tensor,
    /// The policy's entropy (a scalar), where `ent_coef != 0`.
    pub entropy: Option<&'a Tensor>,
    /// The Gaussian means `[M, A]`, where `bound_coef != 0`.
    pub mean: Option<&'a Tensor>,
}

/// The loss's coefficients (`[ppo]`).
#[derive(Debug, Clone, Copy)]
pub struct LossCoefficients {
    /// Clip range of the probability ratio.
    pub clip_range: f32,
    /// Value-loss coefficient.
    pub vf_coef: f32,
    /// Entropy coefficient.
    pub ent_coef: f32,
    /// Action-bound loss coefficient.
    pub bound_coef: f32,
}

impl From<&PpoConfig> for LossCoefficients {
    fn from(c: &PpoConfig) -> Self {
        Self {
            clip_range: c.clip_range,
            vf_coef: c.vf_coef,
            ent_coef: c.ent_coef,
            bound_coef: c.bound_coef,
        }
    }
}

/// The loss of one minibatch, as CleanRL builds it: the clipped surrogate,
/// the value loss, the entropy bonus, and the optional action-bound term.
pub fn minibatch_loss(x: &LossInputs, c: &LossCoefficients) -> Result<MinibatchLoss> {
    let log_ratio = (x.log_prob - x.old_log_prob)?;
    let ratio = log_ratio.exp()?;
    let unclipped = (&ratio * x.advantages)?;
    let clipped = (ratio.clamp(1.0 - c.clip_range, 1.0 + c.clip_range)? * x.advantages)?;
    let policy_loss = unclipped.minimum(&clipped)?.mean_all()?.neg()?;
    let value_loss = (x.returns - x.value)?.sqr()?.mean_all()?;
    let mut loss = (&policy_loss + (&value_loss * c.vf_coef as f64)?)?;
    if let Some(entropy) = x.entropy.filter(|_| c.ent_coef != 0.0) {
        loss = (loss - (entropy * c.ent_coef as f64)?)?;
    }
    if let Some(mean) = x.mean.filter(|_| c.bound_coef > 0.0) {
        loss = (&loss + (bound_loss(mean)? * c.bound_coef as f64)?)?;
    }
    let lr = log_ratio.to_vec1::<f32>()?;
    let clip_fraction = lr
        .iter()
        .filter(|&&l| ((l.exp()) - 1.0).abs() > c.clip_range)
        .count() as f32
        / lr.len() as f32;
    Ok(MinibatchLoss {
        loss,
        policy_loss: policy_loss.to_scalar::<f32>()?,
        value_loss: value_loss.to_scalar::<f32>()?,
        approx_kl: approx_kl(&lr),
        clip_fraction,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn the_clipped_loss_matches_the_hand_result() {
        // ratios 1.5, 0.5, 1.1, 0.9 (log-ratios), advantages 1, 1, -2, -2, clip 0.2:
        //   min(1.5, 1.2) = 1.2;  min(0.5, 0.8) = 0.5;
        //   min(-2.2, -2.2) = -2.2;  min(-1.8, -1.6) = -1.8
        // policy loss = -(1.2 + 0.5 - 2.2 - 1.8) / 4 = 0.575
        let ratios = [1.5f32, 0.5, 1.1, 0.9];
        let old = [0.0f32; 4];
        let logp: Vec<f32> = ratios.iter().map(|r| r.ln()).collect();
        let (logp, old) = (t(&logp), t(&old));
        let (adv, value, returns) = (
            t(&[1.0, 1.0, -2.0, -2.0]),
            t(&[1.0, 2.0, 3.0, 4.0]),
            t(&[2.0, 2.0, 1.0, 4.0]),
        );
        let inputs = LossInputs {
            log_prob: &logp,
            old_log_prob: &old,
            advantages: &adv,
            value: &value,
            returns: &returns,
            entropy: None,
            mean: None,
        };
        let coefs = LossCoefficients {
            clip_range: 0.2,
            vf_coef: 0.5,
            ent_coef: 0.0,
            bound_coef: 0.0,
        };
        let out = minibatch_loss(&inputs, &coefs).unwrap();
        assert!((out.policy_loss - 0.575).abs() < 1e-5, "{}", out.policy_loss);
        // value loss = (1 + 0 + 4 + 0) / 4 = 1.25; loss = 0.575 + 0.625
        assert!((out.value_loss - 1.25).abs() < 1e-6);
        assert!((out.loss.to_scalar::<f32>().unwrap() - 1.2).abs() < 1e-5);
        // clipped: 1.5 and 0.5 leave [0.8, 1.2]
        assert_eq!(out.clip_fraction, 0.5);
        // KL estimate: mean(r - 1 - ln r)
        let kl: f64 = ratios
            .iter()
            .map(|&r| r as f64 - 1.0 - (r as f64).ln())
            .sum::<f64>()
            / 4.0;
        assert!(
            (out.approx_kl as f64 - kl).abs() < 1e-6,
            "{} vs {kl}",
            out.approx_kl
        );
    }

    #[test]
    fn the_bound_loss_counts_only_the_excess_beyond_the_bounds() {
        let mean = Tensor::from_vec(vec![0.5f32, 1.5, -2.0, 1.0], (2, 2), &candle_core::Device::Cpu).unwrap();
        // (0 + 0.25) and (1 + 0), averaged over the 2 rows.
        let v = bound_loss(&mean).unwrap().to_scalar::<f32>().unwrap();
        assert!((v - 0.625).abs() < 1e-6, "{v}");
        let var = candle_core::Var::from_tensor(&mean).unwrap();
        let grads = bound_loss(var.as_tensor()).unwrap().backward().unwrap();
        let g = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // d/dm = 2 * excess * sign(m) / rows.
        assert_eq!(g, vec![0.0, 0.5, -1.0, 0.0]);
    }

    #[test]
    fn the_kl_estimate_matches_the_hand_result() {
        // r = e^0.1: (e^0.1 - 1) - 0.1 = 0.00517092; r = 1: 0.
        let kl = approx_kl(&[0.1, 0.0]);
        assert!((kl - 0.005_170_92 / 2.0).abs() < 1e-7, "{kl}");
    }
}
