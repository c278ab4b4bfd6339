"""Settle backends behind one interface: ``make_settler(backend).settle(u) -> Equilibrium``."""
from __future__ import annotations

from .common import TOP_NODES, Equilibrium, validate_pressures

BACKENDS = ("mujoco", "auto")


def make_settler(backend: str = "auto", **kw):
    """Return a settler. ``auto``: C MuJoCo (the MJX backend is added by the MJX settle work)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    from .mujoco_c import MujocoSettler

    return MujocoSettler(**kw)


__all__ = ["Equilibrium", "TOP_NODES", "make_settler", "validate_pressures", "BACKENDS"]
