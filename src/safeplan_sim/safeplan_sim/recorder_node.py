"""ROS 2 recorder node: thin glue over EpisodeRecorder, one MCAP file per episode.

Subscribes ``step`` (StepBatch), ``proposed_action`` and ``executed_action`` (ActionBatch),
``intervention`` (InterventionBatch) and ``policy_info`` (PolicyInfoBatch), all reliable,
volatile, keep last QUEUE_DEPTH; all remap with ``--ros-args -r``. Each batch arrives as
CDR bytes and is split by copy without decoding (messaging/cdr.split_batch: each entry becomes
its own Step / Action / Intervention / PolicyInfo message, re-aligned where its offset needs it),
and the rclpy-free core validates and stores those bytes in the copy's episode file. A batch
whose bytes are not a well-formed batch is refused as ``undecodable`` by the transport checks; one
out of copy order (entries[k].copy != k) is dropped whole and counted. Files go to the
``folder`` parameter and are finished on shutdown.

The core validates every message with the nodes' and readers' rules and the sizes of
``task`` (record_checks.check_message: NaN, a 7-value feature, reason 99 ... are dropped
and counted, the episode they came in stays recorded and trainable), opens files only for
episode ids in the sim's sequence of ``copies`` (junk or future ids create no file), and
bounds what any input can do (``max_open_episodes``, ``idle_timeout_s``; see recorder.py).
Every refused message is counted by cause, logged (throttled), reported on ``/diagnostics``
every ``diagnostics_period`` seconds (WARN once anything was refused; ``refused_<cause>``
for every cause; header stamp, ``hardware_id``) and in the shutdown summary. No message,
file or full disk makes the node exit.

It also records the sim's scene: ``scene`` (visualization_msgs/MarkerArray, reliable, volatile)
and ``scene_static`` (reliable, transient local, one per copy), each bound to its first writer
and at most 1 MiB a message. Each message is one copy's markers of one state; its CDR is stored
as it came (rclpy never decodes it here: a MarkerArray costs ~2 ms to decode in Python), filed by
the core after it walks the bytes (recorder.py, ``add_scene``). Every file embeds the Foxglove layout named by ``foxglove_layout``
(config/foxglove/safeplan_episode.json by default) as the metadata record ``foxglove.layout``.
"""
from __future__ import annotations

import sys

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from safeplan_interfaces.msg import ActionBatch, InterventionBatch, PolicyInfoBatch, StepBatch
from visualization_msgs.msg import MarkerArray

from safeplan_shield.messaging.cdr import split_batch
from safeplan_shield.nodes.bound_topics import BOUND_CAUSES, BoundSubscription
from safeplan_shield.messaging.messages import QUEUE_DEPTH, action_batch_max_bytes, step_batch_max_bytes
from safeplan_shield.nodes.node_main import run_node
from safeplan_shield.nodes.node_util import DIAGNOSTICS_DEPTH, DIAGNOSTICS_TOPIC, declare, diagnostic_array

from .mcap_io import SCENE_TOPICS
from .recorder import MAX_SCENE_BYTES, TOPIC_TYPES, EpisodeRecorder
from .registry import foxglove_layout

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
BATCHES = {"step": (StepBatch, "step"), "proposed_action": (ActionBatch, "action"),  # (type, cdr.ENTRY_LAYOUTS key)
           "executed_action": (ActionBatch, "action"), "intervention": (InterventionBatch, "intervention"),
           "policy_info": (PolicyInfoBatch, "policy_info")}


class RecorderNode(Node):
    def __init__(self, **node_options):
        super().__init__("recorder_node", **node_options)
        declare(self, "folder", "episodes", "output folder", True)
        for name, default, text, limits in (("task", "", "task name stored in each file; its sizes validate every "
                                             "message ('' = each episode's first records fix them)", None),
                                            ("seed", 0, "the sim's seed, stored so `safeplan replay --verify` can re-simulate", None),
                                            ("copies", 1, "the sim's copies K, stored with the seed", (1, None))):
            declare(self, name, default, text, True, limits)
        declare(self, "max_open_episodes", 0, "most episode files open at once; a message for one more is refused "
                "and counted (0 = max(64, 4 * copies))", True, (0, 1_000_000))
        declare(self, "idle_timeout_s", 30.0, "close an episode without a message for this long as incomplete "
                "(episode_NNNNNN_incomplete.mcap; 0 = never)", True, (0.0, 86_400.0))
        declare(self, "diagnostics_period", 1.0, "seconds between /diagnostics reports", True, (0.01, 3600.0))
        declare(self, "hardware_id", "", "hardware_id of /diagnostics statuses ('' = the namespace, or 'safeplan')")
        declare(self, "foxglove_layout", "safeplan_episode", "the shipped Foxglove layout (config/foxglove/<name>.json) "
                "embedded in each file as metadata 'foxglove.layout' ('' = none)", True)
        topics = {name: self.resolve_topic_name(name) for name in (*TOPIC_TYPES, *SCENE_TOPICS)}
        custom = {name: self.get_parameter(name).value for name in ("task", "seed", "copies")}
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        types = {topics[n]: t for n, t in {**TOPIC_TYPES, **SCENE_TOPICS}.items()}
        layout = foxglove_layout(value("foxglove_layout")) if value("foxglove_layout") else None
        if value("foxglove_layout") and layout is None:
            self.get_logger().warning(f"no Foxglove layout {value('foxglove_layout')!r} found; files embed none")
        self.recorder = EpisodeRecorder(value("folder"), types, custom, layout=layout,
                                        max_open_episodes=value("max_open_episodes"),
                                        idle_timeout_ns=int(value("idle_timeout_s") * 1e9))
        for path in self.recorder.recovered:
            self.get_logger().warning(f"a killed recording was kept as {path} (incomplete; replay reads it, the "
                                      "learner skips it)")
        self.bad_batches = 0
        self.messages_taken = 0  # every batch and scene message handed to it (run_node's drain on Ctrl-C)
        copies, most = value("copies"), 4096  # sizes per entry the byte bounds allow (the task's are checked after)
        bounds = {"step": step_batch_max_bytes(copies, most, most)}
        self.bound = {name: BoundSubscription(  # each bound to its first DDS writer: a second one is refused
            self, kind, name, self._on_batch(name, topics[name], entry), QOS,
            bounds.get(name, action_batch_max_bytes(copies, most)), decode=False) for name, (kind, entry) in BATCHES.items()}
        static_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=min(copies, QUEUE_DEPTH),  # one per copy
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for name in SCENE_TOPICS:  # stored as they come: the core walks their CDR, nothing decodes them
            self.bound[name] = BoundSubscription(self, MarkerArray, name, self._on_scene(topics[name]),
                                                 static_qos if name == "scene_static" else QOS, MAX_SCENE_BYTES,
                                                 decode=False)
        self.create_timer(0.1, self._close_due)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        self.create_timer(value("diagnostics_period"), self._report)
        sizes = self.recorder.limits
        self.get_logger().info(f"recording {', '.join(topics.values())} into {self.recorder.folder} "
                               f"(at most {self.recorder.max_open} episodes open; sizes feature {sizes.feature_dim}, "
                               f"observation {sizes.obs_dim}, action {sizes.action_dim})")

    def _close_due(self) -> None:
        now, refused, incomplete = self._now(), self.recorder.dropped, len(self.recorder.incomplete)
        self.recorder.close_ended(now)
        self.recorder.close_idle(now)
        if len(self.recorder.incomplete) != incomplete:
            self.get_logger().warning(f"closed as incomplete: {self.recorder.incomplete[-1]}", throttle_duration_sec=5.0)
        if self.recorder.dropped != refused:
            self.get_logger().error(f"closing a file failed: {self.recorder.last_refusal}", throttle_duration_sec=5.0)

    def summary(self) -> dict:
        transport = {f"refused_transport_{c}": sum(b.refused[c] for b in self.bound.values()) for c in BOUND_CAUSES}
        return {**self.recorder.report(), "bad_batches": self.bad_batches, **transport}

    def _report(self) -> None:
        counts = self.summary()
        transport = sum(counts[f"refused_transport_{c}"] for c in BOUND_CAUSES)
        warn = bool(counts["refused"] or counts["bad_batches"] or transport)
        message = (f"{counts['refused']} messages refused (latest {self.recorder.last_refusal}), "
                   f"{counts['bad_batches']} bad batches, {transport} refused by the publisher checks" if warn
                   else f"{counts['files']} files, {counts['open']} open")
        self._diagnostics.publish(diagnostic_array(self, f"{self.get_fully_qualified_name()}: recorder", warn,
                                                   message, counts))

    def _on_batch(self, name: str, topic: str, entry: str):
        add = self.recorder.add

        def on_batch(data: bytes) -> None:
            self.messages_taken += 1
            now = self._now()
            try:
                items = split_batch(data, entry)
            except ValueError:
                self.bound[name].refuse("undecodable")
                return
            if any(item[0] != k for k, item in enumerate(items)):
                self.bad_batches += 1
                self.get_logger().warning(f"{topic}: batch out of copy order, dropped", throttle_duration_sec=5.0)
                return
            gaps, refused = self.recorder.gaps, self.recorder.dropped
            try:
                for copy, episode, step, final, cdr in items:
                    add(topic, copy, episode, step, cdr, now, final)
            except Exception as error:  # noqa: BLE001 - no message may stop the recorder
                self.bad_batches += 1
                self.get_logger().error(f"{topic}: batch not recorded: {type(error).__name__}: {error}",
                                        throttle_duration_sec=5.0)
            if self.recorder.gaps != gaps:
                self.get_logger().warning(f"{topic}: step records missing: {self.recorder.last_gap}",
                                          throttle_duration_sec=5.0)
            if self.recorder.dropped != refused:
                self.get_logger().warning(f"{topic}: refused {self.recorder.last_refusal}", throttle_duration_sec=5.0)
        return on_batch

    def _on_scene(self, topic: str):
        def on_scene(cdr: bytes) -> None:
            self.messages_taken += 1
            refused = self.recorder.dropped
            self.recorder.add_scene(topic, cdr, self._now())
            if self.recorder.dropped != refused:
                self.get_logger().warning(f"{topic}: refused {self.recorder.last_refusal}", throttle_duration_sec=5.0)
        return on_scene

    def _now(self) -> int:
        return self.get_clock().now().nanoseconds


def _finish(node) -> None:
    node.recorder.close_all()
    counts, refused = node.summary(), node.recorder.refused
    causes = ", ".join(f"{cause} {n}" for cause, n in refused.items() if n) or "none"
    print(f"recorder_node: {counts['files']} episode files in {node.recorder.folder} ({counts['incomplete']} "
          f"incomplete, {counts['recovered']} recovered from a killed run; {counts['refused']} messages refused: "
          f"{causes}; {counts['gaps']} step gaps, {counts['bad_batches']} bad batches)", file=sys.stderr)


def main(args=None) -> int:
    # On Ctrl-C it first takes what its readers still hold (a recorder behind the sim finishes those episodes)
    return run_node(RecorderNode, "recorder_node", args, on_shutdown=_finish, drain=lambda node: node.messages_taken)

if __name__ == "__main__":
    sys.exit(main())
