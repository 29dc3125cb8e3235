"""The policy as a service: load an actor-critic from a trainer checkpoint and act (no rclpy).

Acting runs a NumPy copy of the networks: for one observation, or K of one vectorised
step, torch's per-call overhead (~350 us here) dwarfs the arithmetic (~20 us). The copy is
refreshed on every load and matches ``ActorCritic.evaluate`` to float32 precision (tested).
``act_batch`` is one forward pass over the K observations; for K = 1 it draws the same
random numbers as ``act``, so both give the same actions from the same seed. Checkpoint
files are read through ``learning.checkpoint_trust`` (checked, then loaded weights_only).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import safeplan_sim

from ..learning.checkpoint_trust import (DEFAULT_MAX_LOCAL_BYTES, CheckpointFile, CheckpointRefused,
                                         read_local_checkpoint, shown)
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
        self.checkpoint: Path | None = None  # the file acting (resolved), and its SHA-256
        self.sha256: str | None = None
        self.version = 0  # the checkpoint's epoch (0 = fresh weights): which policy acted

    def load(self, checkpoint, max_bytes: int = DEFAULT_MAX_LOCAL_BYTES) -> None:
        """Load the policy of a ``safeplan train`` checkpoint file the user named (``read_local_checkpoint``'s
        rules: a regular file of at most ``max_bytes`` bytes, weights_only); CheckpointRefused (a ValueError)
        naming a bad file, the weights unchanged."""
        file = read_local_checkpoint(checkpoint, max_bytes)
        self.load_state(file.state(), file)

    def load_state(self, state: dict, source: CheckpointFile) -> None:
        """Act with the weights of checkpoint ``state`` (``ac``: this task's ActorCritic state dict, ``epoch``: int >= 0)
        read from ``source``; CheckpointRefused('not_a_checkpoint') before anything changes if they do not fit."""
        weights, epoch, current = state.get("ac"), state.get("epoch", 0), self.ac.state_dict()
        if not isinstance(weights, dict) or weights.keys() != current.keys():
            raise CheckpointRefused("not_a_checkpoint", source.path, "no actor-critic weights for this task ('ac')")
        for key, value in current.items():
            given = weights[key]
            if not isinstance(given, torch.Tensor) or given.shape != value.shape or not given.is_floating_point():
                raise CheckpointRefused("not_a_checkpoint", source.path, f"ac.{shown(key, 60)} does not fit this task's "
                                        f"networks (want a float tensor of shape {tuple(value.shape)})")
            if not torch.isfinite(given).all():
                raise CheckpointRefused("not_a_checkpoint", source.path, f"ac.{shown(key, 60)} holds NaN or Inf")
        if type(epoch) is not int or epoch < 0:
            raise CheckpointRefused("not_a_checkpoint", source.path, "its epoch is not an integer >= 0")
        self.ac.load_state_dict(weights)
        self.version = epoch
        self.fast = NumpyActorCritic(self.ac)
        self.checkpoint, self.sha256 = source.path, source.sha256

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
