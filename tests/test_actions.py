import numpy as np
import pytest

from safeplan_shield import DiscreteActions, GridActions
from safeplan_shield.core.actions import action_space_from_dict


def test_grid_buckets_at_bin_edges():
    space = GridActions((-1.0,), (1.0,), bins=4)  # edges at -1, -0.5, 0, 0.5, 1
    values = np.array([[-1.0], [-0.5000001], [-0.5], [0.0], [0.4999999], [0.5], [1.0]])
    assert space.buckets(values)[:, 0].tolist() == [0, 0, 1, 2, 2, 3, 3]


def test_grid_buckets_outside_the_box_fall_in_edge_bins():
    space = GridActions((0.0, 0.0), (1.0, 10.0), bins=10)
    assert space.buckets(np.array([[-5.0, 99.0]])).tolist() == [[0, 9]]


def test_grid_keys_equal_exactly_for_equal_buckets():
    space = GridActions((-1.0,) * 3, (1.0,) * 3, bins=5)
    buckets = np.array([[0, 1, 2], [0, 1, 2], [2, 1, 0]])
    keys = space.keys(buckets)
    assert keys[0] == keys[1] and keys[0] != keys[2]


@pytest.mark.parametrize("bad, message", [
    ([0.0], r"shape \(2,\)"), ([0.0, np.nan], "finite"), ([np.inf, 0.0], "finite"), ([[0.0, 0.0]], r"shape \(2,\)")])
def test_grid_validate_rejects_bad_actions_naming_the_space(bad, message):
    with pytest.raises(ValueError, match=message) as info:
        GridActions((-1.0, -1.0), (1.0, 1.0)).validate(bad)
    assert "Box(" in str(info.value)


@pytest.mark.parametrize("bad", [-1, 4, 1.5, True, [1, 2], np.nan])
def test_discrete_validate_rejects_bad_actions(bad):
    with pytest.raises(ValueError, match=r"Discrete\(4\)"):
        DiscreteActions(4).validate(bad)


def test_discrete_validate_accepts_ints_and_integral_floats():
    space = DiscreteActions(4)
    assert space.validate(3).tolist() == [3.0]
    assert space.validate(np.array([2.0])).tolist() == [2.0]


def test_space_dict_round_trip():
    for space in (DiscreteActions(7), GridActions((-1.0, 0.0), (1.0, 2.0), bins=3)):
        assert action_space_from_dict(space.to_dict()) == space
