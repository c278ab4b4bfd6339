"""The Newton settle's pieces that do not touch MJX: its constants, the reduced tangent space (layout,
integration, the Jacobian's colouring) and the batched linear algebra (inverse, factorisations, Newton and shifted
direction, positive-definiteness test, Broyden update). Its options are :mod:`tensegrax.sim.options`;
:mod:`tensegrax.sim.mjx` runs the solve; :mod:`tensegrax.sim.implicit` shares the tangent space."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from .common import colour_columns, joint_addresses, stiffness_pattern
from .statics import _quat_mul


@struct.dataclass
class Const:
    """Model-derived constants traced into the solver (pytree of arrays)."""

    qpos_ref: jax.Array  # [nq]
    K0: jax.Array  # [nk, nk] tangent stiffness at the reference pose with u = 0
    Kc: jax.Array  # [nu, nk, nk] its change per MPa of each cylinder
    r0: jax.Array  # [nk] residual at the reference pose with u = 0
    Rc: jax.Array  # [nu, nk] its change per MPa of each cylinder
    ctrl_lo: jax.Array  # [nu] MPa, the clamp MuJoCo applies to ctrl
    ctrl_hi: jax.Array  # [nu] MPa


class Layout:
    """Index maps between qpos, dofs and the reduced (spin-free) tangent space. Static numpy."""

    def __init__(self, m: mujoco.MjModel, contact_pairs: np.ndarray):
        j = joint_addresses(m)
        self.slide_q, self.slide_v = j["slide_q"], j["slide_v"]
        self.ball_q, self.ball_v = j["ball_q"], j["ball_v"]
        self.keep = np.setdiff1d(np.arange(m.nv), j["spin"])
        self.nv, self.nk = m.nv, len(self.keep)
        # Structural sparsity of the stiffness (a distance-2 colouring: one forward-mode pass per colour
        # recovers the whole Jacobian, 40 passes, not 92): common.stiffness_pattern.
        self.pattern = stiffness_pattern(m, contact_pairs, self.keep)
        self.color = colour_columns(self.pattern)
        self.ncolor = int(self.color.max()) + 1
        self.seeds = (self.color[:, None] == np.arange(self.ncolor)[None]).astype(np.float32)  # [nk, ncolor]


def inv_gauss_jordan(A: jax.Array) -> jax.Array:
    """Inverse of A [n, n] by Gauss-Jordan elimination with partial pivoting, in plain JAX ops.

    Used instead of ``jnp.linalg.inv`` where the LAPACK custom call is not usable: inside
    ``shard_map`` over several forced host (CPU) devices it never returns (jax 0.10, 2 cores: the
    devices' batched LAPACK kernels run at once and deadlock XLA's thread pool, see :func:`after`).
    Singular input gives non-finite entries, like LAPACK.
    """
    n = A.shape[-1]
    rows = jnp.arange(n)
    M = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=-1)

    def step(k, M):
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        rk, rp = M[k], M[p]
        M = M.at[k].set(rp).at[p].set(rk)
        row = M[k] / M[k, k]
        M = M - jnp.outer(M[:, k], row)
        return M.at[k].set(row)

    return jax.lax.fori_loop(0, n, step, M)[:, n:]


def factorise(A: jax.Array, factor: str, linalg: str):
    """What the chord steps keep of stiffnesses A [B, n, n] (:attr:`MjxOptions.factor`): LU factors and
    pivots ([B, n, n], [B, n]; LAPACK / cuSOLVER), the inverse [B, n, n] (``jnp.linalg.inv``, or plain-JAX
    Gauss-Jordan where ``linalg`` is "jax"), or for "cholesky" (M [B, n, n], pd [B]): the lower Cholesky
    factor where A is positive definite (pd), else the inverse (computed only when some row needs it)."""
    if factor == "lu":
        return jax.vmap(jax.scipy.linalg.lu_factor)(A)
    if factor == "cholesky":
        L, pd = cholesky_verdict(A)
        return unless_pd(pd, L, lambda: jnp.linalg.inv(after(A, pd))), pd
    return jnp.linalg.inv(A) if linalg == "lapack" else jax.vmap(inv_gauss_jordan)(A)


def newton_direction(A: jax.Array, r: jax.Array, gather: bool = True, shifts: tuple[float, ...] = (),
                     shift_rows: float | None = None):
    """(step [B, n], positive definiteness [B]) of stiffnesses A [B, n, n] and residuals r [B, n]: A^-1 r by
    Cholesky where A is positive definite. Elsewhere, with ``shifts`` (ascending tau_k), the shifted step
    (A + tau d I)^-1 r with d = max |diag A| and the smallest tau_k that makes it positive definite
    (:func:`shifted_direction`); rows that none does, or all rows without ``shifts``, solve A x = r by LU
    (``jnp.linalg.solve``). With ``gather`` at most max(1, B // 8) such rows are gathered into a batch of that
    many for the LU (more than that: all B rows, as without ``gather``), so a chunk with one indefinite
    stiffness does not pay B LU solves. ``shift_rows`` (a fraction f of B): the shifted rungs likewise for at
    most max(1, f B) gathered rows (:func:`shifted`). The verdict is A's own, shifted or not."""
    B = A.shape[0]
    L, pd = cholesky_verdict(A)
    x = cho_solve(L, r)
    ok = pd
    if shifts:
        x, ok = shifted(A, r, x, pd, shifts, shift_rows)
    lu = lambda A, r: jnp.linalg.solve(A, r[..., None])[..., 0]  # noqa: E731
    whole = lambda: jnp.where(ok[:, None], x, lu(after(A, ok), r))  # noqa: E731
    m = max(1, B // 8) if gather and B > 1 else B
    few = lambda idx, at: x.at[idx].set(lu(after(A[at], ok), r[at]), mode="drop")  # noqa: E731
    return on_rows(~ok, m, lambda: x, few, whole), pd


def on_rows(bad: jax.Array, m: int, none, few, whole):
    """``none()`` where no row of ``bad`` [B] is set; ``few(idx, at)`` where at most m are: idx [m] their rows
    (B for the fill after them, which a scatter with ``mode="drop"`` drops) and at [m] the same clamped to
    B - 1 for the gathers; else ``whole()``. With m >= B: ``none()`` or ``whole()``."""
    B = bad.shape[0]
    if m >= B:
        return jax.lax.cond(jnp.any(bad), whole, none)

    def gathered():
        idx = jnp.nonzero(bad, size=m, fill_value=B)[0]
        return few(idx, jnp.minimum(idx, B - 1))

    n_bad = jnp.sum(bad)
    return jax.lax.switch(jnp.minimum(n_bad, 1) + (n_bad > m), [none, gathered, whole])


def shifted(A: jax.Array, r: jax.Array, x: jax.Array, pd: jax.Array, shifts: tuple[float, ...],
            rows: float | None = None):
    """:func:`shifted_direction` run only where some row of the B is not positive definite (pd [B] False); with
    ``rows`` (a fraction f of B) on those rows alone, gathered into a batch of m = max(1, f B) when at most m
    are (more than that: on all B rows, as without ``rows``), so that the k rungs cost k m Cholesky rows
    instead of k B."""
    B = A.shape[0]
    m = max(1, int(rows * B)) if rows is not None else B

    def few(idx, at):
        xs, ok = shifted_direction(A[at], r[at], x[at], pd[at], shifts)
        return x.at[idx].set(xs, mode="drop"), pd.at[idx].set(ok, mode="drop")

    return on_rows(~pd, m, lambda: (x, pd), few, lambda: shifted_direction(A, r, x, pd, shifts))


def shifted_direction(A: jax.Array, r: jax.Array, x: jax.Array, pd: jax.Array, shifts: tuple[float, ...]):
    """(steps [B, n], solved [B]): x where pd, else (A + tau_k d I)^-1 r with d = max |diag A| a row and the
    smallest of the ascending ``shifts`` tau_k whose shifted matrix is positive definite (one batched Cholesky
    of all k rungs and B rows, not one call a rung, then one triangular solve a row with its rung's factor, not
    one a rung: the whole direction 1.5x faster for a chunk of 512 on the 2-core box, BENCHMARKS); ``solved``
    False where no rung is (x kept there).

    A shifted stiffness is a positive-definite model of the energy, so the step descends it; Newton's step
    along an indefinite one heads for the saddle of its quadratic model."""
    n = A.shape[-1]
    tau = jnp.asarray(shifts, A.dtype)
    d = jnp.max(jnp.abs(jnp.diagonal(A, axis1=-2, axis2=-1)), axis=-1)  # [B]
    As = A[None] + (tau[:, None] * d[None])[..., None, None] * jnp.eye(n, dtype=A.dtype)  # [k, B, n, n]
    L, oks = cholesky_verdict(after(As, pd).reshape((-1, n, n)))
    oks = oks.reshape(len(shifts), -1)
    B = r.shape[0]
    # each row's first positive-definite rung's factor, then one solve a row (not one a rung and row)
    first = cho_solve(L.reshape((len(shifts), B, n, n))[jnp.argmax(oks, axis=0), jnp.arange(B)], r)
    use = ~pd & jnp.any(oks, axis=0)
    return jnp.where(use[:, None], first, x), pd | use


def cholesky_verdict(A: jax.Array):
    """(lower Cholesky factors [B, n, n], positive definiteness [B]) of symmetric A [B, n, n]: a row whose
    factor is not finite is not positive definite."""
    L = jnp.linalg.cholesky(A)
    return L, jnp.all(jnp.isfinite(L), axis=(-2, -1))


def cho_solve(L: jax.Array, r: jax.Array) -> jax.Array:
    """A^-1 r [B, n] from lower Cholesky factors L [B, n, n] of A and right-hand sides r [B, n]."""
    return jax.vmap(lambda l, b: jax.scipy.linalg.cho_solve((l, True), b))(L, r)


def unless_pd(pd: jax.Array, x: jax.Array, other) -> jax.Array:
    """x [B, ...] where pd [B], else ``other()`` (of x's shape; computed only when some row is not pd)."""
    mask = pd.reshape((-1,) + (1,) * (x.ndim - 1))
    return jax.lax.cond(jnp.all(pd), lambda: x, lambda: jnp.where(mask, x, other()))


def solve_factor(Kf, r: jax.Array, factor: str) -> jax.Array:
    """K^-1 r [B, n] from factorisations Kf of :func:`factorise` (for "direction": the kept K^-1 r itself,
    solved with the residual of the state where K was taken)."""
    if factor == "direction":
        return Kf
    if factor == "lu":
        return jax.vmap(jax.scipy.linalg.lu_solve)(Kf, r)
    if factor == "cholesky":
        M, pd = Kf
        x = cho_solve(M, r)
        return jnp.where(pd[:, None], x, jnp.einsum("bij,bj->bi", M, r))
    return jnp.einsum("bij,bj->bi", Kf, r)


def no_factor(n: int, nk: int, dtype, factor: str):
    """Zeros in the shapes and dtypes of n samples' :func:`factorise` (for samples that ask for a Jacobian
    before their first step)."""
    if factor == "lu":
        return jnp.zeros((n, nk, nk), dtype), jnp.zeros((n, nk), jnp.int32)
    if factor == "cholesky":
        return jnp.zeros((n, nk, nk), dtype), jnp.zeros(n, bool)
    if factor == "direction":
        return jnp.zeros((n, nk), dtype)
    return jnp.zeros((n, nk, nk), dtype)


def is_pd_elimination(A: jax.Array) -> jax.Array:
    """Whether the symmetric A [n, n] is positive definite: all pivots of unpivoted elimination > 0.

    Plain-JAX stand-in for a Cholesky (same criterion) where LAPACK is not usable (see above).
    """
    n = A.shape[-1]
    rows = jnp.arange(n)

    def step(k, c):
        M, ok = c
        piv = M[k, k]
        ok = ok & (piv > 0)
        M = M - jnp.where((rows > k)[:, None], jnp.outer(M[:, k], M[k]) / piv, 0.0)
        return M, ok

    return jax.lax.fori_loop(0, n, step, (A, jnp.bool_(True)))[1]


def after(x: jax.Array, dep: jax.Array) -> jax.Array:
    """x, made data-dependent on dep (a zero added that XLA cannot fold: it tests dep for NaN).

    Why: jaxlib's batched LAPACK kernels on CPU (LU for ``inv``, Cholesky) split their batch over
    XLA's intra-op thread pool and block until the pieces are done, so two of them running at once
    on a pool of two workers (the 2-core CI box) each wait for a worker the other holds, forever
    (seen: a hung ``settle``, both workers in ``ParallelBatchMap`` of sgetrf and spotrf). XLA's CPU
    runtime runs data-independent ops concurrently; this makes one wait for the other.
    """
    z = jnp.sum(dep.astype(x.dtype))
    return x + jnp.where(jnp.isnan(z), z, jnp.zeros((), x.dtype))


def exp_quat(w: jax.Array) -> jax.Array:
    """Unit quaternion exp(w/2) for rotation vectors w: [..., 3]; exact derivatives at w = 0."""
    t2 = jnp.sum(w * w, axis=-1, keepdims=True)  # theta^2
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    c = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(0.5 * t))
    s = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, jnp.sin(0.5 * t) / t)  # sin(t/2)/t
    return jnp.concatenate([c, s * w], axis=-1)


def integrate(layout: Layout, qpos: jax.Array, dx: jax.Array) -> jax.Array:
    """qpos [nq] moved by a reduced tangent vector dx [nk] (m for slides, rad for balls): slides
    additively, balls by a right-multiplied exponential map (``mj_integratePos``'s body-frame convention)."""
    L = layout
    v = jnp.zeros(L.nv, dx.dtype).at[L.keep].set(dx)
    q = qpos.at[L.slide_q].add(v[L.slide_v])
    quat = _quat_mul(qpos[L.ball_q], exp_quat(v[L.ball_v]))
    return q.at[L.ball_q].set(quat)


def broyden_inverse_update(H: jax.Array, dx: jax.Array, dr: jax.Array, mask: jax.Array) -> jax.Array:
    """"Good" Broyden update of inverse Jacobians H [B, n, n] from steps dx [B, n] and residual changes
    dr [B, n]: H + (dx - H dr)(dx^T H) / (dx^T H dr), so that the new H maps dr to dx (the secant
    condition). Rows with ``mask`` [B] False, or a vanishing denominator, keep their H."""
    Hdr = jnp.einsum("bij,bj->bi", H, dr)
    den = jnp.einsum("bi,bi->b", dx, Hdr)
    good = mask & (jnp.abs(den) > 1e-6 * jnp.linalg.norm(dx, axis=-1) * jnp.linalg.norm(Hdr, axis=-1))
    upd = (dx - Hdr)[:, :, None] * jnp.einsum("bi,bij->bj", dx, H)[:, None, :]
    return jnp.where(good[:, None, None], H + upd / jnp.where(good, den, 1.0)[:, None, None], H)
