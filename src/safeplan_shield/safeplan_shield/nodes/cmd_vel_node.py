"""ROS 2 cmd_vel shield node: thin glue over twist_filter.TwistFilter (no shield logic here).

Subscribes geometry_msgs/Twist on ``cmd_vel_in`` and the state on ``step`` (StepBatch; entry
``copy``, parameter, default 0, is this robot's); publishes the filtered Twist on
``cmd_vel_out``, the shield's decision on ``intervention`` (InterventionBatch with one
entry, as shield_node) and its health on ``/diagnostics``. Every published Twist is capped
component-wise by ``max_linear`` / ``max_angular`` (changeable at run time; a cap below the
mapping's own moves is accepted with a warning, and those moves go out clamped).
Put it between teleop or a Nav2 controller and the base with
``--ros-args -r cmd_vel_in:=/cmd_vel_teleop -r cmd_vel_out:=/cmd_vel``.

Nav2 conventions: ``enable_stamped_cmd_vel`` (Nav2's parameter name; default false as in
Jazzy) makes both ends geometry_msgs/TwistStamped, the header copied from input to output.
``~/toggle`` (std_srvs/SetBool, as collision_monitor's) switches filtering off and on; while
off, input goes out unchanged (status ``disabled``). Switching off needs ``allow_toggle:=true``
(read-only, default false): a service has no caller identity, so by default nobody can.
``~/state`` (std_msgs/String, one JSON object per answered Twist) says what was done: status,
reason, episode, step, enabled.
"""
from __future__ import annotations

import json
import sys
from dataclasses import fields
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Twist, TwistStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from safeplan_interfaces.msg import InterventionBatch, StepBatch
from std_msgs.msg import String
from std_srvs.srv import SetBool

from .bound_topics import BOUND_CAUSES, BoundSubscription
from ..messaging.messages import QUEUE_DEPTH, InterventionRecord, intervention_batch_message, step_batch_max_bytes
from .node_main import run_node
from .node_util import DIAGNOSTICS_DEPTH, DIAGNOSTICS_TOPIC, declare, diagnostic_array
from ..core.shield import CONFIG_LIMITS, SafetyShield, ShieldConfig
from .shield_parameters import BUFFER_SHAPING, DESCRIPTIONS, OPEN_ENDS
from ..messaging.twist_filter import (DEFAULT_MAX_ANGULAR, DEFAULT_MAX_LINEAR, GridMapping, TableMapping, TwistFilter,
                           check_limits, check_timeout, limits_note)

CMD_VEL_DEPTH = 10  # the usual cmd_vel QoS (teleop_twist_keyboard, Nav2): reliable, volatile, keep last 10
DIAGNOSTIC_PERIOD = 1.0  # s between /diagnostics reports (also one at every change of level)
STALE_MESSAGE = "state stale: publishing zero velocity"
DISABLED_MESSAGE = "disabled (~/toggle): passing cmd_vel through unfiltered"
TWIST_MAX_BYTES = 64  # a Twist is 6 float64 behind a 4-byte CDR header: 52 bytes
TWIST_STAMPED_MAX_BYTES = 512  # TwistStamped: a header (stamp, frame_id of up to ~430 characters) and the Twist
STATE_DEPTH = 10
MAX_EXTRA_COPIES = 256  # the step batch may hold this many copies beyond this robot's entry

# ShieldConfig's fields are parameters too (shield_parameters: descriptions, read-only buffer-shaping fields);
# the others apply from the next Twist.
_OPEN_ENDS = {**OPEN_ENDS, "state_timeout": "(0, 3600]: 0 is refused",
              "max_linear": "(0, inf): 0 and inf are refused", "max_angular": "(0, inf): 0 and inf are refused"}
NODE_PARAMETERS = {  # name: (default, description, (low, high) or None, read-only)
    "state_timeout": (0.5, "s: a state older than this is stale and every Twist becomes zero", (0.0, 3600.0), False),
    "twist_mapping": ("table", "Twist <-> action: table (navigation moves) or grid (linear.x, angular.z box)", None, True),
    "feature_dim": (64, "size of the safety feature b(s) in the step messages", (1, None), True),
    "copy": (0, "which copy of the step batch is this robot's state", (0, None), True),
    "drive_speed": (1.0, "table: m/s of forward and backward (navigation tasks: 1.0)", (0.0, None), True),
    "turn_rate": (3.0, "table: rad/s of turn left and right (navigation tasks: 3.0)", (0.0, None), True),
    "max_linear": (DEFAULT_MAX_LINEAR, "m/s: every published linear.x/y/z is clamped to [-this, this]", (0.0, None), False),
    "max_angular": (DEFAULT_MAX_ANGULAR, "rad/s: every published angular.x/y/z is clamped to [-this, this]", (0.0, None), False),
    "linear_min": (-1.0, "grid: lower bound of linear.x (m/s)", None, True),
    "linear_max": (1.0, "grid: upper bound of linear.x (m/s)", None, True),
    "angular_min": (-3.0, "grid: lower bound of angular.z (rad/s)", None, True),
    "angular_max": (3.0, "grid: upper bound of angular.z (rad/s)", None, True),
    "buffer_path": ("", "safety buffer file loaded at start ('' = start empty)", None, True),
    "hardware_id": ("", "hardware_id of the /diagnostics status ('' = the namespace, or 'safeplan')", None, False),
    "enable_stamped_cmd_vel": (False, "Nav2's name: geometry_msgs/TwistStamped in and out (header copied), "
                               "else Twist", None, True),
    "allow_toggle": (False, "let ~/toggle switch filtering off; false: off-requests are refused (any participant "
                     "on the DDS domain can call a service, and rclpy names no caller)", None, True),
}


def shield_config_of(node: Node, overrides=None) -> ShieldConfig:
    """The validated ShieldConfig of the node's parameters, with ``overrides`` {name: value} applied."""
    values = {f.name: node.get_parameter(f.name).value for f in fields(ShieldConfig)}
    values.update({k: v for k, v in (overrides or {}).items() if k in values})
    return ShieldConfig(**values).validate()


class CmdVelShieldNode(Node):
    def __init__(self, **node_options):
        super().__init__("cmd_vel_shield", **node_options)
        defaults = ShieldConfig()
        for field in fields(ShieldConfig):  # a start-up value rclpy refuses is a one-line ValueError (declare)
            declare(self, field.name, getattr(defaults, field.name), DESCRIPTIONS[field.name], field.name in BUFFER_SHAPING,
                    CONFIG_LIMITS.get(field.name), _OPEN_ENDS.get(field.name, ""))
        for name, (default, description, limits, read_only) in NODE_PARAMETERS.items():
            declare(self, name, default, description, read_only, limits, _OPEN_ENDS.get(name, ""))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.filter = self._build_filter()
        self._load_buffer()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)  # staleness must not follow wall-clock jumps
        self._stamped = bool(self._value("enable_stamped_cmd_vel"))
        twist_type = TwistStamped if self._stamped else Twist
        self._out_pub = self.create_publisher(twist_type, "cmd_vel_out", CMD_VEL_DEPTH)
        self._state_pub = self.create_publisher(String, "~/state", STATE_DEPTH)
        self.create_service(SetBool, "~/toggle", self._on_toggle)
        self._intervention_pub = self.create_publisher(InterventionBatch, "intervention", QUEUE_DEPTH)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        # each bound to its first DDS writer (teleop or the controller; the state source): a second one is refused
        self.bound = {"cmd_vel_in": BoundSubscription(self, twist_type, "cmd_vel_in", self._on_twist, CMD_VEL_DEPTH,
                                                      TWIST_STAMPED_MAX_BYTES if self._stamped else TWIST_MAX_BYTES),
                      "step": BoundSubscription(self, StepBatch, "step", self._on_state, QUEUE_DEPTH, step_batch_max_bytes(
                          self._value("copy") + MAX_EXTRA_COPIES, self._value("feature_dim")))}
        self._level = None  # the level last reported on /diagnostics
        self.create_timer(DIAGNOSTIC_PERIOD, self._report)
        self.get_logger().info(f"cmd_vel shield ready: {self._value('twist_mapping')} mapping, actions "
                               f"{self.shield.action_space.describe()}, {len(self.shield.buffer)} stored recoveries")

    @property
    def shield(self) -> SafetyShield:
        return self.filter.shield

    def _value(self, name):
        return self.get_parameter(name).value

    def _now(self) -> float:
        return self._steady.now().nanoseconds * 1e-9

    # -- set-up ---------------------------------------------------------------------
    def _build_filter(self) -> TwistFilter:
        kind, config = self._value("twist_mapping"), shield_config_of(self)
        if kind == "table":
            mapping = TableMapping.navigation(self._value("drive_speed"), self._value("turn_rate"))
        elif kind == "grid":
            mapping = GridMapping((self._value("linear_min"), self._value("angular_min")),
                                  (self._value("linear_max"), self._value("angular_max")), config.action_bins)
        else:
            raise ValueError(f"twist_mapping must be 'table' or 'grid', got {kind!r}")
        shield = SafetyShield(self._value("feature_dim"), mapping.action_space, config)
        twist_filter = TwistFilter(shield, mapping, check_timeout(self._value("state_timeout")),
                                   self._value("max_linear"), self._value("max_angular"))
        self._note_limits(twist_filter.mapping, twist_filter.max_linear, twist_filter.max_angular)
        return twist_filter

    def _note_limits(self, mapping, max_linear: float, max_angular: float) -> None:
        note = limits_note(mapping, max_linear, max_angular)
        if note is not None:  # accepted: the cap wins, as a Nav2 velocity_smoother's max_velocity does
            self.get_logger().warning(note)

    def _load_buffer(self) -> None:
        path = self._value("buffer_path")
        if not path:
            return
        if not Path(path).is_file():
            raise ValueError(f"buffer_path {path} is not a file")
        self.shield.load(path)  # BufferFileError (one line, exit 2 in main) when unreadable
        self.get_logger().info(f"loaded {len(self.shield.buffer)} recoveries from {path}")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        values = {p.name: p.value for p in parameters}
        try:
            config = shield_config_of(self, values)
            timeout = check_timeout(values.get("state_timeout", self._value("state_timeout")))
            limits = check_limits(*(values.get(name, self._value(name)) for name in ("max_linear", "max_angular")))
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        if hasattr(self, "filter"):  # read-only parameters cannot change after start, so only these can
            self.shield.config, self.filter.state_timeout = config, timeout
            if limits != (self.filter.max_linear, self.filter.max_angular):
                self.filter.set_limits(*limits)
                self._note_limits(self.filter.mapping, *limits)
        return SetParametersResult(successful=True)

    # -- callbacks ------------------------------------------------------------------
    def _on_state(self, msg: StepBatch) -> None:
        cause = self.filter.on_state_batch(msg, self._value("copy"), self._now())
        if cause is not None:
            self.get_logger().warning(f"refused state ({cause})", throttle_duration_sec=5.0)

    def _on_toggle(self, request, response):
        response.success, response.message = self.filter.request_enabled(request.data,
                                                                          self.get_parameter("allow_toggle").value)
        if response.success:  # one severity per call site: rclpy's logger refuses a site that changes it
            self.get_logger().info(response.message)
        else:
            self.get_logger().warning(response.message)
        self._report()
        return response

    def _on_twist(self, msg) -> None:
        velocity = msg.twist if self._stamped else msg
        twist = [velocity.linear.x, velocity.linear.y, velocity.linear.z,
                 velocity.angular.x, velocity.angular.y, velocity.angular.z]
        answer = self.filter.on_twist(twist, self._now())
        out = TwistStamped(header=msg.header) if self._stamped else Twist()
        target = out.twist if self._stamped else out
        (target.linear.x, target.linear.y, target.linear.z,
         target.angular.x, target.angular.y, target.angular.z) = answer.twist.tolist()
        self._out_pub.publish(out)
        self._state_pub.publish(String(data=json.dumps(self.filter.state_report(answer))))
        if answer.decision is not None:
            state, decision = self.filter.state, answer.decision
            self._intervention_pub.publish(intervention_batch_message([InterventionRecord(
                state.episode, state.step, decision.reason, decision.cluster, decision.candidates, answer.proposed,
                answer.executed, self._value("copy"))], self.get_clock().now().to_msg()))
        warn = self.filter.is_stale(self._now()) or not self.filter.enabled
        if (DiagnosticStatus.WARN if warn else DiagnosticStatus.OK) != self._level:
            self._report()  # a change of level is reported at once

    def _report(self) -> None:
        now = self._now()
        stale = self.filter.is_stale(now)
        age = "none" if self.filter.received_at is None else f"{now - self.filter.received_at:.3f}"
        values = {"state_age_s": age, **self.filter.counts, "clamped": self.filter.clamped, **self.shield.counts,
                  "enabled": self.filter.enabled, "toggles_refused": self.filter.toggles_refused,
                  "state_resyncs": self.filter.resyncs,
                  "buffer_size": len(self.shield.buffer),
                  **{f"refused_{cause}": n for cause, n in self.filter.refused.items()},
                  **{f"refused_{c}": sum(b.refused[c] for b in self.bound.values()) for c in BOUND_CAUSES},
                  **{f"{name}_publisher": b.binding.describe() for name, b in self.bound.items()}}
        warn = stale or not self.filter.enabled  # switched off is a safety function off: shown as WARN
        self._level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        message = DISABLED_MESSAGE if not self.filter.enabled else STALE_MESSAGE if stale else "state fresh: filtering"
        self._diagnostics_pub.publish(diagnostic_array(self, f"{self.get_fully_qualified_name()}: cmd_vel filter", warn,
                                                       message, values))


def main(args=None) -> int:
    return run_node(CmdVelShieldNode, "cmd_vel_shield", args)


if __name__ == "__main__":
    sys.exit(main())
