"""ROS 2 policy node: thin glue over PolicyRunner.

Subscribes ``step``; for every non-final record publishes ``proposed_action``
([episode, step, a...], the layout the shield takes) and ``policy_info`` ([episode,
step, log-prob, V, V_c, policy version], what training needs; the version is the
checkpoint's epoch, so a learner can tell which policy acted). A std_msgs/String on
``checkpoint_announce`` naming a checkpoint file hot-reloads the weights.
"""
from __future__ import annotations

import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

from safeplan_shield.node_main import run_node
from safeplan_shield.node_util import declare
from safeplan_shield.wire import QUEUE_DEPTH, unpack_step

from .policy_runner import PolicyRunner

# The learner's announce QoS: reliable, transient local, depth 1 (a late joiner gets the latest).
ANNOUNCE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class PolicyNode(Node):
    def __init__(self, **node_options):
        super().__init__("policy_node", **node_options)
        for name, default, text in (("task", "goal_nav", "task short name or id"), ("seed", 0, "sampling seed"),
                                    ("checkpoint", "", "checkpoint.pt to start from ('' = fresh weights)")):
            declare(self, name, default, text, True)
        self.runner = PolicyRunner(self.get_parameter("task").value, self.get_parameter("seed").value)
        if self.get_parameter("checkpoint").value:
            self.runner.load(self.get_parameter("checkpoint").value)
        self._proposed = self.create_publisher(Float64MultiArray, "proposed_action", QUEUE_DEPTH)
        self._info = self.create_publisher(Float64MultiArray, "policy_info", QUEUE_DEPTH)
        self.create_subscription(Float64MultiArray, "step", self._on_step, QUEUE_DEPTH)
        self.create_subscription(String, "checkpoint_announce", self._on_checkpoint, ANNOUNCE_QOS)
        self.malformed = 0
        self.get_logger().info(f"policy ready for {self.get_parameter('task').value}")

    def _on_step(self, msg: Float64MultiArray) -> None:
        try:
            record = unpack_step(msg.data, self.runner.feature_dim)
            if record.terminated or record.truncated:
                return
            action, logp, v, vc = self.runner.act(record.obs)
        except ValueError as error:
            self.malformed += 1
            self.get_logger().warning(f"dropped step: {error}")
            return
        header = [float(record.episode), float(record.step)]
        self._proposed.publish(Float64MultiArray(data=header + action.tolist()))
        self._info.publish(Float64MultiArray(data=header + [logp, v, vc, float(self.runner.version)]))

    def _on_checkpoint(self, msg: String) -> None:
        if self.runner.checkpoint is not None and str(self.runner.checkpoint) == msg.data:
            return  # already acting with it (the announce is latched)
        try:
            self.runner.load(msg.data)
        except ValueError as error:
            self.get_logger().error(str(error))  # keep acting with the previous weights
            return
        self.get_logger().info(f"reloaded {msg.data}")


def main(args=None) -> int:
    return run_node(PolicyNode, "policy_node", args)

if __name__ == "__main__":
    sys.exit(main())
