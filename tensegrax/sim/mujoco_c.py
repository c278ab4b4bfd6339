"""C-MuJoCo settle: a static Newton solve on MuJoCo's own force evaluation, one MjData per thread.

Why Newton and not dynamic settling: the tower's softest modes (sway, ~1 N/m at the tip) are five
orders of magnitude softer than its cables, so damped time stepping needs >10^4 steps (measured:
10-20k steps of 0.5 ms, 0.6-1.2 s of CPU per equilibrium). The equilibrium is a root of the
generalised force at rest, ``r(q) = qfrc_inverse(q, v=0, a=0) - qfrc_actuator(q, u)``
(gravity, tendon springs, cylinder pulls and the soft end-stop constraints, all from ``mj_inverse``);
Newton with finite-difference Jacobians of that force finds it in ~10-20 iterations; they are taken one
colour of the stiffness' structural sparsity at a time (41 force evaluations, not ``mjd_inverseFD``'s 113).
The strut-spin dofs (no stiffness) are left out of the linear solves, a trust region and
backtracking keep large moves safe, and the final tangent stiffness must be positive (apart from the 20 spin modes) for a
sample to count as converged: unstable equilibria are flagged, never returned as good.
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import os
import threading

import mujoco
import numpy as np
import scipy.linalg

from .. import assets
from .. import geometry as geo
from ..checks import check_int, check_number
from .common import (Equilibrium, candidate_contact_pairs, colour_columns, stiffness_pattern, strut_clearance,
                     strut_radius_of, tip_of, validate_pressures, validate_starts)

JACOBIANS = ("auto", "coloured", "mujoco")
#: "auto" takes the coloured Jacobian up to this many threads (its Python loop holds the GIL between MuJoCo calls)
COLOURED_MAX_THREADS = 2
FD_EPS = 1e-7  # the forward-difference step of both Jacobians


class MujocoSettler:
    """Batched static equilibria with C MuJoCo.

    Args:
      xml: MJCF text (default: the committed asset).
      nthread: worker threads (default: all cores).
      tol: converged when max |r| < tol [N or N m].
      max_iter: Newton iteration budget per sample (MJX's default, 150: the hardest contact bends need
        ~140 from the reference pose; a sample stops as soon as it has converged).
      jacobian: how the tangent stiffness is taken, by forward differences of step ``FD_EPS`` either way:
        "coloured" perturbs at once all dofs of one colour of the stiffness' structural
        sparsity (``common.stiffness_pattern``: 40 colours of the 92 non-spin dofs, 41 force
        evaluations), "mujoco" calls ``mjd_inverseFD`` (each of the 112 dofs, 113 evaluations). The two
        give the same matrix up to round-off. "auto" (default): coloured on up to ``COLOURED_MAX_THREADS``
        threads, where it halves a settle's time (BENCHMARKS), else mjd_inverseFD, whose one C call a
        Jacobian holds no lock.
    """

    #: ``settle`` takes a start (``qpos0``), one a sample: refinement warm-starts from the last equilibrium
    warm_starts = True

    def __init__(self, xml: str | None = None, nthread: int | None = None, tol: float = 1e-6,
                 max_iter: int = 150, max_step: float = 0.05, jacobian: str = "auto"):
        check_int("max_iter", max_iter)
        if jacobian not in JACOBIANS:
            raise ValueError(f"jacobian must be one of {JACOBIANS}; got {jacobian!r}")
        check_number("tol", tol, above=0)
        check_number("max_step", max_step, above=0)
        self.xml = xml or assets.model_xml()
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.nthread = nthread or os.cpu_count() or 1
        self.jacobian = jacobian if jacobian != "auto" else \
            ("coloured" if self.nthread <= COLOURED_MAX_THREADS else "mujoco")
        self.tol, self.max_iter, self.max_step = tol, max_iter, max_step
        m = self.model
        self.strut_radius = strut_radius_of(m)
        self.contact = assets.has_contact(m)  # strut-strut contact on (the committed asset)
        # Where no two struts touch, the contact-free model has the same residual nearby and a cheaper
        # finite-difference Jacobian (no collision pass in each of its force evaluations).
        self._free = _contact_free(m) if self.contact else None
        self.site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"n{i:02d}") for i in range(geo.N_NODES)])
        self.cyl_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, f"cyl{i:02d}") for i in range(geo.N_CYL)])
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        self.qpos_ref = d.qpos.copy()
        self.ctrl_lo = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_hi = m.actuator_ctrlrange[:, 1].copy()
        self._local = threading.local()
        # Strut spin: the third (local z = strut axis) dof of every ball joint carries no stiffness.
        spin = [m.jnt_dofadr[j] + 2 for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL]
        assert len(spin) == geo.N_STRUTS
        self.keep = np.setdiff1d(np.arange(m.nv), spin)
        # One forward difference a colour: no force row depends on two dofs of one colour, so each column
        # is read off its colour's difference at the rows where the pattern allows it (a superset of the
        # pairs MuJoCo collides keeps the pattern safe).
        self._pattern = stiffness_pattern(m, candidate_contact_pairs(m), self.keep)
        self._color = colour_columns(self._pattern)
        self._fd_steps = np.zeros((int(self._color.max()) + 1, m.nv))
        self._fd_steps[self._color, self.keep] = FD_EPS
        # At the start pose the residual and its stiffness are affine in the pressures (the pose fixes
        # tendon lengths and moment arms; actuator force = gain * ctrl), so every sample's first
        # Jacobian, K(u) = K0 + sum_c u_c Kc, comes from 41 precomputed ones, and the MJX settle's
        # start residual, r(u) = r0 + sum_c u_c Rc, needs no trace of its own.
        K = np.zeros((m.nv, m.nv))

        def at_reference(ctrl):  # (reduced residual [nk], tangent stiffness [nk, nk]) at the start pose
            d.qpos[:] = self.qpos_ref
            d.ctrl[:] = ctrl
            r = self.residual(d)[self.keep].copy()
            return r, self.tangent_stiffness(d, K)

        # Probe with a pressure inside the control range (MuJoCo clamps ctrl to ctrlrange).
        probe = 0.5 * (self.ctrl_lo + self.ctrl_hi)
        self._r0, self._K0 = at_reference(np.zeros(m.nu))
        per_c = [at_reference(probe[c] * np.eye(m.nu)[c]) for c in range(m.nu)]
        self._Rc = np.stack([(r - self._r0) / probe[c] for c, (r, _) in enumerate(per_c)])
        self._Kc = np.stack([(k - self._K0) / probe[c] for c, (_, k) in enumerate(per_c)])

    def reference_linearisation(self) -> dict:
        """The residual and tangent stiffness at the start pose, affine in the pressures (float64):
        r(u) = r0 + u @ Rc [nk], K(u) = K0 + sum_c u_c Kc[c] [nk, nk]; keys r0, Rc, K0, Kc (copies)."""
        return {"r0": self._r0.copy(), "Rc": self._Rc.copy(), "K0": self._K0.copy(), "Kc": self._Kc.copy()}

    def tangent_stiffness(self, d: mujoco.MjData, K: np.ndarray) -> np.ndarray:
        """Symmetrised d r / d q [nk, nk] at d.qpos without the spin dofs (K: [nv, nv] scratch for ``mjd_inverseFD``).

        d's contacts must be those of d.qpos (a residual evaluated there): with none, the contact-free
        model's Jacobian is taken, which is the same there. d is left holding its own qpos' residual."""
        m = self.model
        if self._free is not None and d.ncon == 0:
            m, df = self._free, self._free_data()
            df.qpos[:], df.ctrl[:] = d.qpos, d.ctrl
            d = df
        if self.jacobian == "mujoco":
            mujoco.mjd_inverseFD(m, d, FD_EPS, True, K, None, None, None, None, None, None)
            A = K[np.ix_(self.keep, self.keep)]
        else:
            A = self._coloured_jacobian(m, d)
        return 0.5 * (A + A.T)

    def _coloured_jacobian(self, m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
        """d r_i / d q_j [nk, nk] by forward differences of the force, one a colour (row i: perturbed dof)."""
        q0 = d.qpos.copy()
        f0 = _force(m, d).copy()
        diff = np.empty((len(self._fd_steps), m.nv))
        for c, step in enumerate(self._fd_steps):
            d.qpos[:] = q0
            mujoco.mj_integratePos(m, d.qpos, step, 1.0)
            diff[c] = _force(m, d)
        d.qpos[:] = q0
        _force(m, d)
        diff = (diff - f0) / FD_EPS
        return diff[:, self.keep][self._color] * self._pattern

    def _data(self) -> mujoco.MjData:
        d = getattr(self._local, "d", None)
        if d is None:
            d = self._local.d = mujoco.MjData(self.model)
            self._local.K = np.zeros((self.model.nv, self.model.nv))
        return d

    def _free_data(self) -> mujoco.MjData:
        d = getattr(self._local, "dfree", None)
        if d is None:
            d = self._local.dfree = mujoco.MjData(self._free)
        return d

    def residual(self, d: mujoco.MjData) -> np.ndarray:
        """Generalised force [nv] needed to hold d.qpos at rest (0 at equilibrium)."""
        return _force(self.model, d)

    def _solve_one(self, u: np.ndarray, qpos0: np.ndarray):
        m, d = self.model, self._data()
        K = self._local.K
        keep = self.keep
        d.qpos[:] = qpos0
        d.ctrl[:] = u
        r = self.residual(d)
        res = np.abs(r[keep]).max()
        A, lu, fresh = None, None, False
        if np.array_equal(qpos0, self.qpos_ref):
            A = self._K0 + np.tensordot(u, self._Kc, axes=1)
            lu, fresh = scipy.linalg.lu_factor(A, check_finite=False), True
        it = 0
        while res >= self.tol and it < self.max_iter:
            it += 1
            if lu is None:  # (re)linearise; otherwise reuse the last Jacobian (chord Newton)
                A = self.tangent_stiffness(d, K)
                lu, fresh = scipy.linalg.lu_factor(A, check_finite=False), True
            dq = np.zeros(m.nv)
            dq[keep] = -scipy.linalg.lu_solve(lu, r[keep], check_finite=False)
            s = np.abs(dq).max()
            if not np.isfinite(s):
                break
            if s > self.max_step:
                dq *= self.max_step / s
            q_old = d.qpos.copy()
            alpha, accepted = 1.0, False
            n_old = np.linalg.norm(r[keep])
            for _ in range(8):
                d.qpos[:] = q_old
                mujoco.mj_integratePos(m, d.qpos, dq, alpha)
                r_new = self.residual(d)
                if np.linalg.norm(r_new[keep]) < n_old:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                d.qpos[:] = q_old
                r_new, lu = self.residual(d), None  # relinearise here next
                if fresh:  # no descent even with a fresh Jacobian: small gradient-like step
                    g = np.zeros(m.nv)
                    g[keep] = -r[keep] / (np.abs(np.diag(A)).max() + 1.0)
                    mujoco.mj_integratePos(m, d.qpos, g, 1.0)
                    r_new = self.residual(d)
            elif np.linalg.norm(r_new[keep]) > 0.25 * n_old or alpha < 1.0:
                lu = None  # slow progress: fresh Jacobian next time
            else:
                fresh = False
            r = r_new
            res = np.abs(r[keep]).max()
        # Stability: the tangent stiffness of the last linearisation (a few chord steps from the
        # solution, or at it) must be positive definite; a fresh one is taken if none exists.
        if res < self.tol:
            if A is None:
                stable = self._stable(d, K)
            else:
                try:
                    np.linalg.cholesky(A)
                    stable = True
                except np.linalg.LinAlgError:
                    stable = self._stable(d, K)  # decide at the solution itself
        else:
            stable = False
        self.residual(d)  # kinematics, contacts and their forces at the returned state
        nodes = d.site_xpos[self.site_ids].copy()
        return nodes, d.ten_length[self.cyl_ids].copy(), stable, float(res), it, d.qpos.copy(), _contact_force(d)

    def _stable(self, d, K) -> bool:
        return bool(np.linalg.eigvalsh(self.tangent_stiffness(d, K))[0] > 0.0)

    def settle(self, u, clip: bool = False, qpos0: np.ndarray | None = None, return_qpos: bool = False):
        """Settle pressures u: [B, 40] MPa. Returns :class:`Equilibrium`.

        qpos0: the start, [nq] for every sample or [B, nq] one a sample (a warm start from a nearby
        equilibrium); default the reference pose.
        """
        u = validate_pressures(u, self.ctrl_lo, self.ctrl_hi, clip=clip)
        B = u.shape[0]
        q0 = validate_starts(self.qpos_ref if qpos0 is None else qpos0, B, self.model.nq)
        if self.nthread == 1 or B == 1:
            outs = [self._solve_one(u[i], q0[i]) for i in range(B)]
        else:
            with cf.ThreadPoolExecutor(self.nthread) as ex:
                outs = list(ex.map(lambda i: self._solve_one(u[i], q0[i]), range(B)))
        nodes = np.stack([o[0] for o in outs])
        eq = Equilibrium(
            tip=tip_of(nodes),
            nodes=nodes,
            cylinder_length=np.stack([o[1] for o in outs]),
            converged=np.array([o[2] for o in outs]),
            residual=np.array([o[3] for o in outs]),
            iterations=np.array([o[4] for o in outs]),
            clearance=strut_clearance(nodes, self.strut_radius),
            contact_force=np.array([o[6] for o in outs]),
        )
        if return_qpos:
            return eq, np.stack([o[5] for o in outs])
        return eq


def _force(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """Generalised force [nv] needed to hold d.qpos of model m at rest: qfrc_inverse(v = 0, a = 0) - qfrc_actuator."""
    d.qvel[:] = 0
    d.qacc[:] = 0
    mujoco.mj_inverse(m, d)
    mujoco.mj_fwdActuation(m, d)
    return d.qfrc_inverse - d.qfrc_actuator


def _contact_free(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of m with contacts disabled."""
    free = copy.deepcopy(m)
    free.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return free


def _contact_force(d: mujoco.MjData) -> float:
    """Largest normal force [N] of d's contacts after ``mj_inverse`` (0 without contacts)."""
    if d.ncon == 0:
        return 0.0
    adr = d.contact.efc_address[: d.ncon]
    return float(np.max(d.efc_force[adr[adr >= 0]], initial=0.0))
