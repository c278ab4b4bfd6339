"""What the learning pipeline asks of a robot, simulated or real: the ground floor every stage imports from.

* :class:`Robot`: control bounds and ``measure(u) -> Measurement``, measured on the host (C MuJoCo, the
  hardware adapter, the DDS emulator).
* :class:`TraceableRobot`: a robot whose measurement JAX can trace (the MJX simulator), so active learning
  compiles the whole round, settle included, into one program (:func:`tensegrax.active.make_al_step`).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Protocol, runtime_checkable

import numpy as np


@dataclasses.dataclass(frozen=True)
class Measurement:
    """y: [N, 3] m (NaN where not settled); settled: [N] bool; info: backend details."""

    y: np.ndarray
    settled: np.ndarray
    info: dict


@runtime_checkable
class Robot(Protocol):
    """A robot measured on the host."""

    bounds: tuple[np.ndarray, np.ndarray]

    def measure(self, u: np.ndarray) -> Measurement: ...


@runtime_checkable
class TraceableRobot(Robot, Protocol):
    """A robot whose settle JAX can trace.

    ``measure_fn()`` returns the pure ``f(u [S, 40] MPa) -> (tip [S, 3] m, converged [S])`` (S a multiple of
    the devices it is sharded over); ``replicate(tree)`` places a pytree on those devices as the compiled round
    returns it, so the round's next call compiles nothing new.
    """

    def measure_fn(self) -> Callable: ...

    def replicate(self, tree): ...
