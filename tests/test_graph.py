"""`safeplan graph` end to end: real node processes (and graph_container ones), the way `ros2 run` starts them."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safeplan_learner.commands.graph import plan_graph, run_graph
from safeplan_learner.recorded.episodes import load_episode
from safeplan_shield import DiscreteActions
from safeplan_shield.core.persistence import read_buffer_file
from safeplan_sim.replay import decoded, read_recording, verify


def processes_mentioning(text: str) -> list[str]:
    found = []
    for entry in Path("/proc").iterdir():
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
        if text in cmdline and str(os.getpid()) != entry.name:
            found.append(cmdline)
    return found


@pytest.mark.alone  # it bounds the steps simulated past the last update's data: load would stretch the stop
def test_one_episode_through_the_whole_graph(tmp_path):
    out = tmp_path / "run"
    summary = run_graph("goal_nav", "ppo_buffer", 500, 0, out, steps_per_epoch=500, quiet=True)
    assert summary["epochs"] == 1 and summary["trained_steps"] == 500 and summary["unclean_exits"] == {}
    assert summary["shape"] == "loop" and summary["stalled"] is None
    assert sorted(p.name for p in (out / "logs").iterdir()) == [
        "learner_node.log", "robot0.container.log", "robot0.recorder_node.log"]
    assert not summary["interrupted"] and summary["episodes"] >= 1
    files = [load_episode(p, 66, np.zeros(1)) for p in sorted((out / "robot0/episodes").glob("episode_*.mcap"))
             if "_incomplete" not in p.stem]  # issue 23: the summary's counts are these files' own
    assert summary["recorded"] == {"episodes": len(files), "steps": sum(e.length for e in files),
                                   "failures": sum(e.failure for e in files),
                                   "interventions": sum(e.interventions for e in files)}
    assert (summary["episodes"], summary["failures"], summary["interventions"]) == tuple(
        summary["recorded"][k] for k in ("episodes", "failures", "interventions"))
    assert summary["trained"]["steps"] == 500 and summary["trained"]["episodes"] == 1
    assert summary["recorded"]["steps"] <= 2 * 500  # the sim stopped once the update's data was in
    causes = summary["failure_causes"]  # issue 22: every recorded failure has one cause
    assert (causes["episodes"], causes["skipped_files"]) == (summary["episodes"], 0)
    assert causes["failures"] == sum(v for k, v in causes.items() if k.startswith("failures_")) == sum(
        load_episode(p, 66, np.zeros(1)).failure for p in (out / "robot0/episodes").glob("episode_*.mcap")
        if "_incomplete" not in p.stem)
    assert processes_mentioning(str(out)) == []  # no orphans
    assert (out / "learner/checkpoints/epoch_0001.pt").is_file() and (out / "robot0/shield_buffer.npz").is_file()
    first = out / "robot0/episodes/episode_000000.mcap"
    episode = load_episode(first, 66, np.zeros(1))  # goal_nav: b(s) has 66 values
    assert episode.length == 500 and episode.truncated and episode.defaults == 0
    assert (episode.versions == 0).all()  # acted on by the initial weights the learner wrote
    topics = {m.topic for m in read_recording(first).messages}
    assert topics == {"/robot0/step", "/robot0/proposed_action", "/robot0/executed_action", "/robot0/intervention",
                      "/robot0/policy_info"}
    assert verify(read_recording(first)).max_obs == 0.0
    recording = read_recording(first)
    stamps = [decoded(recording, m).stamp_ns for m in recording.messages if m.topic == "/robot0/step"]
    assert len(stamps) == 501 and min(stamps) > 0 and stamps == sorted(stamps)  # every Step is stamped (issue 23)
    check_recorded_scene(first, recording, set(stamps))
    metrics = (out / "learner/metrics.csv").read_text().splitlines()
    assert len(metrics) == 2 and metrics[0].startswith("epoch,env_steps,episodes")


def check_recorded_scene(path, recording, step_stamps):
    """The scene in the file, read by mcap-ros2-support alone (issue 23): one scene_static, one scene per
    state stamped as its Step, and the robot in its decision's colour whenever its label names one."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from safeplan_sim.mcap_io import REASON_NAMES
    from safeplan_sim.overlay import DECISION_COLOURS
    with path.open("rb") as stream:
        scenes = [(c.topic, d) for _, c, _, d in make_reader(stream, decoder_factories=[DecoderFactory()])
                  .iter_decoded_messages(topics=["/robot0/scene", "/robot0/scene_static"])]
    static = [d for t, d in scenes if t.endswith("/scene_static")]
    states = [d for t, d in scenes if t.endswith("/scene")]
    assert len(static) == 1 and {m.ns for m in static[0].markers} >= {"copy0/walls", "copy0/hazards"}
    assert len(states) == 501 and all(m.header.frame_id == "map" for d in states for m in d.markers)
    stamp = lambda m: m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec  # noqa: E731
    assert {stamp(d.markers[0]) for d in states} == step_stamps
    reasons = {decoded(recording, m).step: REASON_NAMES[decoded(recording, m).reason]
               for m in recording.messages if m.topic == "/robot0/intervention"}
    labelled = 0
    for scene in states:
        robot = next(m for m in scene.markers if m.ns == "copy0/robot" and m.id == 0)
        label = next(m for m in scene.markers if m.ns == "copy0/label").text
        named = [r for r in set(reasons.values()) if r in label]
        if named:
            labelled += 1
            if named[0] in DECISION_COLOURS:
                assert [round(255 * c) for c in (robot.color.r, robot.color.g, robot.color.b)] == \
                    list(DECISION_COLOURS[named[0]])
    assert labelled >= 0.9 * len(reasons)  # a state's markers wait for its decision (at most 0.25 s)


def test_two_robots_feed_one_learner_and_share_recoveries(tmp_path):
    out = tmp_path / "fleet"
    # 2,000 steps: a random survival_nav policy recovers 5-13 times per 1,250 recorded steps, and 1,000 once gave none
    summary = run_graph("survival_nav", "ppo_buffer", 2000, 1, out, robots=2, steps_per_epoch=2000, quiet=True,
                        shape="processes")  # the other tests run the default shape (loop: containers)
    assert summary["unclean_exits"] == {} and summary["trained_steps"] >= 2000 and summary["shape"] == "processes"
    assert sorted(p.name for p in (out / "logs").iterdir()) == [
        "learner_node.log", *(f"robot{i}.{n}.log" for i in (0, 1) for n in
                              ("policy_node", "recorder_node", "shield_node", "sim_node"))]
    for i in (0, 1):
        assert list((out / f"robot{i}/episodes").glob("episode_*.mcap"))
    buffers = [read_buffer_file(out / f"robot{i}/shield_buffer.npz", 64, DiscreteActions(5)) for i in (0, 1)]
    sizes = [len(b["rewards"]) for b in buffers]
    assert sizes[0] == sizes[1] > 0, (sizes, summary)  # each holds its own recoveries and every one the other shared
    assert sorted(buffers[0]["rewards"].tolist()) == sorted(buffers[1]["rewards"].tolist())
    assert processes_mentioning(str(out)) == []


def test_ctrl_c_stops_every_node_and_finalises_files(tmp_path):
    out = tmp_path / "interrupted"
    process = subprocess.Popen([sys.executable, "-m", "safeplan_learner.commands.cli", "graph", "--steps", "1000000", "--out", str(out),
                                "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((out / "robot0/episodes").glob("episode_*.mcap")):
            assert time.monotonic() < deadline and process.poll() is None, process.stderr.read() if process.poll() else ""
            time.sleep(0.5)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=90)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["interrupted"] and summary["unclean_exits"] == {}
    assert processes_mentioning(str(out)) == []
    assert not list(out.rglob("*.tmp"))  # every MCAP file was finished and renamed
    for path in (out / "robot0/episodes").glob("episode_*.mcap"):
        assert read_recording(path).problem is None
    assert (out / "robot0/shield_buffer.npz").is_file() and (out / "learner/checkpoint.pt").is_file()


def test_a_graph_that_records_nothing_is_stopped_as_stalled(tmp_path):
    out = tmp_path / "stalled"  # the first episode file takes longer than 1 s to finish: recorded steps stay 0
    # (500 steps: without the stall stop the graph ends normally, stalled None, and the test fails, not hangs)
    summary = run_graph("goal_nav", "ppo_buffer", 500, 0, out, steps_per_epoch=500, quiet=True, stall_timeout=1.0)
    assert summary["stalled"] == f"no recorded step for 1 s at 0 steps (see {out / 'logs'}); stopped"
    assert summary["unclean_exits"] == {} and not summary["interrupted"] and summary["trained_steps"] == 0
    assert processes_mentioning(str(out)) == [] and not list(out.rglob("*.tmp"))


def test_bad_graph_requests_are_refused_before_anything_starts(tmp_path):
    with pytest.raises(ValueError, match="safeplan graph runs ppo, ppo_lag, ppo_buffer, ppo_lag_buffer"):
        plan_graph("goal_nav", "cpo", 100, 0, tmp_path)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="is not empty"):
        run_graph("goal_nav", "ppo", 100, 0, tmp_path / "busy", quiet=True)
    assert (tmp_path / "busy" / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="--shape must be one of loop, composed, processes; got 'one'"):
        run_graph("goal_nav", "ppo", 100, 0, tmp_path / "shape", quiet=True, shape="one")
    with pytest.raises(ValueError, match="stall_timeout must be > 0 seconds, got 0"):
        run_graph("goal_nav", "ppo", 100, 0, tmp_path / "stall", quiet=True, stall_timeout=0)
    assert not (tmp_path / "shape").exists() and not (tmp_path / "stall").exists()


def test_a_k4_episode_on_batched_messages_through_sim_policy_and_shield_nodes():
    """In-process sim (K=4), policy and shield nodes: every StepBatch holds the 4 copies in order and
    every executed ActionBatch answers the StepBatch before it, entry by entry, across an episode end."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from safeplan_interfaces.msg import ActionBatch, InterventionBatch, StepBatch

    from safeplan_learner.nodes.policy_node import PolicyNode
    from safeplan_shield.nodes.shield_node import ShieldNode
    from safeplan_sim.sim_node import SimNode
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    params = lambda **kw: [Parameter(k, value=v) for k, v in kw.items()]  # noqa: E731
    nodes = [SimNode(context=context, parameter_overrides=params(task="goal_nav", copies=4, action_timeout=30.0,
                                                                min_subscribers=3)),
             ShieldNode(context=context, parameter_overrides=params(feature_dim=66, n_actions=5, copies=4)),
             PolicyNode(context=context, parameter_overrides=params(task="goal_nav"))]
    tap = rclpy.create_node("tap", context=context)
    events = []  # ("step" | "executed" | "intervention", keys) in arrival order
    tap.create_subscription(StepBatch, "step", lambda m: events.append(
        ("step", [(s.copy, s.episode, s.step, s.terminated or s.truncated) for s in m.steps])), 1000)
    tap.create_subscription(ActionBatch, "executed_action", lambda m: events.append(
        ("executed", [(a.copy, a.episode, a.step) for a in m.actions])), 1000)
    tap.create_subscription(InterventionBatch, "intervention", lambda m: events.append(
        ("intervention", [(i.copy, i.episode, i.step) for i in m.interventions])), 1000)
    sim = nodes[0].sim
    for env in sim.envs:
        env.config.max_episode_steps = 12
    for node in (*nodes, tap):
        executor.add_node(node)
    try:
        deadline = time.monotonic() + 60
        while not (sim.started and min(r.episode for r in sim.current) >= 4 and sim.current[0].step >= 3):
            assert time.monotonic() < deadline, "the K=4 loop did not run an episode in every copy"
            executor.spin_once(timeout_sec=0.02)
        for _ in range(20):  # let the tap catch up
            executor.spin_once(timeout_sec=0.01)
        assert sim.defaults_applied == 0 and sim.dropped == {"malformed": 0, "stale": 0, "duplicate": 0}
        assert nodes[1].session.dropped == dict.fromkeys(nodes[1].session.dropped, 0) and nodes[2].malformed == 0
        steps = [keys for kind, keys in events if kind == "step"]
        executed = [keys for kind, keys in events if kind == "executed"]
        assert len(steps) >= 16 and all([c for c, *_ in keys] == [0, 1, 2, 3] for keys in steps)
        assert [(c, e, t) for c, e, t, _ in steps[0]] == [(k, k, 0) for k in range(4)]
        answered = [[(c, e, t) for c, e, t, _ in keys] for keys in steps]
        assert executed == answered[:len(executed)] and len(executed) >= len(steps) - 1  # batch k answers batch k
        final = next(i for i, keys in enumerate(steps) if any(f for *_, f in keys))
        assert [(c, e, t) for c, e, t, _ in steps[final]] == [(k, k, 12) for k in range(4)]  # every copy ends at step 12
        assert [(c, e, t) for c, e, t, _ in steps[final + 1]] == [(k, 4 + k, 0) for k in range(4)]  # next episodes
        interventions = [keys for kind, keys in events if kind == "intervention"]
        assert interventions[final] == [] and interventions[0] == answered[0]  # final records are not decided
    finally:
        executor.shutdown()
        for node in (*nodes, tap):
            node.destroy_node()
        rclpy.try_shutdown(context=context)
