"""The protocol's plumbing on the arena: recorded reruns, deployment settings, Table 1 columns."""

import numpy as np
import pytest

pytest.importorskip("orion_jax.arena.camera")

from orion_jax.config import preset  # noqa: E402
from orion_jax.evaluate import runner  # noqa: E402
from orion_jax.evaluate.methods import baseline_method  # noqa: E402

# Two small maps that differ in start, heading, size and theme (one indoor, one outdoor), so an
# episode run in the wrong one starts and moves elsewhere.
NORTH_MAP = """name: north-hall
cell_size: 1.0
theme: office
goal_tolerance: 1.0
#########
#>.....G#
#.......#
#########
"""
SOUTH_MAP = """name: south-street
cell_size: 1.0
theme: city
goal_tolerance: 1.0
############
#..........#
#G........<#
#..........#
############
"""


def _cfg(**over):
    base = {
        "arena.image_size": 16,
        "arena.texture_size": 16,
        "evaluate.episodes": 2,
        "evaluate.time_limit_s": 2.0,
    }
    return preset("tiny", {**base, **over})


@pytest.fixture(scope="module")
def two_maps(tmp_path_factory):
    folder = tmp_path_factory.mktemp("maps")
    (folder / "north.map").write_text(NORTH_MAP)
    (folder / "south.map").write_text(SOUTH_MAP)
    return [str(folder / "north.map"), str(folder / "south.map")]


def test_recorded_reruns_on_shared_routes_happen_in_their_own_route(two_maps):
    """``--record`` reruns each route's episodes with frames kept: on the shared program the
    second route's rerun must drive the second route's world, as its batched episodes did."""
    cfg = _cfg()
    method = baseline_method("random", cfg)
    batched, rerun, programs = {}, {}, {}

    def on_route(setup, nav, keys, by_method):
        batched[setup.name] = by_method["random"][0]
        rerun[setup.name] = runner.rerun_episodes(method, setup, nav, keys, programs)

    res = runner.evaluate([method], two_maps, cfg, on_route=on_route)
    assert res["meta"]["shared_program"]
    starts = [batched[name].start_pose for name in two_maps]
    assert np.linalg.norm(starts[0][:, :2] - starts[1][:, :2], axis=-1).min() > 3.0
    for name in two_maps:
        want, got = batched[name], rerun[name]
        np.testing.assert_allclose(got.start_pose, want.start_pose, atol=1e-5)
        np.testing.assert_allclose(got.poses, want.poses, atol=1e-4)
        assert np.array_equal(got.closest, want.closest)
        assert got.frames.shape == (2, 8, 16, 16, 3)
    # the two routes' recorded first frames show different scenes
    first = [rerun[name].frames[0, 0].astype(float) for name in two_maps]
    assert np.abs(first[0] - first[1]).mean() > 1.0
    assert list(programs) == [("random", "rerun")]  # one rerun program served both routes
