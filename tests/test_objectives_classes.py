"""Goal-relative angles, ordinal / REPO classes and bin edges against hand-worked values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.objectives import (
    ObjectiveConfig,
    ObjectiveError,
    angle_to_class,
    class_edges,
    equal_angle_edges,
    goal_relative_angle,
    kmeans_bin_edges,
    num_classes,
    repo_class,
)

DEG = np.pi / 180.0


def test_goal_relative_angle_hand_worked():
    # Heading +y, goal up-left at (-1, 1): 45 deg to the left (counter-clockwise).
    pose = jnp.array([[0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    goal = jnp.array([[-1.0, 1.0], [0.0, -2.0], [3.0, 1.0], [-1.0, 0.0]])
    alpha = np.asarray(goal_relative_angle(pose, goal))
    # right of heading +x is -90; ahead is 0; straight behind is pi, which wraps to -pi.
    np.testing.assert_allclose(alpha, [45 * DEG, -90 * DEG, 0.0, -np.pi], atol=1e-6)


def test_goal_relative_angle_wraps_around_pi():
    # Heading just short of +pi, goal just past -pi: the offset is +0.2, not -2 pi + 0.2.
    yaw = np.pi - 0.1
    goal = np.array([np.cos(-np.pi + 0.1), np.sin(-np.pi + 0.1)])
    alpha = float(goal_relative_angle(jnp.array([0.0, 0.0, yaw]), jnp.asarray(goal)))
    assert alpha == pytest.approx(0.2, abs=1e-5)
    # An unwrapped yaw of 2 pi + 90 deg is the same heading as 90 deg.
    alpha = float(goal_relative_angle(jnp.array([0.0, 0.0, 2.5 * np.pi]), jnp.array([-1.0, 1.0])))
    assert alpha == pytest.approx(45 * DEG, abs=1e-5)


def test_equal_edges_and_classes_k5():
    edges = equal_angle_edges(5)
    np.testing.assert_allclose(edges / DEG, [-90, -54, -18, 18, 54, 90], atol=1e-4)
    alpha = jnp.array([45, -89, -54, 0, 17.9, 18, 89.9, 90, -90, -90.1, 179, -180]) * DEG
    got = np.asarray(angle_to_class(alpha, edges))
    # class 0 = far right; the lower edge is inside a bin, the upper fov limit is out of view.
    np.testing.assert_array_equal(got, [3, 0, 1, 2, 2, 3, 4, 5, 0, 5, 5, 5])
    assert got.dtype == np.int32
    assert int(angle_to_class(jnp.float32(jnp.nan), edges)) == 5


def test_angle_to_class_jit_vmap():
    edges = jnp.asarray(equal_angle_edges(3, (-60.0, 60.0)))
    alpha = jnp.array([[-50.0, -10.0], [30.0, 70.0]]) * DEG
    expected = np.array([[0, 1], [2, 3]])
    np.testing.assert_array_equal(jax.jit(angle_to_class)(alpha, edges), expected)
    np.testing.assert_array_equal(jax.vmap(angle_to_class, (0, None))(alpha, edges), expected)


def test_hand_worked_pose_to_class():
    edges = equal_angle_edges(5)
    alpha = goal_relative_angle(jnp.array([0.0, 0.0, np.pi / 2]), jnp.array([-1.0, 1.0]))
    assert int(angle_to_class(alpha, edges)) == 3  # 45 deg left lies in [18, 54)


def test_kmeans_edges_bimodal():
    rng = np.random.default_rng(0)
    angles = np.concatenate([rng.normal(-60, 3, 400), rng.normal(20, 3, 400), [150.0, -170]]) * DEG
    edges = kmeans_bin_edges(angles, 2) / DEG
    # centres near -60 and 20 -> the one inner edge is their midpoint, about -20 deg.
    assert edges[0] == pytest.approx(-90) and edges[-1] == pytest.approx(90)
    assert edges[1] == pytest.approx(-20.0, abs=0.8)
    # the out-of-view angles (150, -170 deg) take no part in the fit; the order of the
    # samples none either
    np.testing.assert_array_equal(kmeans_bin_edges(angles[:-2], 2), kmeans_bin_edges(angles, 2))
    shuffled = rng.permutation(angles)
    np.testing.assert_allclose(
        kmeans_bin_edges(shuffled, 2), kmeans_bin_edges(angles, 2), atol=1e-9
    )


def test_kmeans_edges_uniform_match_equal_edges():
    angles = np.linspace(-90, 90, 3601)[:-1] * DEG
    np.testing.assert_allclose(kmeans_bin_edges(angles, 5), equal_angle_edges(5), atol=0.5 * DEG)


def test_kmeans_too_few_angles_raises():
    with pytest.raises(ObjectiveError, match="in-view"):
        kmeans_bin_edges(np.array([0.1, 3.0]), 3)


def test_repo_classes_all_sign_patterns():
    # class = [dx > 0] + 2 [dy > 0] + 4 [dtheta > 0], written out by hand.
    table = {
        (-1, -1, -1): 0,
        (+1, -1, -1): 1,
        (-1, +1, -1): 2,
        (+1, +1, -1): 3,
        (-1, -1, +1): 4,
        (+1, -1, +1): 5,
        (-1, +1, +1): 6,
        (+1, +1, +1): 7,
    }
    rel = jnp.array([[0.5 * s for s in signs] for signs in table], jnp.float32)
    np.testing.assert_array_equal(repo_class(rel), list(table.values()))
    assert int(repo_class(jnp.zeros(3))) == 0


def test_class_edges_from_config():
    np.testing.assert_allclose(class_edges(ObjectiveConfig()), equal_angle_edges(5))
    cfg = ObjectiveConfig(bin_scheme="kmeans", num_bins=2)
    angles = np.array([-60.0, -61.0, 20.0, 21.0]) * DEG
    assert class_edges(cfg, angles)[1] / DEG == pytest.approx(-20.0, abs=1.0)
    with pytest.raises(ObjectiveError, match="train_angles"):
        class_edges(cfg)
    with pytest.raises(ObjectiveError, match="bin_scheme"):
        class_edges(ObjectiveConfig(bin_scheme="quantile"))
    assert num_classes(ObjectiveConfig()) == 6
    assert num_classes(ObjectiveConfig(class_scheme="repo")) == 8
