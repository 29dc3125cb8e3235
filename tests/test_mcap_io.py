"""Episode MCAP files follow rosbag2's conventions (typed safeplan_interfaces messages) and round-trip."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer

from safeplan_sim import mcap_io
from safeplan_sim.mcap_io import (ACTION, INTERVENTION, POLICY_INFO, STEP, ActionData, EpisodeWriter, OldLayoutError,
                                  PolicyInfoData, StepRecord, read_episode)

TOPICS = {"/step": STEP, "/proposed_action": ACTION, "/executed_action": ACTION, "/intervention": INTERVENTION,
          "/policy_info": POLICY_INFO}
SHARE = Path(sys.prefix) / "share"


def write_episode(path):
    with EpisodeWriter(path, TOPICS, {"task": "goal_nav", "seed": 3}) as writer:
        for t in range(3):
            writer.write("/step", StepRecord(0, t, 0.5, 0.1 * t, t == 2, False, np.arange(3.0), np.array([t, -t]), 0), 1_000 + t)
            writer.write("/proposed_action", ActionData(0, 0, t, np.array([1.0])), 1_000 + t)
            writer.write("/executed_action", ActionData(0, 0, t, np.array([4.0])), 1_000 + t)
    return path


def write_old_layout(path):
    """A file as the recorder wrote it before safeplan_interfaces (Float64MultiArray channels)."""
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="safeplan")
        schema = writer.register_schema("std_msgs/msg/Float64MultiArray", "ros2msg", b"float64[] data\n")
        channel = writer.register_channel("/step", "cdr", schema)
        writer.add_message(channel, log_time=1, data=b"\0\1\0\0" + b"\0" * 16, publish_time=1)
        writer.finish()
    return path


def test_rosbag2_profile_one_schema_per_type_channels_and_metadata_record(tmp_path):
    path = write_episode(tmp_path / "episode_0.mcap")
    with path.open("rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert len(summary.schemas) == 4 and set(schemas) == {STEP, ACTION, INTERVENTION, POLICY_INFO}  # 5 channels
        assert all(s.encoding == "ros2msg" for s in schemas.values())
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels["/proposed_action"].schema_id == channels["/executed_action"].schema_id == schemas[ACTION].id
        for channel in channels.values():
            assert channel.message_encoding == "cdr"
            qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable" and qos[0]["depth"] == 1000 and qos[0]["history"] == "keep_last"
        records = {r.name: r.metadata for r in reader.iter_metadata()}
    bag = yaml.safe_load(records["rosbag2"]["serialized_metadata"])
    assert bag["version"] == 9 and bag["storage_identifier"] == "mcap" and bag["ros_distro"] == "jazzy"
    assert bag["message_count"] == 9 and bag["duration"] == {"nanoseconds": 2}
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]} == {
        **dict.fromkeys(TOPICS, 3), "/intervention": 0, "/policy_info": 0}
    assert bag["custom_data"] == {"task": "goal_nav", "seed": "3"}


def test_schema_text_is_the_installed_msg_files_with_their_dependencies_as_rosbag2_writes_them(tmp_path):
    path = write_episode(tmp_path / "e.mcap")
    with path.open("rb") as stream:
        schemas = {s.name: s.data.decode() for s in make_reader(stream).get_summary().schemas.values()}
    rule = "=" * 80
    step = (SHARE / "safeplan_interfaces/msg/Step.msg").read_text()
    header = (SHARE / "std_msgs/msg/Header.msg").read_text()
    time = (SHARE / "builtin_interfaces/msg/Time.msg").read_text()
    assert schemas[STEP] == f"{step}\n{rule}\nMSG: std_msgs/Header\n{header}\n{rule}\nMSG: builtin_interfaces/Time\n{time}"
    assert schemas[ACTION] == (SHARE / "safeplan_interfaces/msg/Action.msg").read_text()  # no dependencies, comments kept
    assert "# An action for one task copy" in schemas[ACTION]


def test_topic_type_hash_is_the_installed_rihs01_hash(tmp_path):
    path = write_episode(tmp_path / "e.mcap")
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    for channel in summary.channels.values():
        type_name = summary.schemas[channel.schema_id].name
        installed = json.loads((SHARE / f"safeplan_interfaces/msg/{type_name.rsplit('/', 1)[-1]}.json").read_text())
        [entry] = [h for h in installed["type_hashes"] if h["type_name"] == type_name]
        assert channel.metadata["topic_type_hash"] == entry["hash_string"] and entry["hash_string"].startswith("RIHS01_")


def test_round_trip_in_log_time_order(tmp_path):
    metadata, messages = read_episode(write_episode(tmp_path / "e.mcap"))
    messages = list(messages)
    assert [m.log_time_ns for m in messages] == [1000] * 3 + [1001] * 3 + [1002] * 3
    steps = [m.data for m in messages if m.topic == "/step"]
    assert steps[2].step == 2 and steps[2].cost == pytest.approx(0.2) and steps[2].terminated
    assert steps[2].obs.tolist() == [2.0, -2.0] and steps[2].feature.tolist() == [0.0, 1.0, 2.0]
    assert [m.data.action.tolist() for m in messages if m.topic == "/executed_action"] == [[4.0]] * 3


def test_rclpy_and_mcap_ros2_read_the_recorded_cdr(tmp_path):
    """ROS 2's own deserializer and mcap-ros2-support's decoder read what we wrote (padding bytes may differ)."""
    rclpy_serialization = pytest.importorskip("rclpy.serialization")
    from mcap_ros2.decoder import DecoderFactory
    from safeplan_interfaces.msg import Step
    path = write_episode(tmp_path / "e.mcap")
    with path.open("rb") as stream:
        decoded = [(c.topic, d) for _, c, _m, d in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    with path.open("rb") as stream:
        raw = [(c.topic, m.data) for _, c, m in make_reader(stream).iter_messages(log_time_order=True)]
    last_step = [m for t, m in decoded if t == "/step"][-1]
    assert last_step.step == 2 and list(last_step.observation) == [2.0, -2.0] and last_step.terminated
    first = rclpy_serialization.deserialize_message([d for t, d in raw if t == "/step"][0], Step)
    assert first.step == 0 and list(first.feature) == [0.0, 1.0, 2.0] and first.cost == 0.0


def test_rclpy_bytes_decode_exactly():
    serialize = pytest.importorskip("rclpy.serialization").serialize_message
    from safeplan_interfaces.msg import Intervention, PolicyInfo, Step
    s = Step(copy=3, episode=19, step=7, reward=0.25, cost=0.5, truncated=True, feature=[1.0, 2.0], observation=[3.0])
    s.header.stamp.sec, s.header.stamp.nanosec = 5, 7
    decoded = mcap_io.decode_step(serialize(s))
    assert decoded[:6] == (19, 7, 0.25, 0.5, False, True) and (decoded.copy, decoded.stamp_ns) == (3, 5_000_000_007)
    i = mcap_io.decode_intervention(serialize(Intervention(copy=1, episode=2, step=3, reason=2, cluster=-1, candidates=4,
                                                           proposed=[1.0], executed=[2.0])))
    assert i[:6] == (1, 2, 3, 2, -1, 4) and i.proposed.tolist() == [1.0] and i.executed.tolist() == [2.0]
    assert mcap_io.decode_policy_info(serialize(PolicyInfo(copy=1, episode=2, step=3, log_prob=-1.5, value=0.25,
                                                           cost_value=0.5, policy_version=4))) == (1, 2, 3, -1.5, 0.25, 0.5, 4)


def test_intervention_plan_fields_match_rclpy_bytes_exactly():
    serialization = pytest.importorskip("rclpy.serialization")
    serialize = serialization.serialize_message
    from safeplan_interfaces.msg import Intervention
    for proposed, executed in (([1.0], [2.0]), ([], []), ([0.5, -0.5], [])):
        msg = Intervention(copy=1, episode=2, step=3, reason=5, cluster=0, candidates=2, proposed=proposed,
                           executed=executed, plan_id=7, plan_step=2)
        data = mcap_io.InterventionData(1, 2, 3, 5, 0, 2, np.array(proposed), np.array(executed), 7, 2)
        ours = mcap_io.encode_intervention(data)
        # byte equality would compare padding, which rclpy leaves uninitialised: each side reads the other's instead
        mine = serialization.deserialize_message(ours, Intervention)  # rclpy reads what the encoder writes
        assert (mine.copy, mine.episode, mine.step, mine.reason, mine.cluster, mine.candidates, mine.plan_id,
                mine.plan_step) == (1, 2, 3, 5, 0, 2, 7, 2)
        assert list(mine.proposed) == proposed and list(mine.executed) == executed
        back = mcap_io.decode_intervention(serialize(msg))
        assert back[:6] == (1, 2, 3, 5, 0, 2) and (back.plan_id, back.plan_step) == (7, 2)
        assert back.proposed.tolist() == proposed and back.executed.tolist() == executed
    default = mcap_io.InterventionData(0, 0, 0, 2, 1, 3, np.array([1.0]), np.array([2.0]))
    assert mcap_io.decode_intervention(mcap_io.encode_intervention(default))[-2:] == (-1, -1)
    assert mcap_io.REASON_NAMES[5] == "plan_step"
    # an Intervention recorded before plan_id / plan_step (its file's schema has neither): both read as -1,
    # whatever padding follows executed
    old = mcap_io.encode_intervention(default)[:-8] + b"c.so\x00\xdc\xb3\x93"
    assert mcap_io.decode_intervention(old, plan_fields=False)[-2:] == (-1, -1)
    raw = mcap_io.RawMessage("/intervention", mcap_io.INTERVENTION, 0, old, 0, plan_fields=False)
    assert mcap_io.decode_message("old.mcap", raw)[:6] == (0, 0, 0, 2, 1, 3)
    with pytest.raises(ValueError, match="plan_id and plan_step must both be -1 or both >= 0, got -1, 4"):
        mcap_io.decode_intervention(mcap_io.encode_intervention(default._replace(plan_step=4)))


def test_invalid_values_are_refused_by_field():
    good = StepRecord(0, 0, 0.0, 0.5, False, False, np.zeros(2), np.zeros(1), 0)
    for bad, field in ((good._replace(cost=1.5), "cost must be in"), (good._replace(reward=float("nan")), "finite"),
                       (good._replace(obs=np.array([np.inf])), "observation must be finite")):
        with pytest.raises(ValueError, match=field):
            mcap_io.decode_step(mcap_io.encode_step(bad))
    with pytest.raises(ValueError, match="ends early"):
        mcap_io.decode_step(mcap_io.encode_step(good)[:20])


def test_a_failed_recording_leaves_no_file_and_bad_files_are_named(tmp_path):
    path = tmp_path / "broken.mcap"
    with pytest.raises(RuntimeError):
        with EpisodeWriter(path, TOPICS) as writer:
            writer.write("/proposed_action", ActionData(0, 0, 0, np.array([1.0])), 1)
            raise RuntimeError("sim crashed")
    assert not path.exists() and not list(tmp_path.iterdir())
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap")
    with pytest.raises(ValueError, match="junk.mcap: not a readable MCAP episode"):
        read_episode(junk)
    with pytest.raises(ValueError, match="unsupported message type"):
        EpisodeWriter(tmp_path / "x.mcap", {"/a": "std_msgs/msg/Int8"})


def test_an_old_layout_file_is_refused_in_one_line_naming_it(tmp_path):
    old = write_old_layout(tmp_path / "episode_000000.mcap")
    with pytest.raises(OldLayoutError) as error:
        read_episode(old)
    assert str(error.value).startswith(f"{old}: recorded in the old std_msgs/Float64MultiArray layout")
    assert "\n" not in str(error.value)
