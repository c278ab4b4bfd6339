"""Warm starts: the equilibria a settler has found, kept so that a new settle starts from the pose of the
nearest one (in pressure space) instead of the straight reference pose.

The strongly bent postures active learning asks for (tips 0.66-0.78 m from the axis) take the C-MuJoCo Newton
settle 39-42 iterations from the reference pose and 12 from the equilibrium of a neighbouring pressure
vector (``scripts/bench_warm.py``); near the axis the reference pose is as good a start and its first Jacobian is free, so
:class:`~tensegrax.robot.SimRobot` warm-starts only where the neighbour's tip is off the axis
(``WARM_RADIUS``) and the neighbour is near (``WARM_DISTANCE``). Static equilibrium does not
depend on the path to it, so the settle finds the same equilibrium from either start wherever it is unique
(measured: tips within 2.5e-5 mm on 200 inputs, half of them active learning's, BENCHMARKS.md "Warm starts");
:class:`~tensegrax.robot.SimRobot` settles again from the reference pose any sample a warm start left
unconverged (or the MJX settle has raced the two starts, :mod:`tensegrax.sim.mjx_passes`), so the warm start
never loses a point the cold start settles.

With ``learn`` the store also fits learned starts on what it keeps (:mod:`tensegrax.sim.starts`: a quadratic map
from the pressures to the pose, fitted once :data:`LEARN_AFTER` equilibria are kept and again whenever as many
have been added since the last fit, on the newest :data:`LEARN_ROWS`); a row the nearest-neighbour rule does not
warm-start then starts at its predicted pose instead of the reference pose. Random inputs, which have no near
neighbour in the 40-channel box, take the MJX settle ~11.5 chord iterations from there against ~19, C MuJoCo's
10 against 16 (BENCHMARKS.md, "Learned starts").
"""
from __future__ import annotations

import numpy as np

from ..checks import check_int

#: a neighbour whose tip lies farther than this from the axis [m] is a better start than the reference pose
#: (``scripts/bench_warm.py``, 200 inputs: tips within 0.19 m took 12.9-13.8 iterations cold and 13.4-14.3
#: warm, 0.30-0.38 m 21.1 and 18.0, 0.38-0.65 m 27.9 and 15.7, 0.66-0.78 m 39-42 and 12)
WARM_RADIUS = 0.4
#: ... and nearer than this in the sampling box's unit cube (whose diagonal is 6.3 for 40 channels): bends
#: started from neighbours at a median 2.0 still took 23.7 iterations against 33.5 cold
WARM_DISTANCE = 2.5

#: rows of the distance matrix computed at once (B x capacity float32 blocks of at most ~256 MB)
_BLOCK = 1024
#: learned starts are fitted once this many equilibria are kept (fitted on 1,024 random equilibria the quadratic map
#: lies a median 11 mm from the answers and saves no iterations; on 704, ~10 of 64 unraced MJX settles from it failed)
LEARN_AFTER = 4096
#: ... on at most the newest this many, a bound on the host's work (a fit of 16,384 rows is ~25 GFLOP; the held-out
#: error is measured only up to 3,577 rows, where it still falls: 11.4 mm at 1,024, 5.6 at 2,045, 4.8 at 3,577)
LEARN_ROWS = 16384


class WarmStarts:
    """A bounded store of (pressure, pose, tip) triples with nearest-neighbour lookup.

    Args:
      lo, hi: the pressure box [n] (the robot's: the paper's sampling box); distances are taken in its unit
        cube.
      nq: the pose length (``MjModel.nq``).
      capacity: rows kept; once full, the oldest are overwritten (the newest equilibria are the ones nearest
        to what is asked next: active learning's rounds move outward together).
      learn: (ball_q [nb, 4], qpos_ref [nq]), the model's quaternion addresses and reference pose, to fit
        learned starts on the kept equilibria (:mod:`tensegrax.sim.starts`); None (default): none.
    """

    def __init__(self, lo, hi, nq: int, capacity: int = 65536, learn=None):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if lo.shape != hi.shape or lo.ndim != 1 or not np.all(hi > lo):
            raise ValueError(f"lo and hi must be 1-D of one shape with hi > lo; got {lo.shape}, {hi.shape}")
        check_int("capacity", capacity)
        self.lo, self.scale = lo, 1.0 / (hi - lo)
        self.x = np.zeros((int(capacity), lo.shape[0]), np.float32)  # pressures in the unit cube
        self.sq = np.zeros(int(capacity), np.float32)  # their squared norms
        self.q = np.zeros((int(capacity), int(nq)))
        self.tip = np.zeros((int(capacity), 3))
        self.size, self._head = 0, 0
        self.learn, self.model, self._added, self._fitted_at = learn, None, 0, 0

    def __len__(self) -> int:
        return self.size

    def _unit(self, u) -> np.ndarray:
        u = np.asarray(u, float)
        if u.ndim != 2 or u.shape[1] != len(self.lo):
            raise ValueError(f"pressures must be [k, {len(self.lo)}]; got {u.shape}")
        return ((u - self.lo) * self.scale).astype(np.float32)

    def add(self, u, q, tip) -> None:
        """Keep the equilibria q [k, nq] (tips [k, 3]) of pressures u [k, n]; the newest ``capacity`` stay."""
        x, q, tip = self._unit(u), np.asarray(q, float), np.asarray(tip, float)
        if q.shape != (len(x), self.q.shape[1]) or tip.shape != (len(x), 3):
            raise ValueError(f"u, q and tip must be [k, {self.x.shape[1]}], [k, {self.q.shape[1]}] and [k, 3]; "
                             f"got {x.shape}, {q.shape}, {tip.shape}")
        cap = len(self.x)
        x, q, tip = x[-cap:], q[-cap:], tip[-cap:]
        idx = (self._head + np.arange(len(x))) % cap
        self.x[idx], self.sq[idx], self.q[idx], self.tip[idx] = x, np.einsum("ij,ij->i", x, x), q, tip
        self._head = int((self._head + len(x)) % cap)
        self.size = min(cap, self.size + len(x))
        self._added += len(x)

    def learned(self):
        """The learned starts' :class:`~tensegrax.sim.starts.StartModel`, fitted (again) here where it is due:
        at :data:`LEARN_AFTER` kept equilibria, then whenever as many have been added since the last fit as
        that fit saw (on the newest :data:`LEARN_ROWS`); None without ``learn`` or before the first fit."""
        if self.learn is None or self.size < LEARN_AFTER:
            return self.model
        if self.model is None or self._added - self._fitted_at >= min(self._fitted_at, LEARN_ROWS):
            from .starts import fit_start_model

            n = min(self.size, LEARN_ROWS)
            rows = (self._head - n + np.arange(n)) % len(self.x)  # the newest n
            u = self.lo + self.x[rows].astype(float) / self.scale
            self.model = fit_start_model(u, self.q[rows], self.learn[0], self.learn[1],
                                         bounds=(self.lo, self.lo + 1.0 / self.scale))
            self._fitted_at = self._added
        return self.model

    def nearest(self, u) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """For each row of u [B, n]: the nearest kept pose [B, nq], its tip [B, 3] and its distance in the unit
        cube [B]; None while nothing is kept."""
        if self.size == 0:
            return None
        x = self._unit(u)
        X, sq = self.x[: self.size], self.sq[: self.size]
        idx = np.empty(len(x), np.int64)
        for s in range(0, len(x), _BLOCK):
            b = x[s:s + _BLOCK]
            idx[s:s + _BLOCK] = np.argmin(sq[None, :] - 2.0 * (b @ X.T), axis=1)  # |b|^2 does not change argmin
        dist = np.linalg.norm(x - X[idx], axis=1)
        return self.q[idx].copy(), self.tip[idx].copy(), dist

    def starts(self, u, qpos_ref) -> tuple[np.ndarray, np.ndarray]:
        """Starts [B, nq] for pressures u [B, n] and which of them are warm (not ``qpos_ref``) [B]: the nearest
        kept pose where that neighbour is nearer than ``WARM_DISTANCE`` and its tip farther than
        ``WARM_RADIUS`` from the axis (:func:`use_warm`); elsewhere the learned start where one is fitted
        (:meth:`learned`), else ``qpos_ref``."""
        u = np.asarray(u, float)
        q0 = np.broadcast_to(np.asarray(qpos_ref, float), (len(u), self.q.shape[1])).copy()
        near = self.nearest(u)
        if near is None:
            return q0, np.zeros(len(u), bool)
        warm = use_warm(near[1], near[2])
        q0[warm] = near[0][warm]
        model = self.learned()
        if model is not None and not warm.all():  # the others from their predicted poses
            from .starts import predict_starts

            q0[~warm] = np.asarray(predict_starts(model, u), float)[~warm]  # every row: one program a batch shape
            warm = np.ones(len(u), bool)
        return q0, warm


def use_warm(tip_nn, dist) -> np.ndarray:
    """[B]: whether a neighbour with tip ``tip_nn`` [B, 3] at unit-cube distance ``dist`` [B] is the better
    start (the measured rule of ``WARM_RADIUS`` and ``WARM_DISTANCE``)."""
    tip_nn = np.asarray(tip_nn, float)
    return (np.linalg.norm(tip_nn[:, :2], axis=1) > WARM_RADIUS) & (np.asarray(dist) < WARM_DISTANCE)
