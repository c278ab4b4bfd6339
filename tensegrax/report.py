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


#: the seed table's rows of the null space (the decoding IK uses), results.json key under over_seeds, label
_SEED_NULL_ROWS = (("null_unit_motion_mm", "null-space unit (tip kept within 10 mm): mid-body motion [mm]"),
                   ("null_unit_drift_mm", "null-space unit: tip drift [mm]"))


def _null(m: dict, projected: bool, key: str):
    """A model's null-space unit (the active unit whose sweep keeps the tip and moves the mid-body most):
    ``key`` of it, "none" where no active unit keeps the tip, None for results made before it was sought."""
    sweep = (m.get("projected", {}) if projected else m).get("sweep", {})
    if "null_unit" not in sweep:
        return None
    return "none" if sweep["null_unit"] is None else sweep["null_unit"][key]


_STOPPED = {"rounds": "the preset's round limit", "adopted": "the preset's adoption target reached",
            "time": "stopped by the --max-minutes budget"}


#: column heads of the models a reproduction evaluates, in the report's order
_HEADS = {"random": "ours, random (D0)", "active": "ours, active (DT)", "all": "ours, all measured (D0 + adopted)"}


def _rows(ms: list[dict]) -> list:
    """The main table's rows: (label, paper random, paper active, one value a model)."""
    a = ms[0]
    col = lambda f: [f(m) for m in ms]
    return [
        ("training points", None, None, col(lambda m: m["n_train"])),
        ("periphery z error of mean tip [mm]", *PAPER["periphery_z_error_mm"], col(lambda m: m["periphery_z_error_mm"])),
        ("periphery error norm [mm]", None, None, col(lambda m: m["periphery_error_mm"])),
        ("centre error norm [mm]", None, None, col(lambda m: m["centre_error_mm"])),
        ("mean per-sample error [mm]", None, None, col(lambda m: m["sample_error_mm"])),
        *[(f"projected decoding: {label}", None, None, col(lambda m, k=k: m.get("projected", {}).get(k)))
          for k, label in _SEED_ROWS[:4] if "projected" in a],
        *[(f"training tips within {a['support_radius_m'] * 100:.0f} cm of a {w} target (mean)", None, None,
           col(lambda m, w=w: m[f"{w}_support"])) for w in ("centre", "periphery")],
        ("active units (KL > 0.1 nats)", *PAPER["active_units"], col(lambda m: m["active_units"])),
        ("coverage of reference voxels", None, None, col(lambda m: m["coverage"])),
        ("coverage of outer-shell voxels", None, None, col(lambda m: m["coverage_shell"])),
        ("tip radius, 90th percentile [m]", None, None, col(lambda m: m["radius_p90_m"])),
        (f"training tips with struts interpenetrating (of {a['data_interference']['sampled']} re-settled)", None, None,
         col(lambda m: m["data_interference"]["fraction"])),
        ("training tips with two struts pressing on each other", None, None,
         col(lambda m: m["data_interference"].get("touching"))),
        ("IK postures with struts interpenetrating", None, None, col(lambda m: m["ik_interference_fraction"])),
        (f"refined IK, best of {a.get('refined_postures', 8)} postures: centre error [mm]", None, None,
         col(lambda m: m.get("refined_centre_error_mm"))),
        ("refined IK: periphery error [mm]", None, None, col(lambda m: m.get("refined_periphery_error_mm"))),
        ("refined IK: postures within 1 mm", None, None, col(lambda m: m.get("refined_within_1mm"))),
        ("null-space sweep: tip drift [mm]", None, None, col(lambda m: m["sweep"]["tip_drift_mm"])),
        ("null-space sweep: mid-body motion [mm]", None, None, col(lambda m: m["sweep"]["posture_change_mm"])),
        *[(f"null-space sweep, projected decoding: {label}", None, None,
           col(lambda m, k=k: m.get("projected", {}).get("sweep", {}).get(k)))
          for k, label in (("tip_drift_mm", "tip drift [mm]"), ("posture_change_mm", "mid-body motion [mm]"))
          if "projected" in a],
        *[(f"null-space unit keeping the tip within 10 mm{dec}: {label}", None, None,
           col(lambda m, k=k, p=p: _null(m, p, k)))
          for p, dec in ((False, ""), (True, ", projected decoding")) if not p or "projected" in a
          for k, label in (("unit", "unit"), ("tip_drift_mm", "tip drift [mm]"),
                           ("posture_change_mm", "mid-body motion [mm]"))],
    ]


def render(r: dict) -> str:
    """report.md of a reproduction's results.json dict."""
    names = [n for n in _HEADS if n in r["models"]]
    ms = [r["models"][n] for n in names]
    a = ms[0]
    m, s = r["meta"], r["active_learning"]
    lines = [f"# tensegrax reproduce: preset `{r['preset']}`", "",
             f"{m.get('date', '')}, {m.get('device', '')}, jax {m.get('jax', '')}, commit {m.get('commit', '')}; "
             f"seed {r['seed']}, robot {r['robot']}"
             + (f", evaluated on {r['eval_robot']}" if r.get("eval_robot", r["robot"]) != r["robot"] else "")
             + f"; {r['seconds']} s in all.", "",
             *([f"Command: `{r['command']}` (a rerun into the same folder resumes an interrupted run).", ""]
               if r.get("command") else []),
             f"Active learning: {s['rounds']} rounds, {s['adopted']} points adopted "
             f"({_STOPPED.get(s.get('stopped'), 'stopped')}); reference reachable set "
             f"{r['reference']['n']} tips ({r['reference']['shell']} in the outer shell), voxels "
             f"{r['reference']['voxel_m'] * 100:.0f} cm. {len(names)} models trained from scratch with the same seed and epochs; "
             f"IK: {len(r['targets'])} targets (1-8 centre, 9-16 periphery), z* from the encoder-mean normal.", "",
             *(_all_note(r) if "all" in names else []),
             "| metric | paper, random | paper, active | " + " | ".join(_HEADS[n] for n in names) + " |",
             "|---|---:|---:|" + "---:|" * len(names)]
    for name, pa, pb, ours in _rows(ms):
        nd = 3 if isinstance(ours[0], float) and abs(ours[0]) < 2 else 1
        lines.append(f"| {name} | {_fmt(pa)} | {_fmt(pb)} | " + " | ".join(_fmt(v, nd) for v in ours) + " |")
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
    if all("over_seeds" in m for m in ms):
        n = a["over_seeds"]["n"]
        lines += [f"Over {n} training seeds (the same data, IK targets and z* draws; seed 0 is the table above): "
                  "mean, with the lowest and highest in parentheses.", "",
                  "| metric | " + " | ".join(_HEADS[n] for n in names) + " |", "|---|" + "---:|" * len(names)]
        for k, label in _SEED_ROWS:
            lines.append(f"| {label} | " + " | ".join(_seed_cell(m["over_seeds"][k]) for m in ms) + " |")
        if all("projected" in m["over_seeds"] for m in ms):
            for k, label in _SEED_ROWS[:4]:
                lines.append(f"| projected decoding: {label} | "
                             + " | ".join(_seed_cell(m["over_seeds"]["projected"][k]) for m in ms) + " |")
        pre = "projected decoding: " if all("projected" in m for m in ms) else ""  # the decoding IK uses
        for k, label in _SEED_NULL_ROWS:
            if all(k in m["over_seeds"] for m in ms):
                lines.append(f"| {pre}{label} | " + " | ".join(_seed_cell(m["over_seeds"][k]) for m in ms) + " |")
        lines.append("")
    return "\n".join(lines)


def _all_note(r: dict) -> list[str]:
    miss = r.get("all_measured_missing", 0)
    norm = ", its tips normalised by D0's mean and spread" if r.get("y_norm", {}).get("all") == "random" else ""
    return ["Algorithm 1 keeps the online training set at |D0| by replacing its lowest-F rows; the robot's data are "
            f"not thrown away, so the all-measured model trains on D0 and every adopted point{norm} (docs/learning.md, "
            "\"The final model\")." + (f" {miss} adopted points were replaced before this run kept replaced rows, and "
                                       "are not in it." if miss > 0 else ""), ""]


def _ring_table(r: dict) -> list[str]:
    """IK error of the mean reached tip by distance from the axis (results.json ``rings``), for the paper's
    decoding and, where the models have it, the projected one, with the spread over training seeds where
    there are several; [] for results made before rings were reported."""
    if "rings" not in r:
        return []
    names = [n for n in _HEADS if n in r["models"]]
    ms = [r["models"][n] for n in names]
    k = np.asarray(r["ring_of_target"])
    out = ["IK error of the mean reached tip [mm] by the target's distance from the axis (targets drawn from the "
           "reference reachable set, never from training data; over training seeds: mean (lowest to highest)). "
           "Decodings: the paper's (z* decoded) and, where given, projected (each decoded posture then moved "
           f"onto the learned forward model, {ms[0].get('projected', {}).get('steps', 0)} Gauss-Newton steps; "
           "docs/learning.md, \"Learned IK\").", "",
           "| ring [m] | targets | " + " | ".join(
               f"{_HEADS[n]}, {dec}" for dec in _decodings(ms) for n in names)
           + " | training tips in the ring: " + " / ".join(names) + " |",
           "|---|---:|" + "---:|" * (len(names) * len(_decodings(ms)) + 1)]
    for i, (lo, hi) in enumerate(r["rings"]):
        cells = [_ring_cell(m, dec, i) for dec in _decodings(ms) for m in ms]
        tips = " / ".join(str(m["ring_tips"][i]) if "ring_tips" in m else "-" for m in ms)
        out.append(f"| {lo:.2f}-{hi:.2f} | {int(np.sum(k == i))} | " + " | ".join(cells) + f" | {tips} |")
    return out + [""]


def _decodings(ms: list[dict]) -> list[str]:
    return ["paper", "projected"] if all("projected" in m for m in ms) else ["paper"]


def _ring_cell(m: dict, decoding: str, i: int) -> str:
    d, seeds = (m, m.get("over_seeds", {})) if decoding == "paper" else (m["projected"],
                                                                          m.get("over_seeds", {}).get("projected", {}))
    over = seeds.get("ring_error_mm")
    return _seed_cell([row[i] for row in over]) if over and len(over) > 1 else _fmt(d["ring_error_mm"][i])
