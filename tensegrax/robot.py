"""Robot interface: control bounds and ``measure(u) -> y``; the simulator robot.

Cylinder (control channel) order: layer by layer from the bottom, 8 a layer; within layer k the
pairs ``8k + 2i`` / ``8k + 2i + 1`` are the two cylinders leaving bottom node ``B_k[i]``
(see :mod:`tensegrax.geometry`).
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from . import geometry as geo
from .sim.common import Equilibrium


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


@dataclasses.dataclass(frozen=True)
class Measurement:
    """y: [N, 3] m (NaN where not settled); settled: [N] bool; info: backend details."""

    y: np.ndarray
    settled: np.ndarray
    info: dict


class Robot(Protocol):
    """What the learning pipeline needs of a robot, simulated or real."""

    bounds: tuple[np.ndarray, np.ndarray]

    def measure(self, u: np.ndarray) -> Measurement: ...


class SimRobot:
    """The simulated tower behind the :class:`Robot` interface.

    Args:
      backend: "mujoco" (C MuJoCo, CPU threads), "mjx" (JAX, sharded over devices) or "auto".
    """

    def __init__(self, backend: str = "mujoco", **kw):
        from .sim import make_settler

        self.settler = make_settler(backend, **kw)
        self.bounds = paper_bounds()

    @property
    def traceable(self):
        """``f(u) -> (y, settled)`` traceable by JAX (MJX backend), else None (measure on the host)."""
        fn = getattr(self.settler, "measure_fn", None)
        return fn() if fn is not None else None

    def settle(self, u: np.ndarray, clip: bool = False) -> Equilibrium:
        return self.settler.settle(u, clip=clip)

    def measure(self, u: np.ndarray) -> Measurement:
        eq = self.settle(u)
        y = np.where(eq.converged[:, None], eq.tip, np.nan)
        return Measurement(y=y, settled=np.asarray(eq.converged), info={"equilibrium": eq})
