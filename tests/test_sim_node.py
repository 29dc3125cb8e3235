"""The sim node over rclpy, in-process (DDS on localhost, per-run domain: see conftest)."""
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from safeplan_shield.wire import ActionRecord, pack_action, unpack_step  # noqa: E402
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
    actions = peer.create_publisher(Float64MultiArray, "executed_action", 10)
    seen = []

    def answer(msg):
        record = unpack_step(msg.data, 64)
        seen.append((record.episode, record.step))
        if not (record.terminated or record.truncated) and record.step < 3:
            actions.publish(Float64MultiArray(data=pack_action(ActionRecord(record.episode, record.step, [1.0])).tolist()))

    peer.create_subscription(Float64MultiArray, "step", answer, 10)
    spin_until(lambda: {(0, 3), (1, 3)} <= set(seen))
    assert node.sim.defaults_applied == 0 and node.sim.current[0].step == 3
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
    peer.create_subscription(Float64MultiArray, "step", lambda m: steps.append(unpack_step(m.data, 64)), 10)
    peer.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    peer.create_publisher(Float64MultiArray, "executed_action", 10)  # an action source that never answers
    spin_until(lambda: len(steps) >= 3 and diagnostics)
    assert node.sim.defaults_applied >= 2
    status = diagnostics[0].status[0]
    assert (status.name, status.hardware_id, status.level) == ("/sim_node: safe default action", "safeplan", DiagnosticStatus.WARN)
    assert [kv.key for kv in status.values] == ["defaults_applied", "dropped_stale", "dropped_malformed"]
    assert abs(diagnostics[0].header.stamp.sec - time.time()) < 60  # stamped with the node's (system) clock


def test_bad_action_timeout_is_rejected_and_the_old_value_kept(graph):
    context, add, _ = graph
    node = add(sim(context, task="goal_nav"))
    result = node.set_parameters([Parameter("action_timeout", value=-1.0)])[0]
    assert not result.successful and "Parameter action_timeout out of range Min: 0.0, Max: inf" in result.reason
    assert node.get_parameter("action_timeout").value == 0.5
    assert not node.set_parameters([Parameter("task", value="pen")])[0].successful  # read-only
    result = node.set_parameters([Parameter("action_timeout", value=0.0)])[0]  # the open end of [0, inf]
    assert not result.successful and "action_timeout must be a float > 0" in result.reason


def test_sim_descriptors_carry_their_ranges_and_bad_start_up_values_stop_it(graph):
    import math
    context, add, _ = graph
    node = add(sim(context, task="goal_nav", hardware_id="base_1"))
    ranges = {name: [(r.from_value, r.to_value) for r in (d.integer_range or d.floating_point_range)]
              for name, d in zip(node._parameters, node.describe_parameters(list(node._parameters)))}
    assert ranges["copies"] == [(1, 2**63 - 1)] and ranges["min_subscribers"] == [(0, 2**63 - 1)]
    assert ranges["start_delay"] == [(0.0, math.inf)] and ranges["action_timeout"] == [(0.0, math.inf)]
    assert ranges["seed"] == [] and node.describe_parameter("action_timeout").additional_constraints == "> 0: 0 is refused"
    for name, value, message in (("action_timeout", 0.0, "action_timeout must be a float > 0"),
                                 ("copies", 0, "Parameter copies out of range")):
        with pytest.raises(ValueError, match=message):
            sim(context, task="goal_nav", **{name: value})


def test_recorder_node_writes_one_mcap_per_episode_from_a_live_sim(graph, tmp_path):
    from safeplan_sim.mcap_io import read_episode
    from safeplan_sim.recorder_node import RecorderNode
    context, add, spin_until = graph
    recorder = add(RecorderNode(context=context, parameter_overrides=[Parameter("folder", value=str(tmp_path)),
                                                                       Parameter("task", value="goal_nav")]))
    node = add(sim(context, task="goal_nav", action_timeout=0.02))  # safe defaults drive the episode
    node.sim.envs[0].config.max_episode_steps = 4
    add(rclpy.create_node("silent_policy", context=context)).create_publisher(Float64MultiArray, "executed_action", 10)
    spin_until(lambda: recorder.recorder.finished)
    files = recorder.recorder.close_all()
    metadata, messages = read_episode(files[0])
    steps = [m for m in messages if m.topic == "/step"]
    assert [int(m.data.data[1]) for m in steps] == [0, 1, 2, 3, 4] and steps[-1].data.data[5] == 1.0
    assert metadata["custom_data"]["task"] == "goal_nav"
    copies = recorder.describe_parameter("copies").integer_range[0]
    assert (copies.from_value, copies.to_value) == (1, 2**63 - 1)
