"""Actor-critic networks: categorical policies for discrete tasks, Gaussian for continuous ones.

Every network has a reward critic V(s) and a cost critic V_c(s) (used by the Lagrangian
methods and CPO; the others ignore it). Shapes: obs (B, obs_dim) -> logits (B, n) or
mean (B, action_dim); values (B,).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Independent, Normal


def mlp(sizes: list[int], activation=nn.Tanh, output_gain: float = 1.0) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, output_gain if last else np.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers += [linear] if last else [linear, activation()]
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    def __init__(self, obs_dim: int, action_space: gym.Space, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        out = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.pi = mlp([obs_dim, *hidden, out], output_gain=0.01)
        if not self.discrete:
            self.log_std = nn.Parameter(torch.full((out,), -0.5))
        self.v = mlp([obs_dim, *hidden, 1])
        self.vc = mlp([obs_dim, *hidden, 1])

    def policy_parameters(self) -> list[nn.Parameter]:
        return list(self.pi.parameters()) + ([] if self.discrete else [self.log_std])

    def critic_parameters(self) -> list[nn.Parameter]:
        return list(self.v.parameters()) + list(self.vc.parameters())

    def distribution(self, obs: torch.Tensor):
        out = self.pi(obs)
        if self.discrete:
            return Categorical(logits=out, validate_args=False)
        return Independent(Normal(out, self.log_std.exp(), validate_args=False), 1, validate_args=False)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B,) log pi(a|s); discrete actions arrive as (B,) or (B, 1) floats."""
        dist = self.distribution(obs)
        if self.discrete:
            return dist.log_prob(actions.reshape(-1).long())
        return dist.log_prob(actions)

    def values(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.v(obs).squeeze(-1), self.vc(obs).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """Sample actions for a (B, obs_dim) batch: (B,) ints or (B, action_dim) floats."""
        return self.act_and_evaluate(obs, generator)[0]

    @torch.no_grad()
    def act_and_evaluate(self, obs: np.ndarray, generator: torch.Generator | None = None):
        """One forward pass: sampled actions, their log-probs, V and V_c, each (B,) (actions (B, d) if continuous).

        Written without torch.distributions objects: this runs once per collection step.
        """
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        out = self.pi(obs_t)
        if self.discrete:
            log_probs = torch.log_softmax(out, dim=-1)
            actions = torch.multinomial(log_probs.exp(), 1, generator=generator)
            logp = log_probs.gather(1, actions).squeeze(-1)
            actions = actions.squeeze(-1)
        else:
            std = self.log_std.exp()
            noise = torch.randn(out.shape, generator=generator)
            actions = out + std * noise
            logp = (-0.5 * noise.pow(2) - self.log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        v, vc = self.values(obs_t)
        return actions.numpy(), logp.double().numpy(), v.double().numpy(), vc.double().numpy()

    @torch.no_grad()
    def evaluate(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(logp, V, V_c) of the executed actions under the current networks, each (B,)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        logp = self.log_prob(obs_t, torch.as_tensor(actions, dtype=torch.float32))
        v, vc = self.values(obs_t)
        return logp.numpy().astype(np.float64), v.numpy().astype(np.float64), vc.numpy().astype(np.float64)
