"""Actor-critic networks: categorical policies for discrete tasks, Gaussian for continuous ones.

Every network has a reward critic V(s) and a cost critic V_c(s) (used by the Lagrangian
methods and CPO; the others ignore it). Shapes: obs (B, obs_dim) -> logits (B, n) or
mean (B, action_dim); values (B,).

``NumpyActorCritic`` mirrors the weights in NumPy for acting: for the K observations of one
vectorised step, torch's per-call overhead (~350 us here) dwarfs the arithmetic (~20 us).
The trainer refreshes it after every update; the policy runner on every load.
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
        """Sample actions for a (B, obs_dim) batch: (B,) ints or (B, action_dim) floats. The same draws
        as ``act_and_evaluate``, without the two value heads it does not need."""
        return self._sample(torch.as_tensor(obs, dtype=torch.float32), generator)[0].numpy()

    @torch.no_grad()
    def act_and_evaluate(self, obs: np.ndarray, generator: torch.Generator | None = None):
        """One forward pass: sampled actions, their log-probs, V and V_c, each (B,) (actions (B, d) if continuous).

        Written without torch.distributions objects: this runs once per collection step.
        """
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        actions, logp = self._sample(obs_t, generator)
        v, vc = self.values(obs_t)
        return actions.numpy(), logp.double().numpy(), v.double().numpy(), vc.double().numpy()

    def _sample(self, obs_t: torch.Tensor, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(actions, log-probs) drawn from pi(.|s) with ``generator``."""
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
        return actions, logp

    @torch.no_grad()
    def evaluate(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(logp, V, V_c) of the executed actions under the current networks, each (B,)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        logp = self.log_prob(obs_t, torch.as_tensor(actions, dtype=torch.float32))
        v, vc = self.values(obs_t)
        return logp.numpy().astype(np.float64), v.numpy().astype(np.float64), vc.numpy().astype(np.float64)


class NumpyActorCritic:
    """Inference-only mirror of an ActorCritic: weights copied out of torch."""

    def __init__(self, ac: ActorCritic):
        self.discrete = ac.discrete
        layers = lambda net: [(m.weight.detach().numpy().astype(np.float64).T.copy(),  # noqa: E731
                               m.bias.detach().numpy().astype(np.float64)) for m in net if isinstance(m, torch.nn.Linear)]
        self.pi, self.v, self.vc = layers(ac.pi), layers(ac.v), layers(ac.vc)
        self.log_std = None if self.discrete else ac.log_std.detach().numpy().astype(np.float64)
        self._stacked = self._stack(self.pi, self.v, self.vc)

    @staticmethod
    def _stack(*nets):
        """The three MLPs as one: first layers side by side (obs_dim, 3h), the later ones as (3, h, h')
        batches (outputs zero-padded to the widest), so a step's forward pass is 3 matmuls, not 9."""
        shapes = [[w.shape for w, _ in net] for net in nets]
        if len({len(s) for s in shapes}) != 1 or len({tuple(s[:-1]) for s in shapes}) != 1 or len(shapes[0]) < 2:
            return None
        first = (np.concatenate([net[0][0] for net in nets], axis=1), np.concatenate([net[0][1] for net in nets]))
        rest = []
        for i in range(1, len(nets[0])):
            width = max(net[i][0].shape[1] for net in nets)
            weight = np.zeros((len(nets), nets[0][i][0].shape[0], width))
            bias = np.zeros((len(nets), 1, width))
            for j, net in enumerate(nets):
                weight[j, :, :net[i][0].shape[1]] = net[i][0]
                bias[j, 0, :net[i][1].shape[0]] = net[i][1]
            rest.append((weight, bias))
        return first, rest

    def _forward_all(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(policy output (K, n), V (K,), V_c (K,)) of (K, obs_dim) observations in one stacked pass."""
        if self._stacked is None:
            return self._forward(self.pi, obs), self._forward(self.v, obs)[:, 0], self._forward(self.vc, obs)[:, 0]
        (weight, bias), rest = self._stacked
        x = np.tanh(obs @ weight + bias)  # (K, 3h)
        x = x.reshape(obs.shape[0], 3, -1).transpose(1, 0, 2)  # (3, K, h)
        for i, (weight, bias) in enumerate(rest):
            x = np.matmul(x, weight) + bias
            if i < len(rest) - 1:
                x = np.tanh(x)
        return x[0, :, :self.pi[-1][0].shape[1]], x[1, :, 0], x[2, :, 0]

    @staticmethod
    def _forward(layers, x: np.ndarray) -> np.ndarray:
        for i, (weight, bias) in enumerate(layers):
            x = x @ weight + bias
            if i < len(layers) - 1:
                x = np.tanh(x)
        return x

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float, float, float]:
        """(action row, log-prob, V, V_c) for one (obs_dim,) observation."""
        row, logp = self._draw(self._forward(self.pi, obs), rng)
        return row, logp, float(self._forward(self.v, obs)[0]), float(self._forward(self.vc, obs)[0])

    def _draw(self, out: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(action row (action_dim,) float64, log-prob) drawn with ``rng`` from one (n,) policy output."""
        if self.discrete:
            shifted = out - out.max()
            log_probs = shifted - np.log(np.exp(shifted).sum())
            cumulative = np.cumsum(np.exp(log_probs))  # inverse-CDF sampling (rng.choice costs ~30 us)
            action = min(int(np.searchsorted(cumulative, rng.random() * cumulative[-1], side="right")), out.shape[0] - 1)
            return np.array([float(action)]), float(log_probs[action])
        noise = rng.standard_normal(out.shape[0])
        return out + np.exp(self.log_std) * noise, float((-0.5 * noise ** 2 - self.log_std - 0.5 * np.log(2 * np.pi)).sum())

    def sample_rows(self, obs: np.ndarray, rngs) -> np.ndarray:
        """Actions for (K, obs_dim) observations, row k drawn with its own generator ``rngs[k]`` (K of them):
        (K,) int64 (discrete) or (K, action_dim) float64. Row k is exactly ``act(obs[k], rngs[k])``'s action
        whatever K is: each row gets its own forward pass, since the rows of one (K, obs_dim) BLAS product
        can differ in their last bits with K (OpenBLAS, odd K)."""
        rows = [self._draw(self._forward(self.pi, row), rng)[0] for row, rng in zip(obs, rngs, strict=True)]
        actions = np.stack(rows) if rows else np.empty((0, 1 if self.discrete else self.log_std.shape[0]))
        return actions[:, 0].astype(np.int64) if self.discrete else actions


    def act_batch(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(actions (K, action_dim), log-probs (K,), V (K,), V_c (K,)) for (K, obs_dim) observations, one pass."""
        out, v, vc = self._forward_all(obs)
        if self.discrete:
            shifted = out - out.max(axis=1, keepdims=True)
            log_probs = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
            cumulative = np.cumsum(np.exp(log_probs), axis=1)
            draws = rng.random(out.shape[0]) * cumulative[:, -1]
            actions = np.minimum((cumulative <= draws[:, None]).sum(axis=1), out.shape[1] - 1)
            rows, logp = actions[:, None].astype(np.float64), log_probs[np.arange(out.shape[0]), actions]
        else:
            noise = rng.standard_normal(out.shape)
            rows = out + np.exp(self.log_std) * noise
            logp = (-0.5 * noise ** 2 - self.log_std - 0.5 * np.log(2 * np.pi)).sum(axis=1)
        return rows, logp, v, vc

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B,) log pi(a|s) of (B,) or (B, 1) discrete / (B, d) continuous actions under these weights."""
        out = self._forward(self.pi, obs)
        if self.discrete:
            shifted = out - out.max(axis=1, keepdims=True)
            log_probs = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
            return log_probs[np.arange(out.shape[0]), np.asarray(actions).reshape(-1).astype(np.intp)]
        noise = (np.asarray(actions, dtype=np.float64) - out) / np.exp(self.log_std)
        return (-0.5 * noise ** 2 - self.log_std - 0.5 * np.log(2 * np.pi)).sum(axis=1)

    def values(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V (B,), V_c (B,)) of (B, obs_dim) observations."""
        return self._forward(self.v, obs)[:, 0], self._forward(self.vc, obs)[:, 0]

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The trainer's act: (actions (K,) int64 or (K, d), log-probs (K,), V (K,), V_c (K,)); act_batch's draws."""
        rows, logp, v, vc = self.act_batch(obs, rng)
        return (rows[:, 0].astype(np.int64) if self.discrete else rows), logp, v, vc
