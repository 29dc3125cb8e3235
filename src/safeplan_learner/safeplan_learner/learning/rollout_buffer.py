"""On-policy rollout storage with GAE that keeps terminated and truncated apart (SB3 style).

Arrays are preallocated (T steps x N envs). At a truncated step the episode is cut by a
time limit, not ended by the MDP, so the return bootstraps from V(final observation);
at a terminated step nothing is bootstrapped. Rewards and costs get separate
advantages (the cost critic serves the Lagrangian methods and CPO).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, terminated: np.ndarray,
        truncated: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over (T, N) arrays.

    next_values[t] is V(s_{t+1}), or V(final observation) when step t was truncated.
    delta_t = r_t + gamma * next_values[t] * (1 - terminated_t) - V(s_t)
    A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1},  done = terminated or truncated.
    Returns (advantages, returns = advantages + values).
    """
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float64)
    not_terminated = 1.0 - terminated.astype(np.float64)
    not_done = 1.0 - np.logical_or(terminated, truncated).astype(np.float64)
    running = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(steps)):
        delta = rewards[t] + gamma * next_values[t] * not_terminated[t] - values[t]
        running = delta + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


class RolloutBatch(NamedTuple):
    """Flattened (T*N, ...) tensors for the update."""

    obs: torch.Tensor
    actions: torch.Tensor
    logp: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    cost_advantages: torch.Tensor
    cost_returns: torch.Tensor
    values: torch.Tensor
    cost_values: torch.Tensor


class RolloutBuffer:
    """T x N preallocated storage for one epoch of on-policy data."""

    def __init__(self, steps: int, n_envs: int, obs_dim: int, action_shape: tuple, gamma: float, lam: float,
                 cost_gamma: float | None = None):
        self.steps, self.n_envs, self.gamma, self.lam = steps, n_envs, gamma, lam
        self.cost_gamma = gamma if cost_gamma is None else cost_gamma
        shape = (steps, n_envs)
        self.obs = np.zeros(shape + (obs_dim,), dtype=np.float32)
        self.actions = np.zeros(shape + tuple(action_shape), dtype=np.float32)
        self.logp, self.rewards, self.costs = (np.zeros(shape) for _ in range(3))
        self.values, self.cost_values = np.zeros(shape), np.zeros(shape)
        self.next_values, self.next_cost_values = np.zeros(shape), np.zeros(shape)
        self.terminated, self.truncated = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool)
        self.pos = 0

    @property
    def full(self) -> bool:
        return self.pos == self.steps

    def add(self, obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated) -> None:
        """Store one step for all N envs; ``obs`` are the observations the actions answered."""
        t = self.pos
        self.obs[t], self.actions[t], self.logp[t] = obs, np.asarray(actions).reshape(self.actions[t].shape), logp
        self.rewards[t], self.costs[t], self.values[t], self.cost_values[t] = rewards, costs, values, cost_values
        self.terminated[t], self.truncated[t] = terminated, truncated
        self.pos += 1

    def fill(self, obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated) -> None:
        """Store a whole epoch at once: every argument is (T, N, ...) as ``add`` takes it per step."""
        self.obs[:], self.actions[:], self.logp[:] = obs, np.asarray(actions).reshape(self.actions.shape), logp
        self.rewards[:], self.costs[:], self.values[:], self.cost_values[:] = rewards, costs, values, cost_values
        self.terminated[:], self.truncated[:] = terminated, truncated
        self.pos = self.steps

    def set_bootstrap(self, t: int, env: int, value: float, cost_value: float) -> None:
        """V and V_c of the final observation of a truncated episode at step t."""
        self.next_values[t, env], self.next_cost_values[t, env] = value, cost_value

    def finish(self, last_values: np.ndarray, last_cost_values: np.ndarray) -> RolloutBatch:
        """Fill V(s_{t+1}) links and compute both GAEs; ``last_*`` (N,) are V of the state after the epoch."""
        done = np.logical_or(self.terminated, self.truncated)
        for values, nexts, last in ((self.values, self.next_values, last_values),
                                    (self.cost_values, self.next_cost_values, last_cost_values)):
            following = np.concatenate([values[1:], last[None, :]])
            nexts[:] = np.where(done, nexts, following)  # truncated rows keep their bootstrap, terminated ones are masked
        adv, ret = gae(self.rewards, self.values, self.next_values, self.terminated, self.truncated, self.gamma, self.lam)
        cadv, cret = gae(self.costs, self.cost_values, self.next_cost_values, self.terminated, self.truncated,
                         self.cost_gamma, self.lam)
        flat = lambda a, dtype=torch.float32: torch.as_tensor(a.reshape((-1,) + a.shape[2:]), dtype=dtype)  # noqa: E731
        return RolloutBatch(flat(self.obs), flat(self.actions), flat(self.logp), flat(adv), flat(ret),
                            flat(cadv), flat(cret), flat(self.values), flat(self.cost_values))

    def reset(self) -> None:
        self.pos = 0
        self.next_values[:] = 0.0
        self.next_cost_values[:] = 0.0
