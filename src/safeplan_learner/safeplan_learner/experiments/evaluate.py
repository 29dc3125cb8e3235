"""Test-time evaluation of a trained policy as deployed: with its shield when it has one (no rclpy).

The shield is frozen at evaluation (D as saved with the checkpoint; Algorithm 1 lines
8-10 on every dangerous step, no new recoveries stored), the policy samples from its
distribution with a fixed generator, intrinsic fear acts greedily. Episode i is reset
with seed ``EVAL_SEED_BASE + i``, so every policy meets the same worlds.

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
import torch

from ..algos.registry import resolve
from ..learning.checkpoint_trust import CheckpointRefused, read_local_checkpoint
from ..learning.failure_causes import FailureCauses, total_failures
from ..learning.trainer import Trainer

EVAL_SEED_BASE = 1_000_000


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


def evaluate(checkpoint, episodes: int, shield: bool = True, seed: int = 0) -> dict:
    """Run ``episodes`` test episodes; returns return/cost means, failure rate and shield counts."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    trainer = load_trained(checkpoint)
    env = trainer.envs[0]
    generator = torch.Generator().manual_seed(seed)
    use_shield = shield and trainer.shield is not None
    returns, costs, failures, lengths = [], [], [], []
    interventions = plan_steps = steps = danger_steps = 0
    planning = use_shield and trainer.shield.config.plan_horizon > 1
    threshold = trainer.shield.config.danger_threshold if trainer.shield is not None else env.config.danger_threshold
    causes = FailureCauses(1, threshold)
    try:
        for i in range(episodes):
            obs, info = env.reset(seed=EVAL_SEED_BASE + i)
            cost, feature = info["cost"], info["feature"]
            total_return = total_cost = 0.0
            failed, length = False, 0
            while True:
                if trainer.ac is not None:
                    action = trainer.ac.act(obs[None, :], generator)[0]
                else:
                    action = trainer.agent.act(obs[None, :], explore=False)[0]
                reason, step_cost = None, cost
                danger_steps += cost >= threshold
                if use_shield and cost >= trainer.shield.config.danger_threshold:
                    decision = trainer.shield.decide(action, feature, cost)
                    interventions += decision.intervened
                    plan_steps += decision.plan_id >= 0
                    action, reason = decision.action, decision.reason
                elif planning:
                    trainer.shield.end_stream(0)  # out of danger: a running plan stops (record would do it)
                obs, reward, terminated, truncated, info = env.step(int(action) if trainer.discrete else np.asarray(action))
                causes.step([step_cost], [reason], [bool(info["failure"])], [terminated or truncated])
                cost, feature = info["cost"], info["feature"]
                total_return += reward
                total_cost += cost
                length += 1
                failed = failed or bool(info["failure"])
                if terminated or truncated:
                    if planning:
                        trainer.shield.end_stream(0)
                    break
            returns.append(total_return)
            costs.append(total_cost)
            failures.append(failed)
            lengths.append(length)
            steps += length
    finally:
        trainer.close()
    counts = causes.epoch_counts()
    return {"task": trainer.task, "algo": trainer.run.algo, "episodes": episodes, "shield": use_shield,
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "cost_mean": float(np.mean(costs)), "failure_rate": float(np.mean(failures)),
            "length_mean": float(np.mean(lengths)), "interventions": int(interventions),
            "intervention_rate": interventions / max(steps, 1),
            "danger_steps": int(danger_steps), "failures": total_failures(counts), **counts,
            **({"plan_horizon": trainer.shield.config.plan_horizon, "plan_steps": int(plan_steps)} if planning else {})}
