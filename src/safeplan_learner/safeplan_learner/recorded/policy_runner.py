"""The policy as a service: load an actor-critic from a trainer checkpoint and act (no rclpy).

Acting runs a NumPy copy of the networks: for one observation, or K of one vectorised
step, torch's per-call overhead (~350 us here) dwarfs the arithmetic (~20 us). The copy is
refreshed on every load and matches ``ActorCritic.evaluate`` to float32 precision (tested).
``act_batch`` is one forward pass over the K observations; for K = 1 it draws the same
random numbers as ``act``, so both give the same actions from the same seed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import safeplan_sim

from ..learning.networks import ActorCritic, NumpyActorCritic


class PolicyRunner:
    """Acts for one task; ``load(checkpoint)`` swaps the weights in place (hot reload)."""

    def __init__(self, task: str, seed: int = 0, hidden: tuple = (64, 64)):
        env = safeplan_sim.make_task(task).unwrapped
        self.obs_dim, self.feature_dim = env.observation_space.shape[0], env.feature_size
        self.discrete = hasattr(env.action_space, "n")
        self.action_dim = 1 if self.discrete else int(np.prod(env.action_space.shape))
        self.ac = ActorCritic(self.obs_dim, env.action_space, hidden)
        env.close()
        self.rng = np.random.default_rng(seed)
        self.fast = NumpyActorCritic(self.ac)
        self.checkpoint: Path | None = None
        self.version = 0  # the checkpoint's epoch (0 = fresh weights): which policy acted

    def load(self, checkpoint) -> None:
        """Load the policy of a ``safeplan train`` checkpoint; ValueError naming a bad file."""
        path = Path(checkpoint)
        try:
            state = torch.load(path, weights_only=False)
            self.ac.load_state_dict(state["ac"])
            self.version = int(state.get("epoch", 0))
        except Exception as error:
            raise ValueError(f"{path}: not a usable on-policy checkpoint ({type(error).__name__}: {error})".splitlines()[0]) from None
        self.fast = NumpyActorCritic(self.ac)
        self.checkpoint = path

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        """(action row (action_dim,), log-prob, V, V_c) for one (obs_dim,) observation."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"obs must have shape ({self.obs_dim},), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("obs contains NaN or Inf")
        return self.fast.act(obs, self.rng)

    def act_batch(self, obs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``act`` for the K observations of one vectorised step, (K, obs_dim), in one forward pass:
        (actions (K, action_dim), log-probs (K,), V (K,), V_c (K,))."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or obs.shape[0] < 1:
            raise ValueError(f"obs must have shape (K, {self.obs_dim}) with K >= 1, got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("obs contains NaN or Inf")
        return self.fast.act_batch(obs, self.rng)
