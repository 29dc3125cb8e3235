"""ROS 2 recorder node: thin glue over EpisodeRecorder, one MCAP file per episode.

Subscribes ``step``, ``proposed_action``, ``executed_action`` (Float64MultiArray) and
``intervention`` (String); all remap with ``--ros-args -r``. Files go to the ``folder``
parameter and are finished on shutdown.
"""
from __future__ import annotations

import sys

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from safeplan_shield.node_main import run_node
from safeplan_shield.node_util import declare
from safeplan_shield.wire import QUEUE_DEPTH

from .recorder import TOPIC_TYPES, EpisodeRecorder


class RecorderNode(Node):
    def __init__(self, **node_options):
        super().__init__("recorder_node", **node_options)
        declare(self, "folder", "episodes", "output folder", True)
        for name, default, text, limits in (("task", "", "task name stored in each file", None),
                                            ("seed", 0, "the sim's seed, stored so `safeplan replay --verify` can re-simulate", None),
                                            ("copies", 1, "the sim's copies K, stored with the seed", (1, None))):
            declare(self, name, default, text, True, limits)
        topics = {name: self.resolve_topic_name(name) for name in TOPIC_TYPES}
        custom = {name: self.get_parameter(name).value for name in ("task", "seed", "copies")}
        self.recorder = EpisodeRecorder(self.get_parameter("folder").value, {topics[n]: t for n, t in TOPIC_TYPES.items()},
                                        custom)
        for name, type_name in TOPIC_TYPES.items():
            topic = topics[name]
            # raw=True: the serialised CDR bytes are stored as they came (no decode / re-encode)
            if type_name.endswith("String"):
                self.create_subscription(String, name, lambda m, t=topic: self.recorder.add_text_cdr(t, m, self._now()),
                                         QUEUE_DEPTH, raw=True)
            else:
                self.create_subscription(Float64MultiArray, name,
                                         lambda m, t=topic: self.recorder.add_array_cdr(t, m, self._now()), QUEUE_DEPTH, raw=True)
        self.create_timer(0.1, lambda: self.recorder.close_ended(self._now()))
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
