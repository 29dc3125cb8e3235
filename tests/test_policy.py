"""PolicyRunner (pure) and the policy node driving a live sim through the shield."""
import time

import numpy as np
import pytest
import torch

from safeplan_learner.commands.train import train
from safeplan_learner.recorded.policy_runner import PolicyRunner


def test_runner_loads_a_trained_checkpoint_and_acts_like_it(tmp_path):
    train("goal_nav", "ppo", 200, 0, tmp_path / "run", overrides={"train.steps_per_epoch": 200, "train.n_envs": 2}, quiet=True)
    runner = PolicyRunner("goal_nav")
    runner.load(tmp_path / "run" / "checkpoint.pt")
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["ac"]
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


@pytest.mark.parametrize("task", ["goal_nav", "fetch_push"])
def test_a_batched_forward_pass_matches_the_torch_networks_and_one_at_a_time_acting(task):
    runner = PolicyRunner(task, seed=7)
    obs = np.random.default_rng(1).normal(size=(16, runner.obs_dim))
    actions, logp, v, vc = runner.act_batch(obs)
    assert actions.shape == (16, runner.action_dim) and logp.shape == v.shape == vc.shape == (16,)
    t_logp, t_v, t_vc = runner.ac.evaluate(obs, actions[:, 0] if runner.discrete else actions)
    assert np.allclose(logp, t_logp, atol=1e-4) and np.allclose(v, t_v, atol=1e-5) and np.allclose(vc, t_vc, atol=1e-5)
    one = PolicyRunner(task, seed=7)
    one.ac.load_state_dict(runner.ac.state_dict())
    one.fast = type(runner.fast)(one.ac)
    batched = PolicyRunner(task, seed=7)
    batched.ac.load_state_dict(runner.ac.state_dict())
    batched.fast = type(runner.fast)(batched.ac)
    for o in obs[:5]:  # K = 1: the same random draws, so the same actions as act()
        assert np.array_equal(batched.act_batch(o[None])[0][0], one.act(o)[0])
    for bad, message in ((np.zeros((2, 3)), r"obs must have shape \(K, "), (np.full((1, runner.obs_dim), np.nan), "NaN")):
        with pytest.raises(ValueError, match=message):
            runner.act_batch(bad)


def test_the_policy_node_answers_a_step_batch_with_one_batch_of_each(monkeypatch):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from safeplan_learner.nodes.policy_node import PolicyNode
    from safeplan_shield.messaging.messages import StepRecord, step_batch_message
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = PolicyNode(context=context, parameter_overrides=[Parameter("task", value="goal_nav")])
        calls = []
        act_batch = node.runner.act_batch
        monkeypatch.setattr(node.runner, "act_batch", lambda obs: calls.append(len(obs)) or act_batch(obs))
        monkeypatch.setattr(node.runner, "act", lambda obs: pytest.fail("acted one copy at a time"))
        records = [StepRecord(10 + k, 3, 0.0, 0.2, k == 2, False, np.zeros(66), np.full(35, 0.1 * k), k) for k in range(4)]
        actions, infos = node.answer(step_batch_message(records))
        assert calls == [4]  # one forward pass for the 4 copies
        assert [(a.copy, a.episode, a.step) for a in actions] == [(k, 10 + k, 3) for k in range(4)]  # the final copy too
        assert [(i.copy, i.episode, i.step, i.version) for i in infos] == [(k, 10 + k, 3, 0) for k in range(4)]
        assert all(a.action.shape == (1,) and 0 <= a.action[0] < 5 for a in actions)
        swapped = step_batch_message([records[1], records[0]])
        short = step_batch_message(records)
        short.steps[3].observation = [0.0] * 34
        for bad in (swapped, short, step_batch_message([])):
            with pytest.raises(ValueError):
                node.answer(bad)
        node._on_step(swapped)
        assert node.malformed == 1 and calls == [4]  # refused, never answered
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_runner_refuses_bad_checkpoints_and_keeps_its_weights(tmp_path):
    runner = PolicyRunner("goal_nav")
    before = {k: v.clone() for k, v in runner.ac.state_dict().items()}
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    with pytest.raises(ValueError, match=r"\(not_a_checkpoint\): .*bad.pt: not a torch checkpoint"):
        runner.load(bad)
    assert all(torch.equal(v, before[k]) for k, v in runner.ac.state_dict().items())


def test_sim_shield_and_policy_nodes_run_a_closed_loop(tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from safeplan_learner.nodes.policy_node import PolicyNode
    from safeplan_shield.nodes.shield_node import ShieldNode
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
        assert sim.defaults_applied == 0 and sim.dropped == {"malformed": 0, "stale": 0, "duplicate": 0}
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
