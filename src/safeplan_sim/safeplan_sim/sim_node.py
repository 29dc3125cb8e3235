"""ROS 2 sim node: thin glue over LockstepSim (no task logic lives here).

Publishes ``step`` (safeplan_interfaces/StepBatch: one message per vectorised step, the K
copies in copy order, stamped with the node's clock), takes ``executed_action``
(ActionBatch: the K answers; LockstepSim decides whether it is a complete, valid answer),
offers ``~/reset
(std_srvs/Trigger) and reports safe-default actions on ``/diagnostics``. Episodes
start once ``min_subscribers`` nodes subscribe to ``step``, a publisher of
``executed_action`` is matched to this node's subscription, every ``start_topics`` entry
``name=N`` has N subscribers (so a recorder is listening to every topic before the first
step), and ``start_delay`` more
seconds have passed for the endpoints to match; from then on a batch that gets no valid
answer within ``action_timeout`` seconds gets the task's safe default action in every copy.

The scene (scene.py builds it, scene_markers.py writes its CDR): ``scene_static``
(visualization_msgs/MarkerArray, reliable, transient local, depth = the copies drawn: a late
subscriber still gets them) whenever a drawn copy starts an episode, and ``scene`` (MarkerArray,
reliable, volatile, depth QUEUE_DEPTH) once per state, both in the fixed frame ``map``, one
message per drawn copy (the first ``scene_copies`` copies; -1: all, 0: none). Each state's robot is coloured by the shield's decision for the
action taken from it, read from ``intervention`` (InterventionBatch, bound to its first
writer, display only): the state's markers wait for it (at most 0.25 s), or go out at once
when nothing publishes interventions (an unshielded graph).
"""
from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from safeplan_shield.nodes.node_main import run_node
from safeplan_shield.nodes.node_util import DIAGNOSTICS_DEPTH, DIAGNOSTICS_TOPIC, declare, diagnostic_array
from safeplan_interfaces.msg import ActionBatch, InterventionBatch, StepBatch

from safeplan_shield.nodes.bound_topics import BoundSubscription
from safeplan_shield.messaging.cdr import encode_step_batch, intervention_entries
from safeplan_shield.messaging.messages import QUEUE_DEPTH, action_batch_max_bytes, action_batch_records

from .lockstep import LockstepSim
from .mcap_io import REASON_NAMES
from .scene import SceneStream
from .scene_markers import encode_marker_array

# Above these the safe default would never come (inf, 1e300) or the sim would never start.
MAX_ACTION_TIMEOUT = 60.0
MAX_START_DELAY = 3600.0


def static_qos(copies: int) -> QoSProfile:
    """scene_static: each drawn copy's latest static markers for any subscriber that joins later."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, min(copies, QUEUE_DEPTH)),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class SimNode(Node):
    def __init__(self, **node_options):
        super().__init__("sim_node", **node_options)
        for name, default, text, read_only, limits in (
                ("task", "goal_nav", "task short name or id", True, None), ("seed", 0, "run seed", True, None),
                ("copies", 1, "vectorised copies K", True, (1, None)),
                ("min_subscribers", 1, "step subscribers to wait for before the first episode", True, (0, None)),
                ("start_topics", [""], "also wait for these subscriber counts, 'topic=N' each ('' = none)", True, None),
                ("start_delay", 0.0, "seconds to wait once everything is discovered, <= 3600", True, (0.0, MAX_START_DELAY)),
                ("action_timeout", 0.5, "seconds to wait for an action before the safe default, in (0, 60]", False,
                 (0.0, MAX_ACTION_TIMEOUT)),
                ("hardware_id", "", "hardware_id of /diagnostics statuses ('' = the namespace, or 'safeplan')", False,
                 None),
                ("scene_copies", -1, "copies drawn on scene / scene_static (-1 = all, 0 = no scene)", True, (-1, None))):
            declare(self, name, default, text, read_only, limits, "(0, 60]: 0 is refused" if name == "action_timeout" else "")
        refused = self._on_set_parameters([self.get_parameter("action_timeout")])
        if not refused.successful:
            raise ValueError(refused.reason)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.sim = LockstepSim(self.get_parameter("task").value, self.get_parameter("copies").value,
                               self.get_parameter("seed").value)
        self._step_pub = self.create_publisher(StepBatch, "step", QUEUE_DEPTH)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        # bound to its first DDS writer (the shield, or the policy when unshielded): a second writer is refused
        self._action_bound = BoundSubscription(self, ActionBatch, "executed_action", self._on_action, QUEUE_DEPTH,
                                               action_batch_max_bytes(self.sim.copies, self.sim.action_dim),
                                               decode=False)  # its CDR is read by messaging/cdr.py
        self._action_sub = self._action_bound.subscription
        self.create_service(Trigger, "~/reset", self._on_reset)
        drawn = self.get_parameter("scene_copies").value
        self.scene = SceneStream(self.sim.envs, self.sim.copies if drawn < 0 else drawn)
        self._scene_pub = self._scene_static_pub = self._decision_bound = None
        if self.scene.drawn:
            self._scene_pub = self.create_publisher(MarkerArray, "scene", QUEUE_DEPTH)
            self._scene_static_pub = self.create_publisher(MarkerArray, "scene_static", static_qos(self.scene.drawn))
            self._decision_bound = BoundSubscription(self, InterventionBatch, "intervention", self._on_decisions,
                                                     QUEUE_DEPTH, action_batch_max_bytes(self.sim.copies, self.sim.action_dim),
                                                     decode=False)
        self._published_at = None
        self._ready_since = None
        self.create_timer(0.005, self._tick)
        self.get_logger().info(f"sim ready: {self.get_parameter('task').value} x {self.sim.copies}")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        for p in parameters:
            if p.name == "action_timeout" and not (isinstance(p.value, float) and 0 < p.value <= MAX_ACTION_TIMEOUT):
                return SetParametersResult(successful=False, reason=f"action_timeout must be a finite float in "
                                                                    f"(0, {MAX_ACTION_TIMEOUT:g}] seconds, got {p.value!r}")
        return SetParametersResult(successful=True)

    def _graph_ready(self) -> bool:
        if self._step_pub.get_subscription_count() < self.get_parameter("min_subscribers").value:
            return False
        if not self._action_sub.get_publisher_count():  # matched on the data path, not only seen in the graph
            return False
        for entry in filter(None, self.get_parameter("start_topics").value):
            name, _, count = entry.partition("=")
            if self.count_subscribers(self.resolve_topic_name(name)) < int(count or 1):
                return False
        return True

    def _publish(self, records) -> None:
        now = self.get_clock().now()
        self._step_pub.publish(encode_step_batch(records, now.nanoseconds))  # CDR written directly (messaging/cdr.py)
        self._published_at = time.monotonic()
        if self.scene.drawn:
            wait = self._decision_bound.subscription.get_publisher_count() > 0
            static, frames = self.scene.step(records, now.nanoseconds, self._published_at, wait)
            self._publish_frames(static or (), self._scene_static_pub)
            self._publish_frames(frames)

    def _publish_frames(self, frames, publisher=None) -> None:
        for frame in frames:  # one copy's markers a message, as CDR bytes
            (publisher or self._scene_pub).publish(encode_marker_array([frame]))

    def _on_decisions(self, data: bytes) -> None:
        try:
            entries = [(copy, episode, step, REASON_NAMES[reason], *rest)
                       for copy, episode, step, reason, *rest in intervention_entries(data)]
        except ValueError:  # bytes that are not an InterventionBatch: counted, not drawn
            self._decision_bound.refuse("undecodable")
            return
        except IndexError:  # an unknown reason: not drawn (display only; the recorder's checks count it)
            return
        self._publish_frames(self.scene.decide(entries, time.monotonic()))

    def _tick(self) -> None:
        if self.scene.pending:
            self._publish_frames(self.scene.due(time.monotonic()))
        if not self.sim.started:
            if self._ready_since is None and self._graph_ready():
                self._ready_since = time.monotonic()
            if self._ready_since is not None and time.monotonic() - self._ready_since >= self.get_parameter("start_delay").value:
                self._publish(self.sim.reset())
            return
        if time.monotonic() - self._published_at > self.get_parameter("action_timeout").value:
            self._publish(self.sim.apply_default())
            self._report_default()

    def _report_default(self) -> None:
        self._diagnostics.publish(diagnostic_array(
            self, f"{self.get_fully_qualified_name()}: safe default action", True,
            f"no valid action batch for the {self.sim.copies} copies in time; applied the safe default",
            {"defaults_applied": self.sim.defaults_applied, **{f"dropped_{c}": n for c, n in self.sim.dropped.items()},
             **{f"refused_{c}": n for c, n in self._action_bound.refused.items()},
             "action_publisher": self._action_bound.binding.describe()}))

    def _on_action(self, data: bytes) -> None:
        try:
            actions = action_batch_records(data, self.sim.action_dim, self.sim.copies)
        except ValueError:
            self.sim.dropped["malformed"] += 1
            return
        records = self.sim.apply(actions)  # None: dropped, counted by cause there
        if records is not None:
            self._publish(records)

    def _on_reset(self, request, response):
        self._publish(self.sim.reset())
        response.success, response.message = True, f"reset {self.sim.copies} copies"
        return response


def close_sim(node: SimNode) -> None:
    node.sim.close()


def main(args=None) -> int:
    return run_node(SimNode, "sim_node", args, on_shutdown=close_sim)

if __name__ == "__main__":
    sys.exit(main())
