"""The cmd_vel shield node over rclpy, in-process, with its input really remapped (DDS on localhost: see conftest)."""
import dataclasses
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import Twist  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from safeplan_interfaces.msg import InterventionBatch, StepBatch  # noqa: E402

from safeplan_shield import DiscreteActions, SafetyShield  # noqa: E402
from safeplan_shield.nodes.cmd_vel_node import STALE_MESSAGE, CmdVelShieldNode, main  # noqa: E402
from safeplan_shield.nodes.shield_parameters import BUFFER_SHAPING, DESCRIPTIONS  # noqa: E402
from safeplan_shield.core.shield import ShieldConfig  # noqa: E402
from safeplan_shield.messaging.messages import StepRecord, intervention_record, step_batch_message  # noqa: E402

FEATURE = [0.5, -0.5]
BACKWARD = 2
TELEOP = "/teleop/cmd_vel"  # the node's cmd_vel_in is remapped here; the peer publishes nowhere else


@pytest.fixture
def backward_buffer(tmp_path):
    """A saved buffer whose only recovery, at FEATURE, is backward (navigation action 2)."""
    shield = SafetyShield(2, DiscreteActions(5))
    shield.buffer.add(FEATURE, BACKWARD, 1.0)
    shield.end_episode()
    return str(shield.save(tmp_path / "buffer.npz"))


def make_node(context, **parameters):
    parameters = {"feature_dim": 2, **parameters}
    return CmdVelShieldNode(context=context, cli_args=["--ros-args", "-r", f"cmd_vel_in:={TELEOP}"],
                            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])


class Harness:
    """A peer node playing teleop (a plain Twist publisher) and the state source, plus an executor spinning both."""

    def __init__(self, context, node):
        self.node = node
        self.peer = rclpy.create_node("teleop_peer", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.peer)
        self.twist_pub = self.peer.create_publisher(Twist, TELEOP, 10)
        self.step_pub = self.peer.create_publisher(StepBatch, "step", 10)
        self.out, self.diagnostics, self.stamps, self.interventions = [], [], [], []
        self.peer.create_subscription(Twist, "cmd_vel_out", lambda m: self.out.append(
            [m.linear.x, m.linear.y, m.linear.z, m.angular.x, m.angular.y, m.angular.z]), 10)
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.peer.create_subscription(InterventionBatch, "intervention", self._on_intervention, 10)
        self.spin_until(lambda: self.twist_pub.get_subscription_count() and self.step_pub.get_subscription_count()
                        and node._out_pub.get_subscription_count() and node._diagnostics_pub.get_subscription_count()
                        and node._intervention_pub.get_subscription_count())

    def _on_intervention(self, msg):
        for entry in msg.interventions:
            record = intervention_record(entry)
            self.interventions.append({"copy": record.copy, "episode": record.episode, "step": record.step,
                                       "reason": record.reason.value, "cluster": record.cluster,
                                       "candidates": record.candidates, "proposed": record.proposed.tolist(),
                                       "executed": record.executed.tolist()})

    def _on_diagnostics(self, msg):
        ours = [s for s in msg.status if s.name.startswith(self.node.get_fully_qualified_name())]
        self.diagnostics += ours
        self.stamps += [msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9] * len(ours)

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
            self.executor.spin_once(timeout_sec=0.05)

    def send_state(self, step, cost, reward=0.0, copies=1, other_cost=0.0):
        """A StepBatch of ``copies`` copies: the node's copy (its ``copy`` parameter) gets ``cost``, the others ``other_cost``."""
        mine = self.node.get_parameter("copy").value
        records = [StepRecord(k, step, reward, cost if k == mine else other_cost, False, False, np.array(FEATURE),
                              np.zeros(3), k) for k in range(copies)]
        self.step_pub.publish(step_batch_message(records))
        self.spin_until(lambda: self.node.filter.state is not None and self.node.filter.state.step == step)

    def send_twist(self, linear_x, angular_z=0.0):
        """Publish one Twist and return the Twist the node published for it, as [lx, ly, lz, ax, ay, az]."""
        return self.send_twist6([linear_x, 0.0, 0.0, 0.0, 0.0, angular_z])

    def send_twist6(self, values):
        """``send_twist`` with all six fields [lx, ly, lz, ax, ay, az]."""
        count = len(self.out)
        msg = Twist()
        (msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z) = map(float, values)
        self.twist_pub.publish(msg)
        self.spin_until(lambda: len(self.out) > count)
        return self.out[-1]

    def close(self):
        self.executor.shutdown()
        self.peer.destroy_node()
        self.node.destroy_node()


def test_a_safe_state_passes_the_twist_and_a_dangerous_one_gets_the_stored_recovery(ros_context, backward_buffer):
    harness = Harness(ros_context, make_node(ros_context, buffer_path=backward_buffer, state_timeout=60.0))
    try:
        assert harness.peer.count_subscribers("/cmd_vel_in") == 0  # the input really is remapped
        harness.send_state(0, cost=0.1)
        assert harness.send_twist(1.0) == [1.0, 0, 0, 0, 0, 0]
        harness.send_state(1, cost=0.9)
        assert harness.send_twist(1.0) == [-1.0, 0, 0, 0, 0, 0]  # forward became the stored backward move
        assert harness.send_twist(-1.0, 0.2) == [-1.0, 0, 0, 0, 0, 0.2]  # backward is in A: kept, exactly as sent
        harness.spin_until(lambda: len(harness.interventions) == 3)
        assert [i["reason"] for i in harness.interventions] == ["not_in_danger", "replaced", "proposed_kept"]
        assert harness.interventions[1] == {"copy": 0, "episode": 0, "step": 1, "reason": "replaced", "cluster": 0,
                                            "candidates": 1, "proposed": [1.0], "executed": [2.0]}
    finally:
        harness.close()


def test_no_state_or_a_stale_state_gives_zero_velocity_and_a_warning(ros_context):
    harness = Harness(ros_context, make_node(ros_context, state_timeout=0.2))
    try:
        assert harness.send_twist(0.5, 1.0) == [0.0] * 6  # no state yet
        harness.spin_until(lambda: harness.diagnostics)
        warning = harness.diagnostics[-1]
        assert (warning.level, warning.message) == (DiagnosticStatus.WARN, STALE_MESSAGE)
        assert {kv.key: kv.value for kv in warning.values}["state_age_s"] == "none"
        harness.step_pub.publish(step_batch_message([StepRecord(
            0, 0, 0.0, 1.5, False, False, np.array(FEATURE), np.zeros(0))]))  # cost outside [0, 1]: refused
        harness.spin_until(lambda: harness.node.filter.refused["cost_range"] == 1)
        assert harness.node.filter.state is None
        harness.send_state(0, cost=0.1)
        time.sleep(0.3)  # the state ages past state_timeout
        assert harness.send_twist(0.5, 1.0) == [0.0] * 6
        assert harness.node.filter.counts["stale"] == 2
        harness.spin_until(lambda: harness.diagnostics[-1].level == DiagnosticStatus.WARN
                           and {kv.key: kv.value for kv in harness.diagnostics[-1].values}["stale"] == "2")
        assert {kv.key: kv.value for kv in harness.diagnostics[-1].values}["refused_cost_range"] == "1"
        assert harness.node.set_parameters([Parameter("state_timeout", value=60.0)])[0].successful
        assert harness.send_twist(0.5, 1.0) == [0.5, 0, 0, 0, 0, 1.0]  # fresh again: passed through
        harness.spin_until(lambda: harness.diagnostics[-1].level == DiagnosticStatus.OK)
        status = harness.diagnostics[-1]
        assert (status.name, status.hardware_id) == ("/cmd_vel_shield: cmd_vel filter", "safeplan")  # root namespace
        assert harness.stamps[-1] > 0
    finally:
        harness.close()


def test_parameters_have_descriptors_and_bad_values_are_refused(ros_context):
    node = make_node(ros_context)
    try:
        assert set(DESCRIPTIONS) == {f.name for f in dataclasses.fields(ShieldConfig)}
        assert [name for name in DESCRIPTIONS if node.describe_parameter(name).read_only] == [
            name for name in DESCRIPTIONS if name in BUFFER_SHAPING]
        assert node.describe_parameter("danger_threshold").description == DESCRIPTIONS["danger_threshold"]
        timeout = node.describe_parameter("state_timeout")
        assert timeout.description and timeout.floating_point_range[0].to_value == 3600.0
        assert node.describe_parameter("feature_dim").integer_range[0].from_value == 1 and node.describe_parameter("feature_dim").read_only
        for name, value, reason in (("state_timeout", 0.0, "state_timeout must be"), ("state_timeout", 1e6, "out of range"),
                                    ("danger_threshold", 1.5, "out of range"), ("danger_threshold", 0.0, "danger_threshold"),
                                    ("twist_mapping", "grid", "read-only"), ("state_timeout", 1, "Wrong parameter type")):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and reason in result.reason, (name, value, result.reason)
        assert node.get_parameter("state_timeout").value == 0.5 and node.filter.state_timeout == 0.5
        assert node.set_parameters([Parameter("danger_threshold", value=0.7)])[0].successful
        assert node.shield.config.danger_threshold == 0.7
    finally:
        node.destroy_node()


def test_grid_mapping_builds_a_box_of_the_limits(ros_context):
    node = make_node(ros_context, twist_mapping="grid", linear_max=0.5, angular_min=-2.0, action_bins=4)
    try:
        assert node.shield.action_space.to_dict() == {"kind": "grid", "low": [-1.0, -2.0], "high": [0.5, 3.0], "bins": 4}
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="twist_mapping must be"):
        make_node(ros_context, twist_mapping="polar")


@pytest.mark.parametrize("argument, message", [("state_timeout:=-1.0", "state_timeout"),
                                               ("buffer_path:=/nonexistent/buffer.npz", "buffer_path"),
                                               ("max_linear:=0.0", "max_linear must be a finite number of m/s > 0"),
                                               ("max_angular:=.inf", "max_angular must be a finite number of rad/s > 0"),
                                               ("max_linear:=-1.0", "max_linear")])
def test_a_bad_start_up_value_is_one_line_and_exit_2(capsys, argument, message):
    assert main(["cmd_vel_shield", "--ros-args", "-p", "feature_dim:=2", "-p", argument]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cmd_vel_shield: ") and message in err and "\n" not in err


def test_the_node_takes_its_state_from_its_copy_of_the_step_batch(ros_context, backward_buffer):
    harness = Harness(ros_context, make_node(ros_context, buffer_path=backward_buffer, state_timeout=60.0, copy=2))
    try:
        harness.send_state(0, cost=0.9, copies=4, other_cost=0.1)  # only copy 2 is in danger
        assert harness.node.filter.state.copy == 2 and harness.node.filter.state.cost == 0.9
        assert harness.send_twist(1.0) == [-1.0, 0, 0, 0, 0, 0]  # replaced: copy 2's state was used
        harness.spin_until(lambda: harness.interventions)
        assert [(i["copy"], i["reason"]) for i in harness.interventions] == [(2, "replaced")]
        harness.step_pub.publish(step_batch_message([StepRecord(0, 1, 0.0, 0.1, False, False, np.array(FEATURE),
                                                                np.zeros(3), 0)]))  # one copy only: no entry 2
        harness.spin_until(lambda: harness.node.filter.refused["batch_copy"] == 1)
        assert harness.node.filter.state.step == 0
    finally:
        harness.close()


def _values(status):
    return {kv.key: kv.value for kv in status.values}


def test_a_huge_twist_comes_out_at_the_caps_and_a_lowered_cap_applies_live(ros_context, backward_buffer):
    harness = Harness(ros_context, make_node(ros_context, buffer_path=backward_buffer, state_timeout=60.0))
    try:
        assert (harness.node.filter.max_linear, harness.node.filter.max_angular) == (1.0, 3.0)  # the defaults
        harness.send_state(0, cost=0.1)
        assert harness.send_twist6([1e300] * 6) == [1.0, 1.0, 1.0, 3.0, 3.0, 3.0]  # safe: passed through, clamped
        assert harness.send_twist6([-1e300] * 6) == [-1.0, -1.0, -1.0, -3.0, -3.0, -3.0]
        assert harness.send_twist6([0.25, -0.5, 0.125, 1.5, -2.0, 2.75]) == [0.25, -0.5, 0.125, 1.5, -2.0, 2.75]
        harness.send_state(1, cost=0.9)
        assert harness.send_twist6([-1e300] * 6) == [-1.0, -1.0, -1.0, -3.0, -3.0, -3.0]  # backward, in A: kept, clamped
        assert harness.node.set_parameters([Parameter("max_linear", value=0.5)])[0].successful  # an operator slows it
        assert harness.node.filter.max_linear == 0.5
        assert harness.send_twist(1e300) == [-0.5, 0, 0, 0, 0, 0]  # forward replaced by backward, slowed to the cap
        assert harness.node.filter.clamped == 4
        harness.spin_until(lambda: harness.diagnostics and _values(harness.diagnostics[-1])["clamped"] == "4")
        assert list(_values(harness.diagnostics[-1]))[:8] == ["state_age_s", "stale", "safe", "shielded", "refused",
                                                                "disabled", "clamped", "not_in_danger"]
    finally:
        harness.close()


def test_the_caps_have_descriptors_and_a_bad_cap_is_refused_live(ros_context):
    node = make_node(ros_context, twist_mapping="grid", max_angular=2.0)
    try:
        for name, unit in (("max_linear", "m/s"), ("max_angular", "rad/s")):
            descriptor = node.describe_parameter(name)
            assert unit in descriptor.description and not descriptor.read_only and "refused" in descriptor.additional_constraints
            assert descriptor.floating_point_range[0].from_value == 0.0
        assert node.filter.max_angular == 2.0  # below the grid's 3 rad/s: accepted (with a warning)
        for name, value, reason in (("max_linear", 0.0, "max_linear must be a finite number of m/s > 0"),
                                    ("max_linear", float("nan"), "out of range"), ("max_linear", float("inf"), "max_linear must be"),
                                    ("max_linear", -1.0, "out of range"), ("max_angular", 0.0, "max_angular must be"),
                                    ("max_linear", 1, "Wrong parameter type")):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and reason in result.reason and "\n" not in result.reason, (name, value, result.reason)
        assert (node.get_parameter("max_linear").value, node.get_parameter("max_angular").value) == (1.0, 2.0)
        assert (node.filter.max_linear, node.filter.max_angular) == (1.0, 2.0)
        assert node.set_parameters([Parameter("max_linear", value=0.25), Parameter("max_angular", value=0.5)])[0].successful
        assert (node.filter.max_linear, node.filter.max_angular) == (0.25, 0.5)
    finally:
        node.destroy_node()


def test_a_second_twist_writer_is_refused_and_the_first_goes_on_once_it_leaves(ros_context):
    harness = Harness(ros_context, make_node(ros_context, state_timeout=60.0))
    try:
        harness.send_state(0, cost=0.1)
        assert harness.send_twist(0.5) == [0.5, 0, 0, 0, 0, 0]
        bound = harness.node.bound["cmd_vel_in"]
        assert bound.binding.bound.node == "/teleop_peer"
        rogue = rclpy.create_node("rogue", context=ros_context)
        harness.executor.add_node(rogue)
        rogue_pub = rogue.create_publisher(Twist, TELEOP, 10)
        harness.spin_until(lambda: rogue_pub.get_subscription_count())
        count = len(harness.out)
        for _ in range(3):
            rogue_pub.publish(Twist())
            harness.twist_pub.publish(Twist())  # while contested, the real writer's are refused too (fail closed)
        harness.spin_until(lambda: bound.refused["foreign_publisher"] == 6)
        assert len(harness.out) == count  # nothing answered
        harness.executor.remove_node(rogue)
        rogue.destroy_node()
        harness.spin_until(lambda: len(bound.writers(force=True)) == 1)
        assert harness.send_twist(0.25) == [0.25, 0, 0, 0, 0, 0] and bound.binding.bound.node == "/teleop_peer"
        harness.node._report()
        harness.spin_until(lambda: harness.diagnostics and _values(harness.diagnostics[-1]).get("refused_foreign_publisher") == "6")
    finally:
        harness.close()


# --- issue 23: Nav2's stamped cmd_vel, the ~/toggle service and the ~/state topic ----------------
def test_stamped_cmd_vel_round_trips_the_header_and_the_toggle_switches_filtering(ros_context, backward_buffer):
    import json

    from geometry_msgs.msg import TwistStamped
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    node = make_node(ros_context, buffer_path=backward_buffer, state_timeout=60.0, enable_stamped_cmd_vel=True,
                     allow_toggle=True)
    peer = rclpy.create_node("nav2_peer", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    out, states = [], []
    twist_pub = peer.create_publisher(TwistStamped, TELEOP, 10)
    step_pub = peer.create_publisher(StepBatch, "step", 10)
    peer.create_subscription(TwistStamped, "cmd_vel_out", out.append, 10)
    peer.create_subscription(String, "/cmd_vel_shield/state", lambda m: states.append(json.loads(m.data)), 10)
    toggle = peer.create_client(SetBool, "/cmd_vel_shield/toggle")

    def spin_until(condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
            executor.spin_once(timeout_sec=0.05)

    def send(linear_x, sec):
        msg = TwistStamped()
        msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec = "base_link", sec, 250
        msg.twist.linear.x = float(linear_x)
        count = len(out)
        twist_pub.publish(msg)
        spin_until(lambda: len(out) > count and len(states) > count)
        return out[-1], states[-1]

    def set_enabled(value):
        future = toggle.call_async(SetBool.Request(data=value))
        spin_until(future.done)
        return future.result()

    try:
        spin_until(lambda: twist_pub.get_subscription_count() and step_pub.get_subscription_count()
                   and node._out_pub.get_subscription_count() and node._state_pub.get_subscription_count()
                   and toggle.service_is_ready())
        assert peer.count_subscribers(TELEOP) == 1 and node.get_subscriptions_info_by_topic(TELEOP)[0].topic_type \
            == "geometry_msgs/msg/TwistStamped"
        step_pub.publish(step_batch_message([StepRecord(0, 0, 0.0, 0.9, False, False, np.array(FEATURE), np.zeros(3), 0)]))
        spin_until(lambda: node.filter.state is not None)
        replaced, state = send(1.0, sec=42)
        assert (replaced.header.frame_id, replaced.header.stamp.sec, replaced.header.stamp.nanosec) == ("base_link", 42, 250)
        assert replaced.twist.linear.x == -1.0 and state["status"] == "shielded" and state["reason"] == "replaced"
        response = set_enabled(False)
        assert response.success and response.message == "cmd_vel shield disabled"
        passed, state = send(7.5, sec=43)  # off: unchanged, not even capped
        assert passed.twist.linear.x == 7.5 and passed.header.stamp.sec == 43
        assert state == {"status": "disabled", "reason": "disabled", "refused": None, "clamped": False, "enabled": False,
                         "episode": 0, "step": 0, "cluster": -1, "candidates": 0}
        assert set_enabled(True).message == "cmd_vel shield enabled"
        assert send(1.0, sec=44)[0].twist.linear.x == -1.0
        assert node.filter.counts["disabled"] == 1 and node.shield.counts["replaced"] == 2
    finally:
        executor.shutdown()
        peer.destroy_node()
        node.destroy_node()


def test_by_default_the_toggle_cannot_switch_filtering_off(ros_context, backward_buffer):
    """A service call names no caller, so anyone on the domain could switch the shield off: without
    allow_toggle:=true an off-request is refused, counted and reported; switching on stays allowed."""
    from std_srvs.srv import SetBool
    node = make_node(ros_context, buffer_path=backward_buffer)
    peer = rclpy.create_node("stranger", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    toggle = peer.create_client(SetBool, "/cmd_vel_shield/toggle")

    def call(value):
        future = toggle.call_async(SetBool.Request(data=value))
        deadline = time.monotonic() + 10
        while not future.done():
            assert time.monotonic() < deadline, "no answer from ~/toggle"
            executor.spin_once(timeout_sec=0.05)
        return future.result()

    try:
        deadline = time.monotonic() + 10
        while not toggle.service_is_ready():
            assert time.monotonic() < deadline, "~/toggle never appeared"
            executor.spin_once(timeout_sec=0.05)
        refused = call(False)
        assert not refused.success and refused.message.startswith("refused: allow_toggle is false")
        assert node.filter.enabled and node.filter.toggles_refused == 1 and node.filter.counts["disabled"] == 0
        assert call(True).success and node.filter.enabled and node.filter.toggles_refused == 1
    finally:
        executor.shutdown()
        peer.destroy_node()
        node.destroy_node()
