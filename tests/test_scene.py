"""The sim's scene (issue 23 items 1-2): markers built from the task state, their CDR, the pairing with
the shield's decisions, the recorded scene read back by mcap-ros2-support alone, `safeplan replay`
republishing it, and the shipped Foxglove layouts' topics and message paths."""
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safeplan_sim.lockstep import LockstepSim
from safeplan_sim.mcap_io import (EPISODE_TOPICS, LAYOUT_METADATA, REASON_NAMES, SCENE_TOPICS, ActionData,
                                  InterventionData, message_definition, read_file)
from safeplan_sim.overlay import DECISION_COLOURS
from safeplan_sim.recorder import EpisodeRecorder
from safeplan_sim.registry import TASKS, foxglove_layout, task_parameters
from safeplan_sim.scene import FRAME_ID, SceneStream, copy_of_namespace
from safeplan_sim.scene_markers import encode_marker_array

REPO = Path(__file__).resolve().parents[1]
REPLACED = REASON_NAMES.index("replaced")


def rclpy_markers(frames):
    """The same markers built as rclpy messages, for comparison with encode_marker_array."""
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray
    markers = []
    for frame in frames:
        for s in frame.shapes:
            m = Marker(ns=s.ns, id=s.id, type=s.kind, action=Marker.ADD, text=s.text)
            m.header.frame_id = FRAME_ID
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(frame.stamp_ns, 1_000_000_000)
            p, o, c = m.pose.position, m.pose.orientation, m.color
            p.x, p.y, p.z = map(float, s.position)
            o.x, o.y, o.z, o.w = map(float, s.orientation)
            m.scale.x, m.scale.y, m.scale.z = map(float, s.scale)
            c.r, c.g, c.b, c.a = map(float, s.rgba)
            m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in s.points]
            markers.append(m)
    return MarkerArray(markers=markers)


@pytest.mark.parametrize("task", list(TASKS))
def test_markers_encode_as_rclpy_serialises_them(task):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray
    sim = LockstepSim(task, 2, 0)
    try:
        stream = SceneStream(sim.envs, 2)
        static, frames = stream.step(sim.reset(), 1_700_000_000_123_456_789, 0.0, wait=False)
        for part in (static, frames):
            decoded = deserialize_message(encode_marker_array(part), MarkerArray)
            reference = deserialize_message(serialize_message(rclpy_markers(part)), MarkerArray)
            assert decoded == reference  # field for field (rclpy leaves its padding bytes undefined)
            assert {m.header.frame_id for m in decoded.markers} == {"map"}
            assert {copy_of_namespace(m.ns) for m in decoded.markers} == {0, 1}
            for m in decoded.markers:
                values = [m.pose.position.x, m.pose.position.y, m.pose.position.z, m.scale.x, m.scale.y, m.scale.z]
                assert np.isfinite(values).all()
        labels = [m for m in deserialize_message(encode_marker_array(frames), MarkerArray).markers if m.ns.endswith("/label")]
        assert len(labels) == 2 and all(m.text.startswith("cost ") for m in labels)
    finally:
        sim.close()


def test_a_state_waits_for_its_decision_and_is_drawn_in_its_colour():
    sim = LockstepSim("goal_nav", 2, 0)
    try:
        stream = SceneStream(sim.envs, 2, timeout_s=0.25)
        records = sim.reset()
        static, ready = stream.step(records, 10, 0.0)
        assert static is not None and [f.stamp_ns for f in static] == [10, 10] and ready == []
        assert stream.decide([(0, 0, 0, "replaced", 3, 5, -1, -1)], 0.01) == []  # copy 1 still undecided
        frames = stream.decide([(1, 1, 0, "not_in_danger", -1, 0, -1, -1)], 0.01)
        assert [{copy_of_namespace(s.ns) for s in f.shapes} for f in frames] == [{0}, {1}]  # a message per copy
        shapes = [s for f in frames for s in f.shapes]
        robot = {s.ns: s for s in shapes if s.ns.endswith("/robot") and s.id == 0}
        assert robot["copy0/robot"].rgba[:3] == tuple(c / 255 for c in DECISION_COLOURS["replaced"])
        assert robot["copy1/robot"].rgba == SceneStream(sim.envs, 1).step(records, 1, 0, False)[1][0].shapes[0].rgba
        label = next(s for s in shapes if s.ns == "copy0/label")
        assert label.text.endswith("replaced, cluster 3, 5 candidates")
        assert stream.step(records, 20, 1.0)[1] == [] and stream.due(1.1) == [] and len(stream.due(1.3)) == 2
        assert stream.undecided == 1  # published after timeout_s without its decisions
        assert len(stream.step(records, 30, 2.0, wait=False)[1]) == 2  # no shield: drawn at once
    finally:
        sim.close()


def record_episode(folder, steps=12):
    """A goal_nav episode recorded by the recorder core with its scene, as recorder_node files it; every
    3rd state's action replaced by the shield."""
    sim = LockstepSim("goal_nav", 1, 0, overrides={"max_episode_steps": steps})
    topics = {**EPISODE_TOPICS, **{f"/{name}": kind for name, kind in SCENE_TOPICS.items()}}
    recorder = EpisodeRecorder(folder, topics, {"task": "goal_nav", "seed": 0, "copies": 1}, layout=foxglove_layout())
    stream = SceneStream(sim.envs, 1)
    from safeplan_shield.messaging.messages import ActionRecord
    records, stamp = sim.reset(), 1_000_000_000
    try:
        while True:
            record = records[0]._replace(stamp_ns=stamp)
            static, frames = stream.step([record], stamp, 0.0)
            for frame in frames:  # before its step record: it waits for it
                assert recorder.add_scene("/scene", encode_marker_array([frame]), stamp)
            if static is not None:
                assert recorder.add_scene("/scene_static", encode_marker_array(static), stamp)
            assert recorder.add_record("/step", record, stamp)
            if record.truncated or record.terminated:
                break
            reason = REPLACED if record.step % 3 == 0 else 0
            recorder.add_record("/executed_action", ActionData(0, record.episode, record.step, np.array([1.0])), stamp)
            recorder.add_record("/intervention", InterventionData(0, record.episode, record.step, reason, 2 if reason else -1,
                                                                  4 if reason else 0, np.array([0.0]), np.array([1.0])), stamp)
            for frame in stream.decide([(0, record.episode, record.step, REASON_NAMES[reason], 2 if reason else -1,
                                         4 if reason else 0, -1, -1)], 0.0):
                assert recorder.add_scene("/scene", encode_marker_array([frame]), stamp)
            records = sim.apply([ActionRecord(record.episode, record.step, np.array([1.0]), 0)])
            stamp += 40_000_000
        recorder.close_all()
    finally:
        sim.close()
    assert recorder.dropped == 0, recorder.last_refusal
    return folder / "episode_000000.mcap"


def test_the_recorded_scene_decodes_with_mcap_ros2_support_alone(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path = record_episode(tmp_path)
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        schemas = {s.name for s in reader.get_summary().schemas.values()}
        decoded = [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages(
            topics=["/scene", "/scene_static", "/step"])]
    assert "visualization_msgs/msg/MarkerArray" in schemas
    statics = [d for t, _, d in decoded if t == "/scene_static"]
    scenes = [d for t, _, d in decoded if t == "/scene"]
    steps = {(d.header.stamp.sec, d.header.stamp.nanosec): d for t, _, d in decoded if t == "/step"}
    assert len(statics) == 1 and len(scenes) == len(steps) == 13
    assert {m.ns for m in statics[0].markers} >= {"copy0/walls", "copy0/hazards", "copy0/legend"}
    for scene in scenes:
        stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in scene.markers}
        assert len(stamps) == 1 and stamps.pop() in steps  # filed with the step of its state
        robot = next(m for m in scene.markers if m.ns == "copy0/robot" and m.id == 0)
        label = next(m for m in scene.markers if m.ns == "copy0/label")
        step = steps[(scene.markers[0].header.stamp.sec, scene.markers[0].header.stamp.nanosec)].step
        if step % 3 == 0 and step < 12:
            assert (robot.color.r, robot.color.g, robot.color.b) == pytest.approx(
                [c / 255 for c in DECISION_COLOURS["replaced"]]) and "replaced, cluster 2, 4 candidates" in label.text
        elif step < 12:
            assert label.text.endswith("not_in_danger")
    file = read_file(path)  # safeplan's own readers keep the scene apart and still read the episode
    assert {m.topic for m in file.messages} == {"/step", "/executed_action", "/intervention"}
    assert {m.topic for m in file.scene} == {"/scene", "/scene_static"}


def test_replay_republishes_the_scene(tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import MarkerArray
    path = record_episode(tmp_path)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("scene_tap", context=context)
    got = {"/scene": [], "/scene_static": []}
    node.create_subscription(MarkerArray, "/scene", got["/scene"].append, 100)
    node.create_subscription(MarkerArray, "/scene_static", got["/scene_static"].append, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    process = subprocess.Popen([sys.executable, "-m", "safeplan_learner.commands.cli", "replay", str(path), "--fast",
                                "--delay", "5"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while (process.poll() is None or len(got["/scene"]) < 13) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        out, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert process.returncode == 0, err
    assert "on 5 topics" in out
    assert len(got["/scene"]) == 13 and len(got["/scene_static"]) == 1
    assert got["/scene_static"][0].markers[0].header.frame_id == "map"


# -- the Foxglove layouts ---------------------------------------------------------------------------------
def parse_schema(root: str, text: str) -> dict[str, dict[str, tuple[str, bool]]]:
    """A ros2msg schema text of type ``root`` -> {type: {field: (field type, is array)}} (``root`` under '')."""
    types, name = {}, root.replace("/msg/", "/")
    for block in re.split(r"\n=+\n", "\n" + text):
        lines = block.strip("\n").splitlines()
        if lines and lines[0].startswith("MSG: "):
            name, lines = lines[0][5:].strip(), lines[1:]
        fields = {}
        package = name.split("/")[0]
        for line in lines:
            line = line.split("#", 1)[0].strip()
            if not line or "=" in line.split()[1 if len(line.split()) > 1 else 0]:
                continue
            kind, field = line.split()[:2]
            array = "[" in kind
            kind = kind.split("[")[0]
            if "/" not in kind and kind not in PRIMITIVES:
                kind = f"{package}/{kind}"
            fields[field] = (kind.replace("/msg/", "/"), array)
        types[name] = fields
    types[""] = types[root.replace("/msg/", "/")]
    return types


PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
              "int64", "uint64", "string", "time", "duration"}


def resolve(types: dict, path: str) -> str:
    """The type a Foxglove message path (after the topic) reaches; AssertionError naming the part that does not."""
    kind = ""
    for part in filter(None, path.split(".")):
        match = re.fullmatch(r"(\w+)(\[[^\]]*\])?(\{[^}]*\})?", part)
        assert match, f"cannot parse {part!r} of {path!r}"
        field, index, condition = match.groups()
        fields = types[kind]
        assert field in fields, f"{path}: no field {field!r} in {kind or 'the message'} ({', '.join(fields)})"
        kind, array = fields[field]
        assert bool(index) == array, f"{path}: {field} is {'an array' if array else 'not an array'}"
        if condition:
            name = re.match(r"\{(\w+)==", condition).group(1)
            assert name in types[kind], f"{path}: filter field {name!r} not in {kind}"
    return kind


def layout_paths(layout: dict) -> list[str]:
    """Every topic or message path the layout's panels name (numeric plot values are reference lines)."""
    paths = []
    for config in layout["configById"].values():
        paths += list(config.get("topics", {}))
        paths += [p["value"] for p in config.get("paths", []) if not re.fullmatch(r"[-+0-9.eE]+", p["value"])]
        paths += [config[key] for key in ("topicPath", "topicToRender") if key in config]
    return paths


def check_layout(layout: dict, topic_schemas: dict[str, tuple[str, str]]) -> int:
    """``topic_schemas``: topic -> (schema name, ros2msg text)."""
    checked = 0
    for path in layout_paths(layout):
        topic = next((t for t in sorted(topic_schemas, key=len, reverse=True) if path == t or path.startswith(t + ".")), None)
        assert topic is not None, f"{path}: no such topic ({', '.join(topic_schemas)})"
        kind = resolve(parse_schema(*topic_schemas[topic]), path[len(topic):])
        if path != topic:
            assert kind in PRIMITIVES, f"{path} ends at {kind}, not a value"
        checked += 1
    return checked


def test_every_path_of_the_episode_layout_is_in_a_recorded_files_schemas(tmp_path):
    """Against the schema texts stored in a recorded file (read with mcap alone), with its topics as
    recorded, namespaced like the graph's (/robot0/...)."""
    from mcap.reader import make_reader
    path = record_episode(tmp_path)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        embedded = {m.name: m.metadata for m in reader.iter_metadata()}
    schemas = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data.decode())
               for c in summary.channels.values()}
    layout = json.loads(foxglove_layout("safeplan_episode"))
    assert check_layout(layout, {f"/robot0{t}": text for t, text in schemas.items()}) >= 6
    assert json.loads(embedded[LAYOUT_METADATA][""]) == layout  # the recorder embeds it in each file
    assert {"3D", "Plot", "StateTransitions", "RawMessages"} <= {i.split("!")[0] for i in layout["configById"]}
    panels = json.dumps(layout["layout"])
    assert all(panel in panels for panel in layout["configById"])  # every configured panel is placed


def test_every_path_of_the_live_layout_is_in_the_graphs_message_types():
    live = {"/robot0/step": "safeplan_interfaces/msg/StepBatch", "/robot0/intervention": "safeplan_interfaces/msg/InterventionBatch",
            "/robot0/scene": "visualization_msgs/msg/MarkerArray", "/robot0/scene_static": "visualization_msgs/msg/MarkerArray",
            "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}
    layout = json.loads(foxglove_layout("safeplan_live"))
    assert check_layout(layout, {topic: (kind, message_definition(kind)) for topic, kind in live.items()}) >= 7
    assert "DiagnosticSummary" in {i.split("!")[0] for i in layout["configById"]}


def test_the_layouts_c_hat_line_is_every_tasks_danger_threshold_and_they_are_installed_and_named():
    for name in ("safeplan_episode", "safeplan_live"):
        layout = json.loads((REPO / "config/foxglove" / f"{name}.json").read_text())
        lines = [float(p["value"]) for c in layout["configById"].values() for p in c.get("paths", [])
                 if re.fullmatch(r"[-+0-9.eE]+", p["value"])]
        assert lines and {task_parameters(task).get("danger_threshold", 0.5) for task in TASKS} == set(lines)
        assert f"config/foxglove/{name}.json" in (REPO / "README.md").read_text()
    assert 'glob("config/foxglove/*.json")' in (REPO / "src/safeplan_sim/setup.py").read_text()


def test_the_recorder_refuses_scene_bytes_that_are_not_one_copys_markers(tmp_path):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray
    from safeplan_sim.scene_markers import scene_key
    sim = LockstepSim("goal_nav", 2, 0)
    try:
        static, frames = SceneStream(sim.envs, 2).step(sim.reset(), 7_000_000_001, 0.0, wait=False)
    finally:
        sim.close()
    one = encode_marker_array([frames[1]])
    assert scene_key(one) == scene_key(serialize_message(deserialize_message(one, MarkerArray))) == (1, 7_000_000_001)
    topics = {**EPISODE_TOPICS, **{f"/{name}": kind for name, kind in SCENE_TOPICS.items()}}
    recorder = EpisodeRecorder(tmp_path, topics, {"task": "goal_nav", "copies": 2})
    for bad in (encode_marker_array(frames), one[:-3], one[:30], b"\x00\x01\x00\x00" + b"\xff" * 64, b""):
        assert not recorder.add_scene("/scene", bad, 1)
    assert recorder.refused["malformed"] == 5
    assert EpisodeRecorder(tmp_path / "one", topics, {"task": "goal_nav", "copies": 1}).add_scene("/scene", one, 1) is False
