"""The policy as a service: load an actor-critic from a trainer checkpoint and act (no rclpy)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import safeplan_sim

from .networks import ActorCritic


class PolicyRunner:
    """Acts for one task; ``load(checkpoint)`` swaps the weights in place (hot reload)."""

    def __init__(self, task: str, seed: int = 0, hidden: tuple = (64, 64)):
        env = safeplan_sim.make_task(task).unwrapped
        self.obs_dim, self.feature_dim = env.observation_space.shape[0], env.feature_size
        self.discrete = hasattr(env.action_space, "n")
        self.action_dim = 1 if self.discrete else int(np.prod(env.action_space.shape))
        self.ac = ActorCritic(self.obs_dim, env.action_space, hidden)
        env.close()
        self.generator = torch.Generator().manual_seed(seed)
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
        self.checkpoint = path

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        """(action row (action_dim,), log-prob, V, V_c) for one (obs_dim,) observation."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"obs must have shape ({self.obs_dim},), got {obs.shape}")
        actions, logp, v, vc = self.ac.act_and_evaluate(obs[None, :], self.generator)
        return np.atleast_1d(actions[0]).astype(np.float64), float(logp[0]), float(v[0]), float(vc[0])
