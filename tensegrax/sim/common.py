"""What every settle backend returns, and the input checks they share."""
from __future__ import annotations

import numpy as np
from flax import struct

from .. import geometry as geo

#: Node sites of the top ring; the task-space point y is their centroid (see README).
TOP_NODES = tuple(range(36, 40))


def tip_of(nodes):
    """Task-space point y [..., 3] m: centroid of the top-ring nodes of nodes [..., 40, 3] (numpy or jax)."""
    return nodes[..., list(TOP_NODES), :].mean(axis=-2)


@struct.dataclass
class Equilibrium:
    """Static equilibria of a batch. Shapes for batch B.

    tip: [B, 3] m, centroid of the top ring nodes (task space y).
    nodes: [B, 40, 3] m.
    cylinder_length: [B, 40] m.
    converged: [B] bool; the residual is below tolerance and the equilibrium is stable.
    residual: [B] max |generalised force| at the returned state, N or N m.
    iterations: [B] solver iterations (Newton steps or integration steps, by backend).
    """

    tip: np.ndarray
    nodes: np.ndarray
    cylinder_length: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray


def actuator_bounds(p: geo.TowerParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel actuator (valve) range [40] MPa, in cylinder order."""
    p = p or geo.TowerParams()
    lo, hi = p.actuator_range
    return np.full(geo.N_CYL, lo, float), np.full(geo.N_CYL, hi, float)


#: How far outside [lo, hi] a pressure may lie and still count as the bound [MPa] (1 Pa; float32 rounding).
RANGE_TOL = 1e-6


def validate_pressures(u, lo: np.ndarray, hi: np.ndarray, clip: bool = False) -> np.ndarray:
    """Check a pressure batch; returns float64 [B, 40] (a single [40] vector becomes [1, 40]).

    Raises ValueError naming the offending rows/channels for a wrong shape, NaN/inf, or values outside
    [lo, hi]; with ``clip=True`` out-of-range values are clipped instead (NaN/inf still raise). Values
    within ``RANGE_TOL`` (1 Pa) outside a bound count as on it and are clipped onto it: a float32 bound
    (0.6 as float32 is 0.6 + 2.4e-8) is the bound, not an error.
    """
    u = np.asarray(u, dtype=float)
    if u.ndim == 1:
        u = u[None]
    if u.ndim != 2 or u.shape[1] != lo.shape[0]:
        raise ValueError(f"pressures must have shape [B, {lo.shape[0]}] (MPa); got {u.shape}")
    if u.shape[0] == 0:
        raise ValueError("pressure batch is empty")
    bad = ~np.isfinite(u)
    if bad.any():
        rows, cols = np.nonzero(bad)
        raise ValueError(f"non-finite pressures at (row, channel) {_pairs(rows, cols)}")
    out = (u < lo - RANGE_TOL) | (u > hi + RANGE_TOL)
    if out.any():
        if clip:
            return np.clip(u, lo, hi)
        rows, cols = np.nonzero(out)
        raise ValueError(
            f"pressures outside the actuator range at (row, channel) {_pairs(rows, cols)}; "
            f"range per channel is [{lo.min():g}, {hi.max():g}] MPa (pass clip=True to clip)"
        )
    return np.clip(u, lo, hi)


def _pairs(rows, cols, n: int = 8) -> str:
    pairs = [f"({r}, {c})" for r, c in zip(rows[:n], cols[:n])]
    more = f" and {len(rows) - n} more" if len(rows) > n else ""
    return ", ".join(pairs) + more
