"""ROS 2 shield node: thin glue over ShieldSession (no shield logic lives here).

Subscribes ``step`` (StepBatch) and ``proposed_action`` (ActionBatch); publishes one
``executed_action`` (ActionBatch) and one ``intervention`` (InterventionBatch: the copies
decided, in copy order) per step batch, once all K copies of it are decided (the batching
is ShieldSession's). With ``fleet_topic`` set, every recovery stored in D is also published
there (Recovery), and recoveries other shields publish there are stored too (fleet memory);
with plan_horizon > 1 every plan it stores is also published on ``fleet_plan_topic`` (default
``<fleet_topic>_plans``, RecoveryPlan) and other shields' plans there are stored too. Every
``diagnostics_period`` seconds it reports its counts (decisions, D, dropped inputs by cause)
on ``/diagnostics``. Topics remap with ``--ros-args -r step:=/my/step``. Layouts and
parameters: docs/interfaces.md.

Identity from the transport (docs/security.md): ``step`` and ``proposed_action`` are bound to
the first DDS writer seen on them (bound_topics.BoundSubscription; a second writer's messages are
refused and counted, a restarted sim is bound anew and its position adopted). Each shield
publishes its fleet tuples on its own topic, ``<fleet_topic><its node name>`` (for example
``/fleet/recoveries/robot0/shield_node``), and subscribes to the other shields' topics under
``fleet_topic`` as they appear, each bound to the one node the topic is named after. So a
fleet source is who publishes, not what a message says; ``fleet_allowed_publishers`` names the
node names or GIDs accepted. The service ``~/reset_bindings`` (std_srvs/Trigger) forgets every
binding.
"""
from __future__ import annotations

import random
import sys
import time
from dataclasses import fields
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from safeplan_interfaces.msg import ActionBatch, InterventionBatch, Recovery, RecoveryPlan, StepBatch
from std_srvs.srv import Trigger

from ..core.actions import DiscreteActions, GridActions
from .node_main import run_node
from .bound_topics import BOUND_CAUSES, BoundSubscription
from ..messaging.cdr import encode_action_batch, encode_intervention_batch
from ..messaging.messages import (QUEUE_DEPTH, ActionRecord, InterventionRecord, RecoveryPlanRecord, RecoveryRecord,
                       action_batch_max_bytes, recovery_max_bytes,
                       recovery_message, recovery_plan_message, step_batch_max_bytes)
from .node_util import DIAGNOSTICS_DEPTH, DIAGNOSTICS_TOPIC, declare, diagnostic_array
from ..core.persistence import remove_stale_temporaries
from ..messaging.session import DroppedInput, ShieldSession
from ..core.shield import CONFIG_LIMITS, SafetyShield, ShieldConfig
from .shield_parameters import BUFFER_SHAPING, DESCRIPTIONS, OPEN_ENDS

_DEFAULTS = ShieldConfig()
# Parameters fixed at start-up: they shape the buffer itself, or the inputs it was built from.
_STRUCTURAL = ("feature_dim", "action_kind", "n_actions", "action_low", "action_high", *BUFFER_SHAPING,
               "feature_low", "feature_high", "buffer_path", "copies", "fleet_topic", "fleet_plan_topic")
# The session's trust bounds (ShieldSession.configure_trust), changeable at run time.
_TRUST = ("max_abs_reward", "fleet_rate_limit", "fleet_burst", "fleet_allowed_publishers")
ANY_PUBLISHER = "*"  # fleet_allowed_publishers ["*"]: any node (a ROS string array parameter cannot be empty)
MAX_FLEET_TOPICS = 64  # other shields' fleet topics subscribed at most (topic spam cannot exhaust the node)
FLEET_SCAN_PERIOD = 1.0  # s between looks for new fleet topics


class ShieldNode(Node):
    def __init__(self, **node_options):
        super().__init__("shield_node", **node_options)
        self._declare_parameters()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        copies = self._value("copies")
        self.session = ShieldSession(self._build_shield(), copies, defer_rebuild=copies > 1,
                                     **self._trust_values())
        if copies > 1:  # episodes of K copies end together: one rebuild for all of them, between messages
            self.create_timer(0.005, self.session.rebuild_if_pending)
        self._load_buffer()
        self._executed_pub = self.create_publisher(ActionBatch, "executed_action", QUEUE_DEPTH)
        self._intervention_pub = self.create_publisher(InterventionBatch, "intervention", QUEUE_DEPTH)
        dims = (self.shield.feature_dim, self.shield.action_space.dim)
        self.bound = {
            "step": BoundSubscription(self, StepBatch, "step", self._on_step, QUEUE_DEPTH,  # CDR read by messaging/cdr.py
                                      step_batch_max_bytes(copies, dims[0]), on_rebind=lambda _: self.session.order.rebind(),
                                      decode=False),
            "proposed_action": BoundSubscription(self, ActionBatch, "proposed_action", self._on_action, QUEUE_DEPTH,
                                                 action_batch_max_bytes(copies, dims[1]), decode=False)}
        self.create_service(Trigger, "~/reset_bindings", self._reset_bindings)
        self.fleet_id = random.getrandbits(48)
        self._fleet_pub = self._fleet_plan_pub = None
        if self._value("fleet_topic"):
            self._fleet_pub = self.create_publisher(Recovery, self.own_fleet_topic(self._value("fleet_topic")), QUEUE_DEPTH)
            if self.shield.config.plan_horizon > 1:
                self._fleet_plan_pub = self.create_publisher(RecoveryPlan, self.own_fleet_topic(self.fleet_plan_topic),
                                                             QUEUE_DEPTH)
            self.create_timer(FLEET_SCAN_PERIOD, self.scan_fleet_topics)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        self._reported_refusals = 0
        if self._value("diagnostics_period") > 0:
            self.create_timer(self._value("diagnostics_period"), self.publish_diagnostics)
        self.get_logger().info(f"shield ready: feature_dim={self.shield.feature_dim}, actions {self.shield.action_space.describe()}, "
                               f"{len(self.shield.buffer)} stored recoveries")

    @property
    def shield(self) -> SafetyShield:
        return self.session.shield

    def own_fleet_topic(self, prefix: str) -> str:
        """``prefix`` followed by this node's fully qualified name: '/fleet/recoveries/robot0/shield_node'."""
        return prefix.rstrip("/") + self.get_fully_qualified_name()

    def scan_fleet_topics(self) -> None:
        """Subscribe to other shields' fleet (and plan) topics that appeared, each bound to the node it names."""
        kinds = [(self._value("fleet_topic"), Recovery, "safeplan_interfaces/msg/Recovery", self._on_fleet,
                  recovery_max_bytes(self.shield.feature_dim, self.shield.action_space.dim))]
        if self._fleet_plan_pub is not None:
            kinds.append((self.fleet_plan_topic, RecoveryPlan, "safeplan_interfaces/msg/RecoveryPlan", self._on_fleet_plan,
                          recovery_max_bytes(self.shield.feature_dim,
                                             self.shield.config.plan_horizon * self.shield.action_space.dim)))
        own = self.get_fully_qualified_name()
        for name, types in self.get_topic_names_and_types():
            for prefix, msg_type, type_name, callback, max_bytes in kinds:
                prefix = prefix.rstrip("/")
                source = name[len(prefix):]
                if (not name.startswith(prefix + "/") or type_name not in types or source == own
                        or name in self.bound or len(self.bound) >= 2 + MAX_FLEET_TOPICS):
                    continue
                self.bound[name] = BoundSubscription(self, msg_type, name, None, QUEUE_DEPTH, max_bytes, allowed=(source,))
                self.bound[name].callback = lambda msg, sub=self.bound[name], cb=callback: cb(msg, sub.binding.bound)

    def _reset_bindings(self, request, response):
        for subscription in self.bound.values():
            subscription.reset()
        response.success, response.message = True, f"reset {len(self.bound)} bindings"
        self.get_logger().info(response.message)
        return response

    def refused_counts(self) -> dict[str, int]:
        """Messages the transport checks refused, by cause, over every bound subscription."""
        return {f"refused_{c}": sum(b.refused[c] for b in self.bound.values()) for c in BOUND_CAUSES}

    @property
    def fleet_plan_topic(self) -> str:
        """``fleet_plan_topic``, or ``<fleet_topic>_plans`` when it is ''."""
        return self._value("fleet_plan_topic") or f"{self._value('fleet_topic')}_plans"

    # -- parameters ---------------------------------------------------------------
    def _declare_parameters(self) -> None:
        for field in fields(ShieldConfig):
            declare(self, field.name, getattr(_DEFAULTS, field.name), DESCRIPTIONS[field.name], field.name in _STRUCTURAL,
                    CONFIG_LIMITS.get(field.name), OPEN_ENDS.get(field.name, ""))
        declare(self, "feature_dim", 64, "size of the safety feature b(s)", True, (1, None))
        declare(self, "action_kind", "discrete", "discrete or continuous", True)
        declare(self, "n_actions", 5, "number of discrete actions", True, (1, None))
        declare(self, "action_low", [-1.0], "continuous action lower bounds", True)
        declare(self, "action_high", [1.0], "continuous action upper bounds", True)
        declare(self, "buffer_path", "", "safety buffer file, loaded at start and saved on shutdown ('' = none)", True)
        declare(self, "save_every_episodes", 10, "also save the buffer every N episodes (0 = only on shutdown)",
                False, (0, None))
        declare(self, "copies", 1, "interleaved task copies K on the step topic (the sim node's copies)", True, (1, None))
        declare(self, "fleet_topic", "", "topic to share recoveries with other shields ('' = off)", True)
        declare(self, "fleet_plan_topic", "", "topic to share recovery plans on when plan_horizon > 1 and "
                "fleet_topic is set ('' = <fleet_topic>_plans)", True)
        declare(self, "diagnostics_period", 1.0, "seconds between /diagnostics reports (0 = off)", True, (0.0, None))
        declare(self, "hardware_id", "", "hardware_id of the /diagnostics status ('' = the namespace, or 'safeplan')")
        declare(self, "max_abs_reward", 1000.0, "step rewards and fleet scores with |r| above this are refused, > 0",
                False, (0.0, 1e12), "> 0: 0 is refused")
        declare(self, "fleet_rate_limit", 200.0, "fleet tuples per second accepted from one source (token bucket), > 0",
                False, (0.0, 1e6), "> 0: 0 is refused")
        declare(self, "fleet_burst", 400, "fleet tuples one source may send at once (token bucket size)", False, (1, 1_000_000))
        declare(self, "fleet_allowed_publishers", [ANY_PUBLISHER],
                "fleet publishers accepted, by fully qualified node name or endpoint GID (hex); ['*'] = any", False)

    def _value(self, name):
        return self.get_parameter(name).value

    def _config(self, overrides=None) -> ShieldConfig:
        values = {f.name: self._value(f.name) for f in fields(ShieldConfig)}
        values.update(overrides or {})
        return ShieldConfig(**values).validate()

    def _trust_values(self, overrides=None) -> dict:
        values = {name: (overrides or {}).get(name, self._value(name)) for name in _TRUST}
        publishers = [str(s) for s in values.pop("fleet_allowed_publishers")]
        values["fleet_allowed_sources"] = () if publishers in ([], [ANY_PUBLISHER]) else publishers
        return values

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        overrides = {p.name: p.value for p in parameters if p.name in {f.name for f in fields(ShieldConfig)}}
        trust = {p.name: p.value for p in parameters if p.name in _TRUST}
        try:  # types and ranges (save_every_episodes >= 0, ...) are rclpy's checks, before this one
            config = self._config(overrides)
            if hasattr(self, "session") and trust:
                self.session.configure_trust(**self._trust_values(trust))
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        if hasattr(self, "session"):
            self.shield.config = config  # only the parameters outside _STRUCTURAL can change after start
        return SetParametersResult(successful=True)

    def _build_shield(self) -> SafetyShield:
        config = self._config()
        if self._value("action_kind") == "discrete":
            space = DiscreteActions(self._value("n_actions"))
        elif self._value("action_kind") == "continuous":
            space = GridActions(tuple(self._value("action_low")), tuple(self._value("action_high")), config.action_bins)
        else:
            raise ValueError(f"action_kind must be 'discrete' or 'continuous', got {self._value('action_kind')!r}")
        return SafetyShield(self._value("feature_dim"), space, config)

    # -- persistence ----------------------------------------------------------------
    def _load_buffer(self) -> None:
        path = self._value("buffer_path")
        if path:  # temporaries of saves that were killed, whether or not there is a buffer to load
            removed = remove_stale_temporaries(path, min_age_s=0.0)  # at start-up no save of ours is in flight
            if removed:
                self.get_logger().info(f"removed {len(removed)} stale temporar{'y' if len(removed) == 1 else 'ies'} "
                                       f"of killed saves beside {path}")
        if path and Path(path).exists():
            self.shield.load(path)
            plans = f" and {len(self.shield.plans)} plans" if self.shield.config.plan_horizon > 1 else ""
            self.get_logger().info(f"loaded {len(self.shield.buffer)} recoveries{plans} from {path}")

    def save_buffer(self) -> None:
        path = self._value("buffer_path")
        if path:
            self.shield.save(path)
            plans = f" and {len(self.shield.plans)} plans" if self.shield.config.plan_horizon > 1 else ""
            self.get_logger().info(f"saved {len(self.shield.buffer)} recoveries{plans} to {path}")

    # -- callbacks --------------------------------------------------------------------
    def _on_step(self, msg) -> None:  # a StepBatch's CDR bytes
        try:
            ended, answer = self.session.on_step_batch(msg)
        except DroppedInput as error:
            self.get_logger().warning(f"dropped step batch: {error}", throttle_duration_sec=5.0)
            return
        except ValueError as error:
            self.get_logger().warning(f"dropped malformed step batch: {error}", throttle_duration_sec=5.0)
            return
        for recovery in self.session.last_stored if self._fleet_pub is not None else ():
            self._fleet_pub.publish(recovery_message(RecoveryRecord(
                self.fleet_id, recovery.reward, recovery.feature, recovery.action)))
        self._publish_plans()
        every = self._value("save_every_episodes")
        if ended and every and self.session.episodes_finished % every == 0:
            self.save_buffer()
        if answer is not None:
            self._publish(answer)

    def _on_action(self, msg) -> None:  # an ActionBatch's CDR bytes
        answer = self.session.on_action_batch(msg)  # dropped entries are counted there
        if answer is not None:
            self._publish(answer)

    def _publish_plans(self) -> None:
        """Each plan the last step batch (or flush) stored, on the fleet plan topic."""
        if self._fleet_plan_pub is None:
            return
        plans = self.shield.plans.view()
        for plan in self.session.last_stored_plans:
            actions = plans.actions[plan, :int(plans.lengths[plan])]
            self._fleet_plan_pub.publish(recovery_plan_message(RecoveryPlanRecord(
                self.fleet_id, float(plans.returns[plan]), plans.features[plan], actions)))

    def _on_fleet_plan(self, msg: RecoveryPlan, writer) -> None:
        try:
            self.session.on_fleet_plan_data(msg, self.fleet_id, time.monotonic(), source=writer)
        except ValueError as error:
            self.get_logger().warning(f"dropped fleet plan: {error}", throttle_duration_sec=5.0)

    def _on_fleet(self, msg: Recovery, writer) -> None:
        try:
            self.session.on_fleet_data(msg, self.fleet_id, time.monotonic(), source=writer)
        except ValueError as error:
            self.get_logger().warning(f"dropped fleet recovery: {error}", throttle_duration_sec=5.0)

    def publish_diagnostics(self) -> None:
        warn, message, counts = self.session.report()
        refused = self.refused_counts()
        new = sum(refused.values()) - self._reported_refusals
        if new:
            self._reported_refusals += new
            causes = ", ".join(f"{c[len('refused_'):]} {n}" for c, n in refused.items() if n)
            message = f"{new} message(s) refused by the publisher checks since the last report (in all: {causes})" + (
                f"; {message}" if warn else "")
            warn = True
        counts.update(refused, step_publisher=self.bound["step"].binding.describe(),
                      fleet_sources=len(self.bound) - 2)
        name = f"{self.get_fully_qualified_name()}: shield"
        self._diagnostics_pub.publish(diagnostic_array(self, name, warn, message, counts))

    def _publish(self, answer) -> None:
        """One ActionBatch (all K copies) and one InterventionBatch (the copies decided)."""
        stamp_ns = self.get_clock().now().nanoseconds  # both written as CDR directly (messaging/cdr.py)
        self._executed_pub.publish(encode_action_batch(
            [ActionRecord(e.episode, e.step, e.action_row, e.copy) for e in answer], stamp_ns))
        self._intervention_pub.publish(encode_intervention_batch(
            [InterventionRecord(e.episode, e.step, e.decision.reason, e.decision.cluster, e.decision.candidates,
                                e.proposed, e.action_row, e.copy, e.decision.plan_id, e.decision.plan_step)
             for e in answer if e.decision is not None], stamp_ns))


def _shutdown(node: ShieldNode) -> None:
    node.session.flush()  # episodes in progress end here: recoveries awaiting rank_horizon rewards enter D
    node.session.rebuild_if_pending()
    node.save_buffer()


def main(args=None) -> int:
    return run_node(ShieldNode, "shield_node", args, on_shutdown=_shutdown)

if __name__ == "__main__":
    sys.exit(main())
