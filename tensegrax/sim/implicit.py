"""Derivatives of the static equilibrium by the implicit function theorem: the settle made differentiable.

At an equilibrium q*(u) the reduced rest force vanishes, r(q*(u), u) = 0, so along any change of the
pressures ``K dx + (dr/du) du = 0``: the equilibrium moves by ``dx = -K^-1 (dr/du) du`` in the settle's
tangent space (slides in m, ball joints as body-frame rotation vectors, strut spins left out), and qpos by
the tangent map of :func:`tensegrax.sim.newton.integrate` applied to it. K is the tangent stiffness the Newton
settle works with, here the Hessian of the closed form's energy assembled element by element
(:mod:`tensegrax.sim.stiffness`) from :class:`~tensegrax.sim.statics.ClosedFormStatics`, which covers the
cable springs, the cylinders, gravity, the cylinders' soft end stops and, in a model with contact, the
frictionless strut contacts.

Why float64: the tower's sway modes are ~10^5 times softer than its cables, and in float32 the closed form's
softest eigenvalue comes out 10 % off (docs/model.md, "MJX settle"), which is where the tip's sensitivity lives.
So K and dr/du are built and solved in float64 (``jax.enable_x64`` around the trace, on CPU and GPU alike);
the settle itself and everything around it stay float32.

:class:`ImplicitEquilibrium` wraps either settle backend in a ``jax.custom_jvp``: ``settle(u)`` returns the
equilibrium qpos and its convergence flags, and ``jax.jvp``, ``jax.grad``, ``jax.jacfwd`` / ``jacrev``, ``jit``
and ``vmap`` of any function of it (the nodes, the tip) work. The MJX settle is traced in; the C settle is
called through ``jax.pure_callback``. A sample that did not converge carries NaN derivatives (its flag says
so), never zeros.
"""
from __future__ import annotations

import functools
import hashlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .. import geometry as geo
from ..jaxcache import Stored
from .common import TOP_NODES
from .mjx_physics import contact_pairs
from .newton import Layout, integrate
from .statics import ClosedFormStatics
from .stiffness import AssembledStiffness

_TOP = np.array(TOP_NODES, np.int32)


class ImplicitEquilibrium:
    """Differentiable static equilibria of a settler (:class:`~tensegrax.sim.mjx.MjxSettler` or
    :class:`~tensegrax.sim.mujoco_c.MujocoSettler`).

    ``settle(u [B, 40] MPa) -> (qpos [B, nq], converged [B])`` is a JAX function with IFT derivatives;
    ``nodes(qpos)`` / ``tip(qpos)`` map qpos to node positions [B, 40, 3] m and the task point [B, 3] m
    (differentiable); ``tip_jacobian(qpos, u)`` / ``node_jacobian(qpos, u)`` give dy/du [B, 3, 40] and dnodes/du [B, 40, 3, 40]
    directly (one stiffness solve a sample, the same numbers as ``jax.jacfwd`` of ``tip(settle(u))``).
    """

    def __init__(self, settler):
        self.settler = settler
        m = settler.model
        pairs = contact_pairs(m)
        self.layout = Layout(m, pairs)
        self._integrate = functools.partial(integrate, self.layout)
        with jax.enable_x64(True):
            self.statics64 = ClosedFormStatics(m, self._integrate, self.layout.nk, contact_pairs=pairs,
                                               dtype=jnp.float64)
            self.stiffness64 = AssembledStiffness(m, self.statics64, self.layout.keep)
        self.statics32 = ClosedFormStatics(m, self._integrate, self.layout.nk, contact_pairs=pairs)
        self.site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"n{i:02d}")
                                  for i in range(geo.N_NODES)], np.int32)
        self.nq = m.nq
        self.settle = self._make_settle()
        self._jac = jax.jit(jax.vmap(self._jacobians_one))
        self._jac_stored = {}  # batch size: jaxcache.Stored of _jac (its trace kept where XLA's cache is in use)
        self._move = jax.jit(jax.vmap(self._integrate))

    # ------------------------------------------------------------------ pure pieces (float64 inside)
    def _nodes_one(self, statics, q):
        return statics.sites(q)[self.site_ids]

    def _stiffness(self, q, u):
        """(K [nk, nk], dr/du [nk, 40]) at qpos q [nq] under u [40], float64 (call inside ``enable_x64``).

        K the closed form's Hessian assembled element by element (:mod:`tensegrax.sim.stiffness`)."""
        q, u = q.astype(jnp.float64), u.astype(jnp.float64)
        res = self.statics64.residual
        K = self.stiffness64(q, u)
        # r is affine in the clamped pressures, so dr/du is the slope inside the control range: taken at
        # its middle, a channel on a bound gets the slope into the box (the clamp's own derivative is
        # 1/2 there, jnp.clip's convention at a tie), and the box is the caller's to keep
        R = jax.jacfwd(lambda v: res(q, v))(self.statics64.ctrl_mid)
        return K, R

    def move(self, q: jax.Array, u: jax.Array) -> jax.Array:
        """dx/du [nk, 40] at the equilibrium qpos q [nq] under u [40]: -K^-1 dr/du, in float64."""
        with jax.enable_x64(True):
            K, R = self._stiffness(q, u)
            return -jnp.linalg.solve(K, R)

    def _qpos_jacobian_one(self, q, u):
        """dqpos/du [nq, 40] of the equilibrium q [nq] under u [40]: float64 solve, float32 out."""
        with jax.enable_x64(True):
            q64 = q.astype(jnp.float64)
            x0 = jnp.zeros(self.layout.nk, jnp.float64)
            return (jax.jacfwd(lambda x: self._integrate(q64, x))(x0) @ self.move(q, u)).astype(jnp.float32)

    def _jacobians_one(self, q, u):
        """(dnodes/du [40, 3, 40] m/MPa, dx/du [nk, 40]) at the equilibrium q [nq] under u [40] (float64
        inside, float32 out)."""
        with jax.enable_x64(True):
            q64 = q.astype(jnp.float64)
            x0 = jnp.zeros(self.layout.nk, jnp.float64)
            K, R = self._stiffness(q, u)
            dxdu = -jnp.linalg.solve(K, R)
            nodes = lambda x: self._nodes_one(self.statics64, self._integrate(q64, x))  # noqa: E731
            dn = jnp.einsum("nik,kc->nic", jax.jacfwd(nodes)(x0), dxdu)
            return dn.astype(jnp.float32), dxdu.astype(jnp.float32)

    # ------------------------------------------------------------------ public functions
    def nodes(self, qpos: jax.Array) -> jax.Array:
        """Node positions [..., 40, 3] m of qpos [..., nq] (closed-form kinematics, float32, differentiable)."""
        f = functools.partial(self._nodes_one, self.statics32)
        for _ in range(qpos.ndim - 1):
            f = jax.vmap(f)
        return f(qpos)

    def tip(self, qpos: jax.Array) -> jax.Array:
        """Task point y [..., 3] m of qpos [..., nq] (differentiable)."""
        return self.nodes(qpos)[..., _TOP, :].mean(-2)

    def precompile(self, B: int) -> None:
        """Compile, without running anything, :meth:`jacobians` of B samples (the reproduction does it while its
        models train: on the H200 of 2026-12-23 tracing and compiling it took 10.5 s of the first evaluation)."""
        with jax.enable_x64(True):  # the caller's thread only (jax's config contexts are thread-local)
            prog = self._jac_program(int(B))
            prog.lower(*prog.specs).compile()

    def _jac_program(self, B: int) -> Stored:
        """:meth:`jacobians`' program for B samples (call it under ``jax.enable_x64``)."""
        if B not in self._jac_stored:
            specs = (jax.ShapeDtypeStruct((B, self.nq), jnp.float32),
                     jax.ShapeDtypeStruct((B, self.settler.model.nu), jnp.float32))
            self._jac_stored[B] = Stored(self._jac, specs, "ift-jacobians",
                                         {"xml": hashlib.sha256(self.settler.xml.encode()).hexdigest()})
        return self._jac_stored[B]

    def jacobians(self, qpos, u) -> tuple[np.ndarray, np.ndarray]:
        """(dnodes/du [B, 40, 3, 40] m/MPa, dx/du [B, nk, 40] in the settle's tangent space) at equilibria
        qpos [B, nq] under u [B, 40] MPa: one compiled, batched call."""
        with jax.enable_x64(True):
            out = self._jac_program(len(u))(jnp.asarray(qpos, jnp.float32), jnp.asarray(u, jnp.float32))
        return tuple(np.asarray(a) for a in out)

    def node_jacobian(self, qpos, u) -> np.ndarray:
        """dnodes/du [B, 40, 3, 40] m/MPa at equilibria qpos [B, nq] under u [B, 40] MPa."""
        return self.jacobians(qpos, u)[0]

    def predict(self, qpos, dx) -> np.ndarray:
        """qpos [B, nq] moved by tangent steps dx [B, nk] (e.g. dx/du @ du: the first-order equilibrium). The rows
        are padded to 8 x a power of four (8, 32, 128, ...), so a refinement whose active samples shrink step by
        step compiles a few shapes once, not one a step (each compiles in ~0.2 s on the 2-core dev box)."""
        qpos, dx = np.asarray(qpos, np.float64), np.asarray(dx, np.float64)
        B = len(qpos)
        if B == 0:
            return qpos.copy()
        rows = 8
        while rows < B:
            rows *= 4
        pad = rows - B
        qpos, dx = np.concatenate([qpos, np.repeat(qpos[:1], pad, 0)]), np.concatenate([dx, np.zeros((pad,) + dx.shape[1:])])
        with jax.enable_x64(True):  # traced in float64 mode, like the rest of this class's compiled pieces
            return np.asarray(self._move(jnp.asarray(qpos), jnp.asarray(dx)), float)[:B]

    def tip_jacobian(self, qpos, u) -> np.ndarray:
        """dy/du [B, 3, 40] m/MPa (the mean of the top nodes' rows of :meth:`node_jacobian`)."""
        return self.node_jacobian(qpos, u)[:, _TOP].mean(1)

    def _primal(self):
        """(u [B, 40] float32) -> (qpos [B, nq] float32, converged [B]): the settler's own solve, traced
        (MJX) or called back on the host (C MuJoCo)."""
        s = self.settler
        if hasattr(s, "solve_batch"):  # MJX: the pure batched settle, traced into the caller's program
            def mjx_primal(u):
                eq, q, _ = s.solve_batch(s.const, u)
                return q, eq.converged
            return mjx_primal

        def host(u):  # any leading batch shape (vmap adds axes)
            u = np.asarray(u, float)
            eq, q = s.settle(u.reshape(-1, u.shape[-1]), clip=True, return_qpos=True)
            return (q.astype(np.float32).reshape(u.shape[:-1] + (self.nq,)),
                    np.asarray(eq.converged).reshape(u.shape[:-1]))

        def f(u):
            shapes = (jax.ShapeDtypeStruct(u.shape[:-1] + (self.nq,), jnp.float32),
                      jax.ShapeDtypeStruct(u.shape[:-1], jnp.bool_))
            return jax.pure_callback(host, shapes, u, vmap_method="expand_dims")
        return f

    def _make_settle(self):
        primal = self._primal()
        qpos_jacobian = jax.jit(jax.vmap(self._qpos_jacobian_one))  # compiled once a shape, eager callers too

        @jax.custom_jvp
        def settle(u):
            return primal(jnp.asarray(u, jnp.float32))

        @settle.defjvp
        def _jvp(primals, tangents):
            (u,), (du,) = primals, tangents
            u = jnp.asarray(u, jnp.float32)
            q, conv = primal(u)
            # the float64 work depends on the primals only; the tangent is a float32 product, linear in
            # du, so reverse mode transposes it outside the float64 block
            with jax.enable_x64(True):  # traced whole in float64 mode (vmap/jacfwd retrace it)
                M = qpos_jacobian(q, u)
            M = jnp.where(conv[:, None, None], M, jnp.nan)
            dq = jnp.einsum("bqc,bc->bq", M, jnp.asarray(du, jnp.float32))
            return (q, conv), (dq, np.zeros(conv.shape, jax.dtypes.float0))

        return settle

