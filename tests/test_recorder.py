"""The recorder core: one file per episode from per-copy typed messages, grace period, gaps, old files,
bounds on open files and hostile ids, idle and stale files (hostile messages: test_record_trust.py)."""
import os

import numpy as np
import pytest

from episode_helpers import record_episodes
from safeplan_learner.recorded.episodes import load_episode
from safeplan_shield.messaging.messages import ActionRecord
from safeplan_sim.mcap_io import ActionData, InterventionData, StepRecord, encode, read_episode
from safeplan_sim.recorder import REFUSALS, EpisodeRecorder
from safeplan_sim.replay import episode_decisions, episode_steps, read_recording


def step(episode, index, final=False, copy=0):
    return StepRecord(episode, index, 0.5, 0.1, final, False, np.array([0.0, 1.0]), np.array([2.0]), copy)


def test_one_file_per_episode_closed_a_grace_period_after_its_final_step(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 2}, grace_ns=5)  # no task: the first records fix sizes
    recorder.add_record("/step", step(0, 0), 10)
    recorder.add_record("/step", step(1, 0, copy=1), 11)  # another copy's episode, interleaved
    recorder.add_record("/executed_action", ActionData(0, 0, 0, np.array([2.0])), 12)
    recorder.add_record("/step", step(0, 1, final=True), 13)
    recorder.add_record("/intervention", InterventionData(0, 0, 0, 2, 1, 3, np.array([1.0]), np.array([2.0])), 14)
    assert recorder.close_ended(17) == [] and recorder.dropped == 0  # still within the grace period
    assert [p.name for p in recorder.close_ended(18)] == ["episode_000000.mcap"]
    recorder.add_record("/intervention", InterventionData(0, 0, 1, 0, -1, 0, np.array([1.0]), np.array([1.0])), 19)
    assert recorder.dropped == 1  # after the close: dropped and counted
    assert not recorder.add_record("/executed_action", ActionData(0, 1, 1, np.array([2.0])), 20)  # copy 1's episode
    assert recorder.dropped == 2 and recorder.gaps == 0
    assert recorder.refused["closed"] == 1 and recorder.refused["off_scheme"] == 1
    # episode 1 never got its final step: closed at shutdown under the incomplete name
    assert [p.name for p in recorder.close_all()] == ["episode_000000.mcap", "episode_000001_incomplete.mcap"]
    metadata, messages = read_episode(tmp_path / "episode_000000.mcap")
    messages = list(messages)
    assert [m.topic for m in messages] == ["/step", "/executed_action", "/step", "/intervention"]
    assert metadata["custom_data"] == {"copies": "2", "episode": "0", "copy": "0"} and metadata["message_count"] == 4
    custom = read_episode(tmp_path / "episode_000001_incomplete.mcap")[0]["custom_data"]
    assert custom["copy"] == "1" and custom["incomplete"] == "no final step: the recorder stopped mid-episode"


def test_a_missing_step_is_counted_on_arrival(tmp_path):
    """The K=16 loss (records 152-158 gone) was only seen when the learner read the files; now it shows live.
    A step that skips ahead is not stored (stored, it would spoil the file: a forged step 500 would too)."""
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 8}, grace_ns=0)
    assert [recorder.add_record("/step", step(4, t, copy=4), t) for t in (0, 1, 2, 6, 7)] == [True] * 3 + [False] * 2
    assert recorder.gaps == 1 and recorder.last_gap == "episode 4 (copy 4): step 6 after step 2"
    assert recorder.refused["out_of_order_step"] == 2 and recorder.dropped == 2
    assert recorder.add_record("/step", step(4, 3, copy=4), 8)  # the late delivery still fits
    [path] = recorder.close_all()
    assert [m.data.step for m in read_episode(path)[1]] == [0, 1, 2, 3]


def test_a_burst_of_episode_ends_is_closed_a_few_files_per_call(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 16}, grace_ns=0, close_budget=4)
    for k in range(16):
        assert recorder.add_record("/step", step(k, 0, copy=k), 1) and recorder.add_record("/step", step(k, 1, True, k), 1)
    assert len(recorder.close_ended(2)) == 4 and len(recorder.close_ended(3)) == 8
    assert len(recorder.close_all()) == 16


def test_existing_files_are_never_overwritten_and_the_refusal_is_counted(tmp_path):
    (tmp_path / "episode_000000.mcap").write_bytes(b"keep me")
    recorder = EpisodeRecorder(tmp_path)
    assert not recorder.add_record("/step", step(0, 0), 1) and not recorder.add_record("/step", step(0, 1), 2)
    assert recorder.refused["exists"] == 2 and "already exists" in recorder.last_refusal and not recorder.writers
    assert recorder.close_all() == [] and (tmp_path / "episode_000000.mcap").read_bytes() == b"keep me"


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


# --- bounds: no message can make the recorder crash, leak files or grow without bound ------------------
def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_200_hostile_ids_open_no_file_and_keep_descriptors_bounded_with_every_refusal_counted(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 4}, max_open_episodes=8, grace_ns=0)
    assert recorder.max_open == 8
    for k in range(4):  # the real run: copy k in episode k
        assert recorder.add_record("/step", step(k, 0, copy=k), 1) and recorder.add_record("/step", step(k, 1, copy=k), 2)
    before, peak = _open_fds(), 0
    rng = np.random.default_rng(7)
    cdr = lambda e, c, t=0, final=False: encode(step(e, t, final, c))  # noqa: E731
    ids = ([(int(e), int(e % 4)) for e in rng.integers(8, 2**40, 50)]  # on the scheme, but no copy's next: no file
           + [(int(e), int(e % 4 + 1) % 4) for e in rng.integers(0, 2**40, 50)]  # off the scheme (copy k: k + nK)
           + [(2**64 - 4 + k % 4, k % 4) for k in range(50)])  # huge ids on the scheme
    assert len(ids) == 150
    for episode, copy in ids:
        assert not recorder.add("/step", copy, episode, 0, cdr(episode, copy), 3)
        peak = max(peak, _open_fds() - before)
    for given in [(-1, 0), (2**64, 0), (1e300, 0), ("7", 3), (None, 0), (3, -1), (3, 2**32), (2, 1)] * 6 + [(-5, 3), (2**70, 2)]:
        assert not recorder.add("/step", given[1], given[0], 0, cdr(3, 3), 4)  # ids given that are not the message's
    assert not recorder.add("/step", 0, 0, 2, b"\0\1\0\0", 5)  # and bytes that are no Step
    assert len(recorder.writers) == 4 and peak <= 0
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 100, "off_scheme": 50, "bad_id": 50,
                                "malformed": 1}
    assert recorder.dropped == 201 and recorder.add("/nope", 0, 0, 1, b"", 2) is False
    assert recorder.refused["unknown_topic"] == 1
    recorder.close_all()
    assert _open_fds() <= before and len(list(tmp_path.glob("*.tmp"))) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"episode_{e:06d}_incomplete.mcap" for e in range(4)]


def test_at_most_max_open_episodes_files_and_nothing_open_is_closed_for_one_more(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 4}, max_open_episodes=3, grace_ns=0)
    stored = [recorder.add_record("/step", step(k, 0, copy=k), 1) for k in range(4)]
    assert stored == [True, True, True, False] and recorder.refused["too_many_open"] == 1
    assert not recorder.add_record("/step", step(3, 1, copy=3), 2) and recorder.refused["too_many_open"] == 2
    assert recorder.add_record("/step", step(0, 1, True), 3) and len(recorder.close_ended(3)) == 1
    assert recorder.add_record("/step", step(7, 0, copy=3), 4)  # copy 3's next episode: room again
    assert sorted(recorder.writers) == [1, 2, 7]
    recorder.close_all()


def test_the_default_bound_leaves_room_for_k_running_episodes_and_k_in_their_grace_period(tmp_path):
    assert EpisodeRecorder(tmp_path / "a", custom_data={"copies": 64}).max_open == 256
    assert EpisodeRecorder(tmp_path / "b").max_open == 64
    paths = record_episodes(tmp_path / "c", episodes=12, max_episode_steps=5, copies=4)
    complete = [p for p in paths if not p.name.endswith("_incomplete.mcap")]
    assert len(complete) >= 12 and all(load_episode(p, 66, np.zeros(1)).length == 5 for p in complete)


def test_a_huge_episode_id_gets_a_short_safe_file_name(tmp_path):
    recorder = EpisodeRecorder(tmp_path, grace_ns=0)  # nothing seen yet: a recorder may start late, any id is a first
    assert recorder.add_record("/step", step(2**64 - 1, 0), 1) and recorder.add_record("/step", step(2**64 - 1, 1, True), 1)
    [path] = recorder.close_ended(1)
    assert path.name == "episode_18446744073709551615.mcap" and len(path.name) < 40
    assert [m.data.episode for m in read_episode(path)[1]] == [2**64 - 1] * 2


def test_an_idle_episode_is_closed_as_incomplete_on_a_fake_clock_and_the_learner_skips_it(tmp_path):
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 2}, grace_ns=0, idle_timeout_ns=1_000)
    for t in range(3):
        recorder.add_record("/step", step(1, t, copy=1), 100 + t)  # copy 1 stalls after step 2
        recorder.add_record("/step", step(0, t, final=t == 2), 100 + t)
    assert recorder.close_idle(1_101) == [] and len(recorder.writers) == 2  # 999 ns idle: kept
    assert [p.name for p in recorder.close_ended(1_101)] == ["episode_000000.mcap"]
    [idle] = recorder.close_idle(1_102)
    assert idle.name == "episode_000001_incomplete.mcap" and not recorder.writers
    assert not recorder.add_record("/step", step(1, 3, copy=1), 1_200) and recorder.refused["closed"] == 1
    assert read_episode(idle)[0]["custom_data"]["incomplete"] == "no final step: idle for 1e-06 s"
    with pytest.raises(ValueError, match=rf"^{idle}: incomplete recording \(no final step: idle"):
        load_episode(idle, 2, np.zeros(1))
    assert load_episode(tmp_path / "episode_000000.mcap", 2, np.zeros(1)).length == 2


def test_stale_temp_files_of_a_killed_recorder_are_kept_under_the_incomplete_name(tmp_path):
    [good] = record_episodes(tmp_path / "src", max_episode_steps=300)
    data = good.read_bytes()
    folder = tmp_path / "episodes"
    folder.mkdir()
    (folder / "episode_000004.mcap.tmp").write_bytes(data[:len(data) // 2])  # killed mid-write
    (folder / "episode_000004_incomplete.mcap").write_bytes(b"an earlier one")  # never overwritten
    recorder = EpisodeRecorder(folder)
    assert [p.name for p in recorder.recovered] == ["episode_000004_incomplete_2.mcap"]
    assert not list(folder.glob("*.tmp")) and (folder / "episode_000004_incomplete.mcap").read_bytes() == b"an earlier one"
    partial = read_recording(recorder.recovered[0])
    assert partial.problem.startswith(f"{recorder.recovered[0]}: breaks at byte ") and len(partial.messages) > 100
    with pytest.raises(ValueError, match="truncated or unfinished"):
        load_episode(recorder.recovered[0], 66, np.zeros(1))


def test_a_write_error_is_counted_not_raised(tmp_path):
    recorder = EpisodeRecorder(tmp_path, grace_ns=0)
    assert recorder.add_record("/step", step(0, 0), 1)

    def broken(*args):
        raise OSError(28, "No space left on device")
    recorder.writers[0].write_cdr = broken
    assert not recorder.add_record("/step", step(0, 1), 2)
    assert recorder.refused["write_error"] == 1 and "No space left" in recorder.last_refusal
    recorder.close_all()
