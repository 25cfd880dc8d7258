"""The frames a shape fit works in: a car's object frame and the shape basis's frame.

With ``box_normalise`` each car's box is scaled per axis onto the basis's reference box before the
fit (``shape_scale``); without it the factors are ones and the two frames are the same.
"""
from __future__ import annotations

import numpy as np


def shape_scale(dims_hwl: np.ndarray, reference_hwl: tuple[float, float, float]) -> np.ndarray:
    """(x, y, z) factors that take a box of ``dims_hwl`` (h, w, l) onto the reference box: the
    object frame (x along l, y along h, z along w) into the basis frame."""
    h, w, l = np.asarray(dims_hwl, float)
    rh, rw, rl = reference_hwl
    return np.array([rl / l, rh / h, rw / w])


def in_basis_frame(row: dict, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An instance row's points (object frame) and box (h, w, l) as its fit saw them."""
    s = np.asarray(row["shape_scale"], float)
    return np.asarray(points, float) * s, np.array([row["h"] * s[1], row["w"] * s[2], row["l"] * s[0]])
