"""``report.md`` of a reproduction: the paper's numbers beside ours, and the spread over training seeds."""
from __future__ import annotations

import numpy as np

PAPER = {"periphery_z_error_mm": (295.0, 41.0), "active_units": (7, 8)}


def _fmt(v, nd=1):
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _seed_cell(v) -> str:
    """One cell of the seed-spread table: the mean over seeds with the lowest and highest, over the
    seeds whose value is finite (NaN where a model's IK settled nothing), saying how many were not."""
    as_int = all(isinstance(x, (int, np.integer)) for x in v)  # active-unit counts print as counts
    v = np.asarray(v, dtype=float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return f"- (no seed of {v.size} gave a value)"
    lo, hi = (_fmt(int(x) if as_int else float(x)) for x in (ok.min(), ok.max()))
    miss = f"; {v.size - ok.size} of {v.size} seeds gave none" if ok.size < v.size else ""
    if as_int and lo == hi:  # a count every seed agrees on (counts are never NaN): not "3.0 (3 to 3)"
        return f"{lo} (every seed)"
    return f"{ok.mean():.1f} ({lo} to {hi}{miss})"


# the rows of the report's seed-spread table: results.json key, label
_SEED_ROWS = (("periphery_z_error_mm", "periphery z error of mean tip [mm]"),
              ("periphery_error_mm", "periphery error norm [mm]"), ("centre_error_mm", "centre error norm [mm]"),
              ("sample_error_mm", "mean per-sample error [mm]"), ("active_units", "active units (KL > 0.1 nats)"))


_STOPPED = {"rounds": "the preset's round limit", "adopted": "the preset's adoption target reached",
            "time": "stopped by the --max-minutes budget"}


def render(r: dict) -> str:
    """report.md of a reproduction's results.json dict."""
    a, b = r["models"]["random"], r["models"]["active"]
    rows = [
        ("training points", None, None, a["n_train"], b["n_train"]),
        ("periphery z error of mean tip [mm]", *PAPER["periphery_z_error_mm"], a["periphery_z_error_mm"], b["periphery_z_error_mm"]),
        ("periphery error norm [mm]", None, None, a["periphery_error_mm"], b["periphery_error_mm"]),
        ("centre error norm [mm]", None, None, a["centre_error_mm"], b["centre_error_mm"]),
        ("mean per-sample error [mm]", None, None, a["sample_error_mm"], b["sample_error_mm"]),
        *[(f"training tips within {a['support_radius_m'] * 100:.0f} cm of a {w} target (mean)", None, None,
           a[f"{w}_support"], b[f"{w}_support"]) for w in ("centre", "periphery")],
        ("active units (KL > 0.1 nats)", *PAPER["active_units"], a["active_units"], b["active_units"]),
        ("coverage of reference voxels", None, None, a["coverage"], b["coverage"]),
        ("coverage of outer-shell voxels", None, None, a["coverage_shell"], b["coverage_shell"]),
        ("tip radius, 90th percentile [m]", None, None, a["radius_p90_m"], b["radius_p90_m"]),
        (f"training tips with struts interpenetrating (of {a['data_interference']['sampled']} re-settled)", None, None,
         a["data_interference"]["fraction"], b["data_interference"]["fraction"]),
        ("training tips with two struts pressing on each other", None, None,
         a["data_interference"].get("touching"), b["data_interference"].get("touching")),
        ("IK postures with struts interpenetrating", None, None, a["ik_interference_fraction"], b["ik_interference_fraction"]),
        (f"refined IK, best of {a.get('refined_postures', 8)} postures: centre error [mm]", None, None,
         a.get("refined_centre_error_mm"), b.get("refined_centre_error_mm")),
        ("refined IK: periphery error [mm]", None, None, a.get("refined_periphery_error_mm"),
         b.get("refined_periphery_error_mm")),
        ("refined IK: postures within 1 mm", None, None, a.get("refined_within_1mm"), b.get("refined_within_1mm")),
        ("null-space sweep: tip drift [mm]", None, None, a["sweep"]["tip_drift_mm"], b["sweep"]["tip_drift_mm"]),
        ("null-space sweep: mid-body motion [mm]", None, None, a["sweep"]["posture_change_mm"], b["sweep"]["posture_change_mm"]),
    ]
    m, s = r["meta"], r["active_learning"]
    lines = [f"# tensegrax reproduce: preset `{r['preset']}`", "",
             f"{m.get('date', '')}, {m.get('device', '')}, jax {m.get('jax', '')}, commit {m.get('commit', '')}; "
             f"seed {r['seed']}, robot {r['robot']}; {r['seconds']} s in all.", "",
             *([f"Command: `{r['command']}` (a rerun into the same folder resumes an interrupted run).", ""]
               if r.get("command") else []),
             f"Active learning: {s['rounds']} rounds, {s['adopted']} points adopted "
             f"({_STOPPED.get(s.get('stopped'), 'stopped')}); reference reachable set "
             f"{r['reference']['n']} tips ({r['reference']['shell']} in the outer shell), voxels "
             f"{r['reference']['voxel_m'] * 100:.0f} cm. Both models trained from scratch with the same seed and epochs; "
             f"IK: {len(r['targets'])} targets (1-8 centre, 9-16 periphery), z* from the encoder-mean normal.", "",
             "| metric | paper, random | paper, active | ours, random (D0) | ours, active (DT) |",
             "|---|---:|---:|---:|---:|"]
    for name, pa, pb, oa, ob in rows:
        nd = 3 if isinstance(oa, float) and abs(oa) < 2 else 1
        lines.append(f"| {name} | {_fmt(pa)} | {_fmt(pb)} | {_fmt(oa, nd)} | {_fmt(ob, nd)} |")
    lines += ["", "Figures: [tip clouds](fig4_tip_clouds.png), [IK errors](fig5_ik_errors.png), "
              + ("[IK by ring](fig5b_ik_by_ring.png), " if "fig5b" in r["figures"] else "") +
              f"[null-space postures](fig6_null_space.png) ({r['figures']['fig6_renderer']}), [KL per unit](fig7_kl.png)"
              + (", [coverage round by round](fig_rounds.png)" if "rounds" in r["figures"] else "")
              + (f", [refined postures at one periphery target](fig6b_refined_postures.png) "
                 f"({r['refined_postures']['n']} within 1 mm, mid-bodies {r['refined_postures']['spread_mm']:.0f} mm apart)"
                 if "refined_postures" in r else "") + ". "
              "All numbers: `results.json`. Refined IK: each target's first postures refined by Gauss-Newton on "
              "the simulator's dy/du (docs/differentiable.md)."
              + (" Fig. 6 is a wireframe drawing: no OpenGL renderer (EGL or OSMesa) was found on the machine that "
                 "made it." if r["figures"].get("fig6_renderer") == "wireframe" else ""), "",
              ("The struts collide: where two press on each other they overlap by the soft contact's ~0.1 mm; "
               "interpenetrating counts overlaps deeper than 0.5 mm (docs/model.md, \"Strut contact\")."
               if r.get("strut_contact", "strut-contact" in str(r.get("robot", ""))) else  # older results: by name
               "The model has no strut contact (--no-strut-contact): struts interpenetrate where they overlap by "
               "more than 0.5 mm, equilibria the real tower would reach only with struts pressing on each other "
               "(docs/model.md, \"Strut contact\")."), ""]
    lines += _ring_table(r)
    if "over_seeds" in a and "over_seeds" in b:
        n = a["over_seeds"]["n"]
        lines += [f"Over {n} training seeds (the same data, IK targets and z* draws; seed 0 is the table above): "
                  "mean, with the lowest and highest in parentheses.", "",
                  "| metric | ours, random (D0) | ours, active (DT) |", "|---|---:|---:|"]
        for k, label in _SEED_ROWS:
            cells = [_seed_cell(v) for v in (a["over_seeds"][k], b["over_seeds"][k])]
            lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
        lines.append("")
    return "\n".join(lines)


def _ring_table(r: dict) -> list[str]:
    """IK error of the mean reached tip by distance from the axis (results.json ``rings``), with the spread
    over training seeds where there are several; [] for results made before rings were reported."""
    if "rings" not in r:
        return []
    a, b = r["models"]["random"], r["models"]["active"]
    k = np.asarray(r["ring_of_target"])
    out = ["IK error of the mean reached tip [mm] by the target's distance from the axis (targets drawn from the "
           "reference reachable set, never from training data; over training seeds: mean (lowest to highest)).",
           "", "| ring [m] | targets | ours, random (D0) | ours, active (DT) |", "|---|---:|---:|---:|"]
    for i, (lo, hi) in enumerate(r["rings"]):
        cells = []
        for m in (a, b):
            over = m.get("over_seeds", {}).get("ring_error_mm")
            cells.append(_seed_cell([row[i] for row in over]) if over and len(over) > 1 else _fmt(m["ring_error_mm"][i]))
        out.append(f"| {lo:.2f}-{hi:.2f} | {int(np.sum(k == i))} | {cells[0]} | {cells[1]} |")
    return out + [""]
