"""The batch messages' wire cost: messaging/cdr.py against rclpy's message objects, per message.

For K copies of goal_nav-sized entries (b_t 66 values, observation 35): writing a StepBatch
and an ActionBatch (records -> bytes; rclpy: build the objects, then serialize_message, which
is what publish does with them) and reading them (bytes -> validated records; rclpy:
deserialize_message, then messages.step_batch_records / action_batch_records).

Usage: python bench/cdr_bench.py [--copies 1 16] [--repeats 2000]
Prints a table, then one JSON line as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import timeit

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from safeplan_interfaces.msg import ActionBatch, StepBatch

from safeplan_shield.core.records import ActionRecord, StepRecord
from safeplan_shield.messaging.cdr import decode_action_batch, decode_step_batch, encode_action_batch, encode_step_batch
from safeplan_shield.messaging.messages import (action_batch_message, action_batch_records, step_batch_message,
                                                step_batch_records)


def per_call_us(function, repeats: int) -> float:
    return min(timeit.repeat(function, number=repeats, repeat=3)) / repeats * 1e6


def measure(copies: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    steps = [StepRecord(k, 5, 0.1, 0.2, False, False, rng.random(66), rng.random(35), k, 0) for k in range(copies)]
    actions = [ActionRecord(k, 5, np.array([1.0]), k) for k in range(copies)]
    stamp = Time(sec=1)
    step_bytes, action_bytes = encode_step_batch(steps, 10**9), encode_action_batch(actions, 10**9)
    return {"copies": copies,
            "step_write_us": per_call_us(lambda: encode_step_batch(steps, 10**9), repeats),
            "step_write_rclpy_us": per_call_us(lambda: serialize_message(step_batch_message(steps, stamp)), repeats),
            "step_read_us": per_call_us(lambda: decode_step_batch(step_bytes, 66, copies), repeats),
            "step_read_rclpy_us": per_call_us(
                lambda: step_batch_records(deserialize_message(step_bytes, StepBatch), 66, copies), repeats),
            "action_write_us": per_call_us(lambda: encode_action_batch(actions, 10**9), repeats),
            "action_write_rclpy_us": per_call_us(lambda: serialize_message(action_batch_message(actions, stamp)), repeats),
            "action_read_us": per_call_us(lambda: decode_action_batch(action_bytes, 1, copies), repeats),
            "action_read_rclpy_us": per_call_us(
                lambda: action_batch_records(deserialize_message(action_bytes, ActionBatch), 1, copies), repeats)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=2000)
    args = parser.parse_args(argv)
    rows = [measure(k, max(1, args.repeats // k)) for k in args.copies]
    print(f"{'K':>3} {'message':>12} {'write us':>9} {'rclpy':>7} {'read us':>8} {'rclpy':>7}")
    for r in rows:
        for kind in ("step", "action"):
            print(f"{r['copies']:>3} {kind.capitalize() + 'Batch':>12} {r[kind + '_write_us']:>9.1f} "
                  f"{r[kind + '_write_rclpy_us']:>7.1f} {r[kind + '_read_us']:>8.1f} {r[kind + '_read_rclpy_us']:>7.1f}")
    print(json.dumps({"bench": "cdr", "rows": [{k: round(v, 1) if isinstance(v, float) else v for k, v in r.items()}
                                               for r in rows]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
