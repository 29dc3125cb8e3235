"""The recorder core: one file per episode from per-copy typed messages, grace period, gaps, old files,
bounds on open files and hostile ids, idle and stale files (hostile messages: test_record_trust.py)."""
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


# --- resync: lost step records never lock a copy out ---------------------------------------------------
def run_episode(recorder, episode, steps, clock, copy=0, lost=()):
    """The sim's step records of one episode (the last one final), minus the ``lost`` steps, then close_ended
    (as the node's timer); what was stored."""
    stored = [recorder.add_record("/step", step(episode, t, t == steps - 1, copy), next(clock))
              for t in range(steps) if t not in lost]
    recorder.close_ended(next(clock))
    return stored


def names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_copy_whose_records_were_lost_moves_on_to_the_episode_its_sim_runs(tmp_path):
    """The observed lockout (K = 1): episode 4 gapped and stayed open, episode 5's step 0 was lost, and every later
    step record was refused out_of_sequence. RESYNC_RECORDS consecutive ones of episode 6 move the copy on."""
    from safeplan_sim.recorder import RESYNC_RECORDS
    assert RESYNC_RECORDS == 3
    recorder, clock = EpisodeRecorder(tmp_path, custom_data={"copies": 1}, grace_ns=0), iter(range(10**6))
    for episode in range(4):
        assert run_episode(recorder, episode, 4, clock) == [True] * 4
    assert run_episode(recorder, 4, 6, clock, lost={2}) == [True, True, False, False, False]  # 4: a gap, no final
    assert recorder.gaps == 1 and recorder.refused["out_of_order_step"] == 3
    assert run_episode(recorder, 5, 5, clock, lost={0, 2}) == [False] * 3  # 5: its step 0 lost (and step 2: no run)
    assert recorder.resyncs == 0 and recorder.refused["out_of_sequence"] == 3
    assert [recorder.add_record("/step", step(6, t), next(clock)) for t in range(2)] == [False, False]
    assert recorder.resyncs == 0 and 4 in recorder.writers
    assert not recorder.add_record("/step", step(6, 2), next(clock))  # the third consistent one: 6 is adopted
    assert recorder.resyncs == 1 and recorder.position[0] == 6 and recorder.highest == 6 and not recorder.writers
    assert recorder.last_resync == ("copy 0 moved on to episode 6 (from 4) after 3 consecutive step records ahead "
                                    "of it, up to step 2; closed as incomplete: 4")
    assert recorder.last_refusal.endswith(f"; resync: {recorder.last_resync}")
    assert [recorder.add_record("/step", step(6, t, t == 4), next(clock)) for t in (3, 4)] == [False, False]
    assert run_episode(recorder, 7, 5, clock) == [True] * 5  # 7 opens as the copy's next episode
    recorder.close_ended(next(clock))
    assert names(tmp_path) == [f"episode_{e:06d}.mcap" for e in range(4)] + [
        "episode_000004_incomplete.mcap", "episode_000007.mcap"]  # 6: no file (its step records were refused)
    assert read_episode(tmp_path / "episode_000004_incomplete.mcap")[0]["custom_data"]["incomplete"] == \
        "no final step: its copy moved on to episode 6"
    assert [m.data.step for m in read_episode(tmp_path / "episode_000007.mcap")[1]] == list(range(5))
    assert load_episode(tmp_path / "episode_000007.mcap", 2, np.zeros(1)).length == 4
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_order_step": 3, "out_of_sequence": 8}
    report = recorder.report()
    assert (report["resyncs"], report["gaps"], report["files"], report["incomplete"]) == (1, 1, 6, 1)


def test_a_copy_picked_up_again_after_an_idle_close_resyncs_to_ids_far_past_first_ahead(tmp_path):
    """The second half of the lockout: close_idle closed episode 4 and popped the copy's position, but the sim had
    run on past highest (4) + FIRST_AHEAD x K, so its step 0 was refused as a first and highest never moved."""
    from safeplan_sim.recorder import FIRST_AHEAD
    recorder = EpisodeRecorder(tmp_path, custom_data={"copies": 1}, grace_ns=0, idle_timeout_ns=100)
    clock = iter(range(10**6))
    for episode in range(4):
        assert run_episode(recorder, episode, 4, clock) == [True] * 4
    assert run_episode(recorder, 4, 3, clock, lost={2}) == [True, True]  # 4: no final step
    assert [p.name for p in recorder.close_idle(next(clock) + 200)] == ["episode_000004_incomplete.mcap"]
    assert 0 not in recorder.position and recorder.highest == 4
    far = 4 + FIRST_AHEAD + 7  # 15: more than FIRST_AHEAD x 1 past highest
    assert not recorder.add_record("/step", step(far, 0), 1_000)  # one step 0 alone is still refused as a first
    assert "past the highest episode opened (4)" in recorder.last_refusal and recorder.resyncs == 0
    assert [recorder.add_record("/step", step(far, t), 1_000 + t) for t in (1, 2)] == [False, False]
    assert recorder.resyncs == 1 and recorder.position[0] == far and recorder.highest == far
    assert recorder.last_resync == f"copy 0 moved on to episode {far} (from 4) after 3 consecutive step records " \
                                   "ahead of it, up to step 2"
    assert [recorder.add_record("/step", step(far + 1, t, t == 3), 2_000 + t) for t in range(4)] == [True] * 4
    recorder.close_all()
    assert names(tmp_path) == [f"episode_{e:06d}.mcap" for e in range(4)] + [
        "episode_000004_incomplete.mcap", f"episode_{far + 1:06d}.mcap"]
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 3} and recorder.report()["resyncs"] == 1


def test_a_resync_of_one_copy_leaves_the_other_copy_alone(tmp_path):
    recorder, clock = EpisodeRecorder(tmp_path, custom_data={"copies": 2}, grace_ns=0), iter(range(10**6))
    assert run_episode(recorder, 0, 3, clock, lost={1}) == [True, False]  # copy 0: episode 0 gapped, left open
    assert run_episode(recorder, 1, 3, clock, copy=1) == [True] * 3
    assert run_episode(recorder, 2, 5, clock, lost={0}) == [False] * 4  # copy 0: episode 2's step 0 lost ...
    assert recorder.resyncs == 1 and recorder.position == {0: 2, 1: 1}  # ... its steps 1 to 3 adopt it
    for t in range(4):  # copy 1's episode 3 runs on, interleaved with copy 0's episode 4
        assert recorder.add_record("/step", step(3, t, t == 3, 1), next(clock))
        assert recorder.add_record("/step", step(4, t, t == 3), next(clock))
    assert recorder.resyncs == 1 and recorder.position == {0: 4, 1: 3} and recorder.highest == 4
    recorder.close_all()
    assert names(tmp_path) == ["episode_000000_incomplete.mcap", "episode_000001.mcap", "episode_000003.mcap",
                               "episode_000004.mcap"]
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_order_step": 1, "out_of_sequence": 4}
    assert [load_episode(tmp_path / f"episode_{e:06d}.mcap", 2, np.zeros(1)).length for e in (1, 3, 4)] == [2, 3, 3]


def test_an_inconsistent_record_starts_the_resync_count_again(tmp_path):
    recorder, clock = EpisodeRecorder(tmp_path, custom_data={"copies": 1}, grace_ns=0), iter(range(10**6))
    assert run_episode(recorder, 0, 3, clock, lost={1}) == [True, False]  # episode 0 open without its final step
    cuts = [step(2, 3),  # a step skipped
            step(4, 2),  # another episode
            step(2, 2, final=True),  # a final step
            step(2, 1)]  # the same step again
    for cut in cuts:  # two consistent records (episode 2, steps 0 and 1), then one that is not: no resync
        assert [recorder.add_record("/step", r, next(clock)) for r in (step(2, 0), step(2, 1), cut)] == [False] * 3
        assert recorder.resyncs == 0 and sorted(recorder.writers) == [0] and recorder.position == {0: 0}
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_order_step": 1, "out_of_sequence": 12}
    assert [recorder.add_record("/step", step(2, t), next(clock)) for t in (4, 5)] == [False, False]
    assert recorder.resyncs == 0 and 0 in recorder.writers  # (2, 4) after the repeated (2, 1) started a new count
    assert not recorder.add_record("/step", step(2, 6), next(clock)) and recorder.resyncs == 1
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_order_step": 1, "out_of_sequence": 15}
    assert recorder.position == {0: 2} and not recorder.writers and names(tmp_path) == ["episode_000000_incomplete.mcap"]


def test_single_junk_records_never_resync_a_copy(tmp_path):
    """A run needs consecutive step records of one episode ahead of the copy: step 0s of junk ids, records behind
    the copy, and a run cut by the copy's own stored step records make none; records on other topics do not count."""
    recorder, clock = EpisodeRecorder(tmp_path, custom_data={"copies": 2}, grace_ns=0), iter(range(10**6))
    assert recorder.add_record("/step", step(2, 0), next(clock))  # copy 0 in episode 2 (a late start) ...
    assert recorder.add_record("/step", step(1, 0, copy=1), next(clock))
    junk = [step(2**64 - 2, 0)] * 5 + [step(2 * n, 0) for n in range(10, 20)]  # far ahead, all step 0
    assert not any(recorder.add_record("/step", r, next(clock)) for r in junk)
    assert not any(recorder.add_record("/step", step(0, t), next(clock)) for t in range(1, 5))  # behind: episode 0
    for t in range(1, 5):  # a run of episode 6, cut by copy 0's own stored step records of episode 2
        assert not recorder.add_record("/step", step(6, t), next(clock))
        assert recorder.add_record("/executed_action", ActionData(0, 6, t, np.array([2.0])), next(clock)) is False
        assert recorder.add_record("/step", step(2, t), next(clock))
    assert recorder.resyncs == 0 and sorted(recorder.writers) == [1, 2] and recorder.position == {0: 2, 1: 1}
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 5 + 10 + 4 + 4 + 4}
    assert [recorder.add_record("/step", step(6, t), next(clock)) for t in (5, 6, 7)] == [False] * 3
    assert recorder.resyncs == 1 and recorder.position == {0: 6, 1: 1}  # uncut: copy 0 moves on; copy 1 records on
    assert recorder.add_record("/step", step(1, 1, copy=1), next(clock)) and sorted(recorder.writers) == [1]
    recorder.close_all()
    assert names(tmp_path) == ["episode_000001_incomplete.mcap", "episode_000002_incomplete.mcap"]


SLOT = st.tuples(st.one_of(st.just(0), st.integers(0, 12)),  # whole episodes lost before it (ids skip ahead)
                 st.integers(4, 6),  # its step records (the last one final)
                 st.sets(st.integers(0, 5), max_size=3))  # the ones lost


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_whatever_step_records_are_lost_a_copy_records_again_within_two_clean_episodes(data):
    """A well-behaved sim (K copies stepping together; rounds of one episode per copy, maybe a pause between rounds
    long enough for close_idle) loses any step records and whole episodes: a copy's episode that follows a clean
    one (nothing lost in either) is always recorded, complete."""
    copies = data.draw(st.integers(1, 3), label="copies")
    rounds = data.draw(st.lists(st.tuples(st.booleans(), st.lists(SLOT, min_size=copies, max_size=copies)),
                                min_size=2, max_size=10), label="rounds")
    with tempfile.TemporaryDirectory() as folder:
        recorder = EpisodeRecorder(folder, custom_data={"copies": copies}, grace_ns=2, idle_timeout_ns=100)
        now, latest, expected = 0, list(range(-copies, 0)), []
        clean = [False] * copies
        for pause, slots in rounds:
            if pause:
                now += 1_000
                recorder.close_ended(now)
                recorder.close_idle(now)
            episodes = []
            slots = [(skip, length, lost & set(range(length))) for skip, length, lost in slots]
            for k, (skip, length, lost) in enumerate(slots):
                latest[k] += copies * (1 + skip)
                episodes.append(latest[k])
                if clean[k] and not skip and not lost:
                    expected.append((latest[k], length))
                clean[k] = not lost
            for t in range(max(length for _, length, _ in slots)):
                for k, (skip, length, lost) in enumerate(slots):
                    if t < length and t not in lost:
                        now += 1
                        recorder.add_record("/step", step(episodes[k], t, t == length - 1, k), now)
                        recorder.close_ended(now)
                        recorder.close_idle(now)
        recorder.close_all()
        for episode, length in expected:
            path = Path(folder) / f"episode_{episode:06d}.mcap"
            assert path.exists(), (episode, recorder.last_refusal, sorted(p.name for p in Path(folder).iterdir()))
            assert [m.data.step for m in read_episode(path)[1]] == list(range(length))
