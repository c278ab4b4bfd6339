"""``tensegrax ik`` and ``tensegrax reach``: pressures for tip targets from a run's trained model, and sending
them to a robot with closed-loop corrections."""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import warnings

import numpy as np

from . import assets, cli_checks
from .checks import check_number

MODELS = ("active", "random", "all")  # ik.MODELS, without importing jax to build the parser

#: --no-strut-contact's help (every command that settles the simulated tower)
CONTACT_HELP = ("sim: the contact-free model, whose struts pass through each other (for comparisons; "
                "docs/model.md, 'Strut contact')")


def _read_targets(a) -> np.ndarray:
    """--target X Y Z, or --targets FILE: rows of three numbers [m] (.npy, or text: comma/space separated, #
    comments)."""
    if (a.target is None) == (a.targets is None):
        raise SystemExit("give one of --target X Y Z or --targets FILE")
    if a.target is not None:
        t = np.array(a.target, float)[None]
    else:
        path = pathlib.Path(a.targets)
        if not path.is_file():
            raise SystemExit(f"--targets: no such file: {path}")
        try:
            with warnings.catch_warnings():  # an empty file is refused below, not warned of
                warnings.simplefilter("ignore", UserWarning)
                t = np.load(path) if path.suffix == ".npy" else np.loadtxt(
                    path, delimiter=None if path.suffix != ".csv" else ",", ndmin=2)
        except (ValueError, OSError) as e:  # numpy's advice on `usecols` is left out: a target has 3 columns
            raise SystemExit(f"--targets: {path} is not a table of numbers: {str(e).splitlines()[0].split('; use')[0]}")
        t = np.asarray(t, float)
        if not t.size:
            raise SystemExit(f"--targets: {path} holds no targets")
    if t.ndim != 2 or t.shape[1] != 3 or not len(t):
        raise SystemExit(f"targets must be rows of three coordinates x y z [m]; got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise SystemExit("targets must be finite numbers (m)")
    return t


def ik_command(a) -> int:
    from . import ik

    targets = _read_targets(a)
    if a.postures < 1:
        raise SystemExit(f"--postures must be >= 1, got {a.postures}")
    if a.project < 0:
        raise SystemExit(f"--project must be >= 0, got {a.project}")
    try:  # --iterations and --spread are checked with or without --refine
        rc = ik.RefineConfig(iterations=a.iterations, spread=a.spread)
        rc = rc if a.refine else None
        ik.load_model(a.model, a.which)  # a missing or foreign folder is refused before any settle
    except ValueError as e:
        raise SystemExit(f"tensegrax ik: {str(e).replace('RefineConfig.', '--')}")
    from .sim import make_settler

    settler = make_settler(a.backend, xml=assets.sim_xml(a.strut_contact))
    res = ik.solve(a.model, targets, a.postures, rc, settler=settler, which=a.which, seed=a.seed, project=a.project)
    out = []
    for t in range(len(targets)):
        sols = [{"u": [round(float(x), 6) for x in res["u"][t, k]], "tip": [round(float(x), 6) for x in res["tip"][t, k]],
                 "error_mm": None if not np.isfinite(res["error_mm"][t, k]) else round(float(res["error_mm"][t, k]), 4)}
                for k in range(a.postures)]
        out.append({"target": targets[t].tolist(), "solutions": sols})
    if a.json:
        print(json.dumps(out[0] if len(out) == 1 else out))
    else:
        for o, e in zip(out, res["error_mm"]):
            best = o["solutions"][0]
            print(f"target {o['target']}: best tip error {best['error_mm']} mm "
                  f"({int(np.sum(e < 1.0))} of {a.postures} postures within 1 mm); u [MPa] = "
                  + " ".join(f"{x:.3f}" for x in best["u"]))
    return 0


def reach_command(a) -> int:
    from . import ik

    targets = _read_targets(a)
    if len(targets) != 1:
        raise SystemExit("tensegrax reach takes one target")
    if a.closed_loop < 0:
        raise SystemExit(f"--closed-loop must be >= 0, got {a.closed_loop}")
    if a.project < 0:
        raise SystemExit(f"--project must be >= 0, got {a.project}")
    try:
        check_number("--tol-mm", a.tol_mm, above=0)
    except ValueError as e:
        raise SystemExit(str(e))
    try:
        ik.load_model(a.model, a.which)
    except ValueError as e:
        raise SystemExit(f"tensegrax reach: {e}")
    if a.robot != "sim":  # the hardware extra and the config (and domain) are checked before any settle
        try:
            from .hw.robot import HardwareRobot
        except ImportError as e:
            raise SystemExit(f"--robot {a.robot} needs the hardware extra (pip install 'tensegrax[hardware]'): {e}")
        cfg = cli_checks.hw_config(a)
    from .sim import make_settler
    from .sim.implicit import ImplicitEquilibrium

    settler = make_settler("mujoco", xml=assets.sim_xml(a.strut_contact))
    res = ik.solve(a.model, targets, a.postures, ik.RefineConfig() if a.refine else None, settler=settler,
                   which=a.which, seed=a.seed, project=a.project)
    u0 = res["u"][0, 0]
    em = None
    if a.robot == "sim":
        from . import robot as rb

        rob = rb.SimRobot(backend="mujoco", xml=assets.sim_xml(a.strut_contact))
    else:  # emulator (in this process, on its own DDS domain) or hardware: the adapter, its arming and limits
        domain = a.domain
        if a.robot == "emulator":
            from .hw import msgs
            from .hw.emulator import Emulator

            os.environ.setdefault("CYCLONEDDS_URI", msgs.LOOPBACK_URI)  # both ends in this process: loopback

            domain = domain if domain is not None else 100 + os.getpid() % 100
            em = Emulator(cfg, domain=domain).start()
        rob = HardwareRobot(cfg, armed=a.arm or a.robot == "emulator", domain=domain, log_dir=a.hw_log)
    try:
        out = ik.reach(rob, ImplicitEquilibrium(settler), targets[0], u0, corrections=a.closed_loop, tol_mm=a.tol_mm)
    except ValueError as e:
        raise SystemExit(f"tensegrax reach: {e}")
    finally:
        if hasattr(rob, "close"):
            rob.close()
        if em is not None:
            em.stop()
    reached = bool(out["error_mm"] <= a.tol_mm)
    print(json.dumps({"target": targets[0].tolist(), "robot": a.robot, "u": [round(float(x), 6) for x in out["u"]],
                      "y": [round(float(x), 6) for x in out["y"]], "error_mm": round(out["error_mm"], 4),
                      "reached": reached, "corrections": len(out["steps"]) - 1,
                      "errors_mm": [round(s["error_mm"], 4) for s in out["steps"]]}))
    if not reached:  # the answer is on stdout all the same; a script sees the miss in the exit status
        print(f"tensegrax reach: the measured tip is {out['error_mm']:.1f} mm from the target after "
              f"{len(out['steps']) - 1} correction(s), more than --tol-mm {a.tol_mm:g} (is the target in the "
              "workspace?)", file=sys.stderr)
        return NOT_REACHED
    return 0


#: reach's exit status when the measured tip stays farther than --tol-mm from the target
NOT_REACHED = 3

#: ik.PROJECT_STEPS, repeated so the parser is built without importing JAX (a test holds them equal)
PROJECT_STEPS = 5
PROJECT_HELP = "steps of each decoded posture onto the learned forward model (0: the paper's decoding alone)"


def add_parsers(sub) -> None:
    """The ``ik`` and ``reach`` subcommands."""
    k = sub.add_parser("ik", help="pressures for a tip target from a run's trained model (feedforward, or "
                       "refined through the differentiable equilibrium with --refine)")
    k.add_argument("--model", required=True, help="a reproduce or active-learn folder")
    k.add_argument("--which", default="active", choices=MODELS,
                   help="reproduce folders: the model trained on D_T (active), on D_0 (random) or on every "
                   "point measured (all)")
    k.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="tip target [m]")
    k.add_argument("--targets", help="file of targets, one x y z [m] a row (.npy, .csv or whitespace text)")
    k.add_argument("--postures", type=int, default=8, help="z* draws, so postures, per target")
    k.add_argument("--refine", action="store_true", help="Gauss-Newton on the simulator's dy/du from the "
                   "VAE's postures (millimetres instead of centimetres)")
    k.add_argument("--iterations", type=int, default=60, help="--refine: Gauss-Newton iterations at most")
    k.add_argument("--spread", type=float, default=0.0,
                   help="--refine: null-space step [MPa] that pushes the postures' mid-bodies apart")
    k.add_argument("--backend", default="mujoco", choices=["auto", "mjx", "mujoco"])
    k.add_argument("--no-strut-contact", dest="strut_contact", action="store_false", help=CONTACT_HELP)
    k.add_argument("--seed", type=int, default=0, help="z* draws")
    k.add_argument("--project", type=int, default=PROJECT_STEPS, help=PROJECT_HELP)
    k.add_argument("--json", action="store_true", help="one JSON object on stdout (a list for several targets)")
    k.set_defaults(func=ik_command)
    rc = sub.add_parser("reach", help="send a target's IK solution to a robot (sim, DDS emulator or hardware) and "
                        "correct it from the measured tip with the simulator's dy/du")
    rc.add_argument("--model", required=True, help="a reproduce or active-learn folder")
    rc.add_argument("--which", default="active", choices=MODELS)
    rc.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="tip target [m]")
    rc.add_argument("--targets", help=argparse.SUPPRESS)
    rc.add_argument("--robot", default="sim", choices=["sim", "emulator", "hardware"])
    rc.add_argument("--closed-loop", type=int, default=3, help="corrections from the measured tip at most")
    rc.add_argument("--tol-mm", type=float, default=1.0, help="stop once the measured tip is this close")
    rc.add_argument("--postures", type=int, default=8, help="z* draws; the best posture is sent")
    rc.add_argument("--refine", action="store_true", help="refine on the simulator before sending")
    rc.add_argument("--no-strut-contact", dest="strut_contact", action="store_false", help=CONTACT_HELP)
    rc.add_argument("--hw-config", default=None, help="hardware / emulator TOML (default: the packaged one)")
    rc.add_argument("--arm", action="store_true", help="hardware: allow sending commands")
    rc.add_argument("--domain", type=int, default=None, help="DDS domain (emulator default: one of 100-199)")
    rc.add_argument("--hw-log", default=None, help="hardware: command/pose/measurement logs")
    rc.add_argument("--seed", type=int, default=0)
    rc.add_argument("--project", type=int, default=PROJECT_STEPS, help=PROJECT_HELP)
    rc.set_defaults(func=reach_command)
