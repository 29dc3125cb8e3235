"""The shield node over rclpy, in-process (DDS on localhost, per-run domain: see conftest)."""
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from safeplan_interfaces.msg import Action, ActionBatch, InterventionBatch, Recovery, Step, StepBatch  # noqa: E402

from safeplan_shield.nodes.node_util import diagnostic_array  # noqa: E402
from safeplan_shield.nodes.shield_node import ShieldNode  # noqa: E402
from safeplan_shield.messaging.messages import (RecoveryRecord, StepRecord, intervention_record, recovery_message,  # noqa: E402
                                      step_batch_message)
from std_srvs.srv import Trigger  # noqa: E402
from safeplan_shield.nodes.bound_topics import BOUND_CAUSES  # noqa: E402


class Harness:
    """A peer node that plays sim and policy, plus an executor spinning both."""

    def __init__(self, context, shield, namespace=None):
        self.shield = shield
        self.peer = rclpy.create_node("peer", context=context, namespace=namespace)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(shield)
        self.executor.add_node(self.peer)
        self.step_pub = self.peer.create_publisher(StepBatch, "step", 10)
        self.action_pub = self.peer.create_publisher(ActionBatch, "proposed_action", 10)
        self.executed, self.interventions = [], []  # per entry: [episode, step, a...]; intervention dicts
        self.executed_batches, self.intervention_batches = [], []
        self.peer.create_subscription(ActionBatch, "executed_action", self._on_executed, 10)
        self.peer.create_subscription(InterventionBatch, "intervention", self._on_intervention, 10)
        self.spin_until(lambda: self.step_pub.get_subscription_count() and self.action_pub.get_subscription_count()
                        and shield._executed_pub.get_subscription_count())

    def _on_executed(self, msg):
        self.executed_batches.append(msg)
        self.executed += [[float(a.episode), float(a.step), *a.action] for a in msg.actions]

    def _on_intervention(self, msg):
        self.intervention_batches.append(msg)
        for entry in msg.interventions:
            r = intervention_record(entry)
            self.interventions.append({"episode": r.episode, "step": r.step, "reason": r.reason.value, "cluster": r.cluster,
                                       "candidates": r.candidates, "proposed": r.proposed.tolist(),
                                       "executed": r.executed.tolist()})

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
            self.executor.spin_once(timeout_sec=0.05)

    def send_step(self, episode, index, cost, reward=0.0, terminated=False):
        record = StepRecord(episode, index, reward, cost, terminated, False, np.zeros(2), np.zeros(0))
        self.step_pub.publish(step_batch_message([record]))
        expected = self.shield.session.current
        self.spin_until(lambda: self.shield.session.current is not expected)

    def send_action(self, data):
        """A one-copy ActionBatch from ``[episode, step, a...]``."""
        self.action_pub.publish(ActionBatch(actions=[Action(copy=0, episode=int(data[0]), step=int(data[1]),
                                                            action=[float(x) for x in data[2:]])]))

    def close(self):
        self.executor.shutdown()
        self.peer.destroy_node()
        self.shield.destroy_node()


def make_node(context, **parameters):
    parameters = {"feature_dim": 2, "n_actions": 3, **parameters}
    return ShieldNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])


def test_node_filters_actions_and_explains_each_decision(ros_context):
    harness = Harness(ros_context, make_node(ros_context))
    try:
        harness.send_step(0, 0, cost=0.9)
        harness.send_action([0, 0, 2])
        harness.spin_until(lambda: harness.interventions)
        assert harness.executed == [[0.0, 0.0, 2.0]]
        assert harness.interventions[0] == {"episode": 0, "step": 0, "reason": "no_candidate", "cluster": -1,
                                                  "candidates": 0, "proposed": [2.0], "executed": [2.0]}
        harness.send_step(0, 1, cost=0.1, reward=1.0, terminated=True)  # a recovery, then episode end
        harness.send_step(1, 0, cost=0.9)
        harness.send_action([1, 0, 0])
        harness.spin_until(lambda: len(harness.interventions) == 2)
        assert harness.executed[1] == [1.0, 0.0, 2.0]
        assert harness.interventions[1]["reason"] == "replaced" and harness.interventions[1]["candidates"] == 1
    finally:
        harness.close()


def test_malformed_and_stale_actions_never_reach_the_output(ros_context):
    harness = Harness(ros_context, make_node(ros_context))
    try:
        harness.send_step(0, 0, cost=0.9)
        for data in ([0, 0], [0, 0, 1, 1], [0, 0, float("nan")], [0, 0, 5], [0, 2, 1], [0, 9, 1]):
            harness.send_action(data)
        harness.send_action([0, 0, 1])
        harness.spin_until(lambda: harness.executed)
        assert harness.executed == [[0.0, 0.0, 1.0]]
        assert harness.shield.session.dropped == {**dict.fromkeys(harness.shield.session.dropped, 0),
                                                  "malformed_action": 4, "early_action_refused": 1}
        assert set(harness.shield.session.early) == {(0, 0, 2)}  # a near future step's action is held, never applied
    finally:
        harness.close()


def test_bad_parameter_values_are_rejected_and_the_old_value_kept(ros_context):
    node = make_node(ros_context)
    try:
        for name, value, reason in (("danger_threshold", 1.5, "Parameter danger_threshold out of range"),  # rclpy's range
                                    ("danger_threshold", 0.0, "danger_threshold must be in (0, 1]"),  # the open end
                                    ("save_every_episodes", -1, "Parameter save_every_episodes out of range"),
                                    ("cluster_rule", "sqrt", "read-only")):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and reason in result.reason
        assert node.get_parameter("danger_threshold").value == 0.5
        assert node.set_parameters([Parameter("danger_threshold", value=0.7)])[0].successful
        assert node.shield.config.danger_threshold == 0.7
        assert node.set_parameters([Parameter("save_every_episodes", value=5)])[0].successful  # a run-time parameter
        assert node.get_parameter("save_every_episodes").value == 5
    finally:
        node.destroy_node()


@pytest.mark.parametrize("name, value, reason", [
    ("match_tolerance", 0.0, "match_tolerance must be a finite number in (0, 1]"),
    ("match_tolerance", 1.5, "Parameter match_tolerance out of range Min: 0.0, Max: 1.0, value: 1.5"),
    ("match_tolerance", float("nan"), "match_tolerance"),
    ("action_match", "nearest", "action_match must be one of grid, distance"),
    ("release_after", -1, "Parameter release_after out of range. Min: 0"),
    ("release_after", 2.0, "Wrong parameter type"),
    ("release_prob", 1.0, "release_prob must be a finite number in [0, 1)"),
    ("release_prob", -0.5, "Parameter release_prob out of range Min: 0.0, Max: 1.0, value: -0.5"),
    ("rank_horizon", 3, "read-only")])
def test_bad_values_of_the_new_parameters_are_rejected(ros_context, name, value, reason):
    node = make_node(ros_context)
    try:
        before = node.get_parameter(name).value
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and reason in result.reason
        assert node.get_parameter(name).value == before and getattr(node.shield.config, name) == before
    finally:
        node.destroy_node()


def test_the_new_parameters_apply_at_run_time(ros_context):
    node = make_node(ros_context, action_kind="continuous", action_low=[0.0], action_high=[1.0])
    try:
        results = node.set_parameters([Parameter("action_match", value="distance"), Parameter("match_tolerance", value=0.25),
                                       Parameter("release_after", value=3)])
        assert all(r.successful for r in results)
        config = node.shield.config
        assert (config.action_match, config.match_tolerance, config.release_after, config.rank_horizon) == ("distance", 0.25, 3, 1)
    finally:
        node.destroy_node()


@pytest.mark.parametrize("name, value", [("rank_horizon", 0), ("match_tolerance", 2.0), ("action_match", "bucket")])
def test_bad_start_up_values_of_the_new_parameters_stop_the_node(ros_context, name, value):
    with pytest.raises(ValueError, match=name):
        make_node(ros_context, **{name: value})


def test_buffer_survives_a_restart(ros_context, tmp_path):
    path = str(tmp_path / "shield_buffer.npz")
    harness = Harness(ros_context, make_node(ros_context, buffer_path=path))
    try:
        harness.send_step(0, 0, cost=0.9)
        harness.send_action([0, 0, 2])
        harness.spin_until(lambda: harness.executed)
        harness.send_step(0, 1, cost=0.1, reward=1.0, terminated=True)
        harness.shield.save_buffer()  # what main() does on shutdown
    finally:
        harness.close()
    restarted = make_node(ros_context, buffer_path=path)
    try:
        assert len(restarted.shield.buffer) == 1
        assert restarted.shield.decide(0, [0, 0], 0.9).action == 2
    finally:
        restarted.destroy_node()


def test_an_unreadable_buffer_file_stops_start_up_with_one_line(tmp_path, capsys):
    from safeplan_shield.nodes.shield_node import main
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    assert main(["shield_node", "--ros-args", "-p", "feature_dim:=2", "-p", f"buffer_path:={bad}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("shield_node: ") and str(bad) in err and "\n" not in err
    assert bad.read_bytes() == b"garbage"


def test_two_shields_share_their_recoveries_on_the_fleet_topic(ros_context):
    """Shield A (root namespace) learns a recovery; shield B (namespace /robot1) receives it on A's own
    fleet topic. A spoofer on A's topic, a topic named after a node that does not publish it, and a
    malformed tuple on the spoofer's own topic are each refused, and nothing of theirs reaches D."""
    a = make_node(ros_context, fleet_topic="/fleet/recoveries")
    b = ShieldNode(context=ros_context, namespace="robot1", parameter_overrides=[
        Parameter(k, value=v) for k, v in {"feature_dim": 2, "n_actions": 3, "fleet_topic": "/fleet/recoveries"}.items()])
    harness = Harness(ros_context, a)
    harness.executor.add_node(b)
    try:
        assert a._fleet_pub.topic_name == "/fleet/recoveries/shield_node"
        assert b._fleet_pub.topic_name == "/fleet/recoveries/robot1/shield_node"
        harness.spin_until(lambda: a._fleet_pub.get_subscription_count() == 1 and b._fleet_pub.get_subscription_count() == 1)
        harness.send_step(0, 0, cost=0.9)
        harness.send_action([0, 0, 2])
        harness.spin_until(lambda: harness.executed)
        harness.send_step(0, 1, cost=0.1, reward=1.5)  # a recovery: stored in A, published to the fleet
        harness.spin_until(lambda: b.session.fleet_received == 1)
        stored = b.shield.buffer.view()
        assert stored.actions.tolist() == [[2.0]] and stored.rewards.tolist() == [1.5] and len(a.shield.buffer) == 1
        assert a.session.fleet_received == 0 and set(a.bound) == {"step", "proposed_action",
                                                                   "/fleet/recoveries/robot1/shield_node"}
        good = recovery_message(RecoveryRecord(1, 999.0, np.array([0.5, 0.5]), np.array([1.0])))
        spoof = harness.peer.create_publisher(Recovery, "/fleet/recoveries/shield_node", 10)  # A's own topic
        harness.spin_until(lambda: spoof.get_subscription_count() == 1)
        for _ in range(5):
            spoof.publish(good)
        harness.spin_until(lambda: b.refused_counts()["refused_foreign_publisher"] == 5)
        named = harness.peer.create_publisher(Recovery, "/fleet/recoveries/robot9/shield_node", 10)  # not the peer's name
        own = harness.peer.create_publisher(Recovery, "/fleet/recoveries/peer", 10)
        harness.spin_until(lambda: named.get_subscription_count() == 2 and own.get_subscription_count() == 2)
        named.publish(good)
        own.publish(Recovery(source=1, reward=0.0, feature=[0.0], action=[0.0]))  # b_t too short for feature_dim 2
        harness.spin_until(lambda: b.refused_counts()["refused_publisher_not_allowed"] == 1
                           and b.session.dropped["rejected_fleet"] == 1)
        assert len(b.shield.buffer) == 1 and b.session.fleet_received == 1
        reset = b.create_client(Trigger, "/robot1/shield_node/reset_bindings")
        future = reset.call_async(Trigger.Request())
        harness.spin_until(future.done)
        assert future.result().success and b.bound["step"].binding.bound is None
    finally:
        harness.executor.remove_node(b)
        b.destroy_node()
        harness.close()


ROOT = Path(__file__).resolve().parents[1]
SHIELD_YAML = ROOT / "config" / "shield.yaml"


def node_from_args(args):
    """A shield node in a context initialised from command-line args, as ``shield_node --ros-args ...`` gets."""
    context = rclpy.Context()
    rclpy.init(args=["shield_node", "--ros-args", *args], context=context)
    return context, ShieldNode(context=context)


def declared(node):
    """The node's own parameters (not rclpy's use_sim_time, start_type_description_service)."""
    return set(node.list_parameters([], 0).names) - {"use_sim_time", "start_type_description_service"}


def test_shield_yaml_applies_under_a_namespace(tmp_path):
    """The /** key reaches /robot0/shield_node: every value of the file, and a non-default threshold."""
    data = yaml.safe_load(SHIELD_YAML.read_text())
    assert list(data) == ["/**"] and list(data["/**"]) == ["ros__parameters"]
    values = data["/**"]["ros__parameters"]
    context, node = node_from_args(["-r", "__ns:=/robot0", "--params-file", str(SHIELD_YAML)])
    try:
        assert node.get_fully_qualified_name() == "/robot0/shield_node"
        assert {name: node.get_parameter(name).value for name in values} == values
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    values.update(danger_threshold=0.8, feature_dim=2)
    changed = tmp_path / "shield.yaml"
    changed.write_text(yaml.safe_dump(data))
    context, node = node_from_args(["-r", "__ns:=/robot0", "--params-file", str(changed)])
    try:
        assert node.get_parameter("danger_threshold").value == 0.8 and node.shield.config.danger_threshold == 0.8
        assert node.shield.feature_dim == 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_node_name_key_would_be_ignored_under_a_namespace(tmp_path):
    """Why the file uses /**: the old ``shield_node:`` key does not match /robot0/shield_node."""
    old = tmp_path / "old.yaml"
    old.write_text(yaml.safe_dump({"shield_node": {"ros__parameters": {"danger_threshold": 0.8}}}))
    context, node = node_from_args(["-r", "__ns:=/robot0", "--params-file", str(old)])
    try:
        assert node.get_parameter("danger_threshold").value == 0.5
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_shield_yaml_and_the_docs_list_every_declared_parameter(ros_context):
    node = make_node(ros_context)
    try:
        names = declared(node)
    finally:
        node.destroy_node()
    assert set(yaml.safe_load(SHIELD_YAML.read_text())["/**"]["ros__parameters"]) == names
    docs = (ROOT / "docs" / "interfaces.md").read_text()
    table = docs.split("## shield_node")[1].split("### Parameters")[1].split("\n## ")[0]
    rows = re.findall(r"^\| ([a-z_, ]+) \| (?:double|int|string|double\[\])", table, re.M)
    assert {name for row in rows for name in row.split(", ")} == names


def test_descriptors_carry_the_validated_ranges(ros_context):
    node = make_node(ros_context)
    try:
        def floats(name):
            r = node.describe_parameter(name).floating_point_range
            return [(x.from_value, x.to_value, x.step) for x in r]

        def ints(name):
            r = node.describe_parameter(name).integer_range
            return [(x.from_value, x.to_value, x.step) for x in r]

        assert floats("danger_threshold") == [(0.0, 1.0, 0.0)] and floats("match_tolerance") == [(0.0, 1.0, 0.0)]
        assert floats("release_prob") == [(0.0, 1.0, 0.0)] and floats("diagnostics_period") == [(0.0, math.inf, 0.0)]
        assert node.describe_parameter("danger_threshold").additional_constraints == "(0, 1]: 0 is refused"
        assert node.describe_parameter("release_prob").additional_constraints == "[0, 1): 1 is refused"
        for name in ("action_bins", "refit_rows", "refresh_rows", "max_iter", "rank_horizon", "feature_dim", "n_actions",
                     "copies"):
            assert ints(name) == [(1, 2**63 - 1, 0)], name
        assert ints("release_after") == [(0, 2**63 - 1, 0)] and ints("save_every_episodes") == [(0, 2**63 - 1, 0)]
        assert ints("seed") == [] and floats("seed") == []
    finally:
        node.destroy_node()


def test_a_start_up_value_outside_a_range_is_one_value_error(ros_context):
    with pytest.raises(ValueError) as error:
        make_node(ros_context, feature_dim=0)
    assert str(error.value) == ("Invalid parameter value (0) for parameter. Reason: Parameter feature_dim out of range. "
                                "Min: 1, Max: 9223372036854775807, value: 0: feature_dim")


def test_diagnostics_count_every_dropped_input_by_cause(ros_context):
    shield = ShieldNode(context=ros_context, namespace="robot0", parameter_overrides=[Parameter(k, value=v) for k, v in {
        "feature_dim": 2, "n_actions": 3, "fleet_topic": "/fleet/recoveries", "diagnostics_period": 0.05}.items()])
    harness = Harness(ros_context, shield, namespace="robot0")
    reports = []
    harness.peer.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)
    fleet = harness.peer.create_publisher(Recovery, "/fleet/recoveries/robot0/peer", 10)  # the peer's own fleet topic
    dropped = shield.session.dropped
    try:
        harness.spin_until(lambda: fleet.get_subscription_count() == 1 and reports)
        harness.send_step(0, 0, cost=0.9)
        harness.step_pub.publish(StepBatch(steps=[Step(copy=0, feature=[0.0])]))  # b_t too short
        harness.spin_until(lambda: dropped["malformed_step"] == 1)
        harness.send_action([0, 0])  # too short
        harness.send_action([0, 0, 7])  # outside Discrete(3)
        harness.spin_until(lambda: dropped["malformed_action"] == 2)
        harness.send_action([0, 0, 1])
        harness.send_action([0, 0, 2])  # a second answer to step 0
        harness.spin_until(lambda: dropped["duplicate_action"] == 1)
        harness.send_step(0, 1, cost=0.1, reward=1.0)  # a recovery: D holds 1
        harness.send_action([0, 0, 1])  # step 0 is over
        harness.spin_until(lambda: dropped["stale_action"] == 1)
        fleet.publish(Recovery(source=1, reward=0.0, feature=[0.0], action=[0.0]))  # b_t too short for feature_dim 2
        harness.spin_until(lambda: dropped["rejected_fleet"] == 1)

        def final():  # the first report that counts the last drop
            return next((i for i, r in enumerate(reports) if ("dropped_rejected_fleet", "1") in
                         {(kv.key, kv.value) for kv in r.status[0].values}), None)

        harness.spin_until(lambda: final() is not None and len(reports) > final() + 1)  # and the report after it
    finally:
        harness.close()
    counts = [{kv.key: kv.value for kv in r.status[0].values} for r in reports]
    final = final()
    assert counts[final] == {"decisions": "1", "interventions": "0", "released": "0", "buffer_size": "1", "episodes": "0",
                             "held_actions": "0", "batches_answered": "1", "stream_resyncs": "0", "fleet_received": "0", "dropped_malformed_step": "1",
                             "dropped_malformed_action": "2", "dropped_stale_action": "1", "dropped_duplicate_action": "1",
                             "dropped_rejected_fleet": "1", "dropped_replayed_step": "0", "dropped_out_of_order_step": "0",
                             "dropped_step_out_of_bounds": "0", "dropped_fleet_out_of_bounds": "0",
                             "dropped_fleet_rate_limited": "0", "dropped_fleet_not_allowed": "0",
                             "dropped_action_out_of_box": "0", "dropped_early_action_refused": "0",
                             **{f"refused_{c}": "0" for c in BOUND_CAUSES},
                             "step_publisher": counts[final]["step_publisher"], "fleet_sources": "1"}
    assert counts[final]["step_publisher"].startswith("/robot0/peer (gid ")
    status = reports[final].status[0]
    assert (status.name, status.hardware_id, status.level) == ("/robot0/shield_node: shield", "robot0", DiagnosticStatus.WARN)
    assert status.message.endswith("(in all: malformed_step 1, malformed_action 2, stale_action 1, duplicate_action 1, "
                                   "rejected_fleet 1)")
    quiet = reports[final + 1].status[0]
    assert (quiet.level, quiet.message) == (DiagnosticStatus.OK, "ok")
    assert abs(reports[final].header.stamp.sec - time.time()) < 60  # stamped with the node's (system) clock
    assert reports[0].status[0].level == DiagnosticStatus.OK


def test_hardware_id_parameter_names_the_diagnostics_hardware(ros_context):
    node = make_node(ros_context, hardware_id="base_1", diagnostics_period=0.0)  # 0: no timer
    try:
        array = diagnostic_array(node, "x", False, "ok", {})
        assert array.status[0].hardware_id == "base_1"
        assert node.set_parameters([Parameter("hardware_id", value="")])[0].successful
        assert diagnostic_array(node, "x", False, "ok", {}).status[0].hardware_id == "safeplan"  # root namespace
    finally:
        node.destroy_node()


def k_records(step, costs, episodes=None):
    return [StepRecord((episodes or range(len(costs)))[k], step, 0.0, c, False, False, np.array([float(k), 0.0]),
                       np.zeros(0), k) for k, c in enumerate(costs)]


def k_actions(records, values):
    return ActionBatch(actions=[Action(copy=r.copy, episode=r.episode, step=r.step, action=[float(v)])
                                for r, v in zip(records, values)])


def test_a_batch_in_is_one_batch_out_and_one_malformed_entry_refuses_the_batch(ros_context):
    harness = Harness(ros_context, make_node(ros_context, copies=3))
    session = harness.shield.session
    try:
        records = k_records(0, [0.9, 0.1, 0.9])
        harness.step_pub.publish(step_batch_message(records))
        harness.spin_until(lambda: all(s.current is not None for s in session.streams))
        bad = k_actions(records, [0, 1, 2])
        bad.actions[1].action = [7.0]  # copy 1's entry is outside Discrete(3)
        harness.action_pub.publish(bad)
        harness.spin_until(lambda: session.dropped["malformed_action"] == 1)
        assert harness.shield.shield.counts["no_candidate"] == 0  # no copy was decided
        harness.action_pub.publish(k_actions(records, [0, 1, 2]))
        harness.spin_until(lambda: harness.executed_batches and harness.intervention_batches)
        for _ in range(10):  # nothing more comes: the refused batch was never answered
            harness.executor.spin_once(timeout_sec=0.02)
        (executed,), (decided,) = harness.executed_batches, harness.intervention_batches
        assert [(a.copy, a.episode, a.step, list(a.action)) for a in executed.actions] == [
            (0, 0, 0, [0.0]), (1, 1, 0, [1.0]), (2, 2, 0, [2.0])]
        assert [(i.copy, int(i.reason)) for i in decided.interventions] == [(0, 3), (1, 0), (2, 3)]  # NO_CANDIDATE, NOT_IN_DANGER
        assert executed.header.stamp.sec > 0 and session.dropped["malformed_action"] == 1
    finally:
        harness.close()


def test_a_proposal_batch_ahead_of_its_step_batch_is_answered_when_the_steps_arrive(ros_context):
    harness = Harness(ros_context, make_node(ros_context, copies=2))
    session = harness.shield.session
    try:
        records = k_records(0, [0.1, 0.1])
        harness.action_pub.publish(k_actions(records, [2, 1]))  # the proposal overtook its steps
        harness.spin_until(lambda: len(session.early) == 2)
        assert not harness.executed_batches
        harness.step_pub.publish(step_batch_message(records))
        harness.spin_until(lambda: harness.executed_batches)
        assert [(a.copy, list(a.action)) for a in harness.executed_batches[0].actions] == [(0, [2.0]), (1, [1.0])]
        bad = step_batch_message(k_records(1, [0.1, 0.1]))
        bad.steps[0].copy, bad.steps[1].copy = 1, 0  # out of copy order
        harness.step_pub.publish(bad)
        harness.spin_until(lambda: session.dropped["malformed_step"] == 1)
        assert [s.current.step for s in session.streams] == [0, 0]
    finally:
        harness.close()


# --- plans (plan_horizon > 1) ----------------------------------------------------------------
def learn_a_plan(harness):
    """Episode 0: two dangerous steps (actions 2 then 1) and a recovery, then the episode ends: one plan, return 1 + 2."""
    for index, action in ((0, 2), (1, 1)):
        harness.send_step(0, index, cost=0.9, reward=float(index))
        harness.send_action([0, index, action])
        harness.spin_until(lambda: len(harness.executed) == index + 1)
    harness.send_step(0, 2, cost=0.1, reward=2.0, terminated=True)


def test_a_plan_shield_saves_its_plans_on_shutdown_and_a_new_node_loads_and_follows_them(ros_context, tmp_path):
    from safeplan_shield.nodes.shield_node import _shutdown
    path = str(tmp_path / "plans.npz")
    harness = Harness(ros_context, make_node(ros_context, buffer_path=path, plan_horizon=3, save_every_episodes=0))
    try:
        learn_a_plan(harness)
        harness.send_step(1, 0, cost=0.9)
        harness.send_action([1, 0, 0])  # the plan's first action is 2: the plan runs
        harness.spin_until(lambda: len(harness.intervention_batches) == 3)
        entry = harness.intervention_batches[-1].interventions[0]
        assert (entry.reason, entry.plan_id, entry.plan_step, list(entry.executed)) == (5, 0, 0, [2.0])
        assert [(e.plan_id, e.plan_step) for b in harness.intervention_batches[:2] for e in b.interventions] == [(-1, -1)] * 2
        counts = harness.shield.session.report()[2]
        assert (counts["interventions"], counts["plan_steps"], counts["plans"], counts["plans_stored"]) == (1, 1, 1, 1)
        assert not Path(path).exists()
        _shutdown(harness.shield)  # what main() does on shutdown
    finally:
        harness.close()
    restarted = make_node(ros_context, buffer_path=path, plan_horizon=3)
    try:
        plans = restarted.shield.plans.view()
        assert (plans.features.tolist(), plans.actions.tolist(), plans.lengths.tolist(), plans.returns.tolist()) == (
            [[0.0, 0.0]], [[[2.0], [1.0], [0.0]]], [2], [3.0])
        decision = restarted.shield.decide(0, [0.0, 0.0], 0.9)
        assert (decision.reason.value, decision.plan_id, decision.plan_step, decision.action) == ("plan_step", 0, 0, 2)
    finally:
        restarted.destroy_node()


def test_two_plan_shields_share_their_plans_and_a_hostile_plan_is_counted(ros_context):
    from safeplan_interfaces.msg import RecoveryPlan
    fleet = {"fleet_topic": "/fleet/recoveries", "plan_horizon": 3}
    a = make_node(ros_context, **fleet)
    b = ShieldNode(context=ros_context, namespace="robot1", parameter_overrides=[
        Parameter(k, value=v) for k, v in {"feature_dim": 2, "n_actions": 3, **fleet}.items()])
    harness = Harness(ros_context, a)
    harness.executor.add_node(b)
    try:
        assert a.fleet_plan_topic == "/fleet/recoveries_plans"
        assert a._fleet_plan_pub.topic_name == "/fleet/recoveries_plans/shield_node"
        harness.spin_until(lambda: a._fleet_plan_pub.get_subscription_count() == 1)
        learn_a_plan(harness)
        harness.spin_until(lambda: b.session.fleet_plans_received == 1)
        plans = b.shield.plans.view()
        assert (plans.actions.tolist(), plans.lengths.tolist(), plans.returns.tolist()) == ([[[2.0], [1.0], [0.0]]], [2], [3.0])
        assert a.session.fleet_plans_received == 0 and len(a.shield.plans) == 1  # A skipped its own plan
        bad = harness.peer.create_publisher(RecoveryPlan, "/fleet/recoveries_plans/peer", 10)  # the peer's own topic
        harness.spin_until(lambda: bad.get_subscription_count() == 2)
        bad.publish(RecoveryPlan(source=1, plan_return=0.0, length=4, start_feature=[0.0, 0.0], actions=[0.0] * 4))
        harness.spin_until(lambda: b.session.dropped["fleet_out_of_bounds"] == 1)  # longer than plan_horizon 3
        bad.publish(RecoveryPlan(source=1, plan_return=0.0, length=2, start_feature=[0.0, 0.0], actions=[0.0]))
        harness.spin_until(lambda: b.session.dropped["rejected_fleet"] == 1)  # 2 x 1 actions claimed, 1 sent
        harness.spin_until(lambda: a.session.dropped["rejected_fleet"] == 1)  # A takes the same checks
        assert len(b.shield.plans) == 1 and a.session.dropped["fleet_out_of_bounds"] == 1
    finally:
        harness.executor.remove_node(b)
        b.destroy_node()
        harness.close()


def test_a_batch_of_1e5_entries_is_refused_on_its_size_without_a_stall(ros_context):
    harness = Harness(ros_context, make_node(ros_context))
    try:
        harness.send_step(0, 0, cost=0.9)
        harness.send_action([0, 0, 1])
        harness.spin_until(lambda: harness.executed)
        bound = harness.shield.bound["step"]
        huge = StepBatch(steps=[Step(copy=k % 2, feature=[0.0, 0.0]) for k in range(100_000)])
        harness.step_pub.publish(huge)
        harness.spin_until(lambda: bound.refused["oversized"] == 1, timeout=30.0)
        start = time.monotonic()
        harness.send_step(0, 1, cost=0.9)  # the next real step is answered at once
        harness.send_action([0, 1, 2])
        harness.spin_until(lambda: len(harness.executed) == 2)
        assert time.monotonic() - start < 1.0 and harness.shield.session.dropped["malformed_step"] == 0
    finally:
        harness.close()
