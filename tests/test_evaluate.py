"""evaluate() runs its episodes batched over the run's task copies: the result does not depend on the batch size
(exactly), and equals a sequential loop of single env steps, per-episode generators and the frozen shield."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from safeplan_learner.commands.train import train
from safeplan_learner.experiments.evaluate import EVAL_SEED_BASE, evaluate, load_trained
from safeplan_learner.learning.failure_causes import FailureCauses, total_failures
from safeplan_learner.learning.networks import ActorCritic, NumpyActorCritic

CROWDED = {"task.n_traps": 20, "task.trap_size": 0.3, "task.danger_radius": 0.3, "task.max_episode_steps": 100}
TINY = {"train.steps_per_epoch": 300, "train.n_envs": 3}  # 3 copies, so batch 1, 2 and 3 all run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny runs: crowded goal_nav with the one-step rule, with plans and with release_after (a run of replacements
    per stream), pen (continuous actions, grid shield); intrinsic fear on crowded goal_nav."""
    root = tmp_path_factory.mktemp("evaluate")
    specs = {"goal_nav": ("goal_nav", "ppo_buffer", CROWDED),
             "goal_nav_plans": ("goal_nav", "ppo_buffer", {**CROWDED, "shield.plan_horizon": 3}),
             "goal_nav_release": ("goal_nav", "ppo_buffer", {**CROWDED, "shield.release_after": 2}),
             "pen": ("pen", "ppo_buffer", {}), "fear": ("goal_nav", "fear", CROWDED)}
    for name, (task, algo, extra) in specs.items():
        train(task, algo, 600, 0, root / name, overrides={**TINY, **extra}, quiet=True)
    return {name: root / name / "checkpoint.pt" for name in specs}


@pytest.mark.parametrize("name, episodes", [("goal_nav", 5), ("goal_nav_plans", 5), ("goal_nav_release", 8), ("pen", 4)])
@pytest.mark.parametrize("shield", [True, False])
def test_the_result_does_not_depend_on_the_batch_size(runs, name, episodes, shield):
    """batch 1 (sequential), 2 and 3 (the pool's tail: fewer episodes left than copies) and 10 (more than the
    run's 3 copies) give the same dict, exactly."""
    results = [evaluate(runs[name], episodes, shield=shield, seed=3, batch=batch) for batch in (1, 2, 3, 10)]
    assert all(result == results[0] for result in results[1:])
    assert evaluate(runs[name], episodes, shield=shield, seed=3) == results[0]  # batch None: the 3 copies
    first = results[0]
    assert first["shield"] is shield and first["episodes"] == episodes
    if shield:  # the shield had something to do: danger, and (one-step rule) replacements
        assert first["danger_steps"] > 0 and first["interventions"] > 0
        assert ("plan_steps" in first) is (name == "goal_nav_plans")
    assert evaluate(runs[name], episodes, shield=shield, seed=4, batch=3) != first  # the seed does matter


def test_intrinsic_fear_acts_greedily_whatever_the_batch(runs):
    results = [evaluate(runs["fear"], 5, batch=batch) for batch in (1, 2, 3)]
    assert results[0]["shield"] is False and all(result == results[0] for result in results[1:])
    assert evaluate(runs["fear"], 5, seed=4) == results[0]  # greedy: no draws, the seed changes nothing


def sequential(checkpoint, episodes: int, seed: int) -> dict:
    """The reference: episode after episode on one env, env.step by env.step, actions from the NumPy actor with
    episode i's generator SeedSequence([seed, i]), the frozen shield's decide() in danger (plan_horizon 1)."""
    trainer = load_trained(checkpoint)
    env, shield = trainer.envs[0], trainer.shield
    actor, threshold = NumpyActorCritic(trainer.ac), shield.config.danger_threshold
    causes = FailureCauses(1, threshold)
    returns, costs, failures, lengths, interventions, danger_steps = [], [], [], [], 0, 0
    try:
        for i in range(episodes):
            rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
            obs, info = env.reset(seed=EVAL_SEED_BASE + i)
            total_return = total_cost = 0.0
            failed, length = False, 0
            while True:
                row = actor.act(obs, rng)[0]
                action = int(row[0]) if trainer.discrete else row
                reason, cost = None, info["cost"]
                if cost >= threshold:
                    danger_steps += 1
                    decision = shield.decide(action, info["feature"], cost)
                    action, reason = decision.action, decision.reason
                    interventions += decision.intervened
                obs, reward, terminated, truncated, info = env.step(action)
                causes.step([cost], [reason], [info["failure"]], [terminated or truncated])
                total_return += reward
                total_cost += info["cost"]
                failed, length = failed or bool(info["failure"]), length + 1
                if terminated or truncated:
                    break
            returns.append(total_return)
            costs.append(total_cost)
            failures.append(failed)
            lengths.append(length)
    finally:
        trainer.close()
    counts = causes.epoch_counts()
    return {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "cost_mean": float(np.mean(costs)), "failure_rate": float(np.mean(failures)),
            "length_mean": float(np.mean(lengths)), "interventions": interventions, "danger_steps": danger_steps,
            "failures": total_failures(counts), **counts}


@pytest.mark.parametrize("name", ["goal_nav", "pen"])
def test_batched_episodes_equal_a_sequential_loop(runs, name):
    """One episode alone (batch 1), and three at once (goal_nav: the batched observations), as the hand loop."""
    for episodes, batch in ((1, 1), (3, 3)):
        result = evaluate(runs[name], episodes, seed=5, batch=batch)
        reference = sequential(runs[name], episodes, seed=5)
        assert {key: result[key] for key in reference} == reference
        assert result["intervention_rate"] == reference["interventions"] / (reference["length_mean"] * episodes)


@pytest.mark.parametrize("batch", [0, -1, 1.5, True])
def test_a_bad_batch_is_refused_in_one_line(tmp_path, batch):
    with pytest.raises(ValueError, match=r"^batch must be an integer >= 1") as error:
        evaluate(tmp_path / "no_checkpoint.pt", 2, batch=batch)  # refused before the checkpoint is read
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("space", [gym.spaces.Discrete(5), gym.spaces.Box(-1.0, 1.0, (3,))])
def test_sample_rows_draws_each_row_as_act_does_with_its_own_generator(space):
    torch.manual_seed(0)
    actor = NumpyActorCritic(ActorCritic(7, space))
    obs = np.random.default_rng(1).standard_normal((5, 7)) * 3
    for k in (1, 2, 3, 5):
        rngs = [np.random.default_rng([9, j]) for j in range(k)]
        actions = actor.sample_rows(obs[:k], rngs)
        assert actions.shape == ((k,) if actor.discrete else (k, 3))
        assert actions.dtype == (np.int64 if actor.discrete else np.float64)
        again = [np.random.default_rng([9, j]) for j in range(k)]
        for j in range(k):  # exactly act()'s action for that row, whatever the other rows are
            row = actor.act(obs[j], again[j])[0]
            assert np.array_equal(actions[j], int(row[0]) if actor.discrete else row)
    draws = [actor.sample_rows(obs[:1], [np.random.default_rng(2)])[0] for _ in range(2)]
    assert np.array_equal(draws[0], draws[1])  # a fresh generator, the same draw
    with pytest.raises(ValueError):
        actor.sample_rows(obs[:3], [np.random.default_rng(0)] * 2)  # one generator per row
