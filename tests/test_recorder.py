import json

import pytest

from safeplan_shield.wire import StepRecord, pack_step
from safeplan_sim.mcap_io import read_episode
from safeplan_sim.recorder import EpisodeRecorder


def step(episode, index, final=False):
    return pack_step(StepRecord(episode, index, 0.5, 0.1, final, False, [0.0, 1.0], [2.0])).tolist()


def test_one_file_per_episode_closed_a_grace_period_after_its_final_step(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": "goal_nav"}, grace_ns=5)
    recorder.add_array("/step", step(0, 0), 10)
    recorder.add_array("/step", step(1, 0), 11)  # another copy's episode, interleaved
    recorder.add_array("/executed_action", [0, 0, 2.0], 12)
    recorder.add_array("/step", step(0, 1, final=True), 13)
    recorder.add_text("/intervention", json.dumps({"episode": 0, "step": 0, "reason": "replaced"}), 14)  # overtaken
    assert recorder.close_ended(17) == [] and recorder.dropped == 0  # still within the grace period
    assert [p.name for p in recorder.close_ended(18)] == ["episode_000000.mcap"]
    recorder.add_text("/intervention", json.dumps({"episode": 0, "step": 1}), 19)  # after the close: dropped
    recorder.add_array("/policy_info", [0, 1, -0.5, 0.0, 0.0, 0], 19)
    assert recorder.dropped == 2
    assert [p.name for p in recorder.close_all()] == ["episode_000000.mcap", "episode_000001.mcap"]
    metadata, messages = read_episode(tmp_path / "episode_000000.mcap")
    assert [m.topic for m in messages] == ["/step", "/executed_action", "/step", "/intervention"]
    assert metadata["custom_data"] == {"task": "goal_nav", "episode": "0"} and metadata["message_count"] == 4


def test_existing_files_are_never_overwritten(tmp_path):
    (tmp_path / "episode_000000.mcap").write_bytes(b"keep me")
    with pytest.raises(ValueError, match="already exists"):
        EpisodeRecorder(tmp_path).add_array("/step", step(0, 0), 1)
    assert (tmp_path / "episode_000000.mcap").read_bytes() == b"keep me"
