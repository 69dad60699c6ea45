"""The installed versions of the packages a result depends on, recorded next to it.

The dependencies are not pinned, so two installs of one commit can differ (session 19's
fresh install resolved mujoco 4.1.0, and one digit of the main job's geometry table moved,
with no record of the earlier install's versions to compare). Checkpoints, evaluation
results, geometry reports and the main job's summary carry :func:`package_versions`, so a
number that differs can be traced to the install as well as to the code.
"""

from __future__ import annotations

import functools
import platform
from importlib import metadata

# distributions whose versions decide what a run computes (or renders)
PACKAGES = (
    "orion-jax",
    "jax",
    "jaxlib",
    "flax",
    "numpy",
    "mujoco",
    "mujoco-mjx",
    "opencv-python-headless",
)


@functools.cache
def package_versions() -> dict[str, str]:
    """``{distribution: version}`` for :data:`PACKAGES` ("not installed" where one is
    missing) and the Python version."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = platform.python_version()
    return out
