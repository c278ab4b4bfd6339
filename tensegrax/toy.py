"""Small redundant systems with known null spaces, to develop and test the VAE and the acquisition
independently of the tower.

* A planar 3-link arm: u [B, 3] joint angles (rad) in [-pi/2, pi/2]; y [B, 2] end point (m) for links
  of 1.0, 0.8, 0.6 m; a one-dimensional, curved null space.
* A linear robot (:func:`linear_robot`): a chosen number of null directions at full spread, the
  others shrunk, to probe how the null space's shape decides which z units the VAE uses.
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


def linear_robot(rng: np.random.Generator, n: int, bounds, n_y: int = 3, strong: int = 8, weak: float = 0.2):
    """Samples of a linear robot with a structured null space: (u [n, n_u] inside ``bounds``, y [n, n_y]).

    Control coordinates are uniform in a random orthonormal basis [n_y task | n_u - n_y null
    directions]; the first ``strong`` null directions keep the full spread, the others are scaled by
    ``weak`` (1: an isotropic null space, like uniform random pressures). y = (0, .., 1.2) + 0.1 x the
    task coordinates [m]. One global scale fits the samples into the box without changing the shape.
    """
    lo, hi = (np.asarray(b, float) for b in bounds)
    n_u = lo.size
    if not (0 < n_y < n_u and 0 <= strong <= n_u - n_y and 0 < weak <= 1 and n >= 1):
        raise ValueError(f"need 0 < n_y < n_u, 0 <= strong <= n_u - n_y, 0 < weak <= 1, n >= 1; got "
                         f"n_u={n_u}, n_y={n_y}, strong={strong}, weak={weak}, n={n}")
    q, _ = np.linalg.qr(rng.normal(size=(n_u, n_u)))
    c = rng.uniform(-1.0, 1.0, (n, n_u))
    c[:, n_y + strong:] *= weak
    c /= np.abs(c @ q.T).max()
    u = 0.5 * (lo + hi) + 0.5 * (hi - lo) * (c @ q.T)
    y = 0.1 * c[:, :n_y]
    y[:, -1] += 1.2
    return u, y
