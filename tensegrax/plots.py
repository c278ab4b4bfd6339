"""Figures of the paper's experiments (matplotlib, Agg; PNG) and posture renders (MuJoCo offscreen).

Posture renders use ``mujoco.Renderer``: with ``MUJOCO_GL`` set, in this process; otherwise EGL, then
OSMesa, are tried in a subprocess (mujoco fixes its GL backend at import). Where no OpenGL context can
be made they fall back to a matplotlib wireframe of the same equilibria, and say so in the figure title.
"""
from __future__ import annotations

import pathlib

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def tip_clouds(y0, yT, ref_y, path, labels=("initial D0 (random)", "final DT (active)")):
    """Fig. 4: the two tip clouds, top view and radial distance vs height, over the reference set."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 5))
    for y, c, lab in ((ref_y, "0.85", "reference reachable set"), (y0, "tab:blue", labels[0]), (yT, "tab:orange", labels[1])):
        y = np.asarray(y)
        s = 2 if c != "0.85" else 1
        ax[0].scatter(y[:, 0], y[:, 1], s=s, c=c, label=lab, alpha=0.6, lw=0)
        ax[1].scatter(np.hypot(y[:, 0], y[:, 1]), y[:, 2], s=s, c=c, label=lab, alpha=0.6, lw=0)
    ax[0].set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="tip positions, top view")
    ax[1].set(xlabel="distance from axis [m]", ylabel="z [m]", title="tip positions, side")
    ax[0].legend(markerscale=6, fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def rounds(rows, path):
    """Active learning round by round (``rounds.jsonl`` rows): tip-cloud coverage (occupied voxels) and
    tip-radius p90 against the points adopted, each with D_0's value, and the training loss."""
    plt = _plt()
    if not rows:
        raise ValueError("no rounds to plot")
    x = np.array([r["adopted"] for r in rows])
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for a, k, lab in ((ax[0], "voxels", "occupied 5 cm voxels"), (ax[1], "radius_p90", "tip radius p90 [m]")):
        a.plot(x, [r[k] for r in rows], c="tab:orange", label="D_t (active)")
        a.axhline(rows[0][k + "_initial"], c="tab:blue", ls="--", label="D_0 (random)")
        a.set(xlabel="points adopted", ylabel=lab)
        a.legend(fontsize=8)
    ax[2].plot(x, [r["train_loss"] for r in rows], c="k")
    ax[2].set(xlabel="points adopted", ylabel="training loss (-L, eq. 6)")
    fig.suptitle(f"{len(rows)} rounds, {int(x[-1])} points adopted", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ik_errors(res_a, res_b, path, labels=("random model", "active model")):
    """Fig. 5: per-target error of the mean reached tip, by axis and as a norm [mm]."""
    plt = _plt()
    T = len(res_a["error_mm"])
    x = np.arange(1, T + 1)
    fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    names = ["x", "y", "z"]
    for k in range(4):
        for off, r, lab, c in ((-0.2, res_a, labels[0], "tab:blue"), (0.2, res_b, labels[1], "tab:orange")):
            v = np.abs(r["error_xyz_mm"][:, k]) if k < 3 else r["error_mm"]
            ax[k].bar(x + off, v, width=0.4, color=c, label=lab)
        ax[k].set_ylabel(f"|e_{names[k]}| [mm]" if k < 3 else "|e| [mm]")
    ax[0].legend(fontsize=8)
    ax[-1].set_xlabel("target (1-8 centre, 9-16 periphery)")
    ax[-1].set_xticks(x)
    fig.suptitle("feedforward IK: error of the mean reached tip")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


#: the models of a reproduction, as the figures and the report name them
MODEL_LABELS = {"random": "random model (D0)", "active": "active model (DT, Algorithm 1's online set)",
                "all": "all-measured model (D0 and every adopted point)"}


def ring_errors(res: dict, path):
    """IK error of the mean reached tip against the distance from the axis: each model's mean a ring, the
    spread over training seeds (``over_seeds``) as a band where there is more than one; the decoding
    projected onto the learned forward model (``projected``) solid, the paper's decoding dashed."""
    plt = _plt()
    rings = np.asarray(res["rings"])
    mid = rings.mean(1)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    colours = {"random": "tab:blue", "active": "tab:orange", "all": "tab:green"}
    for name, m in res["models"].items():
        c = colours.get(name, "0.3")
        seeds = m.get("over_seeds", {})
        # (a decoding's row, its spread over training seeds, line style, lines width, label)
        lines = ((m, seeds, "o--", 1.0, "paper decoding"),
                 (m.get("projected"), seeds.get("projected", {}), "o-", 1.8, "projected"))
        for d, spread, style, lw, tag in lines:
            if d is None:
                continue
            ax.plot(mid, d["ring_error_mm"], style, color=c, lw=lw, label=f"{MODEL_LABELS.get(name, name)}, {tag}")
            over = np.asarray(spread.get("ring_error_mm", [d["ring_error_mm"]]), float)
            if len(over) > 1:
                with np.errstate(all="ignore"):
                    ax.fill_between(mid, np.nanmin(over, 0), np.nanmax(over, 0), color=c, alpha=0.15)
    for lo, hi in rings:
        ax.axvspan(lo, hi, color="0.5", alpha=0.04)
    ax.axhline(15.0, color="k", ls=":", lw=0.8)
    ax.set_xlabel("distance of the target from the axis [m] (ring centres)")
    ax.set_ylabel("error of the mean reached tip [mm]")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title("feedforward IK by ring (targets from the reference reachable set)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def kl_curves(kl_a, kl_b, path, labels=("random model", "active model"), threshold=None):
    """Fig. 7: per-unit KL of z [nats] over training epochs for both models."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for a, kl, lab in ((ax[0], kl_a, labels[0]), (ax[1], kl_b, labels[1])):
        kl = np.asarray(kl)
        a.plot(np.arange(1, len(kl) + 1), kl, lw=0.8)
        if threshold is not None:
            a.axhline(threshold, c="k", ls=":", lw=0.8)
        a.set(xlabel="epoch", title=f"{lab}: KL per unit of z", yscale="symlog")
    ax[0].set_ylabel("KL(q(z|u) || N(0,1)) [nats]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _wireframe(nodes_list, titles, path, note):
    from . import geometry as geo

    plt = _plt()
    topo = geo.build_topology()
    fig = plt.figure(figsize=(3 * len(nodes_list), 4.5))
    for i, (x, t) in enumerate(zip(nodes_list, titles)):
        ax = fig.add_subplot(1, len(nodes_list), i + 1, projection="3d")
        for edges, c, lw in ((topo.struts, "k", 2.0), (topo.cylinders, "tab:red", 1.0), (topo.cables, "0.5", 0.5)):
            for a, b in edges:
                ax.plot(*zip(x[a], x[b]), c=c, lw=lw)
        ax.set(xlim=(-0.7, 0.7), ylim=(-0.7, 0.7), zlim=(0, 1.4), title=t)
        ax.view_init(elev=10, azim=-60)
    fig.suptitle(note, fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_images(xml: str, qpos, size=(480, 360)) -> np.ndarray:
    """MuJoCo offscreen renders of the model at each qpos [V, nq]; [V, H, W, 3] uint8.

    Uses whatever OpenGL backend ``MUJOCO_GL`` named when mujoco was first imported in this process.
    """
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.0, 0.0, 0.7)
    cam.distance, cam.elevation, cam.azimuth = 1.9, -5.0, 120.0
    imgs = []
    with mujoco.Renderer(m, size[1], size[0]) as r:
        for q in np.asarray(qpos):
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=cam)
            imgs.append(r.render().copy())
    return np.stack(imgs)


def _render_in_subprocess(xml: str, qpos, size, backend: str, timeout_s: float = 120.0):
    """render_images in a fresh Python with MUJOCO_GL=backend (the backend is fixed at mujoco's import,
    so trying another one needs another process). Returns (images, None) or (None, why it failed)."""
    import os
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = pathlib.Path(tmp, "in.npz"), pathlib.Path(tmp, "out.npy")
        np.savez(src, xml=np.array(xml), qpos=np.asarray(qpos), size=np.asarray(size))
        code = ("import sys, numpy as np; from tensegrax.plots import render_images; a = np.load(sys.argv[1]); "
                "np.save(sys.argv[2], render_images(str(a['xml']), a['qpos'], tuple(int(v) for v in a['size'])))")
        env = {**os.environ, "MUJOCO_GL": backend}
        try:
            r = subprocess.run([sys.executable, "-c", code, str(src), str(dst)], env=env, capture_output=True,
                               timeout=timeout_s)
        except (OSError, subprocess.TimeoutExpired) as e:
            return None, f"{backend}: {type(e).__name__}"
        if r.returncode == 0 and dst.exists():
            return np.load(dst), None
        last = (r.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
        return None, f"{backend}: {last[:120]}"


def postures(xml: str, qpos, nodes, titles, path, size=(480, 360)) -> str:
    """Render equilibria (qpos [V, nq], nodes [V, 40, 3] for the fallback) side by side into one PNG.

    With ``MUJOCO_GL`` set, renders in this process with that backend; otherwise tries EGL, then
    OSMesa, each in a subprocess, and falls back to a matplotlib wireframe of the same equilibria.
    Returns which renderer made the picture: "mujoco (<backend>)" or "wireframe".
    """
    import os

    path = pathlib.Path(path)
    imgs, why = None, ""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        try:
            imgs = render_images(xml, qpos, size)
        except Exception as e:  # noqa: BLE001 - no OpenGL context with this backend: draw lines instead
            why = f"MUJOCO_GL={chosen}: {type(e).__name__}"
    else:
        whys = []
        for chosen in ("egl", "osmesa"):
            imgs, w = _render_in_subprocess(xml, qpos, size, chosen)
            if imgs is not None:
                break
            whys.append(w)
        why = "; ".join(whys)
    if imgs is None:  # the reason goes to the log; the figure and the report say only that it is a drawing
        import logging

        logging.getLogger(__name__).info("posture renders fall back to a wireframe: %s", why)
        _wireframe(nodes, titles, path, "wireframe drawing (no OpenGL renderer on this machine)")
        return "wireframe"
    plt = _plt()
    fig, ax = plt.subplots(1, len(imgs), figsize=(2.6 * len(imgs), 3.2))
    for a, im, t in zip(np.atleast_1d(ax), imgs, titles):
        a.imshow(im)
        a.set_title(t, fontsize=9)
        a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return f"mujoco ({chosen})"


def posture_overlay(nodes, target, errors_mm, path, spread_mm: float | None = None):
    """Several equilibria (nodes [K, 40, 3] m) that reach one target [3] m, struts drawn over each other in a
    side view (horizontal distance along the target's azimuth, and height) and a top view, one colour each."""
    from . import geometry as geo

    plt = _plt()
    struts = geo.build_topology().struts
    nodes, target = np.asarray(nodes), np.asarray(target, float)
    phi = np.arctan2(target[1], target[0])
    along = lambda p: p[..., 0] * np.cos(phi) + p[..., 1] * np.sin(phi)  # noqa: E731
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 4.8))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(nodes)))
    for x, c, e in zip(nodes, colours, errors_mm):
        for i, (a, b) in enumerate(struts):
            lab = f"tip error {e:.2f} mm" if i == 0 else None
            a1.plot(along(x[[a, b]]), x[[a, b], 2], c=c, lw=1.6, label=lab)
            a2.plot(x[[a, b], 0], x[[a, b], 1], c=c, lw=1.2)
    for ax in (a1, a2):
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    a1.plot(along(target), target[2], "r*", ms=14, label="target")
    a2.plot(target[0], target[1], "r*", ms=14)
    a1.set(xlabel="distance along the target's azimuth [m]", ylabel="height [m]", title="side view")
    a2.set(xlabel="x [m]", ylabel="y [m]", title="top view")
    a1.legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{len(nodes)} refined postures at one periphery target"
                 + (f": mid-bodies {spread_mm:.0f} mm apart" if spread_mm is not None else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
