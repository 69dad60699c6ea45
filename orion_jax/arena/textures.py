"""Procedural, seeded textures and the themes that combine them.

Every texture is made here from a seed (no image files): painted walls, doors,
wood, carpet, tiles, building facades, brick, concrete, foliage, road, sidewalk,
crates and vehicles. Image row 0 is the top of a wall (baseboards, kerbs and
door sills are drawn in the last rows). Evaluation maps and procedural training
maps use disjoint themes (``Theme.split``), so evaluation scenes are novel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Theme:
    """Which textures and colours make up a map's look."""

    indoor: bool
    split: str  # "eval" | "train"
    walls: tuple[str, ...]  # texture kinds; each wall box picks one (seeded)
    floor: str
    obstacle: str
    palette: tuple[tuple[int, int, int], ...]  # base colours the kinds draw from


THEMES: dict[str, Theme] = {
    # evaluation themes (the built-in routes)
    "office": Theme(
        True,
        "eval",
        ("painted", "painted", "door"),
        "carpet",
        "crate",
        ((214, 206, 188), (120, 96, 70), (92, 98, 120)),
    ),
    "lab": Theme(
        True,
        "eval",
        ("painted", "door", "wood"),
        "tiles",
        "crate",
        ((196, 210, 214), (150, 110, 72), (70, 80, 90)),
    ),
    "city": Theme(
        False,
        "eval",
        ("facade", "brick", "concrete", "foliage"),
        "road",
        "vehicle",
        ((176, 164, 150), (150, 70, 52), (60, 110, 60)),
    ),
    # training themes: other colours and other pattern mixes
    "school": Theme(
        True,
        "train",
        ("painted", "door", "tiles"),
        "wood",
        "crate",
        ((226, 222, 150), (70, 120, 160), (160, 80, 70)),
    ),
    "hospital": Theme(
        True,
        "train",
        ("painted", "tiles", "door"),
        "tiles",
        "crate",
        ((230, 236, 236), (120, 170, 150), (90, 90, 110)),
    ),
    "warehouse": Theme(
        True,
        "train",
        ("concrete", "brick", "door"),
        "concrete",
        "crate",
        ((150, 150, 140), (110, 60, 40), (190, 150, 60)),
    ),
    "suburb": Theme(
        False,
        "train",
        ("facade", "foliage", "wood"),
        "sidewalk",
        "vehicle",
        ((210, 190, 160), (80, 140, 70), (140, 60, 60)),
    ),
    "industrial": Theme(
        False,
        "train",
        ("concrete", "brick", "facade"),
        "road",
        "vehicle",
        ((128, 132, 140), (120, 90, 70), (200, 120, 40)),
    ),
}


def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1]: a coarse random grid upsampled bilinearly. [size, size]"""
    coarse = rng.random((cells + 1, cells + 1))
    t = np.linspace(0, cells, size, endpoint=False)
    i = t.astype(int)
    f = t - i
    rows = coarse[i] * (1 - f)[:, None] + coarse[i + 1] * f[:, None]
    return rows[:, i] * (1 - f)[None] + rows[:, i + 1] * f[None]


def _shade(base, field: np.ndarray, amount: float) -> np.ndarray:
    """Base colour modulated by a [size, size] field around 1. -> float [size, size, 3]"""
    return np.asarray(base, float)[None, None] * (1 + amount * (field[..., None] - 0.5))


def _jitter(rng: np.random.Generator, colour) -> np.ndarray:
    return np.clip(np.asarray(colour, float) * rng.uniform(0.85, 1.15, 3), 0, 255)


def _painted(rng, n, c):
    img = _shade(c, _noise(rng, n, 3), 0.12)
    img[-max(1, n // 10) :] = _jitter(rng, (60, 55, 50))  # baseboard
    return img


def _door(rng, n, c):
    img = _painted(rng, n, c)
    x0, x1, y0 = n // 4, 3 * n // 4, n // 8
    img[y0:, x0:x1] = _shade(_jitter(rng, (110, 75, 45)), _noise(rng, n, 6), 0.3)[y0:, x0:x1]
    img[y0:, x0 : x0 + 1] = img[y0:, x1 - 1 : x1] = img[y0 : y0 + 1, x0:x1] = 40  # frame
    img[n // 2, x1 - 3 : x1 - 1] = 220  # handle
    return img


def _wood(rng, n, c):
    y = np.arange(n)[:, None] + 3 * _noise(rng, n, 4)
    grain = 0.5 + 0.5 * np.sin(y * rng.uniform(0.8, 1.4))
    return _shade(_jitter(rng, (150, 105, 65)), grain, 0.35)


def _carpet(rng, n, c):
    return _shade(c, 0.6 * rng.random((n, n)) + 0.4 * _noise(rng, n, 4), 0.4)


def _tiles(rng, n, c):
    img = _shade(c, _noise(rng, n, 2), 0.1)
    step = max(4, n // 4)
    img[::step] = img[:, ::step] = _jitter(rng, (90, 90, 90))
    return img


def _facade(rng, n, c):
    img = _shade(c, _noise(rng, n, 4), 0.15)
    step = max(4, n // 4)
    glass = _jitter(rng, (70, 90, 120))
    for y in range(step // 4, n - step // 2, step):
        for x in range(step // 4, n - step // 4, step):
            img[y : y + step // 2, x : x + step // 2] = glass * rng.uniform(0.7, 1.3)
    return img


def _brick(rng, n, c):
    img = np.empty((n, n, 3))
    bh, bw = max(2, n // 8), max(4, n // 4)
    for r, y in enumerate(range(0, n, bh)):
        for x in range(-(r % 2) * bw // 2, n, bw):
            img[y : y + bh, max(0, x) : x + bw] = _jitter(rng, (150, 72, 52))
        img[y] = (200, 196, 188)  # mortar
    img[:, ::bw] = (200, 196, 188)
    return img


def _concrete(rng, n, c):
    return _shade(_jitter(rng, (150, 150, 146)), _noise(rng, n, 8) + 0.3 * rng.random((n, n)), 0.3)


def _foliage(rng, n, c):
    leaves = 0.5 * _noise(rng, n, 8) + 0.5 * rng.random((n, n))
    return _shade(_jitter(rng, (60, 120, 55)), leaves, 0.9)


def _road(rng, n, c):
    img = _shade(
        _jitter(rng, (70, 70, 74)), 0.5 * _noise(rng, n, 8) + 0.5 * rng.random((n, n)), 0.3
    )
    w = max(1, n // 16)
    img[n // 2 - w : n // 2 + w, : n // 2] = (220, 210, 150)  # dashed lane marking
    return img


def _sidewalk(rng, n, c):
    return _tiles(rng, n, (180, 176, 168))


def _crate(rng, n, c):
    img = _wood(rng, n, c)
    img[:2] = img[-2:] = img[:, :2] = img[:, -2:] = 60
    return img


def _vehicle(rng, n, c):
    img = _shade(_jitter(rng, c), _noise(rng, n, 2), 0.2)
    img[n // 8 : n // 2, n // 8 : -n // 8] = _jitter(rng, (40, 50, 60))  # windows
    img[-n // 6 :] = 25  # tyres / shadow
    return img


_KINDS = {
    "painted": _painted,
    "door": _door,
    "wood": _wood,
    "carpet": _carpet,
    "tiles": _tiles,
    "facade": _facade,
    "brick": _brick,
    "concrete": _concrete,
    "foliage": _foliage,
    "road": _road,
    "sidewalk": _sidewalk,
    "crate": _crate,
    "vehicle": _vehicle,
}
KINDS = tuple(_KINDS)


def make_texture(kind: str, size: int, seed: int, base=(180, 180, 180)) -> np.ndarray:
    """One procedural texture of the named kind. -> uint8 [size, size, 3] RGB"""
    if kind not in _KINDS:
        raise ValueError(f"unknown texture kind {kind!r}; choose one of {', '.join(KINDS)}")
    rng = np.random.default_rng(seed)
    img = _KINDS[kind](rng, size, _jitter(rng, base))
    return np.clip(img, 0, 255).astype(np.uint8)


def theme_textures(theme: str, size: int, seed: int) -> dict[str, np.ndarray]:
    """All textures of a theme: ``wall0..``, ``floor``, ``obstacle``. -> name -> uint8 [S, S, 3]"""
    t = THEMES[theme]
    out = {}
    for i, kind in enumerate(t.walls):
        out[f"wall{i}"] = make_texture(kind, size, seed * 101 + i, t.palette[i % len(t.palette)])
    out["floor"] = make_texture(t.floor, size, seed * 101 + 50, t.palette[-1])
    out["obstacle"] = make_texture(t.obstacle, size, seed * 101 + 60, t.palette[1])
    return out
