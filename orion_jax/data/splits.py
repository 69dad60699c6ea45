"""Which trajectories of the disk datasets train and which test (``gnm.build_index``).

Either ``DataConfig.split_file`` (a text file naming the train trajectories, as ``TRAJ`` or
``DATASET/TRAJ``; all others test) or the seeded ratio: each dataset's trajectories ranked by a
hash of (``split_seed``, ``DATASET/TRAJ``), the first ``round(split_ratio * n)`` to train.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from orion_jax.data.errors import DatasetError


def select_split(trajs: list, cfg: Any, split: str) -> list:
    """The trajectories of ``split`` ('train', 'test' or 'all') among ``trajs``, the
    (dataset id, 'DATASET/TRAJ', folder, files) tuples of ``gnm``'s scan."""
    if split == "all":
        return trajs
    if split not in ("train", "test"):
        raise DatasetError(f"unknown split {split!r}; use train, test or all")
    if cfg.split_file:
        names = [n.strip() for n in Path(cfg.split_file).read_text().splitlines() if n.strip()]
        full = {t[1] for t in trajs}
        short = {t[1].split("/", 1)[1] for t in trajs}
        unknown = [n for n in names if n not in full and n not in short]
        if unknown:
            raise DatasetError(f"{cfg.split_file}: unknown trajectories {unknown[:5]}")
        wanted = set(names)
        is_train = [t[1] in wanted or t[1].split("/", 1)[1] in wanted for t in trajs]
    else:
        # each dataset's trajectories ranked by a hash of (split seed, 'DATASET/TRAJ'), the
        # first round(ratio * n) to train: datasets of one size get different splits, and
        # adding a trajectory moves at most one other between the splits (a seeded
        # permutation of the list reshuffled every trajectory)
        is_train = [False] * len(trajs)
        for i in range(len(cfg.paths)):
            members = [j for j, t in enumerate(trajs) if t[0] == i]
            members.sort(key=lambda j: split_rank(cfg.split_seed, trajs[j][1]))
            n_train = int(round(cfg.split_ratio * len(members)))
            for j in members[:n_train]:
                is_train[j] = True
    return [t for t, tr in zip(trajs, is_train) if tr == (split == "train")]


def split_rank(seed: int, name: str) -> bytes:
    """A trajectory's place in its dataset's seeded split order (see :func:`select_split`)."""
    return hashlib.sha256(f"{seed}/{name}".encode()).digest()
