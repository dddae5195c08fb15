//! One iteration's transitions, environment-major: each environment's
//! segment is contiguous, as GAE walks it and as trajectory chunks arrive.

use actor::world::observation::GraphObservation;
use candle_core::{Device, Tensor};
use model::lanes::prefetch;
use model::GraphBatch;
use shm_types::{ACTION_DIM, NODE_FEATURES};

use super::gae::{advantages, GaeStep};
use super::threads::each_on_a_thread;

/// The transitions of `n_envs` segments of `n_steps` steps, each a graph of
/// at most `n_nodes` nodes (fewer where the obstacle count is mixed: a
/// graph of `k` nodes fills the first `k * 6` and `k * k` values of its slot).
#[derive(Debug, Clone)]
pub struct RolloutBuffer {
    /// Environments.
    pub n_envs: usize,
    /// Steps per environment.
    pub n_steps: usize,
    /// Nodes of the largest graph: the size of each transition's slot.
    pub n_nodes: usize,
    /// Nodes of each transition's graph.
    pub graph_nodes: Vec<usize>,
    /// Node features, a slot of `n_nodes * 6` per transition.
    pub nodes: Vec<f32>,
    /// Attention, a slot of `n_nodes * n_nodes` per transition.
    pub attention: Vec<f32>,
    /// The unclipped actions sampled.
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// Their log-probabilities when sampled.
    pub log_probs: Vec<f32>,
    /// Value estimates of the observations.
    pub values: Vec<f32>,
    /// Rewards.
    pub rewards: Vec<f32>,
    /// The episode ended at the step.
    pub dones: Vec<bool>,
    /// The value of the final observation on a truncated step, else zero.
    pub truncation_values: Vec<f32>,
    /// Per environment: the value of the observation after its last step.
    pub next_values: Vec<f32>,
    /// [`shm_types::flags`] of each transition (set by transports).
    pub flags: Vec<u32>,
    /// Per environment: whether its segment holds transitions this iteration
    /// (a transport may lose an environment whose actor died).
    pub active: Vec<bool>,
}

impl RolloutBuffer {
    /// An empty buffer of the given shape.
    pub fn new(n_envs: usize, n_steps: usize, n_nodes: usize) -> Self {
        let len = n_envs * n_steps;
        Self {
            n_envs,
            n_steps,
            n_nodes,
            graph_nodes: vec![n_nodes; len],
            nodes: vec![0.0; len * n_nodes * NODE_FEATURES],
            attention: vec![0.0; len * n_nodes * n_nodes],
            actions: vec![[0.0; ACTION_DIM]; len],
            log_probs: vec![0.0; len],
            values: vec![0.0; len],
            rewards: vec![0.0; len],
            dones: vec![false; len],
            truncation_values: vec![0.0; len],
            next_values: vec![0.0; n_envs],
            flags: vec![0; len],
            active: vec![true; n_envs],
        }
    }

    /// Indices of the transitions of the active environments.
    pub fn active_indices(&self) -> Vec<usize> {
        (0..self.n_envs)
            .filter(|&e| self.active[e])
            .flat_map(|e| e * self.n_steps..(e + 1) * self.n_steps)
            .collect()
    }

    /// One transition as it arrived in shared memory; fails if its graph
    /// is larger than the buffer's slots.
    pub fn record_transition(&mut self, i: usize, t: &shm_types::Transition) -> anyhow::Result<()> {
        let n = t.n_obstacles as usize + 2;
        anyhow::ensure!(
            n <= self.n_nodes,
            "a transition of {} obstacles reached a learner configured for at most {}",
            t.n_obstacles,
            self.n_nodes - 2
        );
        let (nf, na) = self.slot(i);
        self.graph_nodes[i] = n;
        for (dst, src) in self.nodes[nf..nf + n * NODE_FEATURES]
            .chunks_exact_mut(NODE_FEATURES)
            .zip(&t.nodes)
        {
            dst.copy_from_slice(src);
        }
        for (dst, src) in self.attention[na..na + n * n]
            .chunks_exact_mut(n)
            .zip(&t.attention)
        {
            dst.copy_from_slice(&src[..n]);
        }
        self.actions[i] = t.action;
        self.log_probs[i] = t.log_prob;
        self.values[i] = t.value;
        self.flags[i] = t.flags;
        self.record_outcome(i, t.reward, t.done(), t.truncation_value);
        Ok(())
    }

    /// Where transition `i`'s node and attention slots start.
    fn slot(&self, i: usize) -> (usize, usize) {
        let n = self.n_nodes;
        (i * n * NODE_FEATURES, i * n * n)
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.n_envs * self.n_steps
    }

    /// Whether the buffer holds no transitions.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Index of step `t` of environment `env`.
    pub fn index(&self, env: usize, t: usize) -> usize {
        env * self.n_steps + t
    }

    /// The observation, the sampled action and what the policy said of it.
    pub fn record_action(
        &mut self,
        i: usize,
        obs: &GraphObservation,
        action: [f32; 2],
        log_prob: f32,
        value: f32,
    ) {
        let n = obs.n_nodes();
        let (nf, na) = self.slot(i);
        self.graph_nodes[i] = n;
        obs.write_compact(
            &mut self.nodes[nf..nf + n * NODE_FEATURES],
            &mut self.attention[na..na + n * n],
        );
        self.actions[i] = action;
        self.log_probs[i] = log_prob;
        self.values[i] = value;
    }

    /// What the environment answered.
    pub fn record_outcome(&mut self, i: usize, reward: f32, done: bool, truncation_value: f32) {
        self.rewards[i] = reward;
        self.dones[i] = done;
        self.truncation_values[i] = truncation_value;
    }

    /// The transitions `indices` split by graph size, smallest first, each
    /// group in the order of `indices` (one group unless the count is mixed).
    pub fn size_groups(&self, indices: &[usize]) -> Vec<(usize, Vec<usize>)> {
        let mut sizes: Vec<usize> = indices.iter().map(|&i| self.graph_nodes[i]).collect();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.len() == 1 {
            return vec![(sizes[0], indices.to_vec())];
        }
        sizes
            .into_iter()
            .map(|n| {
                (
                    n,
                    indices
                        .iter()
                        .copied()
                        .filter(|&i| self.graph_nodes[i] == n)
                        .collect(),
                )
            })
            .collect()
    }

    /// Node features and attention of the transitions `indices`, all graphs
    /// of `n` nodes, for a batch: two buffers of exactly their size, which
    /// the batch then owns (growing them would copy and fault pages).
    fn gather_graphs(&self, indices: &[usize], n: usize) -> (Vec<f32>, Vec<f32>) {
        let mut nodes = Vec::with_capacity(indices.len() * n * NODE_FEATURES);
        let mut attention = Vec::with_capacity(indices.len() * n * n);
        // The rows are random, so the hardware cannot foresee them: ask for
        // the rows a few ahead while copying this one.
        const AHEAD: usize = 6;
        for (k, &i) in indices.iter().enumerate() {
            debug_assert_eq!(self.graph_nodes[i], n);
            if let Some(&next) = indices.get(k + AHEAD) {
                let (nf, na) = self.slot(next);
                prefetch(&self.nodes[nf..nf + n * NODE_FEATURES]);
                prefetch(&self.attention[na..na + n * n]);
            }
            let (nf, na) = self.slot(i);
            nodes.extend_from_slice(&self.nodes[nf..nf + n * NODE_FEATURES]);
            attention.extend_from_slice(&self.attention[na..na + n * n]);
        }
        (nodes, attention)
    }

    /// The minibatch of transitions `indices`: the graphs gathered by size,
    /// each column in the same order, the advantages normalised over the
    /// minibatch.
    pub fn minibatch(
        &self,
        indices: &[usize],
        advantages: &[f32],
        returns: &[f32],
    ) -> candle_core::Result<Minibatch> {
        let mut parts = self.minibatch_parts(indices, advantages, returns, 1)?;
        Ok(parts.remove(0))
    }

    /// The minibatch of `indices` cut into `parts` shares of about equal
    /// size, for a gradient computed in parallel: the advantages are
    /// normalised over the whole minibatch first, so that the shares'
    /// losses, each weighted by its share of the rows, sum to the
    /// minibatch's. One part is [`Self::minibatch`]'s minibatch.
    pub fn minibatch_parts(
        &self,
        indices: &[usize],
        advantages: &[f32],
        returns: &[f32],
        parts: usize,
    ) -> candle_core::Result<Vec<Minibatch>> {
        let order: Vec<usize> = self
            .size_groups(indices)
            .into_iter()
            .flat_map(|(_, g)| g)
            .collect();
        let advantages: Vec<f32> = order.iter().map(|&i| advantages[i]).collect();
        let normalized = normalize_advantages(&advantages);
        let share = order.len().div_ceil(parts.clamp(1, order.len().max(1))).max(1);
        let shares: Vec<(&[usize], &[f32])> = order.chunks(share).zip(normalized.chunks(share)).collect();
        // Each share gathered on a thread of its own: random rows of the
        // buffer miss the caches, and two threads keep twice the loads in flight.
        each_on_a_thread(&shares, |&(rows, adv)| self.share(rows, adv, returns))
            .into_iter()
            .collect()
    }

    /// One share of a minibatch: the transitions `rows` (grouped by graph
    /// size) with their normalised advantages `adv`.
    fn share(&self, rows: &[usize], adv: &[f32], returns: &[f32]) -> candle_core::Result<Minibatch> {
        let mut graphs = Vec::new();
        for group in rows.chunk_by(|&a, &b| self.graph_nodes[a] == self.graph_nodes[b]) {
            let n = self.graph_nodes[group[0]];
            let (nodes, attention) = self.gather_graphs(group, n);
            graphs.push(GraphBatch::from_vecs(nodes, attention, n)?);
        }
        let column = |v: Vec<f32>| Tensor::from_vec(v, rows.len(), &Device::Cpu);
        let actions: Vec<f32> = rows.iter().flat_map(|&i| self.actions[i]).collect();
        Ok(Minibatch {
            graphs,
            actions: Tensor::from_vec(actions, (rows.len(), ACTION_DIM), &Device::Cpu)?,
            old_log_prob: column(rows.iter().map(|&i| self.log_probs[i]).collect())?,
            advantages: column(adv.to_vec())?,
            returns: column(rows.iter().map(|&i| returns[i]).collect())?,
        })
    }

    /// GAE advantages and returns (`advantages + values`) of every transition.
    pub fn advantages_and_returns(&self, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
        let mut adv = Vec::with_capacity(self.len());
        for env in 0..self.n_envs {
            let steps: Vec<GaeStep> = (0..self.n_steps)
                .map(|t| {
                    let i = self.index(env, t);
                    GaeStep {
                        reward: self.rewards[i],
                        value: self.values[i],
                        done: self.dones[i],
                        truncation_value: self.truncation_values[i],
                    }
                })
                .collect();
            adv.extend(advantages(&steps, self.next_values[env], gamma, lambda));
        }
        let returns = adv.iter().zip(&self.values).map(|(a, v)| a + v).collect();
        (adv, returns)
    }
}

/// One minibatch of transitions, as the loss takes them. Row `k` of every
/// column belongs to the `k`-th graph of `graphs`, taken in order.
pub struct Minibatch {
    /// The graphs, one batch per graph size (one unless the count is mixed).
    pub graphs: Vec<GraphBatch>,
    /// The sampled actions, `[M, 2]`.
    pub actions: Tensor,
    /// Their log-probabilities when sampled, `[M]`.
    pub old_log_prob: Tensor,
    /// GAE advantages, normalised within the minibatch (the whole one,
    /// where this is a share of it), `[M]`.
    pub advantages: Tensor,
    /// Returns (advantages plus values), `[M]`.
    pub returns: Tensor,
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

/// `1 - Var(returns - values) / Var(returns)`: how much of the return the
/// value function explains (SB3's definition; NaN when the returns are constant).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f32 {
    let var = |x: &mut dyn Iterator<Item = f64>, n: f64| {
        let v: Vec<f64> = x.collect();
        let mean = v.iter().sum::<f64>() / n;
        v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n
    };
    let n = returns.len() as f64;
    let var_y = var(&mut returns.iter().map(|&r| r as f64), n);
    if var_y == 0.0 {
        return f32::NAN;
    }
    let var_res = var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64), n);
    (1.0 - var_res / var_y) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_of_perfect_and_useless_values() {
        let r = [1.0, 2.0, 3.0, 4.0];
        assert!((explained_variance(&r, &r) - 1.0).abs() < 1e-6);
        assert!(explained_variance(&[2.5; 4], &r).abs() < 1e-6);
    }

    #[test]
    fn minibatches_split_by_graph_size_keeping_their_order() {
        let mut b = RolloutBuffer::new(1, 6, 9);
        b.graph_nodes = vec![5, 9, 5, 7, 9, 5];
        assert_eq!(
            b.size_groups(&[5, 4, 3, 2, 1, 0]),
            vec![(5, vec![5, 2, 0]), (7, vec![3]), (9, vec![4, 1])]
        );
        assert_eq!(b.size_groups(&[2, 0]), vec![(5, vec![2, 0])]);
        let mut t = shm_types::Transition::ZERO;
        t.n_obstacles = 8;
        assert!(b.record_transition(0, &t).is_err(), "larger than the slots");
        t.n_obstacles = 3;
        t.nodes[4][0] = 2.5;
        t.attention[4][1] = 0.5;
        b.record_transition(0, &t).unwrap();
        let (nodes, att) = b.gather_graphs(&[0], 5);
        assert_eq!((nodes.len(), att.len()), (30, 25));
        assert_eq!((nodes[4 * 6], att[4 * 5 + 1]), (2.5, 0.5));
    }

    #[test]
    fn advantages_are_normalised_with_the_unbiased_std() {
        let n = normalize_advantages(&[1.0, 2.0, 3.0]);
        // mean 2, unbiased std 1
        for (got, want) in n.iter().zip([-1.0, 0.0, 1.0]) {
            assert!((got - want).abs() < 1e-6);
        }
    }

    #[test]
    fn segments_are_environment_major() {
        let mut b = RolloutBuffer::new(2, 3, 3);
        for env in 0..2 {
            for t in 0..3 {
                let i = b.index(env, t);
                b.record_outcome(i, (10 * env + t) as f32, false, 0.0);
            }
        }
        b.next_values = vec![0.0, 0.0];
        let (adv, ret) = b.advantages_and_returns(1.0, 1.0);
        // gamma = lambda = 1, values 0: advantages are reward-to-go within each env.
        assert_eq!(adv, vec![3.0, 3.0, 2.0, 33.0, 23.0, 12.0]);
        assert_eq!(ret, adv);
    }
}
