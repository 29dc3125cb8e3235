"""The ``safeplan`` command. Subcommands grow with the learner and node-graph issues."""
from __future__ import annotations

import argparse
import sys

COMMANDS = {"bench-shield": "benchmark the safety shield (query latency, rebuild time, memory)"}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="safeplan", description="Safe RL with unsupervised action planning.")
    parser.add_argument("command", choices=sorted(COMMANDS), help="; ".join(f"{k}: {v}" for k, v in COMMANDS.items()))
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    if argv[0] not in COMMANDS:
        print(f"safeplan: unknown command {argv[0]!r}; valid commands: {', '.join(sorted(COMMANDS))}", file=sys.stderr)
        return 2
    if argv[0] == "bench-shield":
        from safeplan_shield.benchmark import main as bench_main
        return bench_main(argv[1:], prog="safeplan bench-shield", default_sizes=(1000, 10000))
    return 2


if __name__ == "__main__":
    sys.exit(main())
