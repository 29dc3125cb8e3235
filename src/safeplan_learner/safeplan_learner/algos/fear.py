"""Intrinsic fear (Lipton et al. 2016): DQN with a supervised fear model; DDPG for continuous tasks.

The fear model F(s) in [0, 1] is a classifier of "within fear_radius (k_r) steps of a
failure": the last k_r states of every failed episode are positives, the states of
episodes that did not fail (and the earlier states of failed ones) are negatives. It
penalises the bootstrap target,

    y = r - lambda(t) * F(s') + gamma * (1 - terminated) * max_a' Q_target(s', a')

with lambda(t) phased in linearly over fear_phase_in steps. The paper adapted it to DDPG
for continuous actions: the same penalty enters the DDPG critic target.
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ..learning.networks import mlp


@dataclass
class FearConfig:
    lr: float = 1e-3
    gamma: float = 0.99
    replay_size: int = 100_000
    batch_size: int = 64
    learning_starts: int = 500
    target_update_every: int = 500  # DQN hard target updates (steps)
    tau: float = 0.005  # DDPG soft target updates
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_steps: int = 20_000
    action_noise: float = 0.1  # DDPG Gaussian exploration noise (fraction of the action range)
    fear_radius: int = 10  # k_r
    fear_factor: float = 1.0  # lambda
    fear_phase_in: int = 10_000
    fear_lr: float = 1e-3
    hidden: tuple = (64, 64)


class Replay:
    """Preallocated ring buffer of (s, a, r, s', terminated)."""

    def __init__(self, size: int, obs_dim: int, action_dim: int):
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.actions = np.zeros((size, action_dim), np.float32)
        self.rewards = np.zeros(size, np.float32)
        self.terminated = np.zeros(size, np.float32)
        self.size, self.pos, self.count = size, 0, 0

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.terminated[i] = obs, action, reward, next_obs, terminated
        self.pos, self.count = (i + 1) % self.size, min(self.count + 1, self.size)

    def sample(self, n: int, rng: np.random.Generator):
        index = rng.integers(0, self.count, size=n)
        return tuple(torch.as_tensor(a[index]) for a in (self.obs, self.actions, self.rewards, self.next_obs, self.terminated))

    ARRAYS = ("obs", "next_obs", "actions", "rewards", "terminated")

    def state(self) -> dict:
        """The filled rows (``count`` of ``size``; the ring fills from row 0) as tensors (copies), so a
        checkpoint holds no numpy objects, loads weights_only, and is not 100,000 rows of zeros early on."""
        return {**{k: torch.from_numpy(getattr(self, k)[:self.count].copy()) for k in self.ARRAYS},
                "pos": self.pos, "count": self.count}

    def load(self, state: dict) -> None:
        """Restore ``state`` (filled rows only, or every row as checkpoints before issue 24 held) into
        this buffer's preallocated arrays; ValueError when it does not fit them."""
        count, pos = int(state["count"]), int(state["pos"])
        if not (0 <= count <= self.size and 0 <= pos < self.size and (pos == count or count == self.size)):
            raise ValueError(f"replay state with count {count}, pos {pos} does not fit a buffer of {self.size} rows")
        for k in self.ARRAYS:
            rows = np.asarray(state[k].numpy() if isinstance(state[k], torch.Tensor) else state[k])
            target = getattr(self, k)
            if rows.shape[1:] != target.shape[1:] or len(rows) not in (count, self.size):
                raise ValueError(f"replay {k} of shape {rows.shape} does not fit {count} of {target.shape}")
            target[:] = 0
            target[:count] = rows[:count]
        self.pos, self.count = pos, count


class IntrinsicFearAgent:
    """DQN (Discrete) or DDPG (Box) with the fear penalty. One instance serves N envs."""

    def __init__(self, obs_dim: int, action_space: gym.Space, n_envs: int, cfg: FearConfig, seed: int):
        self.cfg, self.n_envs = cfg, n_envs
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        self.rng = np.random.default_rng(seed)
        hidden = list(cfg.hidden)
        if self.discrete:
            self.n_actions = int(action_space.n)
            self.q = mlp([obs_dim, *hidden, self.n_actions])
            action_dim = 1
        else:
            self.low, self.high = action_space.low.astype(np.float32), action_space.high.astype(np.float32)
            action_dim = int(np.prod(action_space.shape))
            self.actor = nn.Sequential(mlp([obs_dim, *hidden, action_dim]), nn.Tanh())
            self.q = mlp([obs_dim + action_dim, *hidden, 1])
            self.actor_target = mlp([obs_dim, *hidden, action_dim])
            self.actor_target = nn.Sequential(self.actor_target, nn.Tanh())
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.q_target = mlp([obs_dim + (0 if self.discrete else action_dim), *hidden, self.n_actions if self.discrete else 1])
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.fear = mlp([obs_dim, *hidden, 1])
        self.fear_opt = torch.optim.Adam(self.fear.parameters(), lr=cfg.fear_lr)
        self.replay = Replay(cfg.replay_size, obs_dim, action_dim)
        self.danger_states = Replay(cfg.replay_size // 4, obs_dim, 1)
        self.safe_states = Replay(cfg.replay_size // 4, obs_dim, 1)
        self.episode_obs: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
        self.steps = 0

    # -- acting --------------------------------------------------------------------
    def epsilon(self) -> float:
        frac = min(1.0, self.steps / max(1, self.cfg.epsilon_decay_steps))
        return self.cfg.epsilon_start + frac * (self.cfg.epsilon_end - self.cfg.epsilon_start)

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """(B,) actions (B, d if continuous); ``explore=False``: greedy / noise-free (evaluation)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        if not explore:
            return self.q(obs_t).argmax(dim=1).numpy() if self.discrete else self._scale(self.actor(obs_t).numpy())
        if self.discrete:
            greedy = self.q(obs_t).argmax(dim=1).numpy()
            explore = self.rng.random(len(obs)) < self.epsilon()
            return np.where(explore, self.rng.integers(0, self.n_actions, len(obs)), greedy)
        action = self._scale(self.actor(obs_t).numpy())
        noise = self.rng.normal(scale=self.cfg.action_noise * (self.high - self.low) / 2, size=action.shape)
        return np.clip(action + noise, self.low, self.high)

    def _scale(self, unit: np.ndarray) -> np.ndarray:
        return self.low + (unit + 1.0) * 0.5 * (self.high - self.low)

    # -- learning ------------------------------------------------------------------
    def observe(self, obs, actions, rewards, next_obs, terminated, ended, failures) -> dict:
        """Store one step of N envs; ``ended`` marks episode ends, ``failures`` failed ends."""
        for k in range(self.n_envs):
            action = np.atleast_1d(actions[k]).astype(np.float32)
            self.replay.add(obs[k], action, rewards[k], next_obs[k], float(terminated[k]))
            self.episode_obs[k].append(obs[k])
            if ended[k]:
                self._label_episode(k, failed=bool(failures[k]), final_obs=next_obs[k])
        self.steps += self.n_envs
        if self.replay.count < self.cfg.learning_starts:
            return {}
        return self.update()

    def _label_episode(self, k: int, failed: bool, final_obs: np.ndarray) -> None:
        states = self.episode_obs[k] + [final_obs]
        cut = max(0, len(states) - self.cfg.fear_radius) if failed else len(states)
        for i, state in enumerate(states):
            (self.danger_states if i >= cut else self.safe_states).add(state, [0.0], 0.0, state, 0.0)
        self.episode_obs[k] = []

    def fear_weight(self) -> float:
        return self.cfg.fear_factor * min(1.0, self.steps / max(1, self.cfg.fear_phase_in))

    def update(self) -> dict:
        cfg = self.cfg
        obs, actions, rewards, next_obs, terminated = self.replay.sample(cfg.batch_size, self.rng)
        with torch.no_grad():
            fear = torch.sigmoid(self.fear(next_obs)).squeeze(-1) if self.danger_states.count else torch.zeros(len(obs))
            if self.discrete:
                next_q = self.q_target(next_obs).max(dim=1).values
            else:
                next_q = self.q_target(torch.cat([next_obs, self.actor_target(next_obs)], dim=1)).squeeze(-1)
            target = rewards - self.fear_weight() * fear + cfg.gamma * (1.0 - terminated) * next_q
        if self.discrete:
            q = self.q(obs).gather(1, actions.long()).squeeze(-1)
        else:
            unit = 2.0 * (actions - torch.as_tensor(self.low)) / torch.as_tensor(self.high - self.low) - 1.0
            q = self.q(torch.cat([obs, unit], dim=1)).squeeze(-1)
        q_loss = ((q - target) ** 2).mean()
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        stats = {"q_loss": float(q_loss.detach()), "fear_weight": self.fear_weight()}
        if not self.discrete:
            actor_loss = -self.q(torch.cat([obs, self.actor(obs)], dim=1)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            with torch.no_grad():
                for net, tgt in ((self.q, self.q_target), (self.actor, self.actor_target)):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.mul_(1 - cfg.tau).add_(cfg.tau * p)
        elif self.steps % cfg.target_update_every < self.n_envs:
            self.q_target.load_state_dict(self.q.state_dict())
        if self.danger_states.count and self.safe_states.count:
            stats["fear_loss"] = self._fit_fear()
        return stats

    def _fit_fear(self) -> float:
        half = self.cfg.batch_size // 2
        danger = self.danger_states.sample(half, self.rng)[0]
        safe = self.safe_states.sample(half, self.rng)[0]
        logits = self.fear(torch.cat([danger, safe])).squeeze(-1)
        labels = torch.cat([torch.ones(half), torch.zeros(half)])
        loss = nn.functional.binary_cross_entropy_with_logits(logits, labels)
        self.fear_opt.zero_grad()
        loss.backward()
        self.fear_opt.step()
        return float(loss.detach())

    # -- checkpoints ---------------------------------------------------------------------
    def modules(self) -> dict:
        mods = {"q": self.q, "q_target": self.q_target, "fear": self.fear, "q_opt": self.q_opt, "fear_opt": self.fear_opt}
        if not self.discrete:
            mods.update(actor=self.actor, actor_target=self.actor_target, actor_opt=self.actor_opt)
        return mods

    def state_dict(self) -> dict:
        return {"modules": {k: m.state_dict() for k, m in self.modules().items()}, "steps": self.steps,
                "rng": self.rng.bit_generator.state, "replay": self.replay.state(),
                "danger": self.danger_states.state(), "safe": self.safe_states.state()}

    def load_state_dict(self, state: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(state["modules"][k])
        self.steps = state["steps"]
        self.rng.bit_generator.state = state["rng"]
        self.replay.load(state["replay"])
        self.danger_states.load(state["danger"])
        self.safe_states.load(state["safe"])
        self.episode_obs = [[] for _ in range(self.n_envs)]
