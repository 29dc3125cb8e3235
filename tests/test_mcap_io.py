"""Episode MCAP files follow rosbag2's conventions and round-trip."""
import json

import pytest
import yaml
from mcap.reader import make_reader

from safeplan_sim.mcap_io import EpisodeWriter, float_array, read_episode

TOPICS = {"/step": "std_msgs/msg/Float64MultiArray", "/intervention": "std_msgs/msg/String"}


def write_episode(path):
    with EpisodeWriter(path, TOPICS, {"task": "goal_nav", "seed": 3}) as writer:
        for t in range(3):
            writer.write("/step", float_array([0, t, 0.5, 0.1 * t]), 1_000 + t)
            writer.write("/intervention", {"data": json.dumps({"step": t})}, 1_000 + t)
    return path


def test_rosbag2_profile_schemas_channels_and_metadata_record(tmp_path):
    path = write_episode(tmp_path / "episode_0.mcap")
    with path.open("rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(TOPICS.values()) and all(s.encoding == "ros2msg" for s in schemas.values())
        assert "\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayLayout\n" in schemas["std_msgs/msg/Float64MultiArray"].data.decode()
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable" and qos[0]["depth"] == 1000
            assert "topic_type_hash" in channel.metadata
        records = {r.name: r.metadata for r in reader.iter_metadata()}
    bag = yaml.safe_load(records["rosbag2"]["serialized_metadata"])
    assert bag["version"] == 9 and bag["storage_identifier"] == "mcap" and bag["ros_distro"] == "jazzy"
    assert bag["message_count"] == 6 and bag["duration"] == {"nanoseconds": 2}
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]} == {"/step": 3, "/intervention": 3}
    assert bag["custom_data"] == {"task": "goal_nav", "seed": "3"}


def test_round_trip_in_log_time_order(tmp_path):
    metadata, messages = read_episode(write_episode(tmp_path / "e.mcap"))
    messages = list(messages)
    assert [m.log_time_ns for m in messages] == [1000, 1000, 1001, 1001, 1002, 1002]
    steps = [m for m in messages if m.topic == "/step"]
    notes = [m for m in messages if m.topic == "/intervention"]
    assert list(steps[2].data.data) == pytest.approx([0, 2, 0.5, 0.2]) and steps[2].type == "std_msgs/msg/Float64MultiArray"
    assert [json.loads(m.data.data) for m in notes] == [{"step": 0}, {"step": 1}, {"step": 2}]


def test_rclpy_reads_the_recorded_cdr(tmp_path):
    """ROS 2's own deserializer decodes what we wrote (CDR alignment padding may differ, so bytes are not compared)."""
    rclpy_serialization = pytest.importorskip("rclpy.serialization")
    from std_msgs.msg import Float64MultiArray, String
    path = write_episode(tmp_path / "e.mcap")
    with path.open("rb") as stream:
        raw = {}
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            raw.setdefault(channel.topic, message.data)  # the first message of each topic
    assert list(rclpy_serialization.deserialize_message(raw["/step"], Float64MultiArray).data) == [0.0, 0.0, 0.5, 0.0]
    assert rclpy_serialization.deserialize_message(raw["/intervention"], String).data == json.dumps({"step": 0})


def test_a_failed_recording_leaves_no_file_and_bad_files_are_named(tmp_path):
    path = tmp_path / "broken.mcap"
    with pytest.raises(RuntimeError):
        with EpisodeWriter(path, TOPICS) as writer:
            writer.write("/step", float_array([1.0]), 1)
            raise RuntimeError("sim crashed")
    assert not path.exists() and not list(tmp_path.iterdir())
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap")
    with pytest.raises(ValueError, match="junk.mcap: not a readable MCAP episode"):
        read_episode(junk)
    with pytest.raises(ValueError, match="unsupported message type"):
        EpisodeWriter(tmp_path / "x.mcap", {"/a": "std_msgs/msg/Int8"})
