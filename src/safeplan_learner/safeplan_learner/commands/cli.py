"""The ``safeplan`` command.

    safeplan train --task goal_nav --algo ppo_buffer --steps N --seed S --out DIR [--resume] [--set algo.pi_lr=1e-3]
    safeplan graph --task goal_nav --algo ppo_buffer --steps N [--robots R] [--copies K] --out DIR
    safeplan replay FILE.mcap [--fast] [--verify] [--video out.mp4]
    safeplan experiment {table1,table2,plan_horizon,threshold,all} --budget {smoke,small,paper} --out DIR
    safeplan evaluate --checkpoint PATH --episodes M [--no-shield]
    safeplan bench-shield [benchmark options]
"""
from __future__ import annotations

import argparse
import json
import sys

import yaml

COMMANDS = {"train": "train an algorithm on a task (in-process trainer)",
            "graph": "train through the ROS 2 node graph (sim, policy, shield, recorder, learner processes)",
            "replay": "republish, verify or render a recorded episode (MCAP)",
            "experiment": "rerun the paper's Table I, Table II, threshold ablation and figures (resumable grid)",
            "evaluate": "test a trained policy as deployed, with its shield when it has one",
            "bench-shield": "benchmark the safety shield (query latency, rebuild time, memory)"}


def _train(argv) -> int:
    from ..algos.registry import ALGOS
    parser = argparse.ArgumentParser(prog="safeplan train", description=COMMANDS["train"])
    parser.add_argument("--task", default="goal_nav", help="goal_nav, push_nav, survival_nav, fetch_push, pen, egg")
    parser.add_argument("--algo", default="ppo_buffer", help=", ".join(ALGOS))
    parser.add_argument("--steps", type=int, default=20_000, help="env steps (rounded up to whole epochs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="run folder (default runs/<task>-<algo>-s<seed>)")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config/algos value, e.g. train.n_envs=8 or shield.cluster_rule=cbrt")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"safeplan train: --set needs SECTION.KEY=VALUE, got {item!r}", file=sys.stderr)
            return 2
        overrides[key] = yaml.safe_load(value)
    out = args.out or f"runs/{args.task}-{args.algo}-s{args.seed}"
    from .train import train
    try:
        summary = train(args.task, args.algo, args.steps, args.seed, out, args.resume, overrides, args.quiet)
    except ValueError as error:
        print(f"safeplan train: {error}", file=sys.stderr)
        return 2
    print(f"{summary['algo']} on {summary['task']}: {summary['epochs']} epochs, {summary['env_steps']} env steps, "
          f"{summary['cumulative_failures']} failures, {summary['interventions']} shield interventions, "
          f"final return {summary['final_return']}, buffer {summary['buffer_size']} recoveries -> {summary['out']}"
          + (" (interrupted; resume with --resume)" if summary["interrupted"] else ""))
    print(json.dumps(summary))
    return 130 if summary["interrupted"] else 0


def _graph(argv) -> int:
    from ..recorded.rollout_learner import GRAPH_ALGOS
    parser = argparse.ArgumentParser(prog="safeplan graph", description=COMMANDS["graph"])
    parser.add_argument("--task", default="goal_nav", help="goal_nav, push_nav, survival_nav, fetch_push, pen, egg")
    parser.add_argument("--algo", default="ppo_buffer", help=", ".join(GRAPH_ALGOS))
    parser.add_argument("--steps", type=int, default=20_000, help="env steps the learner trains on")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--robots", type=int, default=1, help="sim+shield pairs, each under /robot<i>, sharing recoveries")
    parser.add_argument("--copies", type=int, default=1, help="vectorised task copies K per sim node")
    parser.add_argument("--steps-per-epoch", type=int, default=4000, help="env steps per learner update")
    parser.add_argument("--out", default=None, help="run folder (default runs/graph-<task>-<algo>-s<seed>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--shape", default="loop", help="loop (default): each robot's sim, policy and shield in one "
                        "process, the recorder in another; composed: all four in one; processes: one per node")
    args = parser.parse_args(argv)
    out = args.out or f"runs/graph-{args.task}-{args.algo}-s{args.seed}"
    from .graph import run_graph
    try:
        summary = run_graph(args.task, args.algo, args.steps, args.seed, out, args.robots, args.copies,
                            args.steps_per_epoch, args.quiet, args.shape)
    except (ValueError, RuntimeError) as error:
        print(f"safeplan graph: {error}", file=sys.stderr)
        return 2
    trained, recorded = summary["trained"], summary["recorded"]
    print(f"{summary['algo']} on {summary['task']} through the node graph ({summary['robots']} robot(s) x "
          f"{summary['copies']} copies), {summary['epochs']} epochs" + (" (interrupted)" if summary["interrupted"] else ""))
    for name, counts in (("trained", trained), ("recorded", recorded)):
        print(f"  {name + ':':<17}{counts['episodes']} episodes, {counts['steps']} steps, {counts['failures']} failures, "
              f"{counts['interventions']} shield interventions")
    print(f"  episodes (MCAP): {', '.join(summary['mcap_folders'])}")
    print(f"  checkpoint:      {summary['checkpoint']}")
    causes = summary["failure_causes"]
    named = ", ".join(f"{key[len('failures_'):]} {n}" for key, n in causes.items()
                      if key.startswith("failures_") and n)
    print(f"  failure causes:  {causes['failures']} failures in {causes['episodes']} recorded episodes"
          + (f" ({named}); lead >= 3 steps: {causes['lead_3plus']}" if causes["failures"] else "")
          + f"; {causes['danger_steps']} danger steps")
    if summary["shield_buffers"]:
        print(f"  shield buffers:  {', '.join(summary['shield_buffers'])}")
    if summary["unclean_exits"]:
        print(f"  nodes that did not stop cleanly: {summary['unclean_exits']}", file=sys.stderr)
    if summary["stalled"]:
        print(f"safeplan graph: stalled: {summary['stalled']}", file=sys.stderr)
    print(json.dumps(summary))
    return 130 if summary["interrupted"] else (1 if summary["unclean_exits"] or summary["stalled"] else 0)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: safeplan {" + ",".join(COMMANDS) + "} ...\n")
        for name, text in COMMANDS.items():
            print(f"  {name:14s} {text}")
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"safeplan: unknown command {command!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    if command == "train":
        return _train(rest)
    if command == "graph":
        return _graph(rest)
    if command == "replay":
        from .replay import main as replay_main
        return replay_main(rest)
    if command == "experiment":
        from .experiment import experiment_main
        return experiment_main(rest)
    if command == "evaluate":
        from .experiment import evaluate_main
        return evaluate_main(rest)
    from safeplan_shield.core.benchmark import main as bench_main
    return bench_main(rest, prog="safeplan bench-shield", default_sizes=(1000, 10000))


if __name__ == "__main__":
    sys.exit(main())
