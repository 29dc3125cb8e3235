"""The recorder core: one file per episode from per-copy typed messages, grace period, gaps, old files."""
import numpy as np
import pytest

from episode_helpers import record_episodes
from safeplan_shield.messages import ActionRecord
from safeplan_sim.mcap_io import ActionData, InterventionData, StepData, read_episode
from safeplan_sim.recorder import EpisodeRecorder
from safeplan_sim.replay import episode_decisions, episode_steps, read_recording


def step(episode, index, final=False, copy=0):
    return StepData(copy, episode, index, 0.5, 0.1, final, False, np.array([0.0, 1.0]), np.array([2.0]))


def test_one_file_per_episode_closed_a_grace_period_after_its_final_step(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": "goal_nav"}, grace_ns=5)
    recorder.add_record("/step", step(0, 0), 10)
    recorder.add_record("/step", step(1, 0, copy=1), 11)  # another copy's episode, interleaved
    recorder.add_record("/executed_action", ActionData(0, 0, 0, np.array([2.0])), 12)
    recorder.add_record("/step", step(0, 1, final=True), 13)
    recorder.add_record("/intervention", InterventionData(0, 0, 0, 2, 1, 3, np.array([1.0]), np.array([2.0])), 14)
    assert recorder.close_ended(17) == [] and recorder.dropped == 0  # still within the grace period
    assert [p.name for p in recorder.close_ended(18)] == ["episode_000000.mcap"]
    recorder.add_record("/intervention", InterventionData(0, 0, 1, 0, -1, 0, np.array([1.0]), np.array([1.0])), 19)
    assert recorder.dropped == 1  # after the close: dropped and counted
    assert not recorder.add_record("/executed_action", ActionData(0, 1, 1, np.array([2.0])), 20)  # copy 0's file
    assert recorder.dropped == 2 and recorder.gaps == 0
    assert [p.name for p in recorder.close_all()] == ["episode_000000.mcap", "episode_000001.mcap"]
    metadata, messages = read_episode(tmp_path / "episode_000000.mcap")
    messages = list(messages)
    assert [m.topic for m in messages] == ["/step", "/executed_action", "/step", "/intervention"]
    assert metadata["custom_data"] == {"task": "goal_nav", "episode": "0", "copy": "0"} and metadata["message_count"] == 4
    assert read_episode(tmp_path / "episode_000001.mcap")[0]["custom_data"]["copy"] == "1"


def test_a_missing_step_is_counted_on_arrival(tmp_path):
    """The K=16 loss (records 152-158 gone) was only seen when the learner read the files; now it shows live."""
    recorder = EpisodeRecorder(tmp_path, grace_ns=0)
    for t in (0, 1, 2, 6, 7):
        recorder.add_record("/step", step(4, t, copy=4), t)
    assert recorder.gaps == 1 and recorder.last_gap == "episode 4 (copy 4): step 6 after step 2"
    recorder.close_all()


def test_a_burst_of_episode_ends_is_closed_a_few_files_per_call(tmp_path):
    recorder = EpisodeRecorder(tmp_path, grace_ns=0, close_budget=4)
    for k in range(16):
        recorder.add_record("/step", step(k, 0, final=True, copy=k), 1)
    assert len(recorder.close_ended(2)) == 4 and len(recorder.close_ended(3)) == 8
    assert len(recorder.close_all()) == 16


def test_existing_files_are_never_overwritten(tmp_path):
    (tmp_path / "episode_000000.mcap").write_bytes(b"keep me")
    with pytest.raises(ValueError, match="already exists"):
        EpisodeRecorder(tmp_path).add_record("/step", step(0, 0), 1)
    assert (tmp_path / "episode_000000.mcap").read_bytes() == b"keep me"


def test_round_trip_recorder_file_replay_reader_with_exact_values(tmp_path):
    """Batches split by copy (K = 3), serialised by rclpy, stored, read back by the replay reader: exact values."""
    from safeplan_sim.lockstep import LockstepSim
    expected = {}
    sim = LockstepSim("goal_nav", 3, 5, {"max_episode_steps": 6})
    batch, seen = sim.reset(), []
    while len(seen) < 7 * 3:
        seen += batch
        batch = sim.apply([ActionRecord(r.episode, r.step, np.array([1.0]), r.copy) for r in batch])
    sim.close()
    for r in seen:
        expected.setdefault(r.episode, {})[r.step] = r
    paths = record_episodes(tmp_path, seed=5, episodes=3, max_episode_steps=6, copies=3, policy=lambda t: 1.0)
    assert [p.name for p in paths] == ["episode_000000.mcap", "episode_000001.mcap", "episode_000002.mcap"]
    for k, path in enumerate(paths):
        recording = read_recording(path)
        steps, executed = episode_steps(recording, 66)
        assert sorted(steps) == list(range(7)) and all(s.copy == k and s.episode == k for s in steps.values())
        for t, s in steps.items():
            want = expected[k][t]
            assert (s.reward, s.cost, s.terminated, s.truncated) == (want.reward, want.cost, want.terminated, want.truncated)
            assert np.array_equal(s.obs, want.obs) and np.array_equal(s.feature, want.feature)
        assert all(np.array_equal(a, [1.0]) for a in executed.values()) and sorted(executed) == list(range(6))
        assert episode_decisions(recording)[3].reason == "replaced"
