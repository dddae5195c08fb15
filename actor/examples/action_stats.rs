//! Why a checkpoint's deterministic success differs from its training
//! success: the same evaluation episodes under three ways of acting.
//!
//! - `mean`: the Gaussian's mean, clipped by the world (SPEC section 9's
//!   deterministic evaluation);
//! - `sampled`: a Gaussian sample, as in training (seeded);
//! - `expected`: the expected *clipped* sample, `E[clip(mean + std e)]`, a
//!   deterministic action equal on average to what training executed.
//!
//! It also counts the steps whose mean lies outside the action bounds,
//! where `mean` and `expected` part ways.
//!
//! `cargo run --release -p actor --example action_stats -- CHECKPOINT [OBSTACLES] [EPISODES] [SEED]`

mod common;

use actor::policy::network::NetworkPolicy;
use actor::policy::Policy;
use actor::tools::eval::{episode_seed, run_episode};
use actor::world::fam::Fam;
use actor::world::observation::GraphObservation;
use actor::world::{EndCause, World};
use common::Diagnosis;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Mean,
    Sampled,
    Expected,
}

struct Acting {
    inner: NetworkPolicy,
    std: [f32; 2],
    mode: Mode,
    rng: rand_pcg::Pcg64,
    steps: u64,
    saturated: u64,
}

/// The standard normal CDF (Abramowitz and Stegun 7.1.26, error below 1.5e-7).
fn phi_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    0.5 * (1.0 + if x >= 0.0 { erf } else { -erf })
}

fn phi_pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// `E[clip(X, -1, 1)]` for `X ~ N(mu, sigma^2)`.
fn expected_clipped(mu: f64, sigma: f64) -> f64 {
    let (a, b) = ((-1.0 - mu) / sigma, (1.0 - mu) / sigma);
    let inside = phi_cdf(b) - phi_cdf(a);
    -phi_cdf(a) + (1.0 - phi_cdf(b)) + mu * inside + sigma * (phi_pdf(a) - phi_pdf(b))
}

impl Policy for Acting {
    fn name(&self) -> String {
        self.inner.name()
    }

    fn act(&mut self, obs: &GraphObservation) -> anyhow::Result<[f32; 2]> {
        let mean = self.inner.act(obs)?;
        self.steps += 1;
        if mean.iter().any(|m| m.abs() > 1.0) {
            self.saturated += 1;
        }
        Ok(match self.mode {
            Mode::Mean => mean,
            Mode::Sampled => {
                let mut a = mean;
                for (k, x) in a.iter_mut().enumerate() {
                    let e: f32 = StandardNormal.sample(&mut self.rng);
                    *x += self.std[k] * e;
                }
                a
            }
            Mode::Expected => {
                let mut a = mean;
                for (k, x) in a.iter_mut().enumerate() {
                    *x = expected_clipped(*x as f64, self.std[k] as f64) as f32;
                }
                a
            }
        })
    }
}

fn main() -> anyhow::Result<()> {
    let Diagnosis {
        path,
        policy,
        config,
        obstacles,
        episodes,
        seed,
    } = Diagnosis::from_args()?;
    let log_std = policy.model().log_std_values()?;
    let std = [log_std[0].exp(), log_std[1].exp()];
    let fam = Fam::new(&config.fam);
    println!(
        "{}: std {:.3} {:.3}, {obstacles} obstacles, {episodes} episodes, seed {seed}",
        path.display(),
        std[0],
        std[1]
    );
    let mut acting = Acting {
        inner: policy,
        std,
        mode: Mode::Mean,
        rng: rand_pcg::Pcg64::seed_from_u64(seed),
        steps: 0,
        saturated: 0,
    };
    for (mode, label) in [
        (Mode::Mean, "mean (SPEC)"),
        (Mode::Sampled, "sampled"),
        (Mode::Expected, "E[clipped sample]"),
    ] {
        acting.mode = mode;
        acting.steps = 0;
        acting.saturated = 0;
        let mut world = World::new(&config.world, &config.reward)?;
        let (mut success, mut out, mut timeout, mut collided) = (0, 0, 0, 0);
        for e in 0..episodes {
            let o = run_episode(
                &mut world,
                &fam,
                &mut acting,
                episode_seed(seed, obstacles, e),
                |_, _| {},
            )?;
            success += (o.cause == EndCause::Reached && !o.collided) as usize;
            out += (o.cause == EndCause::OutOfMap) as usize;
            timeout += (o.cause == EndCause::Timeout) as usize;
            collided += o.collided as usize;
        }
        println!(
            "{label:18} success {:5.1}%  out of map {:5.1}%  timeout {:5.1}%  collided {:5.1}%  mean outside [-1, 1] on {:5.1}% of steps",
            100.0 * success as f64 / episodes as f64,
            100.0 * out as f64 / episodes as f64,
            100.0 * timeout as f64 / episodes as f64,
            100.0 * collided as f64 / episodes as f64,
            100.0 * acting.saturated as f64 / acting.steps.max(1) as f64
        );
    }
    Ok(())
}
