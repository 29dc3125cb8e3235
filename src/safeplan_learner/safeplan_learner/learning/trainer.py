"""The in-process trainer: Algorithm 1 around any backbone, over K vectorised task copies.

Per epoch: every copy is reset from a seed derived from (run seed, epoch, copy), T steps
are collected, episodes still running at the epoch's end are cut (truncated, with a
bootstrap), and the algorithm updates. The K copies step together (safeplan_sim.vector:
batched observations) and the policy acts through a NumPy mirror of its weights, refreshed
after each update. Each step of ``run_epoch`` is one named method: ``_act``, ``_filter``
(Algorithm 1, lines 8-10), the vector step, ``_record`` (lines 12-13), ``_store`` (rollout
and bootstrap) and ``_advance`` (episode ends, line 17, resets). Because an epoch depends only on the state at its
start, a checkpoint at an epoch boundary resumes to exactly the same metrics.

Buffer variants (Algorithm 1): after ``pretrain_epochs`` plain epochs, every step with
c_t >= c_hat asks the shield (lines 8-10), every recovery goes into D (lines 12-13), and
D's clusters are rebuilt whenever an episode ends (line 17). Every failure of an epoch gets one
cause and a warning lead time (``failure_causes``: the ``failures_<cause>`` and ``lead_*`` columns,
which sum to the epoch's failures); every copy's episode ends at the epoch's cut, so no danger visit
spans two epochs and a resumed run counts exactly as an uninterrupted one.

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
punishment (Alshiekh et al., 2018). ``train.replaced_as_failure`` (beyond the paper, with
``proposed``) goes further: a replaced proposal is stored as terminated, so the learner values
it as the failure the shield prevented (no bootstrap past it) while the episode goes on, with the
reward that failure would have earned (a task's ``failure_reward()``: manipulation charges the
unplayed steps; navigation's failing step earns its own reward).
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

from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield
from safeplan_sim.vector import make_vector_task

from ..algos.registry import ALGOS, BACKBONES, RunConfig
from ..algos.fear import IntrinsicFearAgent
from ..algos.lagrange import Lagrange
from .checkpoint_trust import DEFAULT_MAX_LOCAL_BYTES, CheckpointRefused, read_local_checkpoint, shown
from .rollout_buffer import RolloutBuffer
from .danger_stats import DangerStats
from .failure_causes import COLUMNS as FAILURE_COLUMNS, FailureCauses
from .networks import ActorCritic, NumpyActorCritic

METRICS = ["epoch", "env_steps", "episodes", "return_mean", "cost_mean", "failure_rate", "cumulative_failures",
           "interventions", "intervention_rate", "buffer_size", "steps_per_s", "lagrange_multiplier", "kl", "vf_loss",
           "released", "danger_visits", "danger_steps", "recovered_visits", "replacements_escaped", "replacements_resolved",
           "plan_steps", "plans_ended", "plans_left_danger", *FAILURE_COLUMNS]
CHECKPOINT, BUFFER_FILE, METRICS_FILE = "checkpoint.pt", "shield_buffer.npz", "metrics.csv"


def episode_seed(seed: int, epoch: int, copy: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, copy]).generate_state(1)[0])


def shield_space(action_space: gym.Space, bins: int):
    if isinstance(action_space, gym.spaces.Discrete):
        return DiscreteActions(int(action_space.n))
    return GridActions(tuple(action_space.low.tolist()), tuple(action_space.high.tolist()), bins)


@dataclasses.dataclass
class EpochState:
    """What one epoch's rollout loop carries from step to step, per copy k of K."""

    obs: np.ndarray  # (K, obs_dim): s_t
    costs: np.ndarray  # (K,): c_t
    features: np.ndarray  # (K, feature_dim): b_t
    returns: np.ndarray  # (K,): the running episode's return so far
    episode_costs: np.ndarray  # (K,)
    lengths: np.ndarray  # (K,) int
    finished: dict = dataclasses.field(default_factory=lambda: {"return": [], "cost": [], "length": [], "failure": []})
    interventions: int = 0
    released: int = 0
    plan_steps: int = 0
    fear_stats: dict = dataclasses.field(default_factory=dict)


def config_change(saved, asked: dict) -> str:
    """"section.key=saved, asked for value" for the first entry where a checkpoint's sections differ
    from ``asked`` (RunConfig.sections()), or "" when none does. Keys the checkpoint lacks (fields
    added after it was written, at their defaults then) are not compared."""
    if not isinstance(saved, dict):
        return ""
    if dict(saved.get("task") or {}) != dict(asked.get("task") or {}):  # task overrides: compared whole
        return f"task overrides {shown(saved.get('task') or {}, 80)}, asked for {shown(asked.get('task') or {}, 80)}"
    for section, values in asked.items():
        old = saved.get(section)
        for key, value in values.items():
            if isinstance(old, dict) and key in old and _plain(old[key]) != _plain(value):
                return f"{section}.{key}={shown(old[key], 40)}, asked for {shown(value, 40)}"
    return ""


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


class Trainer:
    def __init__(self, task: str, run: RunConfig, seed: int, out: Path):
        self.task, self.run, self.seed, self.out = task, run, seed, Path(out)
        self.spec = ALGOS[run.algo]
        cfg = run.train
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed)  # minibatch order in the updates
        self.acting_rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))  # the policy's draws
        self.vec = make_vector_task(task, cfg.n_envs, **run.task_overrides)
        self.envs = self.vec.envs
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
        # c_hat of the failure causes: the shield's, which decides the dangerous steps (Algorithm 1, line 8)
        self.causes = FailureCauses(cfg.n_envs, self.shield.config.danger_threshold if self.shield is not None
                                    else env.config.danger_threshold)
        self.epoch, self.env_steps, self.cumulative_failures = 0, 0, 0

    # -- one epoch -----------------------------------------------------------------------
    def shield_active(self) -> bool:
        return self.shield is not None and self.epoch >= self.run.train.pretrain_epochs

    def recording_active(self) -> bool:
        return self.shield is not None and (self.shield_active() or self.run.train.record_during_pretrain)

    def run_epoch(self, progress=None) -> dict:
        """Collect T steps of every copy (Algorithm 1's inner loop), then update; returns the epoch's metrics row."""
        started = time.perf_counter()
        abandoned_before = dict(getattr(self.shield, "plan_abandoned", {}) or {})
        shielding, recording = self.shield_active(), self.recording_active()
        state = self._start_epoch()
        for t in range(self.steps_per_env):
            proposed, logp, v, vc = self._act(state.obs)
            if shielding:
                executed, replaced, reasons = self._filter(proposed, state)
            else:
                executed, replaced, reasons = proposed, np.zeros(len(proposed), bool), [None] * len(proposed)
            step = self.vec.step(executed)
            truncated = step.truncated | ((t == self.steps_per_env - 1) & ~step.terminated)  # the epoch's end cuts episodes
            if recording:
                self._record(state, executed, step)
            ended = step.terminated | truncated
            self.danger.step(state.costs, replaced, step.costs, ended)
            self.causes.step(state.costs, reasons, step.failures, ended)
            if self.ac is not None:
                self._store(t, state, proposed, executed, logp, v, vc, replaced, step, truncated)
            else:
                state.fear_stats = self.agent.observe(state.obs, executed, step.rewards, step.obs, step.terminated, ended,
                                                      step.failures) or state.fear_stats
            self._advance(t, state, step, truncated, recording)
            if progress is not None:
                progress.update(len(executed))
        return self._finish_epoch(state, started, abandoned_before)

    def _start_epoch(self) -> EpochState:
        """Reset every copy from a seed derived from (run seed, epoch, copy); refresh the acting weights."""
        n = self.vec.n
        obs, costs, features = np.empty((n, self.obs_dim)), np.zeros(n), np.empty((n, self.vec.feature_size))
        for k in range(n):
            obs[k], costs[k], features[k] = self.vec.reset(k, seed=episode_seed(self.seed, self.epoch, k))
        if self.ac is not None:
            self.actor = NumpyActorCritic(self.ac)  # the weights only change in _update
            self.rollout.reset()
        return EpochState(obs, costs, features, np.zeros(n), np.zeros(n), np.zeros(n, dtype=int))

    def _act(self, obs: np.ndarray):
        """The policy's proposals for (K, obs_dim) observations: (actions, log-probs, V, V_c); None stats for fear."""
        if self.ac is not None:
            return self.actor.sample(obs, self.acting_rng)
        return self.agent.act(obs), None, None, None

    def _filter(self, proposed: np.ndarray, state: EpochState) -> tuple[np.ndarray, np.ndarray, list]:
        """Algorithm 1, lines 8-10: every copy in danger (c_t >= c_hat) asks the shield. Returns (executed,
        replaced (K,), reasons: K entries, the decision's Reason for the copies that asked, None for the others)."""
        executed, replaced = proposed.copy(), np.zeros(len(proposed), bool)
        reasons: list = [None] * len(proposed)
        danger = np.flatnonzero(state.costs >= self.shield.config.danger_threshold)
        decisions = self.shield.decide_batch(proposed[danger], state.features[danger], state.costs[danger],
                                             danger.tolist()) if danger.size else []
        for k, decision in zip(danger.tolist(), decisions):  # what decide() per copy, in ascending k, returns
            executed[k] = decision.action
            replaced[k] = decision.intervened
            reasons[k] = decision.reason
            state.released += decision.reason is Reason.RELEASED
            state.plan_steps += decision.reason is Reason.PLAN_STEP
        state.interventions += int(replaced.sum())
        return executed, replaced, reasons

    def _record(self, state: EpochState, executed: np.ndarray, step) -> None:
        """Algorithm 1, lines 12-13: every step of every copy goes to the shield, which keeps the recoveries."""
        for k in range(self.vec.n):
            self.shield.record(state.features[k], executed[k], step.rewards[k], state.costs[k], step.costs[k], stream=k)

    def _store(self, t: int, state: EpochState, proposed, executed, logp, v, vc, replaced, step, truncated) -> None:
        """Add step t to the rollout: the learned action, its behaviour log-prob, and a bootstrap at each truncation."""
        cfg = self.run.train
        learned = executed if cfg.learn_action == "executed" else proposed
        changed = np.flatnonzero(np.any((executed != proposed).reshape(len(executed), -1), axis=1))
        if changed.size and cfg.learn_action == "executed":  # behaviour log-prob of the executed action, under the current policy
            logp = logp.copy()
            logp[changed] = self.actor.log_prob(state.obs[changed], executed[changed])
        learner_rewards, ends = learner_view(
            step.rewards, step.costs, step.terminated, replaced, cfg, self.danger.threshold,
            lambda k: getattr(self.envs[k], "failure_reward", lambda: None)())  # navigation: the step's own reward
        self.rollout.add(state.obs, learned, logp, learner_rewards, step.costs, v, vc, ends, truncated & ~ends)
        cut = np.flatnonzero(truncated)
        if cut.size:
            final_v, final_vc = self.actor.values(step.obs[cut])
            for i, k in enumerate(cut):
                self.rollout.set_bootstrap(t, int(k), final_v[i], final_vc[i])

    def _advance(self, t: int, state: EpochState, step, truncated: np.ndarray, recording: bool) -> None:
        """Episode bookkeeping; a copy whose episode ended rebuilds D (Algorithm 1, line 17) and is reset."""
        state.returns += step.rewards
        state.episode_costs += step.costs
        state.lengths += 1
        self.cumulative_failures += int(step.failures.sum())
        state.obs, state.costs, state.features = step.obs, step.costs.copy(), step.features
        for k in np.flatnonzero(step.terminated | truncated):
            if step.terminated[k] or step.truncated[k]:  # a real episode end (the epoch cut is not one)
                for key, value in (("return", state.returns[k]), ("cost", state.episode_costs[k]),
                                   ("length", state.lengths[k]), ("failure", bool(step.failures[k]))):
                    state.finished[key].append(value)
            if recording and step.failures[k] and self.shield.config.failure_memory:  # beyond the paper (0 = off)
                self.shield.record_failure(int(k))  # the failure memory F learns this failure's last dangerous (b, a)
            if recording:
                self.shield.end_episode(stream=int(k))
            state.returns[k] = state.episode_costs[k] = state.lengths[k] = 0
            if t < self.steps_per_env - 1:
                state.obs[k], state.costs[k], state.features[k] = self.vec.reset(int(k))

    def _finish_epoch(self, state: EpochState, started: float, abandoned_before: dict) -> dict:
        n, finished = self.vec.n, state.finished
        self.env_steps += self.steps_per_env * n
        mean_cost = float(np.mean(finished["cost"])) if finished["cost"] else float(np.mean(state.episode_costs))
        update_stats = {}
        if self.ac is not None:
            update_stats = self._update(mean_cost, float(np.mean(finished["length"])) if finished["length"] else self.steps_per_env)
        self.epoch += 1
        episodes = len(finished["return"])
        elapsed = time.perf_counter() - started
        return {"epoch": self.epoch, "env_steps": self.env_steps, "episodes": episodes,
                "return_mean": float(np.mean(finished["return"])) if episodes else math.nan,
                "cost_mean": float(np.mean(finished["cost"])) if episodes else math.nan,
                "failure_rate": float(np.mean(finished["failure"])) if episodes else 0.0,
                "cumulative_failures": self.cumulative_failures, "interventions": state.interventions,
                "intervention_rate": state.interventions / (self.steps_per_env * n),
                "buffer_size": len(self.shield.buffer) if self.shield is not None else 0,
                "steps_per_s": self.steps_per_env * n / elapsed,
                "lagrange_multiplier": self.lagrange.multiplier if self.lagrange is not None else 0.0,
                "kl": update_stats.get("kl", 0.0), "vf_loss": update_stats.get("vf_loss", state.fear_stats.get("q_loss", 0.0)),
                "released": state.released, **self.danger.epoch_counts(), "plan_steps": state.plan_steps,
                **self._plan_counts(abandoned_before), **self.causes.epoch_counts()}

    def _plan_counts(self, before: dict) -> dict:
        """Plans that ended this epoch (issue 13), and how many of them by leaving danger."""
        after = getattr(self.shield, "plan_abandoned", None) or {}
        delta = {cause: after[cause] - before.get(cause, 0) for cause in after}
        return {"plans_ended": sum(delta.values()), "plans_left_danger": delta.get("danger_ended", 0)}

    def _update(self, mean_episode_cost: float, mean_length: float) -> dict:
        # The epoch's last step is truncated or terminated in every copy, so no value follows it.
        zeros = np.zeros(self.run.train.n_envs)
        batch = self.rollout.finish(zeros, zeros)
        try:
            return update_backbone(self.spec.backbone, self.ac, self.optimizers, self.lagrange, batch,
                                   self.run.algo_config, self.generator, mean_episode_cost, mean_length)
        except UpdateDiverged as error:  # train() then writes nothing more: the checkpoint on disk is the last sound one
            raise UpdateDiverged(f"{self.task} {self.run.algo} seed {self.seed}, epoch {self.epoch + 1}: {error}; "
                                 f"the last checkpoint is epoch {self.epoch}'s") from None

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {"epoch": self.epoch, "env_steps": self.env_steps, "cumulative_failures": self.cumulative_failures,
                 "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                 "acting_rng": self.acting_rng.bit_generator.state,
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

    def load(self, path: Path | None = None, max_bytes: int = DEFAULT_MAX_LOCAL_BYTES) -> None:
        """Resume from ``path`` (default out/checkpoint.pt) and, for buffer variants, out/shield_buffer.npz.
        The file is the user's (``read_local_checkpoint``: a regular file of at most ``max_bytes`` bytes, loaded
        weights_only); CheckpointRefused (a ValueError) names a bad one."""
        file = read_local_checkpoint(Path(path) if path is not None else self.out / CHECKPOINT, max_bytes)
        self.restore(file.state(), file.path)

    def restore(self, state: dict, path: Path) -> None:
        """Resume from the checkpoint dict ``state`` read from ``path`` (named in errors); ValueError if it is
        another run's, CheckpointRefused('not_a_checkpoint') if an entry is missing or malformed."""
        try:
            self._restore(state, path)
        except (KeyError, TypeError, AttributeError, RuntimeError) as error:
            raise CheckpointRefused("not_a_checkpoint", path, f"missing or malformed entry ({type(error).__name__}: "
                                    f"{str(error).splitlines()[0] if str(error) else ''})") from None

    def _restore(self, state: dict, path: Path) -> None:
        if (state["task"], state["algo"], state["seed"]) != (self.task, self.run.algo, self.seed):
            raise ValueError(f"{shown(path)}: checkpoint is for task {shown(state['task'], 40)}, algo "
                             f"{shown(state['algo'], 40)}, seed {shown(state['seed'], 40)}; "
                             f"asked for {self.task}, {self.run.algo}, {self.seed}")
        changed = config_change(state.get("config"), self.run.sections())
        if changed:
            raise ValueError(f"{shown(path)}: checkpoint was trained with {changed}; resume with its config "
                             "or choose another --out")
        self.epoch, self.env_steps = state["epoch"], state["env_steps"]
        self.cumulative_failures = state["cumulative_failures"]
        self.generator.set_state(state["generator"])
        if "acting_rng" in state:  # checkpoints from before NumPy acting resume with a fresh acting stream
            self.acting_rng.bit_generator.state = state["acting_rng"]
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
        self.vec.close()


def learner_view(rewards: np.ndarray, costs: np.ndarray, terminated: np.ndarray, replaced: np.ndarray, train_cfg,
                 danger_threshold: float, charged) -> tuple[np.ndarray, np.ndarray]:
    """(rewards, ends) the learner stores for steps (arrays of one shape; costs are c_{t+1}), the task's own
    rewards being ``rewards``. Beyond the paper, all off by default: with ``replaced_as_failure`` a replaced
    step ends, with the reward ``charged(i)`` (its failure reward; None keeps the step's own); then
    ``intervention_penalty`` at each replaced step and ``danger_penalty`` at each step into danger are
    subtracted. Shared by the trainer and the learner of recorded episodes."""
    ends = terminated
    if train_cfg.replaced_as_failure and replaced.any():  # the prevented failure, as the learner sees it
        rewards, ends = rewards.copy(), terminated | replaced
        for i in np.flatnonzero(replaced):
            charge = charged(int(i))
            if charge is not None:
                rewards[i] = charge
    return (rewards - train_cfg.intervention_penalty * replaced
            - train_cfg.danger_penalty * (costs >= danger_threshold)), ends


def update_backbone(backbone: str, ac, optimizers, lagrange, batch, algo_config, generator,
                    mean_episode_cost: float, mean_length: float) -> dict:
    """One policy update on a finished RolloutBatch (CPO's own step, or PPO/TRPO with the
    Lagrangian penalty when ``lagrange`` is set; PPO fits V_c only then). Returns the update's stats.
    UpdateDiverged when it leaves a weight non-finite: the caller then writes no checkpoint or metrics row."""
    module = BACKBONES[backbone]
    if backbone == "cpo":
        stats = module.update(ac, optimizers, batch, algo_config, generator, mean_episode_cost, mean_length)
    else:
        advantages = batch.advantages
        if lagrange is not None:
            lagrange.update(mean_episode_cost)
            advantages = lagrange.penalised(batch.advantages, batch.cost_advantages)
        if backbone == "ppo":  # V_c is only read by the Lagrangian penalty
            stats = module.update(ac, optimizers, batch, algo_config, generator, advantages, cost_critic=lagrange is not None)
        else:
            stats = module.update(ac, optimizers, batch, algo_config, generator, advantages)
    broken = [name for name, weight in ac.named_parameters() if not torch.isfinite(weight).all()]
    if broken:
        raise UpdateDiverged(f"the {backbone} update left non-finite weights ({', '.join(broken[:3])}"
                             f"{', ...' if len(broken) > 3 else ''}; its KL: {stats.get('kl', math.nan):.3g}); "
                             "no checkpoint of it was written")
    return stats


class UpdateDiverged(ValueError):
    """A policy update produced NaN or Inf weights (fail closed: nothing of that epoch is saved)."""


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
