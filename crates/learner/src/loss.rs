//! The PPO objective of one minibatch (SPEC section 8), as CleanRL writes it.

use candle_core::{Result, Tensor};

/// A minibatch's loss and the figures reported about it.
pub struct MinibatchLoss {
    /// `policy_loss + vf_coef * value_loss + ent_coef * entropy_loss`, to differentiate.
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

/// Advantages normalised within the minibatch: `(a - mean) / (std + 1e-8)`,
/// with the unbiased standard deviation (as `torch.std`).
pub fn normalize_advantages(adv: &[f32]) -> Vec<f32> {
    let n = adv.len() as f64;
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let std = var.sqrt();
    adv.iter()
        .map(|&a| ((a as f64 - mean) / (std + 1e-8)) as f32)
        .collect()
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

/// Builds the loss. `log_prob` and `value` come from the current parameters
/// (with gradients); the rest are the minibatch's constants, all `[M]`;
/// `entropy` is the policy's entropy (a scalar tensor) when `ent_coef != 0`.
#[allow(clippy::too_many_arguments)]
pub fn minibatch_loss(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    advantages: &Tensor,
    value: &Tensor,
    returns: &Tensor,
    clip_range: f32,
    vf_coef: f32,
    entropy: Option<(&Tensor, f32)>,
) -> Result<MinibatchLoss> {
    let log_ratio = (log_prob - old_log_prob)?;
    let ratio = log_ratio.exp()?;
    let unclipped = (&ratio * advantages)?;
    let clipped = (ratio.clamp(1.0 - clip_range, 1.0 + clip_range)? * advantages)?;
    let policy_loss = unclipped.minimum(&clipped)?.mean_all()?.neg()?;
    let value_loss = (returns - value)?.sqr()?.mean_all()?;
    let mut loss = (&policy_loss + (&value_loss * vf_coef as f64)?)?;
    if let Some((entropy, coef)) = entropy {
        if coef != 0.0 {
            loss = (loss - (entropy * coef as f64)?)?;
        }
    }
    let lr = log_ratio.to_vec1::<f32>()?;
    let clip_fraction = lr
        .iter()
        .filter(|&&l| ((l.exp()) - 1.0).abs() > clip_range)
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
        let out = minibatch_loss(
            &t(&logp),
            &t(&old),
            &t(&[1.0, 1.0, -2.0, -2.0]),
            &t(&[1.0, 2.0, 3.0, 4.0]),
            &t(&[2.0, 2.0, 1.0, 4.0]),
            0.2,
            0.5,
            None,
        )
        .unwrap();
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

    #[test]
    fn advantages_are_normalised_with_the_unbiased_std() {
        let n = normalize_advantages(&[1.0, 2.0, 3.0]);
        // mean 2, unbiased std 1
        for (got, want) in n.iter().zip([-1.0, 0.0, 1.0]) {
            assert!((got - want).abs() < 1e-6);
        }
    }
}
