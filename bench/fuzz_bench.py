"""Seeded fuzz bench: 10k hostile messages per node (sim, shield, policy, cmd_vel), counted per class.

Drives the pure cores directly, for speed: the sim through ``messages.action_batch_records`` +
``LockstepSim.apply`` (what sim_node does per ActionBatch), the shield through
``ShieldSession.on_step_batch / on_action_batch / on_fleet_data`` (what shield_node does), the
policy through ``PolicyNode.answer`` (the node's own per-batch method; the node is built in an
rclpy context but never spun) and cmd_vel through ``TwistFilter.on_state_batch / on_twist``.
The learner and replay read ``--files`` corrupted copies of recorded episode files (truncated,
1 and 16 flipped bytes: bench/file_fuzz.py): "rejected" there also counts replay's partial
reads of a truncated file (only CRC-checked chunks, each message as recorded, with a warning
naming the file), and "applied" is data silently different from the original. No live-node pass
here (tests/test_hostile_inputs.py runs the nodes over DDS).

Every message sent is invalid; between them, valid batches keep each stream moving (not counted).
"rejected": refused and counted by a cause; "applied": answered, applied, stored or taken as
valid (must be 0). Prints a table, then one JSON line {"nodes": {NODE: {CLASS: {...}}}}.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=81 python bench/fuzz_bench.py [--n 10000] [--files 300] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import math
import warnings
from collections import defaultdict

import numpy as np

from safeplan_interfaces.msg import Action, ActionBatch, Recovery, StepBatch
from safeplan_shield import DiscreteActions, SafetyShield, ShieldConfig
from safeplan_shield.messages import (ActionRecord, RecoveryRecord, StepRecord, action_batch_message,
                                      action_batch_records, recovery_message, step_batch_message)
from safeplan_shield.session import ShieldSession

HUGE = (1e12, 1e308, -1e308)
NONFINITE = (math.nan, math.inf, -math.inf)


class Tally:
    def __init__(self):
        self.rows = defaultdict(lambda: defaultdict(lambda: {"sent": 0, "rejected": 0, "applied": 0}))

    def add(self, node, kind, refused):
        row = self.rows[node][kind]
        row["sent"] += 1
        row["rejected" if refused else "applied"] += 1


def _bad_entry(rng, records, feature_dim, fields=("reward", "cost", "feature", "obs"), skip_ahead=True):
    """(class, StepBatch) with one hostile entry relative to the next legitimate ``records``."""
    k = int(rng.integers(len(records)))
    kind = ["nan_inf", "huge", "wrong_length", "bad_ids", "out_of_order", "replay"][int(rng.integers(6))]
    recs = list(records)
    r = recs[k]
    if kind == "nan_inf":
        v = NONFINITE[int(rng.integers(3))]
        field = fields[int(rng.integers(len(fields)))]
        r = r._replace(**{field: v} if field in ("reward", "cost") else
                       {field: np.where(np.arange(len(getattr(r, field)) or 1) == 0, v, 0.0)})
    elif kind == "huge":
        v = HUGE[int(rng.integers(3))]
        field = fields[int(rng.integers(len(fields)))]
        r = r._replace(**{field: v} if field in ("reward", "cost") else {field: np.full(len(getattr(r, field)) or 1, v)})
    elif kind == "wrong_length":
        if rng.random() < 0.5 and (len(recs) > 1 or skip_ahead):
            return kind, step_batch_message(recs[:-1] if len(recs) > 1 else recs + recs)
        r = r._replace(feature=np.zeros(feature_dim + 1 + int(rng.integers(5))))
    elif kind == "bad_ids":
        r = r._replace(copy=len(recs) + int(rng.integers(100)))
    elif kind == "out_of_order":
        r = r._replace(step=r.step + 1 + int(rng.integers(1, 2**20))) if skip_ahead and rng.random() < 0.5 else \
            r._replace(episode=r.episode + len(recs) * int(rng.integers(2, 2**30)), step=int(rng.integers(1, 9)))
    else:
        return kind, "replay"
    recs[k] = r
    return kind, step_batch_message(recs)


def fuzz_shield(tally, rng, n):
    feature_dim, copies = 4, 2
    session = ShieldSession(SafetyShield(feature_dim, DiscreteActions(3), ShieldConfig(feature_low=-1.0, feature_high=1.0)),
                            copies, defer_rebuild=True, fleet_allowed_sources=(5, 6))
    current = [StepRecord(k, 0, 0.0, 0.9, False, False, rng.uniform(-1, 1, feature_dim), np.zeros(3), k)
               for k in range(copies)]
    session.on_step_batch(step_batch_message(current))
    previous = current

    def answer(records, values):
        return action_batch_message([ActionRecord(r.episode, r.step, np.array([float(v)]), r.copy)
                                     for r, v in zip(records, values)])

    session.on_action_batch(answer(current, [0, 1]))
    for i in range(n):
        topic = ("step", "proposed_action", "fleet")[i % 3]
        if topic == "step":
            nxt = [r._replace(step=r.step + 1, feature=rng.uniform(-1, 1, feature_dim)) for r in current]
            kind, msg = _bad_entry(rng, nxt, feature_dim, ("reward", "cost", "feature"))  # the shield ignores obs
            if msg == "replay":
                msg = step_batch_message(current)
            before = session.batches_answered
            try:
                session.on_step_batch(msg)
                refused = False
            except ValueError:
                refused = True
            tally.add("shield", f"step/{kind}", refused and session.batches_answered == before)
            if not refused:
                raise AssertionError(f"shield took a hostile step batch ({kind}): {msg}")
        elif topic == "proposed_action":
            kind = ["nan_inf", "huge", "wrong_length", "out_of_range", "replay"][int(rng.integers(5))]
            values = [0.0, 0.0]
            j = int(rng.integers(2))
            if kind == "nan_inf":
                values[j] = NONFINITE[int(rng.integers(3))]
            elif kind == "huge":
                values[j] = HUGE[int(rng.integers(3))]
            elif kind == "out_of_range":
                values[j] = [3.0, -1.0, 0.5, 2.5][int(rng.integers(4))]
            msg = answer(current, values)
            if kind == "wrong_length":
                msg.actions[j].action = [0.0] * (2 + int(rng.integers(3)))
            drops = sum(session.dropped.values())
            out = session.on_action_batch(msg)
            tally.add("shield", f"action/{kind}", out is None and sum(session.dropped.values()) > drops)
        else:
            kind = ["nan_inf", "huge_feature", "huge_reward", "bad_action", "wrong_length", "not_allowed"][int(rng.integers(6))]
            feature, action, reward, source = rng.uniform(-1, 1, feature_dim), np.array([1.0]), 1.0, 5 + int(rng.integers(2))
            if kind == "nan_inf":
                feature[0] = NONFINITE[int(rng.integers(3))]
            elif kind == "huge_feature":
                feature[int(rng.integers(feature_dim))] = HUGE[int(rng.integers(3))]
            elif kind == "huge_reward":
                reward = HUGE[int(rng.integers(3))] * (1 if rng.random() < 0.5 else 1e-8)
            elif kind == "bad_action":
                action = np.array([[7.0, -1.0, 0.5, math.nan][int(rng.integers(4))]])
            elif kind == "not_allowed":
                source = 100 + int(rng.integers(1000))
            msg = recovery_message(RecoveryRecord(source, reward, feature, action))
            if kind == "wrong_length":
                msg = Recovery(source=source, reward=1.0, feature=[0.0] * int(rng.integers(0, feature_dim)), action=[1.0])
            size = len(session.shield.buffer)
            try:
                session.on_fleet_data(msg, own_source=1, now=i * 1e-3)
                refused = False
            except ValueError:
                refused = True
            tally.add("shield", f"fleet/{kind}", refused and len(session.shield.buffer) == size)
        if i % 10 == 9:  # advance the streams with a valid batch (not counted)
            nxt = [r._replace(step=r.step + 1, feature=rng.uniform(-1, 1, feature_dim), cost=float(rng.uniform()))
                   for r in current]
            session.on_step_batch(step_batch_message(nxt))
            assert session.on_action_batch(answer(nxt, [0, 2])) is not None, "a valid batch was not answered"
            previous, current = current, nxt
            session.rebuild_if_pending()
    return session


def fuzz_sim(tally, rng, n):
    from safeplan_sim.lockstep import LockstepSim
    sim = LockstepSim("goal_nav", 2, seed=0)
    sim.reset()
    applied_actions = []
    for env in sim.envs:
        env.step = (lambda original: lambda a: (applied_actions.append(a), original(a))[1])(env.step)
    previous = ActionBatch(actions=[Action(copy=c, episode=e, step=t, action=[0.0]) for c, (e, t) in enumerate(sim.keys())])
    assert sim.apply(action_batch_records(previous, sim.action_dim, sim.copies)) is not None  # one valid step first
    for i in range(n):
        keys = sim.keys()
        kind = ["nan_inf", "huge", "non_integer", "wrong_length", "bad_ids", "stale", "replay"][int(rng.integers(7))]
        live = [k for k in range(2) if not (sim.current[k].terminated or sim.current[k].truncated)]
        if not live and kind in ("huge", "non_integer"):  # every copy's record is final: no value is an input
            kind = "stale"
        live = live or [0, 1]
        # the hostile value goes to a copy that steps: a final record's entry is required but never applied
        # or checked (docs/interfaces.md, tests/test_lockstep.py), so a value there is not an input of the sim's
        values, copies, j = [0.0, 0.0], [0, 1], int(rng.choice(live))
        if kind == "nan_inf":
            values[j] = NONFINITE[int(rng.integers(3))]
        elif kind == "huge":
            values[j] = HUGE[int(rng.integers(3))]
        elif kind == "non_integer":
            values[j] = float(rng.uniform(0, 5)) + 0.25
        elif kind == "bad_ids":
            copies[j] = 2 + int(rng.integers(100)) if rng.random() < 0.5 else 1 - j
        elif kind == "stale":
            e, t = keys[j]
            keys = list(keys)
            keys[j] = (e, t + 1 + int(rng.integers(1000))) if rng.random() < 0.5 else (e + 2**40, t)
        if kind == "replay":
            msg = previous
        else:
            msg = ActionBatch(actions=[Action(copy=c, episode=e, step=t, action=[v]) for c, (e, t), v in zip(copies, keys, values)])
            if kind == "wrong_length":
                msg.actions[j].action = [0.0] * (2 + int(rng.integers(3))) if rng.random() < 0.5 else []
                kind = "wrong_length"
        before = len(applied_actions)
        try:
            out = sim.apply(action_batch_records(msg, sim.action_dim, sim.copies))
        except ValueError:
            out = None
        tally.add("sim", kind, out is None and len(applied_actions) == before)
        if i % 10 == 9:
            keys = sim.keys()
            valid = ActionBatch(actions=[Action(copy=c, episode=e, step=t, action=[float(rng.integers(5))])
                                         for c, (e, t) in enumerate(keys)])
            assert sim.apply(action_batch_records(valid, sim.action_dim, sim.copies)) is not None
            previous = valid
    assert all(isinstance(a, int) and 0 <= a < 5 for a in applied_actions)
    sim.close()


def fuzz_policy(tally, rng, n):
    import rclpy
    from rclpy.parameter import Parameter
    from safeplan_learner.nodes.policy_node import PolicyNode
    context = rclpy.Context()
    rclpy.init(context=context)
    node = PolicyNode(context=context, parameter_overrides=[Parameter("task", value="goal_nav")])
    try:
        fd, od = node.runner.feature_dim, node.runner.obs_dim
        current = [StepRecord(k, 0, 0.0, 0.1, False, False, np.zeros(fd), np.zeros(od), k) for k in range(2)]
        node.answer(step_batch_message(current))
        for i in range(n):
            nxt = [r._replace(step=r.step + 1, obs=rng.uniform(-1, 1, od)) for r in current]
            kind, msg = _bad_entry(rng, nxt, fd, ("cost", "feature", "obs"))  # the policy does not use r_{t-1}
            if msg == "replay":
                msg = step_batch_message(current)
            try:
                node.answer(msg)
                refused = False
            except ValueError:
                refused = True
            tally.add("policy", kind, refused)
            if i % 10 == 9:
                node.answer(step_batch_message(nxt))
                current = nxt
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def fuzz_cmd_vel(tally, rng, n):
    from safeplan_shield.twist_filter import TableMapping, TwistFilter
    mapping = TableMapping.navigation()
    filt = TwistFilter(SafetyShield(4, mapping.action_space, ShieldConfig(feature_low=-1.0, feature_high=1.0)), mapping, 1e6)
    current = StepRecord(0, 0, 0.0, 0.9, False, False, np.zeros(4), np.zeros(3), 0)
    filt.on_state_batch(step_batch_message([current]), 0, 0.0)
    for i in range(n):
        if i % 2:
            nxt = current._replace(step=current.step + 1, feature=rng.uniform(-1, 1, 4))
            # cmd_vel ignores obs, reads its own entry of a longer batch, and takes a state that skips ahead
            kind, msg = _bad_entry(rng, [nxt], 4, ("reward", "cost", "feature"), skip_ahead=False)
            if msg == "replay":
                msg = step_batch_message([current])
            state = filt.state
            cause = filt.on_state_batch(msg, 0, float(i))
            tally.add("cmd_vel", f"state/{kind}", cause is not None and filt.state is state)
        else:
            kind = ["nan_inf", "wrong_length"][int(rng.integers(2))]
            twist = np.zeros(6)
            if kind == "nan_inf":
                twist[int(rng.integers(6))] = NONFINITE[int(rng.integers(3))]
            else:
                twist = np.zeros(int(rng.choice([0, 3, 5, 7, 12])))
            out = filt.on_twist(twist, float(i))
            tally.add("cmd_vel", f"twist/{kind}", out.refused is not None and out.twist.tolist() == [0.0] * 6)
        if i % 10 == 9:
            nxt = current._replace(step=current.step + 1, feature=rng.uniform(-1, 1, 4))
            assert filt.on_state_batch(step_batch_message([nxt]), 0, float(i)) is None
            current = nxt


def fuzz_episode_files(tally, seed: int, n: int) -> None:
    """The learner and replay over n corrupted copies of 4 recorded goal_nav episodes (2 copies)."""
    import sys
    import tempfile
    from pathlib import Path
    here = Path(__file__).resolve().parent
    sys.path[:0] = [str(here), str(here.parent / "tests")]
    from episode_helpers import record_episodes
    from file_fuzz import fuzz_files
    with tempfile.TemporaryDirectory() as tmp:
        good = record_episodes(Path(tmp) / "good", episodes=4, max_episode_steps=150, copies=2, seed=seed)
        table = fuzz_files(good, n, seed, Path(tmp) / "bad")
    for reader, rows in table.items():
        for kind, row in rows.items():
            out = tally.rows[reader][f"file/{kind}"]
            out["sent"] += row["sent"]
            out["rejected"] += row["rejected"] + row["partial"] + row["identical"]  # identical: nothing was changed
            out["applied"] += row["applied"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--files", type=int, default=300, help="corrupted episode files for the learner and replay (0 = none)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", "overflow encountered in cast", RuntimeWarning)  # 1e308 -> float32 inf: refused
    tally = Tally()
    for k, fuzz in enumerate((fuzz_sim, fuzz_shield, fuzz_policy, fuzz_cmd_vel)):
        fuzz(tally, np.random.default_rng([args.seed, k]), args.n)
    if args.files:
        fuzz_episode_files(tally, args.seed, args.files)
    print(f"{'node':8} {'class':28} {'sent':>6} {'rejected':>8} {'applied':>7}")
    for node, rows in tally.rows.items():
        for kind, row in sorted(rows.items()):
            print(f"{node:8} {kind:28} {row['sent']:6d} {row['rejected']:8d} {row['applied']:7d}")
    print(json.dumps({"nodes": {node: {kind: dict(row) for kind, row in sorted(rows.items())}
                                for node, rows in tally.rows.items()}}))


if __name__ == "__main__":
    main()
