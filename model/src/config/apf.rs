//! `[apf]`: the potential-field baseline (SPEC section 10).

use super::checks::{finite, non_negative, positive};
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// The APF controller of the paper's Appendix A.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApfConfig {
    /// Attractive gain within `rho_t`.
    pub zeta1: f32,
    /// Attractive force magnitude beyond `rho_t`.
    pub zeta2: f32,
    /// Attractive switch distance, metres (clearance).
    pub rho_t: f32,
    /// Repulsive gain.
    pub eta: f32,
    /// Repulsive influence distance, metres (clearance).
    pub rho_o: f32,
    /// Heading gain: `w = c_w * theta`.
    pub c_w: f32,
    /// Constant linear velocity, m/s.
    pub v: f32,
    /// Wheel conversion constant `D`, metres (the paper's controller value).
    pub d: f32,
    /// Floor of an obstacle clearance in the repulsive force.
    pub min_clearance: f32,
}

impl Default for ApfConfig {
    fn default() -> Self {
        Self {
            zeta1: 5.0,
            zeta2: 7.5,
            rho_t: 1.5,
            eta: 8.0,
            rho_o: 0.3,
            c_w: 2.0,
            v: 0.75,
            d: 0.22,
            min_clearance: 1e-3,
        }
    }
}

impl ApfConfig {
    /// Checks every value of `[apf]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        non_negative("apf.zeta1", self.zeta1)?;
        non_negative("apf.zeta2", self.zeta2)?;
        non_negative("apf.rho_t", self.rho_t)?;
        non_negative("apf.eta", self.eta)?;
        positive("apf.rho_o", self.rho_o)?;
        finite("apf.c_w", self.c_w)?;
        non_negative("apf.v", self.v)?;
        positive("apf.d", self.d)?;
        positive("apf.min_clearance", self.min_clearance)
    }
}
