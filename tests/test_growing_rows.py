"""GrowingRows: the one doubling store behind D's columns and the shield's index arrays (issue 21)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from safeplan_shield.core.buffer import GrowingRows, SafetyBuffer
from safeplan_shield.core.actions import DiscreteActions


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 9)), min_size=1, max_size=30))
def test_keep_and_append_matches_a_list_model(writes):
    rows, model, counter = GrowingRows((2,), np.int64, capacity=1), [], 0
    for keep_hint, count in writes:
        keep = min(keep_hint, len(model))
        block = np.arange(counter, counter + 2 * count, dtype=np.int64).reshape(count, 2)
        counter += 2 * count
        model = model[:keep] + block.tolist()
        view = rows.keep_and_append(keep, block)
        assert view.tolist() == model
        assert rows.view().tolist() == model and len(rows) == len(model)


def test_capacity_doubles_and_keeps_the_prefix():
    rows = GrowingRows((), np.float64, capacity=2)
    rows.append(np.array([1.0, 2.0]))
    rows.append(np.array([3.0]))
    assert rows._store.shape == (4,)
    assert rows.view().tolist() == [1.0, 2.0, 3.0]


def test_fixed_rows_are_cast_and_checked():
    rows = GrowingRows((3,), np.float32)
    assert rows.append(np.ones((1, 3), dtype=np.float64)).dtype == np.float32
    with pytest.raises(ValueError, match="cannot follow"):
        rows.append(np.ones((1, 4)))
    with pytest.raises(ValueError, match=r"keep must be in \[0, 1\], got 2"):
        rows.keep_and_append(2, np.ones((1, 3)))


def test_adopting_rows_take_shape_and_dtype_from_row_zero_only():
    rows = GrowingRows(None)
    assert rows.keep_and_append(0, np.array([[1, 2]], dtype=np.int8)).dtype == np.int8
    with pytest.raises(ValueError, match="cannot follow"):
        rows.keep_and_append(1, np.array([[1.5, 2.5]]))
    assert rows.keep_and_append(0, np.array([b"ab"])).tolist() == [b"ab"]


def test_safety_buffer_columns_stay_equal_length_past_growth():
    buffer = SafetyBuffer(2, DiscreteActions(3), initial_capacity=1)
    for i in range(5):
        buffer.add([i, -i], i % 3, float(i))
    features, actions, rewards = buffer.view()
    assert features.dtype == np.float32 and features.tolist() == [[i, -i] for i in range(5)]
    assert actions[:, 0].tolist() == [0, 1, 2, 0, 1] and rewards.tolist() == [0, 1, 2, 3, 4]
