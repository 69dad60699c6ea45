"""Built-in maps (the four evaluation routes) and seeded procedural training maps.

The evaluation routes follow the paper's Sec. 4.1: two indoor routes with narrow
(2 m) office corridors and two outdoor street routes, ``outdoor-multi-intersection``
being about 200 m long with four consecutive decisions at 3- and 4-way junctions
whose side branches look like the route (same textures, same width, dead ends).
Procedural maps use only the training themes, so every evaluation scene is novel.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from orion_jax.arena.maps import GridMap, MapError, load_map, parse_map
from orion_jax.arena.textures import THEMES

Canvas = list[list[str]]


def _canvas(rows: int, cols: int) -> Canvas:
    return [["#"] * cols for _ in range(rows)]


def _road(g: Canvas, a: tuple[int, int], b: tuple[int, int], width: int = 2) -> None:
    """Carve a straight corridor ``width`` cells wide whose top-left cell runs from a to b."""
    (r0, c0), (r1, c1) = a, b
    for r in range(min(r0, r1), max(r0, r1) + width):
        for c in range(min(c0, c1), max(c0, c1) + width):
            g[r][c] = "."


def _text(g: Canvas, marks: dict[tuple[int, int], str], **header) -> str:
    for (r, c), ch in marks.items():
        if g[r][c] != "." and ch == "o":
            raise MapError(f"built-in map: obstacle at ({r}, {c}) is not on a free cell")
        g[r][c] = ch
    head = [f"{k}: {v}" for k, v in header.items()]
    return "\n".join(head + ["".join(row) for row in g]) + "\n"


def indoor_basic() -> GridMap:
    """A ~37 m straight office corridor with one T junction and a small lobby."""
    g = _canvas(12, 40)
    _road(g, (5, 1), (5, 37))  # main corridor, rows 5-6
    _road(g, (1, 16), (5, 16))  # side branch to the north (dead end)
    _road(g, (3, 26), (3, 29), width=6)  # lobby, rows 3-8, cols 26-34
    marks = {(5, 2): ">", (5, 37): "G", (8, 33): "o", (3, 26): "o"}
    return parse_map(
        _text(g, marks, name="indoor-basic", cell_size=1.0, theme="office"), "indoor-basic"
    )


def indoor_intersection() -> GridMap:
    """Narrow 2 m corridors with a 4-way junction and two T junctions on the route."""
    g = _canvas(26, 36)
    _road(g, (3, 1), (3, 14))  # start corridor going east
    _road(g, (3, 14), (3, 24))  # 4-way junction at col 14: continues east (dead end)
    _road(g, (1, 14), (3, 14))  # ... and north (dead end)
    _road(g, (3, 14), (18, 14))  # route turns south
    _road(g, (18, 5), (18, 14))  # T junction at row 18: west branch (dead end)
    _road(g, (18, 14), (18, 30))  # route turns east
    _road(g, (9, 30), (18, 30))  # T junction at col 30: route turns north
    _road(g, (18, 30), (23, 30))  # ... south branch (dead end)
    marks = {(3, 2): ">", (9, 30): "G"}
    text = _text(g, marks, name="indoor-intersection", cell_size=1.0, theme="lab")
    return parse_map(text, "indoor-intersection")


def outdoor_basic() -> GridMap:
    """A ~90 m mostly straight street through one 4-way intersection, parked vehicles."""
    g = _canvas(12, 40)
    _road(g, (5, 1), (5, 37))
    _road(g, (1, 18), (9, 18))  # the crossing street
    marks = {(5, 2): ">", (5, 37): "G", (6, 9): "o", (5, 28): "o", (2, 19): "o"}
    text = _text(g, marks, name="outdoor-basic", cell_size=2.5, theme="city", lighting="day")
    return parse_map(text, "outdoor-basic")


def outdoor_multi_intersection() -> GridMap:
    """A ~210 m street route with four decisions: 4-way, T, 4-way, T (left, right, left, left)."""
    g = _canvas(45, 51)
    _road(g, (38, 1), (38, 20))  # start street going east
    _road(g, (38, 20), (38, 30))  # J1 (4-way): straight-on branch, dead end
    _road(g, (38, 20), (41, 20))  # J1: south branch, dead end
    _road(g, (24, 20), (38, 20))  # route turns north
    _road(g, (24, 10), (24, 20))  # J2 (T): west branch, dead end
    _road(g, (24, 20), (24, 40))  # route turns east
    _road(g, (24, 40), (24, 48))  # J3 (4-way): east branch, dead end
    _road(g, (24, 40), (32, 40))  # J3: south branch, dead end
    _road(g, (8, 40), (24, 40))  # route turns north
    _road(g, (8, 40), (8, 48))  # J4 (T): east branch, dead end
    _road(g, (8, 24), (8, 40))  # route turns west to the goal
    marks = {
        (38, 2): ">",
        (8, 24): "G",
        (39, 9): "o",
        (25, 30): "o",
        (9, 33): "o",
        (30, 41): "o",
        (38, 27): "o",
    }
    text = _text(
        g,
        marks,
        name="outdoor-multi-intersection",
        cell_size=2.5,
        theme="city",
        lighting="overcast",
        goal_tolerance=3.0,
    )
    return parse_map(text, "outdoor-multi-intersection")


MAPS: dict[str, Callable[[], GridMap]] = {
    "indoor-basic": indoor_basic,
    "indoor-intersection": indoor_intersection,
    "outdoor-basic": outdoor_basic,
    "outdoor-multi-intersection": outdoor_multi_intersection,
}
TRAIN_THEMES = tuple(name for name, t in THEMES.items() if t.split == "train")


def get_map(name_or_path: str) -> GridMap:
    """A built-in map by name, ``procedural-<seed>``, or a map file path."""
    if name_or_path in MAPS:
        return MAPS[name_or_path]()
    if name_or_path.startswith("procedural-") and name_or_path[11:].isdigit():
        return procedural_map(int(name_or_path[11:]))
    if Path(name_or_path).exists():  # a folder too: load_map names what it is
        return load_map(name_or_path)
    raise FileNotFoundError(
        f"no map named {name_or_path!r}: not one of {', '.join(MAPS)}, "
        "not procedural-<seed>, and no such file"
    )


def _lattice_edges(rng: np.random.Generator, nx: int, ny: int, extra: float) -> set:
    """A random spanning tree over an nx x ny lattice plus extra edges (loops, 4-way junctions)."""
    nodes = [(i, j) for i in range(ny) for j in range(nx)]
    start = nodes[rng.integers(len(nodes))]
    seen, stack, edges = {start}, [start], set()
    while stack:
        i, j = stack[-1]
        nbrs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        nbrs = [n for n in nbrs if 0 <= n[0] < ny and 0 <= n[1] < nx and n not in seen]
        if not nbrs:
            stack.pop()
            continue
        n = nbrs[rng.integers(len(nbrs))]
        edges.add(frozenset(((i, j), n)))
        seen.add(n)
        stack.append(n)
    for a in nodes:
        for b in ((a[0] + 1, a[1]), (a[0], a[1] + 1)):
            if b[0] < ny and b[1] < nx and rng.random() < extra:
                edges.add(frozenset((a, b)))
    return edges


def _farthest_pair(edges: set, nodes: list) -> tuple:
    """Two lattice nodes far apart along the corridor graph (double BFS)."""
    adj = {n: [] for n in nodes}
    for e in edges:
        a, b = tuple(e)
        adj[a].append(b)
        adj[b].append(a)

    def bfs(src):
        dist, frontier = {src: 0}, [src]
        while frontier:
            nxt = []
            for n in frontier:
                for m in adj[n]:
                    if m not in dist:
                        dist[m] = dist[n] + 1
                        nxt.append(m)
            frontier = nxt
        return max(dist, key=dist.get)

    a = bfs(nodes[0])
    return a, bfs(a)


def procedural_map(seed: int, nx: int = 3, ny: int = 3) -> GridMap:
    """A seeded training map: a corridor network with L, T (3-way) and 4-way junctions."""
    rng = np.random.default_rng(seed)
    theme = TRAIN_THEMES[rng.integers(len(TRAIN_THEMES))]
    indoor = THEMES[theme].indoor
    width, cell = (2, 1.0) if indoor else (3, 2.0)
    spacing = int(rng.integers(7, 10))
    g = _canvas(ny * spacing + 2, nx * spacing + 2)
    at = {
        (i, j): (1 + i * spacing + spacing // 3, 1 + j * spacing + spacing // 3)
        for i in range(ny)
        for j in range(nx)
    }
    edges = _lattice_edges(rng, nx, ny, extra=0.3)
    for e in edges:
        a, b = tuple(e)
        _road(g, at[a], at[b], width)
    s, t = _farthest_pair(edges, list(at))
    marks = {at[s]: "S", at[t]: "G"}
    if not indoor:  # parked vehicles along one side of 3-wide streets
        free = [(r, c) for r, row in enumerate(g) for c, ch in enumerate(row) if ch == "."]
        near_node = {
            (r + dr, c + dc)
            for r, c in at.values()
            for dr in range(-1, width + 1)
            for dc in range(-1, width + 1)
        }
        edge_cells = [p for p in free if p not in near_node and _is_edge(g, *p, width)]
        for k in rng.permutation(len(edge_cells))[:4]:
            marks[edge_cells[k]] = "o"
    heading = _open_heading(g, *at[s])
    text = _text(
        g, marks, name=f"procedural-{seed}", cell_size=cell, theme=theme, start_heading=heading
    )
    return parse_map(text, f"procedural-{seed}")


def _is_edge(g: Canvas, r: int, c: int, width: int) -> bool:
    """A free cell against a wall on one side, with width-1 free cells on the other."""

    def at(i: int, j: int) -> str:
        return g[i][j] if 0 <= i < len(g) and 0 <= j < len(g[0]) else "#"

    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        inner = all(at(r + k * dr, c + k * dc) == "." for k in range(1, width))
        if at(r - dr, c - dc) == "#" and inner and at(r + width * dr, c + width * dc) == "#":
            return True
    return False


def _open_heading(g: Canvas, r: int, c: int) -> float:
    """Degrees of the first open direction from a cell (east, north, west, south)."""
    for deg, (dr, dc) in ((0, (0, 1)), (90, (-1, 0)), (180, (0, -1)), (-90, (1, 0))):
        if g[r + 2 * dr][c + 2 * dc] == ".":
            return float(deg)
    return 0.0
