"""Quaternion layout helpers: our schemas use `w, x, y, z`, scipy uses `x, y, z, w`."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def to_rotation(wxyz: np.ndarray) -> Rotation:
    """Quaternion(s) `w, x, y, z`, shape (4,) or (N, 4) -> scipy Rotation (vectorised)."""
    q = np.asarray(wxyz, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def from_rotation(rot: Rotation) -> np.ndarray:
    """scipy Rotation -> quaternion(s) `w, x, y, z` with w >= 0."""
    q = rot.as_quat()[..., [3, 0, 1, 2]]
    return np.where(q[..., :1] < 0, -q, q)
