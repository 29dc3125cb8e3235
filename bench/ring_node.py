"""One node of an rclpy message ring (graph_bench's hop-limit measurement).

    python bench/ring_node.py NAME IN_TOPIC OUT_TOPIC [--start SECONDS --size FLOATS]
    python bench/ring_node.py NAME --in-process HOPS --start SECONDS [--size FLOATS]

Forwards every safeplan_interfaces StepBatch from IN_TOPIC to OUT_TOPIC. The starter
(``--start``) injects one message once the ring is connected (a one-copy StepBatch with
SIZE floats: 66 of b_t and the rest observation for the default, goal_nav's 66 + 35), counts laps for SECONDS and prints
``laps_per_s=<x>``. ``--in-process HOPS`` builds the whole ring of HOPS nodes in this one process on one
executor, as graph_container holds a robot's nodes (a lap is still HOPS publishes and deliveries).
"""
import argparse
import time

import rclpy
from rclpy.node import Node
from safeplan_interfaces.msg import Step, StepBatch

from safeplan_shield.nodes.ros_env import keep_dds_local


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("name")
    parser.add_argument("inbound", nargs="?")
    parser.add_argument("outbound", nargs="?")
    parser.add_argument("--start", type=float, default=0.0)
    parser.add_argument("--size", type=int, default=101)
    parser.add_argument("--in-process", type=int, default=0, metavar="HOPS",
                        help="the whole ring of HOPS nodes in this process (NAME_0 .. NAME_<HOPS-1>)")
    args = parser.parse_args()
    keep_dds_local()
    rclpy.init()
    from safeplan_shield.nodes.node_main import make_executor
    executor = make_executor()
    laps = [0]
    if args.in_process:  # node i forwards NAME_{i-1} -> NAME_i; node 0 starts and counts
        topics = [f"/{args.name}_{i}" for i in range(args.in_process)]
        for i in range(1, args.in_process):
            forwarder = Node(f"{args.name}_{i}")
            out = forwarder.create_publisher(StepBatch, topics[i], 10)
            forwarder.create_subscription(StepBatch, topics[i - 1], lambda m, out=out: out.publish(m), 10)
            executor.add_node(forwarder)
        args.name, args.inbound, args.outbound = f"{args.name}_0", topics[-1], topics[0]
    node = Node(args.name)
    publisher = node.create_publisher(StepBatch, args.outbound, 10)
    node.create_subscription(StepBatch, args.inbound, lambda m: (laps.__setitem__(0, laps[0] + 1), publisher.publish(m)), 10)
    executor.add_node(node)
    if not args.start:
        try:
            while rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        return
    deadline = time.monotonic() + 30
    while publisher.get_subscription_count() < 1 or node.count_publishers(args.inbound) < 1:
        executor.spin_once(timeout_sec=0.05)
        assert time.monotonic() < deadline, "ring did not connect"
    time.sleep(1.0)  # let the rest of the ring match
    feature = min(66, args.size)
    publisher.publish(StepBatch(steps=[Step(copy=0, feature=[0.0] * feature, observation=[0.0] * (args.size - feature))]))
    executor.spin_once(timeout_sec=5)
    laps[0], started = 0, time.monotonic()
    while time.monotonic() - started < args.start:
        executor.spin_once(timeout_sec=1)
    print(f"laps_per_s={laps[0] / (time.monotonic() - started):.1f}", flush=True)


if __name__ == "__main__":
    main()
