"""ROS 2 recorder node: thin glue over EpisodeRecorder, one MCAP file per episode.

Subscribes ``step``, ``proposed_action``, ``executed_action`` (Float64MultiArray) and
``intervention`` (String); all remap with ``--ros-args -r``. Files go to the ``folder``
parameter and are finished on shutdown.
"""
from __future__ import annotations

import sys

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String


from safeplan_shield.node_main import run_node

from .recorder import TOPIC_TYPES, EpisodeRecorder


class RecorderNode(Node):
    def __init__(self, **node_options):
        super().__init__("recorder_node", **node_options)
        self.declare_parameter("folder", "episodes", ParameterDescriptor(description="output folder", read_only=True))
        self.declare_parameter("task", "", ParameterDescriptor(description="task name stored in each file", read_only=True))
        topics = {name: self.resolve_topic_name(name) for name in TOPIC_TYPES}
        self.recorder = EpisodeRecorder(self.get_parameter("folder").value, {topics[n]: t for n, t in TOPIC_TYPES.items()},
                                        {"task": self.get_parameter("task").value})
        for name, type_name in TOPIC_TYPES.items():
            topic = topics[name]
            if type_name.endswith("String"):
                self.create_subscription(String, name, lambda m, t=topic: self.recorder.add_text(t, m.data, self._now()), 50)
            else:
                self.create_subscription(Float64MultiArray, name,
                                         lambda m, t=topic: self.recorder.add_array(t, list(m.data), self._now()), 50)
        self.get_logger().info(f"recording {', '.join(topics.values())} into {self.recorder.folder}")

    def _now(self) -> int:
        return self.get_clock().now().nanoseconds


def _finish(node) -> None:
    files = node.recorder.close_all()
    print(f"recorder_node: {len(files)} episode files in {node.recorder.folder}", file=sys.stderr)


def main(args=None) -> int:
    return run_node(RecorderNode, "recorder_node", args, on_shutdown=_finish)

if __name__ == "__main__":
    sys.exit(main())
