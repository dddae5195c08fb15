"""The PPO minibatch step of `learner bench-update`, written in PyTorch the
way a PyTorch user would write it: FAM-HGNN op by op (a Linear per edge and
node type, the obstacles' attention-weighted sum as one batched matmul, the
Eq. 19 readout), the policy and value MLPs, the clipped PPO loss, backward,
gradient clipping and Adam. Same sizes as `configs/paper.toml`: 2,048 graphs
of 9 nodes (7 obstacles), graph layers 6 -> 10 -> 8, heads [64].

Prints one JSON line: the median step time in milliseconds over `--reps`
steps, after warm-up steps. Run by scripts/bench.sh beside `learner
bench-update` for the ratio in BENCHMARKS.md.

    python bench/torch_step.py --threads 1 --reps 20
"""

import argparse
import json
import statistics
import time

import torch
from torch import nn

FEATURES = 6  # SPEC section 4: a node's features
ROBOT_TARGET, TARGET_ROBOT, ROBOT_OBSTACLE, OBSTACLE_ROBOT = 0, 1, 2, 3
TARGET_OBSTACLE, OBSTACLE_TARGET, OBSTACLE_OBSTACLE = 4, 5, 6


class GraphLayer(nn.Module):
    """Eqs. 16-18: a message weight per edge type, a self-loop per node type."""

    def __init__(self, inp, out):
        super().__init__()
        self.msg = nn.ModuleList(nn.Linear(inp, out) for _ in range(7))
        self.self_loop = nn.ModuleList(nn.Linear(inp, out) for _ in range(3))

    def forward(self, robot, target, obstacles, y):
        m = self.msg
        from_obstacles = y[:, 2:, :]  # [B, n, N]: obstacle o -> node u
        agg = from_obstacles.transpose(1, 2) @ obstacles  # [B, N, F]
        into = from_obstacles.sum(1)  # [B, N]
        robot_out = (
            y[:, 1, 0:1] * m[TARGET_ROBOT](target)
            + agg[:, 0] @ m[OBSTACLE_ROBOT].weight.T
            + into[:, 0:1] * m[OBSTACLE_ROBOT].bias
            + self.self_loop[0](robot)
        )
        target_out = (
            y[:, 0, 1:2] * m[ROBOT_TARGET](robot)
            + agg[:, 1] @ m[OBSTACLE_TARGET].weight.T
            + into[:, 1:2] * m[OBSTACLE_TARGET].bias
            + self.self_loop[1](target)
        )
        obstacles_out = (
            y[:, 0, 2:, None] * m[ROBOT_OBSTACLE](robot)[:, None]
            + y[:, 1, 2:, None] * m[TARGET_OBSTACLE](target)[:, None]
            + agg[:, 2:] @ m[OBSTACLE_OBSTACLE].weight.T
            + into[:, 2:, None] * m[OBSTACLE_OBSTACLE].bias
            + self.self_loop[2](obstacles)
        )
        return torch.relu(robot_out), torch.relu(target_out), torch.relu(obstacles_out)


class ActorCritic(nn.Module):
    def __init__(self, sizes=(10, 8), hidden=64):
        super().__init__()
        widths = [FEATURES, *sizes]
        self.layers = nn.ModuleList(GraphLayer(i, o) for i, o in zip(widths, widths[1:]))
        readout = 5 * sizes[-1]
        self.policy = nn.Sequential(nn.Linear(readout, hidden), nn.Tanh(), nn.Linear(hidden, 2))
        self.value = nn.Sequential(nn.Linear(readout, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        self.log_std = nn.Parameter(torch.zeros(2))

    def forward(self, nodes, attention):
        robot, target, obstacles = nodes[:, 0], nodes[:, 1], nodes[:, 2:]
        for layer in self.layers:
            robot, target, obstacles = layer(robot, target, obstacles, attention)
        readout = torch.cat(
            [robot, target, obstacles.mean(1), obstacles.amax(1), obstacles.amin(1)], dim=-1
        )
        return self.policy(readout), self.value(readout).squeeze(-1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--minibatch", type=int, default=2048)
    parser.add_argument("--obstacles", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    b, n = args.minibatch, args.obstacles + 2
    # A rollout buffer's columns (values do not change the time of a step).
    nodes = torch.randn(b, n, FEATURES)
    attention = torch.rand(b, n, n) * (1 - torch.eye(n))
    actions = torch.rand(b, 2) * 2 - 1
    old_log_prob = torch.full((b,), -2.0)
    advantages = torch.randn(b)
    returns = torch.randn(b)

    model = ActorCritic()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4, eps=1e-5)
    clip_range, vf_coef, max_grad_norm = 0.2, 0.5, 0.5

    def step(indices):
        # The minibatch gathered from the buffer, as CleanRL's b_obs[mb_inds].
        mb_nodes, mb_att = nodes[indices], attention[indices]
        mb_adv = advantages[indices]
        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
        mean, value = model(mb_nodes, mb_att)
        dist = torch.distributions.Normal(mean, model.log_std.exp())
        log_prob = dist.log_prob(actions[indices]).sum(-1)
        ratio = (log_prob - old_log_prob[indices]).exp()
        pg_loss = -torch.min(
            ratio * mb_adv, ratio.clamp(1 - clip_range, 1 + clip_range) * mb_adv
        ).mean()
        v_loss = ((returns[indices] - value) ** 2).mean()
        loss = pg_loss + vf_coef * v_loss
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), max_grad_norm)
        optimizer.step()

    indices = torch.arange(b)
    for _ in range(3):
        step(indices)
    times = []
    for _ in range(args.reps):
        start = time.perf_counter()
        step(indices)
        times.append((time.perf_counter() - start) * 1e3)
    print(
        json.dumps(
            {
                "framework": "pytorch",
                "version": torch.__version__,
                "threads": args.threads,
                "minibatch": b,
                "nodes": n,
                "step_ms": statistics.median(times),
            }
        )
    )


if __name__ == "__main__":
    main()
