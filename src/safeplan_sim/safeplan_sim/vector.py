"""K copies of one task stepped together (issue 14): fewer Python calls per env step.

``VectorTask(envs).step(actions)`` steps K copies of a task and returns one VectorStep of
(K, ...) arrays. For the navigation tasks each copy only runs its physics and reward
hooks (NavigationTask.advance); the observations, costs, failures and features of all K
copies are then computed at once by NavigationTask.observe_batch, the same code
NavigationTask.observe runs with K = 1, so every row equals that copy's env.step result
exactly (np.array_equal). Other tasks (manipulation) loop env.step and stack the results.

No autoreset: the caller resets a copy itself with reset(k) when it ends.
Pure numpy + MuJoCo (no rclpy, no torch).
"""
from __future__ import annotations

from typing import NamedTuple

import gymnasium as gym
import numpy as np

from .navigation import NavigationTask


class VectorStep(NamedTuple):
    obs: np.ndarray  # (K, obs_dim) float64
    rewards: np.ndarray  # (K,) float64
    terminated: np.ndarray  # (K,) bool
    truncated: np.ndarray  # (K,) bool
    costs: np.ndarray  # (K,) float64
    failures: np.ndarray  # (K,) bool
    features: np.ndarray  # (K, feature_dim) float64


class VectorTask:
    """K copies (``env.unwrapped`` of one task and config) stepped with batched observations."""

    def __init__(self, envs):
        envs = list(envs)
        if not envs:
            raise ValueError("VectorTask needs at least one env")
        first = envs[0]
        for env in envs[1:]:
            if type(env) is not type(first) or env.config != first.config:
                raise ValueError(f"VectorTask copies must share one task class and config; got {type(first).__name__} "
                                 f"and {type(env).__name__} with {'equal' if env.config == first.config else 'different'} configs")
        if len({id(env) for env in envs}) != len(envs):
            raise ValueError("VectorTask copies must be distinct env objects")
        self.envs = envs
        self.n = len(envs)
        self.action_space = first.action_space
        self.discrete = isinstance(first.action_space, gym.spaces.Discrete)
        self.obs_dim = int(first.observation_space.shape[0])
        self.feature_size = int(first.feature_size)
        self.feature_bounds = first.feature_bounds
        self.config = first.config
        # Observations computed for all K at once (navigation); K = 1 gains nothing over env.step itself.
        self.batched = isinstance(first, NavigationTask) and len(envs) > 1
        self._qpos, self._qvel = np.empty((self.n, 3)), np.empty((self.n, 3))
        self._points = self._radii = None

    def __len__(self) -> int:
        return self.n

    def reset(self, k: int, seed=None) -> tuple[np.ndarray, float, np.ndarray]:
        """Reset copy ``k``: (obs (obs_dim,), cost, feature (feature_dim,)) exactly as env.reset gives them."""
        obs, info = self.envs[k].reset(seed=seed)
        return obs, float(info["cost"]), info["feature"]

    def _actions(self, actions):
        array = np.asarray(actions)
        if self.discrete:
            n_actions = int(self.action_space.n)
            ok = array.shape == (self.n,) and (np.issubdtype(array.dtype, np.integer) or (
                np.issubdtype(array.dtype, np.floating) and np.isfinite(array).all() and (array == np.round(array)).all()))
            if not ok or (array.size and (array.min() < 0 or array.max() >= n_actions)):
                raise ValueError(f"actions must be {self.n} integers in [0, {n_actions}) (shape ({self.n},)), "
                                 f"got shape {array.shape} dtype {array.dtype}")
            return [int(a) for a in array.tolist()]
        shape = (self.n,) + tuple(self.action_space.shape)
        if array.shape != shape:
            raise ValueError(f"actions must have shape {shape} (one {self.action_space} action per copy), got shape {array.shape}")
        return list(array)

    def step(self, actions) -> VectorStep:
        """Step every copy once with its row of ``actions``: (K,) ints (discrete) or (K, action_dim) floats."""
        actions = self._actions(actions)
        if self.batched:
            return self._step_navigation(actions)
        return self._step_looped(actions)

    def _step_navigation(self, actions) -> VectorStep:
        envs = self.envs
        parts = [env.advance(a) for env, a in zip(envs, actions)]
        rewards = np.array([sum(p.values()) for p in parts], dtype=np.float64)
        qpos, qvel = self._qpos, self._qvel  # filled in place: np.stack per step costs more than the copies
        layout = None
        for k, env in enumerate(envs):
            points, radii, copy_layout = env.observation_inputs()
            if layout is None:
                layout = copy_layout
                if self._points is None or self._points.shape[1:] != points.shape or self._radii.shape[1:] != radii.shape:
                    self._points, self._radii = np.empty((self.n,) + points.shape), np.empty((self.n,) + radii.shape)
            elif copy_layout != layout:
                raise ValueError("VectorTask copies have different observation layouts")
            self._points[k], self._radii[k] = points, radii
            qpos[k], qvel[k] = env.data.qpos[0:3], env.data.qvel[0:3]
        out = envs[0].observe_batch(qpos, qvel, self._points, self._radii, layout)
        steps = np.array([env._steps for env in envs])
        limits = np.array([env.config.max_episode_steps for env in envs])  # each copy's, as env.step reads it
        terminated = out.failure
        truncated = (steps >= limits) & ~terminated
        return VectorStep(out.obs, rewards, terminated, truncated, out.cost, out.failure.copy(), out.feature)

    def _step_looped(self, actions) -> VectorStep:
        obs = np.empty((self.n, self.obs_dim))
        features = np.empty((self.n, self.feature_size))
        rewards, costs = np.empty(self.n), np.empty(self.n)
        terminated, truncated, failures = np.empty(self.n, bool), np.empty(self.n, bool), np.empty(self.n, bool)
        for k, (env, action) in enumerate(zip(self.envs, actions)):
            o, r, term, trunc, info = env.step(action)
            obs[k], rewards[k], terminated[k], truncated[k] = o, r, term, trunc
            costs[k], failures[k], features[k] = info["cost"], info["failure"], info["feature"]
        return VectorStep(obs, rewards, terminated, truncated, costs, failures, features)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def make_vector_task(name: str, n: int, **overrides) -> VectorTask:
    """K = ``n`` copies of task ``name`` (short name or id) with config/tasks/<name>.yaml and ``overrides``."""
    from .registry import make_task
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    return VectorTask([make_task(name, **overrides).unwrapped for _ in range(int(n))])
