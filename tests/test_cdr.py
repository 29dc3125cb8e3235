"""messaging/cdr.py: StepBatch and ActionBatch bytes written and read without rclpy message objects,
checked against rclpy's own serialisation both ways, and refused where rclpy's path refuses."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from safeplan_interfaces.msg import (Action, ActionBatch, Intervention, InterventionBatch, PolicyInfo, PolicyInfoBatch,
                                     Step, StepBatch)

from safeplan_shield.core.records import StepRecord
from safeplan_shield.messaging.cdr import (Undecodable, decode_action_batch, decode_step_batch, encode_action_batch,
                                           encode_intervention_batch, encode_policy_info_batch, encode_step_batch,
                                           intervention_entries, split_batch)
from safeplan_shield.messaging.messages import (ActionRecord, InterventionRecord, PolicyInfoRecord, action_batch_message,
                                                action_batch_records, intervention_batch_message,
                                                policy_info_batch_message, step_batch_message, step_batch_records)
from builtin_interfaces.msg import Time

floats = st.floats(allow_nan=False, allow_infinity=False, width=64)
stamps = st.integers(0, 2**31 * 10**9 - 1)


@st.composite
def step_batches(draw):
    k, feature_dim, obs_dim = draw(st.integers(0, 5)), draw(st.integers(0, 7)), draw(st.integers(0, 9))
    records = [StepRecord(draw(st.integers(0, 2**64 - 1)), draw(st.integers(0, 2**32 - 1)), draw(floats),
                          draw(st.floats(0.0, 1.0)), draw(st.booleans()), draw(st.booleans()),
                          np.array(draw(st.lists(floats, min_size=feature_dim, max_size=feature_dim))),
                          np.array(draw(st.lists(floats, min_size=obs_dim, max_size=obs_dim))), copy,
                          draw(st.sampled_from([0, draw(stamps)])))
               for copy in range(k)]
    return records, feature_dim, obs_dim, draw(stamps)


@st.composite
def action_batches(draw):
    k, dim = draw(st.integers(0, 5)), draw(st.integers(0, 6))
    records = [ActionRecord(draw(st.integers(0, 2**64 - 1)), draw(st.integers(0, 2**32 - 1)),
                            np.array(draw(st.lists(floats, min_size=dim, max_size=dim))), copy) for copy in range(k)]
    return records, dim, draw(stamps)


def time_of(stamp_ns):
    return Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)


def assert_same_records(ours, theirs):
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert type(a) is type(b)
        for x, y in zip(a, b):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
                assert x.dtype == np.float64
            else:
                assert x == y and type(x) is type(y) or (isinstance(x, (int, float)) and x == y)


@settings(max_examples=60, deadline=None)
@given(step_batches())
def test_step_batches_read_back_as_rclpy_reads_them_and_as_rclpy_writes_them(case):
    records, feature_dim, obs_dim, stamp = case
    ours = encode_step_batch(records, stamp)
    msg = deserialize_message(ours, StepBatch)  # rclpy reads our bytes as the message step_batch_message builds
    reference = step_batch_message(records, time_of(stamp))
    assert msg == reference
    stamped = [r._replace(stamp_ns=r.stamp_ns or stamp) for r in records]  # an entry without a stamp gets the batch's
    assert_same_records(decode_step_batch(ours, feature_dim, len(records), obs_dim), stamped)
    theirs = serialize_message(reference)  # and we read rclpy's bytes as messages.py reads its objects
    assert_same_records(decode_step_batch(theirs, feature_dim, len(records), obs_dim),
                        step_batch_records(reference, feature_dim, len(records), obs_dim))
    assert_same_records(step_batch_records(ours, feature_dim), stamped)  # the bytes path of messages.py


@settings(max_examples=60, deadline=None)
@given(action_batches())
def test_action_batches_read_back_as_rclpy_reads_them_and_as_rclpy_writes_them(case):
    records, dim, stamp = case
    ours = encode_action_batch(records, stamp)
    reference = action_batch_message(records, time_of(stamp))
    assert deserialize_message(ours, ActionBatch) == reference
    assert_same_records(decode_action_batch(ours, dim, len(records)), records)
    assert_same_records(decode_action_batch(serialize_message(reference), dim, len(records)),
                        action_batch_records(reference, dim, len(records)))
    assert_same_records(action_batch_records(ours, dim), records)


def one_step(**fields):
    base = dict(copy=0, episode=3, step=4, reward=0.5, cost=0.25, feature=[0.0, 1.0], observation=[2.0])
    return serialize_message(StepBatch(steps=[Step(**{**base, **fields})]))


@pytest.mark.parametrize("fields, message", [
    ({"cost": math.nan}, "cost must be finite, got nan"),
    ({"cost": 1.5}, "cost must be in [0, 1], got 1.5"),
    ({"cost": -0.0 - 1e-9}, "cost must be in [0, 1], got -1e-09"),
    ({"reward": math.inf}, "reward must be finite, got inf"),
    ({"feature": [0.0]}, "feature must have 2 values, got 1"),
    ({"feature": [0.0, math.nan]}, "feature must be finite, got NaN or Inf"),
    ({"observation": [math.inf]}, "observation must be finite, got NaN or Inf"),
    ({"copy": 1}, "step batch entry 0 is for copy 1: copies must be 0..K-1 in order"),
])
def test_a_bad_step_field_is_refused_with_the_message_of_the_object_path(fields, message):
    data = one_step(**fields)
    with pytest.raises(ValueError) as ours:
        decode_step_batch(data, 2, 1)
    with pytest.raises(ValueError) as theirs:
        step_batch_records(deserialize_message(data, StepBatch), 2, 1)
    assert str(ours.value) == str(theirs.value) == message


def test_batch_sizes_are_checked_like_the_object_path():
    data = one_step()
    with pytest.raises(ValueError, match="^step batch must hold 2 copies, got 1$"):
        decode_step_batch(data, 2, 2)
    with pytest.raises(ValueError, match="^action must have 2 values, got 1$"):
        decode_action_batch(serialize_message(ActionBatch(actions=[Action(action=[1.0])])), 2)


def test_malformed_bytes_are_undecodable_at_every_cut_and_never_read_past_the_end():
    data = one_step()
    for cut in range(len(data)):
        with pytest.raises(Undecodable):
            decode_step_batch(data[:cut], 2)
    with pytest.raises(Undecodable, match="not a little-endian CDR message"):
        decode_step_batch(b"\x00\x00" + data[2:], 2)  # big-endian encapsulation
    huge = bytearray(data)
    huge[4 + 16:4 + 20] = (10**6).to_bytes(4, "little")  # the entry count: a million entries in ~100 bytes
    with pytest.raises(Undecodable, match="does not fit"):
        decode_step_batch(bytes(huge), 2)


def test_a_bool_byte_other_than_0_or_1_is_undecodable():
    """Stricter than rclpy 7.1.6, whose Fast CDR reads any nonzero byte as True: CDR's bool is 0 or 1."""
    record = StepRecord(0, 0, 0.0, 0.0, True, False, np.zeros(2), np.zeros(1), 0)
    data = bytearray(encode_step_batch([record], 0))
    # body offsets: batch header 0-13, count 16, entry header 20-33, copy 36, episode 40, step 48,
    # reward 56, cost 64, terminated 72 (after the 4-byte encapsulation)
    position = 4 + 72
    assert data[position:position + 2] == bytes([1, 0])
    data[position] = 2
    with pytest.raises(Undecodable, match="bool byte must be 0 or 1"):
        decode_step_batch(bytes(data), 2)
    assert deserialize_message(bytes(data), StepBatch).steps[0].terminated is True


@st.composite
def intervention_batches(draw):
    from safeplan_shield.core.shield import Reason
    k, dim = draw(st.integers(0, 5)), draw(st.integers(0, 4))
    vector = st.lists(floats, min_size=dim, max_size=dim).map(np.array)
    records = []
    for copy in range(k):
        planned = draw(st.booleans())
        records.append(InterventionRecord(
            draw(st.integers(0, 2**64 - 1)), draw(st.integers(0, 2**32 - 1)), draw(st.sampled_from(list(Reason))),
            draw(st.integers(-1, 2**31 - 1)), draw(st.integers(0, 2**32 - 1)), draw(vector), draw(vector), copy,
            draw(st.integers(0, 2**31 - 1)) if planned else -1, draw(st.integers(0, 2**31 - 1)) if planned else -1))
    return records, draw(stamps)


@settings(max_examples=60, deadline=None)
@given(intervention_batches())
def test_intervention_batches_read_back_as_rclpy_reads_them(case):
    records, stamp = case
    ours = encode_intervention_batch(records, stamp)
    reference = intervention_batch_message(records, time_of(stamp))
    assert deserialize_message(ours, InterventionBatch) == reference
    expected = [(i.copy, i.episode, i.step, i.reason, i.cluster, i.candidates, i.plan_id, i.plan_step)
                for i in reference.interventions]
    assert intervention_entries(ours) == intervention_entries(serialize_message(reference)) == expected


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1), floats, floats, floats,
                          st.integers(0, 2**32 - 1)), max_size=5), stamps)
def test_policy_info_batches_read_back_as_rclpy_reads_them(rows, stamp):
    records = [PolicyInfoRecord(*row, copy=k) for k, row in enumerate(rows)]
    assert deserialize_message(encode_policy_info_batch(records, stamp), PolicyInfoBatch) == \
        policy_info_batch_message(records, time_of(stamp))


def test_intervention_entries_refuse_truncated_bytes():
    from safeplan_shield.core.shield import Reason
    data = encode_intervention_batch([InterventionRecord(1, 2, Reason.REPLACED, 3, 4, np.zeros(1), np.ones(1), 0)], 5)
    assert intervention_entries(data) == [(0, 1, 2, 2, 3, 4, -1, -1)]
    for cut in range(len(data)):
        with pytest.raises(Undecodable):
            intervention_entries(data[:cut])


@settings(max_examples=40, deadline=None)
@given(step_batches(), action_batches(), intervention_batches())
def test_a_batch_splits_into_the_messages_rclpy_serialises_for_its_entries(steps, actions, interventions):
    cases = [("step", step_batch_message(steps[0], time_of(steps[3])), "steps", Step),
             ("action", action_batch_message(actions[0], time_of(actions[2])), "actions", Action),
             ("intervention", intervention_batch_message(*interventions[:1], time_of(interventions[1])), "interventions",
              Intervention)]
    for kind, batch, field, entry_type in cases:
        entries = getattr(batch, field)
        split = split_batch(serialize_message(batch), kind)
        assert [s[:3] for s in split] == [(e.copy, e.episode, e.step) for e in entries]
        for (_, _, _, final, data), entry in zip(split, entries):
            assert deserialize_message(data, entry_type) == entry  # each entry's own message, whatever its offset
            assert final == (kind == "step" and (entry.terminated or entry.truncated))


def test_a_policy_info_batch_splits_into_its_entries_messages():
    records = [PolicyInfoRecord(7 + k, k, -0.5, 1.0, 2.0, 3, copy=k) for k in range(3)]
    batch = policy_info_batch_message(records, time_of(5))
    split = split_batch(encode_policy_info_batch(records, 5), "policy_info")
    assert [deserialize_message(s[4], PolicyInfo) for s in split] == list(batch.infos)
    with pytest.raises(Undecodable):
        split_batch(encode_policy_info_batch(records, 5)[:-3], "policy_info")
