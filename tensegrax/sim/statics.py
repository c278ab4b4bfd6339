"""Closed-form rest force of the tower, read from the MjModel: a cheap stand-in for MJX's pipeline.

The settle's cost is its Jacobians (BENCHMARKS, "MJX settle on one H100": ~90 % of the time, 40
coloured forward-mode passes through MJX's kinematics, tendon, constraint and RNE stages). At rest
the tower's generalised force has a short closed form, which this module evaluates from the same
model numbers MJX reads:

* kinematics: each strut is a root body (world parent) with three slide joints and a ball joint, or
  a slider body (one slide joint) carrying the strut on a ball joint; nodes are sites on the struts;
* every tendon is a straight two-site spatial tendon with force F along it (positive pushes its
  ends apart): spring ``-k (l - clip(l, lo, hi))`` (``springlength``), actuator
  ``gain * clip(ctrl)`` on its tendon, and the soft end-stop of a limited tendon as MuJoCo's
  inverse dynamics gives it at v = 0, qacc = 0: ``efc_force = -k_ref imp^2 / ((1 - imp) w0) dist``
  for ``dist < 0`` (``solref``/``solimp``, ``tendon_invweight0`` as ``efc_diagApprox``);
* gravity on every body's centre of mass;
* with contact (``contact_pairs``, the capsule pairs MJX collides): each pair's surface gap
  ``dist = |closest points of the two axis segments| - r1 - r2`` carries MuJoCo's frictionless soft
  contact force at rest, the end-stop formula with the geom's ``solref``/``solimp`` and
  ``body_invweight0`` of both bodies as ``efc_diagApprox``. MuJoCo applies it at the midpoint of the
  two closest points along their normal; the closest points and the midpoint lie on one line along the
  normal, so the moments equal those of ``-F d(dist)/dx``, and the pair enters like a tendon of
  length ``dist``.

The rest force is then ``r = d/dx [sum_b m_b (-g) . com_b(q + x) - sum_t F_t l_t(q + x)]`` at x = 0
(F held at its value at q), the derivative taken in the settle's reduced tangent space (``integrate``),
so a forward-mode Jacobian of it costs a fraction of MJX's (CPU: 1.5 vs 22.5 ms per sample), and its
Hessian assembled element by element (:mod:`tensegrax.sim.stiffness`) less again. A test holds it and
its Jacobian to MJX's; :class:`tensegrax.sim.mjx.MjxSettler` uses it only for Jacobians while every
residual, and so every convergence verdict, stays MJX's.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .. import assets
from .common import segment_distance


def _quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate v [..., 3] by unit quaternions q [..., 4] (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _np_rotate(quat, v) -> np.ndarray:
    """v [3] rotated by the unit quaternion quat [4] (MuJoCo's convention), float64 numpy."""
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(quat, float))
    return out


def _soft_rest_force(dist, kref, solimp, invweight):
    """Force [N] of active soft-constraint rows at v = 0, qacc = 0 as MuJoCo's inverse dynamics gives it:
    ``-kref imp^2 / ((1 - imp) invweight) dist`` where dist < 0 (violation), else 0; positive pushes apart."""
    d0, dmax, width, mid, power = (solimp[..., i] for i in range(5))
    x = jnp.clip(jnp.abs(dist) / width, 0.0, 1.0)
    y = jnp.where(x <= mid, x ** power / mid ** (power - 1), 1 - (1 - x) ** power / (1 - mid) ** (power - 1))
    imp = jnp.clip(d0 + y * (dmax - d0), 1e-4, 0.9999)
    return jnp.where(dist < 0, -kref * imp * imp / ((1 - imp) * invweight) * dist, 0.0)


class ClosedFormStatics:
    """Rest force of a strut-and-tendon MjModel in closed form. Static numpy tables, pure methods.

    Args:
      m: the model (the tower asset; other structures raise ``ValueError`` naming what is unsupported).
      integrate: ``(qpos [nq], x [nk]) -> qpos``, the settle's tangent map; nk: its dimension.
    """

    def __init__(self, m: mujoco.MjModel, integrate, nk: int, contact_pairs: np.ndarray | None = None,
                 dtype=jnp.float32):
        self.integrate, self.nk = integrate, int(nk)
        self.dtype = dtype  # float64 tables need jax.enable_x64 while they are built and used
        contact_on = self._check_supported(m, contact_pairs)
        struts = self._chains(m)
        body_to_strut = {b: i for i, b in enumerate(struts)}
        self._tendons(m, body_to_strut)
        self._actuators(m)
        self._contacts(m, np.zeros((0, 2), int) if not contact_on else np.asarray(contact_pairs, int), body_to_strut)

    @staticmethod
    def _check_supported(m: mujoco.MjModel, contact_pairs) -> bool:
        """Refuse a model the closed form does not describe; whether it has contact."""
        dis = mujoco.mjtDisableBit
        contact_on = assets.has_contact(m)
        if contact_on and contact_pairs is None:
            raise ValueError("closed-form statics: a model with contact needs its contact_pairs")
        if m.opt.disableflags & (dis.mjDSBL_GRAVITY | dis.mjDSBL_SPRING | dis.mjDSBL_LIMIT | dis.mjDSBL_ACTUATION
                                 | dis.mjDSBL_CONSTRAINT | dis.mjDSBL_CLAMPCTRL | dis.mjDSBL_REFSAFE):
            raise ValueError("closed-form statics: gravity, springs, limits, actuation, constraints, ctrl "
                             "clamping and refsafe must be enabled")
        if np.any(m.jnt_stiffness) or np.any(m.jnt_limited) or np.any(m.dof_frictionloss) \
                or np.any(m.tendon_frictionloss) or m.neq:
            raise ValueError("closed-form statics: joint springs, joint limits, friction loss and equality "
                             "constraints are not modelled")
        if np.any(m.jnt_pos):
            raise ValueError("closed-form statics: joints must sit at their body's origin")
        return contact_on

    def _chains(self, m: mujoco.MjModel) -> list:
        """Each strut's kinematic chain ([slider carriage] -> slides -> ball), masses and gravity; the strut bodies."""
        J = mujoco.mjtJoint
        # one chain per strut: [slider (1 slide)] -> strut (3 slides + ball | ball)
        struts = [b for b in range(1, m.nbody) if m.body_jntnum[b] and
                  m.jnt_type[m.body_jntadr[b] + m.body_jntnum[b] - 1] == J.mjJNT_BALL]
        S = len(struts)
        P, Q, C, Cq = np.zeros((S, 3)), np.zeros((S, 4)), np.zeros((S, 3)), np.zeros((S, 4))
        axes, sq = np.zeros((S, 3, 3)), np.full((S, 3), -1)
        ball = np.zeros(S, int)
        car_idx, car_mass, car_ipos = [], [], []  # slider carriages: strut index, mass, COM in the slider frame
        for i, b in enumerate(struts):
            jnts = list(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]))
            ball[i] = m.jnt_qposadr[jnts[-1]]
            parent = m.body_parentid[b]
            if parent == 0:  # root strut: slides then the ball, on the same body
                root, slides = b, jnts[:-1]
                C[i], Cq[i] = 0.0, (1, 0, 0, 0)
            else:  # slider carriage (slides only, world parent) carrying the strut
                root = parent
                if m.body_parentid[root] != 0 or any(m.jnt_type[j] != J.mjJNT_SLIDE for j in
                                                     range(m.body_jntadr[root], m.body_jntadr[root] + m.body_jntnum[root])):
                    raise ValueError(f"closed-form statics: body {b}'s parent must be a world-child slider")
                if len(jnts) != 1:
                    raise ValueError(f"closed-form statics: body {b} must carry only its ball joint")
                slides = list(range(m.body_jntadr[root], m.body_jntadr[root] + m.body_jntnum[root]))
                C[i], Cq[i] = m.body_pos[b], m.body_quat[b]
                car_idx.append(i), car_mass.append(m.body_mass[root]), car_ipos.append(m.body_ipos[root])
            if len(slides) > 3 or any(m.jnt_type[j] != J.mjJNT_SLIDE for j in slides):
                raise ValueError(f"closed-form statics: body {b}'s chain must be <= 3 slides and a ball")
            P[i], Q[i] = m.body_pos[root], m.body_quat[root]
            for k, j in enumerate(slides):
                axes[i, k], sq[i, k] = m.jnt_axis[j], m.jnt_qposadr[j]
        if sum(m.body_jntnum[1:] > 0) != S + len(car_idx) or np.any(m.body_mass[[b for b in range(1, m.nbody)
                                                                             if m.body_jntnum[b] == 0]]):
            raise ValueError("closed-form statics: every moving body must be a strut or its slider")
        self.P, self.Q, self.C, self.Cq = (jnp.asarray(a, self.dtype) for a in (P, Q, C, Cq))
        self.axes = jnp.asarray(axes, self.dtype)
        self.sq = np.where(sq < 0, 0, sq)
        self.smask = jnp.asarray(sq >= 0, self.dtype)
        self.ball = ball
        self.strut_mass = jnp.asarray(m.body_mass[struts], self.dtype)
        self.strut_ipos = jnp.asarray(m.body_ipos[struts], self.dtype)
        self.car_idx = np.array(car_idx, int)
        self.car_mass = jnp.asarray(np.array(car_mass, float), self.dtype)
        self.car_ipos = jnp.asarray(np.array(car_ipos, float).reshape(-1, 3), self.dtype)
        self.gravity = jnp.asarray(m.opt.gravity, self.dtype)
        return struts

    def _tendons(self, m: mujoco.MjModel, body_to_strut: dict) -> None:
        """Cables and cylinders: straight two-site tendons between struts, their springs and end stops."""
        ends = []
        for t in range(m.ntendon):
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            if num != 2 or np.any(m.wrap_type[adr:adr + 2] != mujoco.mjtWrap.mjWRAP_SITE):
                raise ValueError(f"closed-form statics: tendon {t} must be a straight two-site tendon")
            ends.append(m.wrap_objid[adr:adr + 2])
        ends = np.array(ends)
        try:
            self.site_strut = np.array([body_to_strut[int(b)] for b in m.site_bodyid])
        except KeyError as e:
            raise ValueError(f"closed-form statics: site on body {e}, which is not a strut") from None
        if np.any(self.site_strut[ends[:, 0]] == self.site_strut[ends[:, 1]]):
            raise ValueError("closed-form statics: a tendon must join two different struts")
        self.site_pos = jnp.asarray(m.site_pos, self.dtype)
        self.ends = ends
        self.k = jnp.asarray(m.tendon_stiffness, self.dtype)
        self.spring = jnp.asarray(m.tendon_lengthspring, self.dtype)  # [T, 2] (lo, hi)
        # end stops (MuJoCo's soft-constraint parameters, refsafe timeconst >= 2 dt)
        lim = m.tendon_limited.astype(bool)
        if np.any(m.tendon_margin[lim]):
            raise ValueError("closed-form statics: tendon limit margins are not modelled")
        sr, si = m.tendon_solref_lim, m.tendon_solimp_lim
        if np.any(sr[lim, 0] <= 0):
            raise ValueError("closed-form statics: direct (negative) solref is not modelled")
        dmax = si[:, 1]
        tc = np.maximum(sr[:, 0], 2 * m.opt.timestep)
        self.kref = jnp.asarray(1.0 / (dmax ** 2 * tc ** 2 * sr[:, 1] ** 2), self.dtype)
        self.solimp = jnp.asarray(si, self.dtype)  # [T, 5] d0, dmax, width, mid, power
        self.range = jnp.asarray(m.tendon_range, self.dtype)
        self.limited = jnp.asarray(lim)
        self.invweight = jnp.asarray(m.tendon_invweight0, self.dtype)

    def _actuators(self, m: mujoco.MjModel) -> None:
        """The cylinders' pulls: plain gains on tendons, force = gain * clip(ctrl)."""
        if np.any(m.actuator_trntype != mujoco.mjtTrn.mjTRN_TENDON) or np.any(m.actuator_dyntype) \
                or np.any(m.actuator_gaintype) or np.any(m.actuator_biastype) or np.any(m.actuator_forcelimited):
            raise ValueError("closed-form statics: actuators must be plain gains on tendons")
        self.act_tendon = m.actuator_trnid[:, 0].copy()
        self.gain = jnp.asarray(m.actuator_gainprm[:, 0] * m.actuator_gear[:, 0], self.dtype)
        self.ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], self.dtype)
        self.ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], self.dtype)
        self.ctrl_limited = jnp.asarray(m.actuator_ctrllimited.astype(bool))
        self.ctrl_mid = 0.5 * (self.ctrl_lo + self.ctrl_hi)

    def _contacts(self, m: mujoco.MjModel, pairs: np.ndarray, body_to_strut: dict):
        """Tables of the frictionless capsule-capsule contacts of geom pairs [C, 2]."""
        condim, sr, si, margin = _pair_params(m, pairs)
        if pairs.size and (np.any(m.geom_type[pairs] != mujoco.mjtGeom.mjGEOM_CAPSULE) or np.any(condim != 1)):
            raise ValueError("closed-form statics: contacts must be frictionless (condim 1) capsule pairs")
        if pairs.size and np.any(margin):
            raise ValueError("closed-form statics: contact margins, gaps and mixed solver parameters are not modelled")
        try:
            self.geom_strut = np.array([[body_to_strut[int(m.geom_bodyid[g])] for g in p] for p in pairs], int).reshape(-1, 2)
        except KeyError as e:
            raise ValueError(f"closed-form statics: contact geom on body {e}, which is not a strut") from None
        g = pairs.reshape(-1)
        axis = np.array([_np_rotate(m.geom_quat[k], (0.0, 0.0, m.geom_size[k, 1]))
                         for k in g]).reshape(-1, 2, 3)
        centre = m.geom_pos[g].reshape(-1, 2, 3)
        self.cap_a = jnp.asarray(centre - axis, self.dtype)  # [C, 2, 3] segment ends in the strut frames
        self.cap_b = jnp.asarray(centre + axis, self.dtype)
        self.cap_r = jnp.asarray(m.geom_size[g, 0].reshape(-1, 2).sum(1), self.dtype)  # [C] r1 + r2
        if np.any(sr[:, 0] <= 0):
            raise ValueError("closed-form statics: direct (negative) solref is not modelled")
        tc = np.maximum(sr[:, 0], 2 * m.opt.timestep)
        self.c_kref = jnp.asarray(1.0 / (si[:, 1] ** 2 * tc ** 2 * sr[:, 1] ** 2), self.dtype)
        self.c_solimp = jnp.asarray(si, self.dtype)
        bodies = m.geom_bodyid[pairs].reshape(-1, 2)
        self.c_invweight = jnp.asarray(m.body_invweight0[bodies, 0].sum(1), self.dtype)

    # ------------------------------------------------------------------ pure functions
    def frames(self, qpos: jax.Array):
        """Strut frames at qpos [nq]: (positions [S, 3] m, unit quaternions [S, 4], carriage COMs [Ns, 3] m)."""
        slide = qpos[self.sq] * self.smask  # [S, 3]
        root = self.P + _quat_rotate(self.Q, jnp.einsum("sk,ski->si", slide, self.axes))
        pos = root + _quat_rotate(self.Q, self.C)
        qb = qpos[self.ball[:, None] + np.arange(4)]
        qb = qb / jnp.linalg.norm(qb, axis=-1, keepdims=True)
        quat = _quat_mul(_quat_mul(self.Q, self.Cq), qb)
        car = root[self.car_idx] + _quat_rotate(self.Q[self.car_idx], self.car_ipos)
        return pos, quat, car

    def sites(self, qpos: jax.Array) -> jax.Array:
        """Site positions [nsite, 3] m."""
        pos, quat, _ = self.frames(qpos)
        return self._sites(pos, quat)

    def lengths(self, qpos: jax.Array) -> jax.Array:
        """Tendon lengths [T] m."""
        return self._lengths(self.sites(qpos))

    def _sites(self, pos: jax.Array, quat: jax.Array) -> jax.Array:
        return pos[self.site_strut] + _quat_rotate(quat[self.site_strut], self.site_pos)

    def _lengths(self, x: jax.Array) -> jax.Array:
        return jnp.linalg.norm(x[self.ends[:, 1]] - x[self.ends[:, 0]], axis=-1)

    def tendon_force(self, l: jax.Array, u: jax.Array) -> jax.Array:
        """Force along each tendon [T] N (positive pushes its ends apart) at lengths l [T] m, ctrl u [nu]."""
        F = -self.k * (l - jnp.clip(l, self.spring[:, 0], self.spring[:, 1]))
        uc = jnp.where(self.ctrl_limited, jnp.clip(u, self.ctrl_lo, self.ctrl_hi), u)
        F = F.at[self.act_tendon].add(self.gain * uc)

        def stop(dist):  # an end stop's row, active below its range
            return jnp.where(self.limited, _soft_rest_force(dist, self.kref, self.solimp, self.invweight), 0.0)

        return F + stop(l - self.range[:, 0]) - stop(self.range[:, 1] - l)

    def potential(self, pos: jax.Array, quat: jax.Array, car: jax.Array) -> jax.Array:
        """Gravity's potential [] J of the struts at frames pos, quat and the carriages at COMs car."""
        com = pos + _quat_rotate(quat, self.strut_ipos)
        return -(jnp.sum(self.strut_mass * (com @ self.gravity)) + jnp.sum(self.car_mass * (car @ self.gravity)))

    def segment_ends(self, pos: jax.Array, quat: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Ends (a, b), each [C, 2, 3] m, of the contact pairs' two capsule axes at strut frames pos, quat."""
        end = lambda e: pos[self.geom_strut] + _quat_rotate(quat[self.geom_strut], e)  # noqa: E731
        return end(self.cap_a), end(self.cap_b)

    def gaps(self, pos: jax.Array, quat: jax.Array) -> jax.Array:
        """Surface gaps [C] m of the contact pairs (negative: interpenetrating) at strut frames pos, quat."""
        a, b = self.segment_ends(pos, quat)
        return segment_distance(a[:, 0], b[:, 0], a[:, 1], b[:, 1], xp=jnp) - self.cap_r

    def contact_force(self, gap: jax.Array) -> jax.Array:
        """Frictionless contact force [C] N (positive pushes the pair apart) at surface gaps [C] m."""
        return _soft_rest_force(gap, self.c_kref, self.c_solimp, self.c_invweight)

    def residual(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Reduced rest force [nk] (N, N m) at qpos [nq] under ctrl u [nu] (MPa for the tower).

        The gradient of (gravity's potential - F . l) over the tangent x at 0 with the tendon forces F held
        at q: one pullback of (potential, lengths), so the lengths are computed once.
        """
        def pot_len(x):
            q = self.integrate(qpos, x)
            pos, quat, car = self.frames(q)
            return self.potential(pos, quat, car), self._lengths(self._sites(pos, quat)), self.gaps(pos, quat)

        (pot, l, gap), pull = jax.vjp(pot_len, jnp.zeros(self.nk, qpos.dtype))
        return pull((jnp.ones_like(pot), -self.tendon_force(l, u), -self.contact_force(gap)))[0]


def _pair_params(m: mujoco.MjModel, pairs: np.ndarray):
    """(condim [C], solref [C, 2], solimp [C, 5], margin and gap [C, 2]) of geom pairs [C, 2]: an explicit
    ``<pair>``'s own, else the geoms' (which must agree: mixing rules are not modelled)."""
    explicit = {tuple(sorted((int(a), int(b)))): i for i, (a, b) in enumerate(zip(m.pair_geom1, m.pair_geom2))}
    out = []
    for g1, g2 in np.asarray(pairs, int).reshape(-1, 2):
        i = explicit.get(tuple(sorted((int(g1), int(g2)))))
        if i is not None:
            out.append((m.pair_dim[i], m.pair_solref[i], m.pair_solimp[i], (m.pair_margin[i], m.pair_gap[i])))
            continue
        if (m.geom_priority[g1] != m.geom_priority[g2] or np.any(m.geom_solref[g1] != m.geom_solref[g2])
                or np.any(m.geom_solimp[g1] != m.geom_solimp[g2]) or m.geom_condim[g1] != m.geom_condim[g2]):
            raise ValueError("closed-form statics: contact margins, gaps and mixed solver parameters are not modelled")
        out.append((m.geom_condim[g1], m.geom_solref[g1], m.geom_solimp[g1],
                    (m.geom_margin[g1] + m.geom_margin[g2], m.geom_gap[g1] + m.geom_gap[g2])))
    if not out:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 5)), np.zeros((0, 2))
    return tuple(np.array([o[k] for o in out], dtype=float if k else int) for k in range(4))
