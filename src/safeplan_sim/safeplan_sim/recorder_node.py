"""ROS 2 recorder node: thin glue over EpisodeRecorder, one MCAP file per episode.

Subscribes ``step`` (StepBatch), ``proposed_action`` and ``executed_action`` (ActionBatch),
``intervention`` (InterventionBatch) and ``policy_info`` (PolicyInfoBatch), all reliable,
volatile, keep last QUEUE_DEPTH; all remap with ``--ros-args -r``. Each batch is split by
copy: rclpy deserialises the batch and serialises each copy's Step / Action /
Intervention / PolicyInfo (both in C, several times faster than mcap-ros2's pure-Python
encoder), and the rclpy-free core stores those bytes in the copy's episode file. A batch
out of copy order (entries[k].copy != k) is dropped whole and counted. Files go to the
``folder`` parameter and are finished on shutdown.
"""
from __future__ import annotations

import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from safeplan_interfaces.msg import ActionBatch, InterventionBatch, PolicyInfoBatch, StepBatch

from safeplan_shield.messages import QUEUE_DEPTH
from safeplan_shield.node_main import run_node
from safeplan_shield.node_util import declare

from .recorder import TOPIC_TYPES, EpisodeRecorder

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
BATCHES = {"step": (StepBatch, "steps"), "proposed_action": (ActionBatch, "actions"),
           "executed_action": (ActionBatch, "actions"), "intervention": (InterventionBatch, "interventions"),
           "policy_info": (PolicyInfoBatch, "infos")}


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
        self.bad_batches = 0
        for name, (kind, field) in BATCHES.items():
            self.create_subscription(kind, name, self._on_batch(topics[name], field, name == "step"), QOS)
        self.create_timer(0.1, lambda: self.recorder.close_ended(self._now()))
        self.get_logger().info(f"recording {', '.join(topics.values())} into {self.recorder.folder}")

    def _on_batch(self, topic: str, field: str, steps: bool):
        add = self.recorder.add

        def on_batch(batch) -> None:
            now = self._now()
            items = getattr(batch, field)
            if any(item.copy != k for k, item in enumerate(items)):
                self.bad_batches += 1
                self.get_logger().warning(f"{topic}: batch out of copy order, dropped", throttle_duration_sec=5.0)
                return
            gaps = self.recorder.gaps
            for item in items:
                add(topic, item.copy, item.episode, item.step, serialize_message(item), now,
                    steps and (item.terminated or item.truncated))
            if self.recorder.gaps != gaps:
                self.get_logger().warning(f"{topic}: step records missing: {self.recorder.last_gap}",
                                          throttle_duration_sec=5.0)
        return on_batch

    def _now(self) -> int:
        return self.get_clock().now().nanoseconds


def _finish(node) -> None:
    files = node.recorder.close_all()
    print(f"recorder_node: {len(files)} episode files in {node.recorder.folder} ({node.recorder.dropped} messages "
          f"dropped, {node.recorder.gaps} step gaps, {node.bad_batches} bad batches)", file=sys.stderr)


def main(args=None) -> int:
    return run_node(RecorderNode, "recorder_node", args, on_shutdown=_finish)

if __name__ == "__main__":
    sys.exit(main())
