"""Test-time evaluation of a trained policy as deployed: with its shield when it has one (no rclpy).

The shield is frozen at evaluation (D as saved with the checkpoint; Algorithm 1 lines
8-10 on every dangerous step, no new recoveries stored), the policy samples from its
distribution (its NumPy mirror) with episode i's own generator, seeded (seed, i), intrinsic
fear acts greedily. Episode i is reset with seed ``EVAL_SEED_BASE + i``, so every policy meets
the same worlds.

The episodes run ``batch`` at a time over the trainer's task copies (a pool: a copy whose
episode ends starts the next one; at the tail only the copies still running step), one shield
stream per copy, ended with its episode. Nothing an episode sees depends on which copy runs it
or beside which others, so the result is the same for every batch size, exactly: each row gets
its own forward pass (NumpyActorCritic.sample_rows; intrinsic fear, one act call per row), and a
copy's stream is ended at every episode end, so that (``release_after``) no run of replacements
passes from one episode to the next.

The shield's config is the run's (the checkpoint's ``shield`` section, so a run trained with
``--set shield.plan_horizon=3`` is evaluated with plans, loaded with D). With plan_horizon > 1,
``plan_steps`` counts the plan-step decisions, and ``interventions`` counts the replacements plus
the plan steps that overrode the proposal (``ShieldDecision.intervened``); since nothing is
recorded at evaluation, a running plan is ended (``end_stream``, nothing stored) when danger
ends and when the episode ends. With plan_horizon 1 this is exactly the paper's evaluation.

Failure accounting (issue 22) as in training: ``failures`` counts failing steps, each with one
cause (``failures_<cause>``, ``failure_causes.FAILURE_CAUSES``; with ``shield=False`` every failure
in danger is ``unshielded``) and a warning lead time (``lead_0`` .. ``lead_3plus``,
``lead_time_sum``); ``danger_steps`` counts the steps taken from a state with c_t >= c_hat, and
``cost_mean`` is the test-time episode cost.
"""
from __future__ import annotations

import numpy as np

from safeplan_sim.vector import VectorTask

from ..algos.registry import resolve
from ..learning.checkpoint_trust import CheckpointRefused, read_local_checkpoint
from ..learning.failure_causes import FailureCauses, total_failures
from ..learning.networks import NumpyActorCritic
from ..learning.trainer import Trainer

EVAL_SEED_BASE = 1_000_000
EVALUATION_VERSION = 2  # 2: batched, per-episode NumPy generators (1: one torch generator); caches compare it


def load_trained(checkpoint) -> Trainer:
    """A Trainer restored from a ``safeplan train`` checkpoint (its task, algorithm, config and seed). The file
    is the user's: ``read_local_checkpoint``'s rules (a regular file, bounded, weights_only), read once."""
    file = read_local_checkpoint(checkpoint)
    state = file.state()
    try:
        task, algo, seed, sections = state["task"], state["algo"], state["seed"], state["config"]
        overrides = {f"{section}.{key}": value for section, values in sections.items() for key, value in values.items()}
    except (KeyError, TypeError, AttributeError) as error:
        raise CheckpointRefused("not_a_checkpoint", file.path, f"no safeplan run in it (task, algo, seed, config: "
                                f"{type(error).__name__})") from None
    trainer = Trainer(task, resolve(algo, overrides), seed, file.path.parent)
    trainer.restore(state, file.path)
    return trainer


def evaluate(checkpoint, episodes: int, shield: bool = True, seed: int = 0, batch: int | None = None) -> dict:
    """Run ``episodes`` test episodes; returns return/cost means, failure rate and shield counts. ``batch``: how
    many run at once (None: one per task copy of the run's ``train.n_envs``; never more copies than that)."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1):
        raise ValueError(f"batch must be an integer >= 1 (or None: one episode per task copy), got {batch!r}")
    trainer = load_trained(checkpoint)
    use_shield = shield and trainer.shield is not None
    planning = use_shield and trainer.shield.config.plan_horizon > 1
    try:
        n_copies = min(len(trainer.vec.envs) if batch is None else int(batch), len(trainer.vec.envs), episodes)
        per_episode, totals, counts = _run_episodes(trainer, episodes, use_shield, seed, n_copies)
    finally:
        trainer.close()
    returns, costs, failures, lengths = (per_episode[key] for key in ("return", "cost", "failure", "length"))
    interventions, steps = totals["interventions"], int(sum(lengths))
    return {"task": trainer.task, "algo": trainer.run.algo, "episodes": episodes, "shield": use_shield,
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "cost_mean": float(np.mean(costs)), "failure_rate": float(np.mean(failures)),
            "length_mean": float(np.mean(lengths)), "interventions": int(interventions),
            "intervention_rate": interventions / max(steps, 1),
            "danger_steps": int(totals["danger_steps"]), "failures": total_failures(counts), **counts,
            **({"plan_horizon": trainer.shield.config.plan_horizon, "plan_steps": int(totals["plan_steps"])}
               if planning else {})}


def _run_episodes(trainer: Trainer, episodes: int, use_shield: bool, seed: int, n: int) -> tuple[dict, dict, dict]:
    """Episodes 0..episodes-1 over the first ``n`` task copies. Returns (per-episode "return", "cost", "failure"
    and "length" lists in episode order, the "interventions", "plan_steps" and "danger_steps" totals, the
    failure counts)."""
    vec, shield = trainer.vec, trainer.shield if use_shield else None
    threshold = trainer.shield.config.danger_threshold if trainer.shield is not None else vec.config.danger_threshold
    planning = shield is not None and shield.config.plan_horizon > 1
    actor = NumpyActorCritic(trainer.ac) if trainer.ac is not None else None
    causes = FailureCauses(n, threshold)
    per_episode = {key: [None] * episodes for key in ("return", "cost", "failure", "length")}
    totals = dict.fromkeys(("interventions", "plan_steps", "danger_steps"), 0)
    obs, features = np.empty((n, vec.obs_dim)), np.empty((n, vec.feature_size))
    costs = np.full(n, -np.inf)  # c_t of each copy; -inf while it idles (safe: no danger, no lead time)
    episode, rngs = [-1] * n, [None] * n  # each copy's episode index (-1: idle) and that episode's generator
    running_return, running_cost, failed, length = np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, int)
    vectors: dict[tuple, VectorTask] = {}  # the copies still running -> a VectorTask stepping just them

    def start(k: int, i: int) -> None:
        """Copy k starts episode i, or idles when none is left."""
        if i >= episodes:
            episode[k], costs[k] = -1, -np.inf
            return
        episode[k], rngs[k] = i, np.random.default_rng(np.random.SeedSequence([seed, i]))
        obs[k], costs[k], features[k] = vec.reset(k, seed=EVAL_SEED_BASE + i)
        running_return[k] = running_cost[k] = failed[k] = length[k] = 0

    for k in range(n):
        start(k, k)
    next_episode = n
    while running := [k for k in range(n) if episode[k] >= 0]:
        rows = np.array(running)
        if actor is not None:
            proposed = actor.sample_rows(obs[rows], [rngs[k] for k in running])
        else:  # row by row: a batched torch forward's rows can differ in their last bits with the batch size
            proposed = np.concatenate([trainer.agent.act(obs[k:k + 1], explore=False) for k in running])
        executed, reasons = proposed.copy(), [None] * n
        danger = costs[rows] >= threshold
        totals["danger_steps"] += int(danger.sum())
        if shield is not None and danger.any():
            asked = rows[danger]  # the copies in danger, as the trainer's _filter asks: stream = copy
            decisions = shield.decide_batch(proposed[danger], features[asked], costs[asked], asked.tolist())
            for j, k, decision in zip(np.flatnonzero(danger).tolist(), asked.tolist(), decisions):
                executed[j], reasons[k] = decision.action, decision.reason
                totals["interventions"] += decision.intervened
                totals["plan_steps"] += decision.plan_id >= 0
        if planning:
            for k in rows[~danger].tolist():
                shield.end_stream(k)  # out of danger: a running plan stops (record would do it)
        key = tuple(running)
        if key not in vectors:
            vectors[key] = VectorTask([vec.envs[k] for k in running])
        step = vectors[key].step(executed)
        ended_rows = step.terminated | step.truncated
        step_failures, ended = np.zeros(n, bool), np.ones(n, bool)  # idle copies: no failure, their (empty) visit ends
        step_failures[rows], ended[rows] = step.failures, ended_rows
        causes.step(costs, reasons, step_failures, ended)
        running_return[rows] += step.rewards
        running_cost[rows] += step.costs
        length[rows] += 1
        failed[rows] |= step.failures
        obs[rows], costs[rows], features[rows] = step.obs, step.costs, step.features
        for k in rows[ended_rows].tolist():
            i = episode[k]
            for name, value in (("return", float(running_return[k])), ("cost", float(running_cost[k])),
                                ("failure", bool(failed[k])), ("length", int(length[k]))):
                per_episode[name][i] = value
            if shield is not None:
                shield.end_stream(k)  # the next episode on this copy starts a fresh stream (a running plan stops)
            start(k, next_episode)
            next_episode += 1
    return per_episode, totals, causes.epoch_counts()
