"""``graph_container``: several safeplan nodes in one process and one executor, as a ROS 2 component container.

    graph_container --nodes '[{"package": "safeplan_sim", "executable": "sim_node",
                               "ros_args": ["--ros-args", "-r", "__ns:=/robot0", "-p", "task:=goal_nav"]}, ...]'

Each entry is the node ``ros2 run PACKAGE EXECUTABLE --ros-args ...`` would start, built here with
those arguments as its own (``cli_args``, no global arguments): every node keeps its name,
namespace, remaps, parameters, topics and services, so the graph API, ros2cli and the recorder
see the same graph as with one process per node. All of them spin on one EventsExecutor
(node_main.make_executor), so a message between them never leaves this process's scheduler.

Stopping (the launcher's signals): SIGUSR1 stops the sim_node members only (the learner's last
update has its data); SIGINT or SIGTERM stops every member in STOP_ORDER. A member stops after
DRAIN_S of spinning the rest (messages in flight still land), with its own shutdown hook, the one
its ``main`` passes to run_node (the shield saves its buffer, the recorder closes its files).
Bad input (the spec, a parameter) is one line on stderr and exit 2; nothing is started then.
"""
from __future__ import annotations

import argparse
import importlib
import json
import signal
import sys
import time
from dataclasses import dataclass

from ..commands.graph import STOP_ORDER

# (package, executable) -> (module, node class, shutdown hook in that module or None): what each main() runs
COMPONENTS = {
    ("safeplan_sim", "sim_node"): ("safeplan_sim.sim_node", "SimNode", "close_sim"),
    ("safeplan_sim", "recorder_node"): ("safeplan_sim.recorder_node", "RecorderNode", "_finish"),
    ("safeplan_shield", "shield_node"): ("safeplan_shield.nodes.shield_node", "ShieldNode", "_shutdown"),
    ("safeplan_shield", "cmd_vel_shield"): ("safeplan_shield.nodes.cmd_vel_node", "CmdVelShieldNode", None),
    ("safeplan_learner", "policy_node"): ("safeplan_learner.nodes.policy_node", "PolicyNode", None),
    ("safeplan_learner", "learner_node"): ("safeplan_learner.nodes.learner_node", "LearnerNode", None),
}
DRAIN_S = 0.5  # spin between stopping one kind of node and the next
UNREGISTER_S = 0.1  # spin after taking nodes out of the executor, before their hooks run
MAX_MEMBERS = 64
SPEC_KEYS = {"package", "executable", "ros_args"}


@dataclass(frozen=True)
class Member:
    package: str
    executable: str
    ros_args: tuple[str, ...]


def parse_spec(text: str) -> list[Member]:
    """The members of ``--nodes`` (a JSON list); ValueError with one line when it is not a valid spec."""
    try:
        entries = json.loads(text)
    except ValueError as error:
        raise ValueError(f"--nodes is not JSON: {error}") from None
    if not isinstance(entries, list) or not 1 <= len(entries) <= MAX_MEMBERS:
        raise ValueError(f"--nodes must be a list of 1 to {MAX_MEMBERS} nodes")
    members = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or set(entry) != SPEC_KEYS:
            raise ValueError(f"--nodes entry {i}: needs exactly the keys {', '.join(sorted(SPEC_KEYS))}")
        key = (entry["package"], entry["executable"])
        if key not in COMPONENTS:
            known = ", ".join(f"{p}/{e}" for p, e in COMPONENTS)
            raise ValueError(f"--nodes entry {i}: no component {key[0]}/{key[1]} (known: {known})")
        args = entry["ros_args"]
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args) or args[:1] != ["--ros-args"]:
            raise ValueError(f"--nodes entry {i}: ros_args must be a list of strings starting with --ros-args")
        members.append(Member(*key, tuple(args)))
    return members


def stop_groups(names: list[str]) -> list[list[int]]:
    """Member indices in stopping order: by STOP_ORDER kind (unknown kinds last), start order within a kind."""
    rank = {kind: i for i, kind in enumerate(STOP_ORDER)}
    groups: dict[int, list[int]] = {}
    for index, name in enumerate(names):
        groups.setdefault(rank.get(name, len(STOP_ORDER)), []).append(index)
    return [groups[key] for key in sorted(groups)]


_SIMS_STOP = set()  # holds SIGUSR1 once it arrived


def _stop_sims(signum, frame):
    _SIMS_STOP.add(signum)


class Container:
    """The members' nodes on one executor; ``stop(indices)`` takes nodes out with their shutdown hooks."""

    def __init__(self, members: list[Member]):
        from safeplan_shield.nodes.node_main import make_executor
        self.executor, self.nodes, self.hooks, self.kinds = make_executor(), [], [], []
        try:
            for member in members:
                module_name, class_name, hook_name = COMPONENTS[(member.package, member.executable)]
                module = importlib.import_module(module_name)
                node = getattr(module, class_name)(cli_args=list(member.ros_args), use_global_arguments=False)
                self.nodes.append(node)
                self.hooks.append(getattr(module, hook_name) if hook_name else None)
                self.kinds.append(member.executable)
                self.executor.add_node(node)
        except BaseException:
            self.close_all(drain=False)
            raise

    def running(self, kind: str | None = None) -> list[int]:
        return [i for i, node in enumerate(self.nodes) if node is not None and kind in (None, self.kinds[i])]

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def stop(self, indices: list[int]) -> None:
        """Take the nodes out of the executor, then run their hooks and destroy them. EventsExecutor applies a
        removal on its next spin and still dispatches events queued before it, so it spins UNREGISTER_S first:
        no callback of a node runs after its hook (a closed sim never steps)."""
        stopping = [(self.nodes[i], self.hooks[i]) for i in indices]
        for i in indices:
            self.executor.remove_node(self.nodes[i])
            self.nodes[i] = None
        self.spin_for(UNREGISTER_S)
        for node, hook in stopping:
            try:
                if hook is not None:
                    hook(node)
            finally:
                node.destroy_node()

    def close_all(self, drain: bool = True) -> None:
        """Stop every member still running, kind by kind, DRAIN_S of spinning between kinds."""
        first = True
        for group in stop_groups(self.kinds):
            group = [i for i in group if self.nodes[i] is not None]
            if group:
                if drain and not first:
                    self.spin_for(DRAIN_S)
                self.stop(group)
                first = False
        self.executor.shutdown()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="graph_container", description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", required=True, help="JSON list of {package, executable, ros_args}")
    args, _ = parser.parse_known_args(argv)  # ros2 run may append its own --ros-args
    try:
        members = parse_spec(args.nodes)
    except ValueError as error:
        print(f"graph_container: {error}", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from safeplan_shield.core.persistence import BufferFileError
    from safeplan_shield.nodes import node_main
    node_main.keep_dds_local()
    rclpy.init(args=None, signal_handler_options=SignalHandlerOptions.NO)
    node_main._STOP.clear()
    _SIMS_STOP.clear()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, node_main._interrupt)
    signal.signal(signal.SIGUSR1, _stop_sims)
    stop_signals = {signal.SIGINT, signal.SIGTERM, signal.SIGUSR1}
    signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)  # a stop during start-up waits until the nodes exist
    container, code = None, 0
    try:
        container = Container(members)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, stop_signals)
        while rclpy.ok() and not node_main._STOP and container.running():
            container.executor.spin_once(timeout_sec=0.1)
            if _SIMS_STOP and container.running("sim_node"):
                container.stop(container.running("sim_node"))
    except (ValueError, BufferFileError) as error:
        if container is not None:
            raise
        print(f"graph_container: {error}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        pass
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, stop_signals)
        if container is not None:
            container.close_all()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
