"""safeplan replay: re-simulation, truncated and corrupt files, the video, and the command's errors."""
import os
import subprocess
import sys

import numpy as np
import pytest

from episode_helpers import record_episodes
from safeplan_learner.commands.replay import main as replay
from safeplan_sim.mcap_io import ActionData, StepRecord, decode_action, decode_step, encode
from safeplan_sim.replay import read_recording, validate, verify


def test_a_recorded_episode_resimulates_with_zero_divergence(tmp_path):
    [path] = record_episodes(tmp_path, task="push_nav", seed=11, max_episode_steps=40, skip_action_at=(7,))
    result = verify(read_recording(path))
    assert result.steps == 40 and result.defaults == 1
    assert result.max_obs == 0.0 and result.max_reward == 0.0 and result.max_cost == 0.0


def test_a_tampered_action_shows_up_as_divergence(tmp_path):
    [path] = record_episodes(tmp_path, seed=2, max_episode_steps=30)
    recording = read_recording(path)
    tampered = encode(ActionData(0, 0, 4, np.array([1.0])))
    messages = [m._replace(cdr=tampered) if m.topic == "/executed_action" and decode_action(m.cdr).step == 4 else m
                for m in recording.messages]
    assert verify(recording._replace(messages=messages)).max_obs > 1e-6


def test_an_old_layout_file_gives_one_line_errors_from_replay_and_verify(tmp_path, capsys):
    from test_mcap_io import write_old_layout
    old = write_old_layout(tmp_path / "episode_000000.mcap")
    for args in ([str(old)], [str(old), "--verify"]):
        assert replay(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"safeplan replay: {old}: recorded in the old std_msgs/Float64MultiArray layout")
        assert "\n" not in err


def test_a_record_that_does_not_validate_is_refused_naming_the_file(tmp_path, capsys):
    [path] = record_episodes(tmp_path, max_episode_steps=5)
    recording = read_recording(path)
    bad = encode(StepRecord(0, 9, 0.0, 2.0, False, False, np.zeros(66), np.zeros(35), 0))  # cost 2 is outside [0, 1]
    messages = [m._replace(cdr=bad) if m.topic == "/step" and decode_step(m.cdr).step == 2 else m for m in recording.messages]
    with pytest.raises(ValueError, match=rf"^{path}: /step at \d+ ns: step: cost must be in \[0, 1\], got 2.0$"):
        validate(recording._replace(messages=messages))
    unordered = [m for m in recording.messages if not (m.topic == "/step" and decode_step(m.cdr).step == 1)]
    unordered.append(next(m for m in recording.messages if m.topic == "/step" and decode_step(m.cdr).step == 1))
    with pytest.raises(ValueError, match="step records out of order"):
        validate(recording._replace(messages=unordered))


def test_a_file_killed_mid_write_replays_up_to_its_last_complete_chunk(tmp_path):
    [path] = record_episodes(tmp_path, max_episode_steps=400)
    data = path.read_bytes()
    whole = len(read_recording(path).messages)
    cut = tmp_path / "killed.mcap.tmp"
    cut.write_bytes(data[:len(data) * 2 // 3])
    partial = read_recording(cut)
    assert 0 < len(partial.messages) < whole
    assert partial.problem.startswith(f"{cut}: breaks at byte ") and "\n" not in partial.problem
    assert verify(partial).max_obs == 0.0  # what is there still re-simulates exactly


def test_corrupt_and_missing_files_give_one_line_errors_and_nothing_is_overwritten(tmp_path, capsys):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 64)
    assert replay([str(garbage), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"safeplan replay: {garbage}: breaks at byte") and "\n" not in err
    assert replay([str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap: cannot read" in capsys.readouterr().err
    [path] = record_episodes(tmp_path / "ep", max_episode_steps=5)
    video = tmp_path / "keep.mp4"
    video.write_bytes(b"mine")
    assert replay([str(path), "--video", str(video)]) == 2
    assert "already exists" in capsys.readouterr().err and video.read_bytes() == b"mine"


def test_verify_command_reports_zero_divergence(tmp_path, capsys):
    [path] = record_episodes(tmp_path, max_episode_steps=20)
    assert replay([str(path), "--verify"]) == 0
    assert "20 steps re-simulated from the recorded seed; largest state divergence 0 " in capsys.readouterr().out


def test_video_renders_the_episode_to_an_mp4(tmp_path):
    [path] = record_episodes(tmp_path, max_episode_steps=8)
    out = tmp_path / "episode.mp4"
    result = subprocess.run([sys.executable, "-m", "safeplan_learner.commands.cli", "replay", str(path), "--video", str(out)],
                            capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "egl"}, timeout=300)
    if "no OpenGL backend" in result.stderr:
        pytest.skip(result.stderr.strip())
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 1000 and out.read_bytes()[4:8] == b"ftyp"  # an MP4 container
    assert "(9 frames)" in result.stdout
