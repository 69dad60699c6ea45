"""Plain-text arena maps: the format a user writes by hand, and its parser.

A map file is a header of ``key: value`` lines followed by a grid of characters,
one grid row per line. Lines starting with ``;`` are comments anywhere; in the header a
``;`` also starts a comment after a value. A blank line ends the grid; only blank and
comment lines may follow it::

    name: my-corridor
    cell_size: 1.0        ; metres per grid cell
    wall_height: 2.5      ; metres
    theme: office         ; texture theme (see orion_jax.arena.textures.THEMES)
    lighting: day         ; day | overcast | dusk | indoor (the MJCF light only)
    goal_tolerance: 1.0   ; metres (default: 1.0 indoor themes, 3.0 outdoor themes)
    start_heading: 0      ; degrees, for an ``S`` start (0 = east / +x, 90 = north / +y)
    ##########
    #S......G#
    #..o.....#
    ##########

Grid characters: ``#`` wall, ``.`` free floor, ``o`` obstacle / distractor box,
``G`` goal, ``S`` start (heading from ``start_heading``) or ``>`` ``<`` ``^`` ``v``
a start facing east / west / north / south. Exactly one start and one goal; the
border must be wall. Row 0 of the grid is the north edge: cell (row r, column c)
has its centre at x = (c + 0.5) * cell_size, y = (rows - r - 0.5) * cell_size.
Every error raises :class:`MapError` naming the file, line and column.

``lighting`` sets the MJCF scene's light (:mod:`orion_jax.arena.mjcf`, for MuJoCo viewers);
the JAX camera that renders observations takes its look from ``camera.RenderParams`` and
does not read it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

WALL, FREE, OBSTACLE, GOAL = "#", ".", "o", "G"
START_HEADINGS = {">": 0.0, "^": 90.0, "<": 180.0, "v": -90.0}  # degrees
START_CHARS = ("S", *START_HEADINGS)
GRID_CHARS = (WALL, FREE, OBSTACLE, GOAL, *START_CHARS)
LIGHTINGS = ("day", "overcast", "dusk", "indoor")
_NUMERIC_KEYS = ("cell_size", "wall_height", "goal_tolerance", "start_heading")
_TEXT_KEYS = ("name", "theme", "lighting")


class MapError(ValueError):
    """A map file that does not parse or describes an impossible route."""


@dataclass(frozen=True)
class GridMap:
    """A parsed map: the character grid plus its header values."""

    name: str
    rows: tuple[str, ...]
    cell_size: float
    wall_height: float
    theme: str
    lighting: str
    goal_tolerance: float
    start: tuple[int, int]  # (row, col)
    start_heading: float  # radians
    goal: tuple[int, int]
    source: str = "<string>"

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the grid."""
        return len(self.rows), len(self.rows[0])

    def cell_center(self, row: int, col: int) -> tuple[float, float]:
        """World (x, y) in metres of a cell's centre."""
        return (col + 0.5) * self.cell_size, (len(self.rows) - row - 0.5) * self.cell_size

    def blocked(self) -> list[list[bool]]:
        """Per cell, True where the robot cannot drive (wall or obstacle)."""
        return [[ch in (WALL, OBSTACLE) for ch in row] for row in self.rows]

    @property
    def start_pose(self) -> tuple[float, float, float]:
        """Start (x, y, yaw) in metres / radians."""
        return (*self.cell_center(*self.start), self.start_heading)

    @property
    def goal_xy(self) -> tuple[float, float]:
        """Goal (x, y) in metres."""
        return self.cell_center(*self.goal)

    def to_text(self) -> str:
        """The map in its own file format (parses back to an equal map)."""
        head = [
            f"name: {self.name}",
            f"cell_size: {self.cell_size:g}",
            f"wall_height: {self.wall_height:g}",
            f"theme: {self.theme}",
            f"lighting: {self.lighting}",
            f"goal_tolerance: {self.goal_tolerance:g}",
            f"start_heading: {math.degrees(self.start_heading):g}",
        ]
        return "\n".join(head + list(self.rows)) + "\n"


def load_map(path: str | Path) -> GridMap:
    """Read and parse a map file."""
    path = Path(path)
    if path.is_dir():
        raise MapError(f"map file {path} is a folder, not a map file")
    if not path.is_file():
        raise FileNotFoundError(f"map file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise MapError(f"{path}: not a text map file (not UTF-8 at byte {err.start})") from None
    return parse_map(text, source=str(path))


def parse_map(text: str, source: str = "<string>") -> GridMap:
    """Parse map text (module docstring format); ``source`` names the file in errors."""
    header: dict[str, str] = {}
    grid: list[tuple[int, str]] = []  # (1-based line number, row text)
    ended = False  # a blank line after grid rows ends the grid
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if raw.lstrip().startswith(";"):
            continue  # a comment line, anywhere
        line = raw.split(";", 1)[0].rstrip() if not grid else raw.rstrip()
        if not line.strip():
            ended = ended or bool(grid)
            continue
        if ended:
            raise MapError(
                f"{source}:{lineno}:1: text after the grid (a blank line ends the grid; "
                "only blank and ';' comment lines may follow it)"
            )
        if not grid and ":" in line and line.split(":", 1)[0].strip().isidentifier():
            key, value = (s.strip() for s in line.split(":", 1))
            if key not in _NUMERIC_KEYS + _TEXT_KEYS:
                raise MapError(f"{source}:{lineno}:1: unknown header key {key!r}")
            header[key] = value
            continue
        grid.append((lineno, line))
    if not grid:
        raise MapError(f"{source}:1:1: map has no grid rows")
    return _build(header, grid, source)


def _number(header: dict[str, str], key: str, default: float, source: str) -> float:
    try:
        return float(header.get(key, default))
    except ValueError:
        raise MapError(f"{source}: header {key!r} is not a number: {header[key]!r}") from None


def _build(header: dict[str, str], grid: list[tuple[int, str]], source: str) -> GridMap:
    from orion_jax.arena.textures import THEMES  # the theme decides indoor vs outdoor

    width = len(grid[0][1])
    starts, goals = [], []
    for lineno, row in grid:
        if len(row) != width:
            col = min(len(row), width) + 1
            raise MapError(
                f"{source}:{lineno}:{col}: ragged grid row of length {len(row)} (expected {width})"
            )
        for col, ch in enumerate(row):
            if ch not in GRID_CHARS:
                raise MapError(f"{source}:{lineno}:{col + 1}: unknown map character {ch!r}")
            if ch in START_CHARS:
                starts.append((lineno, col, ch))
            elif ch == GOAL:
                goals.append((lineno, col))
    first_line = grid[0][0]
    for what, found in (("start", starts), ("goal", goals)):
        if len(found) != 1:
            where = f"{found[1][0]}:{found[1][1] + 1}" if found else f"{first_line}:1"
            raise MapError(f"{source}:{where}: map needs exactly one {what}, found {len(found)}")
    rows = tuple(row for _, row in grid)
    _check_border(rows, grid, source)
    theme = header.get("theme", "office")
    if theme not in THEMES:
        raise MapError(f"{source}: unknown theme {theme!r}; choose one of {', '.join(THEMES)}")
    lighting = header.get("lighting", "indoor" if THEMES[theme].indoor else "day")
    if lighting not in LIGHTINGS:
        raise MapError(f"{source}: unknown lighting {lighting!r}; choose one of {LIGHTINGS}")
    s_line, s_col, s_ch = starts[0]
    heading = START_HEADINGS.get(s_ch, _number(header, "start_heading", 0.0, source))
    cell = _number(header, "cell_size", 1.0, source)
    if cell <= 0:
        raise MapError(f"{source}: cell_size must be positive, got {cell}")
    tol_default = 1.0 if THEMES[theme].indoor else 3.0
    gmap = GridMap(
        name=header.get("name", Path(source).stem if source != "<string>" else "map"),
        rows=rows,
        cell_size=cell,
        wall_height=_number(header, "wall_height", 2.5, source),
        theme=theme,
        lighting=lighting,
        goal_tolerance=_number(header, "goal_tolerance", tol_default, source),
        start=(s_line - first_line, s_col),
        start_heading=math.radians(heading),
        goal=(goals[0][0] - first_line, goals[0][1]),
        source=source,
    )
    _check_start_fits(gmap, s_line, s_col)
    if not _reachable(gmap.blocked(), gmap.start, gmap.goal):
        g_line, g_col = goals[0]
        raise MapError(f"{source}:{g_line}:{g_col + 1}: goal is unreachable from the start")
    return gmap


def _check_border(rows: tuple[str, ...], grid: list[tuple[int, str]], source: str) -> None:
    """The start sitting in the border counts as 'inside a wall'; any open border is an error."""
    last = len(rows) - 1
    for r, (lineno, row) in enumerate(grid):
        for c, ch in enumerate(row):
            on_border = r in (0, last) or c in (0, len(row) - 1)
            if on_border and ch != WALL:
                what = "start inside the boundary wall" if ch in START_CHARS else "open border"
                raise MapError(f"{source}:{lineno}:{c + 1}: {what} (border cells must be '#')")


ROBOT_HALF_WIDTH = 0.335  # Husky footprint 0.99 x 0.67 m (REFERENCE section 7)


def _check_start_fits(gmap: GridMap, lineno: int, col: int) -> None:
    """A start whose cell is narrower than the Husky puts the robot inside a wall."""
    r, c = gmap.start
    blocked = gmap.blocked()
    near_wall = any(blocked[r + dr][c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1))
    if near_wall and gmap.cell_size / 2 < ROBOT_HALF_WIDTH + 0.02:
        raise MapError(
            f"{gmap.source}:{lineno}:{col + 1}: start inside a wall: the Husky (0.67 m wide) "
            f"does not fit a {gmap.cell_size:g} m cell next to a wall"
        )


def _reachable(blocked: list[list[bool]], start: tuple[int, int], goal: tuple[int, int]) -> bool:
    """4-connected breadth-first search over free cells."""
    seen = {start}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        if (r, c) == goal:
            return True
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if (nr, nc) not in seen and not blocked[nr][nc]:
                seen.add((nr, nc))
                queue.append((nr, nc))
    return False
