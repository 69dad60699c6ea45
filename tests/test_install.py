"""constraints.txt (the pinned versions ./dev installs) covers every dependency pyproject names."""

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    """The normalised project name of a requirement string (PEP 503)."""
    name = re.match(r"[A-Za-z0-9._-]+", requirement.strip()).group(0)
    return re.sub(r"[-_.]+", "-", name).lower()


def _pins() -> dict[str, str]:
    pins: dict[str, str] = {}
    for n, line in enumerate((REPO / "constraints.txt").read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        assert re.fullmatch(r"[A-Za-z0-9._-]+==[A-Za-z0-9.+!-]+", line), (
            f"constraints.txt line {n} is not name==version: {line!r}"
        )
        name, version = line.split("==")
        assert _name(name) not in pins, f"constraints.txt pins {name} twice (line {n})"
        pins[_name(name)] = version
    return pins


def test_every_dependency_is_pinned():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        wanted += extra
    pins = _pins()
    missing = sorted({_name(r) for r in wanted} - set(pins))
    assert not missing, f"pyproject.toml names {missing} but constraints.txt pins no version"
    # a pin outside pyproject's bounds would make every ./dev install fall back to unpinned
    outside = [
        f"{r} (pinned {pins[_name(r)]})"
        for r in wanted
        if not Requirement(r).specifier.contains(pins[_name(r)], prereleases=True)
    ]
    assert not outside, f"constraints.txt pins versions pyproject.toml excludes: {outside}"
    assert "orion-jax" not in pins  # the package itself is installed from the checkout
    assert "jaxlib" in pins  # pulled in by jax, and the one that decides the numerics
