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


# MJX on an accelerator: calls padded to 256 or 8,192 and split above, so a run compiles two shapes
# (each compiles in ~35 s on the H100); the GPU is latency-bound below a few thousand samples.
ACCELERATOR_BATCHES = {"batch_sizes": (256, 8192)}


def make_settler(backend: str = "auto", nthread: int | None = None, **kw):
    """Return a settler for ``backend``. ``nthread`` applies to C MuJoCo only; other keywords go to the
    backend (MJX on an accelerator defaults to :data:`ACCELERATOR_BATCHES`)."""
    backend = resolve_backend(backend)
    if backend == "mjx":
        import jax

        from .mjx import MjxSettler

        if jax.default_backend() != "cpu":
            kw = {**ACCELERATOR_BATCHES, **kw}
        return MjxSettler(**kw)
    from .mujoco_c import MujocoSettler

    return MujocoSettler(nthread=nthread, **kw)


__all__ = ["Equilibrium", "TOP_NODES", "make_settler", "resolve_backend", "validate_pressures", "BACKENDS"]
