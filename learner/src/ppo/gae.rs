//! Generalised advantage estimation over one environment's segment, with
//! the time-limit bootstrap of Stable-Baselines3.

/// One step of a segment, as GAE needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaeStep {
    /// The environment's reward.
    pub reward: f32,
    /// The value estimate of the step's observation.
    pub value: f32,
    /// The episode ended at this step (terminated or truncated).
    pub done: bool,
    /// On a truncation, the value of the final observation; else zero.
    pub truncation_value: f32,
}

/// Advantages of a segment; `next_value` is the value of the observation
/// after the segment's last step (ignored when that step ended an episode).
///
/// A truncated step's reward gets `gamma * V(s_T)` added and the step counts
/// as done, so the time limit is not mistaken for a terminal state.
pub fn advantages(steps: &[GaeStep], next_value: f32, gamma: f32, lambda: f32) -> Vec<f32> {
    let mut adv = vec![0.0f32; steps.len()];
    let mut gae = 0.0f32;
    for t in (0..steps.len()).rev() {
        let s = steps[t];
        let next = if t + 1 == steps.len() {
            next_value
        } else {
            steps[t + 1].value
        };
        let not_done = if s.done { 0.0 } else { 1.0 };
        let reward = s.reward + gamma * s.truncation_value;
        let delta = reward + gamma * next * not_done - s.value;
        gae = delta + gamma * lambda * not_done * gae;
        adv[t] = gae;
    }
    adv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_made_trajectory_with_a_truncation_and_a_termination() {
        let (g, l) = (0.9f32, 0.5f32);
        let step = |reward, value, done, truncation_value| GaeStep {
            reward,
            value,
            done,
            truncation_value,
        };
        // t0, t1 (truncated, V(s_T) = 4), t2, t3 (terminated), t4; next value 10.
        let steps = [
            step(1.0, 2.0, false, 0.0),
            step(0.0, 3.0, true, 4.0),
            step(2.0, 1.0, false, 0.0),
            step(5.0, 0.5, true, 0.0),
            step(1.0, 1.0, false, 0.0),
        ];
        let adv = advantages(&steps, 10.0, g, l);
        // Hand results:
        let d4 = 1.0 + 0.9 * 10.0 - 1.0; // 9.0
        let a4 = d4;
        let d3 = 5.0 - 0.5; // terminal: no bootstrap
        let a3 = d3;
        let d2 = 2.0 + 0.9 * 0.5 - 1.0; // 1.45
        let a2 = d2 + 0.9 * 0.5 * a3; // 1.45 + 0.45 * 4.5 = 3.475
        let d1 = 0.0 + 0.9 * 4.0 - 3.0; // truncation bootstrap, then done: 0.6
        let a1 = d1;
        let d0 = 1.0 + 0.9 * 3.0 - 2.0; // 1.7
        let a0 = d0 + 0.45 * a1; // 1.97
        let expected = [a0, a1, a2, a3, a4];
        for (got, want) in adv.iter().zip(expected) {
            assert!((got - want).abs() < 1e-5, "{adv:?} vs {expected:?}");
        }
    }

    #[test]
    fn a_segment_ending_in_a_done_ignores_the_next_value() {
        let s = [GaeStep {
            reward: 1.0,
            value: 0.0,
            done: true,
            truncation_value: 0.0,
        }];
        assert_eq!(advantages(&s, 123.0, 0.99, 0.95), vec![1.0]);
    }
}
