"""Controller, localisation window and subgoal rule, checked by hand."""

import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.evaluate import controller, navigator


def test_pd_control_matches_formula_and_limits():
    dt = 0.25
    v, w = np.asarray(controller.pd_control(jnp.array([0.2, 0.05]), dt, 1.0, 1.5))
    assert v == pytest.approx(0.8)
    assert w == pytest.approx(np.arctan2(0.05, 0.2) / dt)
    v, w = np.asarray(controller.pd_control(jnp.array([2.0, -3.0]), dt, 1.0, 1.5))
    assert (v, w) == (pytest.approx(1.0), pytest.approx(-1.5))  # both clipped
    v, w = np.asarray(controller.pd_control(jnp.array([-0.5, 0.1]), dt, 1.0, 1.5))
    assert v == 0.0 and w == pytest.approx(1.5)  # behind: no reversing, turn toward it
    v, w = np.asarray(controller.pd_control(jnp.array([0.0, 0.3]), dt, 1.0, 10.0))
    assert v == 0.0 and w == pytest.approx(np.pi / 2 / dt)  # beside: turn in place
    assert np.all(np.asarray(controller.pd_control(jnp.zeros(2), dt, 1.0, 1.5)) == 0.0)
    # the bearing aim_jerk reads is the turn the controller steers (before its clip)
    bearing = [controller.waypoint_bearing(jnp.array(w)) for w in ([0.2, 0.05], [0.0, -0.3])]
    assert np.allclose(bearing, [np.arctan2(0.05, 0.2), -np.pi / 2])
    assert float(controller.waypoint_bearing(jnp.array([1e-4, -2e-4]))) == 0.0  # at the origin


def test_window_is_clamped_and_masked():
    nodes, valid = navigator.window(jnp.int32(1), 8, 4, 5)
    assert np.asarray(valid).tolist() == [False] * 3 + [True] * 7
    assert np.asarray(nodes)[3:].tolist() == list(range(7))
    nodes, valid = navigator.window(jnp.int32(6), 8, 4, 5)
    assert np.asarray(nodes)[valid].tolist() == [2, 3, 4, 5, 6, 7]


def test_subgoal_advances_only_when_close():
    nodes, valid = navigator.window(jnp.int32(5), 20, 4, 5)  # nodes 1..10
    far = jnp.array([9.0, 8, 7, 6, 5, 4, 3.5, 5, 6, 7])  # argmin at slot 6 = node 7
    loc = navigator.localise(far, nodes, valid, 3.0)
    assert (int(loc.closest), int(loc.subgoal)) == (7, 7)
    near = far.at[6].set(2.0)
    loc = navigator.localise(near, nodes, valid, 3.0)
    assert (int(loc.closest), int(loc.subgoal), int(loc.subgoal_slot)) == (7, 8, 7)
    # Closest is the route's last node: the subgoal stays there.
    nodes, valid = navigator.window(jnp.int32(9), 10, 4, 5)
    d = jnp.where(nodes == 9, 0.5, 10.0)
    loc = navigator.localise(d, nodes, valid, 3.0)
    assert (int(loc.closest), int(loc.subgoal)) == (9, 9)
    # Invalid (clamped duplicate) slots never win even with tiny distances.
    nodes, valid = navigator.window(jnp.int32(0), 10, 4, 5)
    d = jnp.where(valid, 5.0, -1.0).at[6].set(1.0)
    assert int(navigator.localise(d, nodes, valid, 3.0).closest) == 2


def test_goal_tolerance_and_frames():
    goal = jnp.array([3.0, 4.0, 0.0])
    assert bool(navigator.goal_reached(jnp.array([0.0, 0.0, 1.0]), goal, 5.0))
    assert not bool(navigator.goal_reached(jnp.array([0.0, 0.0, 1.0]), goal, 4.99))
    world = navigator.robot_to_world(jnp.array([1.0, 2.0, np.pi / 2]), jnp.array([[1.0, 0.0]]))
    assert np.allclose(np.asarray(world), [[1.0, 3.0]], atol=1e-6)
    d = navigator.oracle_distances(jnp.array([0.0, 0.0, 0.0]), jnp.array([[3.0, 4.0, 0.0]]), 2.5)
    assert float(d[0]) == pytest.approx(2.0)
