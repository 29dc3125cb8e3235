"""Node-graph throughput and soak: env steps/s through sim -> policy -> shield -> sim over rclpy.

Measures, in one run on this machine:
  * the rclpy limit: laps/s of a 2-process ping-pong and of a 3-process ring (one lap =
    one hop per process; a K=1 graph step is 3 sequential hops: step, proposed, executed);
  * the graph (sim, policy, shield, recorder processes as `safeplan graph` starts them,
    no learner, fresh policy weights) for each K in --copies, counted by a probe on
    /robot0/step (StepBatch: K env steps per message, copies checked in order) that also
    checks every episode's step indices (no gap, no repeat);
  * the in-process trainer's collection rate (ppo_buffer, same network, update skipped) with
    n_envs = K;
  * a floor for each shape (floor_rate): one bare ring lap per vectorised step (the 3-process ring
    for ``processes``, a 3-node ring in one process for the containers) plus the in-process time.
Every graph figure is measured for each shape in --shapes (commands/graph.SHAPES: loop, composed,
processes). Targets (issue 24): K=1 >= 0.7 of the 3-hop ring limit; K=16 >= 0.7 of in-process.
--soak N instead runs K=1 until N steps and checks the step indices and every recorded
MCAP file.

Usage: python bench/graph_bench.py [--copies 1 16] [--seconds 30] [--shapes loop composed processes] | --soak 100000
Prints a table, then one JSON line as the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from safeplan_interfaces.msg import StepBatch

from safeplan_learner.algos.registry import resolve
from safeplan_learner.commands.graph import SHAPES, GraphRunner, compose, plan_graph
from safeplan_learner.learning.trainer import Trainer
from safeplan_learner.recorded.episodes import finished_episode_files, load_episode
from safeplan_learner.recorded.rollout_learner import RolloutLearner
from safeplan_shield.nodes.ros_env import keep_dds_local

HERE = Path(__file__).resolve().parent


def ring_limit_in_process(hops: int, seconds: float, size: int) -> float:
    """Laps/s of a ring of ``hops`` nodes in one process on one executor (a graph_container's hops)."""
    out = subprocess.run([sys.executable, str(HERE / "ring_node.py"), f"ring_in{hops}", "--in-process", str(hops),
                          "--start", str(seconds), "--size", str(size)], capture_output=True, text=True, timeout=seconds + 60)
    line = [x for x in out.stdout.splitlines() if x.startswith("laps_per_s=")]
    if not line:
        raise RuntimeError(f"in-process ring failed: {out.stderr.strip().splitlines()[-1:]}")
    return float(line[0].split("=")[1])


def floor_rate(copies: int, ring_laps: float, in_process: float) -> float:
    """An optimistic bound on a graph's steps/s: each vectorised step pays one bare ring lap (its 3 hops,
    one-copy messages) plus the in-process trainer's time for K steps, and nothing else (no validation,
    no policy_info / intervention / scene messages, no recorder)."""
    return copies / (1.0 / ring_laps + copies / in_process)


def ring_limit(hops: int, seconds: float, size: int) -> float:
    """Laps/s of a ring of ``hops`` processes forwarding a one-copy StepBatch of ``size`` floats."""
    topics = [f"/ring{hops}_{i}" for i in range(hops)]
    nodes = [subprocess.Popen([sys.executable, str(HERE / "ring_node.py"), f"ring{hops}_{i}", topics[i - 1], topics[i]])
             for i in range(1, hops)]
    try:
        out = subprocess.run([sys.executable, str(HERE / "ring_node.py"), f"ring{hops}_0", topics[-1], topics[0],
                              "--start", str(seconds), "--size", str(size)], capture_output=True, text=True, timeout=seconds + 60)
        line = [x for x in out.stdout.splitlines() if x.startswith("laps_per_s=")]
        if not line:
            raise RuntimeError(f"ring failed: {out.stderr.strip().splitlines()[-1:]}")
        return float(line[0].split("=")[1])
    finally:
        for node in nodes:
            node.terminate()
            node.wait()


class StepProbe:
    """Counts the env steps of /robot0/step batches and checks each episode's indices run 0, 1, 2, ...
    with no gap or repeat, and each batch holds the K copies in order."""

    def __init__(self, node, copies: int, topic="/robot0/step"):
        self.copies, self.count, self.gaps, self.repeats, self.bad_batches, self.last = copies, 0, 0, 0, 0, {}
        node.create_subscription(StepBatch, topic, self._on_step, 1000)

    def _on_step(self, msg) -> None:
        if [s.copy for s in msg.steps] != list(range(self.copies)):
            self.bad_batches += 1
        for entry in msg.steps:
            episode, step = int(entry.episode), int(entry.step)
            previous = self.last.get(episode, -1)
            if step <= previous:
                self.repeats += 1
            elif step != previous + 1:
                self.gaps += 1
            self.last[episode] = step
            self.count += 1


def graph_run(copies: int, seconds: float, warmup: float, task: str, soak_steps: int = 0, shape: str = "processes") -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"graph-bench-{shape}-k{copies}-"))
    learner = RolloutLearner(task, resolve("ppo_buffer"), 0, out / "learner")
    learner.save()  # epoch_0000.pt: the policy node's weights
    plan = plan_graph(task, "ppo_buffer", 10**9, 0, out, 1, copies)[1:]
    plan[-1].parameters["min_subscribers"] += 1  # the sim also waits for this probe, so it sees every step 0
    runner = GraphRunner(compose(plan, SHAPES[shape]), out)
    node = rclpy.create_node(f"graph_probe_{copies}")
    probe = StepProbe(node, copies)
    try:
        for process in runner.nodes:
            runner.start(process)
        deadline = time.monotonic() + 60
        while probe.count == 0:
            rclpy.spin_once(node, timeout_sec=0.1)
            runner.check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError("the graph published no step in 60 s")
        end = time.monotonic() + warmup
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        start_count, started = probe.count, time.monotonic()
        last_report = started
        while (probe.count - start_count < soak_steps) if soak_steps else (time.monotonic() - started < seconds):
            rclpy.spin_once(node, timeout_sec=0.05)
            if soak_steps and time.monotonic() - last_report > 10:
                last_report = time.monotonic()
                print(f"  soak: {probe.count - start_count} / {soak_steps} steps", file=sys.stderr, flush=True)
        elapsed = time.monotonic() - started
        steps = probe.count - start_count
    finally:
        codes = runner.stop_all()
        node.destroy_node()
    files, bad = finished_episode_files([out / "robot0" / "episodes"]), []
    defaults, cut_at_shutdown = 0, 0
    if files:  # every file complete and contiguous; the episode running at shutdown may lack its final step
        by_copy = {}  # copy k runs episodes k, k + K, k + 2K, ...: each copy's ids must be contiguous in that series
        for p in files:
            episode = int(p.stem.split("_")[1])
            by_copy.setdefault(episode % copies, []).append((episode, p))
        running_at_stop = set()
        for k, entries in sorted(by_copy.items()):
            entries.sort()
            ids = [e for e, _ in entries]
            if ids != list(range(k, ids[-1] + 1, copies)):
                bad.append(f"copy {k}: episode ids are not contiguous: {len(ids)} files up to {ids[-1]}")
            running_at_stop.add(entries[-1][1])  # each copy's last episode may be cut at shutdown
        for path in files:
            try:
                defaults += load_episode(path, learner.feature_dim, learner.default_action).defaults
            except ValueError as error:
                if path in running_at_stop and "no final step" in str(error):
                    cut_at_shutdown += 1
                else:
                    bad.append(str(error))
    return {"shape": shape, "copies": copies, "steps": steps, "seconds": round(elapsed, 2), "steps_per_s": round(steps / elapsed, 1),
            "gaps": probe.gaps, "repeats": probe.repeats, "bad_batches": probe.bad_batches, "episode_files": len(files), "bad_files": bad, "cut_at_shutdown": cut_at_shutdown,
            "default_actions": defaults, "exit_codes": codes}


def in_process_rate(copies: int, task: str, epochs: int = 2) -> float:
    steps_per_epoch = max(copies, 4000 // copies * copies)
    run = resolve("ppo_buffer", {"train.n_envs": copies, "train.steps_per_epoch": steps_per_epoch})
    trainer = Trainer(task, run, 0, Path(tempfile.mkdtemp(prefix="inproc-")))
    trainer._update = lambda *args: {}  # collection only: the graph's figure has no update in it
    rates = [trainer.run_epoch()["steps_per_s"] for _ in range(epochs)]
    trainer.close()
    return max(rates[1:] or rates)  # after the first (pre-training) epoch, the shield is on


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="goal_nav")
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--soak", type=int, default=0, help="run K=1 for this many steps and check indices and files")
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES),
                        help="graph shapes (safeplan graph --shape): which of a robot's nodes share one graph_container")
    args = parser.parse_args(argv)
    keep_dds_local()
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
    rclpy.init()
    try:
        if args.soak:
            results = []
            for shape in args.shapes:
                result = graph_run(1, 0, args.warmup, args.task, args.soak, shape)
                result["pass"] = result["gaps"] == result["repeats"] == result["bad_batches"] == 0 and not result["bad_files"]
                results.append(result)
                print(f"soak K=1 {shape}: {result['steps']} steps in {result['seconds']} s ({result['steps_per_s']}/s), "
                      f"gaps {result['gaps']}, repeats {result['repeats']}, {result['episode_files']} files, "
                      f"{len(result['bad_files'])} bad, {result['default_actions']} safe defaults -> "
                      f"{'PASS' if result['pass'] else 'FAIL'}")
            print(json.dumps({"bench": "graph_soak", "runs": results, "pass": all(r["pass"] for r in results)}))
            return 0
        ping_pong, ring3 = ring_limit(2, args.seconds / 2, 101), ring_limit(3, args.seconds / 2, 101)
        ring3_in = ring_limit_in_process(3, args.seconds / 2, 101)
        rows = []
        for copies in args.copies:
            inproc = in_process_rate(copies, args.task)
            for shape in args.shapes:
                graph = graph_run(copies, args.seconds, args.warmup, args.task, shape=shape)
                floor = floor_rate(copies, ring3 if shape == "processes" else ring3_in, inproc)
                rows.append({**graph, "in_process_steps_per_s": round(inproc, 1), "floor_steps_per_s": round(floor, 1),
                             "vs_floor": round(graph["steps_per_s"] / floor, 3),
                             "vs_ring3": round(graph["steps_per_s"] / ring3, 3),
                             "vs_in_process": round(graph["steps_per_s"] / inproc, 3)})
    finally:
        rclpy.try_shutdown()
    print(f"rclpy limit: ping-pong {ping_pong:.0f} laps/s, 3-process ring {ring3:.0f} laps/s, "
          f"3-node ring in one process {ring3_in:.0f} laps/s")
    print(f"{'shape':>9} {'K':>3} {'graph steps/s':>14} {'in-process':>11} {'floor':>8} {'vs floor':>9} {'vs ring3':>9} "
          f"{'vs in-proc':>11} {'gaps':>5} {'repeats':>8}")
    for r in rows:
        print(f"{r['shape']:>9} {r['copies']:>3} {r['steps_per_s']:>14.1f} {r['in_process_steps_per_s']:>11.1f} "
              f"{r['floor_steps_per_s']:>8.1f} {r['vs_floor']:>9.3f} {r['vs_ring3']:>9.3f} "
              f"{r['vs_in_process']:>11.3f} {r['gaps']:>5} {r['repeats']:>8}")
    print(json.dumps({"bench": "graph_throughput", "ping_pong_laps_per_s": round(ping_pong, 1),
                      "ring3_laps_per_s": round(ring3, 1), "ring3_in_process_laps_per_s": round(ring3_in, 1), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
