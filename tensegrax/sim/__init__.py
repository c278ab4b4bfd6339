"""Settle backends behind one interface: ``make_settler(backend).settle(u) -> Equilibrium``."""
from __future__ import annotations

from .common import TOP_NODES, Equilibrium, validate_pressures

BACKENDS = ("mjx", "mujoco", "auto")


def resolve_backend(backend: str = "auto") -> str:
    """``auto``: MJX when JAX has an accelerator, C MuJoCo (CPU threads) otherwise."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if backend == "auto":
        import jax

        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return backend


def make_settler(backend: str = "auto", nthread: int | None = None, **kw):
    """Return a settler for ``backend``. ``nthread`` applies to C MuJoCo only; other keywords go to the backend."""
    backend = resolve_backend(backend)
    if backend == "mjx":
        from .mjx import MjxSettler

        return MjxSettler(**kw)
    from .mujoco_c import MujocoSettler

    return MujocoSettler(nthread=nthread, **kw)


__all__ = ["Equilibrium", "TOP_NODES", "make_settler", "resolve_backend", "validate_pressures", "BACKENDS"]
