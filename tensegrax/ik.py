"""Inverse kinematics refined through the differentiable equilibrium.

The VAE's inverse (section V-B) gives K postures for a target, one for each z* drawn; each lands within a
few centimetres of it, as accurate as the learned model. Refinement then closes the gap on the simulator
itself: projected Gauss-Newton on |y(u) - y*|^2 inside the valve box, with the 3 x 40 tip Jacobian
dy/du from the implicit function theorem (:class:`~tensegrax.sim.implicit.ImplicitEquilibrium`). The
system is redundant (40 pressures, 3 task coordinates), so each step is the least-norm change of the
pressures that removes the tip error to first order: a posture moves no more than the target asks and
the K postures stay as different as the model made them. ``posture`` > 0 adds a pull towards the
decoded pressures inside the Jacobian's null space (the tip does not feel it to first order).

Each iteration takes the Jacobians in fixed chunks (one compile), settles every unfinished sample once
(started at its first-order predicted equilibrium, q + dx/du du) and accepts a step only
where the tip error falls, halving it elsewhere; the Levenberg-Marquardt damping adapts a sample. Pressures never leave the box: channels on a bound whose step points out are
held, and the result is projected.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_int, check_number
from .data import measured, read_run_json
from .sim.common import TOP_NODES, takes_starts
from .sim.implicit import ImplicitEquilibrium

_TOP = np.array(TOP_NODES)


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """iterations: Gauss-Newton iterations at most (0: the starts settled, unrefined); tol_mm: a sample is done below this tip error;
    max_step: largest change of one pressure in one step [MPa]; damping: the starting Levenberg-Marquardt
    term of the 3 x 3 solve, relative to the mean eigenvalue of J J^T, then adapted a sample (/10 after a full
    step, x100 where no step helped; it tames the direction the tip can hardly move in near the workspace's
    edge, where an undamped least-norm step is all that direction); halvings: step halvings tried where a step does not lower the error; posture: weight of the
    null-space pull towards the starting pressures; spread: a null-space step [MPa] a sample that pushes the
    mid-body nodes of a target's K postures apart (their repulsion, mapped to pressures by the node
    Jacobian dnodes/du); both act only on samples already within tol_mm of their target and are accepted
    only while the tip stays within 10 x tol_mm of it, and either one makes every iteration run (0, 0: least-norm steps only,
    a sample stops at tol_mm); chunk: samples per Jacobian call (one compiled shape); predicted_starts: a trial
    settles from its first-order predicted equilibrium where the settler takes starts (False: from the
    settler's own start, the reference pose)."""

    iterations: int = 60  # where struts touch, a target may need more than 30 (1 of 50 in test_ik at 30)
    tol_mm: float = 0.05
    max_step: float = 0.1
    damping: float = 1e-6
    halvings: int = 4
    posture: float = 0.0
    spread: float = 0.0
    chunk: int = 64
    predicted_starts: bool = True

    def __post_init__(self):
        for k, least in (("iterations", 0), ("halvings", 0), ("chunk", 1)):
            check_int(f"RefineConfig.{k}", getattr(self, k), least)
        for k in ("tol_mm", "damping", "posture", "spread"):
            check_number(f"RefineConfig.{k}", getattr(self, k), least=0)
        check_number("RefineConfig.max_step", self.max_step, above=0)


@jax.jit
def gn_step(J, e, u, lo, hi, pull, max_step, damping):
    """Bounded least-norm Gauss-Newton step, batched: the new pressures [N, 40] MPa.

    J: dy/du [N, 3, 40] m/MPa; e: y* - y [N, 3] m; u: current [N, 40]; lo, hi: box [40]; pull: a change of
    posture [N, 40] MPa wanted on top, of which the step takes the part in the null space of J (the tip does
    not feel it to first order); damping [N]: the Levenberg term relative to J J^T's mean eigenvalue.
    Channels on a bound whose step points out of the box are held (two
    active-set passes); the step is capped to ``max_step`` per channel and projected on the box.
    """
    eye = jnp.eye(3, dtype=J.dtype)
    lo_hit, hi_hit = u <= lo + 1e-9, u >= hi - 1e-9

    def solve(free):
        Jf = J * free[:, None, :]
        A = jnp.einsum("nic,njc->nij", Jf, Jf)
        A = A + damping[:, None, None] * jnp.trace(A, axis1=-2, axis2=-1)[:, None, None] / 3.0 * eye  # Levenberg
        back = lambda r: jnp.einsum("nic,ni->nc", Jf, jnp.linalg.solve(A, r[..., None])[..., 0])  # noqa: E731
        p = pull * free
        return back(e) + p - back(jnp.einsum("nic,nc->ni", Jf, p))

    free = jnp.ones_like(u)
    d = solve(free)
    for _ in range(2):  # hold the channels on a bound that the step pushes out, and solve again without them
        free = free * (1.0 - ((lo_hit & (d < 0)) | (hi_hit & (d > 0))))
        d = solve(free)
    d = d * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(d), axis=-1, keepdims=True), 1e-30))
    return jnp.clip(u + d, lo, hi)


def _bucket(n: int) -> int:
    """The rows a batch of ``n`` is padded to for :func:`gn_step`: the next power of two, at least 8, so a refine
    whose active samples shrink compiles a few shapes once (and the next model's refine none)."""
    return max(8, 1 << (int(n) - 1).bit_length())


def _gn_padded(J, e, u, box, pull, max_step, damping) -> np.ndarray:
    """:func:`gn_step` on the first row repeated up to :func:`_bucket` rows (each row's step is its own); the
    new pressures of the given rows [N, 40] MPa."""
    n = len(u)
    pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[:1], _bucket(n) - n, 0)]), jnp.float32)
    return np.asarray(gn_step(pad(J), pad(e), pad(u), *box, pad(pull), max_step, pad(damping)), float)[:n]


def _settle(settler, u, q0=None):
    """(tip [N, 3], converged [N], qpos [N, nq], nodes [N, 40, 3]); started at q0 where the settler takes starts.
    From the first-order predicted pose of a refinement step the MJX settle of 16 targets x 8 postures took
    1.2 Newton iterations a sample against 25.3 from the reference pose (2-core CPU, BENCHMARKS)."""
    if q0 is not None and takes_starts(settler):
        eq, q = settler.settle(u, return_qpos=True, qpos0=q0)
    else:
        eq, q = settler.settle(u, return_qpos=True)
    return (np.asarray(eq.tip, float), np.asarray(eq.converged, bool), np.asarray(q, float),
            np.asarray(eq.nodes, float))


def _mid_body(nodes) -> np.ndarray:
    """Indices of the nodes between 35 % and 65 % of the tower's height (mean over nodes [N, 40, 3])."""
    z = np.asarray(nodes)[..., 2].reshape(-1, np.shape(nodes)[-2]).mean(0)
    return np.flatnonzero((z > 0.35 * z.max()) & (z < 0.65 * z.max()))


def _repulsion(nodes, mid, Jn, act, K: int) -> np.ndarray:
    """Pressure directions [len(act), 40] (largest entry 1) that push each active posture's mid-body nodes
    away from its target's other postures: sum over the others of the unit vectors between them, pulled
    back through dnodes/du Jn [len(act), 40, 3, 40]."""
    t, k = np.divmod(act, K)
    x = nodes[:, :, mid].reshape(nodes.shape[0], K, -1)  # [T, K, 3M]
    diff = x[t, k][:, None] - x[t]  # [A, K, 3M]
    n = np.linalg.norm(diff, axis=-1, keepdims=True)
    push = np.where(n > 0, diff / np.maximum(n, 1e-12), 0.0).sum(1)  # [A, 3M]
    g = np.einsum("am,amc->ac", push, Jn[:, mid].reshape(len(act), -1, Jn.shape[-1]))
    return g / np.maximum(np.abs(g).max(-1, keepdims=True), 1e-12)


def _jacobians(ie: ImplicitEquilibrium, q, u, chunk: int) -> tuple[np.ndarray, ...]:
    """:meth:`ImplicitEquilibrium.jacobians` in fixed chunks (the last padded), so they compile for one shape."""
    n = len(u)
    pad = -n % chunk
    qp = np.concatenate([q, np.repeat(q[:1], pad, 0)])
    up = np.concatenate([u, np.repeat(u[:1], pad, 0)])
    parts = [ie.jacobians(qp[i:i + chunk], up[i:i + chunk]) for i in range(0, n + pad, chunk)]
    return tuple(np.concatenate(p)[:n] for p in zip(*parts))


def refine(ie: ImplicitEquilibrium, targets, u0, bounds, cfg: RefineConfig = RefineConfig(), progress=None,
           mid=None) -> dict:
    """Refine starting pressures u0 [T, K, 40] MPa towards targets [T, 3] m on ``ie``'s settler.

    Returns u [T, K, 40], tip [T, K, 3], error_mm [T, K] (NaN where the posture does not settle), qpos
    [T, K, nq], nodes [T, K, 40, 3], settled [T, K], iterations [T, K] and the start's error_mm_start [T, K].
    ``progress(it, n_done, n)`` is called after every iteration; ``mid``: the node indices whose spread
    ``cfg.spread`` grows (default :func:`_mid_body` of the starts).
    """
    targets = np.asarray(targets, float)
    u0 = np.asarray(u0, float)
    T, K, n_u = u0.shape
    if targets.shape != (T, 3) or not np.all(np.isfinite(targets)):
        raise ValueError(f"targets must be finite, of shape [{T}, 3] (m); got {targets.shape}")
    lo, hi = (np.asarray(b, float) for b in bounds)
    settler = ie.settler
    u = np.clip(u0.reshape(T * K, n_u), lo, hi)
    y_star = np.repeat(targets, K, axis=0)
    tip, ok, q, nodes = _settle(settler, u)
    err = np.where(ok, np.linalg.norm(tip - y_star, axis=1), np.inf)
    err_start = err.copy()
    its = np.zeros(T * K, int)
    box = (jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    u_ref = u.copy()
    mid = _mid_body(nodes) if mid is None else np.asarray(mid)
    stuck = np.zeros(T * K, bool)  # no step lowered its error: left where it is
    mu = np.full(T * K, cfg.damping)  # Levenberg-Marquardt: adapted a sample
    tol = 1e-3 * cfg.tol_mm
    for it in range(cfg.iterations):
        act = np.flatnonzero(ok & ~stuck & ((err >= tol) | (cfg.posture > 0) | (cfg.spread > 0)))
        if progress is not None:
            progress(it, T * K - len(act), T * K)
        if not len(act):
            break
        Jn, dxdu = _jacobians(ie, q[act], u[act], cfg.chunk)
        pull = cfg.posture * (u_ref[act] - u[act])
        if cfg.spread > 0:
            pull = pull + cfg.spread * _repulsion(nodes.reshape(T, K, -1, 3), mid, Jn, act, K)
        pull = np.where((err[act] < tol)[:, None], pull, 0.0)  # reaching the target comes first
        full = _gn_padded(Jn[:, _TOP].mean(1), y_star[act] - tip[act], u[act], box, pull, cfg.max_step, mu[act])
        finite = np.all(np.isfinite(full), axis=1)  # a singular tangent stiffness (dy/du not finite): no step
        stuck[act[~finite]] = True
        full = np.clip(full, lo, hi)
        pending, frac = act[finite], 1.0
        for _ in range(cfg.halvings + 1):  # accept where the error falls; halve the rest
            if not len(pending):
                break
            sel = np.searchsorted(act, pending)
            trial = u[pending] + frac * (full[sel] - u[pending])
            # started at the first-order equilibrium (30 % fewer Newton iterations than at the last one)
            q_pred = ie.predict(q[pending], np.einsum("nkc,nc->nk", dxdu[sel], trial - u[pending]))
            t_tip, t_ok, t_q, t_nodes = _settle(settler, trial, q_pred if cfg.predicted_starts else None)
            t_err = np.where(t_ok, np.linalg.norm(t_tip - y_star[pending], axis=1), np.inf)
            # the error falls, or a sample on its target (posture terms) stays within 10 x the tolerance
            good = t_err < np.maximum(err[pending], np.where(err[pending] < tol, 10 * tol, 0.0))
            g = pending[good]
            u[g], tip[g], q[g], nodes[g], err[g] = trial[good], t_tip[good], t_q[good], t_nodes[good], t_err[good]
            its[g] += 1
            if frac == 1.0:  # a full step taken: trust the linear model more
                mu[g] = np.maximum(mu[g] / 10, 1e-9)
            pending, frac = pending[~good], 0.5 * frac
        # no step helped: damp harder and try again, until the damping has made it a gradient step
        stuck[pending[mu[pending] >= 1.0]] = True
        mu[pending] = np.minimum(mu[pending] * 100, 1.0)
    err_mm = np.where(np.isfinite(err), 1e3 * err, np.nan)
    return {"u": u.reshape(T, K, n_u), "tip": tip.reshape(T, K, 3), "error_mm": err_mm.reshape(T, K),
            "qpos": q.reshape(T, K, -1),
            "nodes": nodes.reshape(T, K, -1, 3), "settled": ok.reshape(T, K), "iterations": its.reshape(T, K),
            "error_mm_start": np.where(np.isfinite(err_start), 1e3 * err_start, np.nan).reshape(T, K)}


def posture_spread(nodes, mid) -> np.ndarray:
    """Largest distance [mm] between two of a target's postures, averaged over the mid-body nodes ``mid``:
    nodes [T, K, 40, 3] m -> [T]."""
    x = np.asarray(nodes)[:, :, mid]  # [T, K, M, 3]
    d = np.linalg.norm(x[:, :, None] - x[:, None], axis=-1).mean(-1)  # [T, K, K]
    return 1e3 * d.max(axis=(1, 2))


def best_first(res: dict) -> np.ndarray:
    """Per target, the postures' order by tip error (settled first, NaN last): [T, K] indices."""
    e = np.where(np.isnan(res["error_mm"]), np.inf, res["error_mm"])
    return np.argsort(e, axis=1, kind="stable")


# ------------------------------------------------------------------------------ a trained model from a run folder
#: the models of a reproduce folder's eval/: trained on D_T, on D_0, on every point the robot measured
MODELS = ("active", "random", "all")


def load_model(run, which: str = "active"):
    """(VAEConfig, params, u_data [N, 40]) of a run folder, the z* prior's data u_data included.

    ``run``: a ``tensegrax reproduce`` folder (``which`` = "active": the model trained from scratch on D_T
    in ``eval/``, "random": the one trained on D_0, "all": the one trained on every point measured) or a ``tensegrax active-learn`` folder (its newest
    online model and training set; ``which`` must be "active"). Raises ValueError naming what is missing.
    """
    import pathlib

    from . import checkpoint, vae

    if which not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}; got {which!r}")
    run = pathlib.Path(run)
    al = run / "active" if (run / "active" / "run.json").exists() else run
    if not (al / "run.json").exists():
        raise ValueError(f"{run} is not an active-learn or reproduce folder (no run.json)")
    meta = read_run_json(al / "run.json")
    try:  # a network the VAE does not take: one line naming the file, not a TypeError
        cfg = vae.VAEConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["preset"]["vae"].items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{al / 'run.json'} holds no readable run configuration ({e})") from None
    ev = run / "eval" / f"{which}_model"
    if al != run and checkpoint.latest_step(ev) is not None:
        if which == "all":
            u = measured(al)[0]
        else:
            with np.load(al / ("final.npz" if which == "active" else "initial.npz")) as d:
                u = d["u"][d["settled"] & np.isfinite(d["y"]).all(1)] if "settled" in d.files else d["u"]
        params = checkpoint.restore_tree(ev, {"params": checkpoint.params_template(cfg)}, checkpoint.latest_step(ev))["params"]
        return cfg, params, u
    if which != "active":
        raise ValueError(f"{run} has no trained {which} model (eval/{which}_model): run `tensegrax reproduce`")
    step = checkpoint.latest_step(al / "ckpt")
    if step is None:
        raise ValueError(f"{run} has no model checkpoint yet (ckpt/ is empty)")
    st = checkpoint.restore_saved(al / "ckpt", step)
    d = st["data"]
    return cfg, st["params"], np.asarray(d["u"])[np.asarray(d["mask"]) > 0]


#: steps of a decoded posture onto the learned forward model before it is settled (as ``reproduce`` reports it)
PROJECT_STEPS = 5


def solve(run, targets, postures: int = 8, refine_cfg: RefineConfig | None = None, settler=None,
          which: str = "active", seed: int = 0, progress=None, implicit: ImplicitEquilibrium | None = None,
          project: int = PROJECT_STEPS) -> dict:
    """Feedforward IK of ``run``'s model for targets [T, 3] m (``postures`` z* draws each, each then moved
    ``project`` steps onto the learned forward model: :func:`vae.project`, 0 for the paper's decoding
    alone), settled, and refined when ``refine_cfg`` is given. Returns :func:`refine`'s dict (postures best first per target).
    ``implicit``: an ImplicitEquilibrium of the settler to reuse (its Jacobians are compiled per instance)."""
    from . import evaluate, robot
    from .sim import make_settler

    targets = np.asarray(targets, float).reshape(-1, 3)
    if not np.all(np.isfinite(targets)):
        raise ValueError("targets must be finite (m)")
    cfg, params, u_data = load_model(run, which)
    settler = implicit.settler if implicit is not None else settler or make_settler("mujoco")
    bounds = robot.paper_bounds()
    inv = evaluate.vae_inverse_fn(cfg, params, u_data, n_samples=int(postures), project_steps=int(project))
    import jax

    u0 = np.clip(np.asarray(inv(targets, jax.random.PRNGKey(seed)), float), *bounds)
    ie = implicit or ImplicitEquilibrium(settler)
    res = refine(ie, targets, u0, bounds, refine_cfg or RefineConfig(iterations=0), progress)
    order = best_first(res)
    return {k: np.take_along_axis(v, order.reshape(order.shape + (1,) * (v.ndim - 2)), axis=1)
            for k, v in res.items()}


def reach(robot, ie: ImplicitEquilibrium, target, u, corrections: int = 3, tol_mm: float = 1.0,
          cfg: RefineConfig = RefineConfig()) -> dict:
    """Send pressures u [40] MPa to ``robot`` (any :class:`~tensegrax.robot.Robot`: the simulator, the DDS
    emulator, the hardware) and correct them from its measured tips, at most ``corrections`` times.

    A correction moves the simulator's goal by what the robot got wrong: with y_sim(u) the simulated tip of
    the current pressures and y the measured one, the pressures are refined (:func:`refine`, on ``ie``'s
    settler) towards target + y_sim(u) - y. A robot whose tips differ from the model's by a slowly varying
    offset is so driven to the target itself in one or two corrections; only the robot measures, the
    simulator and its dy/du do the searching. Stops once the measured error is below ``tol_mm``. Returns u,
    y (measured), error_mm and ``steps`` (one dict a measurement: u, y, error_mm); raises ValueError if a
    measurement or the simulator does not settle.
    """
    target = np.asarray(target, float).reshape(3)
    lo, hi = (np.asarray(b, float) for b in robot.bounds)
    u = np.clip(np.asarray(u, float).reshape(-1), lo, hi)
    steps = []
    for k in range(int(corrections) + 1):
        m = robot.measure(u[None])
        if not bool(m.settled[0]):
            raise ValueError(f"measurement {k} did not settle (pressures {np.round(u, 3).tolist()})")
        y = np.asarray(m.y[0], float)
        err = 1e3 * float(np.linalg.norm(y - target))
        steps.append({"u": u.tolist(), "y": y.tolist(), "error_mm": err})
        if err <= tol_mm or k == corrections:
            break
        eq = ie.settler.settle(u[None])
        if not bool(eq.converged[0]):
            raise ValueError("the simulator does not settle the current pressures: nothing to correct with")
        goal = target + np.asarray(eq.tip[0], float) - y
        u = np.clip(refine(ie, goal[None], u[None, None], (lo, hi), cfg)["u"][0, 0], lo, hi)
    return {"u": u, "y": y, "error_mm": err, "steps": steps}


#: postures a target that ``tensegrax reproduce`` refines (the first of its feedforward z* draws)
REPORT_POSTURES = 8


def report_metrics(ie: ImplicitEquilibrium, targets, u_ff, bounds, periph) -> dict:
    """The report's refined-IK numbers: the first :data:`REPORT_POSTURES` feedforward postures u_ff [T, S, 40]
    of each target refined (default :class:`RefineConfig`). Per target the best posture's error [mm]; the
    centre and periphery means of it; the fraction of postures within 1 mm."""
    res = refine(ie, targets, np.asarray(u_ff)[:, :REPORT_POSTURES], bounds)
    best = np.nanmin(np.where(np.isnan(res["error_mm"]), np.inf, res["error_mm"]), axis=1)
    best = np.where(np.isfinite(best), best, np.nan)
    periph = np.asarray(periph, bool)
    return {"refined_error_mm": best.tolist(), "refined_centre_error_mm": float(np.nanmean(best[~periph])),
            "refined_periphery_error_mm": float(np.nanmean(best[periph])),
            "refined_within_1mm": float(np.mean(res["error_mm"] < 1.0)), "refined_postures": int(res["u"].shape[1])}


def spread_postures(ie: ImplicitEquilibrium, target, u_ff, bounds, n: int = 5, tol_mm: float = 1.0) -> dict:
    """Up to n postures that reach one target within tol_mm with mid-bodies as far apart as refinement gets
    them (``spread``): the refined :data:`REPORT_POSTURES` feedforward postures u_ff [S, 40], greedily the most
    different first. Returns refine's arrays for the chosen ones (u, qpos, nodes, error_mm) and their
    ``spread_mm`` (:func:`posture_spread`)."""
    res = refine(ie, np.asarray(target, float)[None], np.asarray(u_ff)[None, :REPORT_POSTURES], bounds,
                 RefineConfig(spread=0.05, iterations=25))
    good = np.flatnonzero(res["error_mm"][0] <= tol_mm)
    mid = _mid_body(res["nodes"])
    x = res["nodes"][0][:, mid].reshape(res["nodes"].shape[1], -1)
    pick = list(good[:1])
    while len(pick) < min(n, len(good)):  # farthest from those picked
        rest = [g for g in good if g not in pick]
        pick.append(max(rest, key=lambda g: min(np.linalg.norm(x[g] - x[p]) for p in pick)))
    pick = np.array(pick, int)
    out = {k: res[k][0][pick] for k in ("u", "qpos", "nodes", "error_mm")}
    out["spread_mm"] = float(posture_spread(res["nodes"][:, pick], mid)[0]) if len(pick) > 1 else 0.0
    return out
