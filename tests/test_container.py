"""graph_container (issue 24): several nodes in one process, each still a node of its own on the graph."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safeplan_learner.commands.graph import SHAPES, STOP_ORDER, ContainerProcess, NodeProcess, compose, plan_graph
from safeplan_learner.nodes.container import COMPONENTS, parse_spec, stop_groups

CONTAINER = [sys.executable, "-m", "safeplan_learner.nodes.container"]


@pytest.mark.parametrize("text, message", [
    ("[", "--nodes is not JSON: Expecting value: line 1 column 2 (char 1)"),
    ("{}", "--nodes must be a list of 1 to 64 nodes"),
    ("[]", "--nodes must be a list of 1 to 64 nodes"),
    ('[{"package": "safeplan_sim"}]', "--nodes entry 0: needs exactly the keys executable, package, ros_args"),
    ('[{"package": "os", "executable": "system", "ros_args": ["--ros-args"]}]',
     "--nodes entry 0: no component os/system (known: " + ", ".join(f"{p}/{e}" for p, e in COMPONENTS) + ")"),
    ('[{"package": "safeplan_sim", "executable": "sim_node", "ros_args": ["-p", "task:=pen"]}]',
     "--nodes entry 0: ros_args must be a list of strings starting with --ros-args"),
    ('[{"package": "safeplan_sim", "executable": "sim_node", "ros_args": ["--ros-args", 3]}]',
     "--nodes entry 0: ros_args must be a list of strings starting with --ros-args"),
])
def test_a_bad_spec_is_one_line(text, message):
    with pytest.raises(ValueError) as error:
        parse_spec(text)
    assert str(error.value) == message


def test_a_bad_spec_exits_2_before_any_node_starts():
    done = subprocess.run([*CONTAINER, "--nodes", '[{"package": "x"}]'], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr == "graph_container: --nodes entry 0: needs exactly the keys executable, package, ros_args\n"


def test_members_stop_in_the_launchers_order_and_start_order_within_a_kind():
    names = ["recorder_node", "sim_node", "cmd_vel_shield", "shield_node", "sim_node", "policy_node"]
    assert STOP_ORDER == ("sim_node", "policy_node", "shield_node", "recorder_node", "learner_node")
    assert stop_groups(names) == [[1, 4], [5], [3], [0], [2]]


def test_compose_puts_each_robots_nodes_of_the_shape_in_one_container(tmp_path):
    plan = plan_graph("goal_nav", "ppo_buffer", 100, 0, tmp_path, robots=2)
    by_name = {node.name: node for node in plan}
    loop = compose(plan_graph("goal_nav", "ppo_buffer", 100, 0, tmp_path, robots=2), SHAPES["loop"])
    assert [n.name for n in loop] == ["learner_node", "robot0/recorder_node", "robot0/container",
                                      "robot1/recorder_node", "robot1/container"]
    assert [[m.name for m in c.members] for c in loop if isinstance(c, ContainerProcess)] == [
        ["robot0/shield_node", "robot0/policy_node", "robot0/sim_node"],
        ["robot1/shield_node", "robot1/policy_node", "robot1/sim_node"]]
    composed = compose(plan_graph("goal_nav", "ppo_buffer", 100, 0, tmp_path, robots=2), SHAPES["composed"])
    assert [n.name for n in composed] == ["learner_node", "robot0/container", "robot1/container"]
    for container in composed[1:]:
        assert all(isinstance(m, NodeProcess) for m in container.members) and len(container.members) == 4
        for member in container.members:  # the same node, the same arguments, but the sim's start delay
            planned = by_name[member.name]
            changed = {k for k in planned.parameters if planned.parameters[k] != member.parameters[k]}
            assert changed == ({"start_delay"} if member.executable == "sim_node" else set())
            assert (member.package, member.executable, member.namespace, member.remaps) == (
                planned.package, planned.executable, planned.namespace, planned.remaps)
    spec = json.loads(composed[1].command()[2])
    assert parse_spec(json.dumps(spec))[0].ros_args == tuple(composed[1].members[0].ros_args())
    assert SHAPES["processes"] is None and compose(plan, SHAPES["processes"]) == plan


def graph_nodes(probe, namespace: str) -> set[str]:
    return {name for name, ns in probe.get_node_names_and_namespaces() if ns == namespace}


def test_a_container_holds_real_nodes_that_record_and_stop_cleanly(tmp_path):
    """One composed robot: its four nodes are on the graph by name and namespace, the sims stop alone on
    SIGUSR1, and SIGINT stops the rest with the shield's buffer saved and every episode file finished."""
    import rclpy
    import rclpy.executors

    from safeplan_learner.algos.registry import resolve
    from safeplan_learner.recorded.episodes import load_episode
    from safeplan_learner.recorded.rollout_learner import RolloutLearner
    from safeplan_shield import DiscreteActions
    from safeplan_shield.core.persistence import read_buffer_file
    from safeplan_sim.replay import read_recording
    RolloutLearner("goal_nav", resolve("ppo_buffer"), 0, tmp_path / "learner").save()  # the policy's epoch 0
    container = compose(plan_graph("goal_nav", "ppo_buffer", 10**6, 0, tmp_path)[1:], SHAPES["composed"])[0]
    for member in container.members:
        if member.executable == "sim_node":
            member.parameters["min_subscribers"] += 1  # and this test's step subscription
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = rclpy.create_node("container_probe", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    from safeplan_interfaces.msg import StepBatch
    steps = []
    probe.create_subscription(StepBatch, "/robot0/step", lambda m: steps.extend(m.steps), 1000)
    log = (tmp_path / "container.log").open("w")
    process = subprocess.Popen([*CONTAINER, *container.command()[1:]], stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        names = {"sim_node", "policy_node", "shield_node", "recorder_node"}
        while not (graph_nodes(probe, "/robot0") >= names and any(s.terminated or s.truncated for s in steps)):
            assert time.monotonic() < deadline and process.poll() is None, (tmp_path / "container.log").read_text()
            executor.spin_once(timeout_sec=0.1)
        publishers = probe.get_publishers_info_by_topic("/robot0/step")
        assert [(p.node_name, p.node_namespace) for p in publishers] == [("sim_node", "/robot0")]
        process.send_signal(signal.SIGUSR1)  # the sims only
        deadline = time.monotonic() + 30
        while "sim_node" in graph_nodes(probe, "/robot0"):
            assert time.monotonic() < deadline and process.poll() is None
            executor.spin_once(timeout_sec=0.1)
        assert graph_nodes(probe, "/robot0") == names - {"sim_node"}
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0, (tmp_path / "container.log").read_text()
    finally:
        if process.poll() is None:
            process.kill()
        log.close()
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
    files = sorted((tmp_path / "robot0/episodes").glob("episode_*.mcap"))
    complete = [p for p in files if "_incomplete" not in p.stem]
    assert complete and not list(tmp_path.rglob("*.tmp"))
    assert all(read_recording(p).problem is None for p in files)
    first = load_episode(complete[0], 66, np.zeros(1))
    assert first.length == 500 and first.truncated and first.defaults == 0
    read_buffer_file(tmp_path / "robot0/shield_buffer.npz", 66, DiscreteActions(5))  # saved, and valid
    text = (tmp_path / "container.log").read_text()
    assert "saved" in text and f"{len(files)} episode files" in text and "Traceback" not in text

