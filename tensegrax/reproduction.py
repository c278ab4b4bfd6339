"""Section V end to end (``tensegrax reproduce``): active learning, the random-data and active models trained
from scratch alike, their evaluation (coverage, feedforward and refined IK, null space), figures,
``results.json`` and ``report.md``. Each stage is a function of :class:`_Eval`, what they share."""
from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import numpy as np

from . import evaluate, figures, report, scratch, vae
from . import ik as iklib
from .background import Background, Group, host_idle
from .checks import check_int
from .data import collect, measured, save_json_atomic, save_text_atomic
from .jaxcache import CompileClock, Laps
from .pipeline import run_active_learning
from .presets import Preset
from .store import digest, load_reference, save_reference


def build_reference(robot, preset: Preset, az, seed: int, folder, key: str, progress: bool = True):
    """The reference reachable set (:func:`evaluate.reference_set`'s inputs, seeded ``seed + 7``), measured
    through ``robot`` in resumable chunks of ``preset.chunk`` like D_0, then saved to
    ``folder/reference.npz`` under ``key``. A kill keeps the chunks done (the paper preset's 22,048
    settles take ~30 min on 2 CPU cores); they are stored under ``key``, so a rerun resumes only what
    the same robot and asset settled. az: the cylinders' azimuths [40] rad."""
    folder = pathlib.Path(folder)
    bounds = tuple(np.asarray(b, float) for b in robot.bounds)
    u, kind = evaluate.reference_inputs(bounds, az, np.random.default_rng(seed + 7), preset.ref_random,
                                        preset.ref_azimuths, preset.ref_amplitudes)
    settles = folder / f"reference_settles_{key}.npz"
    for old in folder.glob("reference_settles_*"):  # another key's chunks: never resumed
        if not old.name.startswith(settles.stem):
            old.unlink()
    d = collect(robot, u, settles, chunk=preset.chunk, progress=progress, desc="reference set")
    ok = d["settled"]
    ref = evaluate.ReferenceSet(y=d["y"][ok], u=u[ok], kind=kind[ok])
    save_reference(folder / "reference.npz", key, ref)
    settles.unlink()
    return ref


def _sets(active: pathlib.Path) -> tuple[dict, int]:
    """({name: (u, y)} of the random (D_0's settled points), active (D_T) and all-measured sets of an active-learning
    folder; the count of measured points missing from the last, as :func:`data.measured` gives it)."""
    d0 = dict(np.load(active / "initial.npz"))
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    dT = dict(np.load(active / "final.npz"))
    u_all, y_all, missing = measured(active)
    return {"random": (d0["u"][ok0], d0["y"][ok0]), "active": (dT["u"], dT["y"]), "all": (u_all, y_all)}, missing


def _eval_programs(settler, implicit, preset: Preset) -> None:
    """Compile what the evaluation runs first, without running it: the feedforward decodings of the report's and
    the rings' targets (both decodings), the tip Jacobians in :class:`iklib.RefineConfig`'s chunks and, where the
    settler compiles, its settle of the report's postures from predicted poses (its targets x
    :data:`iklib.REPORT_POSTURES`), a program the rounds do not compile."""
    params = vae.template(preset.vae)
    steps = sorted({0, preset.ik_projection})
    for T in sorted({evaluate.N_CENTRE + evaluate.N_PERIPHERY, preset.rings * preset.ring_targets}):
        for k in steps:
            evaluate.precompile_inverse(preset.vae, params, preset.ik_samples, k, T)
    implicit.precompile(iklib.RefineConfig().chunk)
    if hasattr(settler, "precompile"):
        settler.precompile(iklib.REPORT_POSTURES * (evaluate.N_CENTRE + evaluate.N_PERIPHERY), starts=True)


def _ik_errors(ik: dict, periph: np.ndarray) -> dict:
    """The report's IK numbers [mm] from :func:`evaluate.feedforward_ik`'s result; periph: [K] bool."""
    e = ik["error_xyz_mm"]
    return {"periphery_z_error_mm": float(np.nanmean(np.abs(e[periph, 2]))),
            "periphery_error_mm": float(np.nanmean(ik["error_mm"][periph])),
            "centre_error_mm": float(np.nanmean(ik["error_mm"][~periph])),
            "centre_z_error_mm": float(np.nanmean(np.abs(e[~periph, 2]))),
            "sample_error_mm": float(np.nanmean(ik["sample_error_mm"]))}


@dataclasses.dataclass
class _Eval:
    """What the stages of :func:`reproduce` share: the run folder, its preset and seed, the simulator, the
    valve box, the progress/timing line and the record of what was read back from ``eval/``. ``settle_with``
    takes the evaluation's bulk settles (IK postures, sweeps, re-settled training rows): the robot where it
    warm-starts them from the equilibria it has kept (:class:`~tensegrax.robot.SimRobot`), else ``settler``."""

    out: pathlib.Path
    preset: Preset
    seed: int
    settler: object
    settle_with: object
    bounds: tuple
    say: object
    cached: dict
    progress: bool = True
    ahead: Background | None = None
    trainings: scratch.TrainingsAhead | None = None


def _reference(ev: _Eval, robot, robot_name: str, az, xml: str, progress: bool) -> evaluate.ReferenceSet:
    """The reference reachable set, built or read back from eval/ under its digest."""
    P = ev.preset
    key = digest(*ev.bounds, np.frombuffer(xml.encode(), np.uint8), robot=robot_name, seed=ev.seed,
                 sizes=[P.ref_random, P.ref_azimuths, P.ref_amplitudes])
    ref = load_reference(ev.out / "eval" / "reference.npz", key)
    ev.cached["reference"] = ref is not None
    if ref is not None:
        ev.say("reference reachable set: read back from eval/")
        return ref
    ev.say("reference reachable set")
    return build_reference(robot, P, az, ev.seed, ev.out / "eval", key, progress)


def _inverse(ev: _Eval, params, u, projected: bool = False):
    """The feedforward inverse of a model trained on u (its z* prior fitted once, on u): the paper's decoding,
    or with ``projected`` each decoded posture moved onto the learned forward model (``preset.ik_projection``
    steps of :func:`vae.project`)."""
    return evaluate.vae_inverse_fn(ev.preset.vae, params, u, n_samples=ev.preset.ik_samples,
                                   project_steps=ev.preset.ik_projection if projected else 0)


def _ik_of(ev: _Eval, inv, targets) -> dict:
    """Feedforward IK through ``inv``: the same targets and z* draws for every model."""
    return evaluate.feedforward_ik(inv, targets, ev.settle_with, ev.bounds, jax.random.PRNGKey(ev.seed + 11))


def _ring_errors(ev: _Eval, inv, rings) -> list:
    """Error [mm] of the mean reached tip a ring (mean over its targets); rings: (edges, targets, ring index)."""
    _, t, k = rings
    e = _ik_of(ev, inv, t)["error_mm"]
    return [float(np.nanmean(e[k == i])) if np.any(k == i) else float("nan") for i in range(len(rings[0]))]


def _ik_block(ev: _Eval, params, u, targets, periph, rings, projected: bool):
    """One decoding's IK numbers (the report's targets and by ring) and its IK at the report's targets."""
    inv = _inverse(ev, params, u, projected)
    ik = _ik_of(ev, inv, targets)
    return {**_ik_errors(ik, periph), "ring_error_mm": _ring_errors(ev, inv, rings)}, ik


def _sweep(ev: _Eval, params, target, kl, mid_nodes, projected: bool):
    """Null-space sweeps at ``target`` (:func:`evaluate.null_space_search`): the most active unit's
    (results.json's entry, as before) and those of up to ``evaluate.SEARCH_UNITS`` active units, with
    ``null_unit`` the one that moves the mid-body most with the tip within ``evaluate.NULL_DRIFT_MM`` (None
    where none does). Returns (the entry, the sweep to draw: the null unit's where there is one, else the most
    active unit's)."""
    sws, j = evaluate.null_space_search(ev.preset.vae, params, target, ev.settle_with, ev.bounds, kl, mid_nodes,
                                        ev.preset.ik_projection if projected else 0)
    sw = sws[0]
    entry = {"unit": sw["unit"], "values": sw["values"].tolist(), "tip_drift_mm": sw["tip_drift_mm"],
             "posture_change_mm": sw["posture_change_mm"], "converged": sw["converged"].tolist(),
             "target_error_mm": sw["target_error_mm"].round(2).tolist(),
             "units": [evaluate.sweep_brief(s, kl) for s in sws],
             "null_unit": None if j is None else evaluate.sweep_brief(sws[j], kl)}
    return entry, sws[0 if j is None else j]


def _evaluate_model(ev: _Eval, params, m: dict, u, y, targets, periph, ref, mid_nodes, implicit, rings):
    """results.json's entry of one model (coverage, feedforward IK of both decodings and refined IK, IK by
    ring, support, interference, units, null-space sweeps), its feedforward IK and its sweep (the projected
    decoding's where the preset projects: what ``tensegrax ik`` gives and refines from). Returns (row,
    the paper decoding's IK at the report's targets (Fig. 5), the IK refined from, the sweep drawn)."""
    kl = np.asarray(m["kl_units"])
    lap = Laps()  # the stages' seconds (results.json's models.<name>.seconds) and what of them compiled

    nums, ik_paper = _ik_block(ev, params, u, targets, periph, rings, projected=False)
    lap("ik")
    ik = ik_paper  # the IK refined from: the projected decoding's below, where the preset projects
    sweep, sw = _sweep(ev, params, targets[0], kl[-1], mid_nodes, projected=False)
    lap("sweep")
    support = evaluate.target_support(y, targets)
    row = {
        "n_train": int(len(u)),
        "coverage": evaluate.coverage(y, ref.y), "coverage_shell": evaluate.coverage(y, ref.y, ref_mask=ref.shell),
        "radius_p90_m": float(np.percentile(evaluate.radial(y), 90)), **nums,
        "ring_tips": [int(np.sum((r >= lo) & (r < hi))) for r in [evaluate.radial(y)] for lo, hi in rings[0]],
        "target_support": support.tolist(), "support_radius_m": evaluate.SUPPORT_RADIUS,
        "centre_support": float(support[~periph].mean()), "periphery_support": float(support[periph].mean()),
        "ik_settled_fraction": float(np.mean(ik["settled_fraction"])),
        "ik_interference_fraction": float(np.mean(ik["interference_fraction"])),
        "data_interference": evaluate.strut_interference(ev.settle_with, u, np.random.default_rng(ev.seed + 13),
                                                          ev.preset.interference_samples),
        "error_xyz_mm": ik["error_xyz_mm"].tolist(), "error_mm": ik["error_mm"].tolist(),
        "active_units": evaluate.active_units(kl[-1]), "kl_final": kl[-1].round(4).tolist(),
        "kl_per_epoch": kl.round(4).tolist(), "final_loss": float(m["loss"][-1]), "sweep": sweep,
    }
    lap("coverage_interference")
    if ev.preset.ik_projection > 0:
        nums_p, ik = _ik_block(ev, params, u, targets, periph, rings, projected=True)
        lap("ik_projected")
        sweep_p, sw = _sweep(ev, params, targets[0], kl[-1], mid_nodes, projected=True)
        lap("sweep_projected")
        row["projected"] = {"steps": ev.preset.ik_projection, **nums_p, "error_xyz_mm": ik["error_xyz_mm"].tolist(),
                            "error_mm": ik["error_mm"].tolist(),
                            "ik_interference_fraction": float(np.mean(ik["interference_fraction"])), "sweep": sweep_p}
    if ev.ahead is not None:  # refinement's programs, compiled beside the rounds and the trainings
        ev.ahead.join()
    row.update(iklib.report_metrics(implicit, targets, ik["u"], ev.bounds, periph))
    lap("refined_ik")
    row["seconds"], row["compile_s"] = lap.seconds, lap.compile_s
    return row, ik_paper, ik, sw


def _null_brief(sweep: dict) -> dict:
    """A seed's null space from its sweep entry: the Fig. 6 unit's mid-body motion and tip drift (NaN where no
    active unit keeps the tip)."""
    nu = sweep.get("null_unit") or {}
    return {"null_unit_motion_mm": nu.get("posture_change_mm", float("nan")),
            "null_unit_drift_mm": nu.get("tip_drift_mm", float("nan"))}


def _over_seeds(ev: _Eval, sets, name, row, periph, targets, seeds: list, rings, mid_nodes) -> dict:
    """IK errors (the report's targets and by ring, both decodings), active units and the null-space unit
    (the decoding IK uses: projected where the preset projects) of the training seeds' models ``seeds``
    (seed 0's evaluated already: ``row``) on the same data, targets and z* draws."""
    keys = ("periphery_z_error_mm", "periphery_error_mm", "centre_error_mm", "centre_z_error_mm", "sample_error_mm",
            "ring_error_mm")
    pick = lambda d: {k: d[k] for k in keys}
    projected = "projected" in row
    per = [{**pick(row), "active_units": row["active_units"],
            **_null_brief((row["projected"] if projected else row)["sweep"]),
            **({"projected": pick(row["projected"])} if projected else {})}]
    for k, (params_k, m_k) in enumerate(seeds[1:], start=1):
        ev.say(f"IK of the {name} model, training seed {k}")
        u, kl = sets[name][0], np.asarray(m_k["kl_units"])[-1]
        p = {**_ik_block(ev, params_k, u, targets, periph, rings, projected=False)[0],
             "active_units": evaluate.active_units(kl),
             **_null_brief(_sweep(ev, params_k, targets[0], kl, mid_nodes, projected)[0])}
        if projected:
            p["projected"] = _ik_block(ev, params_k, u, targets, periph, rings, projected=True)[0]
        per.append(p)
    out = {"n": len(seeds), **{k: [p[k] for p in per] for k in per[0] if k != "projected"}}
    if projected:
        out["projected"] = {k: [p["projected"][k] for p in per] for k in keys}
    return out


def reproduce(out, preset: Preset, robot, seed: int = 0, robot_name: str = "sim", progress: bool = True,
              time_budget_s: float | None = None, traced: bool | None = None, command: str | None = None,
              model_seeds: int = 1, eval_robot=None, eval_robot_name: str | None = None,
              precompile: bool | None = None) -> dict:
    """Section V end to end: active learning, then the random-data model (D0) and the active model (DT)
    trained from scratch alike, both evaluated (coverage, feedforward and refined IK, null space); figures,
    ``results.json`` and ``report.md`` in ``out``. ``robot`` must simulate (``robot.settler``);
    ``traced`` and ``time_budget_s`` go to :func:`run_active_learning`; ``command`` (the command line
    that ran it) goes into the report. ``model_seeds`` > 1 trains each model that many times (training
    seeds 0..N-1 on the same data) and reports the IK errors and active units over them: the figures
    and the main table are training seed 0's. ``eval_robot`` (named ``eval_robot_name``), where given, is
    the simulator the evaluation settles on instead of ``robot`` (a GPU run evaluated with C MuJoCo on a
    CPU): the models are the same, the reference set is its own. ``precompile``: programs compiled in a thread
    while the device trains (round 1's, :func:`run_active_learning`; refinement's while the models train);
    None (default): on an accelerator only (:func:`background.host_idle`)."""
    from . import assets
    from . import geometry as geo
    from .benchmeta import run_meta

    check_int("model_seeds", model_seeds)
    model_seeds = int(model_seeds)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = run_meta()  # at the start: the commit whose code this process runs, not HEAD at the end
    t0, timing, clock, compiles, phase = time.time(), {}, CompileClock(), {}, ["start"]

    def say(msg):  # progress line and a phase timer (results.json "timing"; its "compile_s": what the main thread
        timing[msg] = round(time.time() - t0, 1)  # compiled in the phase that ends here)
        compiles[phase[0]], phase[0] = clock.lap(), msg
        if progress:
            print(f"[{timing[msg]:6.1f} s] {msg}", flush=True)

    run_robot, settler = robot_name, (eval_robot or robot).settler
    implicit = iklib.ImplicitEquilibrium(settler)  # the refined-IK column and figure
    # On an accelerator, what follows active learning compiles in threads beside its rounds (from the end of
    # this call's first round, or after active learning where it ran none): refinement's programs, and the one
    # vmapped training of the models from scratch at a capacity known before the rounds end.
    ahead = host_idle() if precompile is None else precompile
    refine = Background("precompile-eval", _eval_programs, settler, implicit, preset, start=False) if ahead else None
    trainings = scratch.TrainingsAhead(preset, model_seeds) if ahead and scratch.one_run() else None
    beside = Group(refine, trainings).start

    al_sum = run_active_learning(out / "active", preset, robot, seed=seed, robot_name=robot_name, progress=progress,
                                 time_budget_s=time_budget_s, traced=traced, precompile=precompile,
                                 beside_rounds=beside)
    beside()  # (a call that ran no round; a second start does nothing)
    sets, missing = _sets(out / "active")
    robot, robot_name = (eval_robot or robot), (eval_robot_name or robot_name)
    warm = robot if getattr(robot, "warm", None) is not None else settler
    ev = _Eval(out=out, preset=preset, seed=seed, settler=settler, settle_with=warm, say=say, cached={}, progress=progress,
               bounds=tuple(np.asarray(b, float) for b in robot.bounds),
               ahead=refine, trainings=trainings)
    seeds = scratch.models(ev, sets, model_seeds)  # same seeds and epochs: only the data differ
    models = {name: s[0] for name, s in seeds.items()}

    mid = settler.settle(0.5 * (ev.bounds[0] + ev.bounds[1])[None])
    az = evaluate.cylinder_azimuths(np.asarray(mid.nodes[0]), geo.build_topology().cylinders)
    xml = getattr(settler, "xml", None) or assets.model_xml()
    ref = _reference(ev, robot, robot_name, az, xml, progress)
    targets, _, periph = evaluate.ik_targets(ref)
    rings = evaluate.ring_targets(ref, np.random.default_rng(seed + 17), preset.rings, preset.ring_targets)
    z_ref = np.asarray(mid.nodes[0])[:, 2]
    mid_nodes = np.nonzero((z_ref > 0.35 * z_ref.max()) & (z_ref < 0.65 * z_ref.max()))[0]
    res = {"preset": preset.name, "seed": seed, "robot": run_robot, "eval_robot": robot_name, "command": command,
           "active_learning": al_sum,
           "model_seeds": model_seeds, "all_measured_missing": missing, "y_norm": scratch.Y_NORM,
           "strut_contact": bool(settler.contact),
           "reference": {"n": int(len(ref.y)), "shell": int(ref.shell.sum()), "voxel_m": evaluate.VOXEL},
           "targets": targets.tolist(), "periphery": periph.tolist(), "rings": rings[0].round(4).tolist(),
           "ring_targets": rings[1].tolist(), "ring_of_target": rings[2].tolist(), "models": {}, "cached": ev.cached}
    iks, starts, sweeps = {}, {}, {}
    for name, (params, m) in models.items():
        say(f"evaluating the {name} model (feedforward and refined IK)")
        row, iks[name], starts[name], sweeps[name] = _evaluate_model(ev, params, m, *sets[name], targets, periph, ref, mid_nodes,
                                                       implicit, rings)
        if model_seeds > 1:  # the same data, IK targets and z* draws; only the training seed differs
            row["over_seeds"] = _over_seeds(ev, sets, name, row, periph, targets, seeds[name], rings, mid_nodes)
        res["models"][name] = row
    for name, b in (("precompile_eval_s", refine), ("precompile_train_s", trainings)):  # in threads, beside the work
        if b is not None and b.seconds is not None:
            timing[name] = round(b.seconds, 1)
    say("figures")
    res["figures"] = figures.draw(ev, res, sets, models, ref, iks, starts, sweeps, targets, periph, implicit, xml)
    say("done")
    res["timing"] = timing
    res["compile_s"] = compiles
    res["seconds"] = round(time.time() - t0, 1)
    res["meta"] = meta
    save_json_atomic(out / "results.json", res, indent=1)
    save_text_atomic(out / "report.md", report.render(res))
    return res
