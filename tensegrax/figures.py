"""The figures of a reproduction (``tensegrax reproduce``): Figs. 4-7 of the paper, the refined postures at one
periphery target (the Fig. 6 claim made exact) and the rounds, drawn from what the evaluation computed."""
from __future__ import annotations

import numpy as np

from . import evaluate, plots
from . import ik as iklib
from .data import read_jsonl
from .jaxcache import Laps


def draw(ev, res: dict, sets, models, ref, iks, starts, sweeps, targets, periph, implicit, xml: str) -> dict:
    """Figs. 4-7, the refined postures at one periphery target and the rounds into ``ev.out`` (``ev``: the
    reproduction's shared state, its ``out``, ``settler`` and ``bounds``); returns results.json's "figures"."""
    out, lap = ev.out, Laps()  # where the figures' time goes: results.json's figures_seconds, figures_compile_s
    plots.tip_clouds(sets["random"][1], sets["active"][1], ref.y, out / "fig4_tip_clouds.png")
    plots.ik_errors(iks["random"], iks["active"], out / "fig5_ik_errors.png")
    plots.ring_errors(res, out / "fig5b_ik_by_ring.png")
    plots.kl_curves(models["random"][1]["kl_units"], models["active"][1]["kl_units"], out / "fig7_kl.png",
                    threshold=evaluate.ACTIVE_KL)
    lap("plots")
    sw = sweeps["active"]
    pick = np.linspace(0, len(sw["values"]) - 1, 5).round().astype(int)
    eqq = ev.settler.settle(sw["u"][pick], return_qpos=True)
    lap("null_space_settle")
    renderer = plots.postures(xml, eqq[1], np.asarray(eqq[0].nodes),
                              [f"z{sw['unit']} = {v:+.1f}" for v in sw["values"][pick]], out / "fig6_null_space.png")
    lap("null_space_render")
    # the paper's Fig. 6 claim made exact: several refined postures at one periphery target
    i = int(np.flatnonzero(periph)[0])
    sp = iklib.spread_postures(implicit, targets[i], starts["active"]["u"][i], ev.bounds)
    lap("refined_postures")
    res["refined_postures"] = {"target": targets[i].tolist(), "n": int(len(sp["u"])), "spread_mm": sp["spread_mm"],
                               "error_mm": sp["error_mm"].round(4).tolist(), "u": sp["u"].round(5).tolist()}
    plots.posture_overlay(sp["nodes"], targets[i], sp["error_mm"], out / "fig6b_refined_postures.png", sp["spread_mm"])
    figs = {"fig4": "fig4_tip_clouds.png", "fig5": "fig5_ik_errors.png", "fig6": "fig6_null_space.png",
            "fig7": "fig7_kl.png", "fig6_renderer": renderer, "fig6b": "fig6b_refined_postures.png",
            "fig5b": "fig5b_ik_by_ring.png"}
    rows = read_jsonl(out / "active" / "rounds.jsonl")
    if rows:  # none when the preset ran no rounds
        plots.rounds(rows, out / "fig_rounds.png")
        figs["rounds"] = "fig_rounds.png"
    lap("overlay_rounds")
    res["figures_seconds"], res["figures_compile_s"] = lap.seconds, lap.compile_s
    return figs
