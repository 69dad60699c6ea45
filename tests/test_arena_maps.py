"""Map format, registry and MJCF compilation (no JAX programs: fast)."""

import math

import mujoco
import numpy as np
import pytest

from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.expert import plan_route
from orion_jax.arena.maps import MapError, load_map, parse_map
from orion_jax.arena.mjcf import build_model, map_boxes
from orion_jax.arena.registry import MAPS, get_map, procedural_map
from orion_jax.arena.textures import THEMES, make_texture

GOOD = """name: tiny
cell_size: 1.0
theme: office
#######
#>...G#
#.....#
#######
"""


def test_parse_good_map_geometry():
    m = parse_map(GOOD, "tiny.map")
    assert m.shape == (4, 7) and m.start == (1, 1) and m.goal == (1, 5)
    # row 1 of 4 rows: centre y = (4 - 1 - 0.5) * 1.0 = 2.5
    assert m.start_pose == (1.5, 2.5, 0.0)
    assert m.goal_tolerance == 1.0 and m.lighting == "indoor"
    assert parse_map(m.to_text(), "tiny.map") == m  # every field survives the text form


@pytest.mark.parametrize(
    "grid, where, words",
    [
        ("#####\n#S.G#\n#.x.#\n#####", "bad.map:7:3", "unknown map character 'x'"),
        ("#####\n#S.G#\n#...\n#####", "bad.map:7:5", "ragged"),
        ("#####\n#..G#\n#...#\n#####", "bad.map:5:1", "exactly one start"),
        ("#####\n#S..#\n#...#\n#####", "bad.map:5:1", "exactly one goal"),
        ("#######\n#S.#.G#\n#..#..#\n#######", "bad.map:6:6", "unreachable"),
        ("#S###\n#..G#\n#...#\n#####", "bad.map:5:2", "start inside"),
        ("#####\n#S.G.\n#...#\n#####", "bad.map:6:5", "open border"),
        ("#####\n#S.G#\n#####\n\n#...#", "bad.map:9:1", "text after the grid"),
    ],
)
def test_parse_errors_name_file_line_column(grid, where, words):
    text = "name: bad\ncell_size: 1.0\ntheme: office\n; a comment line\n" + grid
    with pytest.raises(MapError) as err:
        parse_map(text, "bad.map")
    assert str(err.value).startswith(where + ":"), str(err.value)
    assert words in str(err.value)


def test_comment_lines_anywhere_and_after_the_grid():
    """A ';' line inside the grid is a comment (it used to read as a ragged row); blank and
    comment lines may follow the grid."""
    plain = parse_map(GOOD, "tiny.map")
    lines = GOOD.rstrip("\n").split("\n")
    at = len(lines) - 2  # between two grid rows
    text = "\n".join(lines[:at] + ["  ; a note on the next row"] + lines[at:])
    assert parse_map(text + "\n\n; the end\n\n", "tiny.map") == plain


def test_start_where_the_robot_does_not_fit():
    with pytest.raises(MapError, match=r"narrow.map:3:2: start inside a wall"):
        parse_map("cell_size: 0.5\n#####\n#S.G#\n#####", "narrow.map")


def test_header_errors():
    with pytest.raises(MapError, match="m.map:1:1: unknown header key 'colour'"):
        parse_map("colour: red\n###\n#S#\n###", "m.map")
    with pytest.raises(MapError, match="unknown theme"):
        parse_map("theme: moon\n####\n#SG#\n####", "m.map")


def test_load_map_file(tmp_path):
    path = tmp_path / "tiny.map"
    path.write_text(GOOD)
    assert load_map(path).name == "tiny"
    assert get_map(str(path)).rows == parse_map(GOOD).rows
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "none.map")
    with pytest.raises(FileNotFoundError, match="indoor-basic"):
        get_map("no-such-map")
    # a folder, or bytes that are not text, are named as what they are
    with pytest.raises(MapError, match=r"map file .* is a folder, not a map file"):
        get_map(str(tmp_path))
    (tmp_path / "binary.map").write_bytes(b"name: x\n\xff\xfe#")
    with pytest.raises(MapError, match=r"binary.map: not a text map file \(not UTF-8 at byte 8\)"):
        get_map(str(tmp_path / "binary.map"))


def test_a_file_given_as_a_dataset_folder_is_named(tmp_path):
    from orion_jax.config import preset
    from orion_jax.data import gnm
    from orion_jax.data.errors import DatasetError

    tracks = tmp_path / "poses.npz"
    tracks.write_bytes(b"PK")
    data = preset("tiny", {"data.source": "disk", "data.paths": str(tracks)}).data
    with pytest.raises(DatasetError, match=r"poses.npz is a file, not a folder \(pose tracks"):
        gnm.build_index(data, "train")


def test_registry_routes_are_paper_like():
    lengths = {name: plan_route(make()).length for name, make in MAPS.items()}
    assert 180 <= lengths["outdoor-multi-intersection"] <= 230  # "about 200 m"
    for name, make in MAPS.items():
        m = make()
        assert THEMES[m.theme].split == "eval"
        walls, obstacles = map_boxes(m)
        assert len(walls) + len(obstacles) < 60, name  # MJX cost grows with boxes


def test_multi_intersection_has_four_decisions():
    """The route turns at four junctions, each with an untaken branch (a dead end)."""
    m = MAPS["outdoor-multi-intersection"]()
    route = plan_route(m)
    pts = route.waypoints[:: int(5.0 / route.spacing)]  # every 5 m
    heading = np.unwrap(np.arctan2(*np.diff(pts, axis=0).T[::-1]))
    turning = np.abs(np.diff(heading)) > np.radians(30)
    turns = int(turning[0]) + int(np.sum(turning[1:] & ~turning[:-1]))
    assert turns == 4
    blocked = np.array(m.blocked())
    free = ~blocked
    # dead ends: free cells with exactly one free 4-neighbour... of a 2-wide road, so 2 of 8
    nbrs = sum(np.roll(np.roll(free, dr, 0), dc, 1) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
    dead_end_cells = free & (nbrs == 4)  # corner cell of a road's closed end (itself + 3)
    assert dead_end_cells.sum() >= 2 * 6  # start street end, six untaken branches


def test_procedural_maps_are_seeded_and_train_themed():
    a, b = procedural_map(7), procedural_map(7)
    assert a == b and procedural_map(8).rows != a.rows
    for seed in range(6):
        m = procedural_map(seed)
        assert THEMES[m.theme].split == "train"
        assert plan_route(m).length > 20


def test_mjcf_model_contract():
    m = get_map("outdoor-basic")
    model = build_model(m, ArenaConfig(texture_size=16))
    box, plane = int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_PLANE)
    static = model.geom_bodyid == 0
    assert set(model.geom_type[static].tolist()) == {box, plane}
    assert (model.geom_group[static] == 0).all() and (model.geom_group[~static] == 2).all()
    assert (model.geom_matid >= 0).all()  # every geom has a material (mjx.ray needs them)
    textured = model.mat_texid[model.geom_matid[static]].max(axis=1)
    assert (textured >= 0).all() and (model.tex_height == 16).all()
    floor = model.geom_type == plane
    assert model.geom_contype[floor].sum() + model.geom_conaffinity[floor].sum() == 0
    hull = model.geom("hull")
    assert hull.type == mujoco.mjtGeom.mjGEOM_CAPSULE and hull.contype == 1
    # capsule spans the Husky footprint: 0.99 m long, 0.67 m wide
    assert math.isclose(2 * (hull.size[0] + hull.size[1]), 0.99, abs_tol=1e-6)
    assert math.isclose(2 * hull.size[0], 0.67, abs_tol=1e-6)
    # 12 steps fill one 4 Hz decision exactly (the nominal 0.02 s rounded)
    assert model.nq == 3 and math.isclose(model.opt.timestep, 0.25 / 12)


def test_textures_are_seeded_uint8():
    a = make_texture("brick", 16, 3)
    assert a.shape == (16, 16, 3) and a.dtype == np.uint8
    assert (a == make_texture("brick", 16, 3)).all() and (a != make_texture("brick", 16, 4)).any()
