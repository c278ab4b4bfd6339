"""Evaluation: workspace coverage of tip clouds (Fig. 4), feedforward IK (Fig. 5), null space (Figs. 6-7).

Pure functions over numpy arrays, a model and a robot. Tip clouds are y [N, 3] m in the robot base frame
(z up, the tower axis through the origin).
"""
from __future__ import annotations

import numpy as np

VOXEL = 0.03  # m; default voxel edge for coverage


def _keys(y: np.ndarray, voxel: float) -> np.ndarray:
    y = np.asarray(y, float)
    y = y[np.all(np.isfinite(y), axis=1)]
    return np.unique(np.floor(y / voxel).astype(np.int64), axis=0)


def occupied_voxels(y, voxel: float = VOXEL) -> int:
    """Number of voxels of edge ``voxel`` [m] holding at least one finite tip of y [N, 3] m."""
    return int(len(_keys(y, voxel)))


def radial(y) -> np.ndarray:
    """Distance [N] m of tips y [N, 3] m from the tower axis (the base frame's z axis)."""
    y = np.asarray(y, float)
    return np.hypot(y[:, 0], y[:, 1])


def shell_points(ref_y, frac: float = 0.75, azimuth_bins: int = 16) -> np.ndarray:
    """Mask [N] of the reference tips in the outer shell: radial distance >= ``frac`` x the largest one
    within the same azimuth sector (``azimuth_bins`` sectors), i.e. the periphery of the workspace."""
    ref_y = np.asarray(ref_y, float)
    r = radial(ref_y)
    sec = np.floor((np.arctan2(ref_y[:, 1], ref_y[:, 0]) + np.pi) / (2 * np.pi) * azimuth_bins).astype(int)
    sec = np.clip(sec, 0, azimuth_bins - 1)
    rmax = np.zeros(azimuth_bins)
    np.maximum.at(rmax, sec, r)
    return r >= frac * rmax[sec]


def coverage(y, ref_y, voxel: float = VOXEL, ref_mask=None) -> float:
    """Fraction of the reference set's voxels (of ``ref_y[ref_mask]``) that tips y [N, 3] m occupy."""
    ref = np.asarray(ref_y, float)
    if ref_mask is not None:
        ref = ref[np.asarray(ref_mask, bool)]
    rk = _keys(ref, voxel)
    if len(rk) == 0:
        raise ValueError("reference set is empty")
    yk = _keys(y, voxel)
    if len(yk) == 0:
        return 0.0
    both = np.intersect1d(rk.view([("", np.int64)] * 3), yk.view([("", np.int64)] * 3))
    return float(len(both) / len(rk))
