"""One trajectory folder's files, read and checked: the poses of ``traj_data.pkl`` and the
JPEG frames (their start and end markers, or a full decode). :mod:`orion_jax.data.gnm`
validates whole folders with them; the loader threads decode frames with
:func:`decode_jpeg`."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from orion_jax.data.errors import DatasetError
from orion_jax.jpeg import TAIL, ends_with_eoi, jpeg_problem


def read_poses(folder: Path) -> np.ndarray:
    """poses [T, 3] of one trajectory, checked for shape and finiteness."""
    path = folder / "traj_data.pkl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing traj_data.pkl")
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
        pos = np.asarray(data["position"], np.float64)
        yaw = np.asarray(data["yaw"], np.float64)
    except Exception as err:  # any unreadable pickle is one error naming the file
        raise DatasetError(f"{path}: cannot read position/yaw ({err})") from err
    if yaw.ndim not in (1, 2) or (yaw.ndim == 2 and yaw.shape[1] != 1):
        raise DatasetError(f"{path}: yaw must be [T] or [T, 1], not of shape {yaw.shape}")
    yaw = yaw.reshape(-1)
    if pos.ndim != 2 or pos.shape[1] < 2:  # columns past (x, y), e.g. a height, are not read
        raise DatasetError(f"{path}: position must be [T, 2] (x, y), not of shape {pos.shape}")
    if len(yaw) != len(pos):
        raise DatasetError(f"{path}: position has {len(pos)} rows but yaw {len(yaw)} values")
    poses = np.concatenate([pos[:, :2], yaw[:, None]], axis=1)
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=1))
    if bad.size:
        raise DatasetError(f"{path}: NaN/inf pose at frames {bad[:5].tolist()}")
    return poses


def check_jpeg(path: Path) -> None:
    """Raise DatasetError unless the file starts with a JPEG SOI and ends with an EOI marker."""
    if problem := jpeg_problem(path):
        raise DatasetError(f"{path}: {problem}")


def decode_jpeg(path: str | Path) -> np.ndarray:
    """One JPEG decoded by opencv (BGR uint8 [H, W, 3]), as the loader threads decode it;
    DatasetError naming the file when it is unreadable, truncated (no end marker: libjpeg
    would pad it grey with only a warning), or has its markers but does not decode."""
    import cv2

    try:
        data = np.fromfile(path, np.uint8)
    except OSError as err:
        raise DatasetError(f"{path}: unreadable JPEG ({err})") from err
    if not ends_with_eoi(data[-TAIL:].tobytes()):
        raise DatasetError(f"{path}: unreadable or truncated JPEG")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: JPEG markers intact but the image does not decode")
    return image


def check_images_decode(folder: Path, num_frames: int, threads: int) -> None:
    """:func:`decode_jpeg` on every frame of a trajectory, ``threads`` at a time; the error
    names the first frame (in frame order) that fails."""
    from concurrent.futures import ThreadPoolExecutor

    def failure(t: int) -> DatasetError | None:
        try:
            decode_jpeg(folder / f"{t}.jpg")
        except DatasetError as err:
            return err
        return None

    with ThreadPoolExecutor(max(1, threads)) as pool:
        for err in pool.map(failure, range(num_frames)):
            if err is not None:
                raise err
