//! `[fam]`: the Takagi-Sugeno attention system (SPEC section 6).

use super::checks::{finite, positive};
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// The Takagi-Sugeno system of the paper's Eqs. (12)-(15).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FamConfig {
    /// Width of the x1 (distance) memberships.
    pub x1_sigma: f32,
    /// Centres of x1 Small / Medium / Large, metres.
    pub x1_mu: [f32; 3],
    /// Width of the x2 (angle) memberships, degrees.
    pub x2_sigma: f32,
    /// Centres of x2 Small / Medium / Large, degrees.
    pub x2_mu: [f32; 3],
    /// Consequent `[A1, A2, b]` of each of the nine rules, x1-major
    /// (x1 Small with x2 Small, Medium, Large; then x1 Medium; then Large).
    pub rules: [[f32; 3]; 9],
    /// The `epsilon` floor of `|alpha| |beta|` in Eq. (10).
    pub eps: f32,
}

impl Default for FamConfig {
    fn default() -> Self {
        Self {
            x1_sigma: 0.75,
            x1_mu: [0.0, 2.0, 4.0],
            x2_sigma: 30.0,
            x2_mu: [0.0, 90.0, 180.0],
            rules: [
                [-0.2, 0.0, 1.0],
                [-0.1, -0.002, 0.7],
                [-0.05, -0.001, 0.275],
                [-0.05, -0.001, 0.4],
                [-0.05, -0.001, 0.25],
                [-0.01, -0.0002, 0.07],
                [-0.055, 0.0008, 0.2225],
                [-0.01, -0.0002, 0.07],
                [0.0, 0.0, 0.0],
            ],
            eps: 1e-8,
        }
    }
}

impl FamConfig {
    /// The range the attention can take for premises `x1` in
    /// `[0, max_distance]` and `x2` in `[0, 180]`: a weighted mean of the
    /// rules' linear consequents lies within their extremes, which linear
    /// functions take at the domain's corners. It includes 0 (the diagonal)
    /// and 1 (the fixed robot-target pair). Not `[0, 1]`: the paper's rules
    /// give small negative values far away (the reference scenes reach -0.011).
    pub fn attention_bounds(&self, max_distance: f32) -> (f32, f32) {
        let (mut lo, mut hi) = (0.0f32, 1.0f32);
        for [a1, a2, b] in self.rules {
            for x1 in [0.0, max_distance] {
                for x2 in [0.0, 180.0] {
                    let c = a1 * x1 + a2 * x2 + b;
                    lo = lo.min(c);
                    hi = hi.max(c);
                }
            }
        }
        (lo, hi)
    }

    /// Checks every value of `[fam]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("fam.x1_sigma", self.x1_sigma)?;
        positive("fam.x2_sigma", self.x2_sigma)?;
        positive("fam.eps", self.eps)?;
        for v in self.x1_mu {
            finite("fam.x1_mu", v)?;
        }
        for v in self.x2_mu {
            finite("fam.x2_mu", v)?;
        }
        for v in self.rules.iter().flatten() {
            finite("fam.rules", *v)?;
        }
        Ok(())
    }
}
