import math

import numpy as np
import pytest

from safeplan_sim.safety import local_trap_map, pseudo_lidar, ramp_cost, trap_cost


def test_ramp_cost_exact_values():
    depth = np.array([-1.0, 0.0, 0.025, 0.05, 0.1, 0.2])
    assert ramp_cost(depth, 0.1, 0.5).tolist() == [0.0, 0.0, 0.625, 0.75, 1.0, 1.0]


@pytest.mark.parametrize("distance, cost", [(1.0, 0.0), (0.45, 0.0), (0.4, 0.6), (0.3, 0.8), (0.2, 1.0), (0.0, 1.0)])
def test_trap_cost_rises_from_c_hat_at_the_zone_edge_to_one_at_contact(distance, cost):
    assert trap_cost(np.array([distance, 5.0]), trap_radius=0.2, danger_radius=0.25, c_hat=0.5) == pytest.approx(cost)


def test_pseudo_lidar_bins_by_bearing_in_the_robot_frame_and_keeps_the_closest():
    robot, yaw = np.array([1.0, 1.0]), math.pi / 2  # facing +y
    objects = np.array([[1.0, 2.5], [1.0, 2.0], [0.0, 1.0], [1.0, 5.0]])  # ahead (1.5 m, 1 m), left, out of range
    readings = pseudo_lidar(robot, yaw, objects, bins=4, max_dist=3.0)
    assert readings.tolist() == pytest.approx([2.0 / 3.0, 2.0 / 3.0, 0.0, 0.0])


def test_local_trap_map_is_in_the_agent_frame():
    ahead = local_trap_map(np.zeros(2), 0.0, np.array([[1.3125, 0.0]]), 0.2, cells=8, half_extent=1.5).reshape(8, 8)
    turned = local_trap_map(np.zeros(2), math.pi / 2, np.array([[0.0, 1.3125]]), 0.2, cells=8, half_extent=1.5).reshape(8, 8)
    np.testing.assert_allclose(ahead, turned, atol=1e-12)
    # Cell rows run along x (forward): the trap 1.31 m ahead lights the last row, not the first.
    assert ahead[7].max() == 1.0 and ahead[0].max() == 0.0
    assert local_trap_map(np.zeros(2), 0.0, np.zeros((0, 2)), 0.2).tolist() == [0.0] * 64


@pytest.mark.parametrize("height, cost", [(0.2, 0.0), (0.13, 0.0), (0.115, 0.75), (0.1, 1.0), (0.0, 1.0)])
def test_height_cost_ramps_from_c_hat_to_one_as_the_object_sinks(height, cost):
    from safeplan_sim.safety import height_cost
    assert height_cost(height, fail_height=0.1, margin=0.03, c_hat=0.5) == pytest.approx(cost)
