"""The tower's tangent stiffness assembled element by element, as a finite-element code builds it.

The rest force is the gradient of an energy over the settle's reduced tangent x (``newton.integrate``):
``E(x) = pot(x) - sum_t Phi_t(l_t) - sum_c Psi_c(gap_c)`` with ``Phi_t' = F_t`` (the tendon forces) and
``Psi_c' = Fc_c`` (the contact forces), the lengths and gaps functions of points p_k that each ride on one
strut. Its Hessian K (the stiffness that :meth:`~tensegrax.sim.mjx_physics.MjxPhysics.jacobian` takes by
40 coloured forward-mode passes of the whole rest force) splits into

* element terms ``G^T M_e G``: each tendon's 3 x 3 ``M_t = -(F' n n^T + F / l (I - n n^T))`` along its unit
  vector n, each contact pair's 12 x 12 ``-(Fc' dg dg^T + Fc d2g)`` over its four segment ends, with G
  the points' derivatives over their struts' own dofs;
* strut terms: the Hessian over one strut's dofs of its potential plus ``sum_k w_k . p_k`` (w_k the
  forces on its points held fixed), the second-order motion of points under rotations.

Every point rides on one strut and a strut has at most 5 dofs of the reduced tangent (3 slides and the
two bends of its ball joint), so 5 forward-mode passes of the cheap point kinematics give all the Gs and
the strut terms; the element blocks are 5 x 5 per strut pair, scatter-added. The symmetrised Jacobian
of the coloured passes equals this Hessian (the chart's Lie bracket term is antisymmetric): a test holds
them together. ``MjxOptions.stiffness="closed_form"`` uses it (``colored=False`` keeps the
jacfwd of the rest force, "mjx" MJX's own forward mode).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .common import segment_distance
from .statics import ClosedFormStatics

SLOTS = 5  # dofs a strut can have in the reduced tangent: <= 3 slides and the ball's two bends


def strut_slots(m: mujoco.MjModel, statics: ClosedFormStatics, keep: np.ndarray) -> np.ndarray:
    """Index [S, SLOTS] into the reduced tangent of each strut's dofs (-1: the strut has no such dof):
    slots 0-2 its slides (``statics.sq`` order), 3-4 its ball's first two axes (the third, the spin,
    is not in the reduced tangent). Every reduced dof appears once."""
    slide_dof = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)
                 if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE}
    ball_dof = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)
                if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL}
    reduced = -np.ones(m.nv, int)
    reduced[keep] = np.arange(len(keep))
    smask = np.asarray(statics.smask) > 0
    S = len(statics.ball)
    slots = -np.ones((S, SLOTS), int)
    for s in range(S):
        for k in range(3):
            if smask[s, k]:
                slots[s, k] = reduced[slide_dof[int(statics.sq[s, k])]]
        slots[s, 3:] = reduced[ball_dof[int(statics.ball[s])] + np.arange(2)]
    missing = np.any(slots[:, 3:] < 0) or np.any((slots[:, :3] < 0) & smask)
    if missing or not np.array_equal(np.sort(slots[slots >= 0]), np.arange(len(keep))):
        raise ValueError("assembled stiffness: the reduced tangent is not the struts' slides and bends")
    return slots


class AssembledStiffness:
    """K [nk, nk] = d(rest force)/dx of :class:`~tensegrax.sim.statics.ClosedFormStatics`, element by element.

    Args:
      m: the model; statics: its closed form; keep: the reduced tangent's dofs (``newton.Layout.keep``).
    """

    def __init__(self, m: mujoco.MjModel, statics: ClosedFormStatics, keep: np.ndarray):
        self.statics = st = statics
        self.slots = strut_slots(m, st, keep)
        S = self.slots.shape[0]
        self.nk = len(keep)
        self.seeds = np.zeros((SLOTS, self.nk), np.float32)  # seed c moves every strut's slot-c dof
        for c in range(SLOTS):
            self.seeds[c, self.slots[self.slots[:, c] >= 0, c]] = 1.0
        flat = np.full(self.nk, -1)
        for s, c in zip(*np.nonzero(self.slots >= 0)):
            flat[self.slots[s, c]] = s * SLOTS + c
        self.flat = flat  # each reduced dof's place in the strut-major [S * SLOTS] layout
        ts = st.site_strut[st.ends]  # [T, 2] struts of a tendon's two ends
        cs = st.geom_strut  # [C, 2]
        # blocks: tendons (a a, b b, a b, b a), contacts (likewise), then each strut's own term
        self.block_rows = np.concatenate([ts[:, 0], ts[:, 1], ts[:, 0], ts[:, 1],
                                          cs[:, 0], cs[:, 1], cs[:, 0], cs[:, 1], np.arange(S)])
        self.block_cols = np.concatenate([ts[:, 0], ts[:, 1], ts[:, 1], ts[:, 0],
                                          cs[:, 0], cs[:, 1], cs[:, 1], cs[:, 0], np.arange(S)])
        self.n_struts = S

    # ------------------------------------------------------------------ pure functions of one state
    def _points(self, qpos, x):
        """(potential [], sites [nsite, 3], contact segment ends [C, 4, 3] as (a0, b0, a1, b1)) at integrate(qpos, x)."""
        st = self.statics
        pos, quat, car = st.frames(st.integrate(qpos, x))
        a, b = st.segment_ends(pos, quat)
        caps = jnp.stack([a[:, 0], b[:, 0], a[:, 1], b[:, 1]], axis=1)
        return st.potential(pos, quat, car), st._sites(pos, quat), caps

    def _element_terms(self, sites, caps, u):
        """Forces on the points (w_sites [nsite, 3], w_caps [C, 4, 3]: dE/dp with the tendon and contact
        forces at their values) and the elements' point-space Hessians (tendons [T, 3, 3], contacts [C, 12, 12])."""
        st = self.statics
        d = sites[st.ends[:, 1]] - sites[st.ends[:, 0]]
        l = jnp.linalg.norm(d, axis=-1)
        n = d / l[:, None]
        F, dF = jax.jvp(lambda v: st.tendon_force(v, u), (l,), (jnp.ones_like(l),))  # elementwise in l
        nn = n[:, :, None] * n[:, None, :]
        Mt = -(dF[:, None, None] * nn + (F / l)[:, None, None] * (jnp.eye(3, dtype=l.dtype) - nn))
        w_sites = jnp.zeros_like(sites).at[st.ends[:, 1]].add(-F[:, None] * n).at[st.ends[:, 0]].add(F[:, None] * n)

        def dist(p):  # p [12]: the pair's segment ends
            p = p.reshape(4, 3)
            return segment_distance(p[0], p[1], p[2], p[3], xp=jnp)

        flat = caps.reshape(-1, 12)
        g = jax.vmap(jax.grad(dist))(flat)  # [C, 12]
        Hg = jax.vmap(jax.hessian(dist))(flat)  # [C, 12, 12]
        gap = jax.vmap(dist)(flat) - st.cap_r
        Fc, dFc = jax.jvp(st.contact_force, (gap,), (jnp.ones_like(gap),))
        Mc = -(dFc[:, None, None] * g[:, :, None] * g[:, None, :] + Fc[:, None, None] * Hg)
        w_caps = (-Fc[:, None] * g).reshape(-1, 4, 3)
        return w_sites, w_caps, Mt, Mc

    def __call__(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Tangent stiffness K [nk, nk] at qpos [nq] under ctrl u [nu] (symmetric)."""
        st = self.statics
        x0 = jnp.zeros(self.nk, qpos.dtype)
        _, sites, caps = self._points(qpos, x0)
        w_sites, w_caps, Mt, Mc = self._element_terms(sites, caps, u)

        def moved(x):  # the points, and the gradient of pot + w . points (w held): its Hessian is the strut terms
            out, pull = jax.vjp(lambda y: self._points(qpos, y), x)
            return out[1:], pull((jnp.ones((), x.dtype), w_sites, w_caps))[0]

        seeds = jnp.asarray(self.seeds, qpos.dtype)
        (dsites, dcaps), dgrad = jax.vmap(lambda v: jax.jvp(moved, (x0,), (v,))[1])(seeds)
        # G: each point's derivative over its own strut's slots; dgrad [SLOTS, nk] -> strut blocks [S, SLOTS, SLOTS]
        Gs = jnp.moveaxis(dsites, 0, 1)  # [nsite, SLOTS, 3]
        Gc = jnp.moveaxis(dcaps, 0, 1)  # [C, SLOTS, 4, 3]
        rows = jnp.where(self.slots >= 0, self.slots, 0)
        Hs = jnp.where((self.slots >= 0)[:, :, None], dgrad.T[rows], 0.0)  # [S, SLOTS(row), SLOTS(col)]
        Ga, Gb = Gs[st.ends[:, 0]], Gs[st.ends[:, 1]]
        tend = lambda A, B, sign: sign * jnp.einsum("tri,tij,tcj->trc", A, Mt, B)  # noqa: E731
        G0 = Gc[:, :, :2].reshape(-1, SLOTS, 6)
        G1 = Gc[:, :, 2:].reshape(-1, SLOTS, 6)
        cont = lambda A, B, i, j: jnp.einsum("cri,cij,ckj->crk", A, Mc[:, i:i + 6, j:j + 6], B)  # noqa: E731
        blocks = jnp.concatenate([tend(Ga, Ga, 1), tend(Gb, Gb, 1), tend(Ga, Gb, -1), tend(Gb, Ga, -1),
                                  cont(G0, G0, 0, 0), cont(G1, G1, 6, 6), cont(G0, G1, 0, 6), cont(G1, G0, 6, 0),
                                  Hs])
        S = self.n_struts
        K = jnp.zeros((S, S, SLOTS, SLOTS), blocks.dtype).at[self.block_rows, self.block_cols].add(blocks)
        K = K.transpose(0, 2, 1, 3).reshape(S * SLOTS, S * SLOTS)[self.flat][:, self.flat]
        return 0.5 * (K + K.T)
