"""PolicyRunner (pure) and the policy node driving a live sim through the shield."""
import time

import numpy as np
import pytest
import torch

from safeplan_learner.policy_runner import PolicyRunner
from safeplan_learner.training import train


def test_runner_loads_a_trained_checkpoint_and_acts_like_it(tmp_path):
    train("goal_nav", "ppo", 200, 0, tmp_path / "run", overrides={"train.steps_per_epoch": 200, "train.n_envs": 2}, quiet=True)
    runner = PolicyRunner("goal_nav")
    runner.load(tmp_path / "run" / "checkpoint.pt")
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["ac"]
    for key, value in runner.ac.state_dict().items():
        assert torch.equal(value, state[key])
    action, logp, v, vc = runner.act(np.zeros(runner.obs_dim))
    assert action.shape == (1,) and 0 <= action[0] < 5 and logp <= 0.0
    with pytest.raises(ValueError, match=r"obs must have shape \(35,\)"):
        runner.act(np.zeros(3))


@pytest.mark.parametrize("task", ["goal_nav", "fetch_push"])
def test_numpy_acting_matches_the_torch_networks(task):
    runner = PolicyRunner(task, seed=4)
    obs = np.random.default_rng(0).normal(size=(20, runner.obs_dim))
    rows = [runner.act(o) for o in obs]
    actions = np.array([r[0] for r in rows])
    logp, v, vc = runner.ac.evaluate(obs, actions[:, 0] if runner.discrete else actions)
    assert np.allclose([r[1] for r in rows], logp, atol=1e-4) and np.allclose([r[2] for r in rows], v, atol=1e-5)
    assert np.allclose([r[3] for r in rows], vc, atol=1e-5)
    if runner.discrete:
        assert len({int(a) for a in actions[:, 0]}) > 1  # it samples, not argmax
    again = PolicyRunner(task, seed=4)
    again.ac.load_state_dict(runner.ac.state_dict())
    again.fast = type(runner.fast)(again.ac)
    assert all(np.array_equal(again.act(o)[0], r[0]) for o, r in zip(obs, rows))  # same seed, same actions


def test_runner_refuses_bad_checkpoints_and_keeps_its_weights(tmp_path):
    runner = PolicyRunner("goal_nav")
    before = {k: v.clone() for k, v in runner.ac.state_dict().items()}
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.pt: not a usable on-policy checkpoint"):
        runner.load(bad)
    assert all(torch.equal(v, before[k]) for k, v in runner.ac.state_dict().items())


def test_sim_shield_and_policy_nodes_run_a_closed_loop(tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from safeplan_learner.policy_node import PolicyNode
    from safeplan_shield.shield_node import ShieldNode
    from safeplan_sim.sim_node import SimNode
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    nodes = [SimNode(context=context, parameter_overrides=[Parameter("task", value="goal_nav"),
                                                           Parameter("action_timeout", value=30.0)]),
             ShieldNode(context=context, parameter_overrides=[Parameter("feature_dim", value=66), Parameter("n_actions", value=5)]),
             PolicyNode(context=context, parameter_overrides=[Parameter("task", value="goal_nav")])]
    for node in nodes:
        executor.add_node(node)
    sim = nodes[0].sim
    try:
        deadline = time.monotonic() + 30
        while sim.current[0] is None or sim.current[0].step < 20:
            assert time.monotonic() < deadline, "the loop sim -> policy -> shield -> sim did not run"
            executor.spin_once(timeout_sec=0.02)
        assert sim.defaults_applied == 0 and sim.dropped == {"stale": 0, "malformed": 0}
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
