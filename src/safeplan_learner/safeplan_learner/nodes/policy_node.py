"""ROS 2 policy node: thin glue over PolicyRunner.

Subscribes ``step`` (StepBatch); answers each batch with one forward pass over its K
observations, publishing one ``proposed_action`` (ActionBatch, entry k answering
steps[k]) and one ``policy_info`` (PolicyInfoBatch: log-prob, V, V_c and the policy
version per copy, what training needs; the version is the checkpoint's epoch, so a learner
can tell which policy acted). A final record's entry is answered too (the batch must be
complete; the sim does not apply it). A malformed batch (wrong order, wrong sizes,
non-finite values) is counted in ``malformed`` and never answered; so is a batch whose
records do not follow their copy's last one (``safeplan_shield.core.step_order.StepOrder``: a
re-sent step, ``replayed_step``, or an older / skipped-ahead one, ``out_of_order_step``),
counted by cause in ``dropped``.

Checkpoints are data, never code (``learning.checkpoint_trust``). A std_msgs/String on
``checkpoint_announce`` holding ``{"path": ..., "sha256": ..., "epoch": N}`` hot-reloads the
weights when the file is a regular file of at most ``max_checkpoint_bytes`` bytes inside
``checkpoint_dir`` (no ``..``, no symlink), its SHA-256 is the announced one, and it loads
weights_only with this task's networks. ``checkpoint_dir`` '' means the folder of the
``checkpoint`` parameter (the graph's learner/checkpoints); with neither set every announce
is refused ('no_checkpoint_dir'): a standalone node never trusts a folder nobody named.
Anything else is refused with one log line naming the cause (path shortened), counted by
cause, and changes nothing: the policy keeps acting with its current weights. The counts
(and ``malformed``, ``dropped``) are on ``/diagnostics`` every ``diagnostics_period`` s.
"""
from __future__ import annotations

import sys

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from safeplan_interfaces.msg import ActionBatch, PolicyInfoBatch, StepBatch
from std_msgs.msg import String

from safeplan_shield.nodes.bound_topics import BOUND_CAUSES, BoundSubscription
from safeplan_shield.nodes.node_main import run_node
from safeplan_shield.nodes.node_util import DIAGNOSTICS_DEPTH, DIAGNOSTICS_TOPIC, declare, diagnostic_array
from safeplan_shield.core.step_order import ORDER_CAUSES, StepOrder
from safeplan_shield.messaging.cdr import encode_action_batch, encode_policy_info_batch
from safeplan_shield.messaging.messages import (QUEUE_DEPTH, ActionRecord, PolicyInfoRecord, step_batch_max_bytes,
                                      step_batch_records)

from ..learning.checkpoint_trust import DEFAULT_MAX_ANNOUNCED_BYTES, CheckpointGate, CheckpointRefused, shown
from ..recorded.policy_runner import PolicyRunner

# The learner's announce QoS: reliable, transient local, depth 1 (a late joiner gets the latest).
ANNOUNCE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


# Observations and features with entries beyond this are refused (huge finite inputs overflow the
# networks into NaN), and an answer with a non-finite log-prob or value is never published.
MAX_ABS_INPUT = 1e6
MAX_COPIES = 256  # the step batch size bound (in bytes) allows this many copies; K itself is fixed by the first batch
MAX_ANNOUNCE_BYTES = 8192  # a checkpoint announce is a small JSON object
DROP_CAUSES = (*ORDER_CAUSES, "out_of_bounds", "non_finite_output", "wrong_copies")


class OrderError(ValueError):
    """A step batch out of order (its cause, counted in ``PolicyNode.dropped``)."""


class PolicyNode(Node):
    def __init__(self, **node_options):
        super().__init__("policy_node", **node_options)
        for name, default, text, limits in (
                ("task", "goal_nav", "task short name or id", None), ("seed", 0, "sampling seed", None),
                ("checkpoint", "", "checkpoint.pt to start from ('' = fresh weights)", None),
                ("checkpoint_dir", "", "the only folder announced checkpoints are loaded from ('' = the checkpoint "
                 "parameter's folder; with neither, every announce is refused)", None),
                ("max_checkpoint_bytes", DEFAULT_MAX_ANNOUNCED_BYTES, "larger checkpoint files are refused", (1, None)),
                ("diagnostics_period", 1.0, "seconds between /diagnostics reports (0 = off)", (0.0, None))):
            declare(self, name, default, text, True, limits)
        declare(self, "hardware_id", "", "hardware_id of the /diagnostics status ('' = the namespace, or 'safeplan')")
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        self.runner = PolicyRunner(value("task"), value("seed"))
        if value("checkpoint"):
            self.runner.load(value("checkpoint"), value("max_checkpoint_bytes"))
        folder = value("checkpoint_dir") or (self.runner.checkpoint.parent if self.runner.checkpoint else None)
        self.checkpoints = CheckpointGate(folder, value("max_checkpoint_bytes"))
        self.checkpoints.current = self.runner.sha256
        if folder is None:
            self.get_logger().warning("no checkpoint_dir (nor checkpoint): every checkpoint announce will be refused")
        self._proposed = self.create_publisher(ActionBatch, "proposed_action", QUEUE_DEPTH)
        self._info = self.create_publisher(PolicyInfoBatch, "policy_info", QUEUE_DEPTH)
        # each bound to its first DDS writer (the sim; the learner): a second writer is refused (docs/security.md)
        self.bound = {
            "step": BoundSubscription(self, StepBatch, "step", self._on_step, QUEUE_DEPTH,
                                      step_batch_max_bytes(MAX_COPIES, self.runner.feature_dim, self.runner.obs_dim),
                                      on_rebind=lambda _: self.order.rebind(), decode=False),  # read by messaging/cdr.py
            "checkpoint_announce": BoundSubscription(self, String, "checkpoint_announce", self._on_checkpoint, ANNOUNCE_QOS,
                                                     MAX_ANNOUNCE_BYTES)}
        self.malformed = 0
        self.order = StepOrder()  # episode ids only increase per copy (the policy does not know K)
        self.dropped = dict.fromkeys(DROP_CAUSES, 0)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        if value("diagnostics_period") > 0:
            self.create_timer(value("diagnostics_period"), self.publish_diagnostics)
        self.get_logger().info(f"policy ready for {value('task')}"
                               + (f", checkpoints from {shown(folder)}" if folder is not None else ""))

    def answer(self, msg) -> tuple[list[ActionRecord], list[PolicyInfoRecord]]:
        """The proposals and policy info for one StepBatch (a message or its CDR bytes); ValueError when it is malformed."""
        records = step_batch_records(msg, self.runner.feature_dim, obs_dim=self.runner.obs_dim)
        if not records:
            raise ValueError("step batch holds no copies")
        cause = self.order.check(records)
        if self.order.last and len(records) != len(self.order.last):
            cause = "wrong_copies"  # K is fixed by the first batch answered (the sim's copies)
        elif any(np.abs(r.obs).max(initial=0.0) > MAX_ABS_INPUT or np.abs(r.feature).max(initial=0.0) > MAX_ABS_INPUT
               for r in records):
            cause = "out_of_bounds"
        if cause is not None:
            self.dropped[cause] += 1
            raise OrderError(cause)
        self.order.accept(records)
        actions, logp, v, vc = self.runner.act_batch([r.obs for r in records])
        if not all(np.isfinite(np.asarray(x, dtype=np.float64)).all() for x in (actions, logp, v, vc)):
            self.dropped["non_finite_output"] += 1
            raise OrderError("non_finite_output")
        version = self.runner.version
        return ([ActionRecord(r.episode, r.step, a, r.copy) for r, a in zip(records, actions)],
                [PolicyInfoRecord(r.episode, r.step, float(lp), float(vv), float(c), version, r.copy)
                 for r, lp, vv, c in zip(records, logp, v, vc)])

    def _on_step(self, msg) -> None:
        try:
            actions, infos = self.answer(msg)
        except OrderError as error:
            self.get_logger().warning(f"dropped step batch: {error}", throttle_duration_sec=5.0)
            return
        except ValueError as error:
            self.malformed += 1
            self.get_logger().warning(f"dropped step batch: {error}", throttle_duration_sec=5.0)
            return
        stamp_ns = self.get_clock().now().nanoseconds  # both written as CDR directly (messaging/cdr.py)
        self._proposed.publish(encode_action_batch(actions, stamp_ns))
        self._info.publish(encode_policy_info_batch(infos, stamp_ns))

    def _on_checkpoint(self, msg: String) -> None:
        try:
            ref = self.checkpoints.receive(msg.data, self.runner.load_state)
        except CheckpointRefused as refusal:
            self.get_logger().error(str(refusal), throttle_duration_sec=1.0)  # keep acting with the current weights
            return
        if ref is not None:
            self.get_logger().info(f"reloaded epoch {ref.epoch} from {shown(ref.path)}")

    def report(self) -> tuple[bool, str, dict]:
        """(warn, message, values) of the /diagnostics status: WARN once any checkpoint was refused."""
        refused = sum(self.checkpoints.refused.values())
        transport = {f"refused_{c}": sum(b.refused[c] for b in self.bound.values()) for c in BOUND_CAUSES}
        values = {"policy_version": self.runner.version, "malformed": self.malformed,
                  **{f"dropped_{cause}": n for cause, n in self.dropped.items()}, **self.checkpoints.report(),
                  **transport, "step_publisher": self.bound["step"].binding.describe(),
                  "announce_publisher": self.bound["checkpoint_announce"].binding.describe()}
        message = (f"{refused} checkpoints refused, latest: {self.checkpoints.last_refusal}" if refused
                   else f"acting with epoch {self.runner.version}")
        if sum(transport.values()):
            message += f"; {sum(transport.values())} messages refused by the publisher checks"
        return bool(refused) or bool(sum(transport.values())), message, values

    def publish_diagnostics(self) -> None:
        warn, message, values = self.report()
        self._diagnostics.publish(diagnostic_array(self, f"{self.get_fully_qualified_name()}: policy", warn, message, values))


def main(args=None) -> int:
    return run_node(PolicyNode, "policy_node", args)

if __name__ == "__main__":
    sys.exit(main())
