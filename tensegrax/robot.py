"""Robot interface: control bounds and ``measure(u) -> y``; the simulator robot.

Cylinder (control channel) order: layer by layer from the bottom, 8 a layer; within layer k the
pairs ``8k + 2i`` / ``8k + 2i + 1`` are the two cylinders leaving bottom node ``B_k[i]``
(see :mod:`tensegrax.geometry`).
"""
from __future__ import annotations

import numpy as np

from . import geometry as geo
from .protocols import Measurement, Robot, TraceableRobot
from .sim.common import Equilibrium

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
    """The simulated tower behind the :class:`~tensegrax.protocols.Robot` interface; with the MJX backend a
    :class:`~tensegrax.protocols.TraceableRobot` too (``measure_fn``, ``replicate``: the settler's).

    Args:
      backend: "mujoco" (C MuJoCo, CPU threads), "mjx" (JAX, sharded over devices) or "auto".
    """

    def __init__(self, backend: str = "mujoco", **kw):
        from .sim import make_settler

        self.settler = make_settler(backend, **kw)
        self.bounds = paper_bounds()
        if hasattr(self.settler, "measure_fn"):  # MJX: traceable, so active learning compiles the round whole
            self.measure_fn, self.replicate = self.settler.measure_fn, self.settler.replicate

    def settle(self, u: np.ndarray, clip: bool = False) -> Equilibrium:
        return self.settler.settle(u, clip=clip)

    def measure(self, u: np.ndarray) -> Measurement:
        eq = self.settle(u)
        y = np.where(eq.converged[:, None], eq.tip, np.nan)
        return Measurement(y=y, settled=np.asarray(eq.converged), info={"equilibrium": eq})
