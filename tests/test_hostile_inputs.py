"""No single message may take the graph down, poison D, or be answered when invalid.

Cores first (plain pytest: StepOrder, the session's step order and fleet trust model, flags at
the messages level), then a seeded fuzz test per node over rclpy (sim, shield, policy,
cmd_vel), then a K=4 sim + policy + shield graph that takes one hostile message per topic.
"""
import math
import random
import time

import numpy as np
import pytest

from safeplan_interfaces.msg import Action, ActionBatch, Recovery, Step, StepBatch
from safeplan_shield import DiscreteActions, SafetyShield, ShieldConfig
from safeplan_shield.messaging.messages import (ActionRecord, RecoveryRecord, StepRecord, action_batch_message,
                                      recovery_message, step_batch_message, step_message, step_record)
from safeplan_shield.messaging.session import DROP_CAUSES, DroppedInput, ShieldSession
from safeplan_shield.core.step_order import StepOrder, TokenBucket

SEED = 1234


def rec(copy, episode, step, cost=0.1, reward=0.0, feature=(0.0, 0.0), final=False):
    return StepRecord(episode, step, reward, cost, final, False, np.asarray(feature, float), np.zeros(0), copy)


def answers(records, values):
    return action_batch_message([ActionRecord(r.episode, r.step, np.array([float(v)]), r.copy)
                                 for r, v in zip(records, values)])


def zero_drops(**counts):
    return {**dict.fromkeys(DROP_CAUSES, 0), **counts}


# --- cores ----------------------------------------------------------------------------------------
def test_step_order_per_copy():
    order = StepOrder(episode_stride=2)
    assert order.cause(rec(0, 1, 0)) == "out_of_order_step"  # copy 0 runs episodes 0, 2, 4, ...
    order.accept([rec(0, 0, 0), rec(1, 1, 0)])
    assert order.cause(rec(0, 0, 0)) == "replayed_step"
    assert order.cause(rec(0, 0, 2)) == "out_of_order_step"  # skips step 1
    assert order.cause(rec(0, 0, 1)) is None
    assert order.cause(rec(0, 2, 0)) is None  # the old episode cut off: the next id, step 0
    assert order.cause(rec(0, 2, 3)) == "out_of_order_step"  # a new episode must start at step 0
    assert order.cause(rec(0, 4, 0)) == "out_of_order_step"  # not the copy's next episode id
    order.accept([rec(0, 0, 1, final=True)])
    assert order.cause(rec(0, 0, 2)) == "out_of_order_step"  # nothing follows a final record in its episode
    assert order.cause(rec(0, 2, 0)) is None
    assert StepOrder().cause(rec(3, 10**12, 7)) is None  # no stride: the first record is the copy's position
    bucket = TokenBucket(rate=1.0, burst=2, now=0.0)
    assert [bucket.take(0.0) for _ in range(3)] == [True, True, False]
    assert bucket.take(0.5) is False and bucket.take(1.0) is True and bucket.take(-5.0) is False


def test_a_rebind_adopts_a_restarted_sim_at_once_and_the_bound_writer_resyncs_after_three_records():
    order = StepOrder(episode_stride=2)
    order.accept([rec(0, 40, 7), rec(1, 41, 7)])
    assert order.check([rec(0, 0, 0), rec(1, 1, 0)]) == "out_of_order_step"  # one stray record moves nothing
    assert order.check([rec(0, 40, 8), rec(1, 41, 8)]) is None and order.resyncs == 0
    order.accept([rec(0, 40, 8), rec(1, 41, 8)])
    order.rebind()  # the stream's bound publisher changed (publisher_binding): the next records set the position
    restarted = [[rec(0, 0, t), rec(1, 1, t)] for t in range(4)]
    assert order.check(restarted[0]) is None and order.resyncs == 1
    order.accept(restarted[0])
    assert order.check([rec(0, 1, 0), rec(1, 1, 0)]) == "out_of_order_step"  # the stride still holds after a rebind
    # the same (bound) writer whose records 1..3 never reached the check: its records from step 4 on
    # skip ahead; after three that follow each other, the copies adopt them (records of any other writer
    # are refused by the binding before this check, so they cannot start such a run)
    later = [[rec(0, 0, t), rec(1, 1, t)] for t in range(4, 8)]
    assert [order.check(b) for b in later[:2]] == ["out_of_order_step"] * 2 and order.check(later[2]) is None
    order.accept(later[2])
    assert order.resyncs == 3 and order.check(later[3]) is None


def test_without_a_stride_an_episode_id_moves_forward_by_a_bounded_step():
    order = StepOrder(max_episode_advance=4)
    order.accept([rec(0, 3, 9)])
    assert order.cause(rec(0, 2**64 - 1, 0)) == "out_of_order_step"  # one forged id cannot jump past every real one
    assert order.cause(rec(0, 8, 0)) == "out_of_order_step" and order.cause(rec(0, 7, 0)) is None
    with pytest.raises(ValueError, match="max_episode_advance"):
        StepOrder(max_episode_advance=0)


def test_session_refuses_replayed_and_out_of_order_step_batches_and_never_answers_them():
    session = ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=2, defer_rebuild=True)
    first = [rec(0, 0, 0, cost=0.9), rec(1, 1, 0, cost=0.9)]
    session.on_step_batch(step_batch_message(first))
    assert len(session.on_action_batch(answers(first, [2, 2]))) == 2
    hostile = {"replayed_step": [first],
               "out_of_order_step": [[rec(0, 0, 1000), rec(1, 1, 1000)],  # 1000 ahead
                                     [rec(0, 0, 1), rec(1, 1, 2)],  # copy 1 skips a step
                                     [rec(0, 2, 0), rec(1, 3, 4)],  # a new episode not at step 0
                                     [rec(0, 4, 0), rec(1, 3, 0)]],  # copy 0's next episode is 2, not 4
               "step_out_of_bounds": [[rec(0, 0, 1, feature=(1e12, 0.0)), rec(1, 1, 1)],
                                      [rec(0, 0, 1), rec(1, 1, 1, reward=1e308)]]}
    for cause, batches in hostile.items():
        for records in batches:
            with pytest.raises(DroppedInput, match=cause):
                session.on_step_batch(step_batch_message(records))
    assert session.dropped == zero_drops(replayed_step=1, out_of_order_step=4, step_out_of_bounds=2)
    assert session.on_action_batch(answers(first, [2, 2])) is None  # the step was answered once, and only once
    assert session.batches_answered == 1 and [s.current.step for s in session.streams] == [0, 0]
    # legitimate: copy 0 ends (final record, recovery), copy 1 steps on; then copy 0's next episode at step 0
    second = [rec(0, 0, 1, cost=0.1, reward=1.0, final=True), rec(1, 1, 1, cost=0.9)]
    ended, _ = session.on_step_batch(step_batch_message(second))
    assert ended and len(session.on_action_batch(answers(second, [0, 1]))) == 2
    third = [rec(0, 2, 0, cost=0.9), rec(1, 1, 2, cost=0.9)]
    session.on_step_batch(step_batch_message(third))
    assert len(session.on_action_batch(answers(third, [1, 1]))) == 2 and session.batches_answered == 3
    assert len(session.shield.buffer) == 1  # only the real recovery


def test_flags_are_bools_or_refused():
    """terminated / truncated of 0.5, NaN, -1 or 2: after rclpy deserialisation a typed bool is True or
    False, so the live nodes only ever see bools; a message built in Python may hold anything, and
    messages.step_record refuses it (never casts 0.5 or NaN to True)."""
    from rclpy.serialization import deserialize_message, serialize_message
    for value in (0.5, math.nan, -1, 2, None, "yes"):
        for field in ("terminated", "truncated"):
            msg = step_message(rec(0, 0, 0))
            setattr(msg, field, value)
            with pytest.raises(ValueError, match=f"{field} must be a bool"):
                step_record(msg, 2)
    msg = step_message(rec(0, 0, 0))
    msg.terminated = True
    again = deserialize_message(serialize_message(msg), Step)
    assert again.terminated is True and again.truncated is False
    record = step_record(again, 2)
    assert record.terminated is True and record.truncated is False


def fleet_session(**trust):
    shield = SafetyShield(2, DiscreteActions(3), ShieldConfig(feature_low=-1.0, feature_high=1.0, cluster_rule="sqrt"))
    return ShieldSession(shield, **trust)


def recovery(source, feature=(0.5, 0.5), action=1.0, reward=1.0):
    return recovery_message(RecoveryRecord(source, reward, np.asarray(feature, float), np.array([action])))


def test_fleet_trust_model_bounds_rate_and_allowlist():
    session = fleet_session(fleet_rate_limit=1.0, fleet_burst=2, fleet_allowed_sources=(5, 6))
    hostile = [("fleet_out_of_bounds", recovery(5, feature=(1e12, 0.0))),
               ("fleet_out_of_bounds", recovery(5, reward=1e308)),
               ("fleet_out_of_bounds", recovery(6, reward=-1e4)),
               ("fleet_out_of_bounds", recovery(6, action=7.0)),
               ("rejected_fleet", recovery(5, reward=math.nan)),
               ("rejected_fleet", Recovery(source=5, reward=1.0, feature=[0.0], action=[0.0])),
               ("fleet_not_allowed", recovery(9))]
    for cause, msg in hostile:
        with pytest.raises(ValueError, match=cause if cause != "rejected_fleet" else None):
            session.on_fleet_data(msg, own_source=1, now=0.0)
    # source 5 spent its burst of 2 on two refused tuples (rate before bounds: a flood is cheap to refuse)
    with pytest.raises(DroppedInput, match="fleet_rate_limited"):
        session.on_fleet_data(recovery(5), own_source=1, now=0.5)
    assert session.on_fleet_data(recovery(5), own_source=1, now=1.5)  # one token back after a second
    assert not session.on_fleet_data(recovery(1), own_source=1, now=1.5)  # our own: skipped, not counted
    assert session.dropped == zero_drops(fleet_out_of_bounds=4, rejected_fleet=2, fleet_not_allowed=1,
                                         fleet_rate_limited=1)
    assert len(session.shield.buffer) == 1 and session.fleet_received == 1
    counts = session.report()[2]
    assert counts["dropped_fleet_out_of_bounds"] == 4 and counts["dropped_fleet_rate_limited"] == 1


def test_a_poisoned_fleet_tuple_changes_no_decision():
    rng = np.random.default_rng(SEED)
    tuples = [(rng.uniform(-1, 1, 2), float(rng.integers(3)), float(rng.uniform(0, 1))) for _ in range(40)]
    probes = rng.uniform(-1, 1, (50, 2))

    def decisions(poison):
        session = fleet_session()
        for k, (feature, action, reward) in enumerate(tuples):
            session.on_fleet_data(recovery(100 + k, feature, action, reward), own_source=1, now=0.0)
            if k == 20:
                for msg in poison:
                    with pytest.raises(ValueError):
                        session.on_fleet_data(msg, own_source=1, now=0.0)
        session.shield.end_episode()  # the rebuild that the poison would have taken over
        return [(d.action, d.reason, d.cluster, d.candidates) for d in
                (session.shield.decide(0, probe, 0.9) for probe in probes)], session

    clean, _ = decisions([])
    poisoned, session = decisions([recovery(7, (1e12, 1e12), 0.0, 1e3), recovery(7, (0.5, 0.5), 0.0, 1e308),
                                   recovery(7, (-1e12, 0.0), 2.0, 0.0)])
    assert poisoned == clean and session.dropped["fleet_out_of_bounds"] == 3 and len(session.shield.buffer) == 40


def test_stale_temporaries_are_removed_at_shield_start_up(tmp_path, ros_context):
    from rclpy.parameter import Parameter
    from safeplan_shield.nodes.shield_node import ShieldNode
    path = tmp_path / "shield_buffer.npz"
    for i in range(3):
        (tmp_path / f".shield_buffer.npz.{i}.tmp").write_bytes(b"killed save")
    node = ShieldNode(context=ros_context, parameter_overrides=[Parameter("feature_dim", value=2),
                                                                Parameter("buffer_path", value=str(path))])
    try:
        assert not list(tmp_path.glob("*.tmp")) and not path.exists()  # no buffer yet: removed all the same
    finally:
        node.destroy_node()


def test_the_continuous_box_holds_in_the_shield_the_fleet_plans_and_files(tmp_path):
    from safeplan_shield import GridActions
    from safeplan_shield.core.persistence import BufferFileError
    box = GridActions((-1.0, -1.0), (1.0, 1.0))
    session = ShieldSession(SafetyShield(2, box, ShieldConfig(plan_horizon=2)), copies=1)
    first = [StepRecord(0, 0, 0.0, 0.9, False, False, np.zeros(2), np.zeros(0), 0)]
    session.on_step_batch(step_batch_message(first))
    for outside in ([1e300, 0.0], [0.0, -1.0 - 1e-12], [5.0, 5.0]):
        assert session.on_action_batch(action_batch_message([ActionRecord(0, 0, np.array(outside), 0)])) is None
        with pytest.raises(DroppedInput, match="fleet_out_of_bounds"):
            session.on_fleet_data(recovery_message(RecoveryRecord(9, 1.0, np.zeros(2), np.array(outside))), own_source=1, now=0.0)
        with pytest.raises(ValueError, match="plan actions must lie in"):
            session.add_shared_plan(np.zeros(2), np.array([[0.0, 0.0], outside]), 1.0)
    assert session.dropped["action_out_of_box"] == 3 and session.dropped["fleet_out_of_bounds"] == 3
    assert len(session.shield.buffer) == 0 and len(session.shield.plans) == 0
    edge = session.on_action_batch(action_batch_message([ActionRecord(0, 0, np.array([1.0, -1.0]), 0)]))
    assert edge[0].action_row.tolist() == [1.0, -1.0]  # the box is closed: its edge is inside
    shield = SafetyShield(2, box)  # the in-process trainer proposes raw Gaussian samples: D stores what ran (clipped)
    shield.decide(np.array([3.0, -0.5]), np.zeros(2), 0.9)
    shield.record(np.zeros(2), np.array([3.0, -0.5]), 1.0, 0.9, 0.1)
    assert shield.buffer.view().actions.tolist() == [[1.0, -0.5]]
    path = shield.save(tmp_path / "buffer.npz")
    data = dict(np.load(path))
    data["actions"] = np.array([[1.5, 0.0]])
    np.savez(tmp_path / "outside.npz", **data)
    with pytest.raises(BufferFileError, match="stores actions outside"):
        SafetyShield(2, box).load(tmp_path / "outside.npz")


# --- nodes ------------------------------------------------------------------------------------------
rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402


def params(**kw):
    return [Parameter(k, value=v) for k, v in kw.items()]


class Peer:
    def __init__(self, context, *nodes):
        self.node = rclpy.create_node("fuzz_peer", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes = nodes
        for node in (*nodes, self.node):
            self.executor.add_node(node)
        self.received = {}

    def pub(self, kind, topic):
        return self.node.create_publisher(kind, topic, 1000)

    def source(self, name, fleet_topic):
        """A fleet participant: a node ``/name`` publishing on its own topic ``<fleet_topic>/name``."""
        node = rclpy.create_node(name, context=self.node.context)
        self.executor.add_node(node)
        self.extra = [*getattr(self, "extra", []), node]
        return node.create_publisher(Recovery, f"{fleet_topic}/{name}", 1000)

    def tap(self, kind, topic):
        self.received[topic] = []
        self.node.create_subscription(kind, topic, self.received[topic].append, 1000)

    def spin_until(self, condition, timeout=15.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self):
        self.executor.shutdown()
        for node in (*self.nodes, self.node, *getattr(self, "extra", [])):
            node.destroy_node()


def hostile_step_batches(rng, base, feature_dim):
    """(cause, StepBatch) per hostile class for a 2-copy stream whose last accepted batch is ``base``."""
    nxt = [r._replace(step=r.step + 1) for r in base]
    k = int(rng.integers(2))  # which copy carries the bad entry

    def with_entry(**change):
        records = list(nxt)
        records[k] = records[k]._replace(**change)
        return step_batch_message(records)

    cases = [("malformed_step", with_entry(feature=np.r_[np.nan, np.zeros(feature_dim - 1)])),
             ("malformed_step", with_entry(reward=math.inf)),
             ("malformed_step", with_entry(cost=1e308)),
             ("malformed_step", with_entry(cost=1.5)),
             ("step_out_of_bounds", with_entry(feature=np.full(feature_dim, 1e12))),
             ("step_out_of_bounds", with_entry(reward=1e308)),
             ("malformed_step", with_entry(feature=np.zeros(feature_dim + 1))),
             ("malformed_step", step_batch_message(nxt[:1])),
             ("malformed_step", with_entry(copy=7)),
             ("replayed_step", step_batch_message(base)),
             ("out_of_order_step", with_entry(step=int(rng.integers(2, 2**32)))),
             ("out_of_order_step", with_entry(episode=base[k].episode + 2 * int(rng.integers(2, 2**40)), step=0)),
             ("out_of_order_step", step_batch_message([r._replace(step=max(r.step - 1, 0), episode=r.episode)
                                                       for r in base]) if base[0].step else with_entry(episode=2**63))]
    rng.shuffle(cases)
    return cases


def test_shield_node_fuzz(ros_context):
    rng = np.random.default_rng(SEED)
    from safeplan_interfaces.msg import InterventionBatch
    from safeplan_shield.nodes.shield_node import ShieldNode
    shield = ShieldNode(context=ros_context, parameter_overrides=params(
        feature_dim=2, n_actions=3, copies=2, fleet_topic="/fuzz/fleet", fleet_allowed_publishers=["/src5", "/src6"], fleet_burst=2,
        fleet_rate_limit=0.001, feature_low=-1.0, feature_high=1.0, diagnostics_period=0.0))
    peer = Peer(ros_context, shield)
    try:
        steps, actions = peer.pub(StepBatch, "step"), peer.pub(ActionBatch, "proposed_action")
        sources = {n: peer.source(f"src{n}", "/fuzz/fleet") for n in (5, 6, 9)}  # each source on its own fleet topic
        peer.tap(ActionBatch, "executed_action")
        peer.tap(InterventionBatch, "intervention")
        peer.spin_until(lambda: steps.get_subscription_count() and actions.get_subscription_count()
                        and all(p.get_subscription_count() for p in sources.values())
                        and shield._executed_pub.get_subscription_count())
        session, expected = shield.session, zero_drops()
        base = [rec(0, 0, 0, cost=0.9), rec(1, 1, 0, cost=0.9)]
        steps.publish(step_batch_message(base))
        actions.publish(answers(base, [1, 2]))
        peer.spin_until(lambda: len(peer.received["executed_action"]) == 1)
        for cause, msg in hostile_step_batches(rng, base, 2):
            steps.publish(msg)
            expected[cause] += 1
        peer.spin_until(lambda: session.dropped == expected)
        actions.publish(answers(base, [1, 2]))  # a re-sent answer: 2 duplicate entries, nothing published
        expected["duplicate_action"] += 2
        for values in ([math.nan, 0], [math.inf, 0], [1e12, 0], [1e308, 0], [0.5, 0], [-1, 0]):
            actions.publish(answers(base, rng.permutation(values)))
            expected["malformed_action"] += 1
        short = answers(base, [0, 0])
        short.actions[0].action = [0.0, 0.0]
        actions.publish(short)
        expected["malformed_action"] += 1
        for msg, cause in ((recovery(5, (1e12, 0.0)), "fleet_out_of_bounds"), (recovery(5, reward=1e308), "fleet_out_of_bounds"),
                           (recovery(5), "fleet_rate_limited"),  # source 5's burst of 2 is spent
                           (recovery(6, reward=math.nan), "rejected_fleet"), (recovery(9), "fleet_not_allowed"),
                           (recovery(6), None), (recovery(6, action=7.0), "fleet_out_of_bounds"),
                           (recovery(6), "fleet_rate_limited")):
            sources[msg.source].publish(msg)  # the transport names the source; the payload's id is not read
            if cause:
                expected[cause] += 1
        peer.spin_until(lambda: session.dropped == expected)
        peer.spin_for(0.2)
        assert session.dropped == expected and len(peer.received["executed_action"]) == 1
        assert len(peer.received["intervention"]) == 1 and session.batches_answered == 1
        assert len(shield.shield.buffer) == 1 and session.fleet_received == 1  # only the one valid tuple
        assert [s.current.step for s in session.streams] == [0, 0]  # no hostile step was taken
        counts = session.report()[2]
        assert {c: counts[f"dropped_{c}"] for c in DROP_CAUSES} == expected  # what /diagnostics carries
        nxt = [r._replace(step=1) for r in base]  # the graph goes on
        steps.publish(step_batch_message(nxt))
        actions.publish(answers(nxt, [0, 0]))
        peer.spin_until(lambda: len(peer.received["executed_action"]) == 2)
    finally:
        peer.close()


def test_sim_node_fuzz(ros_context):
    rng = np.random.default_rng(SEED)
    from safeplan_sim.sim_node import SimNode
    sim_node = SimNode(context=ros_context, parameter_overrides=params(task="goal_nav", copies=2, action_timeout=30.0,
                                                                       min_subscribers=1))
    applied = []
    for env in sim_node.sim.envs:
        env.advance = (lambda original: lambda action: (applied.append(action), original(action))[1])(env.advance)
    peer = Peer(ros_context, sim_node)
    try:
        executed = peer.pub(ActionBatch, "executed_action")
        peer.tap(StepBatch, "step")
        peer.spin_until(lambda: peer.received["step"])
        sim = sim_node.sim
        keys = sim.keys()

        def batch(values, keys=keys, copies=(0, 1)):
            return ActionBatch(actions=[Action(copy=c, episode=e, step=t, action=[float(x) for x in np.atleast_1d(v)])
                                        for c, (e, t), v in zip(copies, keys, values)])

        cases = [("malformed", batch([math.nan, 0])), ("malformed", batch([0, math.inf])), ("malformed", batch([1e12, 0])),
                 ("malformed", batch([0, 1e308])), ("malformed", batch([1.5, 0])), ("malformed", batch([[1, 1], 0])),
                 ("malformed", batch([0])), ("malformed", batch([0, 0], copies=(1, 0))), ("malformed", batch([0, 0], copies=(0, 9))),
                 ("stale", batch([0, 0], keys=[(0, 5), (1, 5)])), ("stale", batch([0, 0], keys=[(2**63, 0), (1, 0)])),
                 ("stale", batch([0, 0], keys=[(0, 2**32 - 1), (1, 0)]))]
        order = rng.permutation(len(cases))
        expected = dict.fromkeys(sim.dropped, 0)
        for i in order:
            executed.publish(cases[i][1])
            expected[cases[i][0]] += 1
        peer.spin_until(lambda: sim.dropped == expected)
        assert sim.batches_applied == 0 and applied == [] and len(peer.received["step"]) == 1
        executed.publish(batch([1, 3]))
        peer.spin_until(lambda: sim.batches_applied == 1)
        executed.publish(batch([1, 3]))  # re-sent: the previous batch's answer
        expected["duplicate"] += 1
        peer.spin_until(lambda: sim.dropped == expected)
        assert applied == [1, 3] and sim.batches_applied == 1 and sim.defaults_applied == 0
    finally:
        peer.close()


def test_policy_node_fuzz(ros_context):
    rng = np.random.default_rng(SEED)
    from safeplan_interfaces.msg import PolicyInfoBatch
    from safeplan_learner.nodes.policy_node import PolicyNode
    policy = PolicyNode(context=ros_context, parameter_overrides=params(task="goal_nav"))
    peer = Peer(ros_context, policy)
    try:
        steps = peer.pub(StepBatch, "step")
        peer.tap(ActionBatch, "proposed_action")
        peer.tap(PolicyInfoBatch, "policy_info")
        peer.spin_until(lambda: steps.get_subscription_count() and policy._proposed.get_subscription_count())
        obs_dim, feature_dim = policy.runner.obs_dim, policy.runner.feature_dim

        def record(copy, episode, step, obs=None, **change):
            return StepRecord(episode, step, 0.0, 0.1, False, False, np.zeros(feature_dim),
                              np.zeros(obs_dim) if obs is None else obs, copy)._replace(**change)

        base = [record(0, 0, 0), record(1, 1, 0)]
        steps.publish(step_batch_message(base))
        peer.spin_until(lambda: len(peer.received["proposed_action"]) == 1)
        nxt = [r._replace(step=1) for r in base]
        k = int(rng.integers(2))

        def bad(**change):
            records = list(nxt)
            records[k] = records[k]._replace(**change)
            return step_batch_message(records)

        cases = [("malformed", bad(obs=np.full(obs_dim, math.nan))), ("malformed", bad(feature=np.full(feature_dim, math.inf))),
                 ("malformed", bad(obs=np.zeros(obs_dim + 1))), ("malformed", bad(copy=5)), ("malformed", StepBatch()),
                 ("malformed", bad(cost=1e308)),
                 ("out_of_bounds", bad(obs=np.full(obs_dim, 1e308))), ("out_of_bounds", bad(feature=np.full(feature_dim, 1e12))),
                 ("replayed_step", step_batch_message(base)), ("out_of_order_step", bad(step=1000)),
                 ("out_of_order_step", bad(episode=nxt[k].episode + 2, step=7))]
        expected = {**dict.fromkeys(policy.dropped, 0), "malformed": 0}
        for i in rng.permutation(len(cases)):
            steps.publish(cases[i][1])
            expected[cases[i][0]] += 1
        current = lambda: {**policy.dropped, "malformed": policy.malformed}  # noqa: E731
        peer.spin_until(lambda: current() == expected)
        peer.spin_for(0.2)
        assert len(peer.received["proposed_action"]) == 1 and len(peer.received["policy_info"]) == 1
        steps.publish(step_batch_message(nxt))
        peer.spin_until(lambda: len(peer.received["proposed_action"]) == 2)
        answer = peer.received["proposed_action"][1]
        assert [(a.copy, a.episode, a.step) for a in answer.actions] == [(0, 0, 1), (1, 1, 1)]
    finally:
        peer.close()


def test_cmd_vel_node_fuzz(ros_context):
    rng = np.random.default_rng(SEED)
    from geometry_msgs.msg import Twist
    from safeplan_shield.nodes.cmd_vel_node import CmdVelShieldNode
    from safeplan_shield.messaging.twist_filter import REFUSAL_CAUSES
    node = CmdVelShieldNode(context=ros_context, parameter_overrides=params(feature_dim=2, state_timeout=30.0,
                                                                           feature_low=-1.0, feature_high=1.0))
    peer = Peer(ros_context, node)
    try:
        states, twists = peer.pub(StepBatch, "step"), peer.pub(Twist, "cmd_vel_in")
        peer.tap(Twist, "cmd_vel_out")
        peer.spin_until(lambda: states.get_subscription_count() and twists.get_subscription_count()
                        and node._out_pub.get_subscription_count())
        base = rec(0, 0, 0, cost=0.9)
        states.publish(step_batch_message([base]))
        peer.spin_until(lambda: node.filter.state is not None)
        nxt = base._replace(step=1)
        cases = [("state_non_finite", nxt._replace(feature=np.array([math.nan, 0.0]))),
                 ("state_non_finite", nxt._replace(reward=math.inf)),
                 ("state_out_of_bounds", nxt._replace(feature=np.array([1e12, 0.0]))),
                 ("state_non_finite", nxt._replace(feature=np.array([1e308, 0.0]))),
                 ("cost_range", nxt._replace(cost=1.5)), ("feature_size", nxt._replace(feature=np.zeros(3))),
                 ("state_order", base), ("batch_copy", nxt._replace(copy=3))]
        expected = dict.fromkeys(REFUSAL_CAUSES, 0)
        for i in rng.permutation(len(cases)):
            states.publish(step_batch_message([cases[i][1]]))
            expected[cases[i][0]] += 1
        peer.spin_until(lambda: node.filter.refused == expected)
        assert node.filter.state.step == 0
        hostile = [math.nan, math.inf, -math.inf]
        for value in hostile:
            twists.publish(Twist(linear=type(Twist().linear)(x=value)))
        expected["twist_non_finite"] += len(hostile)
        for value in (1e12, 1e308, -1e308):  # huge but finite: a command, decided by the shield (kept: passed on)
            twists.publish(Twist(linear=type(Twist().linear)(x=value)))
        peer.spin_until(lambda: len(peer.received["cmd_vel_out"]) == 6)
        assert node.filter.refused == expected
        outs = [[o.linear.x, o.linear.y, o.linear.z, o.angular.x, o.angular.y, o.angular.z] for o in peer.received["cmd_vel_out"]]
        assert outs[:3] == [[0.0] * 6] * 3 and all(math.isfinite(v) for out in outs for v in out)
        assert node.filter.counts["refused"] == 3 and node.filter.counts["shielded"] == 3
        assert len(node.shield.buffer) == 0
    finally:
        peer.close()


def test_a_k4_graph_survives_one_hostile_message_on_every_topic(ros_context):
    """sim (K=4) + policy + shield in-process; one hostile message on each topic from a test publisher; every
    node keeps stepping (a callback that raised would surface from spin_once) and only valid actions reach
    the physics."""
    from safeplan_interfaces.msg import InterventionBatch, PolicyInfoBatch, PolicyInfo, Intervention
    from geometry_msgs.msg import Twist
    from safeplan_learner.nodes.policy_node import PolicyNode
    from safeplan_shield.nodes.cmd_vel_node import CmdVelShieldNode
    from safeplan_shield.nodes.shield_node import ShieldNode
    from safeplan_sim.sim_node import SimNode
    sim_node = SimNode(context=ros_context, parameter_overrides=params(task="goal_nav", copies=4, action_timeout=2.0,
                                                                       min_subscribers=3))
    shield = ShieldNode(context=ros_context, parameter_overrides=params(feature_dim=66, n_actions=5, copies=4,
                                                                        fleet_topic="/fuzz/fleet", feature_low=-1.0,
                                                                        feature_high=1.0, diagnostics_period=0.0))
    policy = PolicyNode(context=ros_context, parameter_overrides=params(task="goal_nav"))
    cmd_vel = CmdVelShieldNode(context=ros_context, parameter_overrides=params(feature_dim=66, feature_low=-1.0,
                                                                              feature_high=1.0))
    applied = []
    for env in sim_node.sim.envs:
        env.config.max_episode_steps = 12
        env.advance = (lambda original: lambda action: (applied.append(action), original(action))[1])(env.advance)
    peer = Peer(ros_context, sim_node, shield, policy, cmd_vel)
    try:
        last = []
        peer.node.create_subscription(StepBatch, "step", last.append, 1000)
        fleet = peer.source("rogue7", "/fuzz/fleet")
        sim = sim_node.sim
        peer.spin_until(lambda: sim.started and sim.batches_applied >= 5 and fleet.get_subscription_count(), timeout=60)
        # a second writer on every topic, joining the running graph (the bound ones then refuse it)
        pubs = {name: peer.pub(kind, topic) for name, kind, topic in (
            ("step", StepBatch, "step"), ("proposed", ActionBatch, "proposed_action"),
            ("executed", ActionBatch, "executed_action"), ("intervention", InterventionBatch, "intervention"),
            ("info", PolicyInfoBatch, "policy_info"), ("twist", Twist, "cmd_vel_in"))}
        pubs["fleet"] = fleet
        peer.spin_until(lambda: last and [(s.episode, s.step) for s in last[-1].steps] == sim.keys())
        before = sim.batches_applied
        replay = last[-1]
        keys = sim.keys()
        pubs["step"].publish(replay)  # a re-sent step batch
        pubs["proposed"].publish(ActionBatch(actions=[Action(copy=k, episode=e, step=t, action=[math.nan])
                                                      for k, (e, t) in enumerate(keys)]))
        pubs["executed"].publish(ActionBatch(actions=[Action(copy=k, episode=e, step=t, action=[99.0])
                                                      for k, (e, t) in enumerate(keys)]))
        pubs["intervention"].publish(InterventionBatch(interventions=[Intervention(copy=9, reason=200, proposed=[math.nan])]))
        pubs["info"].publish(PolicyInfoBatch(infos=[PolicyInfo(copy=3, log_prob=math.inf, value=1e308)]))
        pubs["fleet"].publish(recovery_message(RecoveryRecord(7, 1e308, np.full(66, 1e12), np.array([0.0]))))
        pubs["twist"].publish(Twist(linear=type(Twist().linear)(x=math.nan)))
        peer.spin_for(0.3)
        for name in ("step", "proposed", "executed"):  # the second writers leave: the bound streams go on
            peer.node.destroy_publisher(pubs[name])
        peer.spin_until(lambda: sim.batches_applied >= before + 10, timeout=60)
        refused = shield.refused_counts()
        # the hostile replay never reached the order check; real batches refused while the topic was contested
        # make the next real ones skip ahead (counted by order) until the bound sim's stream resyncs
        assert shield.bound["step"].refused["foreign_publisher"] >= 1
        assert shield.bound["proposed_action"].refused["foreign_publisher"] >= 1
        assert sim_node._action_bound.refused["foreign_publisher"] >= 1 and sim.dropped["malformed"] == 0
        assert refused["refused_ambiguous_publisher"] == refused["refused_publisher_not_allowed"] == 0
        assert policy.bound["step"].refused["foreign_publisher"] >= 1
        assert shield.session.dropped["fleet_out_of_bounds"] == 1  # the poisoned tuple is not in D
        assert (np.abs(shield.shield.buffer.view().features) <= 1.0 + 1e-6).all()
        assert cmd_vel.filter.refused["twist_non_finite"] == 1
        assert applied and all(isinstance(a, int) and 0 <= a < 5 for a in applied)
    finally:
        peer.close()
