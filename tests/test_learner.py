"""Learning from recorded episode files: parsing, epochs, the update and its checkpoints."""
import numpy as np
import pytest
import torch

from episode_helpers import record_episodes
from safeplan_learner.algos.registry import resolve
from safeplan_learner.recorded.episodes import finished_episode_files, load_episode
from safeplan_learner.recorded.policy_runner import PolicyRunner
from safeplan_learner.recorded.rollout_learner import RolloutLearner, take_epoch
from safeplan_sim.mcap_io import EPISODE_TOPICS, EpisodeWriter, StepRecord, decode_step
from safeplan_sim.replay import read_recording


def test_an_episode_file_becomes_aligned_training_arrays(tmp_path):
    [path] = record_episodes(tmp_path, max_episode_steps=12, skip_action_at=(5,))
    episode = load_episode(path, 66, np.zeros(1))
    assert episode.length == 12 and episode.truncated and not episode.terminated and not episode.failure
    expected = [t % 5 for t in range(12)]
    expected[5] = 0  # no executed action recorded: the sim's safe default (stop) ran
    assert episode.actions[:, 0].tolist() == expected and episode.defaults == 1
    assert episode.interventions == 2  # steps 3 and 10
    assert episode.versions.tolist() == [0] * 12
    steps = [m for m in read_recording(path).messages if m.topic.endswith("step")]
    assert len(steps) == 13  # s_0 .. s_12: rewards and costs come from the record after each action
    records = [decode_step(m.cdr) for m in steps]
    assert episode.rewards.tolist() == [r.reward for r in records[1:]]
    assert episode.costs.tolist() == [r.cost for r in records[1:]]
    assert np.array_equal(episode.obs[3], records[3].obs) and np.array_equal(episode.final_obs, records[12].obs)


def _step(t, final=False, episode=0):
    return StepRecord(episode, t, 0.0, 0.0, final, False, np.zeros(64), np.zeros(1), 0)


def test_incomplete_or_gapped_episode_files_are_refused_by_name(tmp_path):
    topics = EPISODE_TOPICS
    with EpisodeWriter(tmp_path / "episode_000000.mcap", topics) as writer:
        for t in (0, 1, 3):
            writer.write("/step", _step(t, final=t == 3), t)
    with EpisodeWriter(tmp_path / "episode_000001.mcap", topics) as writer:
        writer.write("/step", _step(0, episode=1), 0)
    with EpisodeWriter(tmp_path / "episode_000002.mcap", topics) as writer:
        writer.write("/step", _step(0), 0)
        writer.write("/step", _step(1, episode=5, final=True), 1)
    with pytest.raises(ValueError, match=r"episode_000000.mcap: step records are not contiguous.*\[2\]"):
        load_episode(tmp_path / "episode_000000.mcap", 64, np.zeros(1))
    with pytest.raises(ValueError, match="episode_000001.mcap: the episode has no final step"):
        load_episode(tmp_path / "episode_000001.mcap", 64, np.zeros(1))
    with pytest.raises(ValueError, match="episode_000002.mcap: /step step 1 is for episode 5"):
        load_episode(tmp_path / "episode_000002.mcap", 64, np.zeros(1))
    with pytest.raises(ValueError, match="feature / observation have 64 / 1 values, expected 66"):
        load_episode(tmp_path / "episode_000000.mcap", 66, np.zeros(1))


def test_the_learner_skips_an_old_layout_file_with_one_warning_naming_it(tmp_path):
    from test_mcap_io import write_old_layout
    folder = tmp_path / "episodes"
    [good] = record_episodes(folder, max_episode_steps=10)
    old = write_old_layout(folder / "episode_000099.mcap")
    learner = RolloutLearner("goal_nav", resolve("ppo_buffer", {"train.n_envs": 1}), 0, tmp_path / "learner")
    warnings = []
    episodes, skipped = learner.load_files(finished_episode_files([folder]), warnings.append)
    assert [e.path for e in episodes] == [good] and skipped == [old]
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert warnings[0].startswith(f"skipped episode file: {old}: recorded in the old std_msgs/Float64MultiArray layout")


def test_take_epoch_takes_the_oldest_whole_episodes_reaching_the_budget():
    class E:
        def __init__(self, n):
            self.length = n
    pending = [E(3), E(4), E(5)]
    assert take_epoch(pending, 13) is None and len(pending) == 3
    epoch = take_epoch(pending, 6)
    assert [e.length for e in epoch] == [3, 4] and [e.length for e in pending] == [5]


def test_an_update_from_files_changes_the_policy_and_writes_a_loadable_checkpoint(tmp_path):
    paths = record_episodes(tmp_path / "episodes", episodes=2, max_episode_steps=60)
    run = resolve("ppo_lag_buffer", {"train.steps_per_epoch": 100, "train.n_envs": 1})
    learner = RolloutLearner("goal_nav", run, 0, tmp_path / "learner")
    initial = learner.save()
    before = [p.detach().clone() for p in learner.ac.parameters()]
    episodes = [load_episode(p, learner.feature_dim, learner.default_action) for p in paths]
    row = learner.update(episodes)
    assert row["epoch"] == 1 and row["env_steps"] == 120 and row["episodes"] == 2 and row["interventions"] == 18
    assert row["off_policy_steps"] == 0  # every step was proposed by version 0, the weights before this update
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.ac.parameters()))
    latest = learner.save()
    assert latest.name == "epoch_0001.pt" and initial.name == "epoch_0000.pt" and (tmp_path / "learner/checkpoint.pt").is_file()
    runner = PolicyRunner("goal_nav")
    runner.load(latest)
    assert runner.version == 1
    assert all(torch.equal(a, b) for a, b in zip(runner.ac.parameters(), learner.ac.parameters()))


def test_a_recorded_episode_keeps_the_proposal_and_the_replaced_steps(tmp_path):
    [path] = record_episodes(tmp_path, max_episode_steps=12, replacement=4)
    episode = load_episode(path, 66, np.zeros(1))
    assert episode.proposed[:, 0].tolist() == [t % 5 for t in range(12)]  # the policy's, from proposed_action
    assert episode.actions[:, 0].tolist() == [4 if t in (3, 10) else t % 5 for t in range(12)]  # what ran
    assert np.flatnonzero(episode.replaced).tolist() == [3, 10] and episode.interventions == 2


def _captured_batch(monkeypatch, learner, episodes):
    from safeplan_learner.recorded import rollout_learner
    seen = []
    monkeypatch.setattr(rollout_learner, "update_backbone", lambda *args: seen.append(args[4]) or {})
    learner.update(episodes)
    return seen[0]


@pytest.mark.parametrize("algo", ["ppo_buffer", "ppo_buffer_plus"])
def test_the_graph_learner_trains_on_what_its_algo_names(tmp_path, monkeypatch, algo):
    """ppo_buffer learns the executed actions; ppo_buffer_plus the proposals, each replaced one a terminated step."""
    [path] = record_episodes(tmp_path / "episodes", max_episode_steps=12, replacement=4)
    learner = RolloutLearner("goal_nav", resolve(algo, {"train.n_envs": 1}), 0, tmp_path / "learner")
    episode = load_episode(path, learner.feature_dim, learner.default_action)
    batch = _captured_batch(monkeypatch, learner, [episode])
    learned = episode.proposed if algo == "ppo_buffer_plus" else episode.actions
    assert batch.actions.tolist() == learned[:, 0].tolist()
    returns, rewards = batch.returns.numpy(), episode.rewards.astype(np.float32)
    cut = [3, 10] if algo == "ppo_buffer_plus" else []  # no bootstrap past a virtual failure: G_t = r_t
    assert all(returns[t] == pytest.approx(rewards[t], abs=1e-5) for t in cut)
    assert all(abs(returns[t] - rewards[t]) > 1e-3 for t in (2, 9) + (() if cut else (3, 10)))


def _hand_built_pen_episode(rewards, costs, replaced):
    from safeplan_learner.recorded.episodes import EpisodeRollout
    n = len(rewards)
    return EpisodeRollout("hand", 0, np.zeros((n, 68)), np.zeros((n, 20)), np.array(rewards, float), np.array(costs, float),
                          np.zeros(68), False, True, False, int(sum(replaced)), 0, np.zeros(n, int), np.zeros((n, 20)),
                          np.array(replaced, bool))


def test_virtual_failures_charge_the_failure_reward_at_the_replaced_step_number():
    """Pen: reward_floor -8, 100 steps; a failure at step number n earns -8 x (1 + 100 - n), as Trainer._store charges."""
    first = _hand_built_pen_episode([-1.0, -2.0, -3.0], [0.0, 0.7, 0.0], [False, True, False])
    second = _hand_built_pen_episode([-4.0, -5.0], [0.9, 0.0], [True, False])
    for algo, overrides, rewards, cuts in (
            ("ppo_buffer", {}, [-1, -2, -3, -4, -5], []),
            ("ppo_buffer_plus", {}, [-1, -8 * 99, -3, -8 * 100, -5], [1, 3]),
            ("ppo_buffer", {"train.danger_penalty": 0.5, "train.intervention_penalty": 0.25},
             [-1, -2.75, -3, -4.75, -5], [])):
        learner = RolloutLearner("pen", resolve(algo, {"train.n_envs": 1, **overrides}), 0, "unused")
        seen, costs, terminated = learner.learner_rewards([first, second], np.zeros(5, bool))
        assert seen.tolist() == rewards and costs.tolist() == [0.0, 0.7, 0.0, 0.9, 0.0], algo
        assert np.flatnonzero(terminated).tolist() == cuts, algo


def test_the_learner_runs_only_the_ppo_family():
    with pytest.raises(ValueError, match="learner node runs ppo, ppo_lag, ppo_buffer, ppo_lag_buffer, ppo_buffer_plus;"):
        RolloutLearner("goal_nav", resolve("trpo"), 0, "unused")


def test_learner_node_rejects_bad_parameters_and_keeps_the_old_value(tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter
    from safeplan_learner.nodes.learner_node import LearnerNode
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LearnerNode(context=context, parameter_overrides=[Parameter("out", value=str(tmp_path / "learner")),
                                                                 Parameter("episode_folders", value=[str(tmp_path)])])
        for name, value, reason in (("poll_period", -1.0, "Parameter poll_period out of range Min: 0.0, Max: inf"),
                                    ("poll_period", 0.0, "poll_period must be a float > 0"), ("algo", "ppo", "read-only")):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and reason in result.reason
        assert node.get_parameter("poll_period").value == 0.2
        ranges = node.describe_parameters(["poll_period", "steps_per_epoch", "total_steps"])
        poll = ranges[0].floating_point_range[0]
        assert (poll.from_value, poll.to_value) == (0.0, float("inf"))
        assert [(d.integer_range[0].from_value, d.integer_range[0].to_value) for d in ranges[1:]] == [(1, 2**63 - 1),
                                                                                                   (0, 2**63 - 1)]
        assert (tmp_path / "learner/checkpoints/epoch_0000.pt").is_file()  # the initial weights, for the policy nodes
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
