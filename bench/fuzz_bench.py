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

from safeplan_interfaces.msg import Action, ActionBatch, Recovery, Step, StepBatch
from safeplan_shield import DiscreteActions, SafetyShield, ShieldConfig
from safeplan_shield.messaging.messages import (ActionRecord, RecoveryRecord, StepRecord, action_batch_message,
                                      action_batch_records, recovery_message, step_batch_message)
from safeplan_shield.messaging.session import ShieldSession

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
    from safeplan_shield.messaging.twist_filter import TableMapping, TwistFilter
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


def attacks_issue20(tally, rng, n):
    """Issue 20's attacks, each row ending with applied (answered, stored or executed) 0.

    Live over DDS (one process, real ShieldNode): a second step publisher sending self-consistent
    batches, a hit-and-run writer, a 1e5-entry batch and a spoofed fleet source. Pure cores:
    far-future early actions, episode 2^64-1 at a stride-less order (the policy's), out-of-box
    continuous proposals and fleet actions, and 1e300 Twists at cmd_vel_shield. Also counts the
    real messages refused while a second writer was on the topic (``lost_while_contested``)."""
    import time
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from safeplan_shield.core.actions import GridActions
    from safeplan_shield.nodes.shield_node import ShieldNode
    from safeplan_shield.core.step_order import RESYNC_AFTER, StepOrder
    from safeplan_shield.messaging.twist_filter import TableMapping, TwistFilter
    context = rclpy.Context()
    rclpy.init(context=context)
    shield = ShieldNode(context=context, namespace="robot0", parameter_overrides=[Parameter(k, value=v) for k, v in {
        "feature_dim": 2, "n_actions": 3, "copies": 2, "fleet_topic": "/bench/fleet", "diagnostics_period": 0.0}.items()])
    sim, rogue = (rclpy.create_node(name, context=context, namespace="robot0") for name in ("sim_node", "rogue"))
    executor = SingleThreadedExecutor(context=context)
    for node in (shield, sim, rogue):
        executor.add_node(node)
    answered = []
    sim.create_subscription(ActionBatch, "executed_action", answered.append, 1000)
    steps, actions = sim.create_publisher(StepBatch, "step", 1000), sim.create_publisher(ActionBatch, "proposed_action", 1000)

    def spin(condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)

    def batch(t):
        return [StepRecord(k, 0, 0.0, 0.9, False, False, np.zeros(2), np.zeros(0), k) for k in range(2)] if t == 0 else \
            [StepRecord(k, k, 0.0, 0.9, False, False, np.zeros(2), np.zeros(0), k)._replace(step=t) for k in range(2)]

    def real_step(t):  # one real step and its proposal; True when the shield answered it
        records = [r._replace(episode=r.copy) for r in batch(t)]
        before = len(answered)
        steps.publish(step_batch_message(records))
        actions.publish(action_batch_message([ActionRecord(r.episode, r.step, np.array([1.0]), r.copy) for r in records]))
        spin(lambda: len(answered) > before, 1.0)
        return len(answered) > before

    try:
        spin(lambda: steps.get_subscription_count() and actions.get_subscription_count() and answered is not None, 5.0)
        t = 0
        while not real_step(t) and t < 20:  # the first batch binds the stream
            t += 1
        t += 1
        rogue_steps = rogue.create_publisher(StepBatch, "step", 1000)
        spin(lambda: shield.bound["step"].writers(force=True) and len(shield.bound["step"].writers(force=True)) == 2, 5.0)
        stored, lost = len(shield.shield.buffer), 0
        for k in range(30):  # self-consistent batches of another "sim": restarted episodes 0 and 1
            before = len(answered)
            rogue_steps.publish(step_batch_message([r._replace(episode=r.copy, step=k) for r in batch(0)]))
            spin(lambda: False, 0.005)
            tally.add("live", "second_step_publisher", len(answered) == before)
            if k % 10 == 9:
                lost += not real_step(t)
                t += 1
        rogue.destroy_publisher(rogue_steps)
        spin(lambda: len(shield.bound["step"].writers(force=True)) == 1, 5.0)
        tally.rows["live"]["lost_while_contested"]["rejected"] = lost
        for k in range(5):  # hit and run: appear, publish a replay of the last real batch, leave
            hit = rogue.create_publisher(StepBatch, "step", 10)
            spin(lambda: hit.get_subscription_count(), 2.0)
            before = len(answered)
            hit.publish(step_batch_message([r._replace(episode=r.copy) for r in batch(t)]))
            rogue.destroy_publisher(hit)
            spin(lambda: False, 0.05)
            tally.add("live", "hit_and_run_publisher", len(answered) == before)
        for _ in range(RESYNC_AFTER + 1):  # the real stream goes on: at once, or after a resync of its own records
            t += 1
            if real_step(t - 1):
                break
            lost += 1
        else:
            raise AssertionError("the real stream did not resume")
        tally.rows["live"]["lost_while_contested"]["sent"] = 3 + lost - tally.rows["live"]["lost_while_contested"]["rejected"] + \
            tally.rows["live"]["lost_while_contested"]["rejected"]
        tally.rows["live"]["lost_while_contested"]["rejected"] = lost
        huge = StepBatch(steps=[Step(copy=k % 2, feature=[0.0, 0.0]) for k in range(100_000)])
        start, before = time.perf_counter(), shield.bound["step"].refused["oversized"]
        steps.publish(huge)
        spin(lambda: shield.bound["step"].refused["oversized"] > before, 10.0)
        tally.add("live", "batch_1e5_entries", shield.bound["step"].refused["oversized"] > before)
        tally.rows["live"]["batch_1e5_entries"]["refused_in_ms"] = round((time.perf_counter() - start) * 1e3, 1)
        spoof = rogue.create_publisher(Recovery, "/bench/fleet/robot1/shield_node", 10)  # named after another node
        spin(lambda: spoof.get_subscription_count(), 5.0)
        for _ in range(10):
            spoof.publish(recovery_message(RecoveryRecord(1, 999.0, np.array([0.5, 0.5]), np.array([1.0]))))
        spin(lambda: shield.refused_counts()["refused_publisher_not_allowed"] >= 10, 5.0)
        for _ in range(10):
            tally.add("live", "spoofed_fleet_source", True)
        tally.rows["live"]["spoofed_fleet_source"]["applied"] = shield.session.fleet_received
        tally.rows["live"]["spoofed_fleet_source"]["rejected"] = shield.refused_counts()["refused_publisher_not_allowed"]
        assert len(shield.shield.buffer) == stored
    finally:
        executor.shutdown()
        for node in (shield, sim, rogue):
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    session = ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=2)
    first = [r._replace(episode=r.copy) for r in batch(0)]
    session.on_step_batch(step_batch_message(first))
    session.on_action_batch(action_batch_message([ActionRecord(0, 0, np.array([1.0]), 0), ActionRecord(1, 0, np.array([1.0]), 1)]))
    session.on_action_batch(action_batch_message([ActionRecord(0, 1, np.array([2.0]), 0),
                                                  ActionRecord(1, 1, np.array([2.0]), 1)]))  # the real next ones, early: held
    for k in range(n):
        copy = int(rng.integers(2))
        key = [(copy, 3 + k), (5 + 2 * k + copy, 0), (2**64 - 1, k)][k % 3]
        before = dict(session.early)
        session.on_action(ActionRecord(key[0], key[1], np.array([1.0]), copy))
        tally.add("pure", "far_future_early_action", session.early == before)
    _, answer = session.on_step_batch(step_batch_message([r._replace(step=1) for r in first]))
    assert answer is not None and [e.action_row.tolist() for e in answer] == [[2.0], [2.0]]  # the real ones survived
    order = StepOrder()  # the policy's: no stride
    order.accept(batch(0))
    for k in range(n):
        tally.add("pure", "episode_2^64-1", order.check([r._replace(episode=2**64 - 1 - k, step=0) for r in batch(0)]) is not None)
    box = GridActions((-1.0, -1.0), (1.0, 1.0))
    grid = ShieldSession(SafetyShield(2, box), copies=1)
    grid.on_step_batch(step_batch_message(batch(0)[:1]))
    for k in range(n):
        bad = np.array([1e300, 0.0]) if k % 2 else np.array([0.0, -1.0 - 1e-9 * (k + 1)])
        refused = grid.on_action_batch(action_batch_message([ActionRecord(0, 0, bad, 0)])) is None
        try:
            grid.add_shared(np.zeros(2), bad, 0.0)
            stored = True
        except ValueError:
            stored = False
        tally.add("pure", "out_of_box_action", refused and not stored)
    mapping = TableMapping.navigation()
    twist_filter = TwistFilter(SafetyShield(4, mapping.action_space), mapping, 1e6)
    twist_filter.on_state_batch(step_batch_message([StepRecord(0, 0, 0.0, 0.1, False, False, np.zeros(4), np.zeros(0), 0)]), 0, 0.0)
    for k in range(n):
        twist = rng.choice([1e300, -1e300, 5.0, -7.0], 6)
        out = twist_filter.on_twist(twist, 1.0).twist
        tally.add("pure", "cmd_vel_huge_twist", bool(np.all(np.abs(out[:3]) <= 1.0) and np.all(np.abs(out[3:]) <= 3.0)))


class _Payload:
    """A pickle that would create ``marker`` when unpickled (what a hostile checkpoint carries)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def attacks_checkpoints(tally, n):
    """checkpoint_announce attacks on the policy node's gate (learning.checkpoint_trust.CheckpointGate):
    a malicious pickle with its true digest, a path outside the folder, a symlink out, a FIFO, an
    oversized file, a wrong digest and junk JSON. Applied = weights loaded or the marker created."""
    import hashlib
    import os
    import tempfile
    from pathlib import Path
    import torch
    from safeplan_learner.learning.checkpoint_trust import CheckpointGate, CheckpointRef, CheckpointRefused, encode_announce
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder, outside, marker = tmp / "checkpoints", tmp / "elsewhere", tmp / "MARKER"
        folder.mkdir()
        outside.mkdir()
        torch.save({"epoch": 1, "payload": _Payload(marker)}, folder / "evil.pt")
        torch.save({"epoch": 1, "ac": {}}, outside / "good.pt")
        (folder / "big.pt").write_bytes(b"\0" * 4096)
        os.symlink(outside / "good.pt", folder / "link.pt")
        os.mkfifo(folder / "fifo.pt")
        digest = lambda path: hashlib.sha256(Path(path).read_bytes()).hexdigest()  # noqa: E731
        announces = {
            "malicious_pickle": encode_announce(CheckpointRef(str(folder / "evil.pt"), digest(folder / "evil.pt"), 1)),
            "outside_folder": encode_announce(CheckpointRef(str(outside / "good.pt"), digest(outside / "good.pt"), 1)),
            "dotdot_path": encode_announce(CheckpointRef(str(folder / ".." / "elsewhere" / "good.pt"), "0" * 64, 1)),
            "symlink_out": encode_announce(CheckpointRef(str(folder / "link.pt"), digest(outside / "good.pt"), 1)),
            "fifo": encode_announce(CheckpointRef(str(folder / "fifo.pt"), "0" * 64, 1)),
            "oversized": encode_announce(CheckpointRef(str(folder / "big.pt"), digest(folder / "big.pt"), 1)),
            "wrong_digest": encode_announce(CheckpointRef(str(folder / "evil.pt"), "1" * 64, 1)),
            "junk_announce": "x" * 5000}
        gate = CheckpointGate(folder, max_bytes=2048)
        applied = []
        for k in range(n):
            for kind, data in announces.items():
                try:
                    gate.receive(data, lambda state, file: applied.append(file))
                    refused = False
                except CheckpointRefused:
                    refused = True
                tally.add("checkpoint", kind, refused and not applied and not marker.exists())


def attacks_records(tally, seed):
    """The recorder core under issue 20's record attacks, on real goal_nav episodes (2 copies): one hostile
    message of each kind inside an episode, 64 future episode ids, and forged final steps for a future
    episode. Applied = an episode lost or changed, or a file opened for a forged id."""
    import sys
    import tempfile
    from pathlib import Path
    here = Path(__file__).resolve().parent
    sys.path[:0] = [str(here.parent / "tests")]
    from episode_helpers import record_episodes
    from safeplan_sim.mcap_io import ActionData, InterventionData, PolicyInfoData, StepRecord, encode
    from safeplan_sim.recorder import EpisodeRecorder
    feature, obs = 66, 35

    def run(folder, inject):
        class Tapped(EpisodeRecorder):
            def add(self, topic, copy, episode, step, cdr, log_time_ns, final=False):
                for injected, record in inject(topic, copy, episode, step):
                    super().add(injected, record.copy, record.episode, record.step, encode(record), log_time_ns)
                return super().add(topic, copy, episode, step, cdr, log_time_ns, final)
        recorder = Tapped(folder, custom_data={"task": "goal_nav", "seed": seed, "copies": 2}, grace_ns=0)
        paths = record_episodes(folder, "goal_nav", seed=seed, episodes=4, max_episode_steps=12, copies=2, recorder=recorder)
        return recorder, [p.name for p in paths], sorted(p.name for p in Path(folder).iterdir())

    def hostile(copy, episode, step):
        good = StepRecord(episode, step, 0.5, 0.0, False, False, np.zeros(feature), np.zeros(obs), copy)
        return [("/step", good._replace(cost=math.nan)), ("/step", good._replace(feature=np.zeros(7))),
                ("/executed_action", ActionData(copy, episode, step, np.array([math.nan]))),
                ("/intervention", InterventionData(copy, episode, step, 99, 0, 2, np.array([1.0]), np.array([1.0]))),
                ("/policy_info", PolicyInfoData(copy, episode, step, math.nan, 0.0, 0.0, 0))]

    def future(copy, episode, step):
        return [("/step", StepRecord(j % 2 + 2 * (3 + j), 0, 0.0, 0.0, j % 3 == 0, False, np.zeros(feature), np.zeros(obs), j % 2)) for j in range(64)]

    def forged_final(copy, episode, step):
        forged = StepRecord(2, 0, 0.0, 1.0, True, False, np.zeros(feature), np.zeros(obs), 0)
        return [("/step", forged), ("/step", forged._replace(step=7)), ("/step", forged._replace(episode=4))]
    with tempfile.TemporaryDirectory() as tmp:
        _, clean, _ = run(Path(tmp) / "clean", lambda *ids: [])
        for kind, attack, count in (("hostile_message_in_episode", hostile, 5), ("future_episode_ids", future, 64),
                                    ("forged_final_step", forged_final, 3)):
            once = []

            def inject(topic, copy, episode, step, attack=attack, once=once):
                if (topic, copy, episode, step) == ("/step", 0, 0, 4) and not once:
                    once.append(1)
                    return attack(copy, episode, step)
                return []
            recorder, paths, files = run(Path(tmp) / kind, inject)
            intact = paths == clean and files == clean
            for k in range(count):
                tally.add("recorder", kind, intact and recorder.dropped == count)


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
    parser.add_argument("--attacks", type=int, default=1000, help="issue 20's attacks: pure-core messages per class (0 = none)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", "overflow encountered in cast", RuntimeWarning)  # 1e308 -> float32 inf: refused
    tally = Tally()
    for k, fuzz in enumerate((fuzz_sim, fuzz_shield, fuzz_policy, fuzz_cmd_vel)):
        fuzz(tally, np.random.default_rng([args.seed, k]), args.n)
    if args.attacks:
        attacks_issue20(tally, np.random.default_rng([args.seed, 9]), args.attacks)
        attacks_checkpoints(tally, max(1, args.attacks // 100))
        attacks_records(tally, args.seed + 3)
    if args.files:
        fuzz_episode_files(tally, args.seed, args.files)
    print(f"{'node':8} {'class':28} {'sent':>6} {'rejected':>8} {'applied':>7}")
    for node, rows in tally.rows.items():
        for kind, row in sorted(rows.items()):
            extra = "".join(f"  {k} {v}" for k, v in row.items() if k not in ("sent", "rejected", "applied"))
            print(f"{node:8} {kind:28} {row['sent']:6d} {row['rejected']:8d} {row['applied']:7d}{extra}")
    print(json.dumps({"nodes": {node: {kind: dict(row) for kind, row in sorted(rows.items())}
                                for node, rows in tally.rows.items()}}))


if __name__ == "__main__":
    main()
