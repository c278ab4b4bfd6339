"""Robot interface: control bounds and ``measure(u) -> y``; the simulator robot.

Cylinder (control channel) order: layer by layer from the bottom, 8 a layer; within layer k the
pairs ``8k + 2i`` / ``8k + 2i + 1`` are the two cylinders leaving bottom node ``B_k[i]``
(see :mod:`tensegrax.geometry`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry as geo
from .protocols import Measurement, Robot, TraceableRobot
from .sim.common import Equilibrium, takes_starts, validate_pressures
from .sim.warm import WarmStarts

__all__ = ["Measurement", "Robot", "TraceableRobot", "SimRobot", "paper_bounds", "sample_uniform"]


def paper_bounds(p: geo.TowerParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's sampling box [40] MPa: [0.3,0.6], [0.2,0.6], [0.1,0.6] x 3 by layer."""
    p = p or geo.TowerParams()
    lo = np.repeat([r[0] for r in p.layer_ranges], 8).astype(float)
    hi = np.repeat([r[1] for r in p.layer_ranges], 8).astype(float)
    return lo, hi


def sample_uniform(rng: np.random.Generator, n: int, bounds=None) -> np.ndarray:
    """n pressure vectors [n, 40] MPa, uniform in the box ``bounds`` (default: paper ranges)."""
    if n <= 0:
        raise ValueError(f"number of samples must be positive, got {n}")
    lo, hi = bounds if bounds is not None else paper_bounds()
    return rng.uniform(lo, hi, size=(n, lo.shape[0]))


class SimRobot:
    """The simulated tower behind the :class:`~tensegrax.protocols.Robot` interface; with the MJX backend and
    no warm starts a :class:`~tensegrax.protocols.TraceableRobot` too (``measure_fn``, ``replicate``: the
    settler's; the warm starts' store lives on the host, so a warm-starting robot runs host rounds).

    Args:
      backend: "mujoco" (C MuJoCo, CPU threads), "mjx" (JAX, sharded over devices) or "auto".
      warm_start: keep the equilibria this robot has settled and start a new settle from the nearest one's
        pose where that one is near and its tip off the axis (:mod:`tensegrax.sim.warm`); a sample the warm start
        leaves unconverged is settled again from the reference pose (MJX races the two starts in one settle
        instead, ``MjxOptions.race_starts``). None (default): on for C MuJoCo; off for MJX,
        whose settle takes starts too but compiles a program of its own for them (``True`` turns it on).
        The equilibria are the same within the settle's tolerance, not the same bits, so a run's numbers
        depend slightly on what this robot settled before (a resumed run starts with none kept).
      warm_capacity: equilibria kept (the newest; 65,536 poses are ~70 MB).
      learned_starts: also fit learned starts on the kept equilibria (``WarmStarts(learn=...)``,
        :mod:`tensegrax.sim.starts`) and start every row the nearest-neighbour rule does not warm-start at
        its predicted pose; needs warm starts (not ``warm_start=False``) and turns them on. Default False.
    """

    #: no warm starts unless ``__init__`` sets them up (subclasses that bring their own settler)
    warm: WarmStarts | None = None

    def __init__(self, backend: str = "mujoco", warm_start: bool | None = None, warm_capacity: int = 65536,
                 learned_starts: bool = False, **kw):
        from .sim import make_settler

        if learned_starts and warm_start is False:
            raise ValueError("learned_starts are fitted on the warm starts' store: leave warm_start on or None")
        self.settler = make_settler(backend, **kw)
        self.bounds = paper_bounds()
        warm_start = True if learned_starts else warm_start
        if warm_start and not takes_starts(self.settler):
            raise ValueError(f"warm_start needs a settler that takes starts; {backend!r} does not")
        if warm_start or (warm_start is None and getattr(self.settler, "warm_starts", False)):
            from .sim.starts import ball_addresses

            learn = (ball_addresses(self.settler.model), self.settler.qpos_ref) if learned_starts else None
            self.warm = WarmStarts(*self.bounds, self.settler.model.nq, warm_capacity, learn=learn)
        elif hasattr(self.settler, "measure_fn"):  # MJX: traceable, so active learning compiles the round whole
            self.measure_fn, self.replicate = self.settler.measure_fn, self.settler.replicate

    def precompile(self, n: int) -> None:
        """Compile the settle a :meth:`measure` of n points runs, where the backend compiles one (MJX; C MuJoCo
        compiles nothing), without settling anything."""
        if hasattr(self.settler, "precompile"):
            self.settler.precompile(n, starts=self.warm is not None)

    def settle(self, u: np.ndarray, clip: bool = False) -> Equilibrium:
        if self.warm is None:
            return self.settler.settle(u, clip=clip)
        s = self.settler
        u = validate_pressures(u, s.ctrl_lo, s.ctrl_hi, clip=clip)
        q0, warm = self.warm.starts(u, s.qpos_ref)
        eq, q = s.settle(u, qpos0=q0, return_qpos=True)
        again = warm & ~eq.converged
        if again.any() and not _races(s, len(u)):  # from the reference pose, as without warm starts
            tried = eq.iterations[again]
            eq2, q2 = self._again(u, again, q, eq.converged)
            eq = _replace_rows(eq, eq2, again)
            eq.iterations[again] += tried  # both attempts count
            q[again] = q2
        self.warm.add(u[eq.converged], q[eq.converged], eq.tip[eq.converged])
        return eq

    def _again(self, u: np.ndarray, again: np.ndarray, q: np.ndarray, converged: np.ndarray):
        """(Equilibrium, qpos) of the rows ``again`` of u [B, 40], settled from the reference pose. A settler that
        compiles a program per batch shape (MJX: ``padded_size``) settles the call's whole batch again, in the
        shape and program it has just run: from the reference pose for those rows, from the equilibria found
        for the converged ones (nothing to iterate, only the stability check), and mid-range pressures from the
        reference pose for the others (as its padding). A retry of a few rows then compiles nothing new."""
        s = self.settler
        if not hasattr(s, "padded_size"):
            return s.settle(u[again], return_qpos=True)
        other = ~again & ~converged
        u2 = np.where(other[:, None], s.u_mid, u)
        q0 = np.where((again | other)[:, None], s.qpos_ref, q)
        eq, q2 = s.settle(u2, return_qpos=True, qpos0=q0)
        rows = {f.name: np.asarray(getattr(eq, f.name))[again] for f in dataclasses.fields(eq)}
        return type(eq)(**rows), q2[again]

    def measure(self, u: np.ndarray) -> Measurement:
        eq = self.settle(u)
        y = np.where(eq.converged[:, None], eq.tip, np.nan)
        return Measurement(y=y, settled=np.asarray(eq.converged), info={"equilibrium": eq})


def _races(settler, n: int) -> bool:
    """Whether the settler's settle of n inputs from starts has already raced each start against the reference
    pose (MJX's ``race_starts``, :mod:`tensegrax.sim.mjx_passes`), so a start it left unconverged needs no second settle."""
    return bool(getattr(settler, "races", lambda n: False)(n))


def _replace_rows(eq: Equilibrium, other: Equilibrium, rows: np.ndarray) -> Equilibrium:
    """eq with its ``rows`` (a boolean mask) taken from ``other`` (one row a True of the mask)."""
    out = {}
    for f in dataclasses.fields(eq):
        a = np.array(getattr(eq, f.name), copy=True)
        a[rows] = getattr(other, f.name)
        out[f.name] = a
    return type(eq)(**out)
