"""VectorTask (safeplan_sim.vector) against twin envs stepped one by one: identical results."""
import numpy as np
import pytest

import safeplan_sim
from safeplan_sim.vector import VectorStep, VectorTask, make_vector_task

K = 3
# Short episodes so copies truncate and reset mid-run; bigger traps so random walks also fail.
NAV = {"goal_nav": ({"max_episode_steps": 70, "trap_size": 0.3}, 300),
       "push_nav": ({"max_episode_steps": 70, "trap_size": 0.4}, 300),
       "survival_nav": ({"max_episode_steps": 70, "trap_size": 0.3, "n_traps": 10}, 300)}
MANIPULATION = {"fetch_push": ({"max_episode_steps": 8}, 20), "pen": ({"max_episode_steps": 8}, 20),
                "egg": ({"max_episode_steps": 8}, 20)}


def random_actions(space, rng):
    if hasattr(space, "n"):  # mostly forward, so random walks reach the traps
        return rng.choice(space.n, size=K, p=[0.05, 0.6, 0.05, 0.15, 0.15])
    return rng.uniform(-1.2, 1.2, size=(K,) + space.shape)  # some out of range: both paths clip alike


@pytest.mark.parametrize("name", [*NAV, *MANIPULATION])
def test_vector_task_matches_envs_stepped_one_by_one(name):
    overrides, steps = {**NAV, **MANIPULATION}[name]
    vector = make_vector_task(name, K, **overrides)
    twins = [safeplan_sim.make_task(name, **overrides).unwrapped for _ in range(K)]
    assert vector.batched == (name in NAV)
    for k, twin in enumerate(twins):
        obs, cost, feature = vector.reset(k, seed=100 + k)
        o, info = twin.reset(seed=100 + k)
        assert np.array_equal(obs, o) and cost == info["cost"] and np.array_equal(feature, info["feature"])
    rng = np.random.default_rng(7)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(steps):
        actions = random_actions(vector.action_space, rng)
        out = vector.step(actions)
        assert isinstance(out, VectorStep)
        assert out.obs.shape == (K, vector.obs_dim) and out.features.shape == (K, vector.feature_size)
        assert out.terminated.dtype == bool and out.truncated.dtype == bool and out.failures.dtype == bool
        for k, twin in enumerate(twins):
            o, r, term, trunc, info = twin.step(int(actions[k]) if vector.discrete else actions[k])
            assert np.array_equal(out.obs[k], o), (name, k)
            assert out.rewards[k] == r and out.costs[k] == info["cost"] and out.failures[k] == info["failure"]
            assert out.terminated[k] == term and out.truncated[k] == trunc
            assert np.array_equal(out.features[k], info["feature"])
            if term or trunc:
                ends["terminated" if term else "truncated"] += 1
                obs, cost, feature = vector.reset(k)
                o, info = twin.reset()
                assert np.array_equal(obs, o) and cost == info["cost"] and np.array_equal(feature, info["feature"])
    assert ends["truncated"] > 0
    if name in NAV:
        assert ends["terminated"] > 0, ends  # failures were exercised too
    vector.close()
    for twin in twins:
        twin.close()


def test_bad_actions_give_one_line_value_errors():
    vector = make_vector_task("goal_nav", 2)
    for k in range(2):
        vector.reset(k, seed=k)
    for bad in ([1, 2, 3], [[1], [2]], 1, [0, 5], [0, -1], [0.5, 1.0]):
        with pytest.raises(ValueError) as error:
            vector.step(bad)
        assert "\n" not in str(error.value) and "actions must be" in str(error.value)
    vector.step(np.array([1.0, 2.0]))  # integral floats are accepted, like the trainer's int(executed[k])
    with pytest.raises(ValueError, match="at least one env"):
        VectorTask([])
    env = vector.envs[0]
    with pytest.raises(ValueError, match="distinct"):
        VectorTask([env, env])
    with pytest.raises(ValueError, match="share one task class and config"):
        VectorTask([env, safeplan_sim.make_task("goal_nav", n_traps=3).unwrapped])
    vector.close()
    pen = make_vector_task("pen", 2)
    with pytest.raises(ValueError) as error:
        pen.step(np.zeros((2, pen.action_space.shape[0] + 1)))
    assert "\n" not in str(error.value) and "actions must have shape" in str(error.value)
    pen.close()
