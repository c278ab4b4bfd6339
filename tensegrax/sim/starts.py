"""Learned starts: the equilibrium pose predicted from the pressures by a quadratic map fitted on settled
equilibria, so a settle begins a few millimetres from its answer instead of at the straight reference pose.

Static equilibrium does not depend on the path to it, so a settle from any start in the basin of the same
equilibrium returns it (the convergence test and the stability check are the settler's own). From the
reference pose, random inputs take the MJX settle ~19 iterations, about half of them steps capped at
``max_step`` while the struts swing to a pose a median 155 mm (slides) and 15.6 deg (ball joints) away. A
least-squares fit of qpos on the pressures' monomials up to degree two (861 features for 40 channels,
ridge-regularised), made on 3,577 settled random equilibria with strut contact, predicts held-out ones
within a median 4.8 mm and 0.63 deg, and the MJX settle from there needs ~11.5 chord / ~8.5 Newton
iterations (BENCHMARKS.md, "Learned starts"). Quaternions are fitted as components (each aligned in sign
with the reference pose's) and normalised after the prediction.

Nearest-neighbour warm starts (:mod:`tensegrax.sim.warm`) need a stored equilibrium near the query; in the
40-dimensional pressure box random inputs have none (median unit-cube distance 2.0), while the quadratic
map interpolates between all of them. :func:`predict_starts` is pure and jit-compiled; the model is a
``flax.struct`` dataclass of arrays.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

#: fewest equilibria a fit takes, a floor against mistakes (the quadratic map has 861 coefficients a coordinate
#: for 40 channels; the ridge keeps a smaller fit solvable, but fitted on 1,024 random equilibria it lies a median
#: 11 mm from held-out ones and saves no iterations, on 3,577 4.8 mm and a third of them)
MIN_ROWS = 256
#: ridge weight a row: (F^T F + RIDGE * N * I) W = F^T Y in unit-cube features (held-out errors were flat
#: from 1e-6 to 1e-3 on 3,584 random equilibria, 1.8x worse at 1e-2)
RIDGE = 1e-4
#: rows of the feature matrix formed at once (4,096 x 861 float64: 28 MB)
_BLOCK = 4096


@struct.dataclass
class StartModel:
    """A fitted map u [nu] MPa -> qpos [nq]: ``features(unit(u)) @ weights``, quaternions normalised.

    lo, span: the pressure box [nu] whose unit cube the features live in (inputs are clipped to it);
    weights: [nf, nq] float32; n_fit: [] the equilibria it was fitted on (an array, so a refit on another count
    runs the same program); ball_q: [nb, 4] qpos addresses of the ball joints' quaternions (static)."""

    lo: jax.Array
    span: jax.Array
    weights: jax.Array
    n_fit: jax.Array
    ball_q: tuple = struct.field(pytree_node=False)


def features(x):
    """Monomials of degree <= 2 of unit-cube coordinates x [B, n] in [-1, 1]: [B, 1 + n + n(n+1)/2]
    (numpy or JAX arrays alike)."""
    xp = jnp if isinstance(x, jax.Array) else np
    i, j = np.triu_indices(x.shape[-1])
    return xp.concatenate([xp.ones(x.shape[:-1] + (1,), x.dtype), x, x[..., i] * x[..., j]], axis=-1)


def _unit(u, lo, span, xp):
    return 2.0 * (xp.clip(u, lo, lo + span) - lo) / span - 1.0


def fit_start_model(u, qpos, ball_q, qpos_ref, bounds=None, ridge: float = RIDGE) -> StartModel:
    """Fit a :class:`StartModel` on settled equilibria: pressures u [N, nu] MPa and their poses qpos [N, nq]
    (pass the converged ones only); ``ball_q`` [nb, 4] the quaternions' qpos addresses, ``qpos_ref`` [nq]
    the pose whose quaternion signs the fitted ones take (q and -q are one rotation); ``bounds`` (lo, hi)
    [nu] the box the features are scaled to and inputs clipped to (default: the range of u, so the map
    never extrapolates). Solved in float64 on the host. Raises ValueError on shapes, non-finite values,
    fewer than :data:`MIN_ROWS` rows or an empty box."""
    u, qpos, qpos_ref = np.asarray(u, float), np.asarray(qpos, float), np.asarray(qpos_ref, float)
    ball_q = np.asarray(ball_q, int).reshape(-1, 4)
    if u.ndim != 2 or qpos.ndim != 2 or len(u) != len(qpos):
        raise ValueError(f"u [N, nu] and qpos [N, nq] expected; got {u.shape}, {qpos.shape}")
    if len(u) < MIN_ROWS:
        raise ValueError(f"a start model needs at least {MIN_ROWS} equilibria; got {len(u)}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(qpos))):
        raise ValueError("u and qpos must be finite (fit the converged equilibria only)")
    lo, hi = (u.min(axis=0), u.max(axis=0)) if bounds is None else (np.asarray(b, float) for b in bounds)
    if lo.shape != (u.shape[1],) or hi.shape != lo.shape:
        raise ValueError(f"bounds must be two arrays of [{u.shape[1]}]; got {lo.shape}, {hi.shape}")
    if qpos_ref.shape != (qpos.shape[1],) or (ball_q.size and ball_q.max() >= qpos.shape[1]):
        raise ValueError(f"qpos_ref must be [{qpos.shape[1]}] and ball_q address qpos; got {qpos_ref.shape}")
    if not np.all(hi > lo):
        raise ValueError("the pressure box must have hi > lo in every channel (and u must vary in each)")
    if not ridge > 0:
        raise ValueError(f"ridge must be > 0; got {ridge!r}")
    y = qpos.copy()
    for idx in ball_q:  # one sign per rotation: the reference pose's hemisphere
        flip = np.sum(y[:, idx] * qpos_ref[idx], axis=1) < 0
        y[np.ix_(flip, idx)] *= -1.0
    nf = features(np.zeros((1, u.shape[1]))).shape[1]
    A, B = ridge * len(u) * np.eye(nf), np.zeros((nf, y.shape[1]))
    for i in range(0, len(u), _BLOCK):  # the normal equations block by block: F would be N x 861 float64
        F = features(_unit(u[i:i + _BLOCK], lo, hi - lo, np))
        A += F.T @ F
        B += F.T @ y[i:i + _BLOCK]
    W = np.linalg.solve(A, B)
    return StartModel(lo=jnp.asarray(lo, jnp.float32), span=jnp.asarray(hi - lo, jnp.float32),
                      weights=jnp.asarray(W, jnp.float32), n_fit=jnp.asarray(len(u), jnp.int32),
                      ball_q=tuple(map(tuple, ball_q.tolist())))


@jax.jit
def predict_starts(model: StartModel, u: jax.Array) -> jax.Array:
    """Predicted equilibrium poses [B, nq] (float32) of pressures u [B, nu] MPa (clipped to the model's box)."""
    x = _unit(jnp.asarray(u, jnp.float32), model.lo, model.span, jnp)
    q = jnp.matmul(features(x), model.weights, precision=jax.lax.Precision.HIGHEST)
    if not model.ball_q:
        return q
    idx = jnp.asarray(model.ball_q)
    quat = q[:, idx]
    return q.at[:, idx].set(quat / jnp.linalg.norm(quat, axis=-1, keepdims=True))


def ball_addresses(model) -> np.ndarray:
    """[nb, 4] the qpos addresses of an ``MjModel``'s ball joints' quaternions."""
    from .common import joint_addresses

    return joint_addresses(model)["ball_q"]


def fit_for(model, u, qpos, bounds=None, ridge: float = RIDGE) -> StartModel:
    """:func:`fit_start_model` for an ``MjModel`` (a settler's ``.model``): its ball joints and keyframe 0
    as the reference pose, on its equilibria u [N, nu], qpos [N, nq]."""
    import mujoco

    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    return fit_start_model(u, qpos, ball_addresses(model), d.qpos.copy(), bounds=bounds, ridge=ridge)
