"""Corrupt, truncated and out-of-range episode files: every reader returns exactly the original data or
one line naming the file; the CRC checks do fail when they must; the learner trains on the good files."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from episode_helpers import record_episodes
from safeplan_learner.algos.registry import resolve
from safeplan_learner.commands.replay import main as replay
from safeplan_learner.recorded.episodes import finished_episode_files, load_episode
from safeplan_learner.recorded.rollout_learner import RolloutLearner
from safeplan_sim import mcap_io
from safeplan_sim.mcap_io import EPISODE_TOPICS, ActionData, EpisodeWriter, StepRecord
from safeplan_sim.replay import read_recording, validate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from file_fuzz import KINDS, corrupt_file, fuzz_files  # noqa: E402


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return record_episodes(tmp_path_factory.mktemp("good"), episodes=3, max_episode_steps=120, copies=3, seed=4)


def test_seeded_fuzz_truncations_and_1_and_16_byte_flips_are_never_read_as_different_data(good, tmp_path):
    table = fuzz_files(good, 90, seed=11, folder=tmp_path)  # 30 files of each kind, each read by both readers
    for reader, rows in table.items():
        for kind in KINDS:
            row = rows[kind]
            assert row["sent"] == 30 and row["applied"] == 0, (reader, kind, row)
            assert row["rejected"] + row["identical"] + row["partial"] == 30
    assert table["learner"]["truncate"]["rejected"] == 30  # a cut file is never trained on
    assert table["replay"]["truncate"]["partial"] > 0  # ... but replay reads what it holds


def test_truncation_at_several_offsets(good, tmp_path):
    data, original = good[0].read_bytes(), read_recording(good[0])
    for fraction in (0, 0.01, 0.3, 0.6, 0.9, 0.999):
        cut = tmp_path / f"cut_{fraction}.mcap"
        cut.write_bytes(data[:int(len(data) * fraction)])
        with pytest.raises(ValueError) as error:
            load_episode(cut, 66, np.zeros(1))
        assert str(error.value).startswith(f"{cut}: not a readable MCAP episode (truncated") and "\n" not in str(error.value)
        try:
            partial = read_recording(cut)
        except ValueError as refused:
            assert str(refused).startswith(f"{cut}: ") and "\n" not in str(refused)
        else:
            assert partial.problem.startswith(f"{cut}: ") and set(partial.messages) <= set(original.messages)


def _uncompressed_episode(path, monkeypatch):
    """An episode whose chunks are stored uncompressed, so a flipped byte still decompresses and decodes."""
    from mcap.writer import CompressionType, Writer
    monkeypatch.setattr(mcap_io, "Writer", lambda stream, **kw: Writer(stream, compression=CompressionType.NONE, **kw))
    with EpisodeWriter(path, EPISODE_TOPICS, {"task": "goal_nav", "seed": 1}) as writer:
        for t in range(3):
            writer.write("/step", StepRecord(0, t, 0.5, 0.0, t == 2, False, np.zeros(2), np.full(2, 0.25 * t), 0), t)
            writer.write("/executed_action", ActionData(0, 0, t, np.array([1.0])), t)
    return path


def test_the_chunk_data_section_and_summary_crcs_each_catch_what_nothing_else_would(tmp_path, monkeypatch):
    path = _uncompressed_episode(tmp_path / "episode_000000.mcap", monkeypatch)
    data = path.read_bytes()
    value = np.full(2, 0.5).tobytes()  # step 2's observation, in the uncompressed chunk
    position = data.index(value) + 1
    flipped = bytearray(data)
    flipped[position] ^= 0x01  # 0.5 -> 0.5000000000000002: still finite, valid CDR, a valid step
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(flipped))
    from mcap.reader import make_reader  # without the CRC check the change goes through unnoticed
    with bad.open("rb") as stream:
        obs = [mcap_io.decode_step(m.data).obs for _, c, m in make_reader(stream).iter_messages() if c.topic == "/step"]
    assert obs[2][0] != 0.5 and np.isfinite(obs[2][0])
    for read in (read_recording, mcap_io.read_episode, lambda p: load_episode(p, 2, np.zeros(1))):
        with pytest.raises(ValueError, match=rf"^{bad}: not a readable MCAP episode \(corrupt: ValueError: chunk CRC mismatch"):
            read(bad)
    # the metadata record written up front (task, seed) is outside every chunk: the data-section CRC covers it
    metadata = bytearray(data)
    metadata[data.index(b"goal_nav")] ^= 0x02
    (tmp_path / "meta.mcap").write_bytes(bytes(metadata))
    with pytest.raises(ValueError, match=r"meta.mcap: not a readable MCAP episode \(corrupt: CRCValidationError: crc validation failed in DataEnd"):
        read_recording(tmp_path / "meta.mcap")
    summary = bytearray(data)
    summary[data.rindex(b"float64 reward")] ^= 0x01  # the summary's copy of the Step schema
    (tmp_path / "summary.mcap").write_bytes(bytes(summary))
    with pytest.raises(ValueError, match=r"summary.mcap: not a readable MCAP episode \(corrupt: ValueError: summary CRC mismatch"):
        read_recording(tmp_path / "summary.mcap")


def _write(path, actions=(1.0,), copy=0, episode=0, copies=1, reward=0.5, steps=3):
    custom = {"task": "goal_nav", "seed": 0, "copies": copies, "episode": episode, "copy": copy}
    with EpisodeWriter(path, EPISODE_TOPICS, custom) as writer:
        for t in range(steps + 1):
            writer.write("/step", StepRecord(episode, t, reward, 0.0, False, t == steps, np.zeros(66), np.zeros(35), copy), t)
            if t < steps:
                writer.write("/executed_action", ActionData(copy, episode, t, np.array(actions)), t)
    return path


def test_a_well_formed_file_with_out_of_range_values_is_refused_by_name(tmp_path):
    learner = RolloutLearner("goal_nav", resolve("ppo_buffer", {"train.n_envs": 1}), 0, tmp_path / "learner")
    cases = {"discrete action 7": (_write(tmp_path / "episode_000001.mcap", actions=(7.0,)), "is not one of the 5 discrete"),
             "half an action": (_write(tmp_path / "episode_000002.mcap", actions=(2.5,)), "is not one of the 5 discrete"),
             "off the scheme": (_write(tmp_path / "episode_000003.mcap", episode=6, copy=1, copies=4), "does not fit the run"),
             "huge reward": (_write(tmp_path / "episode_000004.mcap", reward=1e300), "magnitude above")}
    warnings = []
    episodes, skipped = learner.load_files([p for p, _ in cases.values()], warnings.append)
    assert episodes == [] and len(warnings) == len(cases)
    for (path, text), line in zip(cases.values(), warnings):
        assert line.startswith(f"skipped episode file: {path}: ") and text in line and "\n" not in line
    assert validate(read_recording(cases["huge reward"][0])) == 4  # replay shows it; verify would find the divergence
    assert replay([str(cases["discrete action 7"][0]), "--verify"]) == 2


def test_a_folder_of_good_and_bad_files_trains_on_exactly_the_good_ones_warning_once_per_bad_file(good, tmp_path):
    folder = tmp_path / "episodes"
    folder.mkdir()
    rng = np.random.default_rng(5)
    for path in good:
        (folder / path.name).write_bytes(path.read_bytes())
    bad = [corrupt_file(good[i % 3], rng, kind, folder / f"episode_{10 + i:06d}.mcap")[0]
           for i, kind in enumerate(["truncate", "flip1", "flip16", "flip1", "flip16"])]
    (folder / "episode_000020.mcap").write_bytes(b"")
    (folder / "episode_000021.mcap").mkdir()  # not even a file
    bad += [folder / "episode_000020.mcap", folder / "episode_000021.mcap",
            _write(folder / "episode_000022_incomplete.mcap", actions=(7.0,))]
    learner = RolloutLearner("goal_nav", resolve("ppo_buffer", {"train.n_envs": 1}), 0, tmp_path / "learner")
    warnings = []
    episodes, skipped = learner.load_files(finished_episode_files([folder]), warnings.append)
    assert sorted(e.path.name for e in episodes) == [p.name for p in good] and sorted(skipped) == sorted(bad)
    assert len(warnings) == len(bad) and all("\n" not in w for w in warnings)
    assert sorted(w.split(": ")[1] for w in warnings) == sorted(map(str, bad))
    row = learner.update(episodes)
    assert row["episodes"] == 3 and row["env_steps"] == sum(e.length for e in episodes)


def test_learner_node_polls_a_folder_with_corrupt_files_and_keeps_training(good, tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter
    from safeplan_learner.nodes.learner_node import LearnerNode
    folder = tmp_path / "episodes"
    folder.mkdir()
    rng = np.random.default_rng(9)
    for i, path in enumerate(good):
        (folder / path.name).write_bytes(path.read_bytes())
        corrupt_file(path, rng, "flip16", folder / f"episode_{50 + i:06d}.mcap")
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LearnerNode(context=context, parameter_overrides=[
            Parameter("out", value=str(tmp_path / "learner")), Parameter("episode_folders", value=[str(folder)]),
            Parameter("steps_per_epoch", value=200)])
        node._poll()
        progress = json.loads((tmp_path / "learner/progress.json").read_text())
        assert progress["rejected_files"] == 3 and progress["episodes"] == 3 and progress["epochs"] == 1
        corrupt_file(good[0], rng, "truncate", folder / "episode_000099.mcap")
        node._poll()  # a new bad file later: one more warning, no exception
        assert json.loads((tmp_path / "learner/progress.json").read_text())["rejected_files"] == 4
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_replay_and_verify_on_corrupt_files_give_one_line_naming_the_file(good, tmp_path, capsys):
    rng = np.random.default_rng(3)
    for i, kind in enumerate(["flip1", "flip16", "flip1"]):
        path, _ = corrupt_file(good[i], rng, kind, tmp_path / f"episode_{i:06d}.mcap")
        for args in ([str(path), "--verify"], [str(path), "--verify", "--video", str(tmp_path / f"v{i}.mp4")]):
            assert replay(args) == 2
            err = capsys.readouterr().err.strip()
            assert err.startswith(f"safeplan replay: {path}: not a readable MCAP episode (corrupt: ") and "\n" not in err
