"""Evaluation: workspace coverage of tip clouds (Fig. 4), feedforward IK (Fig. 5), null space (Figs. 6-7).

Pure functions over numpy arrays, a model and a robot. Tip clouds are y [N, 3] m in the robot base frame
(z up, the tower axis through the origin).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .checks import check_int
from .sim.common import PENETRATION_TOL

VOXEL = 0.03  # m; default voxel edge for coverage
SUPPORT_RADIUS = 0.05  # m; default neighbourhood of an IK target for target_support


#: bits of a voxel index per axis in a packed voxel key (indices within +-2^20: tips within ~31 km at 3 cm)
_KEY_BITS = 21


def _keys(y: np.ndarray, voxel: float) -> np.ndarray:
    """The voxels of edge ``voxel`` [m] holding finite tips of y [N, d <= 3] m: sorted unique int64 keys, the d
    indices packed ``_KEY_BITS`` bits each (one 1-D ``np.unique``, ~5x faster than unique rows on 40,000 tips)."""
    y = np.asarray(y, float)
    if y.ndim != 2 or not 1 <= y.shape[1] <= 3:
        raise ValueError(f"tips must be [N, 1..3] coordinates; got shape {y.shape}")
    y = y[np.all(np.isfinite(y), axis=1)]
    half = 1 << (_KEY_BITS - 1)
    k = np.floor(y / voxel).astype(np.int64) + half
    if k.size and (k.min() < 0 or k.max() >= 2 * half):
        raise ValueError(f"tips must lie within {half * voxel:.3g} m of the origin for {voxel} m voxels")
    return np.unique(sum(k[:, i] << (_KEY_BITS * i) for i in range(k.shape[1])))


def occupied_voxels(y, voxel: float = VOXEL) -> int:
    """Number of voxels of edge ``voxel`` [m] holding at least one finite tip of y [N, 3] m."""
    return int(len(_keys(y, voxel)))


def radial(y) -> np.ndarray:
    """Distance [N] m of tips y [N, 3] m from the tower axis (the base frame's z axis)."""
    y = np.asarray(y, float)
    return np.hypot(y[:, 0], y[:, 1])


def shell_points(ref_y, frac: float = 0.75, azimuth_bins: int = 16) -> np.ndarray:
    """Mask [N] of the reference tips in the outer shell: radial distance >= ``frac`` x the largest one
    within the same azimuth sector (``azimuth_bins`` sectors), i.e. the periphery of the workspace."""
    ref_y = np.asarray(ref_y, float)
    r = radial(ref_y)
    sec = np.floor((np.arctan2(ref_y[:, 1], ref_y[:, 0]) + np.pi) / (2 * np.pi) * azimuth_bins).astype(int)
    sec = np.clip(sec, 0, azimuth_bins - 1)
    rmax = np.zeros(azimuth_bins)
    np.maximum.at(rmax, sec, r)
    return r >= frac * rmax[sec]


def coverage(y, ref_y, voxel: float = VOXEL, ref_mask=None) -> float:
    """Fraction of the reference set's voxels (of ``ref_y[ref_mask]``) that tips y [N, 3] m occupy."""
    ref = np.asarray(ref_y, float)
    if ref_mask is not None:
        ref = ref[np.asarray(ref_mask, bool)]
    rk = _keys(ref, voxel)
    if len(rk) == 0:
        raise ValueError("reference set is empty")
    yk = _keys(y, voxel)
    if len(yk) == 0:
        return 0.0
    return float(len(np.intersect1d(rk, yk, assume_unique=True)) / len(rk))


def target_support(y, targets, radius: float = SUPPORT_RADIUS) -> np.ndarray:
    """Number [K] of finite tips of y [N, 3] m within ``radius`` [m] of each target [K, 3] m: how densely a
    dataset samples the workspace around each IK target (a model is least constrained where this is small)."""
    y = np.asarray(y, float)
    y = y[np.all(np.isfinite(y), axis=1)]
    t = np.asarray(targets, float)
    if t.ndim != 2 or t.shape[1] != 3 or y.ndim != 2 or y.shape[1] != 3:
        raise ValueError(f"expected y [N, 3] and targets [K, 3], got {y.shape} and {t.shape}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0 m, got {radius}")
    from scipy.spatial import cKDTree

    return np.asarray(cKDTree(y).query_ball_point(t, radius, return_length=True), np.int64).reshape(len(t))


# ------------------------------------------------------------------------------ reference reachable set
def cylinder_azimuths(nodes, cylinders) -> np.ndarray:
    """Azimuth [40] rad of each cylinder's midpoint about the tower axis; nodes [40, 3] m, cylinders [40, 2]."""
    mid = 0.5 * (nodes[cylinders[:, 0]] + nodes[cylinders[:, 1]])
    return np.arctan2(mid[:, 1], mid[:, 0])


def coordinated_pressures(phi, amp, bounds, az, sharp: float = 3.0) -> np.ndarray:
    """Pressures [K, 40] MPa that bend towards azimuth phi [K] rad with amplitude amp [K] in [0, 1].

    Cylinder c gets mid + amp * half-range * clip(sharp * cos(az_c - phi), -1, 1): the cylinders on
    one side pull harder, the opposite side relaxes (a smooth bang-bang pattern; cylinders pull).
    """
    lo, hi = (np.asarray(b, float) for b in bounds)
    w = np.clip(sharp * np.cos(az[None] - np.asarray(phi, float)[:, None]), -1.0, 1.0)
    return 0.5 * (lo + hi) + np.asarray(amp, float)[:, None] * 0.5 * (hi - lo) * w


@dataclasses.dataclass(frozen=True)
class ReferenceSet:
    """Reachable tips built without the learner: y [N, 3] m, u [N, 40] MPa, kind [N] (0 random, 1 coordinated)."""

    y: np.ndarray
    u: np.ndarray
    kind: np.ndarray

    @property
    def shell(self) -> np.ndarray:
        return shell_points(self.y)


def reference_inputs(bounds, az, rng, n_random: int = 2000, n_azimuth: int = 32, n_amp: int = 8,
                     sharp=(1.0, 3.0)):
    """The reference set's pressures: ``n_random`` dense random paper-range samples, then coordinated
    bends (every azimuth, amplitudes up to the box edge, two pattern sharpnesses) that reach the
    periphery random samples rarely reach. Returns (u [N, 40] MPa, kind [N]: 0 random, 1 coordinated)."""
    lo, hi = (np.asarray(b, float) for b in bounds)
    u_r = rng.uniform(lo, hi, size=(n_random, lo.shape[0]))
    phi, amp = np.meshgrid(np.linspace(-np.pi, np.pi, n_azimuth, endpoint=False), np.linspace(1.0 / n_amp, 1.0, n_amp))
    u_c = np.concatenate([coordinated_pressures(phi.ravel(), amp.ravel(), (lo, hi), az, s) for s in sharp])
    return np.concatenate([u_r, u_c]), np.r_[np.zeros(len(u_r), int), np.ones(len(u_c), int)]


def reference_set(settler, bounds, az, rng, n_random: int = 2000, n_azimuth: int = 32, n_amp: int = 8,
                  sharp=(1.0, 3.0)) -> ReferenceSet:
    """:func:`reference_inputs` settled in one call; only converged equilibria are kept.
    ``settler.settle(u) -> Equilibrium``."""
    u, kind = reference_inputs(bounds, az, rng, n_random, n_azimuth, n_amp, sharp)
    eq = settler.settle(u)
    ok = np.asarray(eq.converged)
    return ReferenceSet(y=np.asarray(eq.tip)[ok], u=u[ok], kind=kind[ok])


# ------------------------------------------------------------------------------ feedforward IK (Fig. 5)
#: the report's IK targets near the axis and near the rim (the paper's 16)
N_CENTRE = N_PERIPHERY = 8


def ik_targets(ref: ReferenceSet, n_centre: int = N_CENTRE, n_periphery: int = N_PERIPHERY, centre_frac: float = 0.3,
               periphery_frac: float = 0.85):
    """Targets like the paper's 16: ``n_centre`` near the axis and ``n_periphery`` near the rim, one per
    azimuth sector, each a reachable tip of the reference set (the one whose radial distance is nearest
    to ``frac`` x the sector's largest). Returns (targets [T, 3] m, u that reached them [T, 40], periphery [T])."""
    r = radial(ref.y)
    az = np.arctan2(ref.y[:, 1], ref.y[:, 0])
    ts, us, per = [], [], []
    for n, frac, flag in ((n_centre, centre_frac, False), (n_periphery, periphery_frac, True)):
        off = 0.0 if not flag else np.pi / n  # periphery sectors between the centre ones
        sec = np.floor(((az - off + np.pi) % (2 * np.pi)) / (2 * np.pi) * n).astype(int) % n
        for k in range(n):
            idx = np.nonzero(sec == k)[0]
            if len(idx) == 0:
                raise ValueError(f"reference set has no tips in azimuth sector {k} of {n}")
            i = idx[np.argmin(np.abs(r[idx] - frac * r[idx].max()))]
            ts.append(ref.y[i]), us.append(ref.u[i]), per.append(flag)
    return np.array(ts), np.array(us), np.array(per)


def ring_targets(ref: ReferenceSet, rng, n_rings: int = 6, per_ring: int = 8):
    """IK targets by distance from the axis: ``n_rings`` rings of equal width from the axis to the reference
    set's farthest tip, ``per_ring`` reachable reference tips drawn from each (all of a ring with fewer).
    Returns (rings [R, 2] m (inner, outer radius), targets [T, 3] m, ring index [T])."""
    r = radial(ref.y)
    edges = np.linspace(0.0, r.max() * (1 + 1e-9), n_rings + 1)
    ts, ks = [], []
    for k in range(n_rings):
        idx = np.flatnonzero((r >= edges[k]) & (r < edges[k + 1]))
        pick = rng.choice(idx, size=min(per_ring, len(idx)), replace=False) if len(idx) else idx
        ts.append(ref.y[pick]), ks.append(np.full(len(pick), k))
    return np.stack([edges[:-1], edges[1:]], axis=1), np.concatenate(ts), np.concatenate(ks)


def vae_inverse_fn(cfg, params, u_data, mask=None, n_samples: int = 100, project_steps: int = 0):
    """Feedforward IK: u = mu_u(y*, z*), z* ~ N(mean, cov) of the encoder means over a dataset (the paper's
    decoding), then ``project_steps`` steps onto the learned forward model's level set of y*
    (:func:`vae.project`; 0: the paper's decoding alone).

    Returns f(targets [T, 3] m, key) -> u [T, n_samples, 40] MPa. The decoding is compiled once per
    (configuration, samples, steps, target count) for every model: parameters and prior are arguments,
    not constants.
    """
    import jax.numpy as jnp

    from . import vae

    check_int("project_steps", project_steps, least=0)
    mean, cov = vae.fit_z_prior(cfg, params, jnp.asarray(u_data, jnp.float32), mask)
    return lambda targets, key: _decoder()(cfg, int(n_samples), int(project_steps), params, mean, cov,
                                           jnp.asarray(targets, jnp.float32), key)


def precompile_inverse(cfg, params, n_samples: int, project_steps: int, targets: int) -> None:
    """Compile, without running, the decoding :func:`vae_inverse_fn` runs for ``targets`` targets (any model of
    ``params``' configuration and shapes: a template does), so that the first IK of an evaluation starts at once."""
    import jax
    import jax.numpy as jnp

    d = cfg.n_z
    _decoder().lower(cfg, int(n_samples), int(project_steps), params, jnp.zeros(d, jnp.float32),
                     jnp.eye(d, dtype=jnp.float32), jnp.zeros((int(targets), cfg.n_y), jnp.float32),
                     jax.random.PRNGKey(0)).compile()


@functools.cache
def _decoder():
    """The jitted decoding of :func:`vae_inverse_fn` (built on first use: this module imports JAX lazily)."""
    import jax

    from . import vae

    def decode(cfg, n_samples, steps, params, mean, cov, targets, key):
        T = targets.shape[0]
        z = vae.sample_z(key, mean, cov, T * n_samples)
        y = jax.numpy.repeat(targets, n_samples, axis=0)
        u = vae.project(cfg, params, vae.inverse(cfg, params, y, z)[0], y, steps)
        return u.reshape(T, n_samples, -1)

    return jax.jit(decode, static_argnums=(0, 1, 2))


def feedforward_ik(inverse_fn, targets, settler, bounds, key) -> dict:
    """Decode, settle, compare (section V-B). inverse_fn(targets [T, 3], key) -> u [T, S, 40] MPa.

    Decoded pressures are clipped to the control box (the valves' range). Per target: the mean reached
    tip over the S settled samples, its error per axis and as a norm [mm], the mean per-sample error [mm],
    and the fraction of settled samples whose struts interpenetrate (overlap deeper than
    ``PENETRATION_TOL``, which only a contact-free model allows).
    """
    targets = np.asarray(targets, float)
    u = np.asarray(inverse_fn(targets, key), float)
    T, S, n = u.shape
    lo, hi = (np.asarray(b, float) for b in bounds)
    u = np.clip(u, lo, hi)
    eq = settler.settle(u.reshape(T * S, n))
    tip = np.where(np.asarray(eq.converged)[:, None], eq.tip, np.nan).reshape(T, S, 3)
    ok = np.all(np.isfinite(tip), axis=-1)
    n_ok = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):  # a target none of whose samples settled: NaN, no warning
        mean_tip = np.where(ok[..., None], tip, 0.0).sum(1) / n_ok[:, None]
        per_sample = 1e3 * np.linalg.norm(tip - targets[:, None], axis=-1)
        sample_err = np.where(ok, per_sample, 0.0).sum(1) / n_ok
    err = 1e3 * (mean_tip - targets)
    touch = (np.asarray(eq.clearance) < -PENETRATION_TOL).reshape(T, S) & ok
    return {"targets": targets, "mean_tip": mean_tip, "error_xyz_mm": err, "error_mm": np.linalg.norm(err, axis=1),
            "sample_error_mm": sample_err,
            "settled_fraction": ok.mean(axis=1), "interference_fraction": touch.sum(1) / np.maximum(n_ok, 1),
            "u": u}


def strut_interference(settler, u, rng, n: int = 512) -> dict:
    """Re-settle a sample of n rows of u [N, 40] MPa and report how often two struts interpenetrate or touch.

    With strut contact (the committed asset) struts that meet press on each other and overlap by the soft
    contact's ~0.1 mm; in a contact-free model they pass through each other. Returns sampled (rows
    re-settled), n (of them converged), fraction (of the converged whose overlap exceeds
    ``PENETRATION_TOL``), touching (fraction with a strut-strut contact force), the clearance's 1st / 50th
    percentiles [mm] and the largest contact force [N].
    """
    u = np.asarray(u, float)
    idx = rng.choice(len(u), size=min(n, len(u)), replace=False)
    eq = settler.settle(u[idx])
    ok = np.asarray(eq.converged)
    c, f = np.asarray(eq.clearance)[ok], np.asarray(eq.contact_force)[ok]
    stats = ((float(np.mean(c < -PENETRATION_TOL)), float(np.mean(f > 0)), float(1e3 * np.percentile(c, 1)),
              float(1e3 * np.median(c)), float(f.max())) if c.size
             else (float("nan"),) * 5)  # none converged: no statistics
    return {"sampled": int(len(idx)), "n": int(c.size),
            **dict(zip(("fraction", "touching", "clearance_p1_mm", "clearance_p50_mm", "contact_force_max_n"), stats))}


# ------------------------------------------------------------------------------ null space (Figs. 6, 7)
ACTIVE_KL = 0.1  # nats: a unit of z is active when its mean KL to N(0, 1) exceeds this


def active_units(kl_units, threshold: float = ACTIVE_KL) -> int:
    """Number of latent units with KL [d] (nats, a training epoch's mean) above ``threshold``."""
    return int((np.asarray(kl_units) > threshold).sum())


#: a null-space sweep keeps the tip when no converged tip is farther than this [mm] from the z = 0 one
NULL_DRIFT_MM = 10.0


@functools.cache
def _sweep_decoder():
    """The jitted decoding of :func:`null_space_sweeps`: the model's parameters are an argument, so every model
    of one configuration shares its program."""
    import jax

    from . import vae

    def decode(cfg, steps, params, y, z):
        return vae.project(cfg, params, vae.inverse(cfg, params, y, z)[0], y, steps)

    return jax.jit(decode, static_argnums=(0, 1))


def null_space_sweeps(cfg, params, target, settler, bounds, units, values=np.linspace(-3, 3, 13),
                      mid_nodes=None, project_steps: int = 0) -> list[dict]:
    """For each unit of ``units``: vary z[unit] over ``values`` with the other units at 0, decode at the fixed
    ``target`` [3] m (then ``project_steps`` steps onto the learned forward model's level set,
    :func:`vae.project`) and settle; every unit's postures in one batch.

    Returns a dict a unit: tips [V, 3], nodes [V, 40, 3], tip drift [mm] (largest distance of a converged
    tip from the v=0 one; NaN where none converged), the error of each tip from the target and the
    posture change [mm] (largest motion of the mid-body nodes ``mid_nodes`` relative to v=0).
    """
    import jax.numpy as jnp

    values, units = np.asarray(values, float), [int(k) for k in units]
    V = len(values)
    z = np.zeros((len(units) * V, cfg.n_z), np.float32)
    for j, k in enumerate(units):
        z[j * V:(j + 1) * V, k] = values
    rows = max(16, 1 << (len(z) - 1).bit_length())  # a power of two: a few shapes compiled once for every model
    zp = jnp.asarray(np.concatenate([z, np.zeros((rows - len(z), cfg.n_z), np.float32)]))
    y = jnp.asarray(np.broadcast_to(np.asarray(target, np.float32), (rows, cfg.n_y)))
    u = np.asarray(_sweep_decoder()(cfg, int(project_steps), params, y, zp), float)[:len(z)]
    lo, hi = (np.asarray(b, float) for b in bounds)
    u = np.clip(u, lo, hi)
    eq = settler.settle(u)
    i0 = int(np.argmin(np.abs(values)))
    out = []
    for j, k in enumerate(units):
        rows = slice(j * V, (j + 1) * V)
        ok, tips, nodes = np.asarray(eq.converged)[rows], np.asarray(eq.tip)[rows], np.asarray(eq.nodes)[rows]
        mid = np.arange(nodes.shape[1]) if mid_nodes is None else np.asarray(mid_nodes)
        d_tip = 1e3 * np.linalg.norm(tips - tips[i0], axis=-1)
        d_mid = 1e3 * np.linalg.norm(nodes[:, mid] - nodes[i0, mid], axis=-1).max(axis=1)
        worst = lambda d: float(d[ok].max()) if ok[i0] and ok.any() else float("nan")
        out.append({"unit": k, "values": values, "u": u[rows], "tips": tips, "nodes": nodes, "converged": ok,
                    "tip_drift_mm": worst(d_tip), "target_error_mm": 1e3 * np.linalg.norm(tips - target, axis=-1),
                    "posture_change_mm": worst(d_mid), "mid_motion_mm": d_mid})
    return out


def null_space_sweep(cfg, params, target, settler, bounds, unit: int, values=np.linspace(-3, 3, 13),
                     mid_nodes=None, project_steps: int = 0) -> dict:
    """:func:`null_space_sweeps` of one unit."""
    return null_space_sweeps(cfg, params, target, settler, bounds, [unit], values, mid_nodes, project_steps)[0]


def null_space_unit(sweeps, drift_mm: float = NULL_DRIFT_MM) -> int | None:
    """Index into ``sweeps`` (:func:`null_space_sweeps`) of the sweep that moves the mid-body most while it
    keeps the tip (drift <= ``drift_mm``): the paper's Fig. 6 unit; None where no sweep keeps the tip."""
    keep = [j for j, sw in enumerate(sweeps) if sw["tip_drift_mm"] <= drift_mm]  # NaN drifts compare False
    return max(keep, key=lambda j: sweeps[j]["posture_change_mm"]) if keep else None


#: the most active units swept in search of the null-space unit
SEARCH_UNITS = 8


def null_space_search(cfg, params, target, settler, bounds, kl, mid_nodes=None, project_steps: int = 0,
                      max_units: int = SEARCH_UNITS) -> tuple[list[dict], int | None]:
    """The paper's Fig. 6 unit sought among the ``max_units`` most active units (KL [d] of the final epoch):
    their sweeps (:func:`null_space_sweeps`, most active first; the most active unit's alone where no unit is
    active) and the index of the null-space unit (:func:`null_space_unit` over the active units only; None
    where no active unit keeps the tip)."""
    kl = np.asarray(kl, float)
    n_active = min(int(max_units), active_units(kl))
    units = np.argsort(-kl, kind="stable")[:max(1, n_active)]
    sweeps = null_space_sweeps(cfg, params, target, settler, bounds, units, mid_nodes=mid_nodes,
                               project_steps=project_steps)
    return sweeps, null_space_unit(sweeps[:n_active])


def sweep_brief(sweep: dict, kl) -> dict:
    """One sweep's summary for a report: its unit, that unit's KL [d] (4 places), tip drift and mid-body motion."""
    u = int(sweep["unit"])
    return {"unit": u, "kl": round(float(np.asarray(kl, float)[u]), 4), "tip_drift_mm": sweep["tip_drift_mm"],
            "posture_change_mm": sweep["posture_change_mm"]}
