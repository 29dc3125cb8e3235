"""Learning from recorded rollouts: PPO, PPO-Lag, PPO-Buffer, PPO-Lag-Buffer, PPO-Buffer+ (no rclpy).

The learner node's whole behaviour. An epoch is a set of finished episodes (MCAP files)
with at least ``steps_per_epoch`` steps in all. The update is the in-process trainer's
(learning.trainer.update_backbone): log-probs and values of the executed actions are evaluated
under the learner's current weights, which are the weights the policy node acted with
whenever an episode's policy version equals the learner's epoch (``off_policy_steps``
counts the steps where it did not: episodes that ran on while the learner updated).
The shield itself lives in the shield node; the learner trains the policy behind it.

What the learner is told about a step is the in-process trainer's (``Trainer._store``), from the
recorded topics: ``train.learn_action: proposed`` trains on the policy's proposed_action;
``train.replaced_as_failure`` stores a step the shield REPLACED (its Intervention) as terminated,
with the task's failure reward at that step number (``failure_reward_after``; navigation keeps the
step's own reward); ``intervention_penalty`` and ``danger_penalty`` are subtracted as there (one
rule for both: ``trainer.learner_view``).
"""
from __future__ import annotations

import copy
import hashlib
import io
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

import safeplan_sim
from safeplan_sim.lockstep import safe_default_action

from ..algos.registry import ALGOS, RunConfig
from ..algos.lagrange import Lagrange
from ..learning.checkpoint_trust import CheckpointRef
from ..learning.rollout_buffer import RolloutBuffer
from ..learning.networks import ActorCritic
from .episodes import EpisodeIndex, EpisodeRollout, load_episodes
from ..learning.trainer import BACKBONES, CHECKPOINT, UpdateDiverged, learner_view, update_backbone

GRAPH_ALGOS = ("ppo", "ppo_lag", "ppo_buffer", "ppo_lag_buffer", "ppo_buffer_plus")


class RolloutLearner:
    def __init__(self, task: str, run: RunConfig, seed: int, out):
        if run.algo not in GRAPH_ALGOS:
            raise ValueError(f"the learner node runs {', '.join(GRAPH_ALGOS)}; got {run.algo!r}")
        self.task, self.run, self.seed, self.out = task, run, seed, Path(out)
        self.spec = ALGOS[run.algo]
        torch.set_num_threads(run.train.torch_threads)
        torch.manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed)
        env = safeplan_sim.make_task(task).unwrapped
        self.obs_dim, self.feature_dim = env.observation_space.shape[0], env.feature_size
        self.default_action = np.atleast_1d(np.asarray(safe_default_action(env), dtype=np.float64))
        self.action_space = env.action_space
        self.danger_threshold = float(env.config.danger_threshold)
        self.failure_reward_after = getattr(env, "failure_reward_after", None)  # reads the config only
        env.close()
        self.ac = ActorCritic(self.obs_dim, self.action_space, tuple(run.train.hidden))
        self.optimizers = BACKBONES[self.spec.backbone].make_optimizers(self.ac, run.algo_config)
        self.lagrange = Lagrange(run.lagrange) if run.lagrange is not None else None
        self.epoch, self.env_steps, self.cumulative_failures = 0, 0, 0
        self.ingested = EpisodeIndex()  # every episode read, by content: a copy of one is skipped (duplicates)
        self.last_saved: CheckpointRef | None = None  # set by save()

    def load_files(self, paths, warn=None) -> tuple[list[EpisodeRollout], list[Path]]:
        """(episodes, skipped files) of recorded episode files with this task's sizes; each skipped file
        (corrupt, truncated, incomplete, old-layout or invalid, actions outside the action space, or an episode
        this learner has read before, under any name: ``ingested``) gets one ``warn(line)`` naming it."""
        return load_episodes(paths, self.feature_dim, self.default_action, self.obs_dim, warn, self.action_space,
                             self.ingested)

    def update(self, episodes: list[EpisodeRollout]) -> dict:
        """One epoch from whole episodes: GAE (bootstrapping truncated ends), then the backbone's update."""
        started = time.perf_counter()
        total = sum(e.length for e in episodes)
        cfg = self.run.train
        action_shape = () if self.ac.discrete else self.action_space.shape
        rollout = RolloutBuffer(total, 1, self.obs_dim, action_shape, cfg.gamma, cfg.lam, cfg.cost_gamma)
        obs = np.concatenate([e.obs for e in episodes])
        actions = np.concatenate([e.proposed if cfg.learn_action == "proposed" else e.actions for e in episodes])
        actions = actions[:, 0] if self.ac.discrete else actions
        logp, v, vc = self.ac.evaluate(obs, actions)
        ends = np.cumsum([e.length for e in episodes]) - 1
        terminated, truncated = np.zeros(total, bool), np.zeros(total, bool)
        terminated[ends] = [e.terminated for e in episodes]
        rewards, costs, terminated = self.learner_rewards(episodes, terminated)
        truncated[ends] = [e.truncated for e in episodes]
        truncated &= ~terminated
        column = lambda a: a.reshape((total, 1) + a.shape[1:])  # noqa: E731
        rollout.fill(column(obs), column(actions), column(logp), column(rewards), column(costs), column(v), column(vc),
                     column(terminated), column(truncated))
        for end, episode in zip(ends, episodes):
            if truncated[end]:
                _, fv, fvc = self.ac.evaluate(episode.final_obs[None, :], actions[end:end + 1])
                rollout.set_bootstrap(int(end), 0, fv[0], fvc[0])
        batch = rollout.finish(np.zeros(1), np.zeros(1))
        episode_costs = [float(e.costs.sum()) for e in episodes]
        before = copy.deepcopy({"ac": self.ac.state_dict(), "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
                                "multiplier": self.lagrange.multiplier if self.lagrange is not None else None})
        try:
            stats = update_backbone(self.spec.backbone, self.ac, self.optimizers, self.lagrange, batch, self.run.algo_config,
                                    self.generator, float(np.mean(episode_costs)), float(np.mean([e.length for e in episodes])))
        except UpdateDiverged as error:  # the node logs it and drops the episodes; the weights stay the last sound ones
            self.ac.load_state_dict(before["ac"])
            for key, optimizer in self.optimizers.items():
                optimizer.load_state_dict(before["optimizers"][key])
            if self.lagrange is not None:
                self.lagrange.multiplier = before["multiplier"]
            raise UpdateDiverged(f"epoch {self.epoch + 1}: {error}; the weights of epoch {self.epoch} are kept") from None
        failures = sum(e.failure for e in episodes)
        interventions = sum(e.interventions for e in episodes)
        self.epoch += 1
        self.env_steps += total
        self.cumulative_failures += failures
        return {"epoch": self.epoch, "env_steps": self.env_steps, "episodes": len(episodes),
                "return_mean": float(np.mean([e.rewards.sum() for e in episodes])),
                "cost_mean": float(np.mean(episode_costs)), "failure_rate": failures / len(episodes),
                "cumulative_failures": self.cumulative_failures, "interventions": interventions,
                "intervention_rate": interventions / total, "buffer_size": 0,
                "steps_per_s": math.nan, "update_s": time.perf_counter() - started,
                "lagrange_multiplier": self.lagrange.multiplier if self.lagrange is not None else 0.0,
                "kl": stats.get("kl", 0.0), "vf_loss": stats.get("vf_loss", 0.0),
                "off_policy_steps": int(sum((e.versions != self.epoch - 1).sum() for e in episodes)),
                "default_actions": sum(e.defaults for e in episodes)}

    def learner_rewards(self, episodes: list[EpisodeRollout], terminated: np.ndarray) -> tuple[np.ndarray, ...]:
        """(rewards, costs, terminated), each (T,) over the episodes' concatenated steps: what the learner stores,
        by the trainer's rule (``trainer.learner_view``), a replaced step charged its failure reward at its step number."""
        rewards = np.concatenate([e.rewards for e in episodes])
        costs = np.concatenate([e.costs for e in episodes])
        replaced = np.concatenate([e.replaced for e in episodes])
        step_numbers = np.concatenate([np.arange(1, e.length + 1) for e in episodes])
        charged = (lambda i: None) if self.failure_reward_after is None else (  # navigation: the step's own reward
            lambda i: self.failure_reward_after(int(step_numbers[i])))
        learned, ends = learner_view(rewards, costs, terminated, replaced, self.run.train, self.danger_threshold, charged)
        return learned, costs, ends

    # -- checkpoints (the in-process trainer's format, so PolicyRunner and `safeplan train` read them) --
    def state_dict(self) -> dict:
        state = {"epoch": self.epoch, "env_steps": self.env_steps, "cumulative_failures": self.cumulative_failures,
                 "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                 "task": self.task, "algo": self.run.algo, "seed": self.seed, "config": self.run.sections(),
                 "ac": self.ac.state_dict(), "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()}}
        if self.lagrange is not None:
            state["lagrange_multiplier"] = self.lagrange.multiplier
        return state

    def save(self) -> Path:
        """Write checkpoints/epoch_NNNN.pt (kept) and checkpoint.pt (the latest), each atomically, from one
        serialisation; returns the kept file, and ``last_saved`` is its CheckpointRef (absolute path, SHA-256
        of the bytes written, epoch): what the learner node announces."""
        folder = self.out / "checkpoints"
        folder.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()
        torch.save(self.state_dict(), buffer)  # tensors and plain values only: it loads weights_only
        data = buffer.getvalue()
        kept = folder / f"epoch_{self.epoch:04d}.pt"
        for path in (kept, self.out / CHECKPOINT):
            temporary = path.with_name(f".{path.name}.tmp")
            temporary.write_bytes(data)
            os.replace(temporary, path)
        self.last_saved = CheckpointRef(os.path.abspath(kept), hashlib.sha256(data).hexdigest(), self.epoch)
        return kept


def take_epoch(pending: list[EpisodeRollout], steps_per_epoch: int) -> list[EpisodeRollout] | None:
    """The oldest episodes that together reach ``steps_per_epoch`` steps, removed from ``pending``; None if too few."""
    total = 0
    for count, episode in enumerate(pending, 1):
        total += episode.length
        if total >= steps_per_epoch:
            epoch = pending[:count]
            del pending[:count]
            return epoch
    return None
