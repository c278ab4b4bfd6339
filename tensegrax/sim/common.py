"""What every settle backend returns, and the input checks they share."""
from __future__ import annotations

import inspect

import numpy as np
from flax import struct

from .. import geometry as geo

#: Node sites of the top ring; the task-space point y is their centroid (see docs/model.md, "Task space").
TOP_NODES = tuple(range(36, 40))


_STRUTS = geo.build_topology().struts
#: Strut pairs [P, 2] that share no node: the pairs whose bodies could touch.
STRUT_PAIRS = np.array([(a, b) for a in range(len(_STRUTS)) for b in range(a + 1, len(_STRUTS))
                        if not set(_STRUTS[a]) & set(_STRUTS[b])])
_PAIR_ENDS = _STRUTS[STRUT_PAIRS]  # [P, 2 struts, 2 ends] node indices


def segment_distance(p1, q1, p2, q2, xp=np):
    """Exact distance [...] between segments p1-q1 and p2-q2 (points [..., 3]; numpy or jax.numpy as xp).

    Clamped closest points of the two lines (Ericson, Real-Time Collision Detection, 5.1.9); segments of
    nonzero length.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    den = a * e - b * b
    par = den <= 1e-12 * a * e  # parallel: any s; take s = 0
    s = xp.where(par, 0.0, xp.clip((b * f - c * e) / xp.where(par, 1.0, den), 0.0, 1.0))
    t_raw = (b * s + f) / e
    s = xp.where(t_raw < 0, xp.clip(-c / a, 0.0, 1.0), xp.where(t_raw > 1, xp.clip((b - c) / a, 0.0, 1.0), s))
    t = xp.clip(t_raw, 0.0, 1.0)
    gap = p1 + s[..., None] * d1 - p2 - t[..., None] * d2
    return xp.sqrt((gap * gap).sum(-1))


def strut_radius_of(model) -> float:
    """Strut capsule radius [m] of a compiled MjModel (its geom "g00")."""
    import mujoco

    return float(model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "g00"), 0])


def strut_clearance(nodes, strut_radius: float, xp=np):
    """Surface gap [...] m between the two closest struts of nodes [..., 40, 3] (capsules of strut_radius).

    Negative: two struts overlap. With strut contact they press on each other and overlap by the soft
    contact's depth (< ``PENETRATION_TOL``); a contact-free model lets them pass through each other
    (the committed asset has contact; ``assets.without_strut_contact`` removes it for comparisons).
    """
    end = lambda k, j: nodes[..., _PAIR_ENDS[:, k, j], :]  # noqa: E731  [..., P, 3]
    d = segment_distance(end(0, 0), end(0, 1), end(1, 0), end(1, 1), xp=xp)
    return d.min(-1) - 2.0 * strut_radius


def tip_of(nodes):
    """Task-space point y [..., 3] m: centroid of the top-ring nodes of nodes [..., 40, 3] (numpy or jax)."""
    return nodes[..., list(TOP_NODES), :].mean(axis=-2)


@struct.dataclass
class Equilibrium:
    """Static equilibria of a batch. Shapes for batch B.

    tip: [B, 3] m, centroid of the top ring nodes (task space y).
    nodes: [B, 40, 3] m.
    cylinder_length: [B, 40] m.
    converged: [B] bool; the residual is below tolerance and the equilibrium is stable.
    residual: [B] max |generalised force| at the returned state, N or N m.
    iterations: [B] solver iterations (Newton steps or integration steps, by backend).
    clearance: [B] m, surface gap between the two closest struts (:func:`strut_clearance`). With strut
      contact (the committed asset) two struts that press on each other overlap by MuJoCo's soft-contact
      depth, ~0.1 mm; below ``-PENETRATION_TOL`` they interpenetrate (only a contact-free model lets them).
    contact_force: [B] N, the largest strut-strut contact force (0: no two struts touch, or no contact).
    """

    tip: np.ndarray
    nodes: np.ndarray
    cylinder_length: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    clearance: np.ndarray
    contact_force: np.ndarray


#: An overlap of two struts deeper than this [m] is interpenetration, not the soft contact's small depth.
PENETRATION_TOL = 5e-4


def actuator_bounds(p: geo.TowerParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel actuator (valve) range [40] MPa, in cylinder order."""
    p = p or geo.TowerParams()
    lo, hi = p.actuator_range
    return np.full(geo.N_CYL, lo, float), np.full(geo.N_CYL, hi, float)


#: How far outside [lo, hi] a pressure may lie and still count as the bound [MPa] (1 Pa; float32 rounding).
RANGE_TOL = 1e-6


def takes_starts(settler) -> bool:
    """Whether ``settler.settle`` starts from given poses (``qpos0``: C MuJoCo and MJX)."""
    return "qpos0" in inspect.signature(settler.settle).parameters


def validate_starts(qpos0, B: int, nq: int, dtype=float) -> np.ndarray:
    """A settle's starts: [nq] for every sample or [B, nq] one a sample, finite real numbers; returns [B, nq]
    of ``dtype`` (float64 by default; the MJX settle asks for its float32, which spares a large batch a
    float64 copy)."""
    q0 = np.asarray(qpos0)
    if q0.dtype.kind not in "biuf" or q0.shape not in ((nq,), (B, nq)) or not np.all(np.isfinite(q0)):
        raise bad_starts(q0.shape, B, nq)
    return np.broadcast_to(q0.astype(dtype, copy=False), (B, nq))


def bad_starts(shape, B: int, nq: int) -> ValueError:
    """The one-line error of starts that :func:`validate_starts` (or a settler's own check) refuses."""
    return ValueError(f"qpos0 must be finite, of shape [{nq}] or [{B}, {nq}]; got shape {tuple(shape)}")


def validate_pressures(u, lo: np.ndarray, hi: np.ndarray, clip: bool = False) -> np.ndarray:
    """Check a pressure batch; returns float64 [B, 40] (a single [40] vector becomes [1, 40]).

    Raises ValueError naming the offending rows/channels for a wrong shape, NaN/inf, or values outside
    [lo, hi]; with ``clip=True`` out-of-range values are clipped instead (NaN/inf still raise). Values
    within ``RANGE_TOL`` (1 Pa) outside a bound count as on it and are clipped onto it: a float32 bound
    (0.6 as float32 is 0.6 + 2.4e-8) is the bound, not an error.
    """
    if np.iscomplexobj(u):  # float() would drop the imaginary part without a word
        raise ValueError("pressures must be real numbers (MPa); got complex values")
    u = np.asarray(u)
    if u.dtype.kind not in "biuf":
        raise ValueError(f"pressures must be real numbers (MPa); got an array of {u.dtype}")
    u = u.astype(float)
    if u.ndim == 1:
        u = u[None]
    if u.ndim != 2 or u.shape[1] != lo.shape[0]:
        raise ValueError(f"pressures must have shape [B, {lo.shape[0]}] (MPa); got {u.shape}")
    if u.shape[0] == 0:
        raise ValueError("pressure batch is empty")
    bad = ~np.isfinite(u)
    if bad.any():
        rows, cols = np.nonzero(bad)
        raise ValueError(f"non-finite pressures at (row, channel) {_pairs(rows, cols)}")
    out = (u < lo - RANGE_TOL) | (u > hi + RANGE_TOL)
    if out.any():
        if clip:
            return np.clip(u, lo, hi)
        rows, cols = np.nonzero(out)
        raise ValueError(
            f"pressures outside the actuator range at (row, channel) {_pairs(rows, cols)}; "
            f"range per channel is [{lo.min():g}, {hi.max():g}] MPa (pass clip=True to clip)"
        )
    return np.clip(u, lo, hi)


def _pairs(rows, cols, n: int = 8) -> str:
    pairs = [f"({r}, {c})" for r, c in zip(rows[:n], cols[:n])]
    more = f" and {len(rows) - n} more" if len(rows) > n else ""
    return ", ".join(pairs) + more


def stiffness_pattern(m, contact_pairs, dofs) -> np.ndarray:
    """Structural sparsity [k, k] of the rest force's Jacobian over the dofs ``dofs`` [k] of MjModel m.

    Two dofs couple only if they move the same kinematic tree (a strut and, for base struts, its slider),
    trees that share a tendon, or trees with geoms in one of ``contact_pairs`` [C, 2] (geom ids)."""
    import mujoco

    body = m.body_rootid[m.dof_bodyid[np.asarray(dofs)]]
    coupled = np.eye(m.nbody, dtype=bool)
    for t in range(m.ntendon):
        adr, num = m.tendon_adr[t], m.tendon_num[t]
        bodies = [int(m.body_rootid[m.site_bodyid[m.wrap_objid[w]]]) for w in range(adr, adr + num)
                  if m.wrap_type[w] == mujoco.mjtWrap.mjWRAP_SITE]
        coupled[np.ix_(bodies, bodies)] = True
    for g1, g2 in np.asarray(contact_pairs, int).reshape(-1, 2):
        a, b = m.body_rootid[m.geom_bodyid[g1]], m.body_rootid[m.geom_bodyid[g2]]
        coupled[a, b] = coupled[b, a] = True
    return coupled[np.ix_(body, body)]


def candidate_contact_pairs(m) -> np.ndarray:
    """Geom pairs [C, 2] that C MuJoCo may collide, or a superset: the explicit ``<pair>``s and every pair of
    geoms on different bodies that contype/conaffinity let collide (parent, weld and ``<exclude>`` filters
    only remove pairs, so leaving them out errs on the safe side); none with contact disabled."""
    import mujoco

    if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return np.zeros((0, 2), int)
    pairs = [(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2)]
    ct, ca, body = m.geom_contype, m.geom_conaffinity, m.geom_bodyid
    pairs += [(a, b) for a in range(m.ngeom) for b in range(a + 1, m.ngeom)
              if body[a] != body[b] and ((ct[a] & ca[b]) or (ct[b] & ca[a]))]
    return np.array(pairs, int).reshape(-1, 2)


def colour_columns(pattern: np.ndarray) -> np.ndarray:
    """Greedy colouring so that no row has nonzeros in two columns of one colour."""
    n = pattern.shape[1]
    color = -np.ones(n, int)
    for j in range(n):
        rows = pattern[:, j]
        used = {color[k] for k in range(j) if (pattern[rows, k]).any()}
        c = 0
        while c in used:
            c += 1
        color[j] = c
    return color


def joint_addresses(m) -> dict:
    """The qpos and dof addresses of an ``MjModel``'s joints (numpy): ``slide_q``, ``slide_v`` [ns];
    ``ball_q`` [nb, 4] (the quaternions), ``ball_v`` [nb, 3]; ``spin`` [nb], each ball's dof about its strut."""
    import mujoco

    slide_q, slide_v, ball_q, ball_v, spin = [], [], [], [], []
    for j in range(m.njnt):
        qa, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            slide_q.append(qa)
            slide_v.append(va)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            ball_q.append(range(qa, qa + 4))
            ball_v.append(range(va, va + 3))
            spin.append(va + 2)
        else:  # pragma: no cover - the asset only has slides and balls
            raise ValueError(f"unsupported joint type {m.jnt_type[j]}")
    return {"slide_q": np.array(slide_q, int), "slide_v": np.array(slide_v, int),
            "ball_q": np.array(ball_q, int).reshape(-1, 4), "ball_v": np.array(ball_v, int).reshape(-1, 3),
            "spin": np.array(spin, int)}
