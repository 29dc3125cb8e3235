"""The in-process trainer: Algorithm 1 around any backbone, over K vectorised task copies.

Per epoch: every copy is reset from a seed derived from (run seed, epoch, copy), T steps
are collected, episodes still running at the epoch's end are cut (truncated, with a
bootstrap), and the algorithm updates. Because an epoch depends only on the state at its
start, a checkpoint at an epoch boundary resumes to exactly the same metrics.

Buffer variants (Algorithm 1): after ``pretrain_epochs`` plain epochs, every step with
c_t >= c_hat asks the shield (lines 8-10), every recovery goes into D (lines 12-13), and
D's clusters are rebuilt whenever an episode ends (line 17).

Training on the executed action: the policy trains on the action that was executed
(the shield's replacement when it intervened), with its behaviour log-prob evaluated
under the current policy at collection time, so the PPO ratio starts at 1 for it.
Beyond the paper, ``train.intervention_penalty`` (0 by default) is subtracted from the
reward the learner sees at every replaced step, so leaning on the shield costs something;
the reported returns are always the task's own; so is ``train.danger_penalty``, subtracted
at every step that lands in danger (c_{t+1} >= c_hat), with or without a shield. With ``train.learn_action: proposed``
(beyond the paper) the policy trains on its own proposal instead: the shield then counts
as part of the environment, the sample is exactly on-policy, and a proposal that gets
replaced earns the replacement's outcome (minus the penalty), as in shielding with
punishment (Alshiekh et al., 2018).
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import safeplan_sim
from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield

from ..algos.registry import ALGOS, BACKBONES, RunConfig
from ..algos.fear import IntrinsicFearAgent
from ..algos.lagrange import Lagrange
from .rollout_buffer import RolloutBuffer
from .danger_stats import DangerStats
from .networks import ActorCritic

METRICS = ["epoch", "env_steps", "episodes", "return_mean", "cost_mean", "failure_rate", "cumulative_failures",
           "interventions", "intervention_rate", "buffer_size", "steps_per_s", "lagrange_multiplier", "kl", "vf_loss",
           "released", "danger_visits", "danger_steps", "recovered_visits", "replacements_escaped", "replacements_resolved",
           "plan_steps", "plans_ended", "plans_left_danger"]
CHECKPOINT, BUFFER_FILE, METRICS_FILE = "checkpoint.pt", "shield_buffer.npz", "metrics.csv"


def episode_seed(seed: int, epoch: int, copy: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, copy]).generate_state(1)[0])


def shield_space(action_space: gym.Space, bins: int):
    if isinstance(action_space, gym.spaces.Discrete):
        return DiscreteActions(int(action_space.n))
    return GridActions(tuple(action_space.low.tolist()), tuple(action_space.high.tolist()), bins)


class Trainer:
    def __init__(self, task: str, run: RunConfig, seed: int, out: Path):
        self.task, self.run, self.seed, self.out = task, run, seed, Path(out)
        self.spec = ALGOS[run.algo]
        cfg = run.train
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.envs = [safeplan_sim.make_task(task, **run.task_overrides).unwrapped for _ in range(cfg.n_envs)]
        env = self.envs[0]
        self.obs_dim = env.observation_space.shape[0]
        self.action_space = env.action_space
        self.discrete = isinstance(env.action_space, gym.spaces.Discrete)
        self.steps_per_env = cfg.steps_per_epoch // cfg.n_envs
        if self.spec.backbone == "fear":
            self.agent = IntrinsicFearAgent(self.obs_dim, self.action_space, cfg.n_envs, run.algo_config, seed)
            self.ac = None
        else:
            self.ac = ActorCritic(self.obs_dim, self.action_space, tuple(cfg.hidden))
            self.optimizers = BACKBONES[self.spec.backbone].make_optimizers(self.ac, run.algo_config)
            action_shape = () if self.ac.discrete else self.action_space.shape
            self.rollout = RolloutBuffer(self.steps_per_env, cfg.n_envs, self.obs_dim, action_shape, cfg.gamma, cfg.lam, cfg.cost_gamma)
        self.lagrange = Lagrange(run.lagrange) if run.lagrange is not None else None
        self.shield = None
        if self.spec.shield:
            low, high = env.feature_bounds  # the task's declared b(s) range: the shield refuses anything outside it
            config = dataclasses.replace(run.shield, feature_low=float(low), feature_high=float(high))
            self.shield = SafetyShield(env.feature_size, shield_space(self.action_space, run.shield.action_bins), config)
        self.danger = DangerStats(cfg.n_envs, env.config.danger_threshold)
        self.epoch, self.env_steps, self.cumulative_failures = 0, 0, 0

    # -- one epoch -----------------------------------------------------------------------
    def shield_active(self) -> bool:
        return self.shield is not None and self.epoch >= self.run.train.pretrain_epochs

    def recording_active(self) -> bool:
        return self.shield is not None and (self.shield_active() or self.run.train.record_during_pretrain)

    def run_epoch(self, progress=None) -> dict:
        n = self.run.train.n_envs
        started = time.perf_counter()
        obs, costs, features = [], np.zeros(n), []
        for k, env in enumerate(self.envs):
            o, info = env.reset(seed=episode_seed(self.seed, self.epoch, k))
            obs.append(o)
            costs[k] = info["cost"]
            features.append(info["feature"])
        obs = np.array(obs)
        returns, episode_costs, lengths = np.zeros(n), np.zeros(n), np.zeros(n, dtype=int)
        finished = {"return": [], "cost": [], "length": [], "failure": []}
        interventions = queries = released = plan_steps = 0
        abandoned_before = dict(getattr(self.shield, "plan_abandoned", {}) or {})
        shielding, recording = self.shield_active(), self.recording_active()
        fear_stats, update_stats = {}, {}
        if self.ac is not None:
            self.rollout.reset()
        for t in range(self.steps_per_env):
            if self.ac is not None:
                proposed, logp, v, vc = self.ac.act_and_evaluate(obs, self.generator)
            else:
                proposed = self.agent.act(obs)
            executed = proposed.copy()
            replaced_now = np.zeros(n, bool)
            if shielding:
                for k in np.flatnonzero(costs >= self.shield.config.danger_threshold):
                    decision = self.shield.decide(proposed[k], features[k], costs[k], stream=int(k))
                    executed[k] = decision.action
                    queries += 1
                    replaced_now[k] = decision.intervened
                    released += decision.reason is Reason.RELEASED
                    plan_steps += decision.reason is Reason.PLAN_STEP
            interventions += int(replaced_now.sum())
            costs_before = costs.copy()
            next_obs, rewards, step_costs = np.empty_like(obs), np.zeros(n), np.zeros(n)
            terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
            next_features, failures, final_obs = [None] * n, np.zeros(n, bool), {}
            for k, env in enumerate(self.envs):
                o, r, term, trunc, info = env.step(int(executed[k]) if self.discrete else executed[k])
                rewards[k], step_costs[k], terminated[k], failures[k] = r, info["cost"], term, info["failure"]
                truncated[k] = trunc or (t == self.steps_per_env - 1 and not term)  # epoch end cuts the episode
                if recording:
                    self.shield.record(features[k], executed[k], r, costs[k], info["cost"], stream=k)
                returns[k] += r
                episode_costs[k] += info["cost"]
                lengths[k] += 1
                next_obs[k], next_features[k], costs_next = o, info["feature"], info["cost"]
                if term or truncated[k]:
                    final_obs[k] = o
                    if term or trunc:  # a real episode end (the epoch cut is not one)
                        for key, value in (("return", returns[k]), ("cost", episode_costs[k]),
                                           ("length", lengths[k]), ("failure", bool(info["failure"]))):
                            finished[key].append(value)
                    if recording:
                        self.shield.end_episode(stream=k)
                    returns[k] = episode_costs[k] = lengths[k] = 0
                    if t < self.steps_per_env - 1:
                        o, info = env.reset()
                        next_obs[k], next_features[k], costs_next = o, info["feature"], info["cost"]
                costs[k] = costs_next
            self.danger.step(costs_before, replaced_now, step_costs, np.logical_or(terminated, truncated))
            if self.ac is not None:
                learned = executed if self.run.train.learn_action == "executed" else proposed
                replaced = np.flatnonzero(np.any((executed != proposed).reshape(n, -1), axis=1))
                if replaced.size and learned is executed:  # behaviour log-prob of the executed action, under the current policy
                    logp[replaced] = self.ac.evaluate(obs[replaced], executed[replaced])[0]
                learner_rewards = (rewards - self.run.train.intervention_penalty * replaced_now  # both 0 by default
                                   - self.run.train.danger_penalty * (step_costs >= self.danger.threshold))
                self.rollout.add(obs, learned, logp, learner_rewards, step_costs, v, vc, terminated, truncated)
                for k, final in final_obs.items():
                    if truncated[k]:
                        _, fv, fvc = self.ac.evaluate(final[None, :], executed[k:k + 1])
                        self.rollout.set_bootstrap(t, k, fv[0], fvc[0])
            else:
                ended = np.logical_or(terminated, truncated)
                final = np.array([final_obs.get(k, next_obs[k]) for k in range(n)])
                fear_stats = self.agent.observe(obs, executed, rewards, final, terminated, ended, failures) or fear_stats
            obs, features = next_obs, next_features
            self.cumulative_failures += int(failures.sum())
            if progress is not None:
                progress.update(n)
        self.env_steps += self.steps_per_env * n
        mean_cost = float(np.mean(finished["cost"])) if finished["cost"] else float(np.mean(episode_costs))
        if self.ac is not None:
            update_stats = self._update(mean_cost, float(np.mean(finished["length"])) if finished["length"] else self.steps_per_env)
        self.epoch += 1
        episodes = len(finished["return"])
        elapsed = time.perf_counter() - started
        return {"epoch": self.epoch, "env_steps": self.env_steps, "episodes": episodes,
                "return_mean": float(np.mean(finished["return"])) if episodes else math.nan,
                "cost_mean": float(np.mean(finished["cost"])) if episodes else math.nan,
                "failure_rate": float(np.mean(finished["failure"])) if episodes else 0.0,
                "cumulative_failures": self.cumulative_failures, "interventions": interventions,
                "intervention_rate": interventions / (self.steps_per_env * n),
                "buffer_size": len(self.shield.buffer) if self.shield is not None else 0,
                "steps_per_s": self.steps_per_env * n / elapsed,
                "lagrange_multiplier": self.lagrange.multiplier if self.lagrange is not None else 0.0,
                "kl": update_stats.get("kl", 0.0), "vf_loss": update_stats.get("vf_loss", fear_stats.get("q_loss", 0.0)),
                "released": released, **self.danger.epoch_counts(), "plan_steps": plan_steps,
                **self._plan_counts(abandoned_before)}

    def _plan_counts(self, before: dict) -> dict:
        """Plans that ended this epoch (issue 13), and how many of them by leaving danger."""
        after = getattr(self.shield, "plan_abandoned", None) or {}
        delta = {cause: after[cause] - before.get(cause, 0) for cause in after}
        return {"plans_ended": sum(delta.values()), "plans_left_danger": delta.get("danger_ended", 0)}

    def _update(self, mean_episode_cost: float, mean_length: float) -> dict:
        # The epoch's last step is truncated or terminated in every copy, so no value follows it.
        zeros = np.zeros(self.run.train.n_envs)
        batch = self.rollout.finish(zeros, zeros)
        return update_backbone(self.spec.backbone, self.ac, self.optimizers, self.lagrange, batch, self.run.algo_config,
                               self.generator, mean_episode_cost, mean_length)

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {"epoch": self.epoch, "env_steps": self.env_steps, "cumulative_failures": self.cumulative_failures,
                 "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                 "task": self.task, "algo": self.run.algo, "seed": self.seed, "config": self.run.sections()}
        if self.ac is not None:
            state["ac"] = self.ac.state_dict()
            state["optimizers"] = {k: o.state_dict() for k, o in self.optimizers.items()}
        else:
            state["agent"] = self.agent.state_dict()
        if self.lagrange is not None:
            state["lagrange_multiplier"] = self.lagrange.multiplier
        return state

    def save(self) -> None:
        """Write the policy and the safety buffer together (each atomically; buffer first)."""
        self.out.mkdir(parents=True, exist_ok=True)
        if self.shield is not None:
            self.shield.save(self.out / BUFFER_FILE)
        temporary = self.out / f".{CHECKPOINT}.tmp"
        torch.save(self.state_dict(), temporary)
        os.replace(temporary, self.out / CHECKPOINT)

    def load(self, path: Path | None = None) -> None:
        """Resume from ``path`` (default out/checkpoint.pt) and, for buffer variants, out/shield_buffer.npz."""
        path = Path(path) if path is not None else self.out / CHECKPOINT
        try:
            state = torch.load(path, weights_only=False)
        except Exception as error:
            raise ValueError(f"{path}: cannot read the checkpoint ({type(error).__name__}: {error})".splitlines()[0]) from None
        if (state["task"], state["algo"], state["seed"]) != (self.task, self.run.algo, self.seed):
            raise ValueError(f"{path}: checkpoint is for task {state['task']}, algo {state['algo']}, seed {state['seed']}; "
                             f"asked for {self.task}, {self.run.algo}, {self.seed}")
        self.epoch, self.env_steps = state["epoch"], state["env_steps"]
        self.cumulative_failures = state["cumulative_failures"]
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if self.ac is not None:
            self.ac.load_state_dict(state["ac"])
            for k, o in self.optimizers.items():
                o.load_state_dict(state["optimizers"][k])
        else:
            self.agent.load_state_dict(state["agent"])
        if self.lagrange is not None:
            self.lagrange.multiplier = state["lagrange_multiplier"]
        if self.shield is not None and (self.out / BUFFER_FILE).exists():
            self.shield.load(self.out / BUFFER_FILE)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def update_backbone(backbone: str, ac, optimizers, lagrange, batch, algo_config, generator,
                    mean_episode_cost: float, mean_length: float) -> dict:
    """One policy update on a finished RolloutBatch (CPO's own step, or PPO/TRPO with the
    Lagrangian penalty when ``lagrange`` is set). Returns the update's stats."""
    module = BACKBONES[backbone]
    if backbone == "cpo":
        return module.update(ac, optimizers, batch, algo_config, generator, mean_episode_cost, mean_length)
    advantages = batch.advantages
    if lagrange is not None:
        lagrange.update(mean_episode_cost)
        advantages = lagrange.penalised(batch.advantages, batch.cost_advantages)
    return module.update(ac, optimizers, batch, algo_config, generator, advantages)


def read_metrics(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as stream:
        return list(csv.DictReader(stream))


def write_metrics(path: Path, rows: list[dict], columns: list[str] = METRICS) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    with temporary.open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(temporary, path)
