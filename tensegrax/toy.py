"""A planar 3-link arm: a small redundant system with a known one-dimensional null space.

u: [B, 3] joint angles (rad) in [-pi/2, pi/2]; y: [B, 2] end point (m) for links of 1.0, 0.8, 0.6 m.
Used to develop and test the VAE and the acquisition independently of the tower.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

LINKS = (1.0, 0.8, 0.6)
BOUNDS = (np.full(3, -np.pi / 2), np.full(3, np.pi / 2))


def fk(u):
    """End point [B, 2] m of joint angles u [B, 3] rad (numpy or jax)."""
    xp = jnp if not isinstance(u, np.ndarray) else np
    a = xp.cumsum(u, axis=-1)
    L = xp.asarray(LINKS)
    return xp.stack([(L * xp.cos(a)).sum(-1), (L * xp.sin(a)).sum(-1)], axis=-1)


def sample(rng: np.random.Generator, n: int):
    """n uniform joint vectors and their end points: (u [n, 3], y [n, 2])."""
    u = rng.uniform(*BOUNDS, size=(n, 3))
    return u, fk(u)
