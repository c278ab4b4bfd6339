"""Warm starts: the equilibria a settler has found, kept so that a new settle starts from the pose of the
nearest one (in pressure space) instead of the straight reference pose.

The strongly bent postures active learning asks for take the C-MuJoCo Newton settle ~33 iterations from the
reference pose and ~14 from the equilibrium of a neighbouring pressure vector. Static equilibrium does not
depend on the path to it, so the settle finds the same equilibrium from either start wherever it is unique
(measured: tips identical to 1e-4 mm on 200 active-learning inputs, BENCHMARKS.md "Warm starts");
:class:`~tensegrax.robot.SimRobot` settles again from the reference pose any sample a warm start left
unconverged, so the warm start never loses a point the cold start settles.
"""
from __future__ import annotations

import numpy as np

#: rows of the distance matrix computed at once (B x capacity float32 blocks of at most ~256 MB)
_BLOCK = 1024


class WarmStarts:
    """A bounded store of (pressure, pose) pairs with nearest-neighbour lookup.

    Args:
      lo, hi: the pressure box [n]; distances are taken in the box's unit cube.
      nq: the pose length (``MjModel.nq``).
      capacity: rows kept; once full, the oldest are overwritten (the newest equilibria are the ones nearest
        to what is asked next: active learning's rounds move outward together).
    """

    def __init__(self, lo, hi, nq: int, capacity: int = 65536):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if lo.shape != hi.shape or lo.ndim != 1 or not np.all(hi > lo):
            raise ValueError(f"lo and hi must be 1-D of one shape with hi > lo; got {lo.shape}, {hi.shape}")
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"capacity must be a positive integer; got {capacity!r}")
        self.lo, self.scale = lo, 1.0 / (hi - lo)
        self.x = np.zeros((int(capacity), lo.shape[0]), np.float32)  # pressures in the unit cube
        self.sq = np.zeros(int(capacity), np.float32)  # their squared norms
        self.q = np.zeros((int(capacity), int(nq)))
        self.size, self._head = 0, 0

    def __len__(self) -> int:
        return self.size

    def _unit(self, u) -> np.ndarray:
        return ((np.asarray(u, float) - self.lo) * self.scale).astype(np.float32)

    def add(self, u, q) -> None:
        """Keep the equilibria q [k, nq] of pressures u [k, n] (the newest ``capacity`` are kept)."""
        x, q = self._unit(u), np.asarray(q, float)
        if x.ndim != 2 or q.shape != (len(x), self.q.shape[1]):
            raise ValueError(f"u and q must be [k, {self.x.shape[1]}] and [k, {self.q.shape[1]}]; "
                             f"got {x.shape}, {q.shape}")
        cap = len(self.x)
        x, q = x[-cap:], q[-cap:]
        idx = (self._head + np.arange(len(x))) % cap
        self.x[idx], self.sq[idx], self.q[idx] = x, np.einsum("ij,ij->i", x, x), q
        self._head = int((self._head + len(x)) % cap)
        self.size = min(cap, self.size + len(x))

    def nearest(self, u) -> tuple[np.ndarray, np.ndarray] | None:
        """The kept poses nearest to each row of u [B, n] and their distances in the unit cube [B];
        None while nothing is kept."""
        if self.size == 0:
            return None
        x = self._unit(u)
        X, sq = self.x[: self.size], self.sq[: self.size]
        idx = np.empty(len(x), np.int64)
        for s in range(0, len(x), _BLOCK):
            b = x[s:s + _BLOCK]
            idx[s:s + _BLOCK] = np.argmin(sq[None, :] - 2.0 * (b @ X.T), axis=1)  # |b|^2 does not change argmin
        dist = np.linalg.norm(x - X[idx], axis=1)
        return self.q[idx].copy(), dist
