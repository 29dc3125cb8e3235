"""The sim node over rclpy, in-process (DDS on localhost, per-run domain: see conftest)."""
import math
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from safeplan_interfaces.msg import ActionBatch, StepBatch  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from safeplan_shield.messaging.messages import ActionRecord, action_batch_message, step_batch_records  # noqa: E402
from safeplan_shield.nodes.bound_topics import BOUND_CAUSES  # noqa: E402
from safeplan_sim.sim_node import SimNode  # noqa: E402


@pytest.fixture
def graph():
    context = rclpy.Context()
    rclpy.init(context=context)
    nodes, executor = [], SingleThreadedExecutor(context=context)

    def add(node):
        nodes.append(node)
        executor.add_node(node)
        return node

    def spin_until(condition, timeout=15.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
            executor.spin_once(timeout_sec=0.02)

    yield context, add, spin_until
    executor.shutdown()
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown(context=context)


def sim(context, **parameters):
    return SimNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])


def test_sim_steps_once_per_executed_action_and_resets_on_request(graph):
    context, add, spin_until = graph
    node = add(sim(context, task="goal_nav", copies=2, action_timeout=30.0))
    peer = add(rclpy.create_node("policy", context=context))
    actions = peer.create_publisher(ActionBatch, "executed_action", 10)
    seen, batches = [], []

    def answer(msg):
        records = step_batch_records(msg, 66, copies=2)
        batches.append([(r.copy, r.episode, r.step) for r in records])
        seen.extend((r.episode, r.step) for r in records)
        if records[0].step < 3:
            actions.publish(action_batch_message([ActionRecord(r.episode, r.step, [1.0], r.copy) for r in records]))

    peer.create_subscription(StepBatch, "step", answer, 10)
    spin_until(lambda: {(0, 3), (1, 3)} <= set(seen))
    assert batches[:4] == [[(0, 0, t), (1, 1, t)] for t in range(4)]  # one message per vectorised step, copy order
    assert node.sim.defaults_applied == 0 and node.sim.current[0].step == 3 and node.sim.batches_applied == 3
    client = peer.create_client(Trigger, "/sim_node/reset")
    spin_until(client.service_is_ready)
    future = client.call_async(Trigger.Request())
    spin_until(future.done)
    assert future.result().success
    spin_until(lambda: (2, 0) in seen and (3, 0) in seen)


def test_a_missing_action_gets_the_safe_default_and_a_diagnostic(graph):
    context, add, spin_until = graph
    node = add(sim(context, task="goal_nav", action_timeout=0.05))
    peer = add(rclpy.create_node("watcher", context=context))
    steps, diagnostics = [], []
    peer.create_subscription(StepBatch, "step", lambda m: steps.append(step_batch_records(m, 66)), 10)
    peer.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    peer.create_publisher(ActionBatch, "executed_action", 10)  # an action source that never answers
    spin_until(lambda: len(steps) >= 3 and diagnostics)
    assert node.sim.defaults_applied >= 2
    status = diagnostics[0].status[0]
    assert (status.name, status.hardware_id, status.level) == ("/sim_node: safe default action", "safeplan", DiagnosticStatus.WARN)
    assert [kv.key for kv in status.values] == ["defaults_applied", "dropped_malformed", "dropped_stale", "dropped_duplicate",
                                                *(f"refused_{c}" for c in BOUND_CAUSES), "action_publisher"]
    assert abs(diagnostics[0].header.stamp.sec - time.time()) < 60  # stamped with the node's (system) clock


def test_bad_action_timeout_is_rejected_and_the_old_value_kept(graph):
    context, add, _ = graph
    node = add(sim(context, task="goal_nav"))
    result = node.set_parameters([Parameter("action_timeout", value=-1.0)])[0]
    assert not result.successful and "Parameter action_timeout out of range Min: 0.0, Max: 60.0" in result.reason
    assert node.get_parameter("action_timeout").value == 0.5
    for value in (math.inf, 1e300, 60.5):  # no safe default would ever come
        assert not node.set_parameters([Parameter("action_timeout", value=value)])[0].successful
    assert node.set_parameters([Parameter("action_timeout", value=60.0)])[0].successful
    assert not node.set_parameters([Parameter("task", value="pen")])[0].successful  # read-only
    result = node.set_parameters([Parameter("action_timeout", value=0.0)])[0]  # the open end of [0, 60]
    assert not result.successful and "action_timeout must be a finite float in (0, 60] seconds" in result.reason


def test_sim_descriptors_carry_their_ranges_and_bad_start_up_values_stop_it(graph):
    import math
    context, add, _ = graph
    node = add(sim(context, task="goal_nav", hardware_id="base_1"))
    ranges = {name: [(r.from_value, r.to_value) for r in (d.integer_range or d.floating_point_range)]
              for name, d in zip(node._parameters, node.describe_parameters(list(node._parameters)))}
    assert ranges["copies"] == [(1, 2**63 - 1)] and ranges["min_subscribers"] == [(0, 2**63 - 1)]
    assert ranges["start_delay"] == [(0.0, 3600.0)] and ranges["action_timeout"] == [(0.0, 60.0)]
    assert ranges["seed"] == [] and node.describe_parameter("action_timeout").additional_constraints == "(0, 60]: 0 is refused"
    for name, value, message in (("action_timeout", 0.0, "action_timeout must be a finite float in"),
                                 ("action_timeout", math.inf, "Parameter action_timeout out of range"),
                                 ("action_timeout", 1e300, "Parameter action_timeout out of range"),
                                 ("copies", 0, "Parameter copies out of range")):
        with pytest.raises(ValueError, match=message):
            sim(context, task="goal_nav", **{name: value})


def test_invalid_answers_are_dropped_by_cause_and_never_answered(graph):
    context, add, spin_until = graph
    node = add(sim(context, task="goal_nav", copies=2, action_timeout=30.0))
    peer = add(rclpy.create_node("bad_policy", context=context))
    actions = peer.create_publisher(ActionBatch, "executed_action", 10)
    batches = []
    peer.create_subscription(StepBatch, "step", lambda m: batches.append(step_batch_records(m, 66, copies=2)), 10)
    spin_until(lambda: batches)
    first = batches[0]
    good = [ActionRecord(r.episode, r.step, [1.0], r.copy) for r in first]
    for bad in (good[:1], [good[1], good[0]], [good[0], good[1]._replace(action=[9.0])],
                [good[0], good[1]._replace(step=4)]):
        actions.publish(action_batch_message(bad))
    spin_until(lambda: sum(node.sim.dropped.values()) == 4)
    assert node.sim.dropped == {"malformed": 3, "stale": 1, "duplicate": 0} and len(batches) == 1
    actions.publish(action_batch_message(good))
    spin_until(lambda: len(batches) == 2)
    actions.publish(action_batch_message(good))  # the same answer again
    spin_until(lambda: node.sim.dropped["duplicate"] == 1)
    assert [(r.episode, r.step) for r in batches[1]] == [(0, 1), (1, 1)] and len(batches) == 2


def test_recorder_node_writes_one_mcap_per_episode_from_a_live_sim(graph, tmp_path):
    from safeplan_sim.mcap_io import read_episode
    from safeplan_sim.recorder_node import RecorderNode
    context, add, spin_until = graph
    recorder = add(RecorderNode(context=context, parameter_overrides=[Parameter("folder", value=str(tmp_path)),
                                                                       Parameter("task", value="goal_nav")]))
    node = add(sim(context, task="goal_nav", action_timeout=0.02))  # safe defaults drive the episode
    node.sim.envs[0].config.max_episode_steps = 4
    add(rclpy.create_node("silent_policy", context=context)).create_publisher(ActionBatch, "executed_action", 10)
    spin_until(lambda: recorder.recorder.finished)
    files = recorder.recorder.close_all()
    metadata, messages = read_episode(files[0])
    steps = [m for m in messages if m.topic == "/step"]
    assert [m.data.step for m in steps] == [0, 1, 2, 3, 4] and steps[-1].data.truncated  # the final record is recorded
    assert metadata["custom_data"]["task"] == "goal_nav"
    copies = recorder.describe_parameter("copies").integer_range[0]
    assert (copies.from_value, copies.to_value) == (1, 2**63 - 1)


def test_intervention_bytes_that_are_no_batch_are_counted_undecodable_and_not_drawn(graph):
    from safeplan_interfaces.msg import InterventionBatch

    from safeplan_shield.core.shield import Reason
    from safeplan_shield.messaging.cdr import encode_intervention_batch
    from safeplan_shield.messaging.messages import InterventionRecord
    context, add, spin_until = graph
    node = add(sim(context, task="goal_nav", action_timeout=30.0))
    peer = add(rclpy.create_node("bad_shield", context=context))
    decisions = peer.create_publisher(InterventionBatch, "intervention", 10)
    spin_until(lambda: decisions.get_subscription_count() == 1)
    drawn = []
    node.scene.decide = lambda entries, now: drawn.append(entries) or []
    good = encode_intervention_batch([InterventionRecord(0, 0, Reason.REPLACED, 1, 2, [0.0], [1.0], 0)], 5)
    decisions.publish(good[:-6])  # cut inside the entry: not an InterventionBatch
    spin_until(lambda: node._decision_bound.refused["undecodable"] == 1)
    decisions.publish(good)
    spin_until(lambda: drawn)
    assert drawn == [[(0, 0, 0, "replaced", 1, 2, -1, -1)]] and node._decision_bound.refused["undecodable"] == 1
